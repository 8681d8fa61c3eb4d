"""``python -m hybrid.train``: two-stage training (teacher, then student), on a laptop CPU or on GPUs.

    python -m hybrid.train --preset {paper,cpu,smoke} --data PATH [PATH ...] --out RUN_DIR
        [--stage {teacher,student,all}] [--config FILE] [--resume] [--set key=value ...]
        [--teacher CKPT] [--device {cuda,cpu,mps}]

``--data`` takes sequence folders, videos, folders of sequence folders, and ``synthetic[:lumen|:surface]``
(sequences rendered on the fly by ``hybrid.synth``; ``data.synth_sequences`` of ``data.synth_frames`` each).
The same command under ``torchrun --nproc_per_node N`` trains with DistributedDataParallel (NCCL on GPUs,
gloo on CPU); process 0 writes checkpoints and logs.

A run directory holds ``config.toml`` (resolved), ``checkpoints/`` (``teacher_last.pt``, ``last.pt`` for the
student, and the newest ``keep_last`` step checkpoints of each), ``log.jsonl`` (one JSON object per logged
step), TensorBoard event files under ``tb/`` and ``summary.json`` at the end.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from hybrid.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_state_strict,
    prune_checkpoints,
    save_checkpoint,
)
from hybrid.config import ConfigError, TrainConfig, config_from_dict, config_to_dict, make_config, to_toml
from hybrid.data.samples import TripletDataset
from hybrid.data.sequence import Sequence, SequenceError, read_sequence
from learning.losses import Ablation, LossWeights
from learning.model import ModelSettings, MultiFrameDepthModel
from learning.teacher import AFTeacher, TeacherLossWeights

logger = logging.getLogger("hybrid.train")

__all__ = ["main", "build_student", "build_teacher", "load_sequences", "DATA_SOURCES", "TrainingError"]


class TrainingError(RuntimeError):
    """A run that cannot go on (NaN loss, missing teacher, ...); the message says why."""


# ----------------------------------------------------------------------------------------------------------
# Data registry: name -> loader of sequences. The datasets issue adds SCARED, Hamlyn, ... here.
# ----------------------------------------------------------------------------------------------------------
def _synthetic(spec: str, cfg: TrainConfig) -> list[Sequence]:
    from hybrid.synth import render_sequence

    _, _, scene = spec.partition(":")
    scenes = [scene] if scene else ["lumen", "surface"]
    if any(s not in ("lumen", "surface") for s in scenes):
        raise SequenceError(
            f"{spec}: unknown synthetic scene (use synthetic, synthetic:lumen, synthetic:surface)"
        )
    out = []
    for i in range(cfg.data.synth_sequences):
        scene_i = scenes[i % len(scenes)]
        r = render_sequence(
            scene=scene_i,
            frames=cfg.data.synth_frames,
            size=(cfg.data.width, cfg.data.height),
            seed=cfg.seed + i,
        )
        out.append(
            Sequence(
                images=r.images,
                K=r.K,
                depths=r.depths,
                world_from_camera=r.world_from_camera,
                mask=getattr(r, "mask", None),
                name=f"synthetic-{scene_i}-{cfg.seed + i}",
            )
        )
    return out


def _folder(spec: str, cfg: TrainConfig) -> list[Sequence]:
    path = Path(spec)
    if not path.exists():
        raise SequenceError(f"{path}: data path does not exist")
    try:
        return [read_sequence(path)]
    except SequenceError as first:
        # A folder of sequence folders?
        subs = sorted(p for p in path.iterdir() if p.is_dir()) if path.is_dir() else []
        seqs = []
        for sub in subs:
            try:
                seqs.append(read_sequence(sub))
            except SequenceError:
                continue
        if not seqs:
            raise first from None
        return seqs


DATA_SOURCES = {"synthetic": _synthetic}


def load_sequences(specs: list[str], cfg: TrainConfig) -> list[Sequence]:
    """Sequences for ``--data`` entries (registry names like ``synthetic:lumen``, or paths)."""
    if not specs:
        raise SequenceError("--data: no data given")
    seqs: list[Sequence] = []
    for spec in specs:
        name = spec.split(":", 1)[0]
        loader = DATA_SOURCES.get(name)
        seqs.extend(loader(spec, cfg) if loader and not Path(spec).exists() else _folder(spec, cfg))
    return seqs


# ----------------------------------------------------------------------------------------------------------
# Models
# ----------------------------------------------------------------------------------------------------------
def ablation_of(cfg: TrainConfig) -> Ablation:
    a = cfg.ablation
    return Ablation(
        cost_volume=a.cost_volume,
        learnable_patchmatch=a.patch == "learnable",
        fixed_patchmatch=a.patch == "fixed",
        cross_teaching=a.cross_teaching,
        self_teaching=a.self_teaching,
        scale_band=cfg.loss.scale_band > 0,
        pose_prior=cfg.loss.pose_prior > 0,
    )


def build_student(cfg: TrainConfig) -> MultiFrameDepthModel:
    m = cfg.model
    return MultiFrameDepthModel(
        ModelSettings(
            num_bins=m.num_bins,
            bin_spacing=m.bin_spacing,
            d_min_init=m.d_min_init,
            d_max_init=m.d_max_init,
            min_depth=m.min_depth,
            max_depth=m.max_depth,
            range_momentum=m.range_momentum,
            pretrained_path=m.pretrained_path,
            patch_stride=m.patch_stride,
            correlation_window=m.correlation_window,
            cost_volume_chunk=m.cost_volume_chunk or None,
            translation_scale=m.translation_scale,
            cost_normalisation=m.cost_normalisation,
            scale_band=tuple(cfg.loss.scale_band_mm),
            prior_pose_in_photometric=cfg.loss.pose_prior_in_photometric,
            prior_length=cfg.loss.pose_prior_length,
            ablation=ablation_of(cfg),
        )
    )


def build_teacher(cfg: TrainConfig) -> AFTeacher:
    m = cfg.model
    return AFTeacher(
        min_depth=m.min_depth,
        max_depth=m.max_depth,
        translation_scale=m.translation_scale,
        pretrained_path=m.pretrained_path or None,
        loss_weights=TeacherLossWeights(
            scale_band=cfg.loss.scale_band,
            scale_band_mm=tuple(cfg.loss.scale_band_mm),
            pose_fit=cfg.teacher.pose_fit,
        ),
        pose_source=cfg.teacher.pose_source,
    )


class _StudentStep(nn.Module):
    """forward(batch) -> total loss, so DistributedDataParallel sees one forward per step."""

    def __init__(self, model: MultiFrameDepthModel, teacher: AFTeacher | None, weights: LossWeights):
        super().__init__()
        self.model = model
        self.teacher = [teacher]  # a list keeps the frozen teacher out of this module's parameters
        self.weights = weights
        self.log: dict = {}

    def forward(self, batch: dict) -> torch.Tensor:
        total, self.log, _ = self.model.training_losses(batch, self.teacher[0], self.weights)
        return total


_PRIOR_KEYS = ("pose_prior", "pose_prior_valid", "pose_prior_points", "pose_prior_weights")


class _TeacherStep(nn.Module):
    def __init__(self, teacher: AFTeacher):
        super().__init__()
        self.teacher = teacher
        self.stage = "flow"
        self.log: dict = {}

    def forward(self, batch: dict) -> torch.Tensor:
        images = batch["images"]
        src = batch["loss_sources"][0]
        offsets = batch["offsets"][0, src]
        prior = None
        if "pose_prior" in batch:  # the batch's two-view poses of the loss sources (TripletDataset order)
            prior = {k: batch[k] for k in _PRIOR_KEYS}
        total, self.log = self.teacher.teacher_losses(
            images[:, 0], images[:, src], offsets, batch["K"], self.stage, batch["mask"], prior
        )
        return total


# ----------------------------------------------------------------------------------------------------------
# Distributed set-up
# ----------------------------------------------------------------------------------------------------------
@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) <= 1:
        return Dist()
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend)
    d = Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))
    return d


def pick_device(name: str | None, local_rank: int) -> torch.device:
    if name:
        if name == "cuda" and not torch.cuda.is_available():
            raise TrainingError("--device cuda: no CUDA device is available")
        if name == "mps" and not torch.backends.mps.is_available():
            raise TrainingError("--device mps: MPS is not available")
        return torch.device(f"cuda:{local_rank}" if name == "cuda" else name)
    if torch.cuda.is_available():
        return torch.device(f"cuda:{local_rank}")
    if torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


# ----------------------------------------------------------------------------------------------------------
# The training loop shared by both stages
# ----------------------------------------------------------------------------------------------------------
def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _weights_digest(module: nn.Module) -> torch.Tensor:
    """Two numbers that any difference between copies of the weights changes (sum and weighted sum)."""
    flat = torch.cat([p.detach().double().flatten() for p in module.parameters()])
    w = torch.arange(1, flat.numel() + 1, dtype=torch.float64, device=flat.device) / flat.numel()
    return torch.stack([flat.sum(), (flat * w).sum()])


class Loop:
    """Steps over a dataset for a number of steps with checkpoints, logs, resume and NaN checks."""

    def __init__(
        self, run_dir: Path, cfg: TrainConfig, d: Dist, device: torch.device, dataset: TripletDataset
    ):
        self.run_dir, self.cfg, self.d, self.device, self.dataset = run_dir, cfg, d, device, dataset
        self.ckpt_dir = run_dir / "checkpoints"
        self.tb = None
        if d.main:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"))
            except ImportError:  # tensorboard is optional; log.jsonl always works
                logger.warning("tensorboard not installed: logging to log.jsonl only")

    def steps_per_epoch(self, batch_size: int) -> int:
        return max(1, len(self.dataset) // (batch_size * self.d.world))

    def batches(self, batch_size: int, start_step: int):
        """Yield (step, epoch, batch) from ``start_step`` on, deterministic in (seed, epoch): a resumed run
        sees exactly the batches the uninterrupted run would have seen."""
        spe = self.steps_per_epoch(batch_size)
        step = start_step
        while True:
            epoch = step // spe
            g = torch.Generator().manual_seed(self.cfg.seed * 100003 + epoch)
            perm = torch.randperm(len(self.dataset), generator=g)
            per_rank = perm[self.d.rank :: self.d.world][: spe * batch_size]
            self.dataset.set_epoch(epoch)
            for b in range(step - epoch * spe, spe):
                idx = per_rank[b * batch_size : (b + 1) * batch_size].tolist()
                samples = [self.dataset[i] for i in idx]
                batch = torch.utils.data.default_collate(samples)
                yield step, epoch, batch
                step += 1

    def log(self, prefix: str, step: int, values: dict, images: dict | None = None) -> None:
        if not self.d.main:
            return
        with open(self.run_dir / "log.jsonl", "a") as f:
            f.write(json.dumps({"stage": prefix, "step": step, **values}) + "\n")
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, int | float):
                    self.tb.add_scalar(f"{prefix}/{k}", v, step)
            for k, im in (images or {}).items():
                self.tb.add_images(f"{prefix}/{k}", im, step)
            self.tb.flush()

    def run(
        self,
        name: str,
        step_module: nn.Module,
        params: list,
        total_steps: int,
        batch_size: int,
        lr: float,
        payload_fn,
        resume_ckpt: dict | None,
        first_step: int = 0,
        stage: str = "",
    ) -> int:
        """Train ``step_module`` from ``first_step`` (or the resumed step) to ``total_steps``.

        ``payload_fn()`` gives the model entries of a checkpoint. ``resume_ckpt`` restores the optimiser and
        scheduler (when it was written in the same ``stage``), the torch RNG and the step.
        """
        cfg = self.cfg
        wrapped = step_module
        if self.d.world > 1:
            wrapped = nn.parallel.DistributedDataParallel(
                step_module, device_ids=[self.device.index] if self.device.type == "cuda" else None
            )
        optim = torch.optim.Adam(params, lr=lr, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay)
        spe = self.steps_per_epoch(batch_size)

        def lr_factor(k: int) -> float:  # k counts this stage's steps; the schedule follows global epochs
            return cfg.optim.lr_gamma ** (((k + first_step) // spe) // max(1, cfg.optim.lr_step_epochs))

        sched = torch.optim.lr_scheduler.LambdaLR(optim, lr_factor)
        start = first_step
        if resume_ckpt is not None:
            torch.set_rng_state(resume_ckpt["rng"]["torch"])
            start = max(first_step, int(resume_ckpt["step"]))
            if resume_ckpt.get("stage", "") == stage:
                optim.load_state_dict(resume_ckpt["optimizer"])
                sched.load_state_dict(resume_ckpt["scheduler"])
        if start >= total_steps:
            return start

        def save(step: int) -> None:
            if not self.d.main:
                return
            payload = {
                "kind": name,
                "stage": stage,
                "step": step,
                "epoch": step // spe,
                "config": config_to_dict(cfg),
                "optimizer": optim.state_dict(),
                "scheduler": sched.state_dict(),
                "rng": {"torch": torch.get_rng_state()},
                **payload_fn(),
            }
            save_checkpoint(self.ckpt_dir / f"{name}-step{step:07d}.pt", payload)
            save_checkpoint(self.ckpt_dir / ("last.pt" if name == "student" else f"{name}_last.pt"), payload)
            prune_checkpoints(self.ckpt_dir, name, cfg.keep_last)

        from tqdm import tqdm

        label = f"{name}:{stage}" if stage else name
        bar = tqdm(
            total=total_steps,
            initial=start,
            desc=label,
            disable=not self.d.main,
            dynamic_ncols=True,
            file=sys.stderr,
            mininterval=1.0,
        )
        t0 = time.perf_counter()
        done = start
        step_module.train()
        for step, epoch, batch in self.batches(batch_size, start):
            if step >= total_steps:
                break
            loss = wrapped(_to(batch, self.device))
            if not torch.isfinite(loss):
                bar.close()
                raise TrainingError(
                    f"{label}: loss is {loss.item()} at step {step} (terms: {step_module.log}); stopping. "
                    f"The last good checkpoint is kept in {self.ckpt_dir}"
                )
            optim.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.optim.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip)
            optim.step()
            sched.step()
            done = step + 1
            if self.d.main:
                rate = (done - start) / max(time.perf_counter() - t0, 1e-9)
                bar.set_postfix(loss=f"{loss.item():.4f}", it_s=f"{rate:.2f}")
                bar.update(1)
            if done % cfg.log_every == 0 or done == total_steps:
                self.log(
                    label,
                    done,
                    {
                        **step_module.log,
                        "loss": float(loss),
                        "lr": optim.param_groups[0]["lr"],
                        "epoch": epoch,
                    },
                )
            if done % cfg.checkpoint_every == 0 or done == total_steps:
                save(done)
        bar.close()
        return done


# ----------------------------------------------------------------------------------------------------------
# Stages
# ----------------------------------------------------------------------------------------------------------
def _total_steps(epochs: int, max_steps: int, spe: int) -> int:
    steps = epochs * spe
    return min(steps, max_steps) if max_steps > 0 else steps


def train_teacher(loop: Loop, cfg: TrainConfig, resume: bool) -> AFTeacher:
    """AF-SfMLearner's stage-wise schedule: the flow network first, then depth, pose and appearance flow."""
    teacher = build_teacher(cfg).to(loop.device)
    tc = cfg.teacher
    spe = loop.steps_per_epoch(tc.batch_size)
    flow_steps = _total_steps(tc.flow_epochs, tc.flow_max_steps, spe)
    total = flow_steps + _total_steps(tc.depth_epochs, tc.depth_max_steps, spe)
    ckpt = None
    last = loop.ckpt_dir / "teacher_last.pt"
    if resume and last.exists():
        ckpt = load_checkpoint(last, kind="teacher")
        load_state_strict(teacher, ckpt["model"], last)
    step_module = _TeacherStep(teacher)
    loop.dataset.frame_step_max = tc.frame_step_max
    loop.dataset.pose_prior = tc.pose_source != "posenet"
    for stage, first, stop in (("flow", 0, flow_steps), ("depth", flow_steps, total)):
        if ckpt is not None and int(ckpt["step"]) >= stop:
            continue
        # Each stage gets its own optimiser (and DDP wrapper) over just the networks it trains.
        teacher.set_stage(stage)
        step_module.stage = stage
        loop.run(
            "teacher",
            step_module,
            teacher.stage_parameters(stage),
            stop,
            tc.batch_size,
            tc.lr,
            lambda: {"model": teacher.state_dict()},
            ckpt,
            first_step=first,
            stage=stage,
        )
    return teacher.freeze()


