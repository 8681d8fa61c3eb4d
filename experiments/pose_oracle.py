"""How much does the pose hold self-supervised depth back? The teacher's depth network alone, trained by the
project's training loop on the cpu preset's synthetic sequences under one of these signals, scored on the
held-out sequences every 50 steps:

- ``supervised``: ground-truth depth, scale-invariant log loss (an upper bound for the network and budget);
- ``gt_pose``: Monodepth2's dense min-reprojection loss warping with the ground-truth poses;
- ``two_view_gt_length``: the same with the classical two-view rotation and direction
  (``geometry.two_view.relative_pose``) and the true translation length, every pair kept;
- ``two_view_fitted``: the two-view rotation and direction, length fitted to the network's own depth
  (``geometry.two_view.fitted_priors``), untrusted pairs left out (the teacher's ``pose_source=two_view_drop``
  without its flow and appearance networks).

The self-supervised modes add the teacher's edge-aware disparity smoothness and its scale band, with the
weights of the run config (``teacher.disparity_smoothness``, ``teacher.scale_band``, ``loss.scale_band_mm``
of the cpu preset, unless ``--set`` changes them). Batches, optimiser and schedule are those of
``hybrid.training`` (the teacher's batch size and learning rate, frame steps up to ``teacher.frame_step_max``).

    python -m experiments.pose_oracle MODE [MODE ...] [--steps 300] [--set KEY=VALUE ...]
        [--out experiments/results/pose_oracle.json]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from experiments.common import add_output_argument, frames_tensor, held_out_sequences
from geometry.photometric import specular_mask
from geometry.two_view import fitted_priors
from geometry.warp import warp_sources
from hybrid.config import TrainConfig, make_config
from hybrid.data.samples import TripletDataset
from hybrid.data.sources import load_sequences
from hybrid.evaluation.depth import evaluate_depth
from hybrid.io import write_json
from hybrid.models import build_teacher
from hybrid.training.loop import Dist, Loop
from learning.batch import POSE_PRIOR_KEYS
from learning.losses import (
    illumination_decline_loss,
    min_reprojection_loss,
    scale_band_loss,
    smoothness_loss,
)

MODES = ("supervised", "gt_pose", "two_view_gt_length", "two_view_fitted")


def scale_invariant_log_loss(depth: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Eigen et al.'s loss with lambda 0.85 over the valid pixels (``B,1,H,W`` each)."""
    r = (depth.log() - gt.clamp(min=1e-3).log())[valid]
    return (r**2).mean() - 0.85 * r.mean() ** 2


