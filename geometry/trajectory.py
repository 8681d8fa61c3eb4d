"""Trajectory alignment and errors: Umeyama Sim(3)/SE(3), ATE RMSE, RPE, and the 5-frame snippet ATE.

All poses are ``N,4,4`` world_from_camera arrays (numpy, float64); camera centres are their translations.
Frames whose pose holds a NaN (e.g. not registered by COLMAP) are left out of every error here; the
functions say how many frames they used.

The snippet ATE is SfMLearner's (Zhou et al. 2017), which Monodepth2, AF-SfMLearner and the paper report:
for each snippet of 5 consecutive frames, the camera positions relative to the snippet's first frame,
first positions aligned, one scale ``sum(gt * pred) / sum(pred^2)`` fitted per snippet, and
``ate = sqrt(sum of squared position errors) / N`` with N the snippet's frame count. That is not an RMSE
(the RMSE is ``sqrt(sum / N)``, larger by sqrt(N)); both are reported.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy import stats

__all__ = [
    "Sim3",
    "mean_ci95",
    "camera_centres",
    "umeyama",
    "align_trajectory",
    "path_length",
    "absolute_trajectory_error",
    "relative_pose_error",
    "rotation_angle",
    "snippet_ate",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Sim3:
    """``x -> scale * rotation @ x + translation`` (world of the prediction -> world of the reference)."""

    scale: float
    rotation: np.ndarray  # 3,3
    translation: np.ndarray  # 3

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """Transform points ``N,3``."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    def apply_poses(self, world_from_camera: np.ndarray) -> np.ndarray:
        """Transform world_from_camera poses ``N,4,4``: centres move as points, orientations rotate.

        The result is again a rigid pose per camera (the scale only moves the centres).
        """
        T = np.array(world_from_camera, dtype=np.float64, copy=True)
        T[:, :3, :3] = self.rotation @ T[:, :3, :3]
        T[:, :3, 3] = self.apply_points(T[:, :3, 3])
        return T

    def matrix(self) -> np.ndarray:
        """The 4x4 similarity matrix."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.rotation
        M[:3, 3] = self.translation
        return M


def mean_ci95(values: Iterable[float]) -> tuple[float, float, float]:
    """Mean and 95% confidence interval ``(mean, lo, hi)`` over samples (frames or snippets).

    t-distribution with n - 1 degrees of freedom around the standard error (ddof=1), as AF-SfMLearner's
    evaluation computes it. NaNs are ignored; one sample gives a zero-width interval, none gives NaNs.
    """
    v = np.asarray(values if isinstance(values, np.ndarray) else list(values), dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(v.mean())
    if v.size == 1:
        return mean, mean, mean
    sem = float(v.std(ddof=1) / math.sqrt(v.size))
    if sem == 0.0:
        return mean, mean, mean
    lo, hi = stats.t.interval(0.95, v.size - 1, loc=mean, scale=sem)
    return mean, float(lo), float(hi)


def _summary(values: np.ndarray) -> dict:
    mean, lo, hi = mean_ci95(values)
    return {"mean": mean, "ci95": [lo, hi]}


def _check_poses(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be N,4,4 world_from_camera poses, got {T.shape}")
    return T


def _check_pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pred = _check_poses(pred, "pred")
    gt = _check_poses(gt, "gt")
    if len(pred) != len(gt):
        raise ValueError(f"pred and gt must have one pose per frame, got {len(pred)} and {len(gt)}")
    valid = np.isfinite(pred).all(axis=(1, 2)) & np.isfinite(gt).all(axis=(1, 2))
    return pred, gt, valid


def camera_centres(world_from_camera: np.ndarray) -> np.ndarray:
    """Camera centres ``N,3`` in world coordinates."""
    return _check_poses(world_from_camera, "world_from_camera")[:, :3, 3]


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares similarity (or rigid, ``with_scale=False``) transform with ``dst ~ s R src + t``.

    src, dst: matching points ``N,3`` (N >= 3, not all collinear for a unique rotation). Umeyama (1991).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src and dst must both be N,3, got {src.shape} and {dst.shape}")
    n = len(src)
    if n < 3:
        raise ValueError(f"alignment needs at least 3 point pairs, got {n}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / n
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # a reflection fits better: take the best rotation instead
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = float((xs**2).sum() / n)
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return Sim3(s, R, t)


def align_trajectory(pred: np.ndarray, gt: np.ndarray, mode: str = "sim3") -> tuple[np.ndarray, Sim3]:
    """Align predicted poses to the reference by their camera centres.

    mode: "sim3" (scale, rotation, translation; for monocular predictions), "se3" (rigid), or "none".
    Returns the aligned prediction ``N,4,4`` (NaN poses stay NaN) and the transform.
    """
    pred, gt, valid = _check_pair(pred, gt)
    if mode == "none":
        return pred.copy(), Sim3(1.0, np.eye(3), np.zeros(3))
    if mode not in ("sim3", "se3"):
        raise ValueError(f"mode must be 'sim3', 'se3' or 'none', got {mode!r}")
    sim = umeyama(pred[valid, :3, 3], gt[valid, :3, 3], with_scale=mode == "sim3")
    return sim.apply_poses(pred), sim


def path_length(world_from_camera: np.ndarray) -> float:
    """Length of the polyline through the (finite) camera centres, in the poses' unit."""
    c = camera_centres(world_from_camera)
    c = c[np.isfinite(c).all(1)]
    return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()) if len(c) > 1 else 0.0


