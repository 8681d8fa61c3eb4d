"""One configuration object per run: every loss weight and hyper-parameter visible in one place.

A run's config is a preset (``paper``, ``cpu``, ``smoke``), overlaid by an optional TOML file, overlaid by
``--set section.key=value`` overrides; the resolved config is saved in the run directory as ``config.toml``
(and inside every checkpoint). Unknown keys are errors, never silently ignored.
"""

from __future__ import annotations

import ast
import dataclasses
import logging
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hybrid.errors import ConfigError
from learning import defaults
from learning.depth_net import COST_NORMALISATIONS, MATCHING_FEATURES
from learning.losses import TERM_NAMES, LossWeights
from learning.model import COST_VOLUME_POSES, PATCH_MODES, RANGE_SOURCES
from learning.teacher import POSE_SOURCES, TeacherLossWeights

logger = logging.getLogger(__name__)

__all__ = [
    "ModelConfig",
    "LossConfig",
    "DataConfig",
    "OptimConfig",
    "TeacherConfig",
    "TrainConfig",
    "ConfigError",
    "PRESETS",
    "ABLATIONS",
    "TEACHER_WEIGHTS",
    "make_config",
    "apply_overrides",
    "config_to_dict",
    "config_from_dict",
    "to_toml",
]


@dataclass
class ModelConfig:
    """The student's architecture (``learning.model.ModelSettings``; defaults from ``learning.defaults``)."""

    num_bins: int = defaults.NUM_BINS  # cost-volume depth planes
    bin_spacing: str = defaults.BIN_SPACING  # "linear" or "inverse"
    d_min_init: float = defaults.D_MIN_INIT  # mm: start of the learned cost-volume range
    d_max_init: float = defaults.D_MAX_INIT
    min_depth: float = defaults.MIN_DEPTH  # mm: fixed disparity -> depth conversion range of the decoders
    max_depth: float = defaults.MAX_DEPTH
    range_momentum: float = defaults.RANGE_MOMENTUM  # EMA of the learned range
    range_margin: float = 0.0  # each range update widens the depth extremes by this fraction (ManyDepth 0.1)
    range_source: str = "student"  # whose depth the range follows: "student" (paper) or "teacher" (ManyDepth)
    pretrained_path: str = ""  # local torchvision ResNet-18 .pth ("" = random init; the paper used ImageNet)
    cost_volume: bool = True  # paper Table 3 "CV"
    matching: str = defaults.MATCHING  # the cost volume's features: "learned" (ManyDepth) or "gradients"
    cost_aggregation: int = defaults.COST_AGGREGATION  # odd window averaging the cost volume (1 = none)
    cost_normalisation: str = defaults.COST_NORMALISATION  # "none" (ManyDepth) or "standardise" (per pixel)
    matching_stride: int = defaults.MATCHING_STRIDE  # 4 (ManyDepth) or 2: match at 1/2 (gradients only)
    patch: str = "learnable"  # photometric term: "learnable" (LPM), "fixed" (PM, 3x3 stride 2), "pixel"
    num_keypoints: int = 1024  # DSO keypoints per image for the patch loss
    patch_stride: int = defaults.PATCH_STRIDE  # fixed 3x3 pattern stride
    correlation_window: int = defaults.CORRELATION_WINDOW  # self-correlation window of the offset generator
    cost_volume_chunk: int = 0  # depth planes per cost-volume step; 0 = sized automatically to stay in cache
    translation_scale: float = defaults.TRANSLATION_SCALE  # PoseNet: mm per unit of its raw translation
    # "random" (or ImageNet via pretrained_path) or "teacher": the student's PoseNet starts from the trained
    # teacher's (same architecture).
    pose_init: str = "random"
    # The cost volume's lookup poses: "posenet" (paper) or "two_view" (the classical rotation and direction where
    # trusted, with the PoseNet's length, as the photometric term warps; needs loss.pose_prior > 0)
    cost_volume_poses: str = "posenet"


