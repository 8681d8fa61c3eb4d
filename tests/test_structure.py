"""The library's shape, from its own imports (ast): layers one-way (geometry <- learning <- hybrid), commands
imported by no library module, no import circle, no private name imported across packages, and no file
over 600 lines. The last test runs the same checks on a hand-made faulty tree, so they cannot pass blindly."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("geometry", "learning", "hybrid")
ALLOWED = {"geometry": {"geometry"}, "learning": {"geometry", "learning"}, "hybrid": set(PACKAGES)}
MAX_LINES = 600


def _modules(root: Path) -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imports(path: Path, module: str) -> list[tuple[str, str | None]]:
    """(imported module, imported name or None) of every import in the file, relative ones resolved."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [(a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            out += [(base, a.name) for a in node.names]
    return out


def _graph(root: Path) -> tuple[dict[str, set[str]], list[str]]:
    """Module -> the library modules it imports; and the private names imported across packages."""
    mods = _modules(root)
    graph, private = {}, []
    for module, path in mods.items():
        deps = set()
        for base, name in _imports(path, module):
            target = f"{base}.{name}" if name and f"{base}.{name}" in mods else base
            if target.split(".")[0] not in PACKAGES:
                continue
            while target and target not in mods:
                target = target.rpartition(".")[0]
            if not target or target == module:
                continue
            deps.add(target)
            crosses = target.split(".")[0] != module.split(".")[0]
            if crosses and name and name.startswith("_") and not name.startswith("__"):
                private.append(f"{module} imports {target}.{name}")
        graph[module] = deps
    return graph, private


def problems(root: Path) -> dict[str, list[str]]:
    graph, private = _graph(root)
    mods = _modules(root)
    commands = {m for m, p in mods.items() if '__name__ == "__main__"' in p.read_text(encoding="utf-8")}
    layers = [
        f"{m} -> {d}"
        for m, ds in graph.items()
        for d in ds
        if d.split(".")[0] not in ALLOWED[m.split(".")[0]]
    ]
    command_imports = [f"{m} -> {d}" for m, ds in graph.items() for d in ds if d in commands]
    circles, state = [], {}

    def visit(node: str, path: list[str]) -> None:  # depth-first; a node on the current path closes a circle
        state[node] = "open"
        for dep in sorted(graph[node]):
            if state.get(dep) == "open":
                circles.append(" -> ".join(path[path.index(dep) :] + [dep]))
            elif dep not in state:
                visit(dep, path + [dep])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    long = [
        f"{p.relative_to(root)}: {n}"
        for p in mods.values()
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    ]
    return {
        "layers": layers,
        "command imports": command_imports,
        "circles": circles,
        "private imports": private,
        "long files": long,
        "commands": sorted(commands),
    }


def test_the_library_keeps_its_shape():
    found = problems(ROOT)
    assert {"hybrid.train", "hybrid.reconstruct", "hybrid.evaluate", "hybrid.synth", "hybrid.demo"} <= set(
        found.pop("commands")
    )
    assert all(not v for v in found.values()), {k: v for k, v in found.items() if v}


def test_the_checks_flag_a_faulty_tree(tmp_path):
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "geometry" / "a.py").write_text("from learning.b import x\nfrom hybrid.c import _y\n")
    (tmp_path / "learning" / "b.py").write_text("from geometry.a import z\n")
    (tmp_path / "hybrid" / "c.py").write_text("import hybrid.cmd\n" + "x = 1\n" * 601)
    (tmp_path / "hybrid" / "cmd.py").write_text('if __name__ == "__main__":\n    pass\n')
    found = problems(tmp_path)
    assert sorted(found["layers"]) == ["geometry.a -> hybrid.c", "geometry.a -> learning.b"]
    assert found["command imports"] == ["hybrid.c -> hybrid.cmd"]
    assert found["circles"] == ["geometry.a -> learning.b -> geometry.a"]
    assert found["private imports"] == ["geometry.a imports hybrid.c._y"]
    assert found["long files"] == ["hybrid/c.py: 602"]
