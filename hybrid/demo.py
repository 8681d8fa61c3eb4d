"""``python -m hybrid.demo`` (``make demo``): the main job on the embedded default data.

1. Renders a synthetic endoscopy sequence with ground truth (a colon-like lumen by default) into
   ``OUT/sequence``, with a report of its frames, depth and trajectory.
2. Reconstructs it with the shipped default weights (``hybrid/weights/default.pt``, see its
   ``MODEL_CARD.md``), or ``--checkpoint``'s student; ``--train-steps N`` instead trains teacher and student
   on the sequence itself for N steps first (a few steps show the training pipeline, not good depth).
   The reconstruction: depth maps, poses, fused point cloud, COLMAP model.
3. Evaluates the reconstruction against the ground truth, prints the tables and the model's Abs Rel beside
   constant depth on the same frames.

Everything lands in ``OUT`` (default ``demo_out/``); open ``OUT/sequence_report.html`` and
``OUT/reconstruction/report.html``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hybrid.cli import run_command, setup_logging, size_argument
from hybrid.data.readers import read_sequence
from hybrid.data.synthetic import generate_sequence
from hybrid.errors import OutputError
from hybrid.evaluation.pipeline import EvaluateOptions, evaluate
from hybrid.evaluation.tables import format_metrics
from hybrid.outputs import (
    MARKER,
    check_apart_from_inputs,
    check_replaceable,
    check_writable,
    read_marker,
    write_marker,
)
from hybrid.reconstruction.pipeline import ReconstructOptions, reconstruct
from hybrid.report import sequence_report
from hybrid.training.run import TrainOptions, run_training

WRITTEN_BY = "hybrid.demo"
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
  python -m hybrid.demo --train-steps 40      # the training pipeline on the demo sequence (no good depth)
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
        "--checkpoint",
        type=Path,
        help="a trained student checkpoint (default: the shipped default weights, hybrid/weights/default.pt)",
    )
    p.add_argument(
        "--train-steps",
        type=int,
        metavar="N",
        help="train teacher and student on the demo sequence for N student steps first, into OUT/train, and "
        "reconstruct with that (the training pipeline; a few steps give no good depth)",
    )
    return p


def run_demo(args: argparse.Namespace) -> int:
    out = args.out
    # the demo's own folder: a rerun replaces what it wrote there (and says so); any other folder is refused
    check_apart_from_inputs(out, [args.checkpoint] if args.checkpoint else [])
    if out.is_dir() and any(out.iterdir()):
        marker = read_marker(out)
        if marker is None:
            raise OutputError(
                f"{out}: exists and was not written by this tool's demo (no {MARKER}); the demo writes into "
                "a folder of its own: choose another --out"
            )
        check_replaceable(out, marker, WRITTEN_BY, "(a rerun)")
    check_writable(out)
    out.mkdir(parents=True, exist_ok=True)
    if read_marker(out) is None:
        write_marker(out, WRITTEN_BY)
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
    if args.train_steps is not None:
        checkpoint = _train_briefly(seq_dir, out / "train", args.train_steps)
    recon = out / "reconstruction"
    info = reconstruct(ReconstructOptions(sequence=seq_dir, out=recon, checkpoint=checkpoint, overwrite=True))
    print(f"wrote {info['out']}")
    metrics = evaluate(EvaluateOptions(reconstruction=recon, gt=seq_dir))
    print(format_metrics(metrics))
    print(summary_line(info["model"], metrics))
    print(f"reconstruction report: {recon / 'report.html'}")
    return 0


def _train_briefly(seq_dir: Path, run: Path, steps: int) -> Path:
    """Teacher and student on the demo sequence for ``steps`` student steps, into ``run``; the demo's own
    earlier run there is replaced, anything else in its place is refused (hybrid.outputs)."""
    marker = read_marker(run)
    overrides = DEMO_TRAINING + [
        f"optim.max_steps={steps}",
        f"teacher.flow_max_steps={max(1, steps // 4)}",
        f"teacher.depth_max_steps={max(1, steps // 2)}",
    ]
    run_training(
        TrainOptions(
            data=[str(seq_dir)],
            out=run,
            preset="smoke",
            overrides=overrides,
            overwrite=marker is not None and marker.get("written_by") == "hybrid.train",
        )
    )
    return run / "checkpoints" / "student.pt"


def summary_line(model: dict, metrics: dict) -> str:
    """The demo's verdict: which weights (sha256, card) and their Abs Rel beside constant depth."""
    which = {
        "default": "the default model",
        "checkpoint": "the checkpoint",
        "untrained": "an UNTRAINED model",
    }
    name = which.get(model["source"], model["source"])
    if model.get("sha256"):
        name += f" ({Path(model['checkpoint']).name}, sha256 {model['sha256'][:12]}...)"
    if "abs_rel" not in metrics or "depth_constant" not in metrics:
        return f"{name}: no dense ground-truth depth to score"
    ours, const = metrics["abs_rel"], metrics["depth_constant"]["abs_rel"]
    lo, hi = ours["ci95"]
    line = (
        f"Abs Rel of {name}: {ours['mean']:.3f} [{lo:.3f}, {hi:.3f}] against constant depth's "
        f"{const['mean']:.3f} on the same {metrics['n_frames']} frames"
    )
    if model.get("model_card"):
        line += f"; model card: {model['model_card']}"
    return line


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.train_steps is not None and args.train_steps < 1:
        parser.error(f"--train-steps must be >= 1, got {args.train_steps}")
    if args.train_steps is not None and args.checkpoint is not None:
        parser.error("--train-steps trains a model here; --checkpoint names one: use one of them")
    setup_logging()
    return run_command(lambda: run_demo(args))


if __name__ == "__main__":
    sys.exit(main())
