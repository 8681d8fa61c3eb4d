"""The whole evaluation of a reconstruction folder (the protocol: ``hybrid.evaluation``).

It writes ``metrics.json`` (plain JSON; depth keys ``abs_rel`` ... ``a3`` each ``{"mean", "ci95"}``,
``n_frames``, ``sweep``, ``pose``, ``cloud``, ``sfm_depth``, ``colmap``, ``settings``, ``notes``) and
``evaluation.png`` into the reconstruction folder, and re-renders ``report.html``. COLMAP failing is recorded
in ``metrics.json``.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybrid.errors import EvaluationError
from hybrid.evaluation.cloud import cloud_metrics
from hybrid.evaluation.colmap import colmap_check
from hybrid.evaluation.depth import evaluate_depth, sparse_scores
from hybrid.evaluation.inputs import (
    check_depth_values,
    check_same_frames,
    read_ground_truth,
    read_reconstruction,
    sfm_points,
    source_frames,
)
from hybrid.evaluation.pose import pose_metrics
from hybrid.evaluation.report import render_report, trajectory_comparison
from hybrid.evaluation.sweep import frame_sweep
from hybrid.io import to_json, write_json
from hybrid.outputs import check_writable

__all__ = ["DEFAULT_SWEEP", "EvaluateOptions", "evaluate"]

logger = logging.getLogger(__name__)

DEFAULT_SWEEP = (1, 2, 3, 4, 5, 10, 20, 30)


@dataclass
class EvaluateOptions:
    """What ``python -m hybrid.evaluate`` takes (see its ``--help``)."""

    reconstruction: Path
    gt: Path
    max_depth: float = 150.0
    min_depth: float = 1e-3
    colmap: bool = False
    sweep: tuple[int, ...] = DEFAULT_SWEEP
    device: str | None = None
    teacher: Path | None = None  # a teacher checkpoint scored beside each sweep row (single frame)
    colmap_max_size: int = 1024
    colmap_min_tri_angle: float = 4.0
    progress: bool = True


def evaluate(opts: EvaluateOptions) -> dict:
    """Compute all metrics (the protocol: ``hybrid.evaluation``), write metrics.json, evaluation.png and
    report.html; returns the metrics."""
    rec = read_reconstruction(opts.reconstruction)
    info = rec.info
    n = int(info["num_frames"])
    if not 0 <= opts.min_depth < opts.max_depth:
        raise EvaluationError(f"need 0 <= --min-depth < --max-depth, got {opts.min_depth}, {opts.max_depth}")
    check_writable(rec.path)  # before any work: the metrics must have somewhere to go
    gt_path, rec_path = Path(opts.gt).absolute().resolve(), rec.path.absolute().resolve()
    if gt_path == rec_path or rec_path in gt_path.parents:
        raise EvaluationError(
            f"{opts.gt}: is the reconstruction folder (or lies in it), not its ground truth"
        )
    gt = read_ground_truth(opts.gt, n, tuple(info["input_size"]))
    check_same_frames(rec, gt)
    seq = gt.sequence
    if seq.has_depth:
        check_depth_values(gt)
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
        # The baseline a depth map must beat: one depth everywhere (after median scaling, the frame's median).
        metrics["depth_constant"] = evaluate_depth(
            (seq.depth(i) for i in range(n)),
            (np.ones_like(rec.depth(i)) for i in range(n)),
            None if seq.mask is None else (seq.mask for _ in range(n)),
            opts.min_depth,
            opts.max_depth,
        )
    else:
        notes.append(
            f"dense depth metrics skipped: {opts.gt} has no dense depth maps (ground truth: "
            + ("SfM poses and sparse points)" if gt.sinus is not None else "none)")
        )
        logger.warning(notes[-1])

    points = None
    if gt.sinus is not None:
        points = sfm_points(gt)
        try:
            metrics["sfm_depth"] = sparse_scores(rec.depth, points, with_constant=True)
            # The baseline a depth map must beat: one depth everywhere it predicts (after median scaling).
            metrics["sfm_depth_constant"] = metrics["sfm_depth"].pop("constant")
        except ValueError as e:
            notes.append(f"depth agreement at the SfM points not computed: {e}")

    frames, frames_from = source_frames(rec, gt)
    metrics["sweep"] = frame_sweep(
        rec,
        frames,
        gt,
        opts.sweep,
        notes,
        points,
        opts.min_depth,
        opts.max_depth,
        opts.device,
        opts.progress,
        opts.teacher,
    )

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
        "views": info["num_sources"] + 1,
        "num_sources": info["num_sources"],
        "lookup": info.get("lookup", 1),
        "teacher": str(opts.teacher) if opts.teacher else None,
        "refine": info["refine"],
        "num_frames": n,
        "model": info["model"]["source"],
        "model_checkpoint": info["model"].get("checkpoint"),
        "model_sha256": info["model"].get("sha256"),
        "model_card": info["model"].get("model_card"),
    }
    metrics = to_json(metrics)
    figure = trajectory_comparison(rec, gt, colmap_poses)
    if figure is not None:
        (rec.path / "evaluation.png").write_bytes(figure)
    write_json(rec.path / "metrics.json", metrics)
    render_report(rec.path, metrics)
    return metrics
