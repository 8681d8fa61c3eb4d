"""Losses of the student: cross-teaching, self-teaching, smoothness and their weighted total (paper Eq. 9-14).

The patch photometric loss lives in :mod:`learning.patchmatch`; :func:`min_reprojection_loss` is the
per-pixel photometric loss used when the patchmatch is ablated away (Table 3, IDs 1-2).

Normalisation: the paper writes the consistency losses as sums over pixels; here they are means over the
pixels that count, so the weights (1, 0.02, 0.002, 1e-4) do not depend on the image size.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import kornia
import torch
import torch.nn.functional as F

from geometry.camera import backproject
from geometry.photometric import edge_aware_smoothness, photometric_error

__all__ = [
    "LossWeights",
    "TERM_NAMES",
    "median_align",
    "relative_difference",
    "cross_teaching_loss",
    "cost_volume_trust",
    "masked_cross_teaching_loss",
    "self_teaching_loss",
    "smoothness_loss",
    "scale_band_loss",
    "pose_prior_loss",
    "pose_fit_loss",
    "sparse_depth_loss",
    "min_reprojection_loss",
    "illumination_decline_loss",
    "total_loss",
]

_EPS = 1e-7

TERM_NAMES = (
    "patch",
    "cross_teaching",
    "self_teaching",
    "smoothness",
    "scale_band",
    "pose_prior",
    "sparse_depth",
    "illumination",
)


@dataclass(frozen=True)
class LossWeights:
    """lambda_1..lambda_4 of paper Eq. 14 and the terms that are not the paper's. A weight of 0 switches its
    term off: the model then does not compute it (cross- and self-teaching skip their forward passes).

    ``patch`` weighs the photometric term, whatever its form (``learning.model.ModelSettings.patch``);
    ``scale_band`` the gauge term :func:`scale_band_loss` (not in the paper); ``pose_prior`` the pull of the
    PoseNet toward classical two-view poses (:func:`pose_prior_loss` / :func:`pose_fit_loss`; not in the
    paper); ``sparse_depth`` the scale-free pull toward a structure-from-motion reconstruction's sparse depths
    (:func:`sparse_depth_loss`; not in the paper, per-video adaptation only); ``illumination`` the shading term
    :func:`illumination_decline_loss` (not in the paper). The defaults are the paper's
    (DESIGN.md point 7).
    """

    patch: float = 1.0
    cross_teaching: float = 0.02
    self_teaching: float = 0.002
    smoothness: float = 1e-4
    scale_band: float = 0.0
    pose_prior: float = 0.0
    sparse_depth: float = 0.0
    illumination: float = 0.0

    def __post_init__(self) -> None:
        bad = {name: getattr(self, name) for name in TERM_NAMES if not getattr(self, name) >= 0}
        if bad:
            raise ValueError(f"loss weights must be >= 0, got {bad}")

    def enabled_terms(self) -> tuple[str, ...]:
        """Names of the terms with a positive weight, in :data:`TERM_NAMES` order."""
        return tuple(name for name in TERM_NAMES if getattr(self, name) > 0)


def _check_depth(name: str, depth: torch.Tensor) -> None:
    if depth.ndim != 4 or depth.shape[1] != 1:
        raise ValueError(f"{name} must be B,1,H,W, got {tuple(depth.shape)}")


def _check_mask(mask: torch.Tensor | None, like: torch.Tensor, name: str = "mask") -> torch.Tensor:
    """Return a float 0/1 mask ``B,1,H,W`` (all ones when ``mask`` is None)."""
    if mask is None:
        return torch.ones_like(like)
    if mask.shape != like.shape:
        raise ValueError(f"{name} must be {tuple(like.shape)}, got {tuple(mask.shape)}")
    return (mask > 0.5).to(like.dtype) if mask.is_floating_point() else mask.to(like.dtype)


def _masked_median(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-image median of ``values`` ``B,1,H,W`` over ``mask`` > 0; NaN for an image with no valid pixel."""
    flat = values.flatten(1).masked_fill(mask.flatten(1) <= 0, float("nan"))
    return torch.nanmedian(flat, dim=1).values


