"""``python -m hybrid.reconstruct SEQUENCE``: depth maps, camera poses, a point cloud and a COLMAP model.

    python -m hybrid.reconstruct SEQUENCE [--checkpoint CKPT] [--views V] [--lookup K|parallax] [--frames N] [--out DIR]
        [--refine | --no-refine] [--size WxH] [--estimate-intrinsics] [--adapt [STEPS]] [--adapt-teacher CKPT]
        [--no-adapt-sfm] [--adapt-sfm-weights POSE DEPTH] [--adapt-seed N] [--poses network|depth]
        [--device {cpu,cuda,mps}] [--overwrite]

What it writes and how: ``hybrid.reconstruction.pipeline``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hybrid.cli import EXIT_USER_ERROR, lookup_argument, run_command, setup_logging, size_argument
from hybrid.reconstruction.odometry import POSE_SOURCES
from hybrid.reconstruction.pipeline import (
    DEFAULT_ADAPT_STEPS,
    DEFAULT_LOOKUP,
    DEFAULT_VIEWS,
    REFINE_DEFAULT,
    ReconstructOptions,
    reconstruct,
)
from hybrid.training.adapt import ADAPT_OVERRIDES, ANCHORS
from learning.inference import LOOKUP_BUFFER, MIN_SWEEP_PX

EXAMPLES = """examples:
  python -m hybrid.reconstruct clip.mp4 --checkpoint runs/cpu/checkpoints/student.pt
  python -m hybrid.reconstruct seq/ --checkpoint student.pt --views 5 --frames 100 --out seq_rec
  python -m hybrid.reconstruct clip.mp4 --checkpoint student.pt --estimate-intrinsics --refine
  python -m hybrid.reconstruct clip.mp4 --checkpoint runs/cpu/checkpoints/teacher.pt --out clip_teacher
  python -m hybrid.reconstruct clip.mp4 --checkpoint runs/cpu/checkpoints/student.pt --adapt 300
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.reconstruct",
        description="Depth maps, camera poses, a point cloud and a COLMAP model of an endoscopic sequence.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "sequence", type=Path, help="sequence folder, video file (mp4, avi, ...), or sinus SfM folder"
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        help="student weights (RUN/checkpoints/student.pt), or a teacher's (teacher.pt) to run it as a "
        "single-frame model (default: the installed default weights, else an untrained model with a warning)",
    )
    p.add_argument(
        "--views",
        type=int,
        metavar="V",
        help="test frames per target, itself included: the cost volume matches it against V - 1 earlier "
        f"frames (the paper's V; default {DEFAULT_VIEWS} for a student, 1 = single frame; a teacher "
        "checkpoint runs with 1 only)",
    )
    p.add_argument(
        "--lookup",
        type=lookup_argument,
        default=DEFAULT_LOOKUP,
        metavar="K|parallax",
        help="which earlier frames: K = frames t-K, t-2K, ... (1 = the previous frames, as the paper); "
        f"'parallax' = of the last {LOOKUP_BUFFER}, the newest that give the plane sweep {MIN_SWEEP_PX:g} "
        f"matching pixels of parallax (default {DEFAULT_LOOKUP})",
    )
    p.add_argument("--frames", type=int, metavar="N", help="use only the first N frames (default: all)")
    p.add_argument(
        "--out",
        type=Path,
        help="output folder (default: <name>_reconstruction beside the input; never inside an input)",
    )
    p.add_argument(
        "--refine",
        dest="refine",
        action="store_true",
        default=REFINE_DEFAULT,
        help="gtsam pose-graph refinement with skip pairs (t, t+2), (t, t+4)"
        + (
            " (default)"
            if REFINE_DEFAULT
            else " (off by default: it did not lower the error; see the README)"
        ),
    )
    p.add_argument(
        "--no-refine",
        dest="refine",
        action="store_false",
        help="keep the chained network poses" + (" " if REFINE_DEFAULT else " (the default)"),
    )
    p.add_argument(
        "--size",
        type=size_argument(multiple=32),
        metavar="WxH",
        help="network input WIDTHxHEIGHT, multiples of 32 (default: the checkpoint's training size)",
    )
    p.add_argument(
        "--estimate-intrinsics",
        action="store_true",
        help="without intrinsics.txt: estimate K by COLMAP self-calibration and say how sure it is",
    )
    p.add_argument(
        "--adapt",
        type=int,
        nargs="?",
        const=DEFAULT_ADAPT_STEPS,
        metavar="STEPS",
        help="first fine-tune the student on this sequence alone, self-supervised (no ground truth), for STEPS "
        f"steps (default {DEFAULT_ADAPT_STEPS}); the adapted weights go to OUT/adapt/student.pt and the report "
        "shows the photometric error before and after",
    )
    p.add_argument(
        "--adapt-teacher",
        type=Path,
        metavar="CKPT",
        help="the teacher for the adaptation's cross-teaching (default: the run's own, found beside the "
        "checkpoint; without one that term is off)",
    )
    p.add_argument(
        "--adapt-anchor",
        choices=ANCHORS,
        help="whom the adaptation's cross-teaching pulls toward: the run's teacher (the paper), self (the "
        "student as it was before adapting; no teacher checkpoint needed), or auto (default): the teacher "
        "when --adapt-teacher names one or one lies beside the checkpoint, else self (the default weights "
        "ship without a teacher)",
    )
    p.add_argument(
        "--adapt-set",
        dest="adapt_overrides",
        action="append",
        metavar="KEY=VALUE",
        help="a config key for the adaptation, e.g. loss.cross_teaching=1 (repeatable; replaces the default "
        f"{' '.join(ADAPT_OVERRIDES)})",
    )
    p.add_argument(
        "--adapt-sfm",
        action=argparse.BooleanOptionalAction,
        help="reconstruct the sequence with COLMAP first and adapt toward its poses and sparse depths, taken "
        "from the video itself (default: on; without a reconstruction the adaptation goes on without them "
        "and says so)",
    )
    p.add_argument(
        "--adapt-sfm-weights",
        type=float,
        nargs=2,
        metavar=("POSE", "DEPTH"),
        help="loss weights of the COLMAP pose prior and of its sparse depths (default: 1 1)",
    )
    p.add_argument(
        "--poses",
        choices=POSE_SOURCES,
        help="the trajectory from the depth maps (default; each step by PnP on optical flow, frame t's depth "
        "giving the 3-D points, the PoseNet's step where PnP fails; hybrid.reconstruction.odometry) or from "
        "the chained PoseNet (the default with --refine, which refines the PoseNet's own edges)",
    )
    p.add_argument(
        "--adapt-seed",
        type=int,
        help="the adaptation's sample order and augmentations (default 0)",
    )
    p.add_argument("--device", choices=["cpu", "cuda", "mps"], help="default: cuda, then mps, then cpu")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing output folder (only one this tool wrote; it says what it removes)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")
    return p


