"""Tests for learning.patchmatch: self-correlation, offsets, support domains and the patch photometric loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from geometry.camera import inverse_se3, pose_from_axis_angle
from geometry.warp import near_light_gain, warp_image
from learning.patchmatch import (
    FIXED_PATTERN,
    LearnablePatchmatch,
    OffsetGenerator,
    patch_photometric_loss,
    self_correlation,
    support_pixels,
)

torch.set_num_threads(1)


# ----------------------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------------------
def _intrinsics(B: int, f: float, H: int, W: int, dtype=torch.float64) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


def _pose(rot, trans, dtype=torch.float64) -> torch.Tensor:
    return pose_from_axis_angle(torch.tensor([rot], dtype=dtype), torch.tensor([trans], dtype=dtype))[0]


def _bilinear(img: np.ndarray, x: float, y: float) -> np.ndarray:
    """Bilinear sample of C,H,W at (x, y) with border clamping (grid_sample align_corners=True, border)."""
    _, H, W = img.shape
    x = min(max(x, 0.0), W - 1.0)
    y = min(max(y, 0.0), H - 1.0)
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    x1, y1 = min(x0 + 1, W - 1), min(y0 + 1, H - 1)
    wx, wy = x - x0, y - y0
    return (
        img[:, y0, x0] * (1 - wx) * (1 - wy)
        + img[:, y0, x1] * wx * (1 - wy)
        + img[:, y1, x0] * (1 - wx) * wy
        + img[:, y1, x1] * wx * wy
    )


def _ssim_1d(a: np.ndarray, c: np.ndarray) -> float:
    """SSIM of two sample vectors (population statistics, C1 = 0.01^2, C2 = 0.03^2)."""
    mu_a, mu_c = a.mean(), c.mean()
    var_a, var_c = ((a - mu_a) ** 2).mean(), ((c - mu_c) ** 2).mean()
    cov = ((a - mu_a) * (c - mu_c)).mean()
    c1, c2 = 0.01**2, 0.03**2
    return (2 * mu_a * mu_c + c1) * (2 * cov + c2) / ((mu_a**2 + mu_c**2 + c1) * (var_a + var_c + c2))


def _hand_patch_loss(target, sources, depth, poses, K, keypoints, valid, stride=2, projection="centre"):
    """Loop-based reference of the patch loss with the fixed pattern (numpy float64).

    "centre": element k projects the keypoint with the k-th support depth; its error is SSIM over the 3x3
    pixel windows around the keypoint (target) and the projection (source), and L1 between the centres.
    "support": P2Net, every support pixel projected with the keypoint's depth, one SSIM over the 9 samples.
    """
    target, sources, depth = target.numpy(), sources.numpy(), depth.numpy()
    poses, K, keypoints, valid = poses.numpy(), K.numpy(), keypoints.numpy(), valid.numpy()
    B, S, _, H, W = sources.shape
    N = keypoints.shape[1]
    grid = [(0, 0), (-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)]
    per_kp = np.zeros((B, N))
    total, count = 0.0, 0
    for b in range(B):
        Kinv = np.linalg.inv(K[b])
        for n in range(N):
            if not valid[b, n]:
                continue
            px, py = keypoints[b, n]
            support = [(px + stride * gx, py + stride * gy) for gx, gy in grid]
            depths = [float(_bilinear(depth[b], qx, qy)[0]) for qx, qy in support]
            best = math.inf
            for s in range(S):
                R, t = poses[b, s, :3, :3], poses[b, s, :3, 3]
                tgt_vals, projections, inside = [], [], True
                for k in range(9):
                    if projection == "centre":
                        pix, d = (px, py), depths[k]
                        tgt_vals.append(_bilinear(target[b], px, py))
                    else:
                        pix, d = support[k], depths[0]
                        tgt_vals.append(_bilinear(target[b], *support[k]))
                    X = d * (Kinv @ np.array([pix[0], pix[1], 1.0]))
                    u = K[b] @ (R @ X + t)
                    x, y = u[0] / u[2], u[1] / u[2]
                    inside &= u[2] > 0 and 0 <= x <= W - 1 and 0 <= y <= H - 1
                    projections.append((x, y))
                if not inside:
                    continue
                a = np.stack(tgt_vals, 1)  # 3,9
                c = np.stack([_bilinear(sources[b, s], x, y) for x, y in projections], 1)
                l1 = np.abs(a - c).mean()
                if projection == "centre":
                    tw = np.stack([_bilinear(target[b], px + gx, py + gy) for gx, gy in grid], 1)  # 3,9
                    dssim = 0.0
                    for x, y in projections:
                        sw = np.stack([_bilinear(sources[b, s], x + gx, y + gy) for gx, gy in grid], 1)
                        for ch in range(3):
                            dssim += min(max((1 - _ssim_1d(tw[ch], sw[ch])) / 2, 0.0), 1.0) / 27
                else:
                    dssim = sum(min(max((1 - _ssim_1d(a[ch], c[ch])) / 2, 0.0), 1.0) for ch in range(3)) / 3
                best = min(best, 0.85 * dssim + 0.15 * l1)
            if best < math.inf:
                per_kp[b, n] = best
                total += best
                count += 1
    return total / max(count, 1), per_kp


@pytest.fixture
def tiny_scene():
    """2 images, 2 sources, 16x12 random images and depth, 2 keypoints (the second of image 1 invalid)."""
    g = torch.Generator().manual_seed(0)
    B, S, H, W = 2, 2, 12, 16
    target = torch.rand(B, 3, H, W, generator=g, dtype=torch.float64)
    sources = torch.rand(B, S, 3, H, W, generator=g, dtype=torch.float64)
    depth = 40 + 20 * torch.rand(B, 1, H, W, generator=g, dtype=torch.float64)
    K = _intrinsics(B, 14.0, H, W)
    poses = torch.stack(
        [
            torch.stack(
                [_pose((0.02, -0.01, 0.01), (1.5, -0.8, 0.5)), _pose((-0.01, 0.02, 0.0), (-1.2, 0.6, -0.4))]
            ),
            torch.stack(
                [_pose((0.0, 0.01, -0.02), (0.9, 1.1, 0.3)), _pose((0.01, 0.0, 0.01), (-2.0, -0.5, 0.6))]
            ),
        ]
    )
    keypoints = torch.tensor([[[5.0, 4.0], [10.0, 7.0]], [[6.0, 5.0], [9.0, 6.0]]], dtype=torch.float64)
    valid = torch.tensor([[True, True], [True, False]])
    return target, sources, depth, poses, K, keypoints, valid


def _textured_plane_scene(H=48, W=48, z0=50.0):
    """A source with a smooth analytic texture; the target is its exact warp through a fronto-parallel plane."""
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    chans = [
        0.5
        + 0.2 * torch.sin(2 * math.pi * xs / 9 + ph)
        + 0.15 * torch.cos(2 * math.pi * ys / 7 - ph)
        + 0.1 * torch.sin(2 * math.pi * (xs + ys) / 13 + 2 * ph)
        for ph in (0.0, 0.7, 1.9)
    ]
    source = torch.stack(chans).unsqueeze(0).clamp(0, 1)  # 1,3,H,W
    K = _intrinsics(1, 40.0, H, W)
    src_from_tgt = _pose((0.01, -0.015, 0.005), (4.0, -3.0, 1.0)).unsqueeze(0)
    depth = torch.full((1, 1, H, W), z0, dtype=torch.float64)
    target, _ = warp_image(source, depth, src_from_tgt, K)
    keypoints = torch.tensor([[[16.0, 18.0], [30.0, 25.0], [22.0, 31.0], [27.0, 15.0]]], dtype=torch.float64)
    valid = torch.ones(1, keypoints.shape[1], dtype=torch.bool)
    return target, source, depth, src_from_tgt, K, keypoints, valid


# ----------------------------------------------------------------------------------------------------------
# Fixed pattern, self-correlation, offsets, support pixels
# ----------------------------------------------------------------------------------------------------------
def test_fixed_pattern_is_centre_then_stride2_ring():
    assert FIXED_PATTERN.shape == (9, 2)
    assert FIXED_PATTERN[0].tolist() == [0.0, 0.0]
    ring = {tuple(v) for v in FIXED_PATTERN[1:].tolist()}
    assert ring == {(dx, dy) for dx in (-2.0, 0.0, 2.0) for dy in (-2.0, 0.0, 2.0)} - {(0.0, 0.0)}


def _naive_self_correlation(feat: torch.Tensor, window: int) -> torch.Tensor:
    B, C, H, W = feat.shape
    r = window // 2
    out = torch.zeros(B, window * window, H, W, dtype=feat.dtype)
    for b in range(B):
        for y in range(H):
            for x in range(W):
                for dy in range(-r, r + 1):
                    for dx in range(-r, r + 1):
                        if 0 <= y + dy < H and 0 <= x + dx < W:
                            out[b, (dy + r) * window + dx + r, y, x] = (
                                feat[b, :, y, x] @ feat[b, :, y + dy, x + dx] / C
                            )
    return out


@pytest.mark.parametrize("window", [3, 9])
def test_self_correlation_matches_loops(window):
    feat = torch.randn(2, 3, 5, 6, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    vol = self_correlation(feat, window)
    assert vol.shape == (2, window * window, 5, 6)
    torch.testing.assert_close(vol, _naive_self_correlation(feat, window))


def test_self_correlation_cosine_centre_is_one_and_bounded():
    feat = torch.randn(1, 4, 6, 7, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    vol = self_correlation(feat, 5, normalize="cosine")
    torch.testing.assert_close(vol[:, 12], torch.ones(1, 6, 7, dtype=torch.float64))
    assert vol.abs().max() <= 1 + 1e-12
    # A shift of the features by one pixel shows up as a perfect match at that offset.
    base = torch.randn(1, 4, 1, 8, dtype=torch.float64).expand(1, 4, 6, 8).clone()  # constant along y
    vol = self_correlation(base, 3, normalize="cosine")
    torch.testing.assert_close(vol[:, 1, 1:], torch.ones(1, 5, 8, dtype=torch.float64))  # (dx, dy) = (0, -1)


@pytest.mark.parametrize("normalize", ["channels", "cosine"])
def test_self_correlation_gradcheck(normalize):
    feat = torch.randn(1, 2, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: self_correlation(f, 3, normalize), (feat,))


def test_self_correlation_rejects_even_window():
    with pytest.raises(ValueError, match="odd"):
        self_correlation(torch.zeros(1, 2, 4, 4), 8)


def test_offset_generator_starts_at_zero():
    gen = OffsetGenerator(81, 32)
    out = gen(torch.randn(2, 81, 7, 9))
    assert out.shape == (2, 16, 7, 9)
    assert torch.count_nonzero(out) == 0


def test_support_pixels_fixed_and_offsets():
    kp = torch.tensor([[[5.0, 4.0], [7.25, 3.5]]])
    fixed = support_pixels(kp, None, stride=2)
    torch.testing.assert_close(fixed, kp.unsqueeze(2) + FIXED_PATTERN)
    torch.testing.assert_close(support_pixels(kp, None, stride=3)[0, 0, 1], torch.tensor([2.0, 1.0]))

    # Channel 2i / 2i+1 are (dx, dy) of neighbour i; the centre never moves.
    H, W = 8, 12
    offsets = torch.zeros(1, 16, H, W)
    for i in range(8):
        offsets[:, 2 * i] = i + 1
        offsets[:, 2 * i + 1] = -(i + 1)
    sup = support_pixels(kp, offsets)
    expected_residual = torch.tensor([[i + 1.0, -(i + 1.0)] for i in range(8)])
    torch.testing.assert_close(sup[0, :, 1:] - fixed[0, :, 1:], expected_residual.expand(2, 8, 2))
    torch.testing.assert_close(sup[:, :, 0], kp)

    # A linear offset field sampled at a sub-pixel keypoint gives the field's value there (bilinear).
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij"
    )
    offsets = (0.1 * xs - 0.2 * ys).expand(1, 16, H, W).clone()
    sup = support_pixels(kp, offsets)
    value = 0.1 * 7.25 - 0.2 * 3.5
    torch.testing.assert_close(sup[0, 1, 1:] - fixed[0, 1, 1:], torch.full((8, 2), value))


@pytest.mark.parametrize("B", [1, 2])
def test_module_shapes_and_fixed_mode(B):
    H, W, N = 10, 12, 5
    feat = torch.randn(B, 16, H, W)
    kp = torch.rand(B, N, 2) * torch.tensor([W - 1.0, H - 1.0])
    lpm = LearnablePatchmatch(feat_channels=16, window=9, stride=2, learnable=True)
    assert lpm.predict_offsets(feat).shape == (B, 16, H, W)
    sup = lpm(feat, kp)
    assert sup.shape == (B, N, 9, 2)
    torch.testing.assert_close(sup, support_pixels(kp, None))  # zero-initialised last layer

    fixed = LearnablePatchmatch(learnable=False)
    assert sum(p.numel() for p in fixed.parameters()) == 0
    torch.testing.assert_close(fixed(feat, kp), support_pixels(kp, None))
    with pytest.raises(ValueError, match="penultimate"):
        lpm(torch.randn(B, 8, H, W), kp)

    both = LearnablePatchmatch(feat_channels=16, concat_features=True)
    assert both.offset_generator.conv1.in_channels == 81 + 16
    assert both(feat, kp).shape == (B, N, 9, 2)


# ----------------------------------------------------------------------------------------------------------
# Patch photometric loss
# ----------------------------------------------------------------------------------------------------------
def test_loss_at_init_equals_hand_computed_fixed_pattern(tiny_scene):
    target, sources, depth, poses, K, kp, valid = tiny_scene
    torch.manual_seed(3)
    lpm = LearnablePatchmatch(feat_channels=16).double()
    feat = torch.randn(2, 16, 12, 16, dtype=torch.float64)
    support = lpm(feat, kp)
    loss, per_kp = patch_photometric_loss(target, sources, depth, poses, K, kp, valid, support)
    ref_loss, ref_per_kp = _hand_patch_loss(target, sources, depth, poses, K, kp, valid)
    assert per_kp.shape == (2, 2)
    torch.testing.assert_close(per_kp, torch.from_numpy(ref_per_kp), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(loss, torch.tensor(ref_loss, dtype=torch.float64), rtol=1e-10, atol=1e-12)
    assert ref_loss > 0.05  # random images: a real, non-trivial value was compared


def test_support_projection_matches_hand_computation(tiny_scene):
    target, sources, depth, poses, K, kp, valid = tiny_scene
    support = support_pixels(kp, None)
    loss, per_kp = patch_photometric_loss(
        target, sources, depth, poses, K, kp, valid, support, projection="support"
    )
    ref_loss, ref_per_kp = _hand_patch_loss(target, sources, depth, poses, K, kp, valid, projection="support")
    torch.testing.assert_close(per_kp, torch.from_numpy(ref_per_kp), rtol=1e-10, atol=1e-12)
    centre_loss, _ = patch_photometric_loss(target, sources, depth, poses, K, kp, valid, support)
    assert not torch.isclose(loss, centre_loss)  # the two readings really differ


def test_gradients_reach_offsets_and_last_layer(tiny_scene):
    target, sources, depth, poses, K, kp, valid = tiny_scene
    torch.manual_seed(4)
    lpm = LearnablePatchmatch(feat_channels=16).double()
    feat = torch.randn(2, 16, 12, 16, dtype=torch.float64, requires_grad=True)
    depth = depth.clone().requires_grad_(True)
    offsets = lpm.predict_offsets(feat)
    offsets.retain_grad()
    support = support_pixels(kp, offsets)
    loss, _ = patch_photometric_loss(target, sources, depth, poses, K, kp, valid, support)
    loss.backward()
    gen = lpm.offset_generator
    # The loss moves the offsets and the zero-initialised last layer ...
    assert offsets.grad.abs().sum() > 0
    assert gen.conv2.weight.grad.abs().sum() > 0 and gen.conv2.bias.grad.abs().sum() > 0
    # ... but not yet the first layer or the features: the zero weights behind them block the chain rule.
    assert torch.count_nonzero(gen.conv1.weight.grad) == 0
    assert torch.count_nonzero(feat.grad) == 0
    # Offsets only get gradient where valid keypoints sample them (integer keypoints: exactly those pixels).
    touched = offsets.grad.abs().sum(1) > 0  # B,H,W
    assert touched[0, 4, 5] and touched[0, 7, 10] and touched[1, 5, 6]
    assert touched.sum() == 3  # the invalid keypoint (1, 1) at (9, 6) adds nothing
    assert depth.grad.abs().sum() > 0

    # After one step on the last layer the first layer receives gradient as well.
    with torch.no_grad():
        gen.conv2.weight -= 0.1 * gen.conv2.weight.grad
    lpm.zero_grad()
    support = lpm(feat, kp)
    patch_photometric_loss(target, sources, depth, poses, K, kp, valid, support)[0].backward()
    assert gen.conv1.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("projection", ["centre", "support"])
def test_loss_vanishes_for_exact_warp_and_grows_with_wrong_depth(projection):
    target, source, depth, pose, K, kp, valid = _textured_plane_scene()
    support = support_pixels(kp, None)
    args = (source.unsqueeze(1), depth, pose.unsqueeze(1), K, kp, valid, support)
    loss_true, per_kp = patch_photometric_loss(target, *args, projection=projection)
    # "centre" takes SSIM over unwarped 3x3 pixel windows: an exact warp leaves ~1e-4, not 0.
    assert per_kp.shape == (1, 4) and loss_true < (3e-4 if projection == "centre" else 1e-9)
    for factor in (0.8, 1.3):
        wrong = (source.unsqueeze(1), depth * factor, *args[2:])
        loss_wrong, _ = patch_photometric_loss(target, *wrong, projection=projection)
        assert loss_wrong > 0.01


@pytest.mark.parametrize("projection", ["centre", "support"])
def test_light_falloff_matches_a_target_lit_from_its_own_camera(projection):
    # The target is the source warped and scaled by the near-light gain, as a camera carrying its own light
    # sees it: the loss with the same exponent vanishes (as without light, test above), without it it does not.
    target, source, depth, pose, K, kp, valid = _textured_plane_scene()
    pose = pose.clone()
    pose[:, 2, 3] = -6.0  # the source camera 6 mm nearer the plane: its image is brighter
    unlit_target, _ = warp_image(source, depth, pose, K)
    target = unlit_target * near_light_gain(depth, pose, K, 1.1)
    support = support_pixels(kp, None)
    args = (source.unsqueeze(1), depth, pose.unsqueeze(1), K, kp, valid, support)
    lit, _ = patch_photometric_loss(target, *args, projection=projection, light_falloff=1.1)
    unlit, _ = patch_photometric_loss(target, *args, projection=projection)
    # "centre" compares unwarped 3x3 windows, which the 12% change of scale leaves a little apart even
    # without light: the gain must bring the loss back to that geometric residual.
    geometric, _ = patch_photometric_loss(unlit_target, *args, projection=projection)
    assert lit < (3e-4 + 1.05 * geometric if projection == "centre" else 1e-9)
    assert unlit > 4 * lit and unlit > 0.01


def test_frame_masks_drop_keypoints_and_sources_as_the_field_of_view_does(tiny_scene):
    target, sources, depth, poses, K, kp, valid = tiny_scene
    support = support_pixels(kp, None)
    args = (target, sources, depth, poses, K, kp, valid, support)
    _, per, counted = patch_photometric_loss(*args, return_counted=True)
    ones = torch.ones_like(target[:, :1])
    # all usable: nothing changes
    _, same, same_counted = patch_photometric_loss(
        *args, target_mask=ones, source_masks=ones[:, None].repeat(1, 2, 1, 1, 1), return_counted=True
    )
    assert torch.equal(same_counted, counted) and torch.allclose(same, per)
    # a target highlight on the first keypoint of image 0 removes it, and only it
    hole = ones.clone()
    hole[0, 0, 4, 5] = 0
    assert counted[0, 0]
    _, _, c = patch_photometric_loss(*args, target_mask=hole, return_counted=True)
    assert not c[0, 0] and torch.equal(c[1], counted[1]) and torch.equal(c[0, 1:], counted[0, 1:])
    # an unusable source everywhere leaves the other source: the per-keypoint minimum is its error
    src = ones[:, None].repeat(1, 2, 1, 1, 1)
    src[:, 0] = 0
    _, only_second, c = patch_photometric_loss(*args, source_masks=src, return_counted=True)
    _, second = patch_photometric_loss(target, sources[:, 1:], depth, poses[:, 1:], K, kp, valid, support)
    assert torch.allclose(only_second[c], second[c])
    with pytest.raises(ValueError, match="source_masks"):
        patch_photometric_loss(*args, source_masks=ones)


def test_centre_reading_supervises_support_depths():
    """Corrupting one support pixel's depth raises the paper's loss; P2Net's reading only sees the centre."""
    target, source, depth, pose, K, kp, valid = _textured_plane_scene()
    support = support_pixels(kp, None)
    bad = depth.clone()
    x, y = (kp[0, 0] + FIXED_PATTERN[3].double()).long().tolist()
    bad[0, 0, y, x] *= 1.3
    args = (source.unsqueeze(1), bad, pose.unsqueeze(1), K, kp, valid, support)
    _, centre = patch_photometric_loss(target, *args, projection="centre")
    _, p2net = patch_photometric_loss(target, *args, projection="support")
    _, clean = patch_photometric_loss(target, source.unsqueeze(1), depth, *args[2:], projection="centre")
    assert centre[0, 0] > clean[0, 0] + 1e-3
    torch.testing.assert_close(centre[0, 1:], clean[0, 1:])
    assert p2net.max() < 1e-9


