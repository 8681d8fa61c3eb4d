"""Output folders that never cost a user data.

Every folder a command writes (a reconstruction, a rendered sequence, a training run) follows one set of
rules (:func:`check_output`):

- it may not be, contain, or lie inside one of the command's inputs;
- an existing non-empty folder is replaced only with ``overwrite``, only when this tool wrote it, and only
  by the command that wrote it (a reconstruction never replaces a training run or a rendered sequence):
  each output folder carries a marker file (:data:`MARKER`) saying which command wrote it, what kind of
  output it is, and when; a folder without one is never deleted;
- nor is one that holds files the tool does not write there (each kind's layout, :data:`LAYOUTS`): they are
  named, and the user moves them first;
- its parent must be writable, which is checked before any work starts.

Folders that are written in one go are built in a hidden temporary folder beside the target and moved into
place at the end (:func:`finish_output`), so a failure or Ctrl-C leaves nothing that looks complete. They get
the permissions of the user's umask (``tempfile.mkdtemp`` alone would leave them 0700).
"""

from __future__ import annotations

import fnmatch
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path

from hybrid.errors import OutputError

__all__ = [
    "MARKER",
    "KINDS",
    "LAYOUTS",
    "foreign_files",
    "check_output",
    "check_replaceable",
    "check_apart_from_inputs",
    "check_writable",
    "read_marker",
    "write_marker",
    "temporary_output",
    "finish_output",
    "scratch_dir",
    "remove_tree",
    "remove_created_output",
]

logger = logging.getLogger(__name__)

MARKER = ".endo-lpm-output.json"


# What each command's output folder is, in words, and the files it writes there (fnmatch patterns of paths
# relative to the folder; ``*`` crosses folders). A reconstruction also receives what hybrid.evaluate adds.
KINDS = {
    "hybrid.reconstruct": "a reconstruction",
    "hybrid.train": "a training run",
    "hybrid.synth": "a rendered sequence",
    "hybrid.data.writer": "a sequence folder",
    "hybrid.evaluate --dataset": "a dataset evaluation",
    "hybrid.demo": "the demo's output",
}
_SEQUENCE = ("images/*", "depth/*", "poses.txt", "intrinsics.txt", "mask.png")
LAYOUTS: dict[str, tuple[str, ...]] = {
    "hybrid.reconstruct": (
        "reconstruction.json",
        "report.html",
        "preview.png",
        "cloud.png",
        "trajectory.png",
        "poses*.txt",
        "cloud.ply",
        "depth/*",
        "depth_vis/*",
        "sparse/*",
        "adapt/*",
        "metrics.json",
        "evaluation.png",
        "colmap/*",
    ),
    "hybrid.train": (
        "config.toml",
        "log.jsonl",
        "summary.json",
        "teacher_path.txt",
        "provenance.json",
        "tb/*",
        "checkpoints/*",
    ),
    "hybrid.synth": _SEQUENCE,
    "hybrid.data.writer": _SEQUENCE,
    "hybrid.evaluate --dataset": (
        "metrics.json",
        "tables.txt",
        "tables.tex",
        "samples.png",
        "predictions_V*.npz",
        "report.html",
    ),
    "hybrid.demo": ("sequence_report.html", "sequence/*", "reconstruction/*", "train/*"),
}


def kind_of(written_by: str) -> str:
    """The kind of output a command writes, in words ("a reconstruction")."""
    return KINDS.get(written_by, f"an output of {written_by}")


def foreign_files(folder: str | os.PathLike, written_by: str) -> list[str]:
    """Files under ``folder`` that ``written_by`` does not write there (its :data:`LAYOUTS`), as relative
    paths; every file counts for a command without a layout."""
    folder = Path(folder)
    patterns = LAYOUTS.get(written_by, ())
    out = []
    for p in sorted(folder.rglob("*")):
        if p.is_dir() and not p.is_symlink():
            continue
        rel = p.relative_to(folder).as_posix()
        if rel == MARKER or rel.startswith(".") or "/." in rel:  # the marker, and our own temporary files
            continue
        if not any(fnmatch.fnmatchcase(rel, pat) for pat in patterns):
            out.append(rel)
    return out


def read_marker(folder: str | os.PathLike) -> dict | None:
    """The marker of a folder this tool wrote (``{"written_by", "created"}``), or None."""
    path = Path(folder) / MARKER
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_marker(folder: str | os.PathLike, written_by: str) -> None:
    """Mark ``folder`` as written by the command ``written_by`` (e.g. ``hybrid.reconstruct``)."""
    created = time.strftime("%Y-%m-%d %H:%M:%S")
    marker = {"written_by": written_by, "kind": kind_of(written_by), "created": created}
    (Path(folder) / MARKER).write_text(json.dumps(marker) + "\n")


def _inside(a: Path, b: Path) -> bool:
    """True when ``a`` is ``b`` or lies inside it (both resolved)."""
    return a == b or b in a.parents


def check_apart_from_inputs(path: str | os.PathLike, inputs: Iterable[str | os.PathLike]) -> None:
    """Raise :class:`OutputError` when the output ``path`` is, contains or lies inside one of ``inputs``."""
    out = Path(path).absolute()
    resolved = out.resolve()
    for item in inputs:
        inp = Path(item).absolute().resolve()
        if _inside(resolved, inp):
            where = "is" if resolved == inp else "lies inside"
            raise OutputError(f"{out}: the output folder {where} the input {item}; choose a folder elsewhere")
        if _inside(inp, resolved):
            raise OutputError(
                f"{out}: the output folder contains the input {item}; choose a folder elsewhere"
            )


