"""Plane-sweep cost volume (ManyDepth-style) with a learned, EMA-tracked depth range.

The target's features are compared with each lookup (source) frame's features warped onto ``D``
fronto-parallel planes of the target camera. The cost of a pixel and plane is the mean absolute feature
difference over channels, averaged over the sources whose sample lands inside their image; a bin that no
source sees gets the pixel's maximum over its seen bins (ManyDepth's ``set_missing_to_max``), so an
unobservable depth never looks like a good match. The lookup branch (source features, poses, planes) carries
no gradient, as in ManyDepth; the target features do.

Speed and memory: the straightforward build warps every plane at once (``B,D,C,h,w`` per source, 126 MB at
80x64, C=64, D=96) and then reduces it; it is kept as :func:`build_cost_volume_reference`. The production
:func:`build_cost_volume` samples a few planes at a time for all sources in one ``grid_sample``, reduces the
chunk to ``B,n,h,w`` while it is still in cache, and accumulates. Its backward pass (a custom autograd
function) recomputes each chunk instead of saving it, so training does not hold ``B,V,D,C,h,w`` either.
``benchmarks/bench_cost_volume.py`` measures both.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from geometry.warp import plane_sweep_grid, plane_sweep_warp

__all__ = [
    "depth_bins",
    "build_cost_volume",
    "build_cost_volume_reference",
    "lowest_cost_depth",
    "AdaptiveDepthRange",
    "CostVolume",
]

logger = logging.getLogger(__name__)

_SPACINGS = ("linear", "inverse")


# ----------------------------------------------------------------------------------------------------------
# Depth bins
# ----------------------------------------------------------------------------------------------------------
def depth_bins(
    d_min: float | torch.Tensor, d_max: float | torch.Tensor, num_bins: int = 96, spacing: str = "linear"
) -> torch.Tensor:
    """Plane depths from ``d_min`` to ``d_max`` inclusive, ascending.

    Args: d_min, d_max: floats, 0-dim tensors or ``B`` tensors (mm); spacing "linear" (equal steps in depth)
    or "inverse" (equal steps in 1/depth, denser near the camera, as ManyDepth's option).
    Returns: ``B,D`` (``1,D`` for scalar bounds), float32 unless the bounds are another float dtype.
    """
    if spacing not in _SPACINGS:
        raise ValueError(f"spacing must be one of {_SPACINGS}, got {spacing!r}")
    if num_bins < 2:
        raise ValueError(f"num_bins must be >= 2, got {num_bins}")
    lo = torch.as_tensor(d_min)
    hi = torch.as_tensor(d_max, device=lo.device)
    dtype = torch.promote_types(lo.dtype, hi.dtype)
    dtype = dtype if dtype.is_floating_point else torch.float32
    lo, hi = torch.broadcast_tensors(lo.to(dtype).reshape(-1), hi.to(dtype).reshape(-1))
    if not bool((lo > 0).all()) or not bool((hi > lo).all()):
        raise ValueError(f"need 0 < d_min < d_max, got d_min={lo.tolist()} d_max={hi.tolist()}")
    steps = torch.linspace(0.0, 1.0, num_bins, device=lo.device, dtype=dtype).unsqueeze(0)  # 1,D
    lo, hi = lo.unsqueeze(1), hi.unsqueeze(1)
    if spacing == "linear":
        bins = lo + (hi - lo) * steps
    else:
        bins = 1.0 / (1.0 / lo + (1.0 / hi - 1.0 / lo) * steps)
    # Pin the endpoints exactly (the inverse formula rounds).
    bins[:, 0], bins[:, -1] = lo[:, 0], hi[:, 0]
    return bins


# ----------------------------------------------------------------------------------------------------------
# Cost volume
# ----------------------------------------------------------------------------------------------------------
def _check_inputs(
    tgt_feat: torch.Tensor,
    src_feats: torch.Tensor,
    src_from_tgt: torch.Tensor,
    K: torch.Tensor,
    depth_planes: torch.Tensor,
    src_valid: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate shapes; returns planes ``B,D`` and source validity ``B,V`` (bool), both detached."""
    if tgt_feat.ndim != 4:
        raise ValueError(f"tgt_feat must be B,C,h,w, got {tuple(tgt_feat.shape)}")
    B, C, h, w = tgt_feat.shape
    if src_feats.ndim != 5 or src_feats.shape[0] != B or src_feats.shape[2:] != (C, h, w):
        raise ValueError(f"src_feats must be B,V,C,h,w = {B},V,{C},{h},{w}, got {tuple(src_feats.shape)}")
    V = src_feats.shape[1]
    if src_from_tgt.shape != (B, V, 4, 4):
        raise ValueError(f"src_from_tgt must be B,V,4,4 = {B},{V},4,4, got {tuple(src_from_tgt.shape)}")
    if K.shape != (B, 3, 3):
        raise ValueError(f"K must be B,3,3 = {B},3,3 (pixels at {h}x{w}), got {tuple(K.shape)}")
    planes = depth_planes.detach()
    if planes.ndim == 1 or (planes.ndim == 2 and planes.shape[0] == 1):
        planes = planes.reshape(1, -1).expand(B, -1)  # shared planes (depth_bins gives 1,D for scalars)
    if planes.ndim != 2 or planes.shape[0] != B or planes.shape[1] < 1:
        raise ValueError(f"depth_planes must be D, 1,D or B,D with B={B}, got {tuple(depth_planes.shape)}")
    if src_valid is None:
        valid = torch.ones(B, V, dtype=torch.bool, device=tgt_feat.device)
    else:
        if src_valid.shape != (B, V):
            raise ValueError(f"src_valid must be B,V = {B},{V}, got {tuple(src_valid.shape)}")
        valid = src_valid.detach().to(device=tgt_feat.device, dtype=torch.bool)
    return planes, valid


def _fill_empty_bins(cost: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """Bins with ``count == 0`` get the pixel's max over its seen bins (0 where it sees none). ``B,D,h,w``."""
    empty = count == 0
    seen_max = cost.masked_fill(empty, float("-inf")).amax(dim=1, keepdim=True)
    seen_max = torch.where(torch.isfinite(seen_max), seen_max, torch.zeros_like(seen_max))
    return torch.where(empty, seen_max.expand_as(cost), cost)


def build_cost_volume_reference(
    tgt_feat: torch.Tensor,
    src_feats: torch.Tensor,
    src_from_tgt: torch.Tensor,
    K: torch.Tensor,
    depth_planes: torch.Tensor,
    src_valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Straightforward build: warp all planes of each source (``B,D,C,h,w``), then reduce.

    Same contract as :func:`build_cost_volume`; kept as the reference that the chunked build is tested and
    benchmarked against. Returns cost ``B,D,h,w``.
    """
    planes, valid = _check_inputs(tgt_feat, src_feats, src_from_tgt, K, depth_planes, src_valid)
    B, C, h, w = tgt_feat.shape
    D = planes.shape[1]
    cost_sum = tgt_feat.new_zeros(B, D, h, w)
    count = tgt_feat.new_zeros(B, D, h, w)
    for v in range(src_feats.shape[1]):
        warped, in_view = plane_sweep_warp(
            src_feats[:, v].detach(), planes, src_from_tgt[:, v].detach(), K.detach()
        )  # B,D,C,h,w and B,D,1,h,w
        use = in_view[:, :, 0] * valid[:, v].to(in_view.dtype).reshape(B, 1, 1, 1)
        diff = (warped - tgt_feat.unsqueeze(1)).abs().mean(dim=2)  # B,D,h,w
        cost_sum = cost_sum + diff * use
        count = count + use
    cost = torch.where(count > 0, cost_sum / count.clamp(min=1.0), torch.zeros_like(cost_sum))
    return _fill_empty_bins(cost, count)


# Bytes of samples one step may hold. On the CPU a step must stay in cache (one 1.3 MB plane of one source at
# 80x64, C=64 is the sweet spot measured by benchmarks/bench_cost_volume.py); accelerators want few, large
# launches instead. Sampling grids are made per block of planes too, so that neither pass holds P,D,h,w,2
# grids (and plane_sweep_grid's temporaries, several times that) for every plane at once.
_CPU_STEP_BYTES = 2 * 2**20
_ACCELERATOR_STEP_BYTES = 256 * 2**20
_CPU_GRID_BYTES = 2 * 2**20
_ACCELERATOR_GRID_BYTES = 64 * 2**20


def _step_plan(
    num_pairs: int,
    num_planes: int,
    channels: int,
    hw: int,
    itemsize: int,
    chunk: int | None,
    max_step_bytes: int | None,
    device: torch.device | str,
) -> tuple[int, int, int]:
    """(planes per step, source pairs per step, planes per grid block) for the step budget."""
    on_cpu = torch.device(device).type == "cpu"
    budget = (
        max_step_bytes
        if max_step_bytes is not None
        else (_CPU_STEP_BYTES if on_cpu else _ACCELERATOR_STEP_BYTES)
    )
    plane_bytes = channels * hw * itemsize  # one plane of one source pair
    planes = chunk if chunk is not None else budget // max(num_pairs * plane_bytes, 1)
    planes = int(min(max(planes, 1), num_planes))
    pairs = int(min(max(budget // (planes * plane_bytes), 1), num_pairs))
    grid_budget = _CPU_GRID_BYTES if on_cpu else _ACCELERATOR_GRID_BYTES
    grid_planes = grid_budget // (pairs * hw * 2 * itemsize)
    block = int(min(max(planes, (grid_planes // planes) * planes), num_planes))
    return planes, pairs, block


class _SweepInputs(NamedTuple):
    """Lookup-branch constants, one row per valid (batch, source) pair."""

    src: torch.Tensor  # P,C,h,w
    batch_of: torch.Tensor  # P (long): batch index of each pair
    planes: torch.Tensor  # P,D
    poses: torch.Tensor  # P,4,4 src_from_tgt
    K: torch.Tensor  # P,3,3


def _sweep(tgt_feat: torch.Tensor, sweep: _SweepInputs, plan: tuple[int, int, int]):
    """Walk the pairs and planes step by step.

    Yields (pair slice, plane start, plane stop, target features of the pairs ``g,C,1,h,w``, bilinear samples
    ``g,C,n,h,w`` (a fresh buffer the caller may overwrite), in-view mask ``g,n,h,w`` in the feature dtype).
    """
    step, pairs, block = plan
    P, C, h, w = sweep.src.shape
    D = sweep.planes.shape[1]
    for p0 in range(0, P, pairs):
        group = slice(p0, min(P, p0 + pairs))
        src = sweep.src[group]
        g = src.shape[0]
        tgt_group = tgt_feat.index_select(0, sweep.batch_of[group]).unsqueeze(2)
        for b0 in range(0, D, block):
            b1 = min(D, b0 + block)
            grids, in_view = plane_sweep_grid(
                sweep.planes[group, b0:b1], sweep.poses[group], sweep.K[group], h, w
            )
            grids = grids.to(src.dtype)
            in_view = in_view.to(src.dtype)
            for start in range(b0, b1, step):
                stop = min(b1, start + step)
                n = stop - start
                sampled = F.grid_sample(
                    src,
                    grids[:, start - b0 : stop - b0].reshape(g, n * h, w, 2),
                    mode="bilinear",
                    padding_mode="zeros",
                    align_corners=True,
                )  # g,C,n*h,w: one call for every pair and plane of the step
                yield (
                    group,
                    start,
                    stop,
                    tgt_group,
                    sampled.view(g, C, n, h, w),
                    in_view[:, start - b0 : stop - b0],
                )


class _ChunkedPlaneSweepCost(torch.autograd.Function):
    """Per batch item and plane: the sum over in-view pairs of mean_C |f_t - warp(f_s)|, and their count.

    Backward recomputes each step's samples (cheap next to holding ``P,D,C,h,w``) and returns the gradient
    for the target features only; everything on the lookup side is a constant.
    """

    @staticmethod
    def forward(ctx, tgt_feat, src, batch_of, planes, poses, K, plan):  # noqa: D102 (autograd API)
        B, C, h, w = tgt_feat.shape
        sweep = _SweepInputs(src, batch_of, planes, poses, K)
        cost_sum = tgt_feat.new_zeros(B, planes.shape[1], h, w)
        count = tgt_feat.new_zeros(B, planes.shape[1], h, w)
        for group, start, stop, tgt_group, sampled, in_view in _sweep(tgt_feat, sweep, plan):
            diff = sampled.sub_(tgt_group).abs_().mean(dim=1).mul_(in_view)  # in place: the buffer is ours
            cost_sum[:, start:stop].index_add_(0, batch_of[group], diff)
            count[:, start:stop].index_add_(0, batch_of[group], in_view)
        ctx.plan = plan
        ctx.mark_non_differentiable(count)
        if ctx.needs_input_grad[0]:
            ctx.save_for_backward(tgt_feat, src, batch_of, planes, poses, K)
        return cost_sum, count

    @staticmethod
    def backward(ctx, grad_sum, _grad_count):  # noqa: D102 (autograd API)
        tgt_feat, *lookup = ctx.saved_tensors
        sweep = _SweepInputs(*lookup)
        C = tgt_feat.shape[1]
        grad_tgt = torch.zeros_like(tgt_feat)
        grad_group, last_group = None, None
        for group, start, stop, tgt_group, sampled, in_view in _sweep(tgt_feat, sweep, ctx.plan):
            if group != last_group:
                if grad_group is not None:
                    grad_tgt.index_add_(0, sweep.batch_of[last_group], grad_group)
                grad_group = torch.zeros_like(tgt_group[:, :, 0])  # g,C,h,w
                last_group = group
            coeff = grad_sum[:, start:stop].index_select(0, sweep.batch_of[group]) * in_view / C  # g,n,h,w
            # d|t - s|/dt = -sign(s - t), 0 at a tie (as torch.abs' own backward); in place on our buffer.
            grad_group -= sampled.sub_(tgt_group).sign_().mul_(coeff.unsqueeze(1)).sum(dim=2)
        if grad_group is not None:
            grad_tgt.index_add_(0, sweep.batch_of[last_group], grad_group)
        return grad_tgt, None, None, None, None, None, None


def build_cost_volume(
    tgt_feat: torch.Tensor,
    src_feats: torch.Tensor,
    src_from_tgt: torch.Tensor,
    K: torch.Tensor,
    depth_planes: torch.Tensor,
    src_valid: torch.Tensor | None = None,
    chunk: int | None = None,
    *,
    max_step_bytes: int | None = None,
) -> torch.Tensor:
    """Plane-sweep cost volume, built a few planes at a time (never materialising ``B,D,C,h,w``).

    Args:
        tgt_feat: target features ``B,C,h,w`` (gets gradient).
        src_feats: lookup-frame features ``B,V,C,h,w`` (detached: the lookup branch carries no gradient).
        src_from_tgt: ``B,V,4,4`` target-camera to source-camera transforms (detached).
        K: ``B,3,3`` intrinsics in pixels of the ``h,w`` feature map.
        depth_planes: ``D``, ``1,D`` or ``B,D`` plane depths (mm, > 0; detached).
        src_valid: ``B,V`` bool, False for a missing lookup frame (skipped entirely); None = all valid.
        chunk: planes per step, or None to size steps by ``max_step_bytes``. Valid (batch, source) pairs are
            grouped so that a step's samples (``pairs*C*planes*h*w``) stay within the budget.
        max_step_bytes: step budget; None = 2 MiB on the CPU (cache-sized: measured fastest) and 256 MiB on
            accelerators (few large launches).
    Returns: cost ``B,D,h,w``: mean over channels of |f_t - f_s(warped)|, averaged over the sources that see
    the pixel at that depth; bins that no source sees hold the pixel's maximum over its seen bins (0 where
    the pixel is seen at no depth, e.g. with no valid source).
    """
    if chunk is not None and int(chunk) < 1:
        raise ValueError(f"chunk must be >= 1 or None, got {chunk}")
    if max_step_bytes is not None and max_step_bytes < 1:
        raise ValueError(f"max_step_bytes must be >= 1 or None, got {max_step_bytes}")
    planes, valid = _check_inputs(tgt_feat, src_feats, src_from_tgt, K, depth_planes, src_valid)
    B, C, h, w = tgt_feat.shape
    V, D = src_feats.shape[1], planes.shape[1]
    # Only the (batch, source) pairs that exist are warped; P = number of valid pairs.
    pair = valid.reshape(-1).nonzero().squeeze(1)
    if pair.numel() == 0:
        return tgt_feat.new_zeros(B, D, h, w)
    batch_of = torch.div(pair, V, rounding_mode="floor")
    src = src_feats.detach().reshape(B * V, C, h, w).index_select(0, pair).to(tgt_feat.dtype).contiguous()
    poses = src_from_tgt.detach().reshape(B * V, 4, 4).index_select(0, pair)
    plan = _step_plan(len(pair), D, C, h * w, tgt_feat.element_size(), chunk, max_step_bytes, tgt_feat.device)
    cost_sum, count = _ChunkedPlaneSweepCost.apply(
        tgt_feat,
        src,
        batch_of,
        planes.index_select(0, batch_of),
        poses,
        K.detach().index_select(0, batch_of),
        plan,
    )
    cost = cost_sum / count.clamp(min=1.0)
    return _fill_empty_bins(cost, count)


def lowest_cost_depth(cost: torch.Tensor, depth_planes: torch.Tensor) -> torch.Tensor:
    """Depth of the cheapest plane per pixel (ManyDepth's ``lowest_cost``): cost ``B,D,h,w``, planes ``D``
    or ``B,D`` -> ``B,1,h,w`` (no gradient: argmin is piecewise constant)."""
    if cost.ndim != 4:
        raise ValueError(f"cost must be B,D,h,w, got {tuple(cost.shape)}")
    B, D = cost.shape[:2]
    planes = depth_planes.detach().to(cost.dtype)
    planes = planes.unsqueeze(0).expand(B, -1) if planes.ndim == 1 else planes
    if planes.shape != (B, D):
        raise ValueError(f"depth_planes must be D or B,D = {B},{D}, got {tuple(depth_planes.shape)}")
    index = cost.detach().argmin(dim=1, keepdim=True)  # B,1,h,w
    return torch.gather(planes.reshape(B, D, 1, 1).expand(B, D, *cost.shape[2:]), 1, index)


# ----------------------------------------------------------------------------------------------------------
# Modules
# ----------------------------------------------------------------------------------------------------------
class AdaptiveDepthRange(nn.Module):
    """Depth range of the cost volume, learned as an EMA of the student's own depth (ManyDepth, paper).

    ``d_min``/``d_max`` are 0-dim float buffers, so they are saved and restored with ``state_dict``. Each
    :meth:`update` in training mode moves them by ``(1 - momentum)`` toward the batch mean of the per-image
    minimum and maximum depth, widened by ``margin`` (times 1 - margin and 1 + margin); in eval mode they are
    frozen.
    """

    d_min: torch.Tensor
    d_max: torch.Tensor

    def __init__(self, d_min: float, d_max: float, momentum: float = 0.99, margin: float = 0.0) -> None:
        super().__init__()
        if not 0.0 <= margin < 1.0:
            raise ValueError(f"margin must be in [0, 1), got {margin}")
        self.margin = float(margin)
        if not 0.0 < float(d_min) < float(d_max):
            raise ValueError(f"need 0 < d_min < d_max, got {d_min}, {d_max}")
        if not 0.0 <= momentum <= 1.0:
            raise ValueError(f"momentum must be in [0, 1], got {momentum}")
        self.momentum = float(momentum)
        self.register_buffer("d_min", torch.tensor(float(d_min), dtype=torch.float32))
        self.register_buffer("d_max", torch.tensor(float(d_max), dtype=torch.float32))

    @torch.no_grad()
    def update(self, depth: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """EMA step from a depth batch ``B,1,H,W`` (only in training mode).

        mask: optional ``B,1,H,W`` bool/0-1 of pixels to use (e.g. the circular field of view); images with
        no masked-in pixel are left out of the batch mean. A non-finite or empty batch is skipped.
        """
        if not self.training:
            return
        if depth.ndim != 4 or depth.shape[1] != 1:
            raise ValueError(f"depth must be B,1,H,W, got {tuple(depth.shape)}")
        d = depth.detach().flatten(1).to(self.d_min.dtype)
        if mask is None:
            lo, hi = d.amin(dim=1), d.amax(dim=1)
        else:
            if mask.shape != depth.shape:
                raise ValueError(f"mask must match depth {tuple(depth.shape)}, got {tuple(mask.shape)}")
            m = mask.detach().flatten(1).bool()
            keep = m.any(dim=1)
            lo = d.masked_fill(~m, float("inf")).amin(dim=1)[keep]
            hi = d.masked_fill(~m, float("-inf")).amax(dim=1)[keep]
        if lo.numel() == 0:
            return
        batch_min, batch_max = lo.mean(), hi.mean()
        if not (torch.isfinite(batch_min) and torch.isfinite(batch_max)):
            logger.warning("AdaptiveDepthRange: non-finite depth in batch, range update skipped")
            return
        # widened by the margin (ManyDepth: 0.1) so that the planes reach a little past the depth seen
        batch_min, batch_max = batch_min * (1.0 - self.margin), batch_max * (1.0 + self.margin)
        self.d_min.mul_(self.momentum).add_((1.0 - self.momentum) * batch_min)
        self.d_max.mul_(self.momentum).add_((1.0 - self.momentum) * batch_max)

    def bins(self, num_bins: int = 96, spacing: str = "linear") -> torch.Tensor:
        """Current plane depths ``D`` (on the buffers' device)."""
        return depth_bins(self.d_min, self.d_max, num_bins, spacing)[0]

    def extra_repr(self) -> str:
        return (
            f"d_min={float(self.d_min):.4g}, d_max={float(self.d_max):.4g}, momentum={self.momentum}, "
            f"margin={self.margin}"
        )


class CostVolume(nn.Module):
    """Cost volume over ``num_bins`` planes of the learned depth range (:class:`AdaptiveDepthRange`).

    Defaults are in mm for endoscopy (10-150 mm: hybrid.config's starting range; 150 mm is the evaluation cap).
    """

    def __init__(
        self,
        num_bins: int = 96,
        d_min: float = 10.0,
        d_max: float = 150.0,
        spacing: str = "linear",
        chunk: int | None = None,
        momentum: float = 0.99,
        range_margin: float = 0.0,
    ) -> None:
        super().__init__()
        if spacing not in _SPACINGS:
            raise ValueError(f"spacing must be one of {_SPACINGS}, got {spacing!r}")
        if num_bins < 2 or (chunk is not None and chunk < 1):
            raise ValueError(f"need num_bins >= 2 and chunk >= 1 or None, got {num_bins}, {chunk}")
        self.num_bins = int(num_bins)
        self.spacing = spacing
        self.chunk = None if chunk is None else int(chunk)  # None: cache-sized steps (build_cost_volume)
        self.depth_range = AdaptiveDepthRange(d_min, d_max, momentum, range_margin)

    def depth_planes(self) -> torch.Tensor:
        """Current plane depths ``D``."""
        return self.depth_range.bins(self.num_bins, self.spacing)

    def forward(
        self,
        tgt_feat: torch.Tensor,
        src_feats: torch.Tensor,
        src_from_tgt: torch.Tensor,
        K: torch.Tensor,
        src_valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """tgt_feat ``B,C,h,w``, src_feats ``B,V,C,h,w``, src_from_tgt ``B,V,4,4``, K ``B,3,3`` at h,w,
        src_valid ``B,V`` bool | None -> cost ``B,D,h,w`` (see :func:`build_cost_volume`)."""
        planes = self.depth_planes().to(tgt_feat.device)
        return build_cost_volume(tgt_feat, src_feats, src_from_tgt, K, planes, src_valid, self.chunk)

    def extra_repr(self) -> str:
        return f"num_bins={self.num_bins}, spacing={self.spacing!r}, chunk={self.chunk}"