@dataclass
class LossConfig:
    """The student's loss weights (``learning.losses.LossWeights``); 0 switches a term off."""

    patch: float = LossWeights.patch  # lambda_1: (learnable) patch photometric loss
    cross_teaching: float = LossWeights.cross_teaching  # lambda_2
    self_teaching: float = LossWeights.self_teaching  # lambda_3
    smoothness: float = LossWeights.smoothness  # lambda_4: edge-aware smoothness
    # Not in the paper: the batch's typical depth is pulled back when it leaves this band, so the free
    # monocular scale cannot drift onto the decoder's sigmoid ends (learning.losses.scale_band_loss).
    scale_band: float = LossWeights.scale_band
    scale_band_mm: tuple[float, float] = (20.0, 80.0)  # the band, for the student and the teacher
    # Not in the paper: pull of the PoseNet toward classical two-view poses (geometry.two_view).
    pose_prior: float = LossWeights.pose_prior
    # Not in the paper: the photometric term warps with the two-view pose, its length fitted to the depth
    # (needs pose_prior > 0, which computes the prior).
    pose_prior_in_photometric: bool = False
    # Not in the paper: the scale-free pull toward the sequence's own COLMAP depths at its sparse points
    # (learning.losses.sparse_depth_loss); per-video adaptation with its SfM anchor only (hybrid.training.adapt).
    sparse_depth: float = LossWeights.sparse_depth
    # ManyDepth's consistency mask: cross-teaching only where the cost volume is not trusted, the photometric
    # term only where it is (learning.losses.cost_volume_trust); False = the paper's dense cross-teaching
    consistency_mask: bool = False
    # Not in the paper: the photometric terms (the student's and the teacher's) multiply each warped source by
    # the near-light gain (r_src / r_tgt)^light_falloff (geometry.warp.near_light_gain), the brightening of a
    # surface the camera moved toward under its own light; 2 / display gamma, 0 = off (brightness constancy).
    light_falloff: float = 0.0
    # Not in the paper: specular highlights (every channel at least this bright, grown a little;
    # geometry.photometric.specular_mask) are left out of the photometric terms (student and teacher) and
    # carry no keypoints: they move with the light, not the tissue. 0 = off.
    specular_threshold: float = 0.0
    # Not in the paper: the shading under the endoscope's own light as a depth cue
    # (learning.losses.illumination_decline_loss, display gamma loss.illumination_gamma; LightDepth). 0 = off.
    illumination: float = LossWeights.illumination
    illumination_gamma: float = 2.2
    # > 0: the term's gamma is free in [illumination_gamma_min, illumination_gamma], fitted to each image
    # (experiments.shading_contrast: a rough fit reads 0.85-1.95 on real and rendered frames). 0 = fixed
    # at illumination_gamma.
    illumination_gamma_min: float = 0.0
    # False: the term leaves out the cos of the incidence angle (the normals from the depth), keeping only
    # the distance fall-off. The landscape favoured it; trained, it exaggerated the surfaces' depth
    # twofold (docs/multi_frame.md 3g).
    illumination_normals: bool = True


@dataclass
class DataConfig:
    width: int = 320
    height: int = 256
    num_lookup: int = 1  # source frames in the cost volume during training (t-1, ...)
    static_prob: float = 0.25  # ManyDepth: lookup frames replaced by the target (static camera)
    zero_cv_prob: float = 0.25  # ManyDepth: cost volume zeroed
    color_aug: bool = True
    frame_step_max: int = 1  # frames t-k, t, t+k with k drawn from 1..frame_step_max (more parallax)
    # > 0: k chosen by baseline instead: the smallest whose lookup frame the translation moves at least this
    # many input pixels (classical two-view estimate), else the largest (hybrid.data.samples.TripletDataset).
    min_parallax: float = 0.0
    # Synthetic training data rendered on the fly when --data names "synthetic[:scene]" (hybrid.data.sources).
    synth_frames: int = 40
    synth_sequences: int = 4


