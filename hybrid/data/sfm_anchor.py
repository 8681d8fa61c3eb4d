"""A sequence's own COLMAP reconstruction as training targets for per-video adaptation.

COLMAP (``geometry.sfm.run_colmap``, known K, the field-of-view mask) reconstructs the frames; its poses and the
depths of its sparse points, mapped into the pixels of the network's frames, become the batch's pose prior
(``pose_prior*``: the relative pose with a unit translation and the tracks both frames see, so that
``geometry.two_view.fitted_priors`` fits the length to the current depth, as for the two-view prior) and its
sparse depths (``sparse_*``, for ``learning.losses.sparse_depth_loss``). Both are in COLMAP's arbitrary unit
and world frame; nothing downstream needs more than ratios. No ground truth is read: the targets come from
the video itself.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import torch

from geometry.sfm import SfmResult, run_colmap
from hybrid.data.sequence import Sequence

__all__ = ["SPARSE_POINTS", "SfmAnchor", "colmap_frames", "colmap_sequence", "sfm_anchor"]

SPARSE_POINTS = 256  # sparse depths kept per target (the sinus sequence's frames see about 80-150)
MIN_SHARED_POINTS = 8  # tracks a frame pair must share for its pose to be used
COLMAP_MAX_SIZE = 1024  # COLMAP runs on frames at most this large (as hybrid.evaluate --colmap)


def colmap_frames(seq: Sequence, max_size: int = COLMAP_MAX_SIZE) -> Sequence:
    """``seq`` resized so that its larger side is at most ``max_size`` (itself when it already is); K and
    mask follow."""
    H, W = seq.size
    s = min(1.0, max_size / max(H, W))
    return seq if s >= 1.0 else seq.resized(max(8, round(W * s)), max(8, round(H * s)))


def colmap_sequence(
    frames: Sequence,
    work_dir: str | os.PathLike,
    min_tri_angle: float = 4.0,
    image_names: list[str] | None = None,
) -> SfmResult:
    """COLMAP on ``frames`` (K known, their mask; :func:`colmap_frames` sizes them), each frame matched with the
    next 10: what the adaptation's targets and ``hybrid.evaluate --colmap`` both run. Raises
    ``geometry.sfm.SfmError`` when COLMAP reconstructs nothing."""
    return run_colmap(
        list(frames.iter_images()),
        frames.require_K(),
        work_dir,
        image_names=image_names,
        mask=frames.mask,
        overlap=10,
        init_min_tri_angle=min_tri_angle,
    )


@dataclass(frozen=True, eq=False)
class SfmAnchor:
    """COLMAP's reconstruction of a sequence in the pixels of its network-size frames.

    Attributes:
        world_from_camera: ``N,4,4`` poses (COLMAP world and unit); all-NaN for unregistered frames.
        xy: per frame ``M_i,2`` pixel positions (x, y) of its points in the network frames.
        z: per frame ``M_i`` their depths in the camera (COLMAP unit).
        point: per frame ``M_i`` their point ids, to find the tracks two frames share.
        stats: what COLMAP found (frames registered, points, reprojection error), for the report.
    """

    world_from_camera: np.ndarray
    xy: list[np.ndarray]
    z: list[np.ndarray]
    point: list[np.ndarray]
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.world_from_camera)

    def registered(self, i: int) -> bool:
        return bool(np.isfinite(self.world_from_camera[i]).all())

    def depth_entries(self, t: int, count: int = SPARSE_POINTS) -> tuple[torch.Tensor, ...]:
        """Frame t's points as the batch's ``sparse_xy`` ``Q,2``, ``sparse_depth`` ``Q`` and ``sparse_valid``
        ``Q`` (Q = ``count``; zero padding; evenly thinned when the frame sees more)."""
        xy, z = self.xy[t], self.z[t]
        if len(z) > count:
            keep = np.linspace(0, len(z) - 1, count).round().astype(int)
            xy, z = xy[keep], z[keep]
        n = len(z)
        out_xy, out_z = torch.zeros(count, 2), torch.zeros(count)
        out_xy[:n] = torch.from_numpy(np.asarray(xy, np.float32))
        out_z[:n] = torch.from_numpy(np.asarray(z, np.float32))
        return out_xy, out_z, torch.arange(count) < n

    def pose_entries(
        self, t: int, j: int, count: int
    ) -> tuple[torch.Tensor, bool, torch.Tensor, torch.Tensor]:
        """The pose prior of target t and source j in the batch's form (``geometry.two_view.prior_tensors``):
        ``src_from_tgt`` ``4,4`` with a unit translation, whether it is usable (both frames registered, a
        baseline, at least ``MIN_SHARED_POINTS`` shared tracks), the shared tracks ``2,count,2`` (target
        pixels, source pixels) and their weights ``count``."""
        points = torch.zeros(2, count, 2)
        weights = torch.zeros(count)
        if t == j or not (self.registered(t) and self.registered(j)):
            return torch.eye(4), False, points, weights
        src_from_tgt = np.linalg.inv(self.world_from_camera[j]) @ self.world_from_camera[t]
        length = np.linalg.norm(src_from_tgt[:3, 3])
        _, in_t, in_j = np.intersect1d(self.point[t], self.point[j], return_indices=True)
        if length <= 1e-12 or len(in_t) < MIN_SHARED_POINTS:
            return torch.eye(4), False, points, weights
        src_from_tgt[:3, 3] /= length
        if len(in_t) > count:
            keep = np.linspace(0, len(in_t) - 1, count).round().astype(int)
            in_t, in_j = in_t[keep], in_j[keep]
        n = len(in_t)
        points[0, :n] = torch.from_numpy(np.asarray(self.xy[t][in_t], np.float32))
        points[1, :n] = torch.from_numpy(np.asarray(self.xy[j][in_j], np.float32))
        weights[:n] = 1.0
        return torch.from_numpy(src_from_tgt).float(), True, points, weights


def sfm_anchor(
    seq: Sequence,
    K_net: np.ndarray,
    size_net: tuple[int, int],
    work_dir: str | os.PathLike,
    max_size: int = COLMAP_MAX_SIZE,
    min_tri_angle: float = 4.0,
) -> SfmAnchor:
    """Reconstruct ``seq`` (full frames, K known, its mask) with COLMAP and map the result into network frames
    of size ``size_net`` (width, height) whose intrinsics are ``K_net``: the same camera cropped and resized,
    so a pixel maps by the ratio of the focal lengths about the principal points. Gross depth outliers are
    dropped (``SfmResult.inlier_observations``), and so are points outside the network frame.

    Raises ``geometry.sfm.SfmError`` when COLMAP reconstructs nothing.
    """
    small = colmap_frames(seq, max_size)
    res = colmap_sequence(small, work_dir, min_tri_angle)
    K_small = small.require_K()
    K_net = np.asarray(K_net, float)
    W, H = size_net
    scale = np.array([K_net[0, 0] / K_small[0, 0], K_net[1, 1] / K_small[1, 1]])
    xys, zs, ids = [], [], []
    registered = set(res.registered.tolist())
    for i in range(len(seq)):
        xy, z, idx = res.inlier_observations(i) if i in registered else ([], [], [])
        xy = np.asarray(xy, float).reshape(-1, 2)
        net = (xy - K_small[:2, 2]) * scale + K_net[:2, 2]
        inside = (net[:, 0] >= 0) & (net[:, 0] <= W - 1) & (net[:, 1] >= 0) & (net[:, 1] <= H - 1)
        xys.append(net[inside])
        zs.append(np.asarray(z, float)[inside])
        ids.append(np.asarray(idx, np.int64)[inside])
    stats = {
        "registered": len(res.registered),
        "frames": len(seq),
        "points": len(res.points),
        "models": res.num_models,
        "mean_reprojection_error_px": res.stats.get("mean_reprojection_error_px"),
        "colmap_size": [small.width, small.height],
        "median_points_per_frame": float(np.median([len(z) for z in zs])) if zs else 0.0,
    }
    return SfmAnchor(res.world_from_camera, xys, zs, ids, stats)
