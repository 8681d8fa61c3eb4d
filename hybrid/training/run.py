"""A whole training run: config, data, device and processes, the stages, and the run directory.

A run directory holds ``config.toml`` (resolved), ``checkpoints/`` (``student.pt`` / ``teacher.pt``: the
weights to use; ``*_state.pt``: the latest full state for ``--resume``; the newest ``keep_last`` step
snapshots, see ``hybrid.training.loop``), ``log.jsonl`` (one JSON object per logged step), TensorBoard event
files under ``tb/``, ``summary.json`` at the end, the marker of a folder this tool wrote
(``hybrid.outputs``) and, for a run given ``--teacher``, ``teacher_path.txt`` (what ``--resume`` reloads).
"""

from __future__ import annotations

import json
import logging
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from geometry.files import write_text_atomic
from hybrid.checkpoint import load_checkpoint
from hybrid.config import (
    PRESETS,
    TrainConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    make_config,
    to_toml,
)
from hybrid.data.datasets import get_dataset, read_split
from hybrid.data.samples import TripletDataset
from hybrid.data.sources import load_sequences
from hybrid.errors import HybridError, TrainingError
from hybrid.io import write_json
from hybrid.models import load_teacher, pick_device
from hybrid.outputs import (
    MARKER,
    check_apart_from_inputs,
    check_output,
    check_writable,
    remove_created_output,
    remove_tree,
    write_marker,
)
from hybrid.training.loop import Dist, Loop, init_distributed, weights_digest
from hybrid.training.stages import train_student, train_teacher

__all__ = [
    "TrainOptions",
    "STAGES",
    "resolve_config",
    "prepare_run_dir",
    "truncate_log",
    "build_dataset",
    "run_training",
]

logger = logging.getLogger(__name__)

WRITTEN_BY = "hybrid.train"

STAGES = ("teacher", "student", "all")
TEACHER_FILE = "teacher_path.txt"  # the --teacher checkpoint a run was started with


@dataclass
class TrainOptions:
    """What ``python -m hybrid.train`` takes (see its ``--help``)."""

    data: list[str]
    out: Path
    preset: str | None = None  # required for a new run; a resumed run keeps its own
    stage: str = "all"
    config_file: str | None = None
    overrides: list[str] = field(default_factory=list)
    resume: bool = False
    overwrite: bool = False
    teacher: Path | None = None
    device: str | None = None
    dataset: tuple[str, str] | None = None  # (name, root) of a public dataset (hybrid.data.datasets)
    split: Path | None = None  # its split file (default: the dataset's own training split)


def training_data(opts: TrainOptions, cfg: TrainConfig) -> list:
    """The run's sequences: ``--data`` entries, then the public dataset's training split."""
    sequences = load_sequences(opts.data, cfg) if opts.data else []
    if opts.dataset:
        name, root = opts.dataset
        ds = get_dataset(name)
        entries = read_split(opts.split) if opts.split else ds.default_split(Path(root), "train")
        seqs = ds.training_sequences(Path(root), entries)
        logger.info(
            "%s: %d frames of %s in %d runs",
            ds.title,
            len(entries),
            opts.split or "its default split",
            len(seqs),
        )
        sequences += seqs
    elif opts.split:
        raise TrainingError("--split belongs to --dataset NAME ROOT")
    if not sequences:
        raise TrainingError("no training data: give --data PATH ... or --dataset NAME ROOT")
    return sequences


def resolve_config(opts: TrainOptions) -> TrainConfig:
    """The run's config: a resumed run's saved ``config.toml`` (plus overrides), else preset, file, overrides."""
    saved = Path(opts.out) / "config.toml"
    if opts.resume and saved.exists():
        cfg = config_from_dict(tomllib.loads(saved.read_text()), str(saved))
        if opts.preset and opts.preset != cfg.preset:
            raise TrainingError(
                f"{saved}: the run was trained with --preset {cfg.preset}, not {opts.preset}; a resumed run keeps "
                "its config (leave out --preset, or change single keys with --set)"
            )
        return apply_overrides(cfg, list(opts.overrides))
    if not opts.preset:
        raise TrainingError(
            f"--preset is required: one of {', '.join(PRESETS)} (the README says which is which)"
        )
    return make_config(opts.preset, opts.config_file, opts.overrides)


def _saved_steps(run_dir: Path) -> dict[str, int]:
    """The step of each stage's latest full state in a run folder (``{"teacher": 400, "student": 1000}``)."""
    steps = {}
    for name in ("teacher", "student"):
        path = run_dir / "checkpoints" / f"{name}_state.pt"
        if path.is_file():
            steps[name] = int(load_checkpoint(path, kind=name, mmap=True)["step"])
    return steps


