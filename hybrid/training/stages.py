"""The two training stages: the AF-SfMLearner-style teacher (flow, then depth/pose/appearance), and the
multi-frame student with the frozen teacher for cross-teaching. Each wraps its model's loss in a module
whose ``forward(batch)`` is the step's total loss, so DistributedDataParallel sees one forward per step.
"""

from __future__ import annotations

import logging

import torch
from torch import nn

from hybrid.checkpoint import load_checkpoint, load_state_strict
from hybrid.config import TrainConfig
from hybrid.errors import TrainingError
from hybrid.models import build_student, build_teacher, loss_weights
from hybrid.training.loop import Loop, total_steps
from learning.batch import POSE_PRIOR_KEYS
from learning.losses import LossWeights
from learning.model import MultiFrameDepthModel
from learning.teacher import AFTeacher

__all__ = ["StudentStep", "TeacherStep", "train_teacher", "train_student"]

logger = logging.getLogger(__name__)


class StudentStep(nn.Module):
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


class TeacherStep(nn.Module):
    """forward(batch) -> the teacher's loss in its current ``stage`` ("flow" or "depth")."""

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
            prior = {k: batch[k] for k in POSE_PRIOR_KEYS}
        total, self.log = self.teacher.teacher_losses(
            images[:, 0], images[:, src], offsets, batch["K"], self.stage, batch["mask"], prior
        )
        return total


def train_teacher(loop: Loop, cfg: TrainConfig, resume: bool) -> AFTeacher:
    """AF-SfMLearner's stage-wise schedule: the flow network first, then depth, pose and appearance flow."""
    teacher = build_teacher(cfg).to(loop.device)
    tc = cfg.teacher
    spe = loop.steps_per_epoch(tc.batch_size)
    flow_steps = total_steps(tc.flow_epochs, tc.flow_max_steps, spe)
    total = flow_steps + total_steps(tc.depth_epochs, tc.depth_max_steps, spe)
    ckpt = None
    last = loop.ckpt_dir / "teacher_state.pt"
    if resume and last.exists():
        ckpt = load_checkpoint(last, kind="teacher")
        load_state_strict(teacher, ckpt["model"], last)
    step_module = TeacherStep(teacher)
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


def train_student(
    loop: Loop, cfg: TrainConfig, resume: bool, teacher: AFTeacher | None
) -> MultiFrameDepthModel:
    model = build_student(cfg).to(loop.device)
    if cfg.loss.cross_teaching > 0 and teacher is None:
        raise TrainingError(
            "cross-teaching needs a teacher: run --stage teacher (or all) first, pass --teacher CKPT, "
            "or switch it off with --set loss.cross_teaching=0"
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
    last = loop.ckpt_dir / "student_state.pt"
    if resume and last.exists():
        ckpt = load_checkpoint(last, kind="student")
        load_state_strict(model, ckpt["model"], last)
    weights = loss_weights(cfg)
    step_module = StudentStep(model, teacher if weights.cross_teaching > 0 else None, weights)
    loop.dataset.frame_step_max = cfg.data.frame_step_max
    loop.dataset.pose_prior = cfg.loss.pose_prior > 0
    spe = loop.steps_per_epoch(cfg.optim.batch_size)
    total = total_steps(cfg.optim.epochs, cfg.optim.max_steps, spe)

    def payload() -> dict:
        r = model.depth_net.cost_volume.depth_range
        return {"model": model.state_dict(), "depth_range": [float(r.d_min), float(r.d_max)]}

    freeze_at = cfg.optim.freeze_pose_range_step

    def freeze_late(step: int) -> None:
        if freeze_at > 0 and step >= freeze_at and not model.range_frozen:
            model.freeze_pose_and_range()
            logger.info("step %d: PoseNet and plane range frozen", step)

    freeze_late(int(ckpt["step"]) if ckpt is not None else 0)  # a run resumed past the freeze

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
        on_step=freeze_late,
    )
    return model
