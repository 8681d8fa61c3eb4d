"""``python -m hybrid.synth OUT --scene lumen ...``: a synthetic endoscopy sequence with ground truth.

The generator is the leaf package :mod:`geometry.synthetic` (determinism per seed and the ground truth's
conventions: :mod:`geometry.synthetic.sequence`); :func:`hybrid.data.synthetic.generate_sequence` writes the
plain sequence folder.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from geometry.synthetic import SCENES, TEXTURES
from hybrid.cli import run_command, size_argument
from hybrid.data.synthetic import generate_sequence

EXAMPLES = """examples:
  python -m hybrid.synth out/lumen --scene lumen --frames 60 --seed 0
  python -m hybrid.synth out/surface --scene surface --frames 60 --size 320x256 --texture strong
  python -m hybrid.synth out/round --fov-mask --no-flicker --hfov 90
  python -m hybrid.synth out/wide --size 448x252 --fov-mask   # 16:9, round field of view, like sinus video

The defaults look like real sinus endoscopy (tools/frame_stats.py of every seed inside the envelope of
real frames: python -m experiments.frame_realism; docs/synthetic_realism.md): smooth wet tissue, a few
bright glints, thin vessels, organic folds, mild motion blur and sensor noise; the camera adapts its
glint, black level, white balance and edge enhancement per sequence.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.synth",
        description="Render a synthetic endoscopy sequence with depth, poses and intrinsics into a plain "
        "sequence folder.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("out", type=Path, help="output folder (must not exist or be empty, unless --overwrite)")
    p.add_argument(
        "--scene", choices=SCENES, default="lumen", help="lumen (colon-like tube) or surface (tissue)"
    )
    p.add_argument("--frames", type=int, default=30, help="number of frames (default 30)")
    p.add_argument(
        "--size", type=size_argument(lo=8, hi=4096), default=(320, 256), help="WIDTHxHEIGHT (default 320x256)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--texture",
        choices=TEXTURES,
        default="endoscopic",
        help="endoscopic (low contrast, default) or strong (high contrast, for SIFT / COLMAP)",
    )
    p.add_argument(
        "--hfov", type=float, default=72.0, help="horizontal field of view in degrees (default 72)"
    )
    p.add_argument(
        "--fov-mask",
        action="store_true",
        help="round field of view with a black border, written as mask.png: on a 5:4 frame the circle "
        "clips the corners, on a wide one (e.g. 16:9, --size 448x252) its diameter is the frame height",
    )
    p.add_argument("--no-flicker", action="store_true", help="constant exposure gain noise (flicker 0)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing output folder (only one this tool wrote)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error(f"--frames must be >= 1, got {args.frames}")
    if not 10.0 <= args.hfov <= 170.0:
        parser.error(f"--hfov must be in [10, 170] degrees, got {args.hfov}")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    overrides = {"flicker": 0.0} if args.no_flicker else {}

    def body() -> int:
        summary = generate_sequence(
            args.out,
            scene=args.scene,
            frames=args.frames,
            size=args.size,
            seed=args.seed,
            texture=args.texture,
            hfov_deg=args.hfov,
            fov_mask=args.fov_mask,
            overwrite=args.overwrite,
            progress=not args.quiet,
            **overrides,
        )
        lo, hi = summary["depth_mm"]
        print(f"wrote {summary['path']}")
        print(
            f"{summary['scene']} seed {summary['seed']}: {summary['frames']} frames "
            f"{args.size[0]}x{args.size[1]}, texture {summary['texture']}, depth {lo:.1f}-{hi:.1f} mm, mean "
            f"brightness {summary['mean_brightness']:.2f}, {summary['frames'] / summary['seconds']:.1f} frames/s"
        )
        return 0

    return run_command(body)


if __name__ == "__main__":
    sys.exit(main())
