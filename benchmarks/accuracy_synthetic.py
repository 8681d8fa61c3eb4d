"""Depth accuracy on held-out synthetic sequences: a trained checkpoint vs an untrained network vs constant depth.

Held-out sequences are rendered with seeds the training never used (training uses seeds cfg.seed + i for
i < data.synth_sequences; these are ``geometry.synthetic.HELD_OUT_SEEDS``), lumen and surface families
alternating, at the checkpoint's input size. Depth is predicted in streaming mode with V source frames;
metrics use per-frame median scaling, the mask 1e-3 < gt < 150 mm and the clamp (DESIGN.md's protocol), with
95% CIs over frames.
The constant-depth baseline predicts one value everywhere (after median scaling: the frame's median depth).

    python benchmarks/accuracy_synthetic.py CKPT [--sequences 4] [--frames 20] [--views 2]
        [--out benchmarks/results/accuracy_synthetic.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from geometry.synthetic import HELD_OUT_SEEDS, held_out_scene, render_sequence
from hybrid.metrics import DEPTH_METRIC_KEYS, evaluate_depth, format_table
from hybrid.reconstruct import load_model
from hybrid.train import build_student, load_teacher
from learning.inference import StreamingDepth


def predict(model, seq, views: int) -> list[np.ndarray]:
    K = torch.from_numpy(seq.K).float()[None]
    stream = StreamingDepth(model, K, num_sources=views)
    out = []
    for im in seq.images:
        frame = torch.from_numpy(im).permute(2, 0, 1)[None].float() / 255
        out.append(stream.push(frame)["depth"][0, 0].numpy())
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--views", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--seed-start",
        type=int,
        help="first of --sequences consecutive seeds (default: the held-out seeds "
        f"{HELD_OUT_SEEDS[0]}-{HELD_OUT_SEEDS[-1]}; 0 with --frames 60 scores the cpu preset's training "
        "sequences, to measure the generalisation gap)",
    )
    p.add_argument("--teacher", help="also score this single-frame teacher checkpoint (teacher_last.pt)")
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "accuracy_synthetic.json"))
    args = p.parse_args()
    if args.seed_start is None and args.sequences > len(HELD_OUT_SEEDS):
        p.error(f"there are {len(HELD_OUT_SEEDS)} held-out seeds; for more sequences pass --seed-start")
    seeds = (
        list(HELD_OUT_SEEDS[: args.sequences])
        if args.seed_start is None
        else list(range(args.seed_start, args.seed_start + args.sequences))
    )
    torch.set_num_threads(args.threads)
    loaded = load_model(args.checkpoint)
    trained, cfg = loaded.model, loaded.cfg
    torch.manual_seed(0)
    untrained = build_student(cfg).eval()
    teacher = None
    if args.teacher:
        teacher = load_teacher(Path(args.teacher), cfg, torch.device("cpu"))
    size = (cfg.data.width, cfg.data.height)
    gts, scenes, preds = [], [], {"trained": [], "untrained": [], "constant": []}
    if teacher is not None:
        preds["teacher (single frame)"] = []
    for i, seed in enumerate(tqdm(seeds, desc="held-out sequences")):
        scene = held_out_scene(i)
        seq = render_sequence(scene=scene, frames=args.frames, size=size, seed=seed)
        gts += list(seq.depths)
        scenes += [scene] * len(seq.depths)
        with torch.no_grad():
            preds["trained"] += predict(trained, seq, args.views)
            preds["untrained"] += predict(untrained, seq, args.views)
        preds["constant"] += [np.ones_like(d) for d in seq.depths]
        if teacher is not None:
            with torch.no_grad():
                frames = torch.from_numpy(seq.images).permute(0, 3, 1, 2).float() / 255
                preds["teacher (single frame)"] += list(teacher.predict_depth(frames)[:, 0].numpy())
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
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def plain(x):
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [plain(v) for v in x]
        return float(x) if isinstance(x, np.floating | np.integer) else x

    out.write_text(
        json.dumps(
            {
                "checkpoint": str(args.checkpoint),
                "step": -1 if loaded.step is None else loaded.step,
                "views": args.views,
                "sequences": args.sequences,
                "frames": args.frames,
                "seed_start": seeds[0],
                "seeds": seeds,
                "size": list(size),
                "results": plain(results),
                "by_scene": plain(by_scene),
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