ADAPT_FLAGS = {
    "adapt_teacher": "--adapt-teacher",
    "adapt_anchor": "--adapt-anchor",
    "adapt_overrides": "--adapt-set",
    "adapt_sfm": "--adapt-sfm / --no-adapt-sfm",
    "adapt_sfm_weights": "--adapt-sfm-weights",
    "adapt_seed": "--adapt-seed",
}


def option_errors(args: argparse.Namespace) -> list[str]:
    """Options that contradict each other or mean nothing here, as messages (empty: none)."""
    errors = []
    given = [flag for name, flag in ADAPT_FLAGS.items() if getattr(args, name) is not None]
    if given and args.adapt is None:
        errors.append(
            f"{', '.join(given)} set(s) the adaptation, but --adapt is not given: add --adapt or drop them"
        )
    if args.adapt_sfm_weights is not None and min(args.adapt_sfm_weights) < 0:
        errors.append(
            f"--adapt-sfm-weights are loss weights, >= 0, got {' '.join(map(str, args.adapt_sfm_weights))}"
        )
    return errors


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.quiet)
    errors = option_errors(args)
    if errors:
        print(f"error: {errors[0]}", file=sys.stderr)
        return EXIT_USER_ERROR
    opts = ReconstructOptions(
        sequence=args.sequence,
        out=args.out,
        checkpoint=args.checkpoint,
        views=args.views,
        lookup=args.lookup,
        refine=args.refine,
        max_frames=args.frames,
        size=args.size,
        estimate_intrinsics=args.estimate_intrinsics,
        adapt=args.adapt,
        adapt_teacher=args.adapt_teacher,
        adapt_overrides=args.adapt_overrides,
        adapt_anchor=args.adapt_anchor or "auto",
        adapt_sfm=True if args.adapt_sfm is None else args.adapt_sfm,
        adapt_sfm_weights=tuple(args.adapt_sfm_weights or (1.0, 1.0)),
        adapt_seed=args.adapt_seed or 0,
        poses=args.poses,
        device=args.device,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )

    def body() -> int:
        info = reconstruct(opts)
        fps = info["fps"]
        print(f"wrote {info['out']}")
        if info.get("adaptation"):
            a = info["adaptation"]
            print(
                f"adapted for {a['steps']} steps in {a['seconds']:.0f} s: photometric error "
                f"{a['photometric_before']:.4f} -> {a['photometric_after']:.4f} "
                f"({100 * a['photometric_change']:+.1f}%), weights in {Path(info['out']) / a['checkpoint']}"
            )
        print(
            f"{info['num_frames']} frames in {info['timings']['wall']:.1f} s: {fps['total']:.2f} frames/s "
            f"overall, {fps['network']:.2f} frames/s network only ({info['device']})"
        )
        for w in info["warnings"]:
            print(f"WARNING: {w}", file=sys.stderr)
        return 0

    return run_command(body, "the output folder was not written (nothing partial is left)")


if __name__ == "__main__":
    sys.exit(main())
