"""Depth accuracy on held-out synthetic sequences: a trained student vs an untrained network vs constant
depth (and, with ``--teacher``, the single-frame teacher).

Held-out sequences (``geometry.synthetic.HELD_OUT_SEEDS``, lumen and surface alternating; training uses seeds
``cfg.seed + i``) are rendered at the checkpoint's input size. Depth is predicted in streaming mode with V
test frames (the paper's convention: the target and V - 1 cached earlier frames; default 3) and scored only
on the frames that have all V - 1 earlier frames; metrics follow the protocol of ``hybrid.evaluation``
(per-frame median scaling, 1e-3 < gt < 150 mm, clamp, 95% CIs over frames).
The constant-depth baseline predicts one value everywhere (after median scaling: the frame's median depth).

    python -m experiments.accuracy_synthetic CKPT [--teacher TEACHER_CKPT] [--sequences 4] [--frames 20]
        [--views 3] [--seed-start N] [--out experiments/results/accuracy_synthetic.json]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from tqdm import tqdm

from experiments.common import add_output_argument, frames_tensor
from geometry.synthetic import HELD_OUT_SEEDS, held_out_scene, render_sequence
from hybrid.evaluation.depth import DEPTH_METRIC_KEYS, evaluate_depth
from hybrid.evaluation.tables import format_table
from hybrid.io import write_json
from hybrid.models import build_student, load_student, load_teacher
from learning.inference import StreamingDepth


def predict(model, seq, num_sources: int) -> list[np.ndarray]:
    """Streaming depth of every frame of ``seq`` with up to ``num_sources`` cached lookup frames."""
    stream = StreamingDepth(model, torch.from_numpy(seq.K).float()[None], num_sources=num_sources)
    return [stream.push(frame[None])["depth"][0, 0].numpy() for frame in frames_tensor(seq.images)]


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--teacher", help="also score this single-frame teacher checkpoint (teacher.pt)")
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--views", type=int, default=3, help="test frames V per target, itself included (V >= 1)")
    p.add_argument(
        "--seed-start",
        type=int,
        help=f"first of --sequences consecutive seeds (default: the held-out seeds {HELD_OUT_SEEDS}; 0 with "
        "--frames 60 scores the cpu preset's own training sequences, to measure the generalisation gap)",
    )
    add_output_argument(p, "accuracy_synthetic")
    args = p.parse_args(argv)
    if args.views < 1 or args.views > args.frames:
        p.error(f"--views must be in 1..--frames ({args.frames}), got {args.views}")
    if args.seed_start is None and args.sequences > len(HELD_OUT_SEEDS):
        p.error(f"there are {len(HELD_OUT_SEEDS)} held-out seeds; for more sequences pass --seed-start")
    seeds = (
        list(HELD_OUT_SEEDS[: args.sequences])
        if args.seed_start is None
        else list(range(args.seed_start, args.seed_start + args.sequences))
    )
    torch.set_num_threads(args.threads)
    loaded = load_student(args.checkpoint)
    cfg = loaded.cfg
    torch.manual_seed(0)
    untrained = build_student(cfg).eval()
    teacher = load_teacher(args.teacher, cfg) if args.teacher else None
    size = (cfg.data.width, cfg.data.height)
    gts, scenes, preds = [], [], {"trained": [], "untrained": [], "constant": []}
    if teacher is not None:
        preds["teacher (single frame)"] = []
    for i, seed in enumerate(tqdm(seeds, desc="held-out sequences")):
        scene = held_out_scene(i)
        seq = render_sequence(scene=scene, frames=args.frames, size=size, seed=seed)
        first = args.views - 1  # scored: the frames that have all V - 1 earlier frames
        gts += list(seq.depths[first:])
        scenes += [scene] * (len(seq.depths) - first)
        with torch.no_grad():
            preds["trained"] += predict(loaded.model, seq, args.views - 1)[first:]
            preds["untrained"] += predict(untrained, seq, args.views - 1)[first:]
            if teacher is not None:
                preds["teacher (single frame)"] += list(
                    teacher.predict_depth(frames_tensor(seq.images[first:]))[:, 0].numpy()
                )
        preds["constant"] += [np.ones_like(d) for d in seq.depths[first:]]
    results = {name: evaluate_depth(gts, p, max_depth=150.0) for name, p in preds.items()}
    print(format_table(results, DEPTH_METRIC_KEYS[:7]))
    by_scene = {}
    for scene in ("lumen", "surface"):
        idx = [i for i, s in enumerate(scenes) if s == scene]
        if idx:
            by_scene[scene] = {
                name: evaluate_depth([gts[i] for i in idx], [p[i] for i in idx], max_depth=150.0)
                for name, p in preds.items()
            }
            print(f"\n{scene} sequences only ({len(idx)} frames)")
            print(format_table(by_scene[scene], DEPTH_METRIC_KEYS[:3]))
    report = {
        "checkpoint": str(args.checkpoint),
        "teacher": args.teacher,
        "step": loaded.step,
        "views": args.views,
        "scored_from_frame": args.views - 1,
        "sequences": args.sequences,
        "frames": args.frames,
        "seeds": seeds,
        "size": list(size),
        "results": results,
        "by_scene": by_scene,
    }
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
