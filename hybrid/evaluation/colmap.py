"""The COLMAP check: pycolmap reconstructs the reconstruction's frames with the known intrinsics, and the
network's trajectory and depth are compared with it (and COLMAP with the ground truth)."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from geometry.camera import scale_pixels
from geometry.sfm import SfmError, write_colmap_model
from geometry.trajectory import absolute_trajectory_error, path_length
from hybrid.data.sequence import Sequence
from hybrid.data.sfm_anchor import colmap_frames, colmap_sequence
from hybrid.evaluation.depth import sparse_scores
from hybrid.evaluation.inputs import GroundTruth, Reconstruction

__all__ = ["colmap_check"]


def colmap_check(
    rec: Reconstruction,
    frames: Sequence,
    gt: GroundTruth | None,
    max_size: int,
    min_tri_angle: float,
    work_dir: Path,
) -> tuple[dict, np.ndarray | None]:
    """Run COLMAP on ``frames`` (the reconstruction's input, known K) and compare; returns (entry, poses)."""
    n = len(frames)
    K = np.asarray(rec.info["K_full"], float)
    H, W = frames.size
    small = colmap_frames(replace(frames, K=K), max_size)
    sx, sy = W / small.width, H / small.height  # COLMAP's pixels -> the full frames'
    entry: dict = {"n_frames": n, "colmap_size": [small.width, small.height], "ok": False, "registered": 0}
    t0 = time.perf_counter()
    try:
        res = colmap_sequence(small, work_dir, min_tri_angle, image_names=rec.info["frame_names"])
    except SfmError as e:
        entry["error"] = str(e)
        entry["seconds"] = time.perf_counter() - t0
        return entry, None
    entry["seconds"] = time.perf_counter() - t0
    registered = len(res.registered)
    entry.update(
        registered=registered,
        registered_fraction=registered / n,
        num_points=len(res.points),
        num_models=res.num_models,
        mean_reprojection_error_px=res.stats["mean_reprojection_error_px"],
    )
    if registered < 3:
        entry["error"] = f"COLMAP registered only {registered} of {n} frames; 3 are needed to compare"
        return entry, None
    entry["ok"] = True
    colmap_poses = res.world_from_camera
    write_colmap_model(
        rec.path / "colmap", K, (W, H), colmap_poses, res.points, res.colours, rec.info["frame_names"]
    )
    entry["model"] = str(rec.path / "colmap")
    c_length = path_length(colmap_poses[res.registered])
    entry["network_vs_colmap"] = {}
    for name, T in rec.trajectories().items():
        e = absolute_trajectory_error(T, colmap_poses, "sim3")
        entry["network_vs_colmap"][name] = {
            "rmse": e["rmse"],
            "n_frames": e["n_frames"],
            "relative": e["rmse"] / c_length if c_length > 0 else None,
        }
    points, dropped, total = {}, 0, 0
    for i in res.registered:
        seen = len(res.observations[int(i)][1])
        xy, z, _ = res.inlier_observations(int(i))  # gross outliers dropped, and counted
        if seen:
            dropped += seen - len(z)
            total += seen
            points[int(i)] = (scale_pixels(xy, sx, sy), z)  # back to the full frames' pixels
    entry["depth_agreement_points"] = {
        "observations": total,
        "dropped_outliers": dropped,
        "rule": "z outside [median / 4, 4 x median] of the frame",
    }
    try:
        entry["depth_agreement"] = sparse_scores(rec.depth, points)
    except ValueError as e:
        entry["depth_agreement_error"] = str(e)
    if gt is not None and gt.sequence.has_poses:
        gt_T = gt.sequence.world_from_camera
        e = absolute_trajectory_error(colmap_poses, gt_T, "sim3")
        length = path_length(gt_T[res.registered])
        entry["vs_gt"] = {
            "rmse": e["rmse"],
            "n_frames": e["n_frames"],
            "scale": e["scale"],
            "relative": e["rmse"] / length if length > 0 else None,
        }
        only = np.full_like(rec.poses, np.nan)
        only[res.registered] = rec.poses[res.registered]
        e = absolute_trajectory_error(only, gt_T, "sim3")
        entry["network_vs_gt_on_registered"] = {
            "rmse": e["rmse"],
            "n_frames": e["n_frames"],
            "relative": e["rmse"] / length if length > 0 else None,
        }
    return entry, colmap_poses
