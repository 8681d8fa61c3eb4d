"""Does the gtsam pose-graph refinement, or the odometry from the depth maps, lower the trajectory error? ATE
RMSE (Sim(3)-aligned) and RPE of the chained PoseNet poses against the refined ones and against
``--poses depth`` (PnP on the depth maps, ``hybrid.reconstruction.odometry``), on held-out rendered sequences with ground truth and on the
real sinus sequence against its SfM poses, with one student checkpoint. The default of
``hybrid.reconstruct --refine`` is chosen from this (``hybrid.reconstruction.pipeline.REFINE_DEFAULT``).

    python -m experiments.pose_graph_refinement CKPT [--sequences 4] [--frames 40] [--sinus DIR]
        [--out experiments/results/pose_graph_refinement.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from experiments.common import add_output_argument, held_out_sequences
from geometry.synthetic import held_out_scene
from geometry.trajectory import absolute_trajectory_error, path_length, relative_pose_error
from hybrid.data.readers import read_sequence
from hybrid.data.sequence import Sequence
from hybrid.io import write_json
from hybrid.models import load_student
from hybrid.reconstruction.frames import plan_frames
from hybrid.reconstruction.odometry import depth_odometry
from hybrid.reconstruction.streaming import SKIP_DELTAS, refine_trajectory, run_inference

SINUS = Path(__file__).resolve().parents[2] / "shared" / "data" / "sinus-liu-seg13"


def trajectories(model, seq: Sequence, size: tuple[int, int], lookups: int) -> dict[str, np.ndarray]:
    """world_from_camera ``N,4,4`` of ``seq`` as ``hybrid.reconstruct`` computes them: ``chained``
    (``--poses network``), ``refined`` (``--refine``), ``depth`` (``--poses depth``, the default: PnP steps
    and skip edges in an inlier-weighted pose graph) and ``depth_chained`` (its PnP steps alone)."""
    plan = plan_frames(seq, *size)
    inference, depths = None, []
    for _, res in run_inference(model, plan, lookups, "cpu", SKIP_DELTAS, progress=False):
        inference = res["inference"]
        depths.append(res["depth_full"])
    chained = np.stack(inference.poses)
    depth, _ = depth_odometry(seq, lambda i: depths[i], plan.K_full, plan.mask, chained)
    depth_chained, _ = depth_odometry(
        seq, lambda i: depths[i], plan.K_full, plan.mask, chained, skip_deltas=()
    )
    return {
        "chained": chained,
        "refined": refine_trajectory(inference.edges, chained),
        "depth": depth,
        "depth_chained": depth_chained,
    }


def errors(T: np.ndarray, gt: np.ndarray) -> dict:
    rpe = relative_pose_error(T, gt, 1)
    return {
        "ate_rmse": absolute_trajectory_error(T, gt, "sim3")["rmse"],
        "rpe_trans_rmse": rpe["trans_rmse"],
        "rpe_rot_rmse_deg": rpe["rot_rmse_deg"],
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--views", type=int, default=3, help="test frames V (V - 1 lookup frames)")
    p.add_argument("--sinus", default=str(SINUS), help="the sinus SfM folder ('' to skip)")
    add_output_argument(p, "pose_graph_refinement")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    loaded = load_student(args.checkpoint)
    size = (loaded.cfg.data.width, loaded.cfg.data.height)
    rows = []
    cases = [
        (
            f"{held_out_scene(i)} seed {s.seed}",
            Sequence(images=s.images, K=s.K, world_from_camera=s.world_from_camera),
        )
        for i, s in enumerate(held_out_sequences(size, args.frames, args.sequences))
    ]
    if args.sinus and Path(args.sinus).is_dir():
        cases.append(("real sinus (SfM poses)", read_sequence(args.sinus)))
    for name, seq in cases:
        with torch.no_grad():
            found = trajectories(loaded.model, seq, size, args.views - 1)
        row = {"sequence": name, "frames": len(seq)}
        row.update({kind: errors(T, seq.world_from_camera) for kind, T in found.items()})
        length = path_length(seq.world_from_camera)
        for kind in found:
            row[kind]["ate_over_path"] = row[kind]["ate_rmse"] / length
        row["ate_ratio_refined_over_chained"] = row["refined"]["ate_rmse"] / row["chained"]["ate_rmse"]
        row["ate_ratio_depth_over_chained"] = row["depth"]["ate_rmse"] / row["chained"]["ate_rmse"]
        row["ate_ratio_depth_over_depth_chained"] = (
            row["depth"]["ate_rmse"] / row["depth_chained"]["ate_rmse"]
        )
        rows.append(row)
        print(
            f"{name:28s} ATE RMSE chained {row['chained']['ate_rmse']:.4g}  refined {row['refined']['ate_rmse']:.4g}"
            f"  (x{row['ate_ratio_refined_over_chained']:.2f})  depth {row['depth']['ate_rmse']:.4g}"
            f"  (x{row['ate_ratio_depth_over_chained']:.2f}; its PnP chain alone {row['depth_chained']['ate_rmse']:.4g})"
        )
    ratios = [r["ate_ratio_refined_over_chained"] for r in rows]
    depth_ratios = [r["ate_ratio_depth_over_chained"] for r in rows]
    report = {
        "checkpoint": str(args.checkpoint),
        "views": args.views,
        "skip_deltas": list(SKIP_DELTAS),
        "rows": rows,
        "refinement_lowers_ate_in": f"{sum(r < 1 for r in ratios)} of {len(ratios)}",
        "median_ratio": float(np.median(ratios)),
        "depth_odometry_lowers_ate_in": f"{sum(r < 1 for r in depth_ratios)} of {len(depth_ratios)}",
        "median_ratio_depth_over_chained": float(np.median(depth_ratios)),
    }
    print(
        f"refinement lowers the ATE in {report['refinement_lowers_ate_in']} (median ratio {report['median_ratio']:.2f})"
    )
    print(
        f"depth odometry lowers the ATE in {report['depth_odometry_lowers_ate_in']} (median ratio "
        f"{report['median_ratio_depth_over_chained']:.2f})"
    )
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
