"""``python -m hybrid.demo`` (``make demo``): the main job on the embedded default data.

1. Renders a synthetic endoscopy sequence with ground truth (a colon-like lumen by default) into
   ``OUT/sequence``, with a report of its frames, depth and trajectory.
2. Trains the model on that sequence for a few steps (teacher then student, at 128x96), unless
   ``--checkpoint`` names a trained student (e.g. ``runs/cpu/checkpoints/student.pt`` from the ``cpu`` preset).
   A few steps only show the pipeline working; they do not give good depth.
3. Reconstructs the sequence with the multi-frame model (depth maps, poses refined by gtsam, fused point
   cloud, COLMAP model).
4. Evaluates the reconstruction against the ground truth and prints the table.

Everything lands in ``OUT`` (default ``demo_out/``); open ``OUT/sequence_report.html`` and
``OUT/reconstruction/report.html``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from hybrid.cli import run_command, setup_logging, size_argument
from hybrid.data.readers import read_sequence
from hybrid.data.synthetic import generate_sequence
from hybrid.evaluation.pipeline import EvaluateOptions, evaluate
from hybrid.evaluation.tables import format_metrics
from hybrid.reconstruction.pipeline import ReconstructOptions, reconstruct
from hybrid.report import sequence_report
from hybrid.training.run import TrainOptions, run_training

DEMO_TRAINING = [
    "data.width=128",
    "data.height=96",
    "model.num_bins=32",
    "model.num_keypoints=256",
    "optim.lr=2e-4",
    "teacher.lr=2e-4",
    "log_every=10",
    "checkpoint_every=1000",
]


EXAMPLES = """examples:
  python -m hybrid.demo
  python -m hybrid.demo --checkpoint runs/cpu/checkpoints/student.pt --scene surface --frames 40
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.demo",
        description=__doc__.split("\n\n")[0],
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--out", type=Path, default=Path("demo_out"), help="everything goes here (default demo_out)"
    )
    p.add_argument(
        "--scene", choices=["lumen", "surface"], default="lumen", help="scene family (default lumen)"
    )
    p.add_argument("--frames", type=int, default=24, help="frames to render (default 24)")
    p.add_argument(
        "--size",
        type=size_argument(lo=32, hi=4096),
        default=(320, 256),
        metavar="WxH",
        help="default 320x256",
    )
    p.add_argument("--seed", type=int, default=7, help="the sequence's seed (default 7)")
    p.add_argument(
        "--checkpoint", type=Path, help="a trained student checkpoint (default: train one briefly)"
    )
    p.add_argument(
        "--train-steps", type=int, default=40, help="student steps when training here (default 40)"
    )
    return p


def run_demo(args: argparse.Namespace) -> int:
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    seq_dir = out / "sequence"
    generate_sequence(
        seq_dir,
        scene=args.scene,
        frames=args.frames,
        size=args.size,
        seed=args.seed,
        overwrite=True,
        progress=True,
    )
    seq = read_sequence(seq_dir)
    report = sequence_report(
        seq, out / "sequence_report.html", f"Synthetic {args.scene} sequence (seed {args.seed})"
    )
    print(f"rendered {len(seq)} frames to {seq_dir}; report: {report}")
    checkpoint = args.checkpoint
    if checkpoint is None:
        run = out / "train"
        shutil.rmtree(run, ignore_errors=True)  # the demo's own previous run: start afresh
        steps = max(1, args.train_steps)
        overrides = DEMO_TRAINING + [
            f"optim.max_steps={steps}",
            f"teacher.flow_max_steps={max(1, steps // 4)}",
            f"teacher.depth_max_steps={max(1, steps // 2)}",
        ]
        run_training(TrainOptions(data=[str(seq_dir)], out=run, preset="smoke", overrides=overrides))
        checkpoint = run / "checkpoints" / "student.pt"
    recon = out / "reconstruction"
    info = reconstruct(ReconstructOptions(sequence=seq_dir, out=recon, checkpoint=checkpoint, overwrite=True))
    print(f"wrote {info['out']}")
    metrics = evaluate(EvaluateOptions(reconstruction=recon, gt=seq_dir))
    print(format_metrics(metrics))
    print(f"reconstruction report: {recon / 'report.html'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging()
    return run_command(lambda: run_demo(args))


if __name__ == "__main__":
    sys.exit(main())