def prepare_run_dir(opts: TrainOptions) -> dict[str, int]:
    """Check the run folder against ``--resume`` / ``--overwrite`` (a run is never clobbered, ``--resume``
    never starts afresh) and prepare it; returns the steps a resume continues from (empty for a new run)."""
    run_dir = Path(opts.out)
    inputs = [d for d in opts.data if Path(d).exists()] + ([opts.dataset[1]] if opts.dataset else [])
    inputs += [x for x in (opts.split, opts.config_file) if x]
    if opts.teacher and not opts.resume:  # a new run (or its replacement) may not delete the teacher it reads
        inputs.append(opts.teacher)
    holds_run = (run_dir / "config.toml").is_file()
    if opts.resume:
        check_apart_from_inputs(run_dir, inputs)
        check_writable(run_dir)
        steps = _saved_steps(run_dir) if holds_run else {}
        if not steps:
            raise TrainingError(
                f"{run_dir}: --resume found no run to continue (no config.toml and checkpoints/*_state.pt); "
                "leave out --resume to start a new run"
            )
        logger.info(
            "resuming %s from %s", run_dir, ", ".join(f"the {k} at step {v}" for k, v in steps.items())
        )
        truncate_log(run_dir / "log.jsonl", steps)
        return steps
    if holds_run and not opts.overwrite:
        steps = _saved_steps(run_dir)
        where = ", ".join(f"{k} at step {v}" for k, v in steps.items()) or "no checkpoint yet"
        raise TrainingError(
            f"{run_dir}: already holds a run ({where}); pass --resume to continue it, --overwrite to replace "
            "it, or choose another --out"
        )
    check_output(run_dir, WRITTEN_BY, inputs, opts.overwrite)
    return {}


@dataclass
class RunStart:
    """What :func:`start_run_dir` did, so that a run that fails or is interrupted before its first checkpoint
    leaves the folder as it found it (:meth:`undo`): ``created`` the folder is new; ``replaced`` the hidden
    folder holding the run that ``--overwrite`` replaces, deleted only once the new run has a checkpoint."""

    run_dir: Path
    created: bool
    replaced: Path | None = None
    resumed: bool = False
    was_empty: bool = False  # the folder existed, empty: it is emptied again

    def commit(self) -> None:
        """The new run has written a checkpoint: the replaced run goes for good."""
        if self.replaced is not None:
            logger.warning("--overwrite: the replaced run (%s) is deleted now", self.replaced)
            remove_tree(self.replaced)
            self.replaced = None

    def undo(self) -> str:
        """Remove what this start wrote (a resumed run is left as it is); returns what the user now has."""
        if self.resumed:
            return f"{self.run_dir}: the run is as its last checkpoint left it; continue with --resume"
        if any(self.run_dir.glob("checkpoints/*.pt")) and self.replaced is None:
            return f"the checkpoints written so far are kept in {self.run_dir / 'checkpoints'}; continue with --resume"
        if self.created or self.replaced is not None or self.was_empty:
            remove_created_output(self.run_dir, WRITTEN_BY)
        if self.was_empty:
            self.run_dir.mkdir()
            return f"no checkpoint was written; {self.run_dir} is empty again, as it was"
        if self.replaced is not None:
            os.rename(self.replaced, self.run_dir)
            return f"no checkpoint was written; {self.run_dir} holds the earlier run again, as it was"
        return (
            f"no checkpoint was written, so nothing was kept ({self.run_dir} is removed); start the run again"
        )


def start_run_dir(opts: TrainOptions) -> RunStart:
    """Create the run folder checked by :func:`prepare_run_dir`, marked as written by this tool. With
    ``--overwrite`` the old run is moved aside (hidden, beside it) until the new one writes its first
    checkpoint (:class:`RunStart`); a resumed run's folder is kept as it is."""
    run_dir = Path(opts.out)
    start = RunStart(run_dir, created=not run_dir.exists(), resumed=opts.resume)
    start.was_empty = run_dir.is_dir() and not any(run_dir.iterdir())
    if not opts.resume and run_dir.is_dir() and any(run_dir.iterdir()):
        start.replaced = run_dir.with_name(f".{run_dir.name}.replaced-{os.getpid()}")
        logger.warning(
            "--overwrite: the run in %s is replaced; it is kept aside (%s) until the new run's first checkpoint",
            run_dir,
            start.replaced.name,
        )
        os.rename(run_dir, start.replaced)
    run_dir.mkdir(parents=True, exist_ok=True)
    if not (run_dir / MARKER).exists():
        write_marker(run_dir, WRITTEN_BY)
    if opts.teacher:  # a resumed student-only run finds its teacher again
        write_text_atomic(run_dir / TEACHER_FILE, f"{Path(opts.teacher).resolve()}\n")
    return start


