"""``python -m hybrid.demo`` (``make demo``): the main job on the embedded default data.

1. Renders a synthetic endoscopy sequence with ground truth (``hybrid.synth``: a colon-like lumen by
   default) into ``OUT/sequence``, with a report of its frames, depth and trajectory.
2. Trains the model on that sequence for a few steps (``hybrid.train``, teacher then student, at 128x96),
   unless ``--checkpoint`` names a trained student (e.g. ``runs/cpu/checkpoints/last.pt`` from the ``cpu``
   preset). A few steps only show the pipeline working; they do not give good depth.
3. Reconstructs the sequence with the multi-frame model (``hybrid.reconstruct``: depth maps, poses refined
   by gtsam, fused point cloud, COLMAP model).
4. Evaluates the reconstruction against the ground truth (``hybrid.evaluate``) and prints the table.

Everything lands in ``OUT`` (default ``demo_out/``); open ``OUT/sequence_report.html`` and
``OUT/reconstruction/report.html``.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

import numpy as np

from hybrid.data.sequence import Sequence, read_sequence
from hybrid.report import HtmlReport, colorize_depth, image_grid, trajectory_figure

logger = logging.getLogger("hybrid.demo")

DEMO_TRAINING = [
    "--set",
    "data.width=128",
    "--set",
    "data.height=96",
    "--set",
    "model.num_bins=32",
    "--set",
    "model.num_keypoints=256",
    "--set",
    "optim.lr=2e-4",
    "--set",
    "teacher.lr=2e-4",
    "--set",
    "log_every=10",
    "--set",
    "checkpoint_every=1000",
]


def sequence_report(seq: Sequence, path: Path, title: str) -> Path:
    """Frames, depth and trajectory of a sequence with ground truth, as one HTML file."""
    n = len(seq)
    pick = np.unique(np.linspace(0, n - 1, min(n, 10)).round().astype(int))
    rep = HtmlReport(title)
    rep.text(f"{n} frames of {seq.width}x{seq.height} px; units {seq.units}; source {seq.source}.")
    rep.heading("Frames")
    rep.image(image_grid([seq.image(i) for i in pick], cols=5), f"frames {', '.join(map(str, pick))}")
    if seq.has_depth:
        depths = [seq.depth(i) for i in pick]
        valid = np.concatenate([d[d > 0] for d in depths])
        lo, hi = np.percentile(valid, [2, 98]) if valid.size else (1.0, 2.0)
        rep.heading("Ground-truth depth")
        rep.image(
            image_grid([colorize_depth(d, lo, hi) for d in depths], cols=5),
            f"depth {lo:.0f}-{hi:.0f} {seq.units} (bright = near)",
        )
        rep.table(
            ["frame", "min", "median", "max"],
            [
                [int(i), float(d[d > 0].min()), float(np.median(d[d > 0])), float(d.max())]
                for i, d in zip(pick, depths)
                if (d > 0).any()
            ],
        )
    if seq.has_poses:
        centres = seq.world_from_camera[:, :3, 3]
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        rep.heading("Camera trajectory")
        rep.image(trajectory_figure({"ground truth": centres}), "camera centres")
        rep.text(
            f"path length {steps.sum():.1f} {seq.units}; per-frame motion median {np.median(steps):.2f}, "
            f"max {steps.max():.2f}; {int((steps < 0.05 * max(np.median(steps), 1e-9)).sum())} paused frames"
        )
    return rep.write(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hybrid.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="demo_out")
    p.add_argument("--scene", choices=["lumen", "surface"], default="lumen")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--size", default="320x256")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--checkpoint", help="a trained student checkpoint (default: train one for a few steps)")
    p.add_argument(
        "--train-steps", type=int, default=40, help="student steps when training here (default 40)"
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from hybrid.synth import generate_sequence

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    w, h = (int(v) for v in args.size.lower().split("x"))
    seq_dir = out / "sequence"
    generate_sequence(
        seq_dir,
        scene=args.scene,
        frames=args.frames,
        size=(w, h),
        seed=args.seed,
        overwrite=True,
        progress=True,
    )
    seq = read_sequence(seq_dir)
    report = sequence_report(
        seq, out / "sequence_report.html", f"Synthetic {args.scene} sequence (seed {args.seed})"
    )
    print(f"rendered {len(seq)} frames to {seq_dir}; report: {report}")
    from hybrid import evaluate, reconstruct, train

    checkpoint = args.checkpoint
    if checkpoint is None:
        run = out / "train"
        shutil.rmtree(run, ignore_errors=True)  # the demo's own previous run: start afresh
        steps = max(1, args.train_steps)
        code = train.main(
            [
                "--preset",
                "smoke",
                "--data",
                str(seq_dir),
                "--out",
                str(run),
                *DEMO_TRAINING,
                "--set",
                f"optim.max_steps={steps}",
                "--set",
                f"teacher.flow_max_steps={max(1, steps // 4)}",
                "--set",
                f"teacher.depth_max_steps={max(1, steps // 2)}",
            ]
        )
        if code:
            return code
        checkpoint = str(run / "checkpoints" / "last.pt")
    recon = out / "reconstruction"
    code = reconstruct.main([str(seq_dir), "--out", str(recon), "--checkpoint", checkpoint, "--overwrite"])
    if code:
        return code
    code = evaluate.main([str(recon), "--gt", str(seq_dir)])
    if code == 0:
        print(f"reconstruction report: {recon / 'report.html'}")
    return code


if __name__ == "__main__":
    sys.exit(main())