def test_minimum_over_sources_per_keypoint():
    target, source, depth, pose, K, kp, valid = _textured_plane_scene()
    support = support_pixels(kp, None)
    # Occlude keypoint 0's footprint in source A and keypoint 1's in source B (same camera, both t-1/t+1).
    occluded_a, occluded_b = source.clone(), source.clone()
    occluded_a[..., 10:28, 14:30] = 0.1
    occluded_b[..., 18:36, 29:44] = 0.9

    def run(srcs):
        S = srcs.shape[1]
        return patch_photometric_loss(
            target, srcs, depth, pose.unsqueeze(1).expand(1, S, 4, 4), K, kp, valid, support
        )

    loss_a, per_a = run(occluded_a.unsqueeze(1))
    loss_b, per_b = run(occluded_b.unsqueeze(1))
    loss_ab, per_ab = run(torch.stack([occluded_a, occluded_b], 1))
    loss_ba, per_ba = run(torch.stack([occluded_b, occluded_a], 1))
    assert per_a[0, 0] > 0.05 and per_b[0, 1] > 0.05
    torch.testing.assert_close(per_ab, torch.minimum(per_a, per_b))
    torch.testing.assert_close(per_ab, per_ba)
    # Each keypoint is clear in one source; the windowed SSIM of an exact warp is ~1e-4, not 0 (the 3x3
    # windows are not warped).
    assert loss_ab < 3e-4 < 0.05 < min(loss_a, loss_b)


