"""Does per-video adaptation (``hybrid.reconstruct --adapt``) improve depth and trajectory on a real video?

On a sequence in the sinus SfM format (default: ``../shared/data/sinus-liu-seg13``), scored against its SfM
points and poses (``hybrid.evaluate``): the teacher and the student as trained, then the student adapted
with each variant (anchor and config keys), beside constant depth on the same points and pycolmap on the
same frames and intrinsics. Each row: sparse Abs Rel with its 95% CI, ATE RMSE over the path length, the
photometric error before and after, the adaptation's seconds.

    python -m experiments.real_adaptation STUDENT --teacher TEACHER [--steps 200] [--variants NAME ...]
        [--sequence DIR] [--frames N] [--no-colmap] [--out experiments/results/real_adaptation.json]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

from experiments.common import add_output_argument
from hybrid.evaluation.pipeline import EvaluateOptions, evaluate
from hybrid.io import write_json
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
    if colmap and m["colmap"].get("ok") and "vs_gt" in m["colmap"]:
        g = m["colmap"]["vs_gt"]
        row["colmap"] = {"ate_rmse": g["rmse"], "ate_over_path": g["relative"], "frames": g["n_frames"]}
    return row


def run(
    student: Path,
    teacher: Path | None,
    sequence: Path,
    steps: int,
    variants: list[str],
    frames: int | None,
    colmap: bool,
) -> dict:
    out: dict = {"sequence": str(sequence), "student": str(student), "teacher": str(teacher), "steps": steps}
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="real-adapt-") as tmp:
        base = dict(sequence=sequence, max_frames=frames, progress=False)
        if teacher is not None:
            reconstruct(ReconstructOptions(checkpoint=teacher, out=Path(tmp) / "teacher", **base))
            rows["teacher"] = _row(Path(tmp) / "teacher", sequence, False)
        reconstruct(ReconstructOptions(checkpoint=student, out=Path(tmp) / "student", **base))
        rows["student"] = _row(Path(tmp) / "student", sequence, colmap)
        for name in variants:
            anchor, keys, sfm = VARIANTS[name]
            rec = Path(tmp) / name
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
                    **base,
                )
            )
            a = info["adaptation"]
            rows[name] = {
                **_row(rec, sequence, False),
                "anchor": anchor,
                "config": list(keys),
                "sfm_weights": list(sfm) if sfm else None,
                "sfm": a.get("sfm"),
                "photometric_before": a["photometric_before"],
                "photometric_after": a["photometric_after"],
                "seconds": a["seconds"],
                "threads": torch.get_num_threads(),
            }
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
    p.add_argument("--no-colmap", dest="colmap", action="store_false")
    add_output_argument(p, "real_adaptation")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not args.sequence.is_dir():
        raise SystemExit(f"{args.sequence}: no such folder (the sinus SfM sequence)")
    report = run(
        args.student, args.teacher, args.sequence, args.steps, args.variants, args.frames, args.colmap
    )
    write_json(args.out, report)
    print(f"{'row':28s} {'Abs Rel':>8s} {'constant':>8s} {'ATE/path':>9s} {'photometric':>16s} {'s':>5s}")
    for name, r in report["rows"].items():
        ph = f"{r['photometric_before']:.4f}->{r['photometric_after']:.4f}" if "seconds" in r else ""
        sec = f"{r['seconds']:.0f}" if "seconds" in r else ""
        print(
            f"{name:28s} {r['abs_rel']['mean']:8.3f} {r['constant_abs_rel']['mean']:8.3f} "
            f"{100 * r['ate_over_path']:8.2f}% {ph:>16s} {sec:>5s}"
        )
        if "colmap" in r:
            print(f"{'pycolmap, same frames':28s} {'':8s} {'':8s} {100 * r['colmap']['ate_over_path']:8.2f}%")
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
