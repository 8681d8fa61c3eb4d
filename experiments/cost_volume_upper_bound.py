"""Can the student's DepthNet use its cost volume at all? Its upper bound: the DepthNet alone, supervised by
ground-truth depth (scale-invariant log loss) for a few hundred steps through the project's training loop,
with the cost volume built from ground-truth poses, against the same network with the cost volume zeroed.
Both are scored on held-out rendered frames (Abs Rel, per-frame median scaling) with the lookup frame
``--lookup-step`` frames back and ground-truth poses (or zeros). If the first does not beat the second, no
self-supervised loss can teach the student to use its cost volume at this size.

    python -m experiments.cost_volume_upper_bound [--steps 300] [--preset cpu] [--lookup-step 3]
        [--set KEY=VALUE ...] [--tail 5] [--out experiments/results/cost_volume_upper_bound.json]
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
from experiments.pose_oracle import scale_invariant_log_loss
from geometry.synthetic import held_out_scene
from hybrid.config import TrainConfig, make_config
from hybrid.data.samples import TripletDataset
from hybrid.data.sources import load_sequences
from hybrid.evaluation.depth import evaluate_depth
from hybrid.io import write_json
from hybrid.models import build_student
from hybrid.training.loop import Dist, Loop

VARIANTS = ("gt_pose_cost_volume", "zero_cost_volume")


class SupervisedStep(nn.Module):
    """``forward(batch)`` -> the scale-invariant log loss of the DepthNet's depth against ``depth_gt``."""

    def __init__(self, cfg: TrainConfig, zero: bool):
        super().__init__()
        self.depth_net = build_student(cfg).depth_net
        self.zero = zero
        self.log: dict = {}

    def forward(self, batch: dict) -> torch.Tensor:
        images = batch["images_aug"]
        B = images.shape[0]
        lookup = batch["lookup"][0]
        sources = images[:, lookup[:1]]  # t - k: the first loss source, whose true pose the batch holds
        pose = batch["pose_gt"][:, :1]
        zero = torch.full((B,), self.zero, dtype=torch.bool)
        out = self.depth_net(images[:, 0], sources, pose, batch["K"], batch["pose_gt_valid"][:, :1], zero)
        if self.training:
            self.depth_net.update_depth_range(out["depth"], batch["mask"])
        valid = batch["depth_gt_valid"] & (batch["depth_gt"] < 150.0)
        loss = scale_invariant_log_loss(out["depth"], batch["depth_gt"], valid)
        self.log = {"loss": float(loss.detach())}
        return loss


def held_out_abs_rel(depth_net, sequences, lookup_step: int, zero: bool) -> float:
    depth_net.eval()
    gts, preds = [], []
    with torch.no_grad():
        for seq in sequences:
            frames, K = frames_tensor(seq.images), torch.from_numpy(seq.K).float()[None]
            for t in range(lookup_step, len(frames)):
                T = np.linalg.inv(seq.world_from_camera[t - lookup_step]) @ seq.world_from_camera[t]
                pose = torch.from_numpy(T).float()[None, None]
                out = depth_net(
                    frames[t : t + 1],
                    frames[t - lookup_step][None, None],
                    pose,
                    K,
                    None,
                    torch.tensor([zero]),
                )
                preds.append(out["depth"][0, 0].numpy())
                gts.append(seq.depths[t])
    depth_net.train()
    return float(evaluate_depth(gts, preds, max_depth=150.0)["abs_rel"]["mean"])


def tail_mean(curve: list, n: int) -> list[float]:
    """The mean (with its cost volume, zeroed) over the last ``n`` entries ``(step, with_cv, without)``."""
    last = curve[-n:]
    return [float(np.mean([c[1] for c in last])), float(np.mean([c[2] for c in last]))]


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--every", type=int, default=100)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--lookup-step", type=int, default=3, help="held-out lookup frame t - step")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--held-out-sequences", type=int, default=4)
    p.add_argument("--held-out-frames", type=int, default=20)
    p.add_argument(
        "--tail", type=int, default=5, help="report the mean of the last N evaluations (they swing)"
    )
    add_output_argument(p, "cost_volume_upper_bound")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = make_config(args.preset, overrides=[f"checkpoint_every={10**9}", "log_every=50", *args.overrides])
    size = (cfg.data.width, cfg.data.height)
    held_out = held_out_sequences(size, args.held_out_frames, args.held_out_sequences)
    sequences = load_sequences(["synthetic"], cfg)
    report = {
        "preset": args.preset,
        "overrides": args.overrides,
        "steps": args.steps,
        "lookup_step": args.lookup_step,
    }
    report["variants"] = {}
    for variant in args.variants:
        torch.manual_seed(cfg.seed)
        t0 = time.time()
        dataset = TripletDataset(
            sequences,
            *size,
            static_prob=0.0,
            zero_cv_prob=0.0,
            color_aug=cfg.data.color_aug,
            num_keypoints=0,
            seed=cfg.seed,
            frame_step_max=cfg.data.frame_step_max,
            ground_truth_poses=True,
        )
        step_module = SupervisedStep(cfg, zero=variant == "zero_cost_volume")
        curve: list[tuple[int, float, float]] = []

        def evaluate(step: int, step_module=step_module, curve=curve, variant=variant) -> None:
            if step % args.every == 0 or step == args.steps:
                net = step_module.depth_net
                with_cv = held_out_abs_rel(net, held_out, args.lookup_step, zero=False)
                without = held_out_abs_rel(net, held_out, args.lookup_step, zero=True)
                curve.append((step, with_cv, without))
                print(
                    f"{variant} step {step}: held-out Abs Rel {with_cv:.3f} (cost volume zeroed: {without:.3f})"
                )

        with tempfile.TemporaryDirectory(prefix="cv-bound-") as tmp:
            Loop(Path(tmp), cfg, Dist(), torch.device("cpu"), dataset).run(
                f"bound-{variant}",
                step_module,
                list(step_module.parameters()),
                args.steps,
                cfg.optim.batch_size,
                cfg.optim.lr,
                lambda: {"model": {}},
                None,
                stage=variant,
                on_step=evaluate,
            )
        report["variants"][variant] = {"curve": curve, "seconds": round(time.time() - t0, 1)}
    for name, v in report["variants"].items():
        v["tail_mean"] = tail_mean(v["curve"], args.tail)
        with_cv, without = v["tail_mean"]
        print(
            f"{name}: held-out Abs Rel {with_cv:.3f} with the ground-truth-pose cost volume, {without:.3f} zeroed "
            f"(mean of the last {min(args.tail, len(v['curve']))} evaluations)"
        )
    scenes = [held_out_scene(i) for i in range(args.held_out_sequences)]
    report["held_out"] = {"scenes": scenes, "frames": args.held_out_frames}
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
