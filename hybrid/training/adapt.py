"""Per-video adaptation: the student fine-tuned, self-supervised, on the one sequence it will reconstruct.

The paper's losses (and the run's own additions, as its config has them) on the sequence's own frame triplets,
at the checkpoint's resolution, with the field-of-view crop and mask as at inference; no ground truth is read.
Cross-teaching needs the run's teacher: it is found beside the checkpoint (``teacher.pt``, or the run's
``teacher_path.txt``) or given; without one that term is off and the summary says so. What it writes, into
``out_dir``: ``student.pt`` (the adapted weights with their config, what ``--checkpoint`` takes),
``log.jsonl`` and ``config.toml``; no optimiser state.

With ``sfm`` (the default) COLMAP first reconstructs the sequence itself (``hybrid.data.sfm_anchor``): its
relative poses replace the two-view pose prior (the photometric term warps with them, their length fitted to
the current depth, and the PoseNet is pulled toward them) and its sparse depths pull the depth maps by a
scale-free term (``learning.losses.sparse_depth_loss``). These come from the video alone. When COLMAP
reconstructs nothing the adaptation goes on without them and says so.

How well it did is told without ground truth too: the dense photometric error (SSIM + L1, Monodepth2's
per-pixel minimum over t-1 and t+1, inside the field of view) of the model's own depth and poses on every
triplet, before and after.
"""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from geometry.files import write_text_atomic
from geometry.sfm import SfmError
from geometry.warp import warp_sources
from hybrid.config import TrainConfig, apply_overrides, to_toml
from hybrid.data.samples import TripletDataset
from hybrid.data.sequence import Sequence
from hybrid.data.sfm_anchor import sfm_anchor
from hybrid.errors import TrainingError
from hybrid.models import load_teacher, loss_weights
from hybrid.outputs import remove_tree, scratch_dir
from hybrid.training.loop import Dist, Loop, total_steps
from hybrid.training.run import TEACHER_FILE, build_dataset
from hybrid.training.stages import StudentStep
from learning.losses import TERM_NAMES, min_reprojection_loss
from learning.model import MultiFrameDepthModel

__all__ = [
    "ANCHORS",
    "FrozenAnchor",
    "AdaptOptions",
    "AdaptResult",
    "adapt_student",
    "check_adaptable",
    "find_teacher",
    "photometric_error",
    "sfm_notes",
    "probe_dataset",
    "MIN_FRAMES",
]

logger = logging.getLogger(__name__)

ADAPT_OVERRIDES = ("loss.pose_prior=0", "loss.pose_prior_in_photometric=false")
MIN_FRAMES = 5  # fewer frames give too few triplets to fit a network to without overfitting them at once
# below this fraction of registered frames the report warns that the SfM targets are partial
FEW_REGISTERED = 0.5


@dataclass
class AdaptOptions:
    """steps: optimiser steps (each a batch of the sequence's triplets); lr: None = half the run's own;
    batch_size: None = the run's own; teacher: a teacher checkpoint for cross-teaching (None: the run's,
    found beside the checkpoint); seed: the sample order and augmentations."""

    steps: int = 200
    lr: float | None = None
    batch_size: int | None = None
    teacher: Path | None = None
    seed: int = 0
    # ``section.key=value`` on top of the run's config for the adaptation; by default the paper's loss set: the
    # classical two-view pose prior is off, since on a slow real camera it pulled depth and poses astray
    # (README, "Real endoscopy").
    overrides: tuple[str, ...] = ADAPT_OVERRIDES
    # Whom cross-teaching pulls toward: "teacher" (the paper: the run's single-frame teacher), "self" (the
    # student as it was before adapting, single-frame, frozen: an anchor against drift, as in test-time
    # adaptation; it needs no teacher checkpoint), or "auto": the teacher when one is given or found beside
    # the checkpoint, else self (the shipped default weights come without a teacher; their model card
    # compares the anchors).
    anchor: str = "auto"
    # The sequence's own COLMAP reconstruction as pose prior and sparse depth targets (None of it on failure).
    sfm: bool = True
    sfm_pose_weight: float = 1.0  # loss.pose_prior with the SfM poses (also warps the photometric term)
    sfm_depth_weight: float = 1.0  # loss.sparse_depth


