"""Relative-pose accuracy on held-out synthetic sequences: classical two-view (DIS flow + essential matrix)
and, optionally, a trained checkpoint's PoseNet.

For frame pairs (a, a+k) of the held-out seeds (``geometry.synthetic.HELD_OUT_SEEDS``, both scene
families) with at least 0.5 mm of motion, prints the mean rotation error (degrees), the median angle between
the estimated and true translation directions, and for the PoseNet the correlation of its translation length
with the true one (per-frame scale is free, so this only shows whether it tracks speed at all).

    python -m experiments.two_view_pose [--steps 1 3] [--checkpoint CKPT] [--out ...json]
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import torch

from experiments.common import add_output_argument, frames_tensor, held_out_sequences
from geometry.trajectory import rotation_angle
from geometry.two_view import relative_pose
from hybrid.checkpoint import load_checkpoint
from hybrid.config import config_from_dict
from hybrid.io import write_json
from hybrid.models import load_student, load_teacher


def errors(true: np.ndarray, est: np.ndarray) -> tuple[float, float]:
    rot = math.degrees(float(rotation_angle(true[:3, :3].T @ est[:3, :3])))
    a, b = true[:3, 3], est[:3, 3]
    cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12)
    return rot, math.degrees(math.acos(np.clip(cos, -1, 1)))


def load_pose_net(path: str) -> torch.nn.Module:
    """The PoseNet of a student or a teacher checkpoint, in eval mode."""
    ckpt = load_checkpoint(path)
    if ckpt.get("kind") == "teacher":
        return load_teacher(path, config_from_dict(ckpt["config"], path)).pose_net.eval()
    return load_student(path).model.pose_net.eval()


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, nargs="+", default=[1, 3])
    p.add_argument("--size", type=int, nargs=2, default=[128, 96], metavar=("W", "H"))
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--checkpoint", help="also score this checkpoint's PoseNet (student or teacher)")
    add_output_argument(p, "two_view_pose")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    pose_net = load_pose_net(args.checkpoint) if args.checkpoint else None
    sequences = held_out_sequences(tuple(args.size), args.frames, args.sequences)
    results = {}
    for k in args.steps:
        rows = {"two_view": [], "posenet": []}
        ok_count = total = 0
        for seq in sequences:
            T = seq.world_from_camera
            if pose_net is not None:
                ims = frames_tensor(seq.images)
                with torch.no_grad():
                    later_from_earlier = pose_net(ims[:-k], ims[k:]).double().numpy()
            for a in range(len(seq.images) - k):
                true = np.linalg.inv(T[a + k]) @ T[a]
                if np.linalg.norm(true[:3, 3]) < 0.5:
                    continue
                total += 1
                est = relative_pose(seq.images[a], seq.images[a + k], seq.K)
                if est.ok:
                    ok_count += 1
                    rows["two_view"].append((*errors(true, est.b_from_a), 0.0, 0.0))
                if pose_net is not None:
                    e = later_from_earlier[a]
                    rows["posenet"].append(
                        (*errors(true, e), np.linalg.norm(true[:3, 3]), np.linalg.norm(e[:3, 3]))
                    )
        res = {"pairs": total, "two_view_ok": ok_count}
        for name, r in rows.items():
            if not r:
                continue
            r = np.array(r)
            res[name] = {
                "rotation_error_deg_mean": float(r[:, 0].mean()),
                "translation_direction_error_deg_median": float(np.median(r[:, 1])),
                "translation_direction_error_deg_p80": float(np.percentile(r[:, 1], 80)),
            }
            if name == "posenet":
                res[name]["length_correlation"] = float(np.corrcoef(r[:, 2], r[:, 3])[0, 1])
        results[f"step{k}"] = res
        print(f"step {k}: {json.dumps(res)}")
    report = {"size": args.size, "checkpoint": args.checkpoint, "results": results}
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
