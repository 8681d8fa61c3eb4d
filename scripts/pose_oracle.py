"""How much does the pose hold self-supervised depth back? Train the teacher's depth network alone, 300 steps,
on the cpu preset's synthetic training sequences, under one of these signals, and score held-out frames:

- ``supervised``: ground-truth depth, scale-invariant log loss (an upper bound for the network and budget);
- ``gt_pose``: Monodepth2's dense min-reprojection loss warping with the ground-truth poses;
- ``two_view_gt_length``: the same with the classical two-view rotation and direction
  (``geometry.two_view.relative_pose``) and the true translation length;
- ``two_view_fitted``: the two-view rotation and direction, length fitted to the network's own depth
  (``geometry.two_view.fitted_priors``), untrusted pairs left out (the teacher's
  ``pose_source=two_view_drop`` without the appearance and flow networks).

The self-supervised modes add edge-aware smoothness (1e-3) and the scale band (0.1, 20-80 mm).

    python scripts/pose_oracle.py MODE [MODE ...] [--steps 300] [--out benchmarks/results/pose_oracle.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from geometry.synthetic import HELD_OUT_SEEDS, held_out_scene, render_sequence
from geometry.two_view import fitted_priors, relative_pose
from geometry.warp import warp_image
from hybrid.config import make_config
from hybrid.metrics import evaluate_depth
from hybrid.train import build_teacher, load_sequences
from learning.losses import min_reprojection_loss, scale_band_loss, smoothness_loss

MODES = ("supervised", "gt_pose", "two_view_gt_length", "two_view_fitted")


def held_out(size: tuple[int, int]) -> list:
    return [
        render_sequence(scene=held_out_scene(i), frames=20, size=size, seed=seed)
        for i, seed in enumerate(HELD_OUT_SEEDS)
    ]


def score(net, sequences) -> float:
    net.eval()
    gts, preds = [], []
    with torch.no_grad():
        for s in sequences:
            frames = torch.from_numpy(s.images).permute(0, 3, 1, 2).float() / 255
            preds += list(net.predict_depth(frames)[:, 0].numpy())
            gts += list(s.depths)
    net.train()
    return float(evaluate_depth(gts, preds, max_depth=150.0)["abs_rel"]["mean"])


def run(mode: str, steps: int, batch: int, max_step: int, seed: int = 0) -> list[tuple[int, float]]:
    torch.manual_seed(seed)
    cfg = make_config("cpu")
    seqs = load_sequences(["synthetic"], cfg)
    test = held_out((cfg.data.width, cfg.data.height))
    net = build_teacher(cfg)
    params = list(net.depth_encoder.parameters()) + list(net.depth_decoder.parameters())
    opt = torch.optim.Adam(params, lr=cfg.teacher.lr, betas=cfg.optim.betas)
    rng = np.random.default_rng(seed)
    K = torch.from_numpy(seqs[0].K).float().expand(batch, 3, 3)
    priors: dict = {}

    def prior(i: int, t: int, s: int):
        if (i, t, s) not in priors:
            sq = seqs[i]
            priors[i, t, s] = relative_pose(sq.images[t], sq.images[s], sq.K, mask=sq.mask)
        return priors[i, t, s]

    curve = []
    for step in range(1, steps + 1):
        tgt, src, poses, trusted, points, weights, depth_gt = [], [], [], [], [], [], []
        for _ in range(batch):
            i = int(rng.integers(len(seqs)))
            sq = seqs[i]
            k = int(rng.integers(1, max_step + 1))
            t = int(rng.integers(k, len(sq.images) - k))
            tgt.append(sq.images[t])
            src.append([sq.images[t - k], sq.images[t + k]])
            depth_gt.append(sq.depths[t])
            row_pose, row_ok, row_pts, row_w = [], [], [], []
            for s in (t - k, t + k):
                true = np.linalg.inv(sq.world_from_camera[s]) @ sq.world_from_camera[t]
                if mode in ("supervised", "gt_pose"):
                    row_pose.append(true)
                    row_ok.append(True)
                    row_pts.append(np.zeros((2, 256, 2), np.float32))
                    row_w.append(np.zeros(256, np.float32))
                    continue
                est = prior(i, t, s)
                pose = est.b_from_a.copy()
                if mode == "two_view_gt_length":
                    pose[:3, 3] *= np.linalg.norm(true[:3, 3])
                row_pose.append(pose)
                row_ok.append(est.ok or mode == "two_view_gt_length")
                pts = np.zeros((2, 256, 2), np.float32)
                n = len(est.points_a)
                pts[0, :n], pts[1, :n] = est.points_a, est.points_b
                row_pts.append(pts)
                row_w.append((np.arange(256) < n).astype(np.float32))
            poses.append(row_pose)
            trusted.append(row_ok)
            points.append(row_pts)
            weights.append(row_w)
        target = torch.from_numpy(np.stack(tgt)).permute(0, 3, 1, 2).float() / 255
        sources = torch.from_numpy(np.stack(src)).permute(0, 1, 4, 2, 3).float() / 255
        poses_t = torch.from_numpy(np.stack(poses)).float()
        outputs = net.depth_outputs(target)
        if mode == "supervised":
            gt = torch.from_numpy(np.stack(depth_gt))[:, None]
            valid = (gt > 1e-3) & (gt < 150)
            r = (outputs[("depth", 0)].log() - gt.clamp(min=1e-3).log())[valid]
            loss = (r**2).mean() - 0.85 * r.mean() ** 2
        else:
            ok = torch.tensor(trusted)
            if mode == "two_view_fitted":
                pts_t, w_t = torch.from_numpy(np.stack(points)), torch.from_numpy(np.stack(weights))
                poses_t, ok = fitted_priors(outputs[("depth", 0)], poses_t, ok, pts_t, w_t, K)
            loss = 0.0
            for s in net.scales:
                depth = outputs[("depth", s)]
                warped, valid = zip(*[warp_image(sources[:, v], depth, poses_t[:, v], K) for v in range(2)])
                valid = torch.stack(valid, 1) * ok.float()[:, :, None, None, None]
                loss = loss + min_reprojection_loss(target, torch.stack(warped, 1), valid, identity=sources)
                disp = outputs[("disp", s)]
                image = F.interpolate(target, disp.shape[-2:], mode="area")
                loss = loss + 1e-3 * smoothness_loss(disp, image) / 2**s
            loss = loss / len(net.scales) + 0.1 * scale_band_loss(outputs[("depth", 0)], (20.0, 80.0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0:
            curve.append((step, score(net, test)))
            print(f"{mode} step {step}: held-out Abs Rel {curve[-1][1]:.3f}", flush=True)
    return curve


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("modes", nargs="+", choices=MODES)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--frame-step-max", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--out", default=str(Path(__file__).parents[1] / "benchmarks" / "results" / "pose_oracle.json")
    )
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    for mode in args.modes:
        t0 = time.time()
        curve = run(mode, args.steps, args.batch, args.frame_step_max)
        last = [a for _, a in curve[-3:]]
        results[mode] = {
            "curve": curve,
            "last_three_mean": float(np.mean(last)),
            "best": float(min(a for _, a in curve)),
            "seconds": round(time.time() - t0, 1),
            "steps": args.steps,
        }
        print(f"{mode}: mean of the last three evaluations {results[mode]['last_three_mean']:.3f}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