@dataclass
class OptimConfig:
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.99)
    weight_decay: float = 0.0
    batch_size: int = 12
    epochs: int = 20
    max_steps: int = 0  # > 0 caps the run (CPU presets)
    lr_step_epochs: int = 10  # lr x lr_gamma after this many epochs
    lr_gamma: float = 0.1
    grad_clip: float = 0.0
    freeze_pose_range_step: int = (
        0  # student: PoseNet and plane range frozen from here (0: never; ManyDepth 75%)
    )


@dataclass
class TeacherConfig:
    """The AF-SfMLearner-style single-frame teacher: its schedule (flow first, then depth/pose/appearance)
    and its loss weights (``learning.teacher.TeacherLossWeights``, AF-SfMLearner's defaults)."""

    flow_epochs: int = 10
    depth_epochs: int = 20
    flow_max_steps: int = 0
    depth_max_steps: int = 0
    lr: float = 1e-4
    batch_size: int = 12
    frame_step_max: int = 1  # the teacher's own data.frame_step_max
    flow_smoothness: float = TeacherLossWeights.flow_smoothness
    transform_constraint: float = TeacherLossWeights.transform_constraint
    transform_smoothness: float = TeacherLossWeights.transform_smoothness
    disparity_smoothness: float = TeacherLossWeights.disparity_smoothness
    # Not in AF-SfMLearner: the gauge term on the depth scale (band loss.scale_band_mm; 0 = off).
    scale_band: float = TeacherLossWeights.scale_band
    # Not in AF-SfMLearner: "posenet" (its own) or "two_view_drop": the pairs that have a trustworthy classical
    # two-view pose warp with it, length fitted to the depth, the others are left out (learning.teacher);
    # pose_fit pulls the PoseNet toward the fitted pose.
    pose_source: str = "posenet"
    pose_fit: float = TeacherLossWeights.pose_fit
    # Not in AF-SfMLearner: the illumination-decline term of learning.losses (gamma loss.illumination_gamma).
    illumination: float = TeacherLossWeights.illumination


@dataclass
class TrainConfig:
    preset: str = "paper"
    seed: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    log_every: int = 50
    checkpoint_every: int = 1000
    keep_last: int = 3  # weights-only step snapshots kept per stage (0 = none; the latest weights always are)


def _paper() -> TrainConfig:
    # The paper's method and setting and nothing else (DESIGN.md point 9); a test checks it key by key.
    return TrainConfig(preset="paper")


def _cpu() -> TrainConfig:
    # Small enough to learn something real in about half an hour on 2 cores: 128x96, batch 4, 32 bins. Every
    # departure from the paper is listed with its reason in the README (docs/experiments.md has the figures).
    cfg = TrainConfig(preset="cpu")
    cfg.data = DataConfig(width=128, height=96, synth_frames=60, synth_sequences=6, frame_step_max=3)
    # Light-insensitive matching features with aggregated, standardised costs (docs/multi_frame.md).
    cfg.model = ModelConfig(
        num_bins=32,
        num_keypoints=384,
        pose_init="teacher",
        matching="gradients",
        cost_aggregation=7,
        cost_normalisation="standardise",
    )
    # Not in the paper: specular highlights left out of the photometric terms, and the shading under the
    # endoscope's own light as a depth cue with its gamma free in 1.4-2.2 (docs/multi_frame.md 3d, 3e, 3i:
    # with a fixed gamma of 2.2 the term exaggerated the surfaces' depth; free down to 1.0 it flattened the
    # lumen's; from 1.4 both networks did better on average over two seeds on one machine, not in each).
    cfg.loss = LossConfig(
        scale_band=0.1,
        pose_prior=1.0,
        pose_prior_in_photometric=True,
        cross_teaching=0.5,
        specular_threshold=0.9,
        illumination=0.05,
        illumination_gamma_min=1.4,
    )
    cfg.optim = OptimConfig(lr=2e-4, batch_size=4, epochs=1000, max_steps=1000, lr_step_epochs=1000)
    cfg.teacher = TeacherConfig(
        flow_max_steps=100,
        depth_max_steps=300,
        lr=2e-4,
        batch_size=4,
        frame_step_max=3,
        scale_band=0.1,
        pose_source="two_view_drop",
        illumination=0.05,
    )
    cfg.log_every, cfg.checkpoint_every = 10, 100
    return cfg


