"""Tests for geometry.two_view: classical relative pose from DIS flow and the essential matrix."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geometry.trajectory import rotation_angle
from geometry.two_view import relative_pose
from hybrid.synth import render_sequence


def _angles(true: np.ndarray, est: np.ndarray) -> tuple[float, float]:
    rot = math.degrees(float(rotation_angle(true[:3, :3].T @ est[:3, :3])))
    a, b = true[:3, 3], est[:3, 3]
    return rot, math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


@pytest.mark.parametrize("scene", ["lumen", "surface"])
def test_recovers_rendered_motion_direction_and_rotation(scene):
    seq = render_sequence(scene=scene, frames=24, size=(128, 96), seed=1000)
    T = seq.world_from_camera
    rot_errors, dir_errors = [], []
    for a in range(len(seq.images) - 3):
        true = np.linalg.inv(T[a + 3]) @ T[a]  # b_from_a
        if np.linalg.norm(true[:3, 3]) < 1.0:
            continue
        est = relative_pose(seq.images[a], seq.images[a + 3], seq.K)
        assert est.b_from_a.shape == (4, 4)
        length = np.linalg.norm(est.b_from_a[:3, 3])
        assert abs(length - 1.0) < 1e-9 or (not est.ok and np.array_equal(est.b_from_a, np.eye(4)))
        if est.ok:
            r, d = _angles(true, est.b_from_a)
            rot_errors.append(r)
            dir_errors.append(d)
    assert len(dir_errors) >= 2  # near-planar surface views are (rightly) not trusted
    # A random direction is 90 degrees off on average; the true rotation here is a few degrees.
    assert np.median(dir_errors) < 20 and np.mean(rot_errors) < 2.5, (dir_errors, rot_errors)


def test_a_still_camera_is_not_trusted():
    seq = render_sequence(scene="surface", frames=2, size=(128, 96), seed=3)
    est = relative_pose(seq.images[0], seq.images[0], seq.K)
    assert not est.ok and est.median_flow < 1e-3
    np.testing.assert_array_equal(est.b_from_a, np.eye(4))


def test_direction_convention_is_b_from_a():
    """Swapping the frames flips the translation direction (b_from_a vs a_from_b)."""
    seq = render_sequence(scene="lumen", frames=8, size=(128, 96), seed=1000)
    T = seq.world_from_camera
    checked = 0
    for a in range(5):
        b = a + 3
        if np.linalg.norm((np.linalg.inv(T[b]) @ T[a])[:3, 3]) < 1.0:
            continue
        forward = relative_pose(seq.images[a], seq.images[b], seq.K)
        backward = relative_pose(seq.images[b], seq.images[a], seq.K)
        if not (forward.ok and backward.ok):
            continue
        checked += 1
        # t_ab = -R_ab t_ba for exact inverses; the estimates agree to within the flow's noise.
        expected = -forward.b_from_a[:3, :3] @ backward.b_from_a[:3, 3]
        assert forward.b_from_a[:3, 3] @ expected > 0.8
    assert checked >= 1


def test_bad_inputs():
    img = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(ValueError, match="differ"):
        relative_pose(img, np.zeros((16, 32, 3), np.uint8), np.eye(3))
    with pytest.raises(ValueError, match="3,3"):
        relative_pose(img, img, np.eye(4))
    with pytest.raises(ValueError, match="H,W,3"):
        relative_pose(img[..., 0], img[..., 0], np.eye(3))
