"""Classical two-view relative pose: dense optical flow (OpenCV DIS) -> essential matrix (RANSAC) -> R, t.

Used as a pose prior while training (``hybrid.data.samples``, ``learning.losses.pose_prior_loss``): from
scratch on a CPU budget a PoseNet learns from the photometric loss alone far too slowly (after 1000 steps its
translation direction was off by 20-50 degrees on synthetic frames, while this estimate is off by ~7 at a
3-frame step; ``benchmarks/two_view_pose.py``). The translation comes out as a unit direction: a single view
pair has no scale.

Convention: ``relative_pose(img_a, img_b, K)`` returns ``b_from_a`` (points in camera a to camera b), the
direction of ``src_from_tgt`` when ``a`` is the target.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["TwoViewPose", "relative_pose"]


@dataclass(frozen=True)
class TwoViewPose:
    """Result of :func:`relative_pose`.

    b_from_a: ``4,4`` float64, rotation and unit translation; the identity when no essential matrix was fitted
        (too little flow, too few points, RANSAC failure).
    ok: the estimate is trustworthy: enough flow to see parallax and enough RANSAC inliers.
    median_flow: median flow magnitude in pixels; inlier_ratio: RANSAC inliers / correspondences.
    """

    b_from_a: np.ndarray
    ok: bool
    median_flow: float
    inlier_ratio: float


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"image must be H,W,3, got {image.shape}")
    if image.dtype != np.uint8:
        image = (np.clip(image, 0, 1) * 255).round().astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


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
    gray_a, gray_b = _gray(image_a), _gray(image_b)
    H, W = gray_a.shape
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(gray_a, gray_b, None)
    border = 4
    ys, xs = np.mgrid[border : H - border : grid_step, border : W - border : grid_step]
    ys, xs = ys.ravel(), xs.ravel()
    if mask is not None:
        keep = np.asarray(mask, dtype=bool)[ys, xs]
        ys, xs = ys[keep], xs[keep]
    identity = np.eye(4)
    if len(xs) < 16:
        return TwoViewPose(identity, False, 0.0, 0.0)
    p_a = np.stack([xs, ys], 1).astype(np.float64)
    f = flow[ys, xs].astype(np.float64)
    p_b = p_a + f
    median_flow = float(np.median(np.linalg.norm(f, axis=1)))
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
    return TwoViewPose(out, ok, median_flow, ratio)