def check_writable(path: str | os.PathLike) -> None:
    """Raise :class:`OutputError` unless a file can be created in ``path`` (or in the nearest folder above it
    that exists). It tries, rather than asking ``os.access``: permissions are not all there is (a read-only
    file system, a full disk, an administrator's account)."""
    out = Path(path).absolute()
    parent = next((p for p in [out, *out.parents] if p.exists()), None)
    if parent is None or not parent.is_dir():
        raise OutputError(f"{out}: cannot write there ({parent} is not a folder)")
    try:
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as e:
        raise OutputError(f"{out}: cannot write there ({parent}: {e.strerror or e})") from None


def check_output(
    path: str | os.PathLike,
    written_by: str,
    inputs: Iterable[str | os.PathLike] = (),
    overwrite: bool = False,
    flag: str = "--overwrite",
) -> None:
    """Raise :class:`OutputError` unless ``path`` may receive the output of ``written_by`` (see the module
    docstring). ``flag`` is how the caller's users ask to overwrite (named in the messages)."""
    check_apart_from_inputs(path, inputs)
    out = Path(path).absolute()
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(p.name != MARKER for p in out.iterdir()):  # only a marker: an unfinished start
        marker = read_marker(out)
        if not overwrite:
            what = (
                f"written by {marker['written_by']} on {marker['created']}"
                if marker
                else "not written by this tool"
            )
            raise OutputError(
                f"{out}: folder exists and is not empty ({what}); pass {flag} to replace it or choose another folder"
            )
        if marker is None:
            raise OutputError(
                f"{out}: folder exists and was not written by this tool (no {MARKER}), so {flag} does not "
                "replace it; choose another folder or delete it yourself"
            )
        check_replaceable(out, marker, written_by, flag)
    check_writable(out)


def check_replaceable(out: Path, marker: dict, written_by: str, flag: str = "--overwrite") -> None:
    """Raise :class:`OutputError` unless ``written_by`` may replace the marked folder ``out``: it must have
    written it itself, and the folder may hold nothing else than what it writes there."""
    theirs = str(marker.get("written_by"))
    if theirs != written_by:
        raise OutputError(
            f"{out}: holds {kind_of(theirs)} (written by {theirs} on {marker.get('created')}); {written_by} "
            f"{flag} replaces only {kind_of(written_by)}. Choose another folder, or replace it with "
            f"{theirs} {flag}"
        )
    foreign = foreign_files(out, written_by)
    if foreign:
        shown = ", ".join(foreign[:8]) + (f" and {len(foreign) - 8} more" if len(foreign) > 8 else "")
        raise OutputError(
            f"{out}: holds files this tool did not write ({shown}); {flag} would delete them, so it replaces "
            "nothing: move them elsewhere first, or choose another folder"
        )


_SCRATCH: set[Path] = set()  # work folders this process made (scratch_dir), which remove_tree may delete


def scratch_dir(path: str | os.PathLike) -> Path:
    """Create the work folder ``path`` (it must not exist yet) and register it as this tool's own, so that
    :func:`remove_tree` may delete it later."""
    path = Path(path)
    path.mkdir(parents=True)
    _SCRATCH.add(path.absolute())
    return path


def remove_tree(path: str | os.PathLike) -> None:
    """The one place the library deletes a folder tree. Only what this tool made itself goes: a hidden
    temporary output, a replaced output or a partial start beside its target (names starting with ``.``),
    a folder registered by :func:`scratch_dir`, or a training run this process created (``created``, with
    its marker); anything else is an OutputError."""
    path = Path(path).absolute()
    if not path.exists():
        return
    ours = path.name.startswith(".") or path in _SCRATCH or any(p in _SCRATCH for p in path.parents)
    if not ours:
        raise OutputError(f"{path}: not a folder this tool made for its own work; it is not deleted")
    shutil.rmtree(path, ignore_errors=True)
    _SCRATCH.discard(path)


def remove_created_output(path: str | os.PathLike, written_by: str) -> None:
    """Delete an output folder that this process created (it carries ``written_by``'s marker and nothing
    beyond that command's layout): a training start undone."""
    path = Path(path).absolute()
    marker = read_marker(path)
    if marker is None or marker.get("written_by") != written_by or foreign_files(path, written_by):
        raise OutputError(f"{path}: holds more than this start wrote; it is left as it is")
    _SCRATCH.add(path)
    remove_tree(path)


def temporary_output(path: str | os.PathLike) -> Path:
    """A new hidden folder beside ``path`` to build the output in (removed by the caller on failure)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    _SCRATCH.add(tmp.absolute())
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)
    return tmp


def _count_files(folder: Path) -> int:
    return sum(len(files) for _, _, files in os.walk(folder))


def finish_output(tmp: Path, path: str | os.PathLike, written_by: str) -> Path:
    """Mark ``tmp`` and move it to ``path``; an existing ``path`` (checked by :func:`check_output`, marked)
    is replaced, with a log line saying what is removed."""
    path = Path(path)
    write_marker(tmp, written_by)
    old = None
    if path.exists():
        marker = read_marker(path)
        if path.is_dir() and any(path.iterdir()) and marker is None:  # appeared meanwhile, not ours
            raise OutputError(
                f"{path}: a folder not written by this tool appeared there; nothing was replaced"
            )
        if marker:
            logger.warning(
                "replacing %s (written by %s on %s, %d files)",
                path,
                marker["written_by"],
                marker["created"],
                _count_files(path),
            )
        old = path.with_name(f".{path.name}.{os.getpid()}.old")
        os.rename(path, old)
    os.rename(tmp, path)
    if old is not None:
        remove_tree(old)
    return path
