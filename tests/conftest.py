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