class OracleStep(nn.Module):
    """``forward(batch)`` -> the loss of the teacher's depth network alone under one pose signal."""

    def __init__(self, cfg: TrainConfig, mode: str):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.net = build_teacher(cfg)
        self.mode = mode
        self.smoothness = cfg.teacher.disparity_smoothness
        self.band, self.band_mm = cfg.teacher.scale_band, tuple(cfg.loss.scale_band_mm)
        self.light_falloff, self.specular = cfg.loss.light_falloff, cfg.loss.specular_threshold
        self.illumination, self.gamma = cfg.teacher.illumination, cfg.loss.illumination_gamma
        self.gamma_min = cfg.loss.illumination_gamma_min
        self.normals = cfg.loss.illumination_normals
        self.log: dict = {}

    def parameters_trained(self) -> list[nn.Parameter]:
        return list(self.net.depth_encoder.parameters()) + list(self.net.depth_decoder.parameters())

    def source_poses(self, batch: dict, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``src_from_tgt`` ``B,S,4,4`` of the loss sources and which pairs count ``B,S``."""
        if self.mode == "gt_pose":
            return batch["pose_gt"], batch["pose_gt_valid"]
        if self.mode == "two_view_gt_length":
            poses = batch["pose_prior"].clone()
            poses[..., :3, 3] *= batch["pose_gt"][..., :3, 3].norm(dim=-1, keepdim=True)
            return poses, batch["pose_gt_valid"]
        keys = POSE_PRIOR_KEYS
        return fitted_priors(depth.detach(), *(batch[k] for k in keys), batch["K"])

    def forward(self, batch: dict) -> torch.Tensor:
        images, K = batch["images"], batch["K"]
        target, sources = images[:, 0], images[:, batch["loss_sources"][0]]
        outputs = self.net.depth_outputs(target)
        depth = outputs[("depth", 0)]
        if self.mode == "supervised":
            valid = batch["depth_gt_valid"] & (batch["depth_gt"] < 150.0)
            loss = scale_invariant_log_loss(depth, batch["depth_gt"], valid)
        else:
            poses, ok = self.source_poses(batch, depth)
            pair = ok.to(target.dtype)[:, :, None, None, None]
            target_ok = source_ok = None
            if self.specular > 0:  # highlights left out as the student and teacher leave them out
                usable = ~specular_mask(images.flatten(0, 1), self.specular).view(
                    *images.shape[:2], 1, *images.shape[-2:]
                )
                target_ok, source_ok = usable[:, 0].to(target.dtype), usable[:, batch["loss_sources"][0]]
            loss = target.new_zeros(())
            for s in self.net.scales:
                warped, valid = warp_sources(
                    sources, outputs[("depth", s)], poses, K, self.light_falloff, source_ok
                )
                loss = loss + min_reprojection_loss(target, warped, valid * pair, target_ok, identity=sources)
                loss = loss + self.smoothness * smoothness_loss(outputs[("disp", s)], target) / 2**s
            loss = loss / len(self.net.scales)
            if self.illumination > 0:
                lit = batch["mask"] if target_ok is None else batch["mask"] * target_ok
                loss = loss + self.illumination * illumination_decline_loss(
                    target, depth, K, self.gamma, lit, gamma_min=self.gamma_min, use_normals=self.normals
                )
            if self.band > 0:
                loss = loss + self.band * scale_band_loss(depth, self.band_mm)
        self.log = {"loss": float(loss.detach())}
        return loss


def held_out_abs_rel(net, sequences) -> float:
    """Abs Rel (per-frame median scaling, 150 mm cap) of the single-frame depth on ``sequences``."""
    net.eval()
    gts, preds = [], []
    with torch.no_grad():
        for s in sequences:
            preds += list(net.predict_depth(frames_tensor(s.images))[:, 0].numpy())
            gts += list(s.depths)
    return float(evaluate_depth(gts, preds, max_depth=150.0)["abs_rel"]["mean"])


def run(
    mode: str, cfg: TrainConfig, steps: int, every: int, held_out: list, run_dir: Path
) -> list[tuple[int, float]]:
    """Train the oracle for ``steps`` steps; returns ``[(step, held-out Abs Rel)]`` every ``every`` steps."""
    torch.manual_seed(cfg.seed)
    dataset = TripletDataset(
        load_sequences(["synthetic"], cfg),
        cfg.data.width,
        cfg.data.height,
        static_prob=0.0,
        zero_cv_prob=0.0,
        color_aug=False,
        num_keypoints=0,
        seed=cfg.seed,
        frame_step_max=cfg.teacher.frame_step_max,
        pose_prior=mode.startswith("two_view"),
        ground_truth_poses=mode != "supervised",
    )
    step_module = OracleStep(cfg, mode)
    curve: list[tuple[int, float]] = []

    def evaluate(step: int) -> None:
        if step % every == 0 or step == steps:
            curve.append((step, held_out_abs_rel(step_module.net, held_out)))
            print(f"{mode} step {step}: held-out Abs Rel {curve[-1][1]:.3f}", flush=True)

    Loop(run_dir, cfg, Dist(), torch.device("cpu"), dataset).run(
        f"oracle-{mode}",
        step_module,
        step_module.parameters_trained(),
        steps,
        cfg.teacher.batch_size,
        cfg.teacher.lr,
        lambda: {"model": step_module.net.depth_decoder.state_dict()},
        None,
        stage=mode,
        on_step=evaluate,
    )
    return curve


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("modes", nargs="+", choices=MODES)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--every", type=int, default=50, help="held-out evaluation every N steps")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--held-out-sequences", type=int, default=4)
    p.add_argument("--held-out-frames", type=int, default=20)
    add_output_argument(p, "pose_oracle")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    # No step checkpoints: the oracle only keeps its curve (the loop still writes the last one, in a temp dir).
    cfg = make_config(args.preset, overrides=[f"checkpoint_every={10**9}", "log_every=50", *args.overrides])
    held_out = held_out_sequences(
        (cfg.data.width, cfg.data.height), args.held_out_frames, args.held_out_sequences
    )
    results = {"preset": args.preset, "overrides": args.overrides, "steps": args.steps, "modes": {}}
    for mode in args.modes:
        t0 = time.time()
        with tempfile.TemporaryDirectory(prefix=f"oracle-{mode}-") as tmp:
            curve = run(mode, cfg, args.steps, args.every, held_out, Path(tmp))
        last = [a for _, a in curve[-3:]]
        results["modes"][mode] = {
            "curve": curve,
            "last_three_mean": float(np.mean(last)),
            "best": float(min(a for _, a in curve)),
            "seconds": round(time.time() - t0, 1),
        }
        print(f"{mode}: mean of the last three evaluations {results['modes'][mode]['last_three_mean']:.3f}")
    write_json(args.out, results)
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