ANCHORS = ("auto", "teacher", "self")


class FrozenAnchor(nn.Module):
    """A frozen copy of a student as a single-frame depth predictor (the teacher interface cross-teaching
    uses): ``predict_depth(image B,3,H,W) -> B,1,H,W``, with the sequence's network-size ``K`` 3x3."""

    def __init__(self, model: MultiFrameDepthModel, K: np.ndarray):
        super().__init__()
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.register_buffer("K", torch.as_tensor(np.asarray(K), dtype=torch.float32)[None])

    def train(self, mode: bool = True) -> FrozenAnchor:
        return super().train(False)  # always in eval mode

    @torch.no_grad()
    def predict_depth(self, image: torch.Tensor) -> torch.Tensor:
        K = self.K.to(image.device).expand(image.shape[0], 3, 3)
        return self.model(image, None, None, K)["depth"]


@dataclass
class AdaptResult:
    model: MultiFrameDepthModel
    checkpoint: Path
    summary: dict


def check_adaptable(steps: int, num_frames: int, where: object) -> None:
    """TrainingError unless ``steps`` >= 1 and the sequence at ``where`` has ``MIN_FRAMES`` frames or more
    (``hybrid.reconstruct`` asks this before any work, the library call again)."""
    if steps < 1:
        raise TrainingError(f"--adapt takes a number of steps >= 1, got {steps}")
    if num_frames < MIN_FRAMES:
        raise TrainingError(
            f"{where}: {num_frames} frames; --adapt needs at least {MIN_FRAMES} (triplets t-1, t, t+1 to fit "
            "to); leave out --adapt"
        )


def find_teacher(checkpoint: Path) -> Path | None:
    """The teacher of the run a student checkpoint comes from: ``teacher.pt`` beside it, or the run's
    recorded ``--teacher`` (``RUN/teacher_path.txt``); None when there is neither."""
    checkpoint = Path(checkpoint)
    beside = checkpoint.with_name("teacher.pt")
    if beside.is_file():
        return beside
    recorded = checkpoint.parent.parent / TEACHER_FILE
    if recorded.is_file():
        path = Path(recorded.read_text().strip())
        if path.is_file():
            return path
    return None


def probe_dataset(seq: Sequence, cfg: TrainConfig) -> TripletDataset:
    """Every triplet of ``seq`` at step 1, t-1 as the lookup, no augmentation: what :func:`photometric_error`
    scores."""
    return TripletDataset(
        [seq],
        cfg.data.width,
        cfg.data.height,
        num_lookup=1,
        static_prob=0.0,
        zero_cv_prob=0.0,
        color_aug=False,
        num_keypoints=0,
        frame_step_max=1,
    )


@torch.no_grad()
def photometric_error(model: MultiFrameDepthModel, dataset: TripletDataset, device: torch.device) -> float:
    """Mean per-pixel photometric error (SSIM + L1, minimum over t-1 and t+1, inside the field of view) of the
    model's own depth (t-1 in the cost volume) and PoseNet poses over every triplet of ``dataset`` (built
    without augmentation), with the model's own light settings: highlights left out where its
    ``specular_threshold`` is set, the near-light gain where its ``light_falloff`` is."""
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    try:
        for start in range(0, len(dataset), 8):
            samples = [dataset[i] for i in range(start, min(len(dataset), start + 8))]
            batch = {k: v.to(device) for k, v in torch.utils.data.default_collate(samples).items()}
            images = batch["images"]
            poses = model.predict_poses(images, batch["offsets"])
            sources, src_from_tgt, src_valid, zero_cv = model.cost_volume_inputs(batch, images, poses)
            depth = model(images[:, 0], sources, src_from_tgt, batch["K"], src_valid, zero_cv)["depth"]
            loss_poses = model.loss_source_poses(batch, poses)
            picked = batch["loss_sources"][0]
            region, source_masks = batch["mask"], None
            usable = model.off_highlights(images)  # as the model's own photometric term
            if usable is not None:
                region, source_masks = region * usable[:, 0].to(region.dtype), usable[:, picked]
            warped, valid = warp_sources(
                images[:, picked], depth, loss_poses, batch["K"], model.settings.light_falloff, source_masks
            )
            err = min_reprojection_loss(images[:, 0], warped, valid, region)
            total += float(err) * len(samples)
            count += len(samples)
    finally:
        model.train(was_training)
    return total / max(count, 1)


