"""Shared test fixtures. The real data of ``../shared`` (beside the repository; a user's clone lacks it) is
found here and nowhere else: tests that need it take the ``sinus_dir`` fixture and are skipped without it.
``ENDO_LPM_SHARED`` overrides the location."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_location() -> Path:
    """Where ``shared/`` is looked for: ``$ENDO_LPM_SHARED``, else beside the repository."""
    return Path(os.environ.get("ENDO_LPM_SHARED", REPO.parent / "shared"))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    path = shared_location()
    if not path.is_dir():
        pytest.skip(f"{path} is not present (the project's shared data lies beside the repository)")
    return path


@pytest.fixture(scope="session")
def sinus_dir(shared_dir: Path) -> Path:
    """The real sinus SfM sequence (35 frames, GPL-3.0, research use only)."""
    path = shared_dir / "data" / "sinus-liu-seg13"
    if not path.is_dir():
        pytest.skip(f"{path} is not present")
    return path


def save_smoke_checkpoints(folder: Path, step: int = 0, seed: int = 0) -> tuple[Path, Path]:
    """``folder/student.pt`` and ``folder/teacher.pt``: freshly initialised smoke-preset networks saved as
    ``hybrid.train`` saves them (kind, step, config, weights, the student's depth range)."""
    import torch

    from hybrid.checkpoint import save_checkpoint
    from hybrid.config import config_to_dict, make_config
    from hybrid.models import build_student, build_teacher

    cfg = make_config("smoke")
    torch.manual_seed(seed)
    student, teacher = build_student(cfg), build_teacher(cfg)
    r = student.depth_net.cost_volume.depth_range
    common = {"config": config_to_dict(cfg), "step": step, "stage": "", "epoch": 0}
    payload = {
        "kind": "student",
        "model": student.state_dict(),
        "depth_range": [float(r.d_min), float(r.d_max)],
    }
    s = save_checkpoint(Path(folder) / "student.pt", {**payload, **common})
    t = save_checkpoint(
        Path(folder) / "teacher.pt", {"kind": "teacher", "model": teacher.state_dict(), **common}
    )
    return s, t
