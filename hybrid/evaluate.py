"""``python -m hybrid.evaluate RECONSTRUCTION_DIR --gt SEQUENCE``: a reconstruction against ground truth.

    python -m hybrid.evaluate RECONSTRUCTION_DIR --gt SEQUENCE [--max-depth MM] [--min-depth MM] [--colmap]
        [--frames 1,2,3,4,5,10,20,30] [--device {cpu,cuda,mps}] [--colmap-max-size PX]

What it measures (DESIGN.md, "Evaluation protocol"):

- dense depth (when the ground truth has depth maps): Abs Rel, Sq Rel, RMSE, RMSE log, a1..a3 with
  per-frame median scaling, mask ``min_depth < gt < max_depth``, clamp, each with a 95% CI over frames
  (``hybrid.metrics.evaluate_depth`` on the written ``depth/*.npy``);
- a sweep over the number of test frames V: inference is re-run with the model of ``reconstruction.json``
  for each V, scored on the frames that have V earlier frames (V values the sequence cannot serve are
  skipped, and listed);
- poses (when the ground truth has poses): 5-frame snippet ATE as AF-SfMLearner reports it
  (sqrt(sum of squared errors) / N) and as a true RMSE; full-trajectory ATE RMSE and RPE after Sim(3)
  alignment, before and after pose-graph refinement;
- point clouds (dense depth + poses): the predicted cloud against the cloud fused from the ground truth,
  aligned by the trajectories' Sim(3), with the trajectory's scale and with the median depth scale;
- sparse SfM ground truth (the sinus folder: SfM poses and points in SfM units, no dense depth): the dense
  metrics are skipped (and the output says so); depth agreement at the SfM points after per-frame median
  scaling, and the pose metrics against the SfM poses;
- ``--colmap``: pycolmap reconstructs the same frames with the known intrinsics; the network's trajectory
  ATE against COLMAP's (Sim(3)), depth agreement at COLMAP's points, and COLMAP's own distance from the
  ground truth. COLMAP failing is recorded in metrics.json, reported, and gives exit status 2.

It writes ``metrics.json`` (plain JSON; depth keys ``abs_rel`` ... ``a3`` each ``{"mean", "ci95"}``,
``n_frames``, ``sweep``, ``pose``, ``cloud``, ``sfm_depth``, ``colmap``, ``settings``, ``notes``) and
``evaluation.png`` into the reconstruction folder, prints the tables, and re-renders ``report.html``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import ndimage

from geometry.camera import read_tum, resize_intrinsics
from geometry.pointcloud import cloud_distance
from geometry.sfm import SfmError, run_colmap, write_colmap_model
from geometry.trajectory import (
    absolute_trajectory_error,
    align_trajectory,
    path_length,
    relative_pose_error,
    snippet_ate,
)
from hybrid.checkpoint import CheckpointError
from hybrid.config import ConfigError
from hybrid.data.sequence import Sequence, SequenceError, read_sequence
from hybrid.data.sinus import SinusReconstruction, is_sinus_folder, read_sinus
from hybrid.metrics import DEPTH_METRIC_KEYS, evaluate_depth, format_table, sparse_depth_agreement, summarize
from hybrid.reconstruct import (
    INFO_NAME,
    cloud_settings,
    fuse_cloud,
    model_for_info,
    plan_frames,
    render_report,
    run_inference,
    to_json,
    write_json,
)
from hybrid.report import trajectory_figure

__all__ = [
    "EvaluationError",
    "EvaluateOptions",
    "GroundTruth",
    "Reconstruction",
    "DEFAULT_SWEEP",
    "read_reconstruction",
    "read_ground_truth",
    "pose_metrics",
    "sparse_scores",
    "cloud_metrics",
    "colmap_check",
    "format_metrics",
    "evaluate",
    "main",
]

logger = logging.getLogger("hybrid.evaluate")

DEFAULT_SWEEP = (1, 2, 3, 4, 5, 10, 20, 30)
TABLE_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


class EvaluationError(RuntimeError):
    """An evaluation that cannot be made (missing files, mismatching ground truth); the message says why."""


# ----------------------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------------------
@dataclass
class Reconstruction:
    """What ``hybrid.reconstruct`` wrote: ``info`` (reconstruction.json), depth files, poses."""

    path: Path
    info: dict
    depth_files: list[Path]
    poses: np.ndarray
    poses_unrefined: np.ndarray | None

    def depth(self, i: int) -> np.ndarray:
        return np.load(self.depth_files[i], allow_pickle=False)

    def trajectories(self) -> dict[str, np.ndarray]:
        """``{"refined": .., "unrefined": ..}`` with refinement, else ``{"network": ..}``."""
        if self.poses_unrefined is not None:
            return {"refined": self.poses, "unrefined": self.poses_unrefined}
        return {"network": self.poses}


def read_reconstruction(path: str | os.PathLike) -> Reconstruction:
    """Read a reconstruction folder; EvaluationError naming what is missing or inconsistent."""
    path = Path(path)
    info_path = path / INFO_NAME
    if not info_path.is_file():
        raise EvaluationError(f"{path}: no {INFO_NAME}: not a folder written by python -m hybrid.reconstruct")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as e:
        raise EvaluationError(f"{info_path}: not valid JSON ({e})") from None
    n = int(info["num_frames"])
    depth_files = sorted((path / "depth").glob("*.npy"))
    if len(depth_files) != n:
        raise EvaluationError(f"{path / 'depth'}: {len(depth_files)} depth maps, {INFO_NAME} says {n} frames")

    def poses(name: str) -> np.ndarray | None:
        if not (path / name).is_file():
            return None
        try:
            _, T = read_tum(path / name)
        except ValueError as e:
            raise EvaluationError(str(e)) from None
        if len(T) != n:
            raise EvaluationError(f"{path / name}: {len(T)} poses for {n} frames")
        return T

    T = poses("poses.txt")
    if T is None:
        raise EvaluationError(f"{path / 'poses.txt'}: missing")
    return Reconstruction(
        path, info, depth_files, T, poses("poses_unrefined.txt") if info["refine"] else None
    )


@dataclass
class GroundTruth:
    """The reference: the first ``n`` frames of a sequence, and the SfM points of a sinus folder."""

    path: Path
    sequence: Sequence
    sinus: SinusReconstruction | None

    @property
    def units(self) -> str:
        return self.sequence.units


def read_ground_truth(path: str | os.PathLike, num_frames: int, input_size: tuple[int, int]) -> GroundTruth:
    """The ground-truth sequence cut to ``num_frames``; its frames must be ``input_size`` (W, H)."""
    path = Path(path)
    sinus = read_sinus(path) if path.is_dir() and is_sinus_folder(path) else None
    seq = sinus.sequence if sinus is not None else read_sequence(path)
    if len(seq) < num_frames:
        raise EvaluationError(f"{path}: {len(seq)} frames, but the reconstruction has {num_frames}")
    if seq.size != (input_size[1], input_size[0]):
        raise EvaluationError(
            f"{path}: frames are {seq.width}x{seq.height} but the reconstruction's depth maps are "
            f"{input_size[0]}x{input_size[1]}: not the ground truth of this reconstruction"
        )
    return GroundTruth(path, seq.subset(range(num_frames)), sinus)


# ----------------------------------------------------------------------------------------------------------
# Sparse depth agreement, one frame at a time
# ----------------------------------------------------------------------------------------------------------
def _inside_prediction(depth: np.ndarray, xy: np.ndarray) -> np.ndarray:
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
) -> dict:
    """``sparse_depth_agreement`` over frames, one depth map in memory at a time.

    points: ``{frame: (xy M,2 in pixels of the depth maps, z M)}``. Returns the ``evaluate_depth`` shape.
    """
    per_frame: dict[str, list[float]] = {k: [] for k in DEPTH_METRIC_KEYS}
    ratios, used, skipped = [], [], 0
    for i in sorted(points):
        xy, z = points[i]
        depth = depth_of(i)
        keep = _inside_prediction(depth, np.asarray(xy, float).reshape(-1, 2)) & (np.asarray(z) > 0)
        if keep.sum() < min_points:
            skipped += 1
            continue
        r = sparse_depth_agreement([depth], [xy[keep]], [z[keep]], min_points, return_per_frame=True)
        for k in DEPTH_METRIC_KEYS:
            per_frame[k].append(r["per_frame"][k][0])
        ratios.append(r["scale_ratio"]["median"])
        used.append(i)
    if not used:
        raise ValueError(f"no frame has {min_points} or more points inside the predicted depth")
    out = summarize(per_frame)
    r = np.asarray(ratios)
    out.update(
        n_frames=len(used),
        n_skipped=skipped,
        scale_ratio={"median": float(np.median(r)), "std": float(np.std(r / np.median(r)))},
    )
    return out


def _sfm_points(gt: GroundTruth) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    obs = gt.sinus.observations()  # pixels of the full (uncut) sinus frames = the reconstruction's frames
    n = len(gt.sequence)
    out = {}
    for i in range(n):
        sel = obs.frame == i
        if sel.any():
            out[i] = (obs.xy[sel], obs.z[sel])
    return out


# ----------------------------------------------------------------------------------------------------------
# Poses and clouds
# ----------------------------------------------------------------------------------------------------------
def pose_metrics(pred: np.ndarray, gt: np.ndarray, snippet_length: int = 5) -> dict:
    """Snippet ATE (theirs and RMSE), full ATE after Sim(3) (with ``relative`` = RMSE / path length) and RPE."""
    snip = snippet_ate(pred, gt, snippet_length)
    snip.pop("per_snippet")
    ate = absolute_trajectory_error(pred, gt, "sim3")
    ate.pop("errors")
    length = path_length(gt)
    ate["relative"] = ate["rmse"] / length if length > 0 else None
    return {"snippet": snip, "ate_full": ate, "rpe": relative_pose_error(pred, gt, 1), "path_length": length}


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
    gt_cloud, _ = fuse_cloud(gt_depth, None, K, gt.sequence.world_from_camera, None, cs["stride"], voxel)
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
        pred_cloud, _ = fuse_cloud(
            pred_depth, None, rec.info["K_full"], aligned, None, cs["stride"], voxel, depth_scale=s
        )
        out[name] = cloud_distance(_subsample(pred_cloud, max_points), gt_cloud, threshold=threshold)
    return out


# ----------------------------------------------------------------------------------------------------------
# COLMAP check
# ----------------------------------------------------------------------------------------------------------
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
    s = min(1.0, max_size / max(H, W))
    small = frames if s >= 1.0 else frames.resized(max(8, round(W * s)), max(8, round(H * s)))
    K_small = resize_intrinsics(K, (H, W), small.size)
    sx, sy = small.width / W, small.height / H
    entry: dict = {"n_frames": n, "colmap_size": [small.width, small.height], "ok": False, "registered": 0}
    t0 = time.perf_counter()
    try:
        res = run_colmap(
            list(small.iter_images()),
            K_small,
            work_dir,
            image_names=rec.info["frame_names"],
            mask=small.mask,
            overlap=10,
            init_min_tri_angle=min_tri_angle,
        )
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
        xy, z = res.observation_depths(int(i))
        if len(z):
            # COLMAP keeps a few gross outliers (points triangulated far in front of the surface, with a small
            # reprojection error): drop those more than 4x off the frame's median depth, and count them.
            med = np.median(z)
            keep = (z > med / 4) & (z < med * 4)
            dropped += int((~keep).sum())
            total += len(z)
            # back to the full frames' pixels (pixel centres at integers): x -> (x + 0.5) / s - 0.5
            full = np.stack([(xy[keep, 0] + 0.5) / sx - 0.5, (xy[keep, 1] + 0.5) / sy - 0.5], 1)
            points[int(i)] = (full, z[keep])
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


# ----------------------------------------------------------------------------------------------------------
# The whole evaluation
# ----------------------------------------------------------------------------------------------------------
@dataclass
class EvaluateOptions:
    reconstruction: Path
    gt: Path
    max_depth: float = 150.0
    min_depth: float = 1e-3
    colmap: bool = False
    sweep: tuple[int, ...] = DEFAULT_SWEEP
    device: str | None = None
    colmap_max_size: int = 1024
    colmap_min_tri_angle: float = 4.0
    progress: bool = True


def _source_frames(rec: Reconstruction, gt: GroundTruth) -> tuple[Sequence, str]:
    """The reconstruction's input frames (for re-running inference and COLMAP), with its K."""
    n = rec.info["num_frames"]
    src = Path(rec.info["sequence"])
    where = str(src)
    try:
        seq = read_sequence(src)
        if len(seq) < n or seq.size != gt.sequence.size:
            raise SequenceError(f"{src}: no longer holds the reconstruction's {n} frames")
        seq = seq.subset(range(n))
    except SequenceError as e:
        logger.warning("%s; using the ground truth's frames instead", e)
        seq, where = gt.sequence, str(gt.path)
    return replace(seq, K=np.asarray(rec.info["K_full"], float)), where