def sfm_notes(stats: dict) -> list[str]:
    """What the report says of the COLMAP targets (``SfmAnchor.stats``): first what COLMAP found, then a
    warning when it registered fewer than ``FEW_REGISTERED`` of the frames."""
    registered, frames = stats["registered"], stats["frames"]
    notes = [
        f"COLMAP registered {registered} of {frames} frames ({stats['points']} points): "
        "its poses are the pose prior and its sparse depths a depth target"
    ]
    if registered < FEW_REGISTERED * frames:
        notes.append(
            f"COLMAP registered only {registered} of {frames} frames: the other {frames - registered} adapt "
            "without SfM targets (the paper's losses alone), and a reconstruction this partial is more often "
            "wrong; compare the adapted depth maps with the unadapted ones, or use --no-adapt-sfm"
        )
    return notes


def _with_sfm_anchor(
    cfg: TrainConfig, seq: Sequence, opts: AdaptOptions, work_dir: Path, notes: list[str]
) -> tuple[TrainConfig, TripletDataset, dict | None]:
    """The adaptation's config and samples with the sequence's COLMAP reconstruction attached (pose prior and
    sparse depths), and what COLMAP found; on failure the config and samples without it, and a note."""
    with_sfm = copy.deepcopy(cfg)
    with_sfm.loss.pose_prior = opts.sfm_pose_weight
    with_sfm.loss.pose_prior_in_photometric = opts.sfm_pose_weight > 0
    with_sfm.loss.sparse_depth = opts.sfm_depth_weight
    dataset = build_dataset([seq], with_sfm)  # cheap: frames and priors are read when first drawn
    net = dataset.sequences[0]
    logger.info("reconstructing the sequence with COLMAP for the adaptation's pose and depth targets")
    t0 = time.perf_counter()
    try:
        anchor = sfm_anchor(seq, net.K, (net.width, net.height), scratch_dir(work_dir))
    except SfmError as e:
        notes.append(f"COLMAP could not reconstruct the sequence ({e}); adapted without its poses and depths")
        logger.warning(notes[-1])
        return cfg, build_dataset([seq], cfg), None
    finally:
        remove_tree(work_dir)
    stats = {**anchor.stats, "seconds": time.perf_counter() - t0}
    found, *warnings = sfm_notes(stats)
    for warning in warnings:
        logger.warning(warning)
    notes += [found, *warnings]
    dataset.attach_sparse_anchors([anchor])
    return with_sfm, dataset, stats