def median_align(
    depth_src: torch.Tensor, depth_ref: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Scale each image of ``depth_src`` so its median over the valid pixels equals ``depth_ref``'s.

    Args: depth_src, depth_ref ``B,1,H,W`` (positive); mask ``B,1,H,W`` (bool or 0/1) or None (all valid).
    Returns: ``depth_src * median(depth_ref) / median(depth_src)`` per image, ``B,1,H,W``. An image with no
    valid pixel, or a non-positive median, is returned unscaled. Gradients flow as written; detach the
    inputs where the caller wants none.
    """
    _check_depth("depth_src", depth_src)
    _check_depth("depth_ref", depth_ref)
    if depth_src.shape != depth_ref.shape:
        raise ValueError(f"depth_src {tuple(depth_src.shape)} and depth_ref {tuple(depth_ref.shape)} differ")
    valid = _check_mask(mask, depth_src)
    med_src = _masked_median(depth_src, valid)
    med_ref = _masked_median(depth_ref, valid)
    ratio = med_ref / med_src
    ok = torch.isfinite(ratio) & (med_src > 0) & (med_ref > 0)
    ratio = torch.where(ok, ratio, torch.ones_like(ratio))
    return depth_src * ratio.view(-1, 1, 1, 1)


def relative_difference(depth_a: torch.Tensor, depth_b: torch.Tensor) -> torch.Tensor:
    """|a - b| / (a + b) per pixel, ``B,1,H,W`` in [0, 1) for positive depths (paper Eq. 10-11)."""
    return (depth_a - depth_b).abs() / (depth_a + depth_b).clamp(min=_EPS)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    # An all-zero mask gives 0 (with a graph), not NaN, so one empty batch cannot poison training.
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


def cross_teaching_loss(
    student_depth: torch.Tensor,
    teacher_depth: torch.Tensor,
    mask: torch.Tensor | None = None,
    only: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cross-teaching consistency (paper Eq. 10): mean over valid pixels of |D - D_hat| / (D + D_hat).

    The teacher's depth is median-aligned per image to the student's (over the valid pixels) because the two
    networks' scales differ, and the aligned teacher is detached: no gradient reaches the teacher, nor
    flows through the alignment factor. Args: ``B,1,H,W`` depths, mask ``B,1,H,W`` or None; ``only``
    ``B,1,H,W`` bool: count the difference only there, still divided by the number of valid pixels.
    Returns a scalar.
    """
    _check_depth("student_depth", student_depth)
    if teacher_depth.shape != student_depth.shape:
        raise ValueError(
            f"teacher_depth must be {tuple(student_depth.shape)}, got {tuple(teacher_depth.shape)}"
        )
    valid = _check_mask(mask, student_depth)
    teacher = median_align(teacher_depth.detach(), student_depth.detach(), valid).detach()
    difference = relative_difference(student_depth, teacher)
    if only is None:
        return _masked_mean(difference, valid)
    weight = (only.bool() & valid.bool()).to(difference.dtype)
    return (difference * weight).sum() / valid.sum().clamp(min=1)


def cost_volume_trust(
    matching_depth: torch.Tensor,
    teacher_depth: torch.Tensor,
    student_depth: torch.Tensor,
    seen: torch.Tensor,
    sample_trusted: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """ManyDepth's consistency mask: where the cost volume can be trusted, ``B,1,H,W`` bool.

    A pixel is trusted where its lowest-cost depth ``matching_depth`` and the single-frame teacher's depth
    (median-aligned per image to the student's, as cross-teaching) are within a factor of 2 of each other,
    some lookup frame sees it (``seen``), and its sample's cost volume is real (``sample_trusted`` ``B``:
    not a static-camera or zeroed-cost-volume augmentation, a lookup frame exists). All depths ``B,1,H,W``.
    """
    valid = _check_mask(mask, student_depth)
    teacher = median_align(teacher_depth.detach(), student_depth.detach(), valid)
    m = matching_depth.detach().clamp(min=_EPS)
    agree = ((m - teacher) / teacher < 1.0) & ((teacher - m) / m < 1.0)
    return agree & seen.bool() & sample_trusted.bool().view(-1, 1, 1, 1) & valid.bool()


def masked_cross_teaching_loss(
    student_depth: torch.Tensor,
    teacher_depth: torch.Tensor,
    untrusted: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cross-teaching where the cost volume is not trusted (ManyDepth's consistency loss, in the paper's
    relative form): the sum of |D - D_hat| / (D + D_hat) over the ``untrusted`` pixels ``B,1,H,W``, divided by
    the number of valid pixels, so the term shrinks as the cost volume earns trust."""
    return cross_teaching_loss(student_depth, teacher_depth, mask, only=untrusted)


def self_teaching_loss(
    depth: torch.Tensor, depth_aug: torch.Tensor, unoccluded_mask: torch.Tensor
) -> torch.Tensor:
    """Self-teaching consistency (paper Eq. 11): mean over R of |D - D_bar| / (D + D_bar).

    Args: depth ``B,1,H,W`` from the original frames (detached here: it is the reference), depth_aug
    ``B,1,H,W`` from the simulated frames (receives the gradient), unoccluded_mask R ``B,1,H,W``
    (1 = not masked by the simulator). Masked-out pixels contribute nothing. Returns a scalar.
    """
    _check_depth("depth", depth)
    if depth_aug.shape != depth.shape:
        raise ValueError(f"depth_aug must be {tuple(depth.shape)}, got {tuple(depth_aug.shape)}")
    valid = _check_mask(unoccluded_mask, depth, "unoccluded_mask")
    return _masked_mean(relative_difference(depth.detach(), depth_aug), valid)


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness (paper Eq. 12) of the mean-normalised inverse depth ``disp`` ``B,1,h,w``.

    ``image`` ``B,3,H,W`` is area-resized to the disparity's size when they differ (Monodepth2 uses the
    image at the disparity's scale). Returns a scalar.
    """
    _check_depth("disp", disp)
    if image.ndim != 4 or image.shape[0] != disp.shape[0]:
        raise ValueError(f"image must be B,C,H,W with B={disp.shape[0]}, got {tuple(image.shape)}")
    if image.shape[-2:] != disp.shape[-2:]:
        image = torch.nn.functional.interpolate(image, size=disp.shape[-2:], mode="area")
    return edge_aware_smoothness(disp, image)


def scale_band_loss(
    depth: torch.Tensor, band: tuple[float, float], mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Gauge term: squared log-distance of the batch's typical depth from the band ``[lo, hi]`` (mm).

    Monocular self-supervision fixes depth and pose translation only up to one common scale, and nothing in
    the paper's losses holds that scale: on CPU runs it drifted until the decoder's sigmoid saturated at one
    end (300 mm, then 0.8 mm), which flattens the depth maps. This term is zero while the mean over the batch
    of each image's log median depth lies inside the band, so it never biases a plausible scale or the
    frames' depths relative to each other; outside, it pulls the whole batch back.
    Args: depth ``B,1,H,W`` (mm, positive); band (lo, hi) with 0 < lo <= hi; mask ``B,1,H,W`` or None.
    Returns a scalar.
    """
    _check_depth("depth", depth)
    lo, hi = band
    if not 0 < lo <= hi:
        raise ValueError(f"scale band must satisfy 0 < lo <= hi, got {band}")
    valid = _check_mask(mask, depth)
    medians = _masked_median(depth.clamp(min=_EPS).log(), valid)
    medians = medians[torch.isfinite(medians)]
    if medians.numel() == 0:
        return depth.sum() * 0.0
    typical = medians.mean()
    log_lo, log_hi = float(torch.tensor(lo).log()), float(torch.tensor(hi).log())
    outside = torch.relu(log_lo - typical) + torch.relu(typical - log_hi)
    return outside.square()


def pose_prior_loss(
    src_from_tgt: torch.Tensor, prior: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Distance of predicted poses from classical two-view ones (:mod:`geometry.two_view`), up to scale.

    Per pose: the chordal rotation distance ``||R - R_prior||_F / (2 sqrt 2)`` (``sin(theta / 2)``, about half
    the angle in radians) plus the chord between the unit translation directions (``2 sin(phi / 2)``, about
    the angle); both grow linearly, so a few bad priors pull no harder than a few good ones. The prior's
    translation length is ignored (one view pair has no scale).
    Args: src_from_tgt ``B,S,4,4`` (predicted, with graph); prior ``B,S,4,4``; valid ``B,S`` bool or None.
    Returns the mean over the valid poses (0 with a graph when none is valid).
    """
    if src_from_tgt.ndim != 4 or src_from_tgt.shape[-2:] != (4, 4):
        raise ValueError(f"src_from_tgt must be B,S,4,4, got {tuple(src_from_tgt.shape)}")
    if prior.shape != src_from_tgt.shape:
        raise ValueError(f"prior must be {tuple(src_from_tgt.shape)}, got {tuple(prior.shape)}")
    prior = prior.to(src_from_tgt.dtype).detach()
    rot = ((src_from_tgt[..., :3, :3] - prior[..., :3, :3]).square().sum((-2, -1)) + _EPS).sqrt() / (
        2 * 2**0.5
    )
    t = src_from_tgt[..., :3, 3]
    t = t / (t.norm(dim=-1, keepdim=True) + _EPS)
    t_prior = prior[..., :3, 3] / (prior[..., :3, 3].norm(dim=-1, keepdim=True) + _EPS)
    direction = ((t - t_prior).square().sum(-1) + _EPS).sqrt()
    per_pose = rot + direction
    mask = torch.ones_like(per_pose) if valid is None else valid.to(per_pose.dtype)
    return (per_pose * mask).sum() / mask.sum().clamp(min=1.0)


def pose_fit_loss(
    src_from_tgt: torch.Tensor, fitted: torch.Tensor, trusted: torch.Tensor | None = None
) -> torch.Tensor:
    """:func:`pose_prior_loss` plus the gap ``|log l - log l_fit|`` between the translation lengths, toward
    classical poses whose length was fitted to the depth (:func:`geometry.two_view.with_fitted_length`), so
    the PoseNet's length follows the depth scale. Args as :func:`pose_prior_loss`; returns a scalar."""
    chords = pose_prior_loss(src_from_tgt, fitted, trusted)
    length = src_from_tgt[..., :3, 3].norm(dim=-1).clamp(min=_EPS).log()
    gap = (length - fitted[..., :3, 3].norm(dim=-1).clamp(min=_EPS).log().detach()).abs()
    weight = torch.ones_like(gap) if trusted is None else trusted.to(gap.dtype)
    return chords + (gap * weight).sum() / weight.sum().clamp(min=1.0)


def sparse_depth_loss(
    depth: torch.Tensor,
    points_xy: torch.Tensor,
    points_depth: torch.Tensor,
    points_valid: torch.Tensor,
    min_points: int = 5,
) -> torch.Tensor:
    """Scale-free L1 gap between ``depth`` and sparse reference depths of an arbitrary unit (e.g. COLMAP's).

    Per image, the log ratio ``r = log d(x) - log z`` at each valid point (``d`` sampled bilinearly, pixel
    centres at integers) is compared with its median over the image: the loss is the mean ``|r - median r|``,
    0 for a depth map that is the reference times any one factor. The median is detached, so the term shapes
    the depth map and leaves its scale to the other terms. Images with fewer than ``min_points`` valid points
    do not count.

    Args: depth ``B,1,H,W`` (positive); points_xy ``B,N,2`` (x, y in pixels of ``depth``); points_depth
    ``B,N``; points_valid ``B,N`` bool. Returns a scalar (0 with a graph when no image counts).
    """
    _check_depth("depth", depth)
    B, _, H, W = depth.shape
    if points_xy.shape[:1] != (B,) or points_xy.ndim != 3 or points_xy.shape[-1] != 2:
        raise ValueError(f"points_xy must be {B},N,2, got {tuple(points_xy.shape)}")
    if points_depth.shape != points_xy.shape[:2] or points_valid.shape != points_xy.shape[:2]:
        raise ValueError(
            f"points_depth and points_valid must be {tuple(points_xy.shape[:2])}, got "
            f"{tuple(points_depth.shape)} and {tuple(points_valid.shape)}"
        )
    x, y = points_xy[..., 0], points_xy[..., 1]
    inside = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    valid = points_valid.bool() & inside & (points_depth > 0)
    grid = torch.stack([x / max(W - 1, 1) * 2 - 1, y / max(H - 1, 1) * 2 - 1], -1).to(depth.dtype)
    d = F.grid_sample(depth, grid[:, :, None], align_corners=True)[:, 0, :, 0]  # B,N
    ratio = d.clamp(min=_EPS).log() - points_depth.to(depth.dtype).clamp(min=_EPS).log()
    centre = ratio.detach().masked_fill(~valid, float("nan")).nanmedian(dim=1).values  # B
    gap = (ratio - torch.nan_to_num(centre)[:, None]).abs()
    counts = valid.sum(1, keepdim=True)
    weight = (valid & (counts >= min_points)).to(depth.dtype)
    return _masked_mean(gap, weight)


def min_reprojection_loss(
    target: torch.Tensor,
    warped: torch.Tensor,
    valid: torch.Tensor | None = None,
    image_mask: torch.Tensor | None = None,
    alpha: float = 0.85,
    identity: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-pixel photometric loss, minimum over the sources (Monodepth2), for the no-patchmatch ablation.

    Args: target ``B,3,H,W``; warped ``B,S,3,H,W`` (sources warped to the target); valid ``B,S,1,H,W`` from
    :func:`geometry.warp.warp_image` or None (an invalid sample counts as +inf, so the other source wins; a
    pixel with no valid source is dropped); image_mask ``B,1,H,W`` (e.g. the field-of-view mask) or None;
    identity ``B,S,3,H,W``: the unwarped sources for Monodepth2's auto-mask (pixels that an unwarped source
    matches better than every warped one are dropped: a paused camera, texture moving with it).
    Returns a scalar.
    """
    if (
        target.ndim != 4
        or warped.ndim != 5
        or warped.shape[0] != target.shape[0]
        or warped.shape[2:] != target.shape[1:]
    ):
        raise ValueError(
            f"warped must be B,S,C,H,W matching target {tuple(target.shape)}, got {tuple(warped.shape)}"
        )
    B, S, C, H, W = warped.shape
    errors = photometric_error(warped.reshape(B * S, C, H, W), target.repeat_interleave(S, 0), alpha)
    errors = errors.reshape(B, S, 1, H, W)
    if valid is not None:
        if valid.shape != (B, S, 1, H, W):
            raise ValueError(f"valid must be {(B, S, 1, H, W)}, got {tuple(valid.shape)}")
        errors = errors.masked_fill(valid <= 0.5, float("inf"))
    best = errors.min(dim=1).values  # B,1,H,W
    keep = torch.isfinite(best).to(target.dtype)
    if identity is not None:
        if identity.shape != warped.shape:
            raise ValueError(f"identity must be {tuple(warped.shape)}, got {tuple(identity.shape)}")
        with torch.no_grad():
            ident = photometric_error(identity.reshape(B * S, C, H, W), target.repeat_interleave(S, 0), alpha)
            ident = ident.reshape(B, S, 1, H, W).min(dim=1).values
        keep = keep * (best < ident).to(target.dtype)
    if image_mask is not None:
        keep = keep * _check_mask(image_mask, keep, "image_mask")
    return _masked_mean(torch.where(keep > 0, best, torch.zeros_like(best)), keep)


def illumination_decline_loss(
    image: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    gamma: float = 2.2,
    mask: torch.Tensor | None = None,
    dark_floor: float = 0.04,
    gamma_min: float | None = None,
    gamma_steps: int = 5,
    use_normals: bool = True,
) -> torch.Tensor:
    """How far the depth is from explaining the image's shading under the endoscope's own light.

    A light at the camera centre makes linear intensity ``g * albedo * cos(theta) / r^2`` (r: distance to the
    camera, theta: between the surface normal and the ray). So ``log I_lin + 2 log r - log cos`` is the
    log albedo plus a per-image constant: the loss is its mean absolute deviation from the per-image median,
    over the pixels that count (as LightDepth, Rodriguez-Puigvert et al. 2023, with a free constant instead
    of a calibrated light). Scale-free (the constant absorbs a depth scale, the gain and the mean albedo), so
    it adds depth contrast where the photometric terms have none: the dark, textureless far lumen.
    ``image`` ``B,3,H,W`` display values (``I_lin = grey^gamma``); depth ``B,1,H,W``; K ``B,3,3``; mask
    ``B,1,H,W`` (e.g. the field of view off specular highlights). Pixels darker than ``dark_floor`` (the
    black level crushes them) or with a clipped channel do not count.

    ``gamma_min`` (None or 0: fixed) makes the gamma free in [gamma_min, gamma]: each image is scored with
    the one of ``gamma_steps`` evenly spaced gammas that fits its depth best. The gamma sets how much depth contrast
    the shading asks for (log depth follows ``gamma / 2`` times log intensity), and the camera's tone curve,
    its black level, vignetting and shadows in crevices all make the image's contrast differ from the
    geometry's; a free gamma keeps the term's pattern (where it is far) and leaves the amount, within the
    range, to the photometric terms. ``use_normals=False`` leaves out the ``cos`` term (the surface's angle
    to the light, from the depth's normals). Returns a scalar.
    """
    _check_depth("depth", depth)
    if image.ndim != 4 or image.shape[1] != 3 or image.shape[-2:] != depth.shape[-2:]:
        raise ValueError(
            f"image must be B,3,H,W matching depth {tuple(depth.shape)}, got {tuple(image.shape)}"
        )
    gammas = [float(gamma)]
    if gamma_min:  # None or 0: the gamma is fixed, as the configs' 0 says
        if not 0.0 < gamma_min <= gamma or gamma_steps < 2:
            raise ValueError(
                f"need 0 < gamma_min <= gamma and gamma_steps >= 2, got {gamma_min}, {gamma}, {gamma_steps}"
            )
        gammas = torch.linspace(gamma_min, gamma, gamma_steps).tolist()
    grey = image.mean(1, keepdim=True)
    ok = (grey > dark_floor) & (image.amax(1, keepdim=True) < 0.99)
    if mask is not None:
        ok = ok & (_check_mask(mask, depth, "mask") > 0.5)
    points = backproject(depth, K)  # B,3,H,W
    r = points.norm(dim=1, keepdim=True).clamp(min=_EPS)
    geometry_term = 2 * r.log()
    if use_normals:
        normals = kornia.geometry.depth.depth_to_normals(depth, K.to(depth.dtype))
        cos = ((normals * points).sum(1, keepdim=True) / r).abs().clamp(min=0.05)
        geometry_term = geometry_term - cos.log()
    log_grey = grey.clamp(min=dark_floor).log()
    weight = ok.to(depth.dtype)
    count = weight.flatten(1).sum(1)
    sums = []
    for g in gammas:
        residual = g * log_grey + geometry_term
        centre = residual.detach().masked_fill(~ok, float("nan")).flatten(1).nanmedian(dim=1).values
        gap = (residual - torch.nan_to_num(centre).view(-1, 1, 1, 1)).abs()
        sums.append((gap * weight).flatten(1).sum(1))  # B
    per_image = torch.stack(sums)  # G,B
    best = (per_image.detach() / count.clamp(min=1.0)).argmin(0)
    chosen = per_image.gather(0, best[None]).squeeze(0)
    # An all-masked batch gives 0 (with a graph), not NaN.
    return chosen.sum() / count.sum().clamp(min=1.0)


def total_loss(
    terms: Mapping[str, torch.Tensor], weights: LossWeights | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted total (paper Eq. 14) of the terms with a positive weight.

    Args: terms maps names in :data:`TERM_NAMES` to scalar tensors. Every term with a positive weight must be
    present; a term of weight 0 may be absent and is ignored when present. Unknown names raise (a typo would
    otherwise silently drop a term).
    Returns: the total (with graph) and a log dict with each enabled term's unweighted value and "total".
    """
    weights = LossWeights() if weights is None else weights
    unknown = set(terms) - set(TERM_NAMES)
    if unknown:
        raise ValueError(f"unknown loss terms {sorted(unknown)}; expected some of {TERM_NAMES}")
    enabled = weights.enabled_terms()
    if not enabled:
        raise ValueError("every loss weight is 0: nothing to train")
    missing = [name for name in enabled if name not in terms]
    if missing:
        raise ValueError(f"loss terms {missing} have a positive weight but were not given")
    total = None
    log: dict[str, float] = {}
    for name in enabled:
        value = terms[name]
        if value.ndim != 0:
            raise ValueError(f"loss term {name!r} must be a scalar, got shape {tuple(value.shape)}")
        weighted = getattr(weights, name) * value
        total = weighted if total is None else total + weighted
        log[name] = float(value.detach())
    log["total"] = float(total.detach())
    return total, log