def test_out_of_view_source_is_ignored_and_unseen_keypoint_dropped(tiny_scene):
    target, sources, depth, poses, K, kp, valid = tiny_scene
    support = support_pixels(kp, None)
    far = poses.clone()
    far[:, 0, 0, 3] = 200.0  # source 0 looks far to the side: every projection leaves its image
    loss, per_kp = patch_photometric_loss(target, sources, depth, far, K, kp, valid, support)
    loss1, per_kp1 = patch_photometric_loss(target, sources[:, 1:], depth, far[:, 1:], K, kp, valid, support)
    torch.testing.assert_close(per_kp, per_kp1)
    torch.testing.assert_close(loss, loss1)
    far[:, 1, 0, 3] = 200.0
    loss, per_kp = patch_photometric_loss(target, sources, depth, far, K, kp, valid, support)
    assert loss == 0 and torch.count_nonzero(per_kp) == 0


def test_invalid_keypoints_do_not_affect_the_loss(tiny_scene):
    target, sources, depth, poses, K, kp, valid = tiny_scene
    depth = depth.clone().requires_grad_(True)
    loss_ref, per_ref = patch_photometric_loss(
        target, sources, depth, poses, K, kp, valid, support_pixels(kp, None)
    )
    (grad_ref,) = torch.autograd.grad(loss_ref, depth)
    # Padding keypoints with garbage coordinates (NaN, far outside) and garbage support pixels.
    junk = torch.tensor(
        [[[float("nan"), 3.0], [-50.0, 400.0]], [[1e6, -1e6], [2.0, 2.0]]], dtype=torch.float64
    )
    kp2 = torch.cat([kp, junk], 1)
    valid2 = torch.cat([valid, torch.zeros(2, 2, dtype=torch.bool)], 1)
    support2 = support_pixels(kp2, None)
    support2[:, 2:] = float("nan")
    loss, per_kp = patch_photometric_loss(target, sources, depth, poses, K, kp2, valid2, support2)
    (grad,) = torch.autograd.grad(loss, depth)
    torch.testing.assert_close(loss, loss_ref)
    torch.testing.assert_close(per_kp[:, :2], per_ref)
    assert torch.count_nonzero(per_kp[:, 2:]) == 0 and per_ref[1, 1] == 0
    torch.testing.assert_close(grad, grad_ref)
    # The mean is over valid keypoints only: 3 of them here.
    torch.testing.assert_close(loss_ref, per_ref.sum() / 3)