def absolute_trajectory_error(pred: np.ndarray, gt: np.ndarray, align: str = "sim3") -> dict:
    """ATE of the camera centres after alignment (``align_trajectory``), over the frames valid in both.

    Returns ``{"rmse", "mean", "median", "max", "n_frames", "scale", "errors"}`` (errors: ``N`` per frame,
    NaN where a pose is missing; in the reference's unit).
    """
    pred, gt, valid = _check_pair(pred, gt)
    if valid.sum() < 3:
        raise ValueError(f"ATE needs at least 3 frames with both poses, got {int(valid.sum())}")
    aligned, sim = align_trajectory(pred, gt, align)
    errors = np.full(len(gt), np.nan)
    errors[valid] = np.linalg.norm(aligned[valid, :3, 3] - gt[valid, :3, 3], axis=1)
    e = errors[valid]
    return {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "max": float(e.max()),
        "n_frames": int(valid.sum()),
        "scale": sim.scale,
        "errors": errors,
    }


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) of rotations ``...,3,3``, via atan2 of sine and cosine (stable near 0 and pi)."""
    R = np.asarray(R, dtype=np.float64)
    s = np.linalg.norm(
        np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
        axis=-1,
    )
    c = np.trace(R, axis1=-2, axis2=-1) - 1.0
    return np.arctan2(s, c)


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def relative_pose_error(pred: np.ndarray, gt: np.ndarray, delta: int = 1, scale: float | None = None) -> dict:
    """RPE over frame pairs (i, i + delta): translation and rotation of ``inv(gt_rel) @ pred_rel``.

    ``*_rel = inv(T_i) @ T_{i+delta}`` (the motion in camera i's frame). The predicted translations are
    multiplied by ``scale``; None takes the Sim(3) alignment's scale (monocular predictions have none).
    Returns ``{"trans_rmse", "trans_mean", "rot_rmse_deg", "rot_mean_deg", "n_pairs", "scale"}``.
    """
    pred, gt, valid = _check_pair(pred, gt)
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    if scale is None:
        scale = align_trajectory(pred, gt, "sim3")[1].scale
    i = np.arange(len(gt) - delta)
    i = i[valid[i] & valid[i + delta]]
    if len(i) == 0:
        raise ValueError(f"no frame pair ({delta} apart) has both poses")
    gt_rel = _inv(gt[i]) @ gt[i + delta]
    pred_rel = _inv(pred[i]) @ pred[i + delta]
    pred_rel[:, :3, 3] *= scale
    E = _inv(gt_rel) @ pred_rel
    te = np.linalg.norm(E[:, :3, 3], axis=1)
    re = np.degrees(rotation_angle(E[:, :3, :3]))
    return {
        "trans_rmse": float(np.sqrt(np.mean(te**2))),
        "trans_mean": float(te.mean()),
        "rot_rmse_deg": float(np.sqrt(np.mean(re**2))),
        "rot_mean_deg": float(re.mean()),
        "n_pairs": len(i),
        "scale": float(scale),
    }


def snippet_ate(pred: np.ndarray, gt: np.ndarray, length: int = 5, include_tail: bool = True) -> dict:
    """SfMLearner / AF-SfMLearner snippet ATE, with the true RMSE beside it; mean and 95% CI over snippets.

    For each snippet of ``length`` consecutive frames starting at i: positions of its frames in camera i's
    coordinates (``inv(T_i) @ T_{i+m}``), so the first positions coincide at the origin; one scale
    ``sum(gt * pred) / sum(pred^2)`` per snippet; error e = scale * pred - gt over the snippet's N frames;
    ``ate = sqrt(sum |e|^2) / N`` (theirs), ``rmse = sqrt(sum |e|^2 / N)``, and ``re`` = mean over the N
    frames of the angle (radians) between the snippet-relative rotations (their ``compute_re``).

    ``include_tail`` reproduces their loop: it runs over every start but the last two frames, and the
    snippets near the end are shorter (down to 3 frames). Without it only full snippets are used. Snippets
    with a missing pose are skipped.

    Returns ``{"ate", "ate_rmse", "re": {"mean", "ci95"}, "n_snippets", "per_snippet": {"start", "length",
    "ate", "ate_rmse", "re", "scale"}}``.
    """
    pred, gt, valid = _check_pair(pred, gt)
    if length < 2:
        raise ValueError(f"snippet length must be >= 2, got {length}")
    n = len(gt)
    starts = range(0, n - 2) if include_tail else range(0, n - length + 1)
    rows: dict[str, list] = {"start": [], "length": [], "ate": [], "ate_rmse": [], "re": [], "scale": []}
    for i in starts:
        m = min(length, n - i)
        if not valid[i : i + m].all():
            continue
        gt_local = _inv(gt[i])[None] @ gt[i : i + m]
        pred_local = _inv(pred[i])[None] @ pred[i : i + m]
        g, p = gt_local[:, :3, 3], pred_local[:, :3, 3]
        p = p + (g[0] - p[0])  # their first-frame alignment (both are at the origin here)
        denom = float(np.sum(p**2))
        s = float(np.sum(g * p) / denom) if denom > 0 else 1.0
        sq = float(np.sum((s * p - g) ** 2))
        R_err = gt_local[:, :3, :3] @ np.swapaxes(pred_local[:, :3, :3], -1, -2)
        rows["start"].append(i)
        rows["length"].append(m)
        rows["ate"].append(math.sqrt(sq) / m)
        rows["ate_rmse"].append(math.sqrt(sq / m))
        rows["re"].append(float(rotation_angle(R_err).sum() / m))
        rows["scale"].append(s)
    if not rows["start"]:
        raise ValueError(f"no snippet of {length} frames with all poses present (got {n} frames)")
    per = {k: np.asarray(v) for k, v in rows.items()}
    return {
        "ate": _summary(per["ate"]),
        "ate_rmse": _summary(per["ate_rmse"]),
        "re": _summary(per["re"]),
        "n_snippets": len(per["start"]),
        "per_snippet": per,
    }