def _sweep(
    rec: Reconstruction,
    frames: Sequence,
    gt: GroundTruth,
    opts: EvaluateOptions,
    notes: list[str],
    sfm_points: dict | None,
) -> dict:
    n = len(frames)
    out: dict = {"results": [], "skipped": []}
    values = sorted(set(int(v) for v in opts.sweep))
    todo = [v for v in values if v <= n - 1]
    for v in values:
        if v > n - 1:
            reason = f"needs at least {v + 1} frames; the sequence has {n}"
            out["skipped"].append({"V": v, "reason": reason})
            logger.warning("sweep: V = %d skipped: %s", v, reason)
    if not todo:
        return out
    if not gt.sequence.has_depth and sfm_points is None:
        notes.append("frame sweep skipped: the ground truth has neither dense depth nor SfM points")
        return out
    from hybrid.train import TrainingError, pick_device

    try:
        device = pick_device(opts.device, 0)
        loaded = model_for_info(rec.info, device)
    except (CheckpointError, ConfigError, TrainingError) as e:
        notes.append(f"frame sweep skipped: the reconstruction's model cannot be loaded ({e})")
        logger.warning(notes[-1])
        return out
    W, H = rec.info["network_size"]
    plan = plan_frames(frames, W, H)
    for v in todo:
        # Scored on the frames that have all V earlier frames: the paper's "V test frames" per target.
        stream = (
            (i, r["depth_full"])
            for i, r in run_inference(loaded.model, plan, v, device, (), opts.progress, desc=f"sweep V={v}")
            if i >= v
        )
        if gt.sequence.has_depth:
            preds = (d for _, d in stream)
            gts = (gt.sequence.depth(i) for i in range(v, n))
            masks = None if gt.sequence.mask is None else (gt.sequence.mask for _ in range(v, n))
            row = evaluate_depth(gts, preds, masks, opts.min_depth, opts.max_depth)
            kind = "dense"
        else:
            cache = dict(stream)
            row = sparse_scores(cache.__getitem__, {i: p for i, p in sfm_points.items() if i >= v})
            kind = "SfM points"
        out["results"].append({"V": v, "kind": kind, "first_frame": v, **row})
    return out


