"""Does per-video adaptation (``hybrid.reconstruct --adapt``) improve depth and trajectory on a real video?

On a sequence in the sinus SfM format (default: ``../shared/data/sinus-liu-seg13``), scored against its SfM
points and poses (``hybrid.evaluate``): the teacher and the student as trained, then the student adapted
with each variant (anchor and config keys), beside constant depth on the same points and pycolmap on the
same frames and intrinsics, and pycolmap's own sparse depths interpolated into depth maps (``colmap_depth``:
what the SfM targets alone would give). Each row: sparse Abs Rel with its 95% CI, ATE RMSE over the path length, the
photometric error before and after, the adaptation's seconds.

    python -m experiments.real_adaptation STUDENT --teacher TEACHER [--steps 200] [--variants NAME ...]
        [--sequence DIR] [--frames N] [--no-colmap] [--out experiments/results/real_adaptation.json]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.interpolate import griddata

from experiments.common import add_output_argument
from geometry.camera import scale_pixels
from geometry.trajectory import absolute_trajectory_error, path_length
from hybrid.data.sfm_anchor import colmap_frames, colmap_sequence
from hybrid.data.sinus import read_sinus
from hybrid.evaluation.depth import sparse_scores
from hybrid.evaluation.inputs import read_reconstruction
from hybrid.evaluation.pipeline import EvaluateOptions, evaluate
from hybrid.io import write_json
from hybrid.reconstruction.odometry import depth_odometry
from hybrid.reconstruction.pipeline import ReconstructOptions, reconstruct
from hybrid.training.adapt import ADAPT_OVERRIDES

SINUS = Path(__file__).resolve().parents[2] / "shared" / "data" / "sinus-liu-seg13"
PAPER_LOSSES = ADAPT_OVERRIDES  # the two-view pose prior off
# name -> (anchor, config keys of the adaptation, COLMAP anchor weights (pose, depth) or None for none)
VARIANTS: dict[str, tuple[str, tuple[str, ...], tuple[float, float] | None]] = {
    "teacher_anchor": ("teacher", PAPER_LOSSES, None),
    "self_anchor": ("self", PAPER_LOSSES, None),
    "teacher_anchor_0.02": ("teacher", (*PAPER_LOSSES, "loss.cross_teaching=0.02"), None),
    "no_anchor": ("teacher", (*PAPER_LOSSES, "loss.cross_teaching=0"), None),
    "run_losses_teacher_anchor": ("teacher", (), None),
    # more parallax per triplet on a slow camera: frames t-k, t, t+k with k up to 6 (the run's own: 3)
    "teacher_anchor_steps6": ("teacher", (*PAPER_LOSSES, "data.frame_step_max=6"), None),
    # the sequence's own COLMAP reconstruction as pose prior and sparse depth target (the default of --adapt)
    "sfm": ("teacher", PAPER_LOSSES, (1.0, 1.0)),
    "sfm_pose_only": ("teacher", PAPER_LOSSES, (1.0, 0.0)),
    "sfm_depth_only": ("teacher", PAPER_LOSSES, (0.0, 1.0)),
    "sfm_self_anchor": ("self", PAPER_LOSSES, (1.0, 1.0)),
    # what --adapt did without a teacher before the default weights shipped: no cross-teaching at all
    "sfm_no_anchor": ("teacher", (*PAPER_LOSSES, "loss.cross_teaching=0"), (1.0, 1.0)),
    "sfm_depth5": ("teacher", PAPER_LOSSES, (1.0, 5.0)),
    "sfm_pose5": ("teacher", PAPER_LOSSES, (5.0, 1.0)),
    "sfm_cross_teaching_0.1": ("teacher", (*PAPER_LOSSES, "loss.cross_teaching=0.1"), (1.0, 1.0)),
}


def _row(rec_dir: Path, sequence: Path, colmap: bool) -> dict:
    m = evaluate(
        EvaluateOptions(reconstruction=rec_dir, gt=sequence, colmap=colmap, sweep=(), progress=False)
    )
    pose = m["pose"]["network"]["ate_full"]
    row = {
        "abs_rel": m["sfm_depth"]["abs_rel"],
        "constant_abs_rel": m["sfm_depth_constant"]["abs_rel"],
        "ate_rmse": pose["rmse"],
        "ate_over_path": pose["relative"],
        "frames": m["sfm_depth"]["n_frames"],
    }
    row["ate_over_path_depth_poses"] = _depth_pose_ate(rec_dir, sequence)
    if colmap and m["colmap"].get("ok") and "vs_gt" in m["colmap"]:
        g = m["colmap"]["vs_gt"]
        row["colmap"] = {"ate_rmse": g["rmse"], "ate_over_path": g["relative"], "frames": g["n_frames"]}
    return row


def _depth_pose_ate(rec_dir: Path, sequence: Path) -> float:
    """ATE / path of the trajectory ``hybrid.reconstruct --poses depth`` would give from this reconstruction's
    depth maps (PnP odometry, the PoseNet's steps where it fails), against the SfM poses."""
    rec = read_reconstruction(rec_dir)
    seq = read_sinus(sequence).sequence
    seq = seq.subset(range(len(rec.poses)))
    poses, _ = depth_odometry(seq, rec.depth, np.asarray(rec.info["K_full"]), seq.mask, rec.poses)
    gt = seq.world_from_camera
    return absolute_trajectory_error(poses, gt, "sim3")["rmse"] / path_length(gt)


def _colmap_row(sequence: Path, frames: int | None, work_dir: Path) -> dict:
    """pycolmap alone on the same frames with the same K and settings as the adaptation's SfM targets: its
    sparse depths, linearly interpolated over each frame (nearest beyond their hull), scored as a depth map,
    and its trajectory. How much of an SfM-anchored figure is the two SfM reconstructions agreeing."""
    sinus = read_sinus(sequence)
    seq = sinus.sequence if frames is None else sinus.sequence.subset(range(min(frames, len(sinus.sequence))))
    small = colmap_frames(seq)
    res = colmap_sequence(small, work_dir)
    H, W = seq.size
    sx, sy = W / small.width, H / small.height  # COLMAP's pixels -> the full frames'
    yy, xx = np.mgrid[0:H:8, 0:W:8]
    maps = {}
    for i in res.registered.tolist():
        xy, z, _ = res.inlier_observations(i)
        if len(z) < 4:
            continue
        full = scale_pixels(xy, sx, sy)
        lin = griddata(full, z, (xx, yy), method="linear")
        lin = np.where(np.isfinite(lin), lin, griddata(full, z, (xx, yy), method="nearest"))
        dense = cv2.resize(lin.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
        maps[i] = dense * (seq.mask > 0) if seq.mask is not None else dense
    obs = sinus.observations()  # pixels of the full frames; a prefix keeps its own frames' observations
    obs_frame, obs_xy, obs_z = obs.frame, obs.xy, obs.z
    points = {i: (obs_xy[obs_frame == i], obs_z[obs_frame == i]) for i in maps if (obs_frame == i).any()}
    scores = sparse_scores(lambda i: maps[i], points, with_constant=True)
    gt = seq.world_from_camera
    ate = absolute_trajectory_error(res.world_from_camera, gt, "sim3")
    return {
        "abs_rel": scores["abs_rel"],
        "constant_abs_rel": scores["constant"]["abs_rel"],
        "ate_rmse": ate["rmse"],
        "ate_over_path": ate["rmse"] / path_length(gt[res.registered]),
        "frames": scores["n_frames"],
        "registered": len(res.registered),
        "points": len(res.points),
    }


def _adapted_row(
    name: str,
    seed: int,
    student: Path,
    teacher: Path | None,
    sequence: Path,
    steps: int,
    tmp: Path,
    base: dict,
) -> dict:
    anchor, keys, sfm = VARIANTS[name]
    rec = tmp / f"{name}@{seed}"
    info = reconstruct(
        ReconstructOptions(
            checkpoint=student,
            out=rec,
            adapt=steps,
            adapt_teacher=teacher,
            adapt_anchor=anchor,
            adapt_overrides=keys,
            adapt_sfm=sfm is not None,
            adapt_sfm_weights=sfm or (0.0, 0.0),
            adapt_seed=seed,
            **base,
        )
    )
    a = info["adaptation"]
    return {
        **_row(rec, sequence, False),
        "anchor": anchor,
        "config": list(keys),
        "sfm_weights": list(sfm) if sfm else None,
        "sfm": a.get("sfm"),
        "seed": seed,
        "photometric_before": a["photometric_before"],
        "photometric_after": a["photometric_after"],
        "seconds": a["seconds"],
        "threads": torch.get_num_threads(),
    }


def _mean_row(rows: list[dict]) -> dict:
    """The mean over seeds of each figure, and the spread (min, max) of Abs Rel and ATE / path."""
    abs_rel = [r["abs_rel"]["mean"] for r in rows]
    ate = [r["ate_over_path"] for r in rows]
    return {
        "abs_rel": {"mean": float(np.mean(abs_rel)), "min": min(abs_rel), "max": max(abs_rel)},
        "constant_abs_rel": rows[0]["constant_abs_rel"],
        "ate_over_path": float(np.mean(ate)),
        "ate_over_path_range": [min(ate), max(ate)],
        "ate_over_path_depth_poses": float(np.mean([r["ate_over_path_depth_poses"] for r in rows])),
        "ate_over_path_depth_poses_range": [
            min(r["ate_over_path_depth_poses"] for r in rows),
            max(r["ate_over_path_depth_poses"] for r in rows),
        ],
        "seeds": [r["seed"] for r in rows],
        "photometric_before": float(np.mean([r["photometric_before"] for r in rows])),
        "photometric_after": float(np.mean([r["photometric_after"] for r in rows])),
        "seconds": float(np.mean([r["seconds"] for r in rows])),
    }


def run(
    student: Path,
    teacher: Path | None,
    sequence: Path,
    steps: int,
    variants: list[str],
    frames: int | None,
    colmap: bool,
    seeds: tuple[int, ...] = (0,),
) -> dict:
    out: dict = {"sequence": str(sequence), "student": str(student), "teacher": str(teacher), "steps": steps}
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="real-adapt-") as tmp:
        # the PoseNet's trajectory; the depth-map odometry's is computed from the same reconstruction
        base = dict(sequence=sequence, max_frames=frames, progress=False, poses="network")
        if teacher is not None:
            reconstruct(ReconstructOptions(checkpoint=teacher, out=Path(tmp) / "teacher", **base))
            rows["teacher"] = _row(Path(tmp) / "teacher", sequence, False)
        reconstruct(ReconstructOptions(checkpoint=student, out=Path(tmp) / "student", **base))
        rows["student"] = _row(Path(tmp) / "student", sequence, colmap)
        for name in variants:
            for seed in seeds:
                rows[name if len(seeds) == 1 else f"{name}@{seed}"] = _adapted_row(
                    name, seed, student, teacher, sequence, steps, Path(tmp), base
                )
            if len(seeds) > 1:
                rows[f"{name}@mean"] = _mean_row([rows[f"{name}@{seed}"] for seed in seeds])
        rows["colmap_depth"] = _colmap_row(sequence, frames, Path(tmp) / "colmap")
    out["rows"] = rows
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("student", type=Path)
    p.add_argument("--teacher", type=Path, help="the run's teacher (its row, and the teacher anchor)")
    p.add_argument("--sequence", type=Path, default=SINUS)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--frames", type=int, help="the first N frames only (smoke tests)")
    p.add_argument(
        "--seeds", type=int, nargs="+", default=[0], help="adapt once per seed (rows NAME@SEED and NAME@mean)"
    )
    p.add_argument("--no-colmap", dest="colmap", action="store_false")
    add_output_argument(p, "real_adaptation")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not args.sequence.is_dir():
        raise SystemExit(f"{args.sequence}: no such folder (the sinus SfM sequence)")
    report = run(
        args.student,
        args.teacher,
        args.sequence,
        args.steps,
        args.variants,
        args.frames,
        args.colmap,
        tuple(args.seeds),
    )
    write_json(args.out, report)
    print(
        f"{'row':28s} {'Abs Rel':>8s} {'constant':>8s} {'ATE/path':>9s} {'(depth poses)':>13s} "
        f"{'photometric':>16s} {'s':>5s}"
    )
    for name, r in report["rows"].items():
        ph = f"{r['photometric_before']:.4f}->{r['photometric_after']:.4f}" if "seconds" in r else ""
        sec = f"{r['seconds']:.0f}" if "seconds" in r else ""
        depth_poses = r.get("ate_over_path_depth_poses")
        dp = f"{100 * depth_poses:.2f}%" if depth_poses is not None else ""
        print(
            f"{name:28s} {r['abs_rel']['mean']:8.3f} {r['constant_abs_rel']['mean']:8.3f} "
            f"{100 * r['ate_over_path']:8.2f}% {dp:>13s} {ph:>16s} {sec:>5s}"
        )
        if "colmap" in r:
            print(f"{'pycolmap, same frames':28s} {'':8s} {'':8s} {100 * r['colmap']['ate_over_path']:8.2f}%")
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
