"""The field of view of an endoscope's frames, found from the frames themselves.

A rigid endoscope images a round (or clipped-round, or rectangular) field of view onto a larger sensor; the
rest of the frame is black in every frame. :func:`fov_mask_from_frames` finds that border: the pixels dark in
every sampled frame that connect to the frame's edge, with the valid region closed to its convex hull, so a
dark lumen that touches the rim in every frame cannot bite into it (every optical field of view is convex).
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

__all__ = ["fov_mask_from_frames", "DARK_LEVEL", "MIN_BORDER_FRACTION"]

DARK_LEVEL = 24  # 8-bit: the brightest channel of a border pixel stays below this in every frame
MIN_BORDER_FRACTION = 0.02  # a border must cover this share of the frame, and at least two of its corners
_WORK_SIDE = 480  # the frames are examined at this longer side (speed; the mask is upsampled after)


def fov_mask_from_frames(
    frames: Iterable[np.ndarray], dark_level: int = DARK_LEVEL, margin: float = 0.004
) -> np.ndarray | None:
    """The field of view ``H,W`` bool (True = scene) of uint8 ``H,W,3`` frames, or None when they have no
    black border (a frame filled to its corners).

    A pixel is border when its brightest channel is below ``dark_level`` in every frame and it connects to
    the frame's edge through such pixels; a border must cover ``MIN_BORDER_FRACTION`` of the frame and at least
    two corners. The scene is the convex hull of the largest non-border region, shrunk by ``margin`` of the
    frame diagonal so the rim's blur and compression halo stay out. Frames are compared at a longer side of
    480 px; the result is at the frames' own size.
    """
    peak = None
    size = None
    for im in frames:
        im = np.asarray(im)
        if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise ValueError(f"frames must be uint8 H,W,3, got {im.dtype} {im.shape}")
        if size is None:
            size = im.shape[:2]
        elif im.shape[:2] != size:
            raise ValueError(f"frames differ in size: {im.shape[:2]} and {size}")
        H, W = size
        s = min(1.0, _WORK_SIDE / max(H, W))
        small = cv2.resize(im, (max(8, round(W * s)), max(8, round(H * s))), interpolation=cv2.INTER_AREA)
        brightest = small.max(axis=2)
        peak = brightest if peak is None else np.maximum(peak, brightest)
    if peak is None:
        raise ValueError("no frames given")
    H, W = size
    h, w = peak.shape
    dark = (cv2.medianBlur(peak, 5) < dark_level).astype(np.uint8)
    _, labels = cv2.connectedComponents(dark, connectivity=4)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    edge = edge[edge > 0]
    border = np.isin(labels, edge) & (dark > 0)
    corner = max(2, round(0.03 * min(h, w)))
    corners_dark = sum(
        border[ys, xs].mean() > 0.5
        for ys, xs in (
            (slice(0, corner), slice(0, corner)),
            (slice(0, corner), slice(w - corner, w)),
            (slice(h - corner, h), slice(0, corner)),
            (slice(h - corner, h), slice(w - corner, w)),
        )
    )
    if border.mean() < MIN_BORDER_FRACTION or corners_dark < 2:
        return None
    count, scene_labels, stats, _ = cv2.connectedComponentsWithStats(
        (~border).astype(np.uint8), connectivity=4
    )
    if count < 2:
        return None
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    ys, xs = np.nonzero(scene_labels == largest)
    # The hull in full-resolution pixel coordinates (pixel centres at integers on both grids).
    pts = np.stack([(xs + 0.5) * W / w - 0.5, (ys + 0.5) * H / h - 0.5], axis=1)
    hull = cv2.convexHull(np.round(pts).astype(np.int32))
    mask = np.zeros((H, W), np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    shrink = round(margin * float(np.hypot(H, W)) + 0.5 * max(W / w, H / h))
    if shrink > 0:
        mask = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * shrink + 1, 2 * shrink + 1)))
    return mask.astype(bool) if mask.any() else None
