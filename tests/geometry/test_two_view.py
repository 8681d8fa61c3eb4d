"""Tests for geometry.two_view: classical relative pose from DIS flow and the essential matrix."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from geometry.camera import pixel_grid
from geometry.synthetic import render_sequence
from geometry.trajectory import rotation_angle
from geometry.two_view import (
    TwoViewPose,
    fit_translation_length,
    fitted_priors,
    relative_pose,
    translation_parallax,
    with_translation_length,
)


def _angles(true: np.ndarray, est: np.ndarray) -> tuple[float, float]:
    rot = math.degrees(float(rotation_angle(true[:3, :3].T @ est[:3, :3])))
    a, b = true[:3, 3], est[:3, 3]
    return rot, math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


@pytest.mark.parametrize("scene", ["lumen", "surface"])
def test_recovers_rendered_motion_direction_and_rotation(scene):
    # The realistic default surface (smooth wet tissue, near-planar) passes the trust checks in 1 of 11
    # pairs, rightly; the textured variant tests the geometry.
    texture = "strong" if scene == "surface" else "endoscopic"
    seq = render_sequence(scene=scene, frames=24, size=(128, 96), seed=1000, texture=texture)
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


def test_translation_parallax_removes_the_rotation_and_keeps_the_translation():
    K = np.array([[100.0, 0, 64], [0, 100, 48], [0, 0, 1]])
    rng = np.random.default_rng(0)
    xy = rng.uniform([10, 10], [118, 86], (200, 2))
    depth = rng.uniform(20, 60, 200)
    X = depth[:, None] * (np.concatenate([xy, np.ones((200, 1))], 1) @ np.linalg.inv(K).T)
    angle = math.radians(3.0)
    R = np.array([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])

    def project(P):
        p = P @ K.T
        return p[:, :2] / p[:, 2:]

    b_from_a = np.eye(4)
    b_from_a[:3, :3] = R
    # A pure rotation moves every pixel about 5 px here, yet none of it is parallax
    rotated = TwoViewPose(
        b_from_a, True, 5.0, 1.0, xy.astype(np.float32), project(X @ R.T).astype(np.float32)
    )
    assert np.median(np.linalg.norm(rotated.points_b - xy, axis=1)) > 4
    assert translation_parallax(rotated, K) < 1e-3
    # With a sideways step t the parallax is the pixels the step adds to the rotation's flow, by hand
    t = np.array([1.5, 0.0, 0.0])
    moved = X @ R.T + t
    b_from_a[:3, 3] = t / np.linalg.norm(t)  # the estimate's unit direction: the parallax needs no length
    est = TwoViewPose(b_from_a, True, 5.0, 1.0, xy.astype(np.float32), project(moved).astype(np.float32))
    expected = np.median(np.linalg.norm(project(moved) - project(X @ R.T), axis=1))
    assert translation_parallax(est, K) == pytest.approx(expected, rel=1e-4) and expected > 2
    # A pause has no correspondences: its raw median flow stands for the parallax
    assert translation_parallax(TwoViewPose(np.eye(4), False, 0.3, 0.0), K) == 0.3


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


def _project(depth, b_from_a, K, points_a):
    """Exact pixels in b of points_a (B,N,2) with depth (B,1,H,W) sampled at integer pixels."""
    xs, ys = points_a[..., 0].long(), points_a[..., 1].long()
    d = torch.stack([depth[i, 0, ys[i], xs[i]] for i in range(depth.shape[0])])
    h = torch.cat([points_a, torch.ones_like(points_a[..., :1])], -1)
    X = d[..., None] * (h @ torch.linalg.inv(K).transpose(-1, -2))
    Y = X @ b_from_a[:, :3, :3].transpose(-1, -2) + b_from_a[:, None, :3, 3]
    p = Y @ K.transpose(-1, -2)
    return p[..., :2] / p[..., 2:]


@pytest.mark.parametrize("batch", [1, 3])
def test_translation_length_is_recovered_exactly_and_scales_with_depth(batch):
    g = torch.Generator().manual_seed(0)
    H, W = 24, 32
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]], dtype=torch.float64).expand(batch, 3, 3)
    depth = 20 + 30 * torch.rand(batch, 1, H, W, generator=g, dtype=torch.float64)
    angle = 0.05
    R = torch.tensor(
        [[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]],
        dtype=torch.float64,
    )
    b_from_a = torch.eye(4, dtype=torch.float64).repeat(batch, 1, 1)
    b_from_a[:, :3, :3] = R
    direction = torch.nn.functional.normalize(torch.randn(batch, 3, generator=g, dtype=torch.float64), dim=1)
    lengths = 0.5 + 3 * torch.rand(batch, generator=g, dtype=torch.float64)
    true = b_from_a.clone()
    true[:, :3, 3] = direction * lengths[:, None]
    points_a = pixel_grid(H, W, dtype=torch.float64).reshape(-1, 2)[::7].expand(batch, -1, 2).contiguous()
    points_b = _project(depth, true, K, points_a)
    unit = b_from_a.clone()
    unit[:, :3, 3] = direction
    fitted = fit_translation_length(depth, points_a, points_b, unit, K)
    torch.testing.assert_close(fitted, lengths, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(fit_translation_length(2 * depth, points_a, points_b, unit, K), 2 * lengths)
    # An outlier correspondence barely moves the robust fit; zero-weight padding is ignored.
    corrupted = points_b.clone()
    corrupted[:, 0] += 15.0
    torch.testing.assert_close(
        fit_translation_length(depth, points_a, corrupted, unit, K), lengths, rtol=2e-2, atol=0
    )
    weights = torch.ones(points_a.shape[:2], dtype=torch.float64)
    weights[:, 0] = 0
    torch.testing.assert_close(
        fit_translation_length(depth, points_a, corrupted, unit, K, weights=weights),
        lengths,
        rtol=1e-6,
        atol=1e-9,
    )


def test_fitted_priors_trust_only_valid_pairs_with_a_positive_length():
    H, W = 24, 32
    K = torch.tensor([[[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.full((1, 1, H, W), 20.0, dtype=torch.float64)
    true = torch.eye(4, dtype=torch.float64)[None].clone()
    true[0, 2, 3] = -2.0  # the source is 2 units ahead: points come closer
    points_a = pixel_grid(H, W, dtype=torch.float64).reshape(1, -1, 2)[:, ::5]
    points_b = _project(depth, true, K, points_a)
    points = torch.stack([points_a, points_b], 1)[:, None].expand(1, 3, 2, -1, 2)
    priors = torch.eye(4, dtype=torch.float64).repeat(1, 3, 1, 1)
    priors[0, :2, 2, 3] = -1.0  # right direction (length to fit)
    priors[0, 2, 2, 3] = 1.0  # opposite direction: the fit clamps to 0
    valid = torch.tensor([[True, False, True]])
    fitted, trusted = fitted_priors(depth, priors, valid, points, torch.ones(1, 3, points.shape[-2]), K)
    torch.testing.assert_close(fitted[0, 0], true[0])
    assert trusted.tolist() == [[True, False, False]]


def test_translation_length_of_rendered_pairs_with_the_true_depth():
    """The pose's own correspondences, the true depth and the estimated direction give the true length.

    Without motion blur: blur along the motion shortens the flow, and the length with it (median ratio 0.89
    with the default blur, 0.95 without)."""
    seq = render_sequence(scene="lumen", frames=24, size=(128, 96), seed=1000, motion_blur=0.0)
    T, K = seq.world_from_camera, torch.from_numpy(seq.K).float()[None]
    ratios = []
    for a in range(0, len(seq.images) - 3, 2):
        true = np.linalg.inv(T[a + 3]) @ T[a]
        est = relative_pose(seq.images[a], seq.images[a + 3], seq.K)
        if not est.ok:
            continue
        assert est.points_a.shape == est.points_b.shape and 16 <= len(est.points_a) <= 256
        fitted = fit_translation_length(
            torch.from_numpy(seq.depths[a])[None, None],
            torch.from_numpy(est.points_a)[None],
            torch.from_numpy(est.points_b)[None],
            torch.from_numpy(est.b_from_a).float()[None],
            K,
        )
        ratios.append(float(fitted) / np.linalg.norm(true[:3, 3]))
    assert len(ratios) >= 3
    assert abs(np.median(ratios) - 1) < 0.1 and max(abs(r - 1) for r in ratios) < 0.3, ratios


def test_translation_length_bad_inputs():
    depth, K, pose = torch.ones(1, 1, 8, 8), torch.eye(3)[None], torch.eye(4)[None]
    pts = torch.zeros(1, 4, 2)
    with pytest.raises(ValueError, match="B,1,H,W"):
        fit_translation_length(depth[0], pts, pts, pose, K)
    with pytest.raises(ValueError, match="B,N,2"):
        fit_translation_length(depth, pts, pts[:, :3], pose, K)
    with pytest.raises(ValueError, match="4,4"):
        fit_translation_length(depth, pts, pts, pose[:, :3], K)


def test_with_translation_length_keeps_rotation_and_direction():
    angle = 0.3
    pose = torch.eye(4).repeat(2, 3, 1, 1)
    pose[..., 0, 0] = pose[..., 1, 1] = math.cos(angle)
    pose[..., 0, 1], pose[..., 1, 0] = -math.sin(angle), math.sin(angle)
    pose[..., :3, 3] = torch.tensor([3.0, 0.0, -4.0])  # length 5
    pose[1, 2, :3, 3] = 0.0  # no translation: stays none
    length = torch.tensor([[2.0, 10.0, 0.5], [1.0, 1.0, 7.0]])
    out = with_translation_length(pose, length)
    torch.testing.assert_close(out[..., :3, :3], pose[..., :3, :3])
    torch.testing.assert_close(out[0, 0, :3, 3], torch.tensor([1.2, 0.0, -1.6]))
    torch.testing.assert_close(out[..., :2, 3].norm(dim=-1)[0], torch.tensor([1.2, 6.0, 0.3]))
    torch.testing.assert_close(out[1, 2, :3, 3], torch.zeros(3))
    torch.testing.assert_close(out[:, :2, :3, 3].norm(dim=-1), length[:, :2])
