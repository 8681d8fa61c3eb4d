"""``python -m hybrid.data``: the public datasets on a user's disk.

    python -m hybrid.data check NAME ROOT            what is there, what is missing (exit 0 usable, 2 not)
    python -m hybrid.data split scared ROOT --out DIR    the anchors' split files from a SCARED root
    python -m hybrid.data split endoslam ROOT --out DIR  EndoSLAM's organ-wise folds (LowCam; --camera)
    python -m hybrid.data export-depth NAME ROOT --split FILE --out gt_depths.npz
                                                     the split's ground-truth depth in one file

NAME is one of the registered datasets (``hybrid.data.datasets.DATASETS``).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from hybrid.cli import EXIT_USER_ERROR, run_command, setup_logging
from hybrid.data.datasets import DATASETS, Dataset, get_dataset, read_split
from hybrid.data.datasets.scared import TEST_FRAMES
from hybrid.errors import SequenceError
from hybrid.evaluation.datasets import export_depth
from hybrid.outputs import check_apart_from_inputs

EXAMPLES = """examples:
  python -m hybrid.data check scared /data/SCARED
  python -m hybrid.data split scared /data/SCARED --out splits/scared
  python -m hybrid.data export-depth scared /data/SCARED --split splits/scared/test_files.txt \\
      --out splits/scared/gt_depths.npz
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.data",
        description="Check a public endoscopy dataset on disk, write its split files, export its depth.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    names = sorted(DATASETS)
    c = sub.add_parser("check", help="what is under ROOT and what is missing (exit 0: usable for training)")
    c.add_argument("name", choices=names, type=str.lower, help="the dataset")
    c.add_argument("root", type=Path, help="the dataset's root folder")
    s = sub.add_parser("split", help="write split files: SCARED's (the anchors'), EndoSLAM's organ folds")
    with_rule = sorted(n for n, d in DATASETS.items() if type(d).make_splits is not Dataset.make_splits)
    s.add_argument("name", choices=with_rule, type=str.lower)
    s.add_argument("root", type=Path)
    s.add_argument("--out", type=Path, required=True, help="folder for the split files")
    s.add_argument(
        "--test-frames",
        type=int,
        default=TEST_FRAMES,
        help=f"SCARED: test frames, spread evenly (default {TEST_FRAMES})",
    )
    s.add_argument(
        "--camera", default="LowCam", help="EndoSLAM: the camera whose trajectories make the folds"
    )
    s.add_argument(
        "--overwrite", action="store_true", help="replace split files in --out that hold other lines"
    )
    e = sub.add_parser(
        "export-depth", help="the split's ground-truth depth into one .npz (the anchors' format)"
    )
    e.add_argument("name", choices=names, type=str.lower)
    e.add_argument("root", type=Path)
    e.add_argument("--split", type=Path, required=True, help="split file (e.g. test_files.txt)")
    e.add_argument("--out", type=Path, required=True, help="output .npz (e.g. gt_depths.npz)")
    e.add_argument(
        "--overwrite", action="store_true", help="replace an existing --out (only one this command wrote)"
    )
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def write_splits(dataset, root: Path, out: Path, options: dict, overwrite: bool) -> dict[str, int]:
    """The dataset's split files, made beside ``out`` and moved in only when none would replace a file of
    other lines (unless ``overwrite``); ``out`` may not lie inside the dataset."""
    check_apart_from_inputs(out, [root])
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        return _move_splits_in(dataset, root, out, options, overwrite)
    except BaseException:
        if created and not any(out.iterdir()):
            out.rmdir()
        raise


def _move_splits_in(dataset, root: Path, out: Path, options: dict, overwrite: bool) -> dict[str, int]:
    with tempfile.TemporaryDirectory(prefix=".splits-", dir=out) as tmp:
        counts = dataset.make_splits(root, Path(tmp), **options)
        clashes = [
            n for n in counts if (out / n).exists() and (out / n).read_bytes() != (Path(tmp) / n).read_bytes()
        ]
        if clashes and not overwrite:
            raise SequenceError(
                f"{out}: {', '.join(clashes)} already exist(s) with other lines; pass --overwrite to replace "
                "them, or choose another --out"
            )
        for n in counts:
            os.replace(Path(tmp) / n, out / n)
    return counts


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(getattr(args, "quiet", False))

    def body() -> int:
        dataset = get_dataset(args.name)
        if args.command == "check":
            report = dataset.check(args.root)
            print(report.format())
            if not report.usable:
                print(f"error: nothing usable for training under {args.root}", file=sys.stderr)
                return EXIT_USER_ERROR
            return 0
        if args.command == "split":
            if args.test_frames < 1:
                raise SequenceError(f"--test-frames must be >= 1, got {args.test_frames}")
            options = (
                {"camera": args.camera} if args.name == "endoslam" else {"test_frames": args.test_frames}
            )
            counts = write_splits(dataset, args.root, args.out, options, args.overwrite)
            for name, n in counts.items():
                print(f"{args.out / name}: {n} frames")
            return 0
        if args.out.suffix != ".npz":
            raise SequenceError(f"{args.out}: the depth export is an .npz file")
        entries = read_split(args.split)
        path = export_depth(
            dataset,
            args.root,
            entries,
            args.out,
            progress=not args.quiet,
            overwrite=args.overwrite,
            inputs=(args.split,),
        )
        print(f"wrote {path} ({len(entries)} depth maps)")
        return 0

    return run_command(body)


if __name__ == "__main__":
    sys.exit(main())
