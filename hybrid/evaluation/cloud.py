"""Point-cloud errors: the cloud fused from the predicted depth against the one fused from ground truth."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from geometry.pointcloud import cloud_distance, cloud_settings, fuse_depth_maps
from geometry.trajectory import align_trajectory
from hybrid.evaluation.inputs import GroundTruth, Reconstruction

__all__ = ["cloud_metrics"]


def _gt_valid_depth(gt: GroundTruth, min_depth: float, max_depth: float) -> Callable[[int], np.ndarray]:
    def depth(i: int) -> np.ndarray:
        d = gt.sequence.depth(i)
        ok = (d > min_depth) & (d < max_depth)
        if gt.sequence.mask is not None:
            ok &= gt.sequence.mask
        return np.where(ok, d, 0.0).astype(np.float32)

    return depth


def _subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` of the points, drawn without replacement (seed 0): nearest-neighbour queries
    between far-apart clouds (a wrong scale) cost about quadratic time in the cloud size."""
    if len(points) <= max_points:
        return points
    return points[np.random.default_rng(0).choice(len(points), max_points, replace=False)]


def cloud_metrics(
    rec: Reconstruction,
    gt: GroundTruth,
    depth_scale: float,
    min_depth: float,
    max_depth: float,
    max_points: int = 10000,
) -> dict:
    """Predicted vs ground-truth clouds (refined trajectory), both fused with one stride over the pixels where
    the ground truth is valid. Two alignments: the trajectory Sim(3) alone (depth scaled by its scale), and
    the trajectory Sim(3) with the depths scaled by the median per-frame depth ratio ``depth_scale``.
    Clouds are voxel-downsampled at 1% of the median ground-truth depth and subsampled to ``max_points``;
    the F-score threshold is 5% of the median depth."""
    gt_depth = _gt_valid_depth(gt, min_depth, max_depth)
    K = gt.sequence.require_K()
    medians = [float(np.median(d[d > 0])) for d in map(gt_depth, range(len(gt.sequence))) if (d > 0).any()]
    median_depth = float(np.median(medians))
    cs = cloud_settings(gt.sequence.size, median_depth)
    voxel = 0.01 * median_depth  # coarser than cloud.ply's: the errors need surfaces, not detail
    gt_cloud, _ = fuse_depth_maps(
        gt_depth, K, gt.sequence.world_from_camera, stride=cs["stride"], voxel_size=voxel
    )
    gt_cloud = _subsample(gt_cloud, max_points)
    T = rec.poses
    aligned, sim = align_trajectory(T, gt.sequence.world_from_camera, "sim3")

    def pred_depth(i: int) -> np.ndarray:
        return np.where(gt_depth(i) > 0, rec.depth(i), 0.0)

    threshold = 0.05 * median_depth
    out: dict = {
        "threshold": threshold,
        "voxel_size": voxel,
        "stride": cs["stride"],
        "max_points": max_points,
        "trajectory_scale": sim.scale,
        "median_depth_scale": depth_scale,
        "scale_consistency": sim.scale / depth_scale if depth_scale else None,
    }
    for name, s in (("trajectory_sim3", sim.scale), ("sim3_median_depth_scale", depth_scale)):
        pred_cloud, _ = fuse_depth_maps(
            pred_depth, rec.info["K_full"], aligned, stride=cs["stride"], voxel_size=voxel, depth_scale=s
        )
        out[name] = cloud_distance(_subsample(pred_cloud, max_points), gt_cloud, threshold=threshold)
    return out
