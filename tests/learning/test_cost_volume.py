"""Tests for learning.cost_volume: plane-sweep cost volume, depth bins and the learned depth range."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from geometry.camera import inverse_se3, pixel_grid, pose_from_axis_angle, resize_intrinsics
from geometry.warp import plane_sweep_grid, plane_sweep_warp, warp_image
from learning.cost_volume import (
    AdaptiveDepthRange,
    CostVolume,
    build_cost_volume,
    build_cost_volume_reference,
    depth_bins,
    lowest_cost_depth,
)


def intrinsics(batch: int, height: int, width: int, dtype=torch.float32) -> torch.Tensor:
    K = torch.tensor([[0.82 * width, 0.0, 0.5 * width], [0.0, 1.02 * height, 0.5 * height], [0.0, 0.0, 1.0]])
    return K.to(dtype).expand(batch, 3, 3).clone()


def random_case(batch: int, views: int, channels: int = 6, height: int = 12, width: int = 16, seed: int = 0):
    """Random features and poses whose translations (up to ~8 mm at 5..40 mm) push near planes out of view."""
    gen = torch.Generator().manual_seed(seed)
    tgt = torch.randn(batch, channels, height, width, generator=gen)
    src = torch.randn(batch, views, channels, height, width, generator=gen)
    rot = 0.05 * torch.randn(batch * views, 3, generator=gen)
    trans = 4.0 * torch.randn(batch * views, 3, generator=gen)
    poses = pose_from_axis_angle(rot, trans).reshape(batch, views, 4, 4)
    planes = depth_bins(5.0, 40.0, 96)[0]
    return tgt, src, poses, intrinsics(batch, height, width), planes


# ----------------------------------------------------------------------------------------------------------
# depth bins
# ----------------------------------------------------------------------------------------------------------
def test_depth_bins_linear_endpoints_and_equal_steps():
    bins = depth_bins(5.0, 150.0, 96, "linear")
    assert bins.shape == (1, 96)
    assert bins[0, 0].item() == 5.0 and bins[0, -1].item() == 150.0
    steps = bins.diff(dim=1)
    torch.testing.assert_close(steps, torch.full_like(steps, 145.0 / 95), rtol=1e-5, atol=1e-5)


def test_depth_bins_inverse_equal_steps_in_inverse_depth():
    bins = depth_bins(5.0, 150.0, 96, "inverse").double()
    assert bins[0, 0].item() == pytest.approx(5.0) and bins[0, -1].item() == pytest.approx(150.0)
    assert bool((bins.diff(dim=1) > 0).all())  # ascending depth, like the linear bins
    inv_steps = (1.0 / bins).diff(dim=1)
    expected = (1.0 / 150.0 - 1.0 / 5.0) / 95
    torch.testing.assert_close(inv_steps, torch.full_like(inv_steps, expected), rtol=1e-4, atol=1e-7)
    assert bins[0, 1] - bins[0, 0] < bins[0, -1] - bins[0, -2]  # denser near the camera


def test_depth_bins_per_batch_bounds():
    bins = depth_bins(torch.tensor([2.0, 10.0]), torch.tensor([20.0, 30.0]), 5)
    torch.testing.assert_close(
        bins, torch.tensor([[2.0, 6.5, 11.0, 15.5, 20.0], [10.0, 15.0, 20.0, 25.0, 30.0]])
    )


@pytest.mark.parametrize(
    "args",
    [(0.0, 10.0, 8, "linear"), (10.0, 5.0, 8, "linear"), (1.0, 10.0, 1, "linear"), (1.0, 10.0, 8, "log")],
)
def test_depth_bins_rejects_bad_arguments(args):
    with pytest.raises(ValueError):
        depth_bins(*args)


# ----------------------------------------------------------------------------------------------------------
# chunked build == reference
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("views", [1, 3])
@pytest.mark.parametrize("chunk", [1, 7, 96, None])
def test_chunked_matches_reference_values_and_target_gradient(views, chunk):
    tgt, src, poses, K, planes = random_case(batch=2, views=views, seed=views)
    src_valid = torch.ones(2, views, dtype=torch.bool)
    src_valid[1, 0] = False  # a missing lookup frame
    if views == 3:
        src_valid[0, 2] = False
    _, in_view = plane_sweep_grid(planes, poses[:, 0], K, 12, 16)
    assert 0.05 < in_view.float().mean() < 0.95  # the case really has out-of-view samples

    tgt_ref = tgt.clone().requires_grad_(True)
    ref = build_cost_volume_reference(tgt_ref, src, poses, K, planes, src_valid)
    tgt_new = tgt.clone().requires_grad_(True)
    new = build_cost_volume(tgt_new, src, poses, K, planes, src_valid, chunk=chunk)
    assert new.shape == (2, 96, 12, 16)
    torch.testing.assert_close(new, ref, rtol=0, atol=1e-5)

    weights = torch.randn_like(ref)  # a generic downstream loss
    (ref * weights).sum().backward()
    (new * weights).sum().backward()
    torch.testing.assert_close(tgt_new.grad, tgt_ref.grad, rtol=0, atol=1e-5)
    assert tgt_new.grad.abs().sum() > 0


def test_chunked_matches_reference_with_one_source_per_step():
    # A tiny step budget forces one (batch, source) pair per step: the pair-grouping path.
    tgt, src, poses, K, planes = random_case(batch=2, views=3, seed=7)
    ref = build_cost_volume_reference(tgt, src, poses, K, planes)
    for chunk in (None, 5):
        new = build_cost_volume(tgt, src, poses, K, planes, chunk=chunk, max_step_bytes=1)
        torch.testing.assert_close(new, ref, rtol=0, atol=1e-5)


def test_chunked_never_samples_the_whole_volume(monkeypatch):
    tgt, src, poses, K, planes = random_case(batch=1, views=2, channels=8, height=16, width=20)
    sizes = []
    grid_sample = F.grid_sample

    def recording_grid_sample(*args, **kwargs):
        out = grid_sample(*args, **kwargs)
        sizes.append(out.numel())
        return out

    monkeypatch.setattr(F, "grid_sample", recording_grid_sample)
    step_bytes = 3 * 8 * 16 * 20 * 4  # three planes of one source
    build_cost_volume(tgt, src, poses, K, planes, max_step_bytes=step_bytes)
    assert max(sizes) * 4 <= step_bytes
    assert sum(sizes) == 2 * 96 * 8 * 16 * 20  # every plane of every source sampled exactly once
    sizes.clear()
    build_cost_volume_reference(tgt, src, poses, K, planes)
    assert max(sizes) == 96 * 8 * 16 * 20  # the reference warps every plane at once


# ----------------------------------------------------------------------------------------------------------
# validity and empty bins
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("builder", [build_cost_volume, build_cost_volume_reference])
def test_empty_bins_get_the_pixel_maximum(builder):
    # One source 6 mm to the side: near planes shift target pixels out of the source image.
    tgt, src, _, K, planes = random_case(batch=1, views=1, seed=3)
    pose = pose_from_axis_angle(torch.zeros(1, 3), torch.tensor([[6.0, 0.0, 0.0]])).reshape(1, 1, 4, 4)
    cost = builder(tgt, src, pose, K, planes)[0]  # D,h,w

    # Independent hand computation from the warped features.
    warped, in_view = plane_sweep_warp(src[:, 0], planes, pose[:, 0], K)
    diff = (warped[0] - tgt[0].unsqueeze(0)).abs().mean(dim=1)  # D,h,w
    seen = in_view[0, :, 0].bool()
    partly = seen.any(0) & ~seen.all(0)
    assert partly.sum() > 20  # pixels with both seen and empty bins exist
    torch.testing.assert_close(cost[seen], diff[seen], rtol=0, atol=1e-6)
    pixel_max = diff.masked_fill(~seen, float("-inf")).amax(dim=0)  # h,w
    empty = ~seen & seen.any(0)
    torch.testing.assert_close(cost[empty], pixel_max.expand_as(cost)[empty], rtol=0, atol=1e-6)
    # Empty bins never look better than the best seen bin.
    assert bool((cost[:, partly].amin(0) == diff.masked_fill(~seen, float("inf")).amin(0)[partly]).all())


@pytest.mark.parametrize("builder", [build_cost_volume, build_cost_volume_reference])
def test_pixels_seen_by_no_source_and_missing_frames_give_zero(builder):
    tgt, src, poses, K, planes = random_case(batch=2, views=2, seed=4)
    poses[0, :, 0, 3] = 1e4  # sources of item 0 look far away: nothing in view at any depth
    src_valid = torch.tensor([[True, True], [False, False]])  # item 1 has no lookup frame at all
    cost = builder(tgt, src, poses, K, planes, src_valid)
    assert bool((cost == 0).all())


def test_invalid_source_is_ignored():
    tgt, src, poses, K, planes = random_case(batch=1, views=2, seed=5)
    only_first = build_cost_volume(tgt, src[:, :1], poses[:, :1], K, planes)
    garbage = src.clone()
    garbage[:, 1] = 1e3  # would dominate the average if it were used
    masked = build_cost_volume(tgt, garbage, poses, K, planes, torch.tensor([[True, False]]))
    torch.testing.assert_close(masked, only_first, rtol=0, atol=1e-6)


def test_average_over_sources_is_per_bin_mean_of_the_seeing_sources():
    tgt, src, poses, K, planes = random_case(batch=1, views=2, seed=6)
    one = [build_cost_volume(tgt, src[:, v : v + 1], poses[:, v : v + 1], K, planes) for v in range(2)]
    both = build_cost_volume(tgt, src, poses, K, planes)
    seen = [plane_sweep_grid(planes, poses[:, v], K, 12, 16)[1] for v in range(2)]
    both_seen = seen[0] & seen[1]
    torch.testing.assert_close(both[both_seen], ((one[0] + one[1]) / 2)[both_seen], rtol=0, atol=1e-6)
    only_0 = seen[0] & ~seen[1]
    torch.testing.assert_close(both[only_0], one[0][only_0], rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------------------------------------
# gradients
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("builder", [build_cost_volume, build_cost_volume_reference])
def test_no_gradient_through_the_lookup_branch(builder):
    tgt, src, _, K, planes = random_case(batch=2, views=2, seed=8)
    tgt.requires_grad_(True)
    src.requires_grad_(True)
    rotation = (0.02 * torch.randn(4, 3)).requires_grad_(True)
    translation = (2.0 * torch.randn(4, 3)).requires_grad_(True)
    poses = pose_from_axis_angle(rotation, translation).reshape(2, 2, 4, 4)
    planes = planes.clone().requires_grad_(True)
    cost = builder(tgt, src, poses, K, planes)
    assert cost.requires_grad
    grads = torch.autograd.grad(
        cost.square().sum(), [tgt, src, rotation, translation, planes], allow_unused=True
    )
    assert grads[0] is not None and grads[0].abs().sum() > 0 and torch.isfinite(grads[0]).all()
    assert all(g is None for g in grads[1:])


def test_no_graph_without_target_gradient():
    tgt, src, poses, K, planes = random_case(batch=1, views=1)
    assert not build_cost_volume(tgt, src, poses, K, planes).requires_grad


# ----------------------------------------------------------------------------------------------------------
# known geometry: a textured fronto-parallel plane
# ----------------------------------------------------------------------------------------------------------
def _plane_depth_in_source(
    src_from_tgt: torch.Tensor, K: torch.Tensor, depth: float, height: int, width: int
):
    """Depth map ``1,1,H,W`` of the target plane z_t = depth seen from the source camera.

    A source ray s * r (r = K^-1 p) meets it where (R^T (s r - t))_z = depth.
    """
    R, t = src_from_tgt[0, :3, :3], src_from_tgt[0, :3, 3]
    pix = pixel_grid(height, width).reshape(-1, 2)
    rays = torch.linalg.solve(K[0], torch.cat([pix, torch.ones(len(pix), 1)], 1).T)  # 3,N with z = 1
    scale = (depth + (R.T @ t)[2]) / (R.T @ rays)[2]
    return scale.reshape(1, 1, height, width)


def _fronto_parallel_plane_case(views: int, fraction: float, seed: int = 11):
    """Cost volume of a textured plane z = d in front of the target, seen by ``views`` translated sources.

    The true depth sits ``fraction`` of the way from bin 15 to bin 16. Returns (argmin bin ``h,w``, valid
    pixels ``h,w``, nearest bin, cost ``1,D,h,w``, planes ``D``).
    """
    H, W = 192, 256
    gen = torch.Generator().manual_seed(seed)
    K = intrinsics(1, H, W)
    # Smooth random texture (detail of ~16 px at full resolution, ~4 px at the 1/4 feature resolution).
    texture = F.interpolate(torch.rand(1, 3, H // 16, W // 16, generator=gen), size=(H, W), mode="bicubic")
    texture = texture.clamp(0, 1)
    # Bins 2 mm apart: ~0.7 px of disparity per bin at 40 mm with a 10 mm baseline at 1/4 resolution.
    planes = depth_bins(10.0, 200.0, 96)[0]
    k = 15
    true_depth = float(planes[k] + fraction * (planes[k + 1] - planes[k]))
    shifts = torch.tensor([[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, -10.0, 0.0]])[:views]
    rotations = 0.02 * torch.randn(views, 3, generator=gen)
    poses = pose_from_axis_angle(rotations, shifts + torch.randn(views, 3, generator=gen))

    # Render each source view of the plane by warping the target image with the known geometry.
    sources = []
    for v in range(views):
        src_depth = _plane_depth_in_source(poses[v : v + 1], K, true_depth, H, W)
        image, _ = warp_image(texture, src_depth, inverse_se3(poses[v : v + 1]), K)
        sources.append(image)

    torch.manual_seed(1)
    conv = torch.nn.Conv2d(3, 16, 3, padding=1)  # a fixed random feature extractor at 1/4 resolution

    def features(image):
        with torch.no_grad():
            return conv(F.avg_pool2d(image, 4))

    h, w = H // 4, W // 4
    K4 = resize_intrinsics(K, (H, W), (h, w))
    src_feats = torch.stack([features(s) for s in sources], dim=1)
    cost = build_cost_volume(features(texture), src_feats, poses.unsqueeze(0), K4, planes)

    # Valid pixels: every source sees the true plane 2 px inside its border; 2 px off the target border too
    # (the conv's zero padding changes target features there).
    grids, _ = plane_sweep_grid(torch.full((views, 1), true_depth), poses, K4.expand(views, 3, 3), h, w)
    px = (grids[:, 0] + 1) / 2 * torch.tensor([w - 1.0, h - 1.0])
    ok = ((px[..., 0] >= 2) & (px[..., 0] <= w - 3) & (px[..., 1] >= 2) & (px[..., 1] <= h - 3)).all(dim=0)
    ok[:2], ok[-2:], ok[:, :2], ok[:, -2:] = False, False, False, False
    return cost.argmin(dim=1)[0], ok, k + round(fraction), cost, planes


@pytest.mark.parametrize("views", [1, 4])
@pytest.mark.parametrize("fraction", [0.3, 0.7])
def test_minimum_at_the_bin_nearest_the_true_depth(views, fraction):
    best, ok, nearest, cost, planes = _fronto_parallel_plane_case(views, fraction)
    assert ok.sum() > 300
    hit = best[ok] == nearest
    assert hit.float().mean() >= (0.9 if views == 1 else 0.99), hit.float().mean()
    assert ((best[ok] - nearest).abs() <= 1).float().mean() >= 0.99  # misses are next-bin ties
    # lowest_cost_depth gives the plane depth of that bin.
    lowest = lowest_cost_depth(cost, planes)[0, 0]
    assert bool((lowest[ok][hit] == planes[nearest]).all())


# ----------------------------------------------------------------------------------------------------------
# learned depth range
# ----------------------------------------------------------------------------------------------------------
def test_adaptive_range_ema_matches_hand_computation_and_round_trips():
    rng = AdaptiveDepthRange(10.0, 100.0, momentum=0.99)
    rng.train()
    gen = torch.Generator().manual_seed(0)
    lo, hi = 10.0, 100.0
    for _ in range(3):
        depth = 20.0 + 60.0 * torch.rand(3, 1, 8, 8, generator=gen)
        rng.update(depth)
        per_image = depth.flatten(1)
        lo = 0.99 * lo + 0.01 * per_image.min(dim=1).values.mean().item()
        hi = 0.99 * hi + 0.01 * per_image.max(dim=1).values.mean().item()
    assert rng.d_min.item() == pytest.approx(lo, rel=1e-6)
    assert rng.d_max.item() == pytest.approx(hi, rel=1e-6)
    assert rng.d_min.ndim == 0 and rng.d_min.dtype == torch.float32

    state = rng.state_dict()
    assert set(state) == {"d_min", "d_max"}
    restored = AdaptiveDepthRange(1.0, 2.0)
    restored.load_state_dict(state)
    assert restored.d_min.item() == rng.d_min.item() and restored.d_max.item() == rng.d_max.item()
    torch.testing.assert_close(restored.bins(96), depth_bins(lo, hi, 96)[0])

    restored.eval()  # frozen at evaluation
    restored.update(torch.full((2, 1, 4, 4), 500.0))
    assert restored.d_min.item() == rng.d_min.item() and restored.d_max.item() == rng.d_max.item()


def test_adaptive_range_mask_and_non_finite_batches():
    rng = AdaptiveDepthRange(10.0, 100.0, momentum=0.5)
    depth = torch.tensor([[1.0, 50.0], [60.0, 1000.0]]).reshape(1, 1, 2, 2)
    mask = torch.tensor([[False, True], [True, False]]).reshape(1, 1, 2, 2)
    rng.update(depth, mask)
    assert rng.d_min.item() == pytest.approx(0.5 * 10 + 0.5 * 50)
    assert rng.d_max.item() == pytest.approx(0.5 * 100 + 0.5 * 60)
    before = (rng.d_min.item(), rng.d_max.item())
    rng.update(torch.full((1, 1, 2, 2), float("nan")))
    assert (rng.d_min.item(), rng.d_max.item()) == before


def test_adaptive_range_has_no_gradient_and_checks_shapes():
    rng = AdaptiveDepthRange(10.0, 100.0)
    depth = (30.0 * torch.ones(1, 1, 4, 4)).requires_grad_(True)
    rng.update(depth)
    assert not rng.d_min.requires_grad
    with pytest.raises(ValueError):
        rng.update(torch.ones(1, 2, 4, 4))
    with pytest.raises(ValueError):
        AdaptiveDepthRange(5.0, 5.0)


# ----------------------------------------------------------------------------------------------------------
# module and shapes
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("batch", [1, 2, 3])
@pytest.mark.parametrize("spacing", ["linear", "inverse"])
def test_cost_volume_module_shapes_range_and_state(batch, spacing):
    module = CostVolume(num_bins=16, d_min=5.0, d_max=60.0, spacing=spacing, chunk=4)
    tgt, src, poses, K, _ = random_case(batch=batch, views=2, channels=4, height=8, width=10)
    cost = module(tgt, src, poses, K)
    assert cost.shape == (batch, 16, 8, 10)
    torch.testing.assert_close(module.depth_planes(), depth_bins(5.0, 60.0, 16, spacing)[0])
    torch.testing.assert_close(
        cost, build_cost_volume_reference(tgt, src, poses, K, module.depth_planes()), rtol=0, atol=1e-5
    )
    assert {"depth_range.d_min", "depth_range.d_max"} <= set(module.state_dict())
    module.train()
    module.depth_range.update(torch.full((batch, 1, 8, 10), 30.0))
    assert module.depth_planes()[0].item() == pytest.approx(0.99 * 5.0 + 0.01 * 30.0)


@pytest.mark.parametrize(
    "change",
    ["tgt_ndim", "src_channels", "pose_views", "k_shape", "planes_batch", "valid_shape", "chunk"],
)
def test_bad_shapes_raise_value_error(change):
    tgt, src, poses, K, planes = random_case(batch=2, views=2)
    kwargs = {}
    if change == "tgt_ndim":
        tgt = tgt[0]
    elif change == "src_channels":
        src = src[:, :, :3]
    elif change == "pose_views":
        poses = poses[:, :1]
    elif change == "k_shape":
        K = K[:1]
    elif change == "planes_batch":
        planes = planes.expand(3, -1)
    elif change == "valid_shape":
        kwargs["src_valid"] = torch.ones(2, 3, dtype=torch.bool)
    elif change == "chunk":
        kwargs["chunk"] = 0
    with pytest.raises(ValueError):
        build_cost_volume(tgt, src, poses, K, planes, **kwargs)


def test_depth_range_margin_widens_each_update_by_hand():
    rng = AdaptiveDepthRange(10.0, 100.0, momentum=0.0, margin=0.1)  # momentum 0: the batch alone
    depth = torch.tensor([20.0, 50.0]).view(1, 1, 1, 2)
    rng.update(depth)
    assert float(rng.d_min) == pytest.approx(18.0) and float(rng.d_max) == pytest.approx(55.0)
    with pytest.raises(ValueError, match="margin"):
        AdaptiveDepthRange(10.0, 100.0, margin=1.0)
