"""Checkpoints: weights, config, learned depth range, step, RNG, format version; atomic writes, safe loads."""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

import torch

from geometry.files import atomic_path
from hybrid.errors import CheckpointError

__all__ = [
    "FORMAT_VERSION",
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "load_state_strict",
    "prune_checkpoints",
    "file_sha256",
    "HALF_PRECISION",
    "float32_state",
]

FORMAT_VERSION = 1
# ``weights_dtype`` of a checkpoint whose learned parameters are stored as float16 (the shipped default
# weights, half the size); its buffers (batch-norm statistics, the depth range) stay float32.
HALF_PRECISION = "float16"


def save_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """Write ``payload`` (plus the format version) to ``path`` atomically: temp file in the same folder, then
    rename, so a crash never leaves a truncated checkpoint under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save({"format_version": FORMAT_VERSION, **payload}, tmp)
    return path


def load_checkpoint(
    path: str | os.PathLike, kind: str | None = None, map_location: str = "cpu", mmap: bool = False
) -> dict:
    """Load a checkpoint with ``weights_only=True``; check its format version and (when given) its ``kind``
    ("student" or "teacher"). ``mmap`` maps the tensors instead of reading them (to look at the metadata of a
    large file). Raises CheckpointError naming the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as e:  # noqa: BLE001 (torch raises many types for a bad file)
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or "format_version" not in ckpt or "model" not in ckpt:
        raise CheckpointError(f"{path}: not a checkpoint of this project (no format_version / model entries)")
    if ckpt["format_version"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format {ckpt['format_version']}, this version reads {FORMAT_VERSION}"
        )
    if kind is not None and ckpt.get("kind") != kind:
        raise CheckpointError(f"{path}: a {ckpt.get('kind')!r} checkpoint, expected a {kind!r} one")
    return ckpt


def load_state_strict(module: torch.nn.Module, state: dict, path: str | os.PathLike) -> None:
    """``load_state_dict(strict=True)`` with a message that names the file and the mismatching keys."""
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).splitlines()[:6]
        raise CheckpointError(
            f"{path}: weights do not fit this model (another architecture or config?): " + " ".join(first)
        ) from None


def prune_checkpoints(folder: str | os.PathLike, prefix: str, keep_last: int) -> None:
    """Delete all but the newest ``keep_last`` files named ``{prefix}-step{N}.pt`` in ``folder``."""
    pattern = re.compile(rf"^{re.escape(prefix)}-step(\d+)\.pt$")
    found = sorted(
        (int(m.group(1)), p) for p in Path(folder).glob(f"{prefix}-step*.pt") if (m := pattern.match(p.name))
    )
    for _, p in found[: max(0, len(found) - keep_last)]:
        p.unlink(missing_ok=True)


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes, as hex (how outputs name the weights they used)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def float32_state(ckpt: dict) -> dict:
    """The checkpoint's ``model`` state with every floating tensor as float32 (a float16 file is read back
    exactly: each float16 value is a float32 value)."""
    return {k: v.float() if v.is_floating_point() else v for k, v in ckpt["model"].items()}
