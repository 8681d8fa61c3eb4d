"""A whole training run: config, data, device and processes, the stages, and the run directory.

A run directory holds ``config.toml`` (resolved), ``checkpoints/`` (``teacher_last.pt``, ``last.pt`` for the
student, and the newest ``keep_last`` step checkpoints of each), ``log.jsonl`` (one JSON object per logged
step), TensorBoard event files under ``tb/`` and ``summary.json`` at the end.
"""

from __future__ import annotations

import logging
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from geometry.files import write_text_atomic
from hybrid.config import TrainConfig, apply_overrides, config_from_dict, config_to_dict, make_config, to_toml
from hybrid.data.samples import TripletDataset
from hybrid.data.sources import load_sequences
from hybrid.errors import TrainingError
from hybrid.io import write_json
from hybrid.models import load_teacher, pick_device
from hybrid.training.loop import Dist, Loop, init_distributed, weights_digest
from hybrid.training.stages import train_student, train_teacher

__all__ = ["TrainOptions", "STAGES", "resolve_config", "build_dataset", "run_training"]

logger = logging.getLogger(__name__)

STAGES = ("teacher", "student", "all")


@dataclass
class TrainOptions:
    """What ``python -m hybrid.train`` takes (see its ``--help``)."""

    data: list[str]
    out: Path
    preset: str = "paper"
    stage: str = "all"
    config_file: str | None = None
    overrides: list[str] = field(default_factory=list)
    resume: bool = False
    teacher: Path | None = None
    device: str | None = None


def resolve_config(opts: TrainOptions) -> TrainConfig:
    """The run's config: a resumed run's saved ``config.toml`` (plus overrides), else preset, file, overrides."""
    saved = Path(opts.out) / "config.toml"
    if opts.resume and saved.exists():
        cfg = config_from_dict(tomllib.loads(saved.read_text()), str(saved))
        return apply_overrides(cfg, list(opts.overrides))
    return make_config(opts.preset, opts.config_file, opts.overrides)


def build_dataset(sequences: list, cfg: TrainConfig) -> TripletDataset:
    """The training samples of ``sequences`` at the config's resolution and with its augmentations."""
    return TripletDataset(
        sequences,
        cfg.data.width,
        cfg.data.height,
        num_lookup=cfg.data.num_lookup,
        static_prob=cfg.data.static_prob,
        zero_cv_prob=cfg.data.zero_cv_prob,
        color_aug=cfg.data.color_aug,
        num_keypoints=cfg.model.num_keypoints if cfg.model.patch != "pixel" else 0,
        seed=cfg.seed,
        frame_step_max=cfg.data.frame_step_max,
        pose_prior=cfg.loss.pose_prior > 0,
    )


def _check_weights_agree(final: torch.nn.Module, d: Dist) -> bool:
    digest = weights_digest(final)
    gathered = [torch.zeros_like(digest) for _ in range(d.world)]
    dist.all_gather(gathered, digest)
    return all(torch.equal(g, gathered[0]) for g in gathered)


def run_training(opts: TrainOptions) -> dict:
    """Train the stages ``opts.stage`` asks for into ``opts.out``; returns the summary written at the end."""
    if opts.stage not in STAGES:
        raise TrainingError(f"unknown stage {opts.stage!r} (known: {', '.join(STAGES)})")
    run_dir = Path(opts.out)
    cfg = resolve_config(opts)
    device = pick_device(opts.device, int(os.environ.get("LOCAL_RANK", 0)))
    d = init_distributed(device)
    torch.manual_seed(cfg.seed + d.rank)
    np.random.seed(cfg.seed + d.rank)
    sequences = load_sequences(opts.data, cfg)
    dataset = build_dataset(sequences, cfg)
    if d.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(run_dir / "config.toml", to_toml(cfg))
        logger.info(
            "%d sequences, %d samples, device %s, %d process(es)",
            len(sequences),
            len(dataset),
            device,
            d.world,
        )
    loop = Loop(run_dir, cfg, d, device, dataset)
    teacher = None
    if opts.stage in ("teacher", "all"):
        teacher = train_teacher(loop, cfg, opts.resume)
    if opts.stage in ("student", "all"):
        if teacher is None and (cfg.loss.cross_teaching > 0 or cfg.model.pose_init == "teacher"):
            path = Path(opts.teacher) if opts.teacher else run_dir / "checkpoints" / "teacher_last.pt"
            teacher = load_teacher(path, cfg, device)
        final = train_student(loop, cfg, opts.resume, teacher)
    else:
        final = teacher
    summary = {"stage": opts.stage, "world_size": d.world, "config": config_to_dict(cfg)}
    if d.world > 1:
        summary["weights_consistent"] = _check_weights_agree(final, d)
        if not summary["weights_consistent"]:
            raise TrainingError("processes ended with different weights (DistributedDataParallel failed)")
    if d.main:
        write_json(run_dir / "summary.json", summary)
        logger.info("done: %s", run_dir / "checkpoints")
    if d.world > 1:
        dist.destroy_process_group()
    return summary