def _smoke() -> TrainConfig:
    # Under a minute: tiny images, few bins, a handful of steps. For tests, not for results. The scale band
    # keeps ten steps from drifting onto the decoder's ends.
    cfg = TrainConfig(preset="smoke")
    cfg.data = DataConfig(width=64, height=64, synth_frames=8, synth_sequences=1)
    cfg.model = ModelConfig(num_bins=16, num_keypoints=64)
    cfg.loss = LossConfig(scale_band=0.1)
    # The student's lr is 3e-4: at 1e-3 its PoseNet could leave every keypoint out of view within ten steps
    # (a patch loss of 0: the loss drops keypoints that no source sees), in 2 of 4 seeds measured.
    cfg.optim = OptimConfig(lr=3e-4, batch_size=2, epochs=1000, max_steps=10, lr_step_epochs=1000)
    cfg.teacher = TeacherConfig(flow_max_steps=3, depth_max_steps=3, lr=1e-3, batch_size=2, scale_band=0.1)
    cfg.log_every, cfg.checkpoint_every, cfg.keep_last = 1, 5, 0
    return cfg


PRESETS = {"paper": _paper, "cpu": _cpu, "smoke": _smoke}

TEACHER_WEIGHTS = (
    "flow_smoothness",
    "transform_constraint",
    "transform_smoothness",
    "disparity_smoothness",
    "scale_band",
    "pose_fit",
    "illumination",
)

# Paper Table 3 (components) and Table 5 (patch form): the overrides of each row, on top of any preset.
ABLATIONS: dict[str, tuple[str, ...]] = {
    "table3-1": (
        "model.cost_volume=false",
        "model.patch=pixel",
        "loss.cross_teaching=0",
        "loss.self_teaching=0",
    ),
    "table3-2": ("model.patch=pixel", "loss.cross_teaching=0", "loss.self_teaching=0"),
    "table3-3": ("loss.cross_teaching=0", "loss.self_teaching=0"),
    "table3-4": ("loss.self_teaching=0",),
    "table3-5": (),
    "table5-pm": ("model.patch=fixed",),
}


# ----------------------------------------------------------------------------------------------------------
# dict <-> dataclass, overlays
# ----------------------------------------------------------------------------------------------------------
def config_to_dict(cfg: Any) -> dict:
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = (
            config_to_dict(v) if dataclasses.is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
        )
    return out


