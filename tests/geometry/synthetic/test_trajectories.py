"""Camera trajectories: smooth, with pauses of exactly zero motion."""

import numpy as np
import pytest

from geometry.synthetic import speed_profile


def _motion(poses):
    """Per-step translation (mm) and rotation (degrees) between consecutive poses."""
    rel = np.linalg.inv(poses[1:]) @ poses[:-1]
    trans = np.linalg.norm(rel[:, :3, 3], axis=1)
    cos = np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)
    return trans, np.degrees(np.arccos(cos))


@pytest.mark.parametrize("family", ["lumen", "surface"])
def test_trajectory_is_smooth_with_pauses(family, request):
    seq = request.getfixturevalue(f"{family}_seq")
    trans, rot = _motion(seq.world_from_camera)
    paused = (trans < 1e-6) & (rot < 1e-4)
    assert paused.sum() >= 2 and (trans > 0.5).sum() >= 8
    assert trans.max() < 5.0 and rot.max() < 5.0  # a few mm and degrees per frame at most
    # Smooth: speed changes little from one step to the next (no jumps).
    assert np.abs(np.diff(trans)).max() < 1.5


def test_speed_profile_pauses_are_exact():
    rng = np.random.default_rng(0)
    steps = speed_profile(rng, 200, 2.0)
    zero = steps == 0
    assert zero[:20].any()  # the first pause comes early
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, zero.astype(int), 0])))[::2]
    assert runs.min() >= 2
    assert steps.max() < 2.0 * 1.26
