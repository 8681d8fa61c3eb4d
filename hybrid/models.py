"""The student and the teacher as a run config describes them: build, load, and pick the device.

``load_model`` is what every command that runs a trained model uses: a checkpoint given by the user (a
student's, or a teacher's as a single-frame model), else the default weights shipped as package data
(``hybrid/weights/default.pt``, when present), else a freshly initialised model with a loud warning
(``source == "untrained"``), seeded so that it can be rebuilt exactly (:func:`model_from_record`).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import torch

from hybrid.checkpoint import (
    HALF_PRECISION,
    file_sha256,
    float32_state,
    load_checkpoint,
    load_state_strict,
    save_checkpoint,
)
from hybrid.config import TEACHER_WEIGHTS, TrainConfig, config_from_dict, config_to_dict, make_config
from hybrid.errors import CheckpointError, ConfigError, DeviceError
from learning.inference import SingleFrameModel
from learning.losses import TERM_NAMES, LossWeights
from learning.model import ModelSettings, MultiFrameDepthModel
from learning.teacher import AFTeacher, TeacherLossWeights

__all__ = [
    "LoadedModel",
    "UNTRAINED_PRESET",
    "UNTRAINED_SEED",
    "UNTRAINED_WARNING",
    "loss_weights",
    "build_student",
    "build_teacher",
    "default_weights_path",
    "default_card_path",
    "pack_student_weights",
    "weights_identity",
    "load_model",
    "load_student",
    "load_teacher",
    "model_from_record",
    "pick_device",
]

logger = logging.getLogger(__name__)

UNTRAINED_PRESET = "cpu"  # architecture and input size of the fallback model when no weights exist
UNTRAINED_SEED = 0  # so that an evaluation can rebuild exactly the same untrained weights
UNTRAINED_WARNING = (
    "NO TRAINED WEIGHTS: the model is freshly initialised (no --checkpoint given and no default weights "
    "installed), so these depth maps, poses and the point cloud are MEANINGLESS. Train one with "
    "`python -m hybrid.train` and pass --checkpoint."
)


def default_weights_path() -> Path:
    """Where the package's default student weights would be (package data ``hybrid/weights/default.pt``)."""
    return Path(str(resources.files("hybrid").joinpath("weights", "default.pt")))


def default_card_path() -> Path:
    """The model card of the default weights (``hybrid/weights/MODEL_CARD.md``)."""
    return default_weights_path().with_name("MODEL_CARD.md")


_SHA_CACHE: dict[tuple[str, int, int], str] = {}


def weights_identity(path: str | os.PathLike, source: str) -> dict:
    """What names a weights file in an output: its sha256, and for the default weights their model card."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _SHA_CACHE:
        _SHA_CACHE[key] = file_sha256(path)
    card = default_card_path() if source == "default" else None
    return {
        "sha256": _SHA_CACHE[key],
        "model_card": str(card) if card is not None and card.is_file() else None,
    }


def pick_device(name: str | None, local_rank: int = 0) -> torch.device:
    """``name`` ("cuda", "mps", "cpu") checked for availability; by default cuda, then mps, then cpu."""
    if name:
        if name == "cuda" and not torch.cuda.is_available():
            raise DeviceError("--device cuda: no CUDA device is available")
        if name == "mps" and not torch.backends.mps.is_available():
            raise DeviceError("--device mps: MPS is not available")
        return torch.device(f"cuda:{local_rank}" if name == "cuda" else name)
    if torch.cuda.is_available():
        return torch.device(f"cuda:{local_rank}")
    if torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


# ----------------------------------------------------------------------------------------------------------
# Building
# ----------------------------------------------------------------------------------------------------------
def loss_weights(cfg: TrainConfig) -> LossWeights:
    """The student's loss weights of ``cfg`` (0 = term off)."""
    return LossWeights(**{name: getattr(cfg.loss, name) for name in TERM_NAMES})