def load_teacher(path: Path, cfg: TrainConfig, device: torch.device) -> AFTeacher:
    ckpt = load_checkpoint(path, kind="teacher")
    teacher = build_teacher(cfg)
    load_state_strict(teacher, ckpt["model"], path)
    return teacher.to(device).freeze()


def train_student(
    loop: Loop, cfg: TrainConfig, resume: bool, teacher: AFTeacher | None
) -> MultiFrameDepthModel:
    model = build_student(cfg).to(loop.device)
    if cfg.ablation.cross_teaching and teacher is None:
        raise TrainingError(
            "cross-teaching needs a teacher: run --stage teacher (or all) first, pass --teacher CKPT, "
            "or switch it off with --set ablation.cross_teaching=false"
        )
    if cfg.model.pose_init == "teacher":
        if teacher is None:
            raise TrainingError(
                "model.pose_init=teacher needs a teacher: run --stage teacher (or all) first, pass "
                "--teacher CKPT, or use --set model.pose_init=random"
            )
        model.pose_net.load_state_dict(teacher.pose_net.state_dict())
        logger.info("student PoseNet initialised from the teacher's")
    ckpt = None
    last = loop.ckpt_dir / "last.pt"
    if resume and last.exists():
        ckpt = load_checkpoint(last, kind="student")
        load_state_strict(model, ckpt["model"], last)
    lw = cfg.loss
    weights = LossWeights(
        patch=lw.patch,
        cross_teaching=lw.cross_teaching,
        self_teaching=lw.self_teaching,
        smoothness=lw.smoothness,
        scale_band=lw.scale_band,
        pose_prior=lw.pose_prior,
    )
    step_module = _StudentStep(model, teacher if cfg.ablation.cross_teaching else None, weights)
    loop.dataset.frame_step_max = cfg.data.frame_step_max
    loop.dataset.pose_prior = cfg.loss.pose_prior > 0
    spe = loop.steps_per_epoch(cfg.optim.batch_size)
    total = _total_steps(cfg.optim.epochs, cfg.optim.max_steps, spe)

    def payload() -> dict:
        r = model.depth_net.cost_volume.depth_range
        return {"model": model.state_dict(), "depth_range": [float(r.d_min), float(r.d_max)]}

    loop.run(
        "student",
        step_module,
        list(model.parameters()),
        total,
        cfg.optim.batch_size,
        cfg.optim.lr,
        payload,
        ckpt,
        stage="student",
    )
    return model


