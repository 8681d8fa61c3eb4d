"""Does a trained student use its cost volume, and how much depth contrast do student and teacher keep?

On held-out synthetic sequences (``geometry.synthetic.HELD_OUT_SEEDS``, as benchmarks/accuracy_synthetic.py)
with the two previous frames as lookup frames, the student's depth is scored (Abs Rel, median scaling) with
the cost volume built from (a) its PoseNet's poses, (b) the ground-truth poses scaled to its depth, (c) zeros.
It also prints the learned plane range, how much the cost varies across planes per pixel (std / mean over the
bins), the PoseNet's translations to t-1 and t-2 against the (scaled) truth, and the log-depth spread of the
student's and the teacher's depth relative to the truth's on one lumen and one surface frame.

    python scripts/probe_cost_volume.py STUDENT_CKPT [--teacher TEACHER_CKPT]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from geometry.synthetic import HELD_OUT_SEEDS, held_out_scene, render_sequence
from hybrid.metrics import evaluate_depth
from hybrid.reconstruct import load_model
from hybrid.train import load_teacher


def _frames(seq) -> torch.Tensor:
    return torch.from_numpy(seq.images).permute(0, 3, 1, 2).float() / 255


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--teacher")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    loaded = load_model(args.checkpoint)
    model, cfg = loaded.model, loaded.cfg
    teacher = load_teacher(Path(args.teacher), cfg, torch.device("cpu")) if args.teacher else None
    size = (cfg.data.width, cfg.data.height)
    rng = model.depth_net.cost_volume.depth_range
    print(f"learned plane range: {float(rng.d_min):.1f} - {float(rng.d_max):.1f} mm")
    variants = {
        "posenet poses": ([], []),
        "ground-truth poses (scaled)": ([], []),
        "zero cost volume": ([], []),
    }
    spread = []
    for i, seed in enumerate(HELD_OUT_SEEDS):
        scene = held_out_scene(i)
        seq = render_sequence(scene=scene, frames=20, size=size, seed=seed)
        frames, K = _frames(seq), torch.from_numpy(seq.K).float()[None]
        for t in range(2, len(frames)):
            target, sources = frames[t : t + 1], torch.stack([frames[t - 1], frames[t - 2]])[None]
            with torch.no_grad():
                posenet = torch.stack(
                    [model.pose_net.src_from_tgt(target, sources[:, j], False) for j in range(2)], 1
                )
                out = model(target, sources, posenet, K)
                depth = out["depth"]
                gt_depth = seq.depths[t]
                scale = float(depth.median()) / float(np.median(gt_depth[gt_depth > 0]))
                truth = torch.stack(
                    [
                        torch.from_numpy(
                            np.linalg.inv(seq.world_from_camera[t - j]) @ seq.world_from_camera[t]
                        )
                        for j in (1, 2)
                    ]
                ).float()[None]
                truth[..., :3, 3] *= scale
                preds = {
                    "posenet poses": depth,
                    "ground-truth poses (scaled)": model(target, sources, truth, K)["depth"],
                    "zero cost volume": model(
                        target, sources, posenet, K, zero_cost_volume=torch.tensor([True])
                    )["depth"],
                }
            for name, d in preds.items():
                variants[name][0].append(gt_depth)
                variants[name][1].append(d[0, 0].numpy())
            if t == 6 and i < 2:
                cost = out["cost_volume"][0]
                level = cost.mean(0)
                rel = (cost.std(0) / level)[level > 0].flatten().numpy()
                print(
                    f"{scene} frame {t}: cost std/mean over planes, 10/50/90th percentile "
                    f"{np.percentile(rel, [10, 50, 90]).round(4).tolist()}"
                )
                print(
                    f"  PoseNet translation to t-1, t-2: {posenet[0, :, :3, 3].numpy().round(2).tolist()}; "
                    f"truth (scaled): {truth[0, :, :3, 3].numpy().round(2).tolist()}"
                )
                valid = (gt_depth > 1e-3) & (gt_depth < 150)
                ref = np.log(gt_depth[valid]).std()
                row = {"scene": scene, "truth": (gt_depth[valid].min(), gt_depth[valid].max())}
                named = {"student": depth[0, 0].numpy()}
                if teacher is not None:
                    with torch.no_grad():
                        named["teacher"] = teacher.predict_depth(target)[0, 0].numpy()
                for name, d in named.items():
                    row[name] = (np.log(d[valid]).std() / ref, d[valid].min(), d[valid].max())
                spread.append(row)
    for name, (gts, preds) in variants.items():
        r = evaluate_depth(gts, preds, max_depth=150.0)["abs_rel"]
        print(f"student Abs Rel with the cost volume from {name}: {r['mean']:.4f}")
    for row in spread:
        lo, hi = row["truth"]
        parts = [f"{row['scene']}: truth {lo:.1f}-{hi:.1f} mm"]
        for name in ("student", "teacher"):
            if name in row:
                ratio, a, b = row[name]
                parts.append(f"{name} log-depth spread {ratio:.2f} of the truth's, {a:.1f}-{b:.1f} mm")
        print("; ".join(parts))


if __name__ == "__main__":
    main()