def build_student(cfg: TrainConfig) -> MultiFrameDepthModel:
    """The multi-frame student that ``cfg`` describes, freshly initialised (from the torch RNG)."""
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
            range_margin=m.range_margin,
            range_source=m.range_source,
            pretrained_path=m.pretrained_path,
            patch_stride=m.patch_stride,
            correlation_window=m.correlation_window,
            cost_volume_chunk=m.cost_volume_chunk or None,
            translation_scale=m.translation_scale,
            cost_volume=m.cost_volume,
            matching=m.matching,
            cost_aggregation=m.cost_aggregation,
            cost_normalisation=m.cost_normalisation,
            matching_stride=m.matching_stride,
            patch=m.patch,
            scale_band_mm=tuple(cfg.loss.scale_band_mm),
            prior_pose_in_photometric=cfg.loss.pose_prior_in_photometric,
            consistency_mask=cfg.loss.consistency_mask,
            cost_volume_poses=m.cost_volume_poses,
            light_falloff=cfg.loss.light_falloff,
            specular_threshold=cfg.loss.specular_threshold,
            illumination_gamma=cfg.loss.illumination_gamma,
            illumination_gamma_min=cfg.loss.illumination_gamma_min,
            illumination_normals=cfg.loss.illumination_normals,
        )
    )


def build_teacher(cfg: TrainConfig) -> AFTeacher:
    """The single-frame AF-SfMLearner-style teacher that ``cfg`` describes, freshly initialised."""
    m = cfg.model
    return AFTeacher(
        min_depth=m.min_depth,
        max_depth=m.max_depth,
        translation_scale=m.translation_scale,
        pretrained_path=m.pretrained_path or None,
        loss_weights=TeacherLossWeights(
            **{name: getattr(cfg.teacher, name) for name in TEACHER_WEIGHTS},
            scale_band_mm=tuple(cfg.loss.scale_band_mm),
            light_falloff=cfg.loss.light_falloff,
            specular_threshold=cfg.loss.specular_threshold,
            illumination_gamma=cfg.loss.illumination_gamma,
            illumination_gamma_min=cfg.loss.illumination_gamma_min,
            illumination_normals=cfg.loss.illumination_normals,
        ),
        pose_source=cfg.teacher.pose_source,
    )


# ----------------------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------------------
def load_teacher(path: str | os.PathLike, cfg: TrainConfig, device: torch.device | str = "cpu") -> AFTeacher:
    """A frozen teacher from a ``teacher`` checkpoint; CheckpointError when it does not fit ``cfg``."""
    path = Path(path)
    ckpt = load_checkpoint(path, kind="teacher")
    teacher = build_teacher(cfg)
    load_state_strict(teacher, float32_state(ckpt), path)
    return teacher.to(device).freeze()


@dataclass
class LoadedModel:
    """A model in eval mode and where it came from (``source``: checkpoint, default or untrained).

    ``kind`` "student": the multi-frame ``MultiFrameDepthModel``; "teacher": the single-frame teacher behind
    the same interface (``learning.inference.SingleFrameModel``), which runs with V = 1 only.
    """

    model: MultiFrameDepthModel | SingleFrameModel
    cfg: TrainConfig
    source: str
    checkpoint: Path | None
    step: int | None = None
    kind: str = "student"
    weights_dtype: str = "float32"  # as stored in the file (the model itself always runs in float32)
    sha256: str | None = None  # of the weights file, when known before it lies at ``checkpoint``

    @property
    def untrained(self) -> bool:
        return self.source == "untrained"

    @property
    def single_frame(self) -> bool:
        return self.kind == "teacher"

    def record(self) -> dict:
        """What :func:`model_from_record` needs to rebuild this model (written into outputs)."""
        rec = {
            "kind": self.kind,
            "source": self.source,
            "checkpoint": str(self.checkpoint) if self.checkpoint else None,
            "step": self.step,
            "preset": self.cfg.preset,
            "config": config_to_dict(self.cfg),
            "seed": UNTRAINED_SEED if self.untrained else None,
            "weights_dtype": None if self.untrained else self.weights_dtype,
        }
        if self.sha256 is not None:
            rec.update(sha256=self.sha256, model_card=None)
        elif self.checkpoint is not None:
            rec.update(weights_identity(self.checkpoint, self.source))
        if not self.single_frame:
            r = self.model.depth_net.cost_volume.depth_range
            rec["depth_range"] = [float(r.d_min), float(r.d_max)]
        return rec


def _untrained(cfg: TrainConfig, seed: int, device: torch.device) -> LoadedModel:
    with torch.random.fork_rng(
        devices=[]
    ):  # seeded (evaluations rebuild it) without touching the caller's RNG
        torch.manual_seed(seed)
        model = build_student(cfg)
    return LoadedModel(model.to(device).eval(), cfg, "untrained", None)


def _checkpoint_config(ckpt: dict, path: Path) -> TrainConfig:
    if "config" not in ckpt:
        raise CheckpointError(f"{path}: checkpoint without a config entry (written by hybrid.train?)")
    try:
        return config_from_dict(ckpt["config"], str(path))
    except ConfigError as e:
        raise CheckpointError(f"{path}: its config does not fit this version: {e}") from None


