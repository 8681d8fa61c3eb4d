"""``python -m hybrid.evaluate``: a reconstruction against ground truth, or a checkpoint on a public dataset.

    python -m hybrid.evaluate RECONSTRUCTION_DIR --gt SEQUENCE [--max-depth MM] [--min-depth MM] [--colmap]
        [--views 1,2,3,4,5,10,20,30] [--teacher CKPT] [--device {cpu,cuda,mps}] [--colmap-max-size PX]
    python -m hybrid.evaluate --dataset NAME ROOT --checkpoint CKPT --out DIR [--split FILE]
        [--gt-depths NPZ] [--views 1,2] [--max-depth MM] [--pose-split FILE ...] [--no-poses]

The second form scores the split's frames (default: every frame with depth) as the paper's Table 1 and the
dataset's pose sequences as its Table 7, with the dataset's depth cap (``hybrid.evaluation.datasets``).

What it measures (the protocol) is written once in ``hybrid.evaluation``; what it writes in
``hybrid.evaluation.pipeline``. COLMAP failing gives exit status 2 (the network's metrics are written).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hybrid.cli import run_command, setup_logging
from hybrid.data.datasets import DATASETS
from hybrid.evaluation.datasets import (
    DEFAULT_VIEWS,
    DatasetEvalOptions,
    evaluate_dataset,
    format_dataset_tables,
)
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
  python -m hybrid.evaluate --dataset scared /data/SCARED --split splits/scared/test_files.txt \\
      --gt-depths splits/scared/gt_depths.npz --checkpoint runs/scared/checkpoints/student.pt --out eval_scared
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.evaluate",
        description="Evaluate a reconstruction against ground truth (and COLMAP).",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "reconstruction", type=Path, nargs="?", help="folder written by python -m hybrid.reconstruct"
    )
    p.add_argument(
        "--gt",
        type=Path,
        help="ground-truth sequence (plain folder with depth/ and poses.txt, or the sinus SfM folder)",
    )
    d = p.add_argument_group("a public dataset (instead of RECONSTRUCTION_DIR --gt)")
    d.add_argument(
        "--dataset",
        nargs=2,
        metavar=("NAME", "ROOT"),
        help=f"evaluate --checkpoint on dataset NAME ({', '.join(sorted(DATASETS))}) at ROOT",
    )
    d.add_argument("--checkpoint", type=Path, help="the student (or teacher, with --views 1) to evaluate")
    d.add_argument("--split", type=Path, help="split file of target frames (default: every frame with depth)")
    d.add_argument(
        "--gt-depths",
        type=Path,
        help="ground truth exported by python -m hybrid.data export-depth (same split)",
    )
    d.add_argument("--out", type=Path, help="folder for metrics.json and tables.txt")
    d.add_argument(
        "--pose-split",
        type=Path,
        action="append",
        default=[],
        help="a split file of one pose sequence (repeatable; default: the dataset's own pose sequences)",
    )
    d.add_argument("--no-poses", action="store_true", help="skip the pose evaluation")
    d.add_argument("--method", help="the row's name in the tables (default: the checkpoint's file name)")
    d.add_argument(
        "--save-predictions", action="store_true", help="also write the predictions (predictions_V*.npz)"
    )
    d.add_argument("--overwrite", action="store_true", help="replace --out (only a folder this tool wrote)")
    p.add_argument(
        "--max-depth",
        type=float,
        help="evaluation depth cap in mm (default 150, or the dataset's: 150 SCARED and Hamlyn, 180 SERV-CT)",
    )
    p.add_argument(
        "--min-depth", type=float, default=1e-3, help="evaluation depth floor in mm (default 1e-3)"
    )
    p.add_argument(
        "--colmap", action="store_true", help="also reconstruct the frames with COLMAP and compare"
    )
    p.add_argument(
        "--views",
        type=_parse_sweep,
        metavar="V,V,...",
        help="numbers of test frames V for the sweep, each the target and V - 1 earlier frames "
        "(default 1,2,3,4,5,10,20,30; with --dataset 1,2; '' for none)",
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


def _main_dataset(args: argparse.Namespace) -> int:
    name, root = args.dataset
    if args.out is None:
        print("error: --dataset needs --out DIR (where metrics.json and tables.txt go)", file=sys.stderr)
        return 2
    opts = DatasetEvalOptions(
        dataset=name,
        root=Path(root),
        out=args.out,
        checkpoint=args.checkpoint,
        split=args.split,
        gt_depths=args.gt_depths,
        views=args.views if args.views is not None else DEFAULT_VIEWS,
        max_depth=args.max_depth,
        min_depth=args.min_depth,
        poses=not args.no_poses,
        pose_splits=list(args.pose_split),
        device=args.device,
        progress=not args.quiet,
        save_predictions=args.save_predictions,
        overwrite=args.overwrite,
        method=args.method,
    )

    def body() -> int:
        metrics = evaluate_dataset(opts)
        print(format_dataset_tables(metrics))
        print(f"wrote {args.out / 'metrics.json'} and {args.out / 'tables.txt'}")
        return 0

    return run_command(body)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.quiet)
    if args.dataset:
        if args.reconstruction or args.gt:
            parser.error("--dataset replaces RECONSTRUCTION_DIR --gt SEQUENCE: give one or the other")
        return _main_dataset(args)
    if args.reconstruction is None or args.gt is None:
        parser.error(
            "give RECONSTRUCTION_DIR --gt SEQUENCE, or --dataset NAME ROOT --checkpoint CKPT --out DIR"
        )
    opts = EvaluateOptions(
        reconstruction=args.reconstruction,
        gt=args.gt,
        max_depth=args.max_depth if args.max_depth is not None else 150.0,
        min_depth=args.min_depth,
        colmap=args.colmap,
        sweep=args.views if args.views is not None else DEFAULT_SWEEP,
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
        if args.colmap and not metrics["colmap"]["ok"]:  # a measured outcome, in metrics.json, not a failure
            print(
                f"WARNING: COLMAP could not be compared: {metrics['colmap']['error']} (colmap.registered = "
                f"{metrics['colmap'].get('registered', 0)} in metrics.json; the network's metrics were written)",
                file=sys.stderr,
            )
        return 0

    return run_command(body)


if __name__ == "__main__":
    sys.exit(main())