def _figure(rec: Reconstruction, gt: GroundTruth, colmap_poses: np.ndarray | None) -> bytes | None:
    ref, ref_name = None, ""
    if gt.sequence.has_poses:
        ref, ref_name = gt.sequence.world_from_camera, "ground truth"
    elif colmap_poses is not None:
        ref, ref_name = colmap_poses, "COLMAP"
    if ref is None:
        return None
    traj = {ref_name: ref[:, :3, 3]}
    for name, T in rec.trajectories().items():
        traj[f"network {name}"] = align_trajectory(T, ref, "sim3")[0][:, :3, 3]
    if colmap_poses is not None and ref_name != "COLMAP":
        traj["COLMAP"] = align_trajectory(colmap_poses, ref, "sim3")[0][:, :3, 3]
    return trajectory_figure(traj, title=f"Trajectories aligned to {ref_name} (Sim(3))")


def evaluate(opts: EvaluateOptions) -> dict:
    """Compute all metrics (see the module docstring), write metrics.json, evaluation.png and report.html."""
    rec = read_reconstruction(opts.reconstruction)
    info = rec.info
    n = int(info["num_frames"])
    if not 0 <= opts.min_depth < opts.max_depth:
        raise EvaluationError(f"need 0 <= --min-depth < --max-depth, got {opts.min_depth}, {opts.max_depth}")
    gt = read_ground_truth(opts.gt, n, tuple(info["input_size"]))
    seq = gt.sequence
    if not (seq.has_depth or seq.has_poses or gt.sinus is not None or opts.colmap):
        raise EvaluationError(
            f"{opts.gt}: has no depth maps, poses or SfM points to compare with; add depth/ or poses.txt, or "
            "pass --colmap for the COLMAP check alone"
        )
    notes: list[str] = []
    metrics: dict = {}

    if seq.has_depth:
        masks = None if seq.mask is None else (seq.mask for _ in range(n))
        dense = evaluate_depth(
            (seq.depth(i) for i in range(n)),
            (rec.depth(i) for i in range(n)),
            masks,
            opts.min_depth,
            opts.max_depth,
        )
        metrics.update(dense)
    else:
        notes.append(
            f"dense depth metrics skipped: {opts.gt} has no dense depth maps (ground truth: "
            + ("SfM poses and sparse points)" if gt.sinus is not None else "none)")
        )
        logger.warning(notes[-1])

    sfm_points = None
    if gt.sinus is not None:
        sfm_points = _sfm_points(gt)
        try:
            metrics["sfm_depth"] = sparse_scores(rec.depth, sfm_points)
        except ValueError as e:
            notes.append(f"depth agreement at the SfM points not computed: {e}")

    frames, frames_from = _source_frames(rec, gt)
    metrics["sweep"] = _sweep(rec, frames, gt, opts, notes, sfm_points)

    if seq.has_poses:
        if n >= 3:
            metrics["pose"] = {"units": gt.units}
            for name, T in rec.trajectories().items():
                try:
                    metrics["pose"][name] = pose_metrics(T, seq.world_from_camera)
                except ValueError as e:
                    notes.append(f"pose metrics of the {name} trajectory not computed: {e}")
        else:
            notes.append(f"pose metrics skipped: {n} frames (3 are needed)")
    if seq.has_depth and seq.has_poses and seq.K is not None:
        try:
            metrics["cloud"] = cloud_metrics(
                rec, gt, metrics["scale_ratio"]["median"], opts.min_depth, opts.max_depth
            )
        except ValueError as e:
            notes.append(f"point-cloud errors not computed: {e}")

    colmap_poses = None
    if opts.colmap:
        with tempfile.TemporaryDirectory(prefix="colmap-", dir=rec.path) as work:
            metrics["colmap"], colmap_poses = colmap_check(
                rec, frames, gt, opts.colmap_max_size, opts.colmap_min_tri_angle, Path(work)
            )
        if not metrics["colmap"]["ok"]:
            notes.append(f"COLMAP check failed: {metrics['colmap']['error']}")

    metrics["notes"] = notes
    metrics["settings"] = {
        "reconstruction": str(rec.path.resolve()),
        "gt": str(Path(opts.gt).resolve()),
        "gt_units": gt.units,
        "frames_from": frames_from,
        "min_depth": opts.min_depth,
        "max_depth": opts.max_depth,
        "median_scaling": True,
        "sweep_frames": list(opts.sweep),
        "colmap": opts.colmap,
        "colmap_max_size": opts.colmap_max_size,
        "colmap_min_tri_angle": opts.colmap_min_tri_angle,
        "num_sources": info["num_sources"],
        "refine": info["refine"],
        "num_frames": n,
        "model": info["model"]["source"],
    }
    metrics = to_json(metrics)
    figure = _figure(rec, gt, colmap_poses)
    if figure is not None:
        (rec.path / "evaluation.png").write_bytes(figure)
    write_json(rec.path / "metrics.json", metrics)
    render_report(rec.path, metrics)
    return metrics