def test_image_mask_drops_keypoints_outside_the_field_of_view(tiny_scene):
    target, sources, depth, poses, K, kp, valid = tiny_scene
    support = support_pixels(kp, None)
    _, per_ref = patch_photometric_loss(target, sources, depth, poses, K, kp, valid, support)
    mask = torch.ones(2, 1, 12, 16, dtype=torch.float64)
    ones = mask.clone()
    mask[0, :, :, 12:] = 0  # the support of keypoint (0, 1) at x = 10 reaches x = 12
    loss, per_kp = patch_photometric_loss(
        target, sources, depth, poses, K, kp, valid, support, image_mask=mask
    )
    assert per_kp[0, 1] == 0 and per_ref[0, 1] > 0
    torch.testing.assert_close(per_kp[:, 0], per_ref[:, 0])
    torch.testing.assert_close(loss, (per_ref[0, 0] + per_ref[1, 0]) / 2)
    _, per_ones = patch_photometric_loss(
        target, sources, depth, poses, K, kp, valid, support, image_mask=ones
    )
    torch.testing.assert_close(per_ones, per_ref)


@pytest.mark.parametrize("B", [1, 2])
def test_loss_shapes_over_batch_sizes_float32(B):
    H, W, N, S = 16, 20, 6, 2
    g = torch.Generator().manual_seed(5)
    target = torch.rand(B, 3, H, W, generator=g)
    sources = torch.rand(B, S, 3, H, W, generator=g)
    depth = 50 + torch.rand(B, 1, H, W, generator=g)
    poses = _pose((0.01, 0.0, 0.0), (1.0, 0.0, 0.0), torch.float32).expand(B, S, 4, 4)
    K = _intrinsics(B, 20.0, H, W, torch.float32)
    kp = 4 + torch.rand(B, N, 2, generator=g) * torch.tensor([W - 9.0, H - 9.0])
    valid = torch.ones(B, N, dtype=torch.bool)
    lpm = LearnablePatchmatch()
    support = lpm(torch.randn(B, 16, H, W), kp)
    loss, per_kp = patch_photometric_loss(target, sources, depth, poses, K, kp, valid, support)
    assert loss.ndim == 0 and per_kp.shape == (B, N) and torch.isfinite(loss)
    assert (per_kp > 0).all()


