"""Does a trained student use its cost volume, and how much depth contrast do student and teacher keep?

On held-out synthetic sequences (``geometry.synthetic.HELD_OUT_SEEDS``, as benchmarks/accuracy_synthetic.py)
with the two earlier frames t - step and t - 2 step as lookup frames (``--step``, default 1: the previous two),
the student's depth is scored (Abs Rel, median scaling) with
the cost volume built from (a) its PoseNet's poses, (b) the ground-truth poses scaled to its depth, (c) zeros.
It also prints the learned plane range, how much the cost varies across planes per pixel (std / mean over the
bins), the PoseNet's translations to t-1 and t-2 against the (scaled) truth, and the log-depth spread of the
student's and the teacher's depth relative to the truth's on one lumen and one surface frame.

    python -m experiments.probe_cost_volume STUDENT_CKPT [--teacher TEACHER_CKPT] [--sequences 4] [--frames 20]
        [--step 1] [--out experiments/results/probe_cost_volume.json]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from experiments.common import add_output_argument, frames_tensor, held_out_sequences
from geometry.synthetic import held_out_scene
from hybrid.evaluation.depth import evaluate_depth
from hybrid.io import write_json
from hybrid.models import load_student, load_teacher


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--teacher")
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--step", type=int, default=1, help="lookup frames t - step and t - 2 step (default 1)")
    add_output_argument(p, "probe_cost_volume")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    loaded = load_student(args.checkpoint)
    model, cfg = loaded.model, loaded.cfg
    teacher = load_teacher(args.teacher, cfg) if args.teacher else None
    size = (cfg.data.width, cfg.data.height)
    rng = model.depth_net.cost_volume.depth_range
    report: dict = {
        "checkpoint": str(args.checkpoint),
        "plane_range_mm": [float(rng.d_min), float(rng.d_max)],
        "step": args.step,
    }
    print(f"learned plane range: {float(rng.d_min):.1f} - {float(rng.d_max):.1f} mm")
    variants = {
        "posenet poses": ([], []),
        "ground-truth poses (scaled)": ([], []),
        "zero cost volume": ([], []),
    }
    spread = []
    report["frames"] = []
    for i, seq in enumerate(held_out_sequences(size, args.frames, args.sequences)):
        scene = held_out_scene(i)
        frames, K = frames_tensor(seq.images), torch.from_numpy(seq.K).float()[None]
        k = args.step
        for t in range(2 * k, len(frames)):
            target, sources = frames[t : t + 1], torch.stack([frames[t - k], frames[t - 2 * k]])[None]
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
                        for j in (k, 2 * k)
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
            if t == min(6, len(frames) - 1) and i < 2:
                cost = out["cost_volume"][0]
                level = cost.mean(0)
                rel = (cost.std(0) / level)[level > 0].flatten().numpy()
                report["frames"].append(
                    {
                        "scene": scene,
                        "frame": t,
                        "cost_std_over_mean_p10_p50_p90": np.percentile(rel, [10, 50, 90]),
                        "posenet_translation_t-1_t-2": posenet[0, :, :3, 3].numpy(),
                        "true_translation_scaled": truth[0, :, :3, 3].numpy(),
                    }
                )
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
    report["abs_rel"] = {}
    for name, (gts, preds) in variants.items():
        r = evaluate_depth(gts, preds, max_depth=150.0)["abs_rel"]
        report["abs_rel"][name] = r
        print(f"student Abs Rel with the cost volume from {name}: {r['mean']:.4f}")
    report["depth_spread"] = spread
    for row in spread:
        lo, hi = row["truth"]
        parts = [f"{row['scene']}: truth {lo:.1f}-{hi:.1f} mm"]
        for name in ("student", "teacher"):
            if name in row:
                ratio, a, b = row[name]
                parts.append(f"{name} log-depth spread {ratio:.2f} of the truth's, {a:.1f}-{b:.1f} mm")
        print("; ".join(parts))

    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