def adapt_student(
    model: MultiFrameDepthModel,
    cfg: TrainConfig,
    seq: Sequence,
    out_dir: Path,
    opts: AdaptOptions,
    device: torch.device,
    checkpoint: Path | None = None,
    progress: bool = True,
) -> AdaptResult:
    """Fine-tune a copy of ``model`` (trained with ``cfg``) on ``seq`` (K known) for ``opts.steps`` steps.

    ``checkpoint``: where the weights came from, to find the run's teacher when ``opts.teacher`` is None.
    Raises TrainingError for a step count below 1 or a sequence shorter than ``MIN_FRAMES``.
    """
    check_adaptable(opts.steps, len(seq), seq.source or seq.name)
    t0 = time.perf_counter()
    cfg = apply_overrides(copy.deepcopy(cfg), list(opts.overrides))
    cfg.seed = opts.seed
    cfg.optim.lr = opts.lr if opts.lr is not None else cfg.optim.lr / 2
    cfg.optim.batch_size = opts.batch_size or cfg.optim.batch_size
    cfg.optim.epochs, cfg.optim.max_steps = opts.steps, opts.steps  # total_steps takes the smaller
    cfg.optim.lr_step_epochs = 10**9  # one constant rate: a few hundred steps need no schedule
    cfg.optim.freeze_pose_range_step = 0
    cfg.keep_last = 0
    cfg.checkpoint_every = opts.steps
    cfg.log_every = max(1, min(cfg.log_every, opts.steps // 10 or 1))

    if opts.anchor not in ANCHORS:
        raise TrainingError(
            f"the adaptation's anchor must be one of {', '.join(ANCHORS)}, got {opts.anchor!r}"
        )
    notes: list[str] = []
    teacher = None
    anchor = opts.anchor
    path = opts.teacher or (find_teacher(checkpoint) if checkpoint is not None else None)
    if anchor == "auto":
        anchor = "teacher" if path is not None else "self"
        if cfg.loss.cross_teaching > 0 and path is None:
            notes.append(
                "no teacher given or found beside the checkpoint: cross-teaching pulls toward the "
                "student as it was before adapting (--adapt-anchor self)"
            )
            logger.info(notes[-1])
    if cfg.loss.cross_teaching > 0 and anchor == "self":
        pass  # built below, once the sequence's network-size K is known
    elif cfg.loss.cross_teaching > 0:
        if path is None:
            notes.append(
                "no teacher found beside the checkpoint (teacher.pt or the run's teacher_path.txt): "
                "cross-teaching is off for the adaptation"
            )
            logger.warning(notes[-1])
            cfg.loss.cross_teaching = 0.0
        else:
            teacher = load_teacher(Path(path), cfg, device)
            notes.append(f"cross-teaching from the teacher {path}")

    adapted = copy.deepcopy(model).to(device)
    adapted.train()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sfm = None
    if opts.sfm:
        cfg, dataset, sfm = _with_sfm_anchor(cfg, seq, opts, out_dir / "_sfm", notes)
    else:
        dataset = build_dataset([seq], cfg)
    if cfg.loss.cross_teaching > 0 and anchor == "self":
        teacher = FrozenAnchor(model, dataset.sequences[0].K).to(device)
        notes.append("cross-teaching toward the student as it was before adapting (anchor: self)")
    probe = probe_dataset(seq, cfg)
    before = photometric_error(adapted, probe, device)

    write_text_atomic(out_dir / "config.toml", to_toml(cfg))
    loop = Loop(out_dir, cfg, Dist(), device, dataset, tensorboard=False, save_state=False, progress=progress)
    loop.ckpt_dir = out_dir
    step_module = StudentStep(adapted, teacher, loss_weights(cfg))
    spe = loop.steps_per_epoch(cfg.optim.batch_size)
    steps = total_steps(cfg.optim.epochs, cfg.optim.max_steps, spe)

    def payload() -> dict:
        r = adapted.depth_net.cost_volume.depth_range
        return {"model": adapted.state_dict(), "depth_range": [float(r.d_min), float(r.d_max)]}

    loop.run(
        "student",
        step_module,
        [p for p in adapted.parameters() if p.requires_grad],
        steps,
        cfg.optim.batch_size,
        cfg.optim.lr,
        payload,
        None,
        stage="adapt",
    )
    after = photometric_error(adapted, probe, device)
    adapted.eval()
    summary = {
        "steps": steps,
        "batch_size": cfg.optim.batch_size,
        "lr": cfg.optim.lr,
        "triplets": len(dataset),
        "resolution": [cfg.data.width, cfg.data.height],
        "photometric_before": before,
        "photometric_after": after,
        "photometric_change": (after - before) / before if before > 0 else float("nan"),
        "seconds": time.perf_counter() - t0,
        "cross_teaching": cfg.loss.cross_teaching,
        "anchor": anchor if cfg.loss.cross_teaching > 0 else None,
        "sfm": sfm,
        "loss_weights": {name: getattr(cfg.loss, name) for name in TERM_NAMES},
        "notes": notes,
        "checkpoint": str(out_dir / "student.pt"),
    }
    logger.info(
        "adapted in %.0f s: photometric error %.4f -> %.4f (%+.1f%%)",
        summary["seconds"],
        before,
        after,
        100 * summary["photometric_change"] if np.isfinite(summary["photometric_change"]) else float("nan"),
    )
    return AdaptResult(adapted, out_dir / "student.pt", summary)
