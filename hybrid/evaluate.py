"""``python -m hybrid.evaluate RECONSTRUCTION_DIR --gt SEQUENCE``: a reconstruction against ground truth.

    python -m hybrid.evaluate RECONSTRUCTION_DIR --gt SEQUENCE [--max-depth MM] [--min-depth MM] [--colmap]
        [--views 1,2,3,4,5,10,20,30] [--teacher CKPT] [--device {cpu,cuda,mps}] [--colmap-max-size PX]

What it measures (the protocol) is written once in ``hybrid.evaluation``; what it writes in
``hybrid.evaluation.pipeline``. COLMAP failing gives exit status 2 (the network's metrics are written).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hybrid.cli import run_command, setup_logging
from hybrid.evaluation.pipeline import DEFAULT_SWEEP, EvaluateOptions, evaluate
from hybrid.evaluation.tables import format_metrics


def _parse_sweep(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--views takes a comma-separated list like 1,2,5, got {text!r}"
        ) from None
    if any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"--views values must be >= 1 (1 = single frame), got {text!r}")
    return values


EXAMPLES = """examples:
  python -m hybrid.evaluate seq_reconstruction --gt seq
  python -m hybrid.evaluate seq_reconstruction --gt seq --views 1,2,3 --max-depth 180
  python -m hybrid.evaluate seq_reconstruction --gt seq --teacher runs/cpu/checkpoints/teacher.pt
  python -m hybrid.evaluate sinus_reconstruction --gt ../shared/data/sinus-liu-seg13 --colmap
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.evaluate",
        description="Evaluate a reconstruction against ground truth (and COLMAP).",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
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
        "--views",
        type=_parse_sweep,
        default=DEFAULT_SWEEP,
        metavar="V,V,...",
        help="numbers of test frames V for the sweep, each the target and V - 1 earlier frames "
        "(default 1,2,3,4,5,10,20,30; '' for none)",
    )
    p.add_argument(
        "--teacher",
        type=Path,
        metavar="CKPT",
        help="a teacher checkpoint (RUN/checkpoints/teacher.pt): its single-frame scores on each sweep row's "
        "frames go beside the row",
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
    setup_logging(args.quiet)
    opts = EvaluateOptions(
        reconstruction=args.reconstruction,
        gt=args.gt,
        max_depth=args.max_depth,
        min_depth=args.min_depth,
        colmap=args.colmap,
        sweep=args.views,
        device=args.device,
        teacher=args.teacher,
        colmap_max_size=args.colmap_max_size,
        colmap_min_tri_angle=args.colmap_min_tri_angle,
        progress=not args.quiet,
    )

    def body() -> int:
        metrics = evaluate(opts)
        print(format_metrics(metrics))
        print(f"wrote {args.reconstruction / 'metrics.json'} and {args.reconstruction / 'report.html'}")
        if args.colmap and not metrics["colmap"]["ok"]:
            print(
                f"error: COLMAP check failed: {metrics['colmap']['error']} (the network's metrics were written)",
                file=sys.stderr,
            )
            return 2
        return 0

    return run_command(body)


if __name__ == "__main__":
    sys.exit(main())