def load_model(
    checkpoint: str | os.PathLike | None,
    device: torch.device | str = "cpu",
    default_weights: str | os.PathLike | None = None,
    kinds: tuple[str, ...] = ("student", "teacher"),
) -> LoadedModel:
    """The model to run: ``checkpoint`` (a student's, or a teacher's as a single-frame model); else the
    default weights (:func:`default_weights_path`, or ``default_weights``) when they exist; else a freshly
    initialised student (preset ``cpu``, seed 0) with a loud warning.

    Raises ``CheckpointError`` for a missing or unreadable file, a checkpoint of a kind not in ``kinds``,
    or weights of another architecture.
    """
    device = torch.device(device)
    default = Path(default_weights) if default_weights is not None else default_weights_path()
    path, source = (Path(checkpoint), "checkpoint") if checkpoint else (default, "default")
    if checkpoint is None and not default.is_file():
        logger.warning("!" * 100)
        logger.warning(UNTRAINED_WARNING)
        logger.warning("!" * 100)
        return _untrained(make_config(UNTRAINED_PRESET), UNTRAINED_SEED, device)
    ckpt = load_checkpoint(path, map_location="cpu")
    kind = ckpt.get("kind")
    if kind not in kinds:
        raise CheckpointError(
            f"{path}: a {kind!r} checkpoint, expected {' or '.join(repr(k) for k in kinds)}"
            + (" (RUN/checkpoints/student.pt)" if kinds == ("student",) else "")
        )
    cfg = _checkpoint_config(ckpt, path)
    try:
        model = build_student(cfg) if kind == "student" else build_teacher(cfg)
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: cannot build the model its config describes: {e}") from None
    load_state_strict(model, float32_state(ckpt), path)
    if kind == "teacher":
        model = SingleFrameModel(model.freeze())
    step = ckpt.get("step")
    logger.info("loaded %s (%s, step %s, preset %s)", path, kind, step, cfg.preset)
    return LoadedModel(
        model.to(device).eval(),
        cfg,
        source,
        path.resolve(),
        None if step is None else int(step),
        kind,
        str(ckpt.get("weights_dtype", "float32")),
    )


def load_student(
    checkpoint: str | os.PathLike | None,
    device: torch.device | str = "cpu",
    default_weights: str | os.PathLike | None = None,
) -> LoadedModel:
    """:func:`load_model` for a multi-frame student only (a teacher checkpoint is a CheckpointError)."""
    return load_model(checkpoint, device, default_weights, kinds=("student",))


def model_from_record(record: dict, device: torch.device | str = "cpu") -> LoadedModel:
    """Rebuild the model that :meth:`LoadedModel.record` described (the untrained one from its seed)."""
    if record["source"] == "untrained":
        cfg = config_from_dict(record["config"], "model record")
        return _untrained(cfg, record.get("seed", UNTRAINED_SEED), torch.device(device))
    return load_model(record["checkpoint"], device)


def pack_student_weights(
    checkpoint: str | os.PathLike, dest: str | os.PathLike, provenance: dict | None = None
) -> dict:
    """Write ``checkpoint`` (a student's) as a weights-only file for shipping: its learned parameters in
    float16 (half the size), its buffers (batch-norm statistics, the learned depth range) in float32, its
    config, step and depth range, and ``provenance`` (command, commit, ...); atomically. Returns
    ``{"sha256", "bytes", "parameters"}``. :func:`load_model` reads it back to float32."""
    src = Path(checkpoint)
    ckpt = load_checkpoint(src, kind="student")
    cfg = _checkpoint_config(ckpt, src)
    parameter_names = {name for name, _ in build_student(cfg).named_parameters()}
    state = {
        k: v.to(torch.float16) if k in parameter_names and v.is_floating_point() else v.clone()
        for k, v in float32_state(ckpt).items()
    }
    payload = {
        "kind": "student",
        "stage": ckpt.get("stage"),
        "step": ckpt.get("step"),
        "epoch": ckpt.get("epoch"),
        "config": ckpt["config"],
        "depth_range": ckpt.get("depth_range"),
        "model": state,
        "weights_dtype": HALF_PRECISION,
        "provenance": dict(provenance or {}),
    }
    out = save_checkpoint(dest, payload)
    return {
        "sha256": file_sha256(out),
        "bytes": out.stat().st_size,
        "parameters": int(sum(state[k].numel() for k in parameter_names)),
    }
