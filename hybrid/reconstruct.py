"""``python -m hybrid.reconstruct SEQUENCE``: depth maps, camera poses, a point cloud and a COLMAP model.

    python -m hybrid.reconstruct SEQUENCE [--checkpoint CKPT] [--frames V] [--out DIR] [--no-refine]
        [--max-frames N] [--size WxH] [--estimate-intrinsics] [--device {cpu,cuda,mps}] [--overwrite]

What it writes and how: ``hybrid.reconstruction.pipeline``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hybrid.cli import run_command, setup_logging, size_argument
from hybrid.reconstruction.pipeline import ReconstructOptions, reconstruct


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.reconstruct",
        description="Depth maps, camera poses, a point cloud and a COLMAP model of an endoscopic sequence.",
    )
    p.add_argument("sequence", type=Path, help="sequence folder, video file, or sinus SfM folder")
    p.add_argument(
        "--checkpoint", type=Path, help="student checkpoint (default: the installed default weights)"
    )
    p.add_argument(
        "--frames", type=int, default=2, metavar="V", help="source frames in the cost volume (default 2)"
    )
    p.add_argument("--out", type=Path, help="output folder (default SEQUENCE/reconstruction/)")
    p.add_argument(
        "--refine",
        dest="refine",
        action="store_true",
        default=True,
        help="gtsam pose-graph refinement with skip pairs (t, t+2), (t, t+4) (default)",
    )
    p.add_argument("--no-refine", dest="refine", action="store_false", help="keep the chained network poses")
    p.add_argument("--max-frames", type=int, help="use only the first N frames")
    p.add_argument(
        "--size",
        type=size_argument(multiple=32),
        help="network input WIDTHxHEIGHT (default: the checkpoint's)",
    )
    p.add_argument(
        "--estimate-intrinsics",
        action="store_true",
        help="without intrinsics.txt: estimate K by COLMAP self-calibration (SIMPLE_RADIAL)",
    )
    p.add_argument("--device", choices=["cpu", "cuda", "mps"], help="default: cuda, then mps, then cpu")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.quiet)
    opts = ReconstructOptions(
        sequence=args.sequence,
        out=args.out,
        checkpoint=args.checkpoint,
        num_sources=args.frames,
        refine=args.refine,
        max_frames=args.max_frames,
        size=args.size,
        estimate_intrinsics=args.estimate_intrinsics,
        device=args.device,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )

    def body() -> int:
        info = reconstruct(opts)
        fps = info["fps"]
        print(f"wrote {info['out']}")
        print(
            f"{info['num_frames']} frames in {info['timings']['wall']:.1f} s: {fps['total']:.2f} frames/s "
            f"overall, {fps['network']:.2f} frames/s network only ({info['device']})"
        )
        for w in info["warnings"]:
            print(f"WARNING: {w}", file=sys.stderr)
        return 0

    return run_command(body)


if __name__ == "__main__":
    sys.exit(main())