# ----------------------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------------------
def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hybrid.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=["paper", "cpu", "smoke"], default="paper")
    p.add_argument("--data", nargs="+", required=True, help="sequence folders, videos, or synthetic[:scene]")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--stage", choices=["teacher", "student", "all"], default="all")
    p.add_argument("--config", help="TOML file overlaid on the preset")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set loss.smoothness=0.001 (repeatable)",
    )
    p.add_argument("--teacher", help="teacher checkpoint for --stage student (default: RUN_DIR's own)")
    p.add_argument("--device", choices=["cuda", "cpu", "mps"], help="default: cuda, then mps, then cpu")
    return p.parse_args(argv)


def _resolve_config(args: argparse.Namespace, run_dir: Path) -> TrainConfig:
    saved = run_dir / "config.toml"
    if args.resume and saved.exists():
        import tomllib

        cfg = config_from_dict(tomllib.loads(saved.read_text()), str(saved))
        from hybrid.config import apply_overrides

        return apply_overrides(cfg, args.overrides)
    return make_config(args.preset, args.config, args.overrides)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    run_dir = Path(args.out)
    try:
        cfg = _resolve_config(args, run_dir)
        device = pick_device(args.device, int(os.environ.get("LOCAL_RANK", 0)))
        d = init_distributed(device)
        torch.manual_seed(cfg.seed + d.rank)
        np.random.seed(cfg.seed + d.rank)
        sequences = load_sequences(args.data, cfg)
        dataset = TripletDataset(
            sequences,
            cfg.data.width,
            cfg.data.height,
            num_lookup=cfg.data.num_lookup,
            static_prob=cfg.data.static_prob,
            zero_cv_prob=cfg.data.zero_cv_prob,
            color_aug=cfg.data.color_aug,
            num_keypoints=cfg.model.num_keypoints if cfg.ablation.patch != "pixel" else 0,
            seed=cfg.seed,
            frame_step_max=cfg.data.frame_step_max,
            pose_prior=cfg.loss.pose_prior > 0,
        )
        if d.main:
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "config.toml").write_text(to_toml(cfg))
            logger.info(
                "%d sequences, %d samples, device %s, %d process(es)",
                len(sequences),
                len(dataset),
                device,
                d.world,
            )
        loop = Loop(run_dir, cfg, d, device, dataset)
        teacher = None
        if args.stage in ("teacher", "all"):
            teacher = train_teacher(loop, cfg, args.resume)
        if args.stage in ("student", "all"):
            if teacher is None and (cfg.ablation.cross_teaching or cfg.model.pose_init == "teacher"):
                path = Path(args.teacher) if args.teacher else run_dir / "checkpoints" / "teacher_last.pt"
                teacher = load_teacher(path, cfg, device)
            model = train_student(loop, cfg, args.resume, teacher)
            final = model
        else:
            final = teacher
        summary = {"stage": args.stage, "world_size": d.world, "config": config_to_dict(cfg)}
        if d.world > 1:
            digest = _weights_digest(final)
            gathered = [torch.zeros_like(digest) for _ in range(d.world)]
            dist.all_gather(gathered, digest)
            summary["weights_consistent"] = all(torch.equal(g, gathered[0]) for g in gathered)
            if not summary["weights_consistent"]:
                raise TrainingError("processes ended with different weights (DistributedDataParallel failed)")
        if d.main:
            (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
            logger.info("done: %s", run_dir / "checkpoints")
        if d.world > 1:
            dist.destroy_process_group()
        return 0
    except (ConfigError, SequenceError, CheckpointError, TrainingError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