# ----------------------------------------------------------------------------------------------------------
# Printing
# ----------------------------------------------------------------------------------------------------------
def format_metrics(m: dict) -> str:
    """The tables ``main`` prints: depth (paper layout, with the V sweep), poses, clouds, COLMAP."""
    s = m["settings"]
    lines = []
    rows, frames = {}, {}
    if "abs_rel" in m:
        name = f"ours V={s['num_sources']} (all frames)"
        rows[name], frames[name] = m, str(m["n_frames"])
    if "sfm_depth" in m:
        rows["at SfM points"], frames["at SfM points"] = m["sfm_depth"], str(m["sfm_depth"]["n_frames"])
    for r in m["sweep"]["results"]:
        name = f"V={r['V']} ({r['kind']})"
        rows[name], frames[name] = r, str(r["n_frames"])
    if "colmap" in m and "depth_agreement" in m["colmap"]:
        rows["at COLMAP points"] = m["colmap"]["depth_agreement"]
        frames["at COLMAP points"] = str(m["colmap"]["depth_agreement"]["n_frames"])
    if rows:
        lines += [
            "Depth (per-frame median scaling)",
            format_table(rows, TABLE_KEYS, extra_columns={"frames": frames}),
        ]
    for sk in m["sweep"]["skipped"]:
        lines.append(f"  sweep V={sk['V']} skipped: {sk['reason']}")
    if "pose" in m:
        u = m["pose"]["units"]
        lines.append(f"\nPoses (units {u})")
        head = (
            f"{'trajectory':<11} {'snippet ATE':>12} {'95% CI':>22} {'snip. RMSE':>11} {'ATE RMSE':>10} "
            f"{'ATE/path':>9} {'RPE t':>9} {'RPE r deg':>9}"
        )
        lines += [head, "-" * len(head)]
        for name, p in m["pose"].items():
            if not isinstance(p, dict):
                continue
            a, r = p["snippet"]["ate"], p["snippet"]["ate_rmse"]
            ci = f"[{a['ci95'][0]:.4g}, {a['ci95'][1]:.4g}]" if a["ci95"][0] is not None else "-"
            rel = p["ate_full"]["relative"]
            lines.append(
                f"{name:<11} {a['mean']:>12.4g} {ci:>22} {r['mean']:>11.4g} {p['ate_full']['rmse']:>10.4g} "
                f"{(rel if rel is not None else float('nan')):>9.3%} {p['rpe']['trans_rmse']:>9.4g} "
                f"{p['rpe']['rot_rmse_deg']:>9.3f}"
            )
    if "cloud" in m:
        c = m["cloud"]
        lines.append(
            f"\nPoint cloud vs the cloud fused from the ground truth (threshold {c['threshold']:.3g})"
        )
        for name in ("trajectory_sim3", "sim3_median_depth_scale"):
            d = c[name]
            lines.append(
                f"  {name:<24} accuracy {d['acc_mean']:.4g}  completeness {d['comp_mean']:.4g}  "
                f"chamfer {d['chamfer']:.4g}  F-score {d['fscore']:.3f}"
            )
        if c.get("scale_consistency") is not None:
            lines.append(f"  trajectory scale / depth scale = {c['scale_consistency']:.3f}")
    if "colmap" in m:
        c = m["colmap"]
        lines.append(
            f"\nCOLMAP: registered {c['registered']} of {c['n_frames']} frames"
            + (
                f", {c['num_points']} points, reprojection error {c['mean_reprojection_error_px']:.2f} px"
                if c["ok"]
                else f" -- {c.get('error')}"
            )
        )
        if "vs_gt" in c:
            g, nw = c["vs_gt"], c["network_vs_gt_on_registered"]
            lines.append(
                f"  COLMAP vs ground truth: ATE RMSE {g['rmse']:.4g} {s['gt_units']} "
                f"({100 * (g['relative'] or float('nan')):.2f}% of the path) over {g['n_frames']} frames; "
                f"network on the same frames: {nw['rmse']:.4g}"
            )
        for name, e in c.get("network_vs_colmap", {}).items():
            lines.append(
                f"  network ({name}) vs COLMAP: ATE RMSE {e['rmse']:.4g} COLMAP units over "
                f"{e['n_frames']} frames ({100 * (e['relative'] or float('nan')):.2f}% of COLMAP's path)"
            )
    for note in m["notes"]:
        lines.append(f"note: {note}")
    return "\n".join(lines)


