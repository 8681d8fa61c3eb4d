"""JSON in and out: plain values from numpy and paths, strict JSON (no NaN), written atomically."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from geometry.files import write_text_atomic

__all__ = ["to_json", "write_json", "append_json_line"]


def to_json(value: Any) -> Any:
    """Plain JSON values from numpy scalars / arrays, tuples and paths; non-finite floats become None."""
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write ``to_json(data)`` atomically (temp file + rename), indented, strict JSON (no NaN)."""
    return write_text_atomic(path, json.dumps(to_json(data), indent=2, allow_nan=False) + "\n")


def append_json_line(path: str | os.PathLike, data: dict) -> None:
    """Append one JSON object as a line (a ``.jsonl`` log)."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(to_json(data)) + "\n")