def _coerce(value: Any, current: Any, where: str) -> Any:
    """Convert ``value`` to the type of the field's current value, or raise ConfigError."""
    if isinstance(current, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if isinstance(current, int) and not isinstance(current, bool):
        try:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected an integer, got {value!r}") from None
    if isinstance(current, float):
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if isinstance(current, tuple):
        if isinstance(value, str):
            try:
                value = ast.literal_eval(value)
            except (ValueError, SyntaxError):
                raise ConfigError(f"{where}: expected a list like (0.9, 0.99), got {value!r}") from None
        if not isinstance(value, list | tuple) or len(value) != len(current):
            raise ConfigError(f"{where}: expected {len(current)} values, got {value!r}")
        return tuple(_coerce(v, c, where) for v, c in zip(value, current))
    if isinstance(current, str):
        return str(value)
    return value


def _overlay(cfg: Any, data: dict, prefix: str, source: str) -> None:
    names = {f.name for f in dataclasses.fields(cfg)}
    for key, value in data.items():
        where = f"{source}: {prefix}{key}"
        if key not in names:
            raise ConfigError(f"{where}: no such config key (known: {', '.join(sorted(names))})")
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: is a section, expected a table")
            _overlay(current, value, f"{prefix}{key}.", source)
        else:
            setattr(cfg, key, _coerce(value, current, where))


def config_from_dict(data: dict, source: str = "config") -> TrainConfig:
    """A TrainConfig from a (possibly partial) dict: the named preset overlaid by the rest."""
    preset = data.get("preset", "paper")
    if preset not in PRESETS:
        raise ConfigError(f"{source}: unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    cfg = PRESETS[preset]()
    _overlay(cfg, data, "", source)
    _validate(cfg, source)
    return cfg


def apply_overrides(cfg: TrainConfig, overrides: list[str]) -> TrainConfig:
    """Apply ``section.key=value`` strings (the command line's ``--set``)."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value, e.g. loss.smoothness=0.001")
        key, value = item.split("=", 1)
        parts = key.strip().split(".")
        nested: dict = {}
        node = nested
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value.strip()
        _overlay(cfg, nested, "", "--set")
    _validate(cfg, "--set")
    return cfg


def make_config(
    preset: str = "paper", config_file: str | os.PathLike | None = None, overrides=()
) -> TrainConfig:
    """Preset, then the TOML file, then the overrides."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    cfg = PRESETS[preset]()
    if config_file:
        path = Path(config_file)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML: {e}") from None
        data.pop("preset", None)  # the command line's preset wins; the file overlays it
        _overlay(cfg, data, "", str(path))
    apply_overrides(cfg, list(overrides))
    _validate(cfg, str(config_file or "config"))
    return cfg


# Bounds of the plain numeric keys, checked for every config however it was made (preset, file, --set,
# --adapt-set, a checkpoint's): (key, lowest, highest, lowest allowed itself?). None = unbounded.
_BOUNDS: tuple[tuple[str, float | None, float | None, bool], ...] = (
    ("seed", None, None, True),
    ("log_every", 1, None, True),
    ("checkpoint_every", 1, None, True),
    ("keep_last", 0, None, True),
    ("model.num_bins", 2, None, True),
    ("model.range_momentum", 0, 1, True),
    ("model.num_keypoints", 1, None, True),
    ("model.patch_stride", 1, None, True),
    ("model.correlation_window", 3, None, True),
    ("model.cost_volume_chunk", 0, None, True),
    ("model.translation_scale", 0, None, False),
    ("optim.lr", 0, None, False),
    ("optim.weight_decay", 0, None, True),
    ("optim.epochs", 1, None, True),
    ("optim.max_steps", 0, None, True),
    ("optim.lr_step_epochs", 1, None, True),
    ("optim.lr_gamma", 0, 1, False),
    ("optim.grad_clip", 0, None, True),
    ("optim.freeze_pose_range_step", 0, None, True),
    ("teacher.lr", 0, None, False),
    ("teacher.batch_size", 1, None, True),
    ("teacher.flow_epochs", 0, None, True),
    ("teacher.depth_epochs", 1, None, True),
    ("teacher.flow_max_steps", 0, None, True),
    ("teacher.depth_max_steps", 0, None, True),
    ("data.num_lookup", 1, None, True),
    ("data.static_prob", 0, 1, True),
    ("data.zero_cv_prob", 0, 1, True),
    ("data.synth_frames", 3, None, True),
    ("data.synth_sequences", 1, None, True),
)


def _check_bounds(cfg: TrainConfig, source: str) -> None:
    """Every number finite, and each key of :data:`_BOUNDS` inside its range (one message naming the key)."""
    for section, d in config_to_dict(cfg).items():
        for key, value in d.items() if isinstance(d, dict) else [(None, d)]:
            name = f"{section}.{key}" if key else section
            for v in value if isinstance(value, list) else [value]:
                if isinstance(v, float) and not math.isfinite(v):
                    raise ConfigError(f"{source}: {name} must be a finite number, got {v}")
    for name, lo, hi, lo_ok in _BOUNDS:
        node: Any = cfg
        for part in name.split("."):
            node = getattr(node, part)
        too_low = lo is not None and (node < lo or (node == lo and not lo_ok))
        if too_low or (hi is not None and node > hi):
            if hi is None:
                want = f"at least {lo}" if lo_ok else f"above {lo}"
            else:
                want = f"in [{lo}, {hi}]" if lo_ok else f"in ({lo}, {hi}]"
            raise ConfigError(f"{source}: {name} must be {want}, got {node}")
    b1, b2 = cfg.optim.betas
    if not (0 <= b1 < 1 and 0 <= b2 < 1):
        raise ConfigError(f"{source}: optim.betas must each be in [0, 1), got {cfg.optim.betas}")
    if cfg.model.correlation_window % 2 == 0:
        raise ConfigError(
            f"{source}: model.correlation_window must be odd (it has a centre), got {cfg.model.correlation_window}"
        )
    if cfg.data.static_prob + cfg.data.zero_cv_prob > 1:
        raise ConfigError(
            f"{source}: data.static_prob + data.zero_cv_prob are shares of the samples, at most 1 together, "
            f"got {cfg.data.static_prob} + {cfg.data.zero_cv_prob}"
        )


def _validate(cfg: TrainConfig, source: str) -> None:
    _check_bounds(cfg, source)
    if cfg.model.bin_spacing not in ("linear", "inverse"):
        raise ConfigError(f"{source}: model.bin_spacing must be 'linear' or 'inverse'")
    if cfg.model.range_source not in RANGE_SOURCES:
        raise ConfigError(f"{source}: model.range_source must be one of {', '.join(RANGE_SOURCES)}")
    if cfg.model.range_source == "teacher" and cfg.loss.cross_teaching <= 0:
        raise ConfigError(f"{source}: model.range_source=teacher needs a teacher (loss.cross_teaching > 0)")
    if not 0 <= cfg.model.range_margin < 1:
        raise ConfigError(f"{source}: model.range_margin must be in [0, 1)")
    if cfg.model.matching not in MATCHING_FEATURES:
        raise ConfigError(f"{source}: model.matching must be one of {', '.join(MATCHING_FEATURES)}")
    if cfg.model.cost_normalisation not in COST_NORMALISATIONS:
        raise ConfigError(
            f"{source}: model.cost_normalisation must be one of {', '.join(COST_NORMALISATIONS)}"
        )
    if cfg.model.matching_stride not in (2, 4):
        raise ConfigError(f"{source}: model.matching_stride must be 2 or 4")
    if cfg.model.matching_stride == 2 and cfg.model.matching != "gradients":
        raise ConfigError(f"{source}: model.matching_stride=2 needs model.matching=gradients")
    if cfg.model.cost_aggregation < 1 or cfg.model.cost_aggregation % 2 == 0:
        raise ConfigError(f"{source}: model.cost_aggregation must be an odd window >= 1")
    if cfg.model.patch not in PATCH_MODES:
        raise ConfigError(f"{source}: model.patch must be one of {', '.join(PATCH_MODES)}")
    if cfg.model.pose_init not in ("random", "teacher"):
        raise ConfigError(f"{source}: model.pose_init must be 'random' or 'teacher'")
    if cfg.teacher.pose_source not in POSE_SOURCES:
        raise ConfigError(f"{source}: teacher.pose_source must be one of {', '.join(POSE_SOURCES)}")
    if not 0 < cfg.model.d_min_init < cfg.model.d_max_init:
        raise ConfigError(f"{source}: need 0 < model.d_min_init < model.d_max_init")
    if not 0 < cfg.model.min_depth < cfg.model.max_depth:
        raise ConfigError(f"{source}: need 0 < model.min_depth < model.max_depth")
    if cfg.data.width % 32 or cfg.data.height % 32:
        raise ConfigError(f"{source}: data.width and data.height must be multiples of 32")
    lo, hi = cfg.loss.scale_band_mm
    if not 0 < lo <= hi:
        raise ConfigError(f"{source}: need 0 < loss.scale_band_mm[0] <= loss.scale_band_mm[1]")
    for section, names in (("loss", TERM_NAMES), ("teacher", TEACHER_WEIGHTS)):
        for name in names:
            if not getattr(getattr(cfg, section), name) >= 0:
                raise ConfigError(f"{source}: {section}.{name} is a loss weight and must be >= 0")
    if not 0 <= cfg.loss.light_falloff <= 4:
        raise ConfigError(
            f"{source}: loss.light_falloff is an exponent of a distance ratio (2 / display gamma), "
            f"must be in [0, 4], got {cfg.loss.light_falloff}"
        )
    if not 1.0 <= cfg.loss.illumination_gamma <= 3.0:
        raise ConfigError(
            f"{source}: loss.illumination_gamma is a display gamma, must be in [1, 3], got {cfg.loss.illumination_gamma}"
        )
    g_min = cfg.loss.illumination_gamma_min
    if g_min != 0 and not 0.5 <= g_min <= cfg.loss.illumination_gamma:
        raise ConfigError(
            f"{source}: loss.illumination_gamma_min must be 0 (gamma fixed) or in [0.5, loss.illumination_gamma "
            f"= {cfg.loss.illumination_gamma}], got {g_min}"
        )
    if not 0 <= cfg.loss.specular_threshold <= 1:
        raise ConfigError(
            f"{source}: loss.specular_threshold is an image value in [0, 1] (0 = off), "
            f"got {cfg.loss.specular_threshold}"
        )
    if not any(getattr(cfg.loss, name) > 0 for name in TERM_NAMES):
        raise ConfigError(f"{source}: every student loss weight is 0: nothing to train")
    if cfg.loss.consistency_mask and (cfg.loss.cross_teaching <= 0 or not cfg.model.cost_volume):
        raise ConfigError(
            f"{source}: loss.consistency_mask needs a teacher (loss.cross_teaching > 0) and a cost volume"
        )
    if cfg.loss.consistency_mask and cfg.loss.scale_band <= 0:
        # Measured: with true poses such a run fell to the decoder's minimum depth (docs/multi_frame.md 3c).
        logger.warning(
            "%s: loss.consistency_mask with loss.scale_band=0: where the mask drops the photometric term "
            "nothing holds the depth scale, and a run can collapse to the minimum depth",
            source,
        )
    if cfg.model.cost_volume_poses not in COST_VOLUME_POSES:
        raise ConfigError(
            f"{source}: model.cost_volume_poses must be one of {', '.join(COST_VOLUME_POSES)}, "
            f"got {cfg.model.cost_volume_poses!r}"
        )
    if cfg.model.cost_volume_poses == "two_view" and cfg.loss.pose_prior <= 0:
        raise ConfigError(
            f"{source}: model.cost_volume_poses=two_view needs loss.pose_prior > 0 (the prior is computed then)"
        )
    if cfg.loss.pose_prior_in_photometric and cfg.loss.pose_prior <= 0:
        raise ConfigError(
            f"{source}: loss.pose_prior_in_photometric needs loss.pose_prior > 0 (the prior is computed then)"
        )
    if cfg.data.frame_step_max < 1 or cfg.teacher.frame_step_max < 1:
        raise ConfigError(f"{source}: data.frame_step_max and teacher.frame_step_max must be >= 1")
    if cfg.data.min_parallax < 0:
        raise ConfigError(
            f"{source}: data.min_parallax is in pixels, >= 0 (0 = a random step), got {cfg.data.min_parallax}"
        )
    if cfg.data.min_parallax > 0 and max(cfg.data.frame_step_max, cfg.teacher.frame_step_max) == 1:
        raise ConfigError(
            f"{source}: data.min_parallax chooses among frame steps 1..data.frame_step_max (or "
            "teacher.frame_step_max); with both at 1 there is nothing to choose"
        )
    if cfg.optim.batch_size < 1:
        raise ConfigError(f"{source}: optim.batch_size must be >= 1")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    s = str(v).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{s}"'


def to_toml(cfg: TrainConfig) -> str:
    """The resolved config as TOML (``tomllib`` reads it back to the same config)."""
    d = config_to_dict(cfg)
    top = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    sections = [
        f"\n[{k}]\n" + "\n".join(f"{kk} = {_toml_value(vv)}" for kk, vv in v.items())
        for k, v in d.items()
        if isinstance(v, dict)
    ]
    return "\n".join(top) + "\n" + "\n".join(sections) + "\n"