def _parse_sweep(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--frames takes a comma-separated list like 1,2,5, got {text!r}"
        ) from None
    if any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"--frames values must be >= 0, got {text!r}")
    return values


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.evaluate",
        description="Evaluate a reconstruction against ground truth (and COLMAP).",
    )
    p.add_argument("reconstruction", type=Path, help="folder written by python -m hybrid.reconstruct")
    p.add_argument(
        "--gt",
        type=Path,
        required=True,
        help="ground-truth sequence (plain folder with depth/ and poses.txt, or the sinus SfM folder)",
    )
    p.add_argument("--max-depth", type=float, default=150.0, help="evaluation depth cap in mm (default 150)")
    p.add_argument(
        "--min-depth", type=float, default=1e-3, help="evaluation depth floor in mm (default 1e-3)"
    )
    p.add_argument(
        "--colmap", action="store_true", help="also reconstruct the frames with COLMAP and compare"
    )
    p.add_argument(
        "--frames",
        type=_parse_sweep,
        default=DEFAULT_SWEEP,
        help="numbers of test frames V for the sweep (default 1,2,3,4,5,10,20,30; '' for none)",
    )
    p.add_argument("--device", choices=["cpu", "cuda", "mps"], help="for the sweep's inference")
    p.add_argument(
        "--colmap-max-size",
        type=int,
        default=1024,
        help="COLMAP works on frames shrunk to this longer side (default 1024 px)",
    )
    p.add_argument(
        "--colmap-min-tri-angle",
        type=float,
        default=4.0,
        help="COLMAP's minimum triangulation angle of the initial pair, degrees (default 4)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars, warnings only")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING if args.quiet else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    opts = EvaluateOptions(
        reconstruction=args.reconstruction,
        gt=args.gt,
        max_depth=args.max_depth,
        min_depth=args.min_depth,
        colmap=args.colmap,
        sweep=args.frames,
        device=args.device,
        colmap_max_size=args.colmap_max_size,
        colmap_min_tri_angle=args.colmap_min_tri_angle,
        progress=not args.quiet,
    )
    try:
        metrics = evaluate(opts)
    except (SequenceError, EvaluationError, CheckpointError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_metrics(metrics))
    print(f"wrote {args.reconstruction / 'metrics.json'} and {args.reconstruction / 'report.html'}")
    if args.colmap and not metrics["colmap"]["ok"]:
        print(
            f"error: COLMAP check failed: {metrics['colmap']['error']} (the network's metrics were written)",
            file=sys.stderr,
        )
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