def test_loss_shape_errors(tiny_scene):
    target, sources, depth, poses, K, kp, valid = tiny_scene
    support = support_pixels(kp, None)
    with pytest.raises(ValueError, match="support_xy"):
        patch_photometric_loss(target, sources, depth, poses, K, kp, valid, support[:, :, :8])
    with pytest.raises(ValueError, match="src_from_tgt"):
        patch_photometric_loss(target, sources, depth, poses[:, :1], K, kp, valid, support)
    with pytest.raises(ValueError, match="keypoints_valid"):
        patch_photometric_loss(target, sources, depth, poses, K, kp, valid[:, :1], support)
    with pytest.raises(ValueError, match="projection"):
        patch_photometric_loss(target, sources, depth, poses, K, kp, valid, support, projection="plane")


def test_pose_direction_matters():
    """The loss reads src_from_tgt (target camera -> source camera): the inverse pose is not a match."""
    target, source, depth, pose, K, kp, valid = _textured_plane_scene()
    tgt_from_src = inverse_se3(pose)
    support = support_pixels(kp, None)
    right, _ = patch_photometric_loss(
        target, source.unsqueeze(1), depth, pose.unsqueeze(1), K, kp, valid, support
    )
    swapped = tgt_from_src.unsqueeze(1)
    wrong, _ = patch_photometric_loss(target, source.unsqueeze(1), depth, swapped, K, kp, valid, support)
    assert right < 3e-4 < 1e-2 < wrong