def student_teacher_path(opts: TrainOptions, cfg: TrainConfig) -> Path | None:
    """The teacher checkpoint a student stage without a teacher stage needs (None: it needs none); a
    TrainingError naming what is missing, before anything is written."""
    if opts.stage != "student" or not (cfg.loss.cross_teaching > 0 or cfg.model.pose_init == "teacher"):
        return None
    run_dir = Path(opts.out)
    path = Path(opts.teacher) if opts.teacher else run_dir / "checkpoints" / "teacher.pt"
    recorded = run_dir / TEACHER_FILE
    if not opts.teacher and not path.is_file() and opts.resume and recorded.is_file():
        path = Path(recorded.read_text().strip())
        logger.info("resuming with the teacher the run was started with: %s", path)
    if not path.is_file():
        raise TrainingError(
            f"{path}: teacher checkpoint not found; --stage student needs one: pass --teacher CKPT (on "
            "--resume, the one the run was started with)"
        )
    return path


def truncate_log(path: Path, steps: dict[str, int]) -> None:
    """Drop the lines of ``log.jsonl`` logged after the checkpoints a resume continues from, so no step
    appears twice (a stage without a checkpoint loses all its lines)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        row = json.loads(line)
        name = str(row.get("stage", "")).split(":")[0]
        if int(row.get("step", 0)) <= steps.get(name, 0):
            keep.append(line)
    write_text_atomic(path, "".join(f"{line}\n" for line in keep))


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
        min_parallax=cfg.data.min_parallax,
        pose_prior=cfg.loss.pose_prior > 0,
        specular_threshold=cfg.loss.specular_threshold,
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
    if int(os.environ.get("RANK", 0)) == 0:
        prepare_run_dir(opts)  # first: a wrong --out is told at once, before the data is read
    cfg = resolve_config(opts)
    if cfg.loss.sparse_depth > 0:
        raise TrainingError(
            "loss.sparse_depth pulls depth toward a sequence's own SfM points, which only per-video "
            "adaptation computes (hybrid.reconstruct --adapt); set it to 0 for training"
        )
    device = pick_device(opts.device, int(os.environ.get("LOCAL_RANK", 0)))
    d = init_distributed(device)
    torch.manual_seed(cfg.seed + d.rank)
    np.random.seed(cfg.seed + d.rank)
    sequences = training_data(opts, cfg)
    dataset = build_dataset(sequences, cfg)
    # everything that can fail is checked before the run folder is touched: the teacher too
    teacher_path = student_teacher_path(opts, cfg)
    teacher = load_teacher(teacher_path, cfg, device) if teacher_path is not None else None
    start = RunStart(run_dir, created=False, resumed=True)
    if d.main:
        start = start_run_dir(opts)
    try:
        return _train(opts, cfg, d, device, run_dir, sequences, dataset, teacher, start)
    except BaseException as e:
        if d.main:
            what = start.undo()
            if isinstance(e, KeyboardInterrupt | HybridError):
                e.args = (f"{e.args[0]}; {what}" if e.args else what, *e.args[1:])
            else:
                logger.error("%s", what)
        raise


def _train(opts, cfg, d, device, run_dir, sequences, dataset, teacher, start: RunStart) -> dict:
    if d.main:
        write_text_atomic(run_dir / "config.toml", to_toml(cfg))
        logger.info(
            "%d sequences, %d samples, device %s, %d process(es)",
            len(sequences),
            len(dataset),
            device,
            d.world,
        )
    loop = Loop(run_dir, cfg, d, device, dataset)
    loop.after_save = start.commit
    if opts.stage in ("teacher", "all"):
        teacher = train_teacher(loop, cfg, opts.resume)
    if opts.stage in ("student", "all"):
        final = train_student(loop, cfg, opts.resume, teacher)
    else:
        final = teacher
    summary = {"stage": opts.stage, "world_size": d.world, "config": config_to_dict(cfg)}
    summary["data"] = {  # what was trained on, to rerun it
        "data": list(opts.data),
        "dataset": list(opts.dataset) if opts.dataset else None,
        "split": str(opts.split) if opts.split else None,
        "sequences": len(sequences),
    }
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
