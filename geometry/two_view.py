"""Classical two-view relative pose: dense optical flow (OpenCV DIS) -> essential matrix (RANSAC) -> R, t.

Used as a pose prior while training (``hybrid.data.samples``, ``learning.losses.pose_prior_loss``): from
scratch on a CPU budget a PoseNet learns from the photometric loss alone far too slowly (after 1000 steps its
translation direction was off by 20-50 degrees on synthetic frames, while this estimate is off by ~7 at a
3-frame step; ``benchmarks/two_view_pose.py``). The translation comes out as a unit direction: a single view
pair has no scale.

Convention: ``relative_pose(img_a, img_b, K)`` returns ``b_from_a`` (points in camera a to camera b), the
direction of ``src_from_tgt`` when ``a`` is the target.

:func:`fit_translation_length` gives the pair its missing length: the one that makes a depth map of frame a
(a network's prediction, in its own scale) reproduce the flow correspondences under the rotation and the
direction. Warping with that pose trains the depth map's shape without a PoseNet in the loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "TwoViewPose",
    "relative_pose",
    "translation_parallax",
    "DepthPose",
    "depth_relative_pose",
    "flow_correspondences",
    "prior_tensors",
    "fit_translation_length",
    "with_fitted_length",
    "with_translation_length",
    "fitted_priors",
]


@dataclass(frozen=True)
class TwoViewPose:
    """Result of :func:`relative_pose`.

    b_from_a: ``4,4`` float64, rotation and unit translation; the identity when no essential matrix was fitted
        (too little flow, too few points, RANSAC failure).
    ok: the estimate is trustworthy: enough flow to see parallax and enough RANSAC inliers.
    median_flow: median flow magnitude in pixels; inlier_ratio: RANSAC inliers / correspondences.
    points_a, points_b: ``N,2`` float32 pixel correspondences (x, y) that the pose explains (the inliers of
        the pose, at most ``max_points``, a fixed sample); ``0,2`` when no pose was fitted.
    """

    b_from_a: np.ndarray
    ok: bool
    median_flow: float
    inlier_ratio: float
    points_a: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    points_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"image must be H,W,3, got {image.shape}")
    if image.dtype != np.uint8:
        image = (np.clip(image, 0, 1) * 255).round().astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def _gradient(image: np.ndarray) -> np.ndarray:
    """Intensity gradient magnitude ``H,W`` in grey levels (of 255) per pixel (Sobel 3x3 over its weight 8)."""
    gray = _gray(image).astype(np.float32)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    return np.hypot(gx, cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)) / 8


def flow_correspondences(
    image_a: np.ndarray,
    image_b: np.ndarray,
    mask: np.ndarray | None = None,
    grid_step: int = 3,
    border: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """DIS optical flow from a to b sampled every ``grid_step`` pixels (``border`` pixels in from the edges,
    inside ``mask`` when given): pixel positions ``N,2`` (x, y) in a and where they land in b, float64."""
    gray_a, gray_b = _gray(image_a), _gray(image_b)
    H, W = gray_a.shape
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(gray_a, gray_b, None)
    ys, xs = np.mgrid[border : H - border : grid_step, border : W - border : grid_step]
    ys, xs = ys.ravel(), xs.ravel()
    if mask is not None:
        keep = np.asarray(mask, dtype=bool)[ys, xs]
        ys, xs = ys[keep], xs[keep]
    p_a = np.stack([xs, ys], 1).astype(np.float64)
    return p_a, p_a + flow[ys, xs].astype(np.float64)


@dataclass(frozen=True)
class DepthPose:
    """Result of :func:`depth_relative_pose`: ``b_from_a`` ``4,4`` (identity when not ok), ``ok``, the PnP
    inliers, and ``scale_b``: the factor that brings frame b's depth map to frame a's scale (the median over
    the inliers of their depth in b by the pose over b's depth map there; 1.0 without ``depth_b``)."""

    b_from_a: np.ndarray
    ok: bool
    inliers: int
    scale_b: float = 1.0


def depth_relative_pose(
    image_a: np.ndarray,
    image_b: np.ndarray,
    depth_a: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray | None = None,
    depth_b: np.ndarray | None = None,
    grid_step: int = 3,
    threshold_px: float = 0.5,
    min_inliers: int = 50,
    min_gradient: float = 0.5,
) -> DepthPose:
    """Relative pose ``b_from_a`` of two frames from frame a's depth map: PnP on DIS flow.

    Each flow correspondence's pixel in a is back-projected with ``depth_a`` ``H,W`` (0 = unknown) and K; RANSAC
    PnP (EPnP, ``threshold_px``) and a Levenberg-Marquardt refinement on its inliers give the pose, whose
    translation is in the depth's unit: scaling the depth scales it. Not ok (identity) with fewer than
    ``min_inliers`` inliers or when PnP fails. With ``depth_b`` the result also says how b's depth map's
    scale compares with a's (``DepthPose.scale_b``), so a chain of steps can keep one scale. Pixels of a
    whose intensity gradient, or whose match's in b, is below ``min_gradient`` grey levels (of 255) per pixel
    are left out: the flow
    there is filled in, not measured, and a featureless pair would otherwise read as no motion.
    """
    if depth_a.shape != image_a.shape[:2]:
        raise ValueError(f"depth_a is {depth_a.shape}, the frames {image_a.shape[:2]}")
    K = np.asarray(K, np.float64)
    p_a, p_b = flow_correspondences(image_a, image_b, mask, grid_step)
    xs, ys = p_a[:, 0].astype(int), p_a[:, 1].astype(int)
    h, w = depth_a.shape
    xb = np.clip(np.round(p_b[:, 0]).astype(int), 0, w - 1)
    yb = np.clip(np.round(p_b[:, 1]).astype(int), 0, h - 1)
    textured = (_gradient(image_a)[ys, xs] >= min_gradient) & (_gradient(image_b)[yb, xb] >= min_gradient)
    d = depth_a[ys, xs].astype(np.float64)
    keep = np.isfinite(d) & (d > 0) & textured
    if keep.sum() < min_inliers:
        return DepthPose(np.eye(4), False, 0)
    X = d[keep, None] * (np.c_[p_a[keep], np.ones(int(keep.sum()))] @ np.linalg.inv(K).T)
    p_b = p_b[keep]
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        X, p_b, K, None, reprojectionError=threshold_px, iterationsCount=200, flags=cv2.SOLVEPNP_EPNP
    )
    if not ok or inliers is None or len(inliers) < min_inliers:
        return DepthPose(np.eye(4), False, 0 if inliers is None else len(inliers))
    idx = inliers[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(X[idx], p_b[idx], K, None, rvec, tvec)
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(rvec)[0]
    out[:3, 3] = tvec.ravel()
    scale_b = 1.0
    if depth_b is not None:
        z_b = (X[idx] @ out[:3, :3].T + out[:3, 3])[:, 2]
        h, w = depth_b.shape
        u = np.clip(np.round(p_b[idx]).astype(int), 0, [w - 1, h - 1])
        at_b = depth_b[u[:, 1], u[:, 0]].astype(np.float64)
        good = (at_b > 0) & (z_b > 0)
        if good.sum() >= min_inliers:
            scale_b = float(np.median(z_b[good] / at_b[good]))
    return DepthPose(out, True, len(idx), scale_b)


def relative_pose(
    image_a: np.ndarray,
    image_b: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray | None = None,
    grid_step: int = 3,
    min_flow: float = 1.0,
    min_inlier_ratio: float = 0.5,
    ransac_threshold: float = 0.5,
    max_homography_ratio: float = 0.9,
    max_points: int = 256,
) -> TwoViewPose:
    """Relative pose ``b_from_a`` of two frames ``H,W,3`` (uint8, or float in [0, 1]) with intrinsics ``K``.

    DIS optical flow from a to b is sampled on a grid (every ``grid_step`` pixels, inside ``mask`` when
    given), an essential matrix is fitted with RANSAC (threshold in pixels) and decomposed with the cheirality
    check. ``ok`` is False when the median flow is below ``min_flow`` pixels (a pause: the translation
    direction is noise), fewer than ``min_inlier_ratio`` of the correspondences are inliers, or a homography
    fitted the same way keeps at least ``max_homography_ratio`` times as many inliers (a near-planar view).
    """
    if image_a.shape != image_b.shape:
        raise ValueError(f"images differ in shape: {image_a.shape} vs {image_b.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3,3, got {K.shape}")
    p_a, p_b = flow_correspondences(image_a, image_b, mask, grid_step)
    identity = np.eye(4)
    if len(p_a) < 16:
        return TwoViewPose(identity, False, 0.0, 0.0)
    median_flow = float(np.median(np.linalg.norm(p_b - p_a, axis=1)))
    if median_flow < min_flow:
        return TwoViewPose(identity, False, median_flow, 0.0)
    E, inliers = cv2.findEssentialMat(p_a, p_b, K, cv2.RANSAC, 0.999, ransac_threshold)
    if E is None or E.shape != (3, 3):
        return TwoViewPose(identity, False, median_flow, 0.0)
    _, R, t, pose_inliers = cv2.recoverPose(E, p_a, p_b, K, mask=inliers)
    ratio = float((pose_inliers > 0).sum()) / len(p_a)
    # A homography that explains the flow about as well means a (near-)planar view or too little parallax:
    # the essential matrix is then ill-conditioned and its translation direction unreliable.
    _, h_inliers = cv2.findHomography(p_a, p_b, cv2.RANSAC, ransac_threshold)
    h_ratio = 0.0 if h_inliers is None else float(h_inliers.sum()) / len(p_a)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t.ravel() / max(np.linalg.norm(t), 1e-12)
    ok = ratio >= min_inlier_ratio and h_ratio < max_homography_ratio * ratio
    keep = np.flatnonzero(pose_inliers.ravel() > 0)
    if len(keep) > max_points:  # a fixed, spread-out subset: every n-th inlier in raster order
        keep = keep[np.linspace(0, len(keep) - 1, max_points).round().astype(int)]
    return TwoViewPose(
        out, ok, median_flow, ratio, p_a[keep].astype(np.float32), p_b[keep].astype(np.float32)
    )


def translation_parallax(est: TwoViewPose, K: np.ndarray) -> float:
    """How far the translation alone moves the pixels of ``est`` (a :func:`relative_pose` result): the median
    over its correspondences of ``|x_b - pi(K R K^-1 x_a)|``, in pixels. The rotation moves every pixel
    whatever its depth, so only this part of the flow tells depths apart (the parallax a plane sweep sees);
    it is the raw median flow where no essential matrix was fitted (a pause: below ``min_flow``)."""
    if len(est.points_a) == 0:
        return float(est.median_flow)
    K = np.asarray(K, dtype=np.float64)
    H = K @ est.b_from_a[:3, :3] @ np.linalg.inv(K)  # the infinite homography: the flow of a pure rotation
    a = np.concatenate([est.points_a, np.ones((len(est.points_a), 1))], axis=1) @ H.T
    rotated = a[:, :2] / np.clip(a[:, 2:], 1e-9, None)
    return float(np.median(np.linalg.norm(est.points_b - rotated, axis=1)))


def prior_tensors(
    est: TwoViewPose, max_points: int, trusted: bool = True
) -> tuple[torch.Tensor, bool, torch.Tensor, torch.Tensor]:
    """A two-view pose as the batch's prior entries (``learning.batch``): ``b_from_a`` ``4,4`` float32, whether
    it is trusted (``est.ok`` and ``trusted``), its correspondences ``2,max_points,2`` (a's pixels, b's
    pixels; zero padding) and their weights ``max_points`` (1 = a correspondence, 0 = padding)."""
    n = min(len(est.points_a), max_points)
    points = torch.zeros(2, max_points, 2)
    points[0, :n] = torch.from_numpy(np.asarray(est.points_a[:n], np.float32))
    points[1, :n] = torch.from_numpy(np.asarray(est.points_b[:n], np.float32))
    weights = (torch.arange(max_points) < n).float()
    return torch.from_numpy(est.b_from_a).float(), bool(est.ok and trusted), points, weights


def fit_translation_length(
    depth: torch.Tensor,
    points_a: torch.Tensor,
    points_b: torch.Tensor,
    b_from_a: torch.Tensor,
    K: torch.Tensor,
    weights: torch.Tensor | None = None,
    iterations: int = 4,
    scale_px: float = 1.0,
) -> torch.Tensor:
    """Length of the translation of ``b_from_a`` that makes ``depth`` of frame a explain the correspondences.

    A point ``x_a`` with depth ``d`` back-projects to ``X = d K^-1 x_a``; in b it lands at
    ``pi(K (R X + s t))`` with the unit direction ``t``. The reprojection equations are linear in the length
    ``s``, solved in closed form by iteratively reweighted least squares (Cauchy weights, ``scale_px``) on
    residuals normalised to pixels. Scaling ``depth`` scales the result by the same factor.

    Args: depth ``B,1,H,W`` (> 0) of frame a; points_a, points_b ``B,N,2`` pixels (x, y); b_from_a ``B,4,4``
    with unit (or any) translation direction; K ``B,3,3``; weights ``B,N`` (0 = padding) or None.
    Returns: ``B`` lengths (>= 0, in the unit of ``depth``; 0 where no point has weight). No gradient flows
    to ``depth`` through the fit, so call it with a detached depth.
    """
    if depth.ndim != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be B,1,H,W, got {tuple(depth.shape)}")
    B, _, H, W = depth.shape
    if (
        points_a.shape != points_b.shape
        or points_a.ndim != 3
        or points_a.shape[0] != B
        or points_a.shape[2] != 2
    ):
        raise ValueError(
            f"points_a and points_b must both be B,N,2 with B = {B}, got {tuple(points_a.shape)} and "
            f"{tuple(points_b.shape)}"
        )
    if b_from_a.shape != (B, 4, 4) or K.shape != (B, 3, 3):
        raise ValueError(
            f"b_from_a must be {B},4,4 and K {B},3,3, got {tuple(b_from_a.shape)}, {tuple(K.shape)}"
        )
    depth = depth.detach()
    w0 = points_a.new_ones(points_a.shape[:2]) if weights is None else weights.to(points_a.dtype)
    grid = torch.stack([points_a[..., 0] / (W - 1) * 2 - 1, points_a[..., 1] / (H - 1) * 2 - 1], -1)
    d = F.grid_sample(depth, grid[:, :, None].to(depth.dtype), align_corners=True)[:, 0, :, 0]  # B,N
    homogeneous = torch.cat([points_a, torch.ones_like(points_a[..., :1])], -1)
    X = d[..., None] * (homogeneous @ torch.linalg.inv(K).transpose(-1, -2))  # B,N,3 in camera a
    q = X @ (K @ b_from_a[:, :3, :3]).transpose(-1, -2)  # K R X
    w = (K @ b_from_a[:, :3, 3:])[:, None, :, 0]  # K t, B,1,3
    z = q[..., 2].clamp(min=1e-9)
    # x_b (q_z + s w_z) = q_x + s w_x  ->  s c = e, both divided by q_z so the residual is in pixels.
    c = torch.cat(
        [(points_b[..., 0] * w[..., 2] - w[..., 0]) / z, (points_b[..., 1] * w[..., 2] - w[..., 1]) / z], 1
    )
    e = torch.cat([q[..., 0] / z - points_b[..., 0], q[..., 1] / z - points_b[..., 1]], 1)
    valid = ((d > 0) & (q[..., 2] > 0)).to(c.dtype) * w0
    weight = torch.cat([valid, valid], 1)
    length = c.new_zeros(B)
    for _ in range(max(1, iterations)):
        length = (weight * c * e).sum(1) / (weight * c * c).sum(1).clamp(min=1e-12)
        residual = c * length[:, None] - e
        weight = torch.cat([valid, valid], 1) / (1.0 + (residual / scale_px) ** 2)
    return length.clamp(min=0.0)


def with_fitted_length(
    depth: torch.Tensor,
    b_from_a: torch.Tensor,
    points: torch.Tensor,
    K: torch.Tensor,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """``b_from_a`` ``B,4,4`` with its translation rescaled to :func:`fit_translation_length`'s length for
    ``depth`` ``B,1,H,W`` (detached); points ``B,2,N,2`` (frame a's pixels, then frame b's), weights ``B,N``."""
    if points.ndim != 4 or points.shape[1] != 2:
        raise ValueError(f"points must be B,2,N,2, got {tuple(points.shape)}")
    b_from_a = b_from_a.to(depth.dtype)
    points = points.to(depth.dtype)
    unit = with_translation_length(b_from_a, torch.ones_like(b_from_a[:, 0, 0]))
    length = fit_translation_length(depth, points[:, 0], points[:, 1], unit, K, weights=weights)
    return with_translation_length(unit, length)


def with_translation_length(b_from_a: torch.Tensor, length: torch.Tensor) -> torch.Tensor:
    """``b_from_a`` ``...,4,4`` with its rotation and translation direction kept and the translation's length
    set to ``length`` ``...`` (a zero translation stays zero)."""
    t = b_from_a[..., :3, 3]
    direction = t / t.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    out = b_from_a.clone()
    out[..., :3, 3] = direction * length.to(b_from_a.dtype)[..., None]
    return out


def fitted_priors(
    depth: torch.Tensor,
    priors: torch.Tensor,
    valid: torch.Tensor,
    points: torch.Tensor,
    weights: torch.Tensor,
    K: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`with_fitted_length` for the S priors of a batch, and where they can be trusted.

    Args: depth ``B,1,H,W`` of the target; priors ``B,S,4,4`` (target -> source); valid ``B,S`` bool (the
    two-view check); points ``B,S,2,N,2``; weights ``B,S,N``; K ``B,3,3``.
    Returns: fitted ``B,S,4,4`` and trusted ``B,S`` (valid and a positive fitted length).
    """
    fitted = torch.stack(
        [
            with_fitted_length(depth, priors[:, j], points[:, j], K, weights[:, j])
            for j in range(priors.shape[1])
        ],
        1,
    )
    return fitted, valid.bool() & (fitted[..., :3, 3].norm(dim=-1) > 0)
