"""geometry.synthetic stays a leaf: its modules import the standard library, numpy, OpenCV and each other."""

import ast
import sys
from pathlib import Path

import geometry.synthetic

PACKAGE = Path(geometry.synthetic.__file__).parent
ALLOWED = {"numpy", "cv2"}


def _top_level_imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level module) of every absolute import in a file, at any depth (functions included)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            out.append((node.lineno, (node.module or "").split(".")[0]))
    return out


def test_package_imports_only_stdlib_numpy_and_cv2():
    files = sorted(PACKAGE.glob("*.py"))
    assert len(files) > 5 and not any(PACKAGE.glob("*/*.py"))  # flat: every module is checked here
    bad = [
        f"{p.name}:{line} imports {name}"
        for p in files
        for line, name in _top_level_imports(p)
        if name not in ALLOWED and name not in sys.stdlib_module_names
    ]
    assert not bad, bad


def test_relative_imports_stay_inside_the_package():
    for p in sorted(PACKAGE.glob("*.py")):
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level:
                assert node.level == 1, f"{p.name}:{node.lineno} reaches above geometry.synthetic"
                if node.module:
                    assert (PACKAGE / f"{node.module.split('.')[0]}.py").exists(), (p.name, node.module)


def test_no_private_names_cross_modules():
    for p in sorted(PACKAGE.glob("*.py")):
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level:
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, f"{p.name}:{node.lineno} imports {private}"