@pytest.mark.parametrize("scene", ["lumen", "surface"])
def test_centre_reading_has_its_minimum_at_the_true_pose_on_rendered_frames(scene):
    """With ground-truth depth, the true pose must beat no motion. A single SSIM over the 9 projections
    against the constant centre colour (an earlier reading) failed this: it rewards projections that
    coincide, i.e. zero translation or flat depth, and trained students to predict flat depth."""
    from geometry.keypoints import select_keypoints
    from geometry.synthetic import render_sequence

    seq = render_sequence(scene=scene, frames=12, size=(128, 96), seed=1000)
    images = torch.from_numpy(seq.images).permute(0, 3, 1, 2).double() / 255
    depths = torch.from_numpy(seq.depths)[:, None].double().clamp(min=1.0)
    world_from_cam = torch.from_numpy(seq.world_from_camera)
    K = torch.from_numpy(seq.K)[None]
    moved = 0
    for t in range(3, 9):
        poses = torch.stack([inverse_se3(world_from_cam[j]) @ world_from_cam[t] for j in (t - 3, t + 3)])[
            None
        ]
        if poses[0, :, :3, 3].norm(dim=-1).min() < 1.0:
            continue  # a pause: no parallax to judge
        moved += 1
        kp, valid = select_keypoints(images[t : t + 1].float(), 256, seed=0)
        kp = kp.double()
        support = support_pixels(kp, None)
        sources = images[[t - 3, t + 3]][None]

        args = (images[t : t + 1], sources, depths[t : t + 1])
        rest = (K, kp, valid, support)

        no_translation = poses.clone()
        no_translation[..., :3, 3] = 0
        true = patch_photometric_loss(*args, poses, *rest)[0]
        still = patch_photometric_loss(*args, no_translation, *rest)[0]
        identity = patch_photometric_loss(*args, torch.eye(4, dtype=poses.dtype).expand_as(poses), *rest)[0]
        assert true < 0.5 * still and true < 0.5 * identity, (float(true), float(still), float(identity))
    assert moved >= 2
