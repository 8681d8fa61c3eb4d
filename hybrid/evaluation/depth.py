"""Depth metrics of the evaluation protocol (``hybrid.evaluation``) and their confidence intervals, for
dense ground truth and for sparse points (SfM, COLMAP)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np
from scipy import ndimage

from geometry.trajectory import mean_ci95

__all__ = [
    "DEPTH_METRIC_KEYS",
    "compute_depth_errors",
    "frame_depth_metrics",
    "mean_ci95",
    "summarize",
    "evaluate_depth",
    "sample_depth",
    "sparse_depth_agreement",
    "inside_prediction",
    "sparse_scores",
]

logger = logging.getLogger(__name__)

DEPTH_METRIC_KEYS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "mse")


def compute_depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """Monodepth2's errors between matching 1-D arrays of valid depths (already masked, scaled and clamped).

    Returns a dict with the keys of ``DEPTH_METRIC_KEYS``.
    """
    gt = np.asarray(gt, dtype=np.float64).ravel()
    pred = np.asarray(pred, dtype=np.float64).ravel()
    if gt.shape != pred.shape:
        raise ValueError(f"gt and pred must have the same number of values, got {gt.size} and {pred.size}")
    if gt.size == 0:
        raise ValueError("no valid depth to compare")
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    sq = diff**2
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(sq / gt)),
        "rmse": float(np.sqrt(np.mean(sq))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
        "mse": float(np.mean(sq)),
    }


def frame_depth_metrics(
    gt: np.ndarray,
    pred: np.ndarray,
    mask: np.ndarray | None = None,
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    median_scaling: bool = True,
    scale: float = 1.0,
) -> tuple[dict[str, float], float] | None:
    """Errors of one frame under the protocol; returns ``(errors, ratio)`` or None when no pixel is valid.

    gt, pred: ``H,W`` depth (mm); mask: optional ``H,W`` (nonzero = in the field of view). ``ratio`` is the
    median-scaling factor applied (``scale`` when ``median_scaling`` is False).
    """
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.ndim != 2 or gt.shape != pred.shape:
        raise ValueError(
            f"gt and pred must be H,W of the same size, got {gt.shape} and {pred.shape} "
            "(resize the prediction to the ground truth first, e.g. with geometry.camera.resize_depth)"
        )
    valid = (gt > min_depth) & (gt < max_depth) & np.isfinite(pred) & (pred > 0)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != gt.shape:
            raise ValueError(f"mask must be {gt.shape}, got {mask.shape}")
        valid &= mask.astype(bool)
    if not valid.any():
        return None
    g, p = gt[valid], pred[valid] * scale
    ratio = float(np.median(g) / np.median(p)) if median_scaling else float(scale)
    if median_scaling:
        p = p * ratio
    p = np.clip(p, min_depth, max_depth)
    return compute_depth_errors(g, p), ratio


def summarize(per_frame: Mapping[str, Sequence[float] | np.ndarray]) -> dict[str, dict]:
    """``{key: values over frames}`` -> ``{key: {"mean": m, "ci95": [lo, hi]}}`` (the metrics.json shape)."""
    out: dict[str, dict] = {}
    for key, values in per_frame.items():
        mean, lo, hi = mean_ci95(values)
        out[key] = {"mean": mean, "ci95": [lo, hi]}
    return out


def _aggregate(per_frame: dict, ratios: list, used: list, n_skipped: int, return_per_frame: bool) -> dict:
    """The metrics.json-shaped summary of per-frame errors and median-scaling ratios."""
    out: dict = summarize(per_frame)
    out["n_frames"] = len(used)
    out["n_skipped"] = n_skipped
    r = np.asarray(ratios)
    # Monodepth2 prints these: a large spread means the network's scale drifts between frames.
    out["scale_ratio"] = {"median": float(np.median(r)), "std": float(np.std(r / np.median(r)))}
    if return_per_frame:
        out["per_frame"] = per_frame
        out["frame_index"] = used
    return out


def evaluate_depth(
    gts: Iterable[np.ndarray],
    preds: Iterable[np.ndarray],
    masks: Iterable[np.ndarray | None] | None = None,
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    median_scaling: bool = True,
    scale: float = 1.0,
    return_per_frame: bool = False,
) -> dict:
    """Evaluate a sequence of frames; returns the metrics.json-shaped summary.

    gts, preds: iterables of ``H,W`` depth maps in mm (each pair of one size); masks: optional iterable of
    ``H,W`` field-of-view masks (or None per frame). Frames without a valid pixel are skipped and counted.

    Returns ``{key: {"mean", "ci95": [lo, hi]} for key in DEPTH_METRIC_KEYS, "n_frames": n, "n_skipped": k,
    "scale_ratio": {"median", "std"}}`` and, with ``return_per_frame``, ``"per_frame": {key: [..]}`` and
    ``"frame_index": [..]`` (positions of the evaluated frames in the input).
    """
    per_frame: dict[str, list[float]] = {k: [] for k in DEPTH_METRIC_KEYS}
    ratios: list[float] = []
    used: list[int] = []
    mask_iter = iter(masks) if masks is not None else None
    n_skipped = 0
    for i, (gt, pred) in enumerate(zip(gts, preds, strict=True)):
        mask = next(mask_iter) if mask_iter is not None else None
        res = frame_depth_metrics(gt, pred, mask, min_depth, max_depth, median_scaling, scale)
        if res is None:
            logger.warning(
                "frame %d has no valid ground-truth depth in (%g, %g); skipped", i, min_depth, max_depth
            )
            n_skipped += 1
            continue
        errors, ratio = res
        for k in DEPTH_METRIC_KEYS:
            per_frame[k].append(errors[k])
        ratios.append(ratio)
        used.append(i)
    if not used:
        raise ValueError(f"no frame has valid ground-truth depth in ({min_depth}, {max_depth})")
    return _aggregate(per_frame, ratios, used, n_skipped, return_per_frame)


def sample_depth(depth: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a depth map ``H,W`` at pixels ``N,2`` (x, y; pixel centres at integers).

    Points outside ``[0, W-1] x [0, H-1]`` give NaN.
    """
    depth = np.asarray(depth, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    h, w = depth.shape
    inside = (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)
    out = np.full(len(xy), np.nan)
    if inside.any():
        coords = np.stack([xy[inside, 1], xy[inside, 0]])
        out[inside] = ndimage.map_coordinates(depth, coords, order=1, mode="nearest")
    return out


def sparse_depth_agreement(
    pred_depths: Sequence[np.ndarray],
    sparse_xy: Sequence[np.ndarray],
    sparse_depths: Sequence[np.ndarray],
    min_points: int = 5,
    return_per_frame: bool = False,
) -> dict:
    """Agreement of dense predictions with sparse depths (e.g. COLMAP's points seen in each frame).

    pred_depths: per frame ``H,W``; sparse_xy: per frame ``N_i,2`` pixel positions (x, y; pixel centres at
    integers, i.e. COLMAP's keypoints minus 0.5); sparse_depths: per frame ``N_i`` depths along the camera's
    z axis, in any unit. Per frame the prediction is sampled bilinearly at the points, median-scaled to the
    sparse depths, and compared with ``compute_depth_errors`` (no depth range and no clamp: the sparse
    depths' unit is arbitrary). Frames with fewer than ``min_points`` usable points are skipped. abs_rel,
    rmse_log and a1..a3 are scale-free; sq_rel, rmse and mse are in the sparse depths' unit.

    Returns the same shape as ``evaluate_depth``.
    """
    if not (len(pred_depths) == len(sparse_xy) == len(sparse_depths)):
        raise ValueError(
            f"pred_depths, sparse_xy and sparse_depths must have one entry per frame, got "
            f"{len(pred_depths)}, {len(sparse_xy)}, {len(sparse_depths)}"
        )
    per_frame: dict[str, list[float]] = {k: [] for k in DEPTH_METRIC_KEYS}
    ratios, used = [], []
    for i, (pred, xy, z) in enumerate(zip(pred_depths, sparse_xy, sparse_depths)):
        z = np.asarray(z, dtype=np.float64).ravel()
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if len(z) != len(xy):
            raise ValueError(f"frame {i}: {len(xy)} pixel positions but {len(z)} depths")
        p = sample_depth(pred, xy)
        ok = np.isfinite(p) & (p > 0) & np.isfinite(z) & (z > 0)
        if ok.sum() < min_points:
            continue
        ratio = float(np.median(z[ok]) / np.median(p[ok]))
        errors = compute_depth_errors(z[ok], p[ok] * ratio)
        for k in DEPTH_METRIC_KEYS:
            per_frame[k].append(errors[k])
        ratios.append(ratio)
        used.append(i)
    if not used:
        raise ValueError(f"no frame has {min_points} or more sparse points inside the image")
    return _aggregate(per_frame, ratios, used, len(pred_depths) - len(used), return_per_frame)


def inside_prediction(depth: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Points whose bilinear sample uses only predicted pixels (not the zero border outside the mask)."""
    valid = (np.asarray(depth) > 0).astype(np.float64)
    h, w = valid.shape
    inside = (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)
    out = np.zeros(len(xy), bool)
    if inside.any():
        v = ndimage.map_coordinates(valid, [xy[inside, 1], xy[inside, 0]], order=1, mode="nearest")
        out[inside] = v > 1 - 1e-6
    return out


def sparse_scores(
    depth_of: Callable[[int], np.ndarray],
    points: dict[int, tuple[np.ndarray, np.ndarray]],
    min_points: int = 5,
    with_constant: bool = False,
) -> dict:
    """``sparse_depth_agreement`` over frames, one depth map in memory at a time.

    points: ``{frame: (xy M,2 in pixels of the depth maps, z M)}``. Returns the ``evaluate_depth`` shape;
    ``with_constant`` adds ``"constant"``: the same for one depth wherever the map predicts (the baseline a
    depth map must beat), from the same read of each map.
    """
    kinds = ("prediction", "constant") if with_constant else ("prediction",)
    per_frame = {kind: {k: [] for k in DEPTH_METRIC_KEYS} for kind in kinds}
    ratios: dict[str, list[float]] = {kind: [] for kind in kinds}
    used, skipped = [], 0
    for i in sorted(points):
        xy, z = points[i]
        depth = depth_of(i)
        keep = inside_prediction(depth, np.asarray(xy, float).reshape(-1, 2)) & (np.asarray(z) > 0)
        if keep.sum() < min_points:
            skipped += 1
            continue
        maps = {"prediction": depth, "constant": (np.asarray(depth) > 0).astype(np.float32)}
        for kind in kinds:
            r = sparse_depth_agreement([maps[kind]], [xy[keep]], [z[keep]], min_points, return_per_frame=True)
            for k in DEPTH_METRIC_KEYS:
                per_frame[kind][k].append(r["per_frame"][k][0])
            ratios[kind].append(r["scale_ratio"]["median"])
        used.append(i)
    if not used:
        raise ValueError(f"no frame has {min_points} or more points inside the predicted depth")
    outs = {}
    for kind in kinds:
        out = summarize(per_frame[kind])
        r = np.asarray(ratios[kind])
        out.update(
            n_frames=len(used),
            n_skipped=skipped,
            scale_ratio={"median": float(np.median(r)), "std": float(np.std(r / np.median(r)))},
        )
        outs[kind] = out
    if with_constant:
        outs["prediction"]["constant"] = outs["constant"]
    return outs["prediction"]
