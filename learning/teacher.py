"""Single-frame AF-SfMLearner-style teacher for cross-teaching (Shao et al. 2022, "Self-supervised monocular
depth and ego-motion estimation in endoscopy: appearance flow to the rescue").

Four networks, each a ResNet-18 encoder (``learning.resnet.ResNetEncoder``) with the shared skip decoder
(``learning.layers.SkipDecoder``):

- ``depth_encoder`` / ``depth_decoder``: single-frame depth (sigmoid disparity converted by ``disp_to_depth``
  in the fixed range ``min_depth .. max_depth``).
- ``pose_net``: ``learning.pose_net.PoseNet`` on the frame pair.
- ``flow_net`` and ``appearance_net``: optical flow and appearance flow (``learning.flow``); the flow
  registers a source onto the target, the appearance residual corrects the target's brightness where it is
  unoccluded: ``refined = clamp(target + residual * occ)``.

Stage-wise training (AF-SfMLearner's trainer alternates the two per batch; the training loop decides):

- stage ``"flow"``: only ``flow_net`` learns: photometric error between the flow-registered source and the
  refined target (appearance net frozen), masked by the occlusion mask, plus edge-aware flow smoothness.
- stage ``"depth"``: depth, pose and appearance nets learn, ``flow_net`` is frozen: photometric error between
  the depth-and-pose-warped source and the refined target (masked), the transform constraint
  |refined - registered|, the appearance residual's smoothness (edge-aware on the target-registration
  residual), and edge-aware smoothness of the mean-normalised disparity.

Not in AF-SfMLearner: ``pose_source="two_view_drop"`` warps each pair that has a trustworthy classical
two-view pose (``geometry.two_view``: rotation and direction from the essential matrix) with that pose, its
length fitted to the current (detached) depth map by :func:`geometry.two_view.fitted_priors`, and leaves the
other pairs out of the photometric term. The PoseNet then learns that pose (the ``pose_fit`` term: rotation
and direction chords plus the log-length gap). Why and what it measured: ``docs/experiments.md``.
Frozen sub-networks run in evaluation mode under ``torch.no_grad`` inside :meth:`AFTeacher.teacher_losses`,
so a stage's loss sends gradient to that stage's networks only, whatever mode the caller left them in.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from geometry.photometric import edge_aware_smoothness, photometric_error, specular_mask
from geometry.two_view import fitted_priors
from geometry.warp import near_light_gain, warp_image
from learning import defaults
from learning.batch import POSE_PRIOR_KEYS
from learning.depth_net import disp_to_depth, init_disparity_bias
from learning.flow import (
    AppearanceFlowNet,
    FlowNet,
    appearance_smoothness,
    field_smoothness,
    flow_occlusion_mask,
    warp_with_flow,
)
from learning.layers import SkipDecoder, upsample_to
from learning.losses import illumination_decline_loss, pose_fit_loss, scale_band_loss
from learning.pose_net import PoseNet
from learning.resnet import ResNetEncoder

__all__ = ["TeacherLossWeights", "POSE_SOURCES", "AFTeacher"]

logger = logging.getLogger(__name__)

Stage = Literal["flow", "depth"]
POSE_SOURCES = ("posenet", "two_view_drop")
_SIZE_MULTIPLE = 32  # five stride-2 encoder stages; the decoders' x2 upsampling must land on the skips


@dataclass(frozen=True)
class TeacherLossWeights:
    """AF-SfMLearner's defaults (options.py): position_smoothness, transform_constraint, transform_smoothness,
    disparity_smoothness."""

    flow_smoothness: float = 1e-3
    transform_constraint: float = 0.01
    transform_smoothness: float = 0.01
    disparity_smoothness: float = 1e-4
    # Not in AF-SfMLearner: the gauge term of learning.losses.scale_band_loss (0 = off, as in the paper).
    scale_band: float = 0.0
    scale_band_mm: tuple[float, float] = (20.0, 80.0)
    # Not in AF-SfMLearner: with pose_source "two_view_drop", pull of the PoseNet toward the fitted pose.
    pose_fit: float = 1.0
    # Not in AF-SfMLearner: the warped source times the near-light gain (geometry.warp.near_light_gain) with
    # this exponent before the appearance-corrected target is compared with it; 0 = off.
    light_falloff: float = 0.0
    # Not in AF-SfMLearner: specular highlights (geometry.photometric.specular_mask at this threshold) of the
    # target and the source are left out of the registration and the reprojection terms; 0 = off.
    specular_threshold: float = 0.0
    # Not in AF-SfMLearner: weight of learning.losses.illumination_decline_loss on the finest depth (display
    # gamma illumination_gamma, free down to illumination_gamma_min when that is > 0); 0 = off.
    illumination: float = 0.0
    illumination_gamma: float = 2.2
    illumination_gamma_min: float = 0.0
    illumination_normals: bool = True  # False: the term leaves out the cos (distance fall-off only)


def _area(image: torch.Tensor, size: torch.Size) -> torch.Tensor:
    return image if image.shape[-2:] == size else F.interpolate(image, size=size, mode="area")


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


@contextlib.contextmanager
def _frozen(*modules: nn.Module) -> Iterator[None]:
    """Run ``modules`` in evaluation mode without gradient; restore their modes afterwards."""
    modes = [m.training for m in modules]
    try:
        for m in modules:
            m.eval()
        with torch.no_grad():
            yield
    finally:
        for m, mode in zip(modules, modes, strict=True):
            m.train(mode)


class AFTeacher(nn.Module):
    """AF-SfMLearner-style single-frame teacher (see the module docstring).

    Args:
        scales: decoder output scales used by the losses (subset of 0..3).
        min_depth, max_depth: fixed disparity -> depth range in mm (the same default as ``DepthNet``; only the
            teacher's relative depth matters, cross-teaching median-aligns it).
        translation_scale: ``PoseNet``'s mm per unit of raw translation.
        pretrained_path: optional local torchvision ResNet-18 ``.pth`` for all four encoders.
        loss_weights: :class:`TeacherLossWeights`.
        occlusion_threshold: splatted weight above which a target pixel counts as unoccluded.
        pose_source: "posenet" (AF-SfMLearner) or "two_view_drop" (see the module docstring; the depth stage
            then needs the ``prior`` of :meth:`teacher_losses`).
    """

    def __init__(
        self,
        scales: tuple[int, ...] = (0, 1, 2, 3),
        min_depth: float = defaults.MIN_DEPTH,
        max_depth: float = defaults.MAX_DEPTH,
        translation_scale: float = defaults.TRANSLATION_SCALE,
        pretrained_path: str | Path | None = None,
        loss_weights: TeacherLossWeights | None = None,
        occlusion_threshold: float = 0.95,
        pose_source: str = "posenet",
    ):
        super().__init__()
        if not 0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        if pose_source not in POSE_SOURCES:
            raise ValueError(f"pose_source must be one of {POSE_SOURCES}, got {pose_source!r}")
        self.pose_source = pose_source
        self.scales = tuple(sorted(scales))
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)
        self.loss_weights = TeacherLossWeights() if loss_weights is None else loss_weights
        self.occlusion_threshold = float(occlusion_threshold)
        self.depth_encoder = ResNetEncoder(num_input_images=1, pretrained_path=pretrained_path)
        self.depth_decoder = SkipDecoder(
            self.depth_encoder.num_ch_enc, scales=self.scales, activation="sigmoid", head_name="dispconv"
        )
        # Start at a plausible endoscopic depth (40 mm) rather than sigmoid(0) ~ 2 * min_depth.
        init_disparity_bias(
            self.depth_decoder,
            min(max(40.0, 2 * self.min_depth), self.max_depth / 2),
            self.min_depth,
            self.max_depth,
        )
        self.pose_net = PoseNet(pretrained_path=pretrained_path, translation_scale=translation_scale)
        self.flow_net = FlowNet(self.scales, pretrained_path=pretrained_path)
        self.appearance_net = AppearanceFlowNet(self.scales, pretrained_path=pretrained_path)

    # ---------------------------------------------------------------------------------------------- stages
    def stage_modules(self, stage: Stage) -> list[nn.Module]:
        """The sub-networks that a stage trains (build each stage's optimiser from their parameters)."""
        if stage == "flow":
            return [self.flow_net]
        if stage == "depth":
            return [self.depth_encoder, self.depth_decoder, self.pose_net, self.appearance_net]
        raise ValueError(f"stage must be 'flow' or 'depth', got {stage!r}")

    def stage_parameters(self, stage: Stage) -> list[nn.Parameter]:
        """Parameters trained in ``stage``."""
        return [p for m in self.stage_modules(stage) for p in m.parameters()]

    def set_stage(self, stage: Stage) -> None:
        """Train mode and ``requires_grad`` for the stage's networks, eval mode and frozen for the others."""
        active = {id(m) for m in self.stage_modules(stage)}
        for m in (self.depth_encoder, self.depth_decoder, self.pose_net, self.flow_net, self.appearance_net):
            on = id(m) in active
            m.train(on)
            m.requires_grad_(on)

    def freeze(self) -> AFTeacher:
        """Evaluation mode, no parameter requires grad (for use as the cross-teaching teacher)."""
        self.eval()
        self.requires_grad_(False)
        return self

    # ---------------------------------------------------------------------------------------------- depth
    def depth_outputs(self, image: torch.Tensor) -> dict:
        """Decoder outputs for ``image`` ``B,3,H,W``: ``("disp", s)`` at ``H/2^s`` and ``("depth", s)``
        ``B,1,H,W`` (mm, from the disparity upsampled to H,W)."""
        self._check_image(image, "image")
        H, W = image.shape[-2:]
        disps, _ = self.depth_decoder(self.depth_encoder(image))
        outputs: dict = {("disp", s): d for s, d in disps.items()}
        for s in self.scales:
            outputs[("depth", s)] = disp_to_depth(
                upsample_to(outputs[("disp", s)], (H, W)), self.min_depth, self.max_depth
            )[1]
        return outputs

    def predict_depth(self, image: torch.Tensor) -> torch.Tensor:
        """Depth ``B,1,H,W`` in [min_depth, max_depth] (mm) of ``image`` ``B,3,H,W`` in [0, 1]. Call under
        ``torch.no_grad()`` when the teacher is frozen."""
        return self.depth_outputs(image)[("depth", self.scales[0])]

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.predict_depth(image)

    # ---------------------------------------------------------------------------------------------- losses
    @staticmethod
    def _check_image(image: torch.Tensor, name: str) -> None:
        if image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(f"{name} must be B,3,H,W, got {tuple(image.shape)}")
        H, W = image.shape[-2:]
        if H % _SIZE_MULTIPLE or W % _SIZE_MULTIPLE:
            raise ValueError(f"image height and width must be multiples of {_SIZE_MULTIPLE}, got {H}x{W}")

    @staticmethod
    def _source_is_later(
        src_offsets: Sequence[int] | torch.Tensor, B: int, V: int
    ) -> list[bool | torch.Tensor]:
        offsets = torch.as_tensor(src_offsets)
        if offsets.shape not in ((V,), (B, V)):
            raise ValueError(
                f"src_offsets must hold V = {V} (or B,V = {B},{V}) frame offsets, got {tuple(offsets.shape)}"
            )
        if torch.any(offsets == 0):
            raise ValueError("src_offsets must be non-zero (a source is an earlier or a later frame)")
        if offsets.ndim == 1:
            return [bool(o > 0) for o in offsets]
        return [offsets[:, v] > 0 for v in range(V)]

    def _flow_and_occlusion(
        self, target: torch.Tensor, source: torch.Tensor, mask: torch.Tensor
    ) -> tuple[dict[int, torch.Tensor], dict[int, torch.Tensor], torch.Tensor]:
        """Target -> source flows per scale (native and upsampled to H,W) and the detached unoccluded mask."""
        size = tuple(target.shape[-2:])
        native = self.flow_net(target, source)
        with torch.no_grad():  # the backward flow only feeds the (detached) occlusion mask
            backward_flow = upsample_to(self.flow_net(source, target)[self.scales[0]], size)
        occlusion = flow_occlusion_mask(backward_flow, self.occlusion_threshold) * mask
        return native, FlowNet.full_resolution(native, size), occlusion

    def teacher_losses(
        self,
        target: torch.Tensor,
        sources: torch.Tensor,
        src_offsets: Sequence[int] | torch.Tensor,
        K: torch.Tensor,
        stage: Stage,
        image_mask: torch.Tensor | None = None,
        prior: dict[str, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """AF-SfMLearner's losses of one stage, averaged over sources and scales.

        Args:
            target: ``B,3,H,W`` in [0, 1] (H, W multiples of 32); sources: ``B,V,3,H,W`` (V >= 1).
            src_offsets: frame offset of each source relative to the target (e.g. ``(-1, 1)``), ``V`` or
                ``B,V`` ints; only the sign is used (it orders the pair for the pose network).
            K: ``B,3,3`` in pixels at H,W (used by the depth stage).
            stage: "flow" (trains ``flow_net`` only) or "depth" (trains depth, pose and appearance nets).
            image_mask: optional ``B,1,H,W`` field-of-view mask (1 = valid pixel).
            prior: the classical two-view poses of the sources, needed by the depth stage when
                ``pose_source`` is not "posenet": ``pose_prior`` ``B,V,4,4`` (unit translation),
                ``pose_prior_valid`` ``B,V``, ``pose_prior_points`` ``B,V,2,N,2`` and ``pose_prior_weights``
                ``B,V,N`` (the batch keys of :mod:`learning.batch`).
        Returns: the weighted total (with graph) and a dict of the unweighted terms and "total" (floats).
        """
        self._check_image(target, "target")
        B, _, H, W = target.shape
        if (
            sources.ndim != 5
            or sources.shape[0] != B
            or sources.shape[1] < 1
            or sources.shape[2:] != target.shape[1:]
        ):
            raise ValueError(
                f"sources must be B,V,3,H,W with V >= 1 matching target {tuple(target.shape)}, "
                f"got {tuple(sources.shape)}"
            )
        if K.shape != (B, 3, 3):
            raise ValueError(f"K must be B,3,3 = {B},3,3, got {tuple(K.shape)}")
        if image_mask is None:
            image_mask = target.new_ones(B, 1, H, W)
        elif image_mask.shape != (B, 1, H, W):
            raise ValueError(f"image_mask must be {B},1,{H},{W}, got {tuple(image_mask.shape)}")
        image_mask = (
            (image_mask > 0.5).to(target.dtype)
            if image_mask.is_floating_point()
            else image_mask.to(target.dtype)
        )
        is_later = self._source_is_later(src_offsets, B, sources.shape[1])
        if stage == "flow":
            return self._flow_stage_losses(target, sources, image_mask)
        if stage == "depth":
            if self.pose_source != "posenet":
                self._check_prior(prior, B, sources.shape[1])
            return self._depth_stage_losses(target, sources, is_later, K, image_mask, prior)
        raise ValueError(f"stage must be 'flow' or 'depth', got {stage!r}")

    def _check_prior(self, prior: dict | None, B: int, V: int) -> None:
        if prior is None:
            raise ValueError(f"pose_source={self.pose_source!r} needs the two-view prior of every source")
        shapes = {
            "pose_prior": (B, V, 4, 4),
            "pose_prior_valid": (B, V),
            "pose_prior_weights": (B, V, None),
            "pose_prior_points": (B, V, 2, None, 2),
        }
        for key, shape in shapes.items():
            got = tuple(prior[key].shape) if key in prior else None
            if (
                got is None
                or len(got) != len(shape)
                or any(a is not None and a != b for a, b in zip(shape, got))
            ):
                raise ValueError(f"prior[{key!r}] must be {shape} (None = any), got {got}")

    def _off_highlights(self, image: torch.Tensor) -> torch.Tensor | None:
        """``B,1,H,W`` 1 off the image's specular highlights, 0 on them; None when the threshold is 0."""
        threshold = self.loss_weights.specular_threshold
        return None if threshold <= 0 else (~specular_mask(image, threshold)).to(image.dtype)

    @staticmethod
    def _refine(target: torch.Tensor, residual: torch.Tensor, occlusion: torch.Tensor) -> torch.Tensor:
        """Brightness-corrected target: the residual applies only where the target is unoccluded."""
        return (target + upsample_to(residual, tuple(target.shape[-2:])) * occlusion).clamp(0.0, 1.0)

    def _flow_stage_losses(
        self, target: torch.Tensor, sources: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        w = self.loss_weights
        V = sources.shape[1]
        registration = target.new_zeros(())
        smoothness = target.new_zeros(())
        off_target = self._off_highlights(target)
        for v in range(V):
            source = sources[:, v]
            native, flows, occlusion = self._flow_and_occlusion(target, source, mask)
            registered = {s: warp_with_flow(source, flows[s]) for s in self.scales}
            usable = 1.0
            if off_target is not None:  # off the target's highlights and reading none of the source's
                seen = warp_with_flow(self._off_highlights(source), flows[self.scales[0]]) > 0.999
                usable = off_target * seen.to(off_target.dtype)
            with _frozen(self.appearance_net):  # the refined target is the (fixed) goal of the registration
                residuals = self.appearance_net(registered[self.scales[0]], target)
            for s in self.scales:
                refined = self._refine(target, residuals[s], occlusion)
                registration = registration + _masked_mean(
                    photometric_error(registered[s], refined), occlusion * usable
                )
                # each scale's own output is regularised at its resolution, as in AF-SfMLearner
                smoothness = smoothness + field_smoothness(native[s], target) / (2**s)
        n = V * len(self.scales)
        registration, smoothness = registration / n, smoothness / n
        total = registration + w.flow_smoothness * smoothness
        log = {"registration": float(registration.detach()), "flow_smoothness": float(smoothness.detach())}
        log["total"] = float(total.detach())
        return total, log

    def _depth_stage_losses(
        self,
        target: torch.Tensor,
        sources: torch.Tensor,
        is_later: list[bool | torch.Tensor],
        K: torch.Tensor,
        mask: torch.Tensor,
        prior: dict | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        w = self.loss_weights
        V = sources.shape[1]
        outputs = self.depth_outputs(target)
        terms = {
            k: target.new_zeros(()) for k in ("reprojection", "transform_constraint", "transform_smoothness")
        }
        use_prior = self.pose_source != "posenet"
        predicted = []
        if use_prior:  # the same depth map fixes every source's length, so fit them all at once
            keys = POSE_PRIOR_KEYS
            fitted, trusted = fitted_priors(outputs[("depth", self.scales[0])], *(prior[k] for k in keys), K)
        off_target = self._off_highlights(target)
        for v in range(V):
            source = sources[:, v]
            off_source = self._off_highlights(source)
            with _frozen(self.flow_net):
                _, flows, occlusion = self._flow_and_occlusion(target, source, mask)
                registered = warp_with_flow(source, flows[self.scales[0]])
            src_from_tgt = self.pose_net.src_from_tgt(target, source, is_later[v])
            pair_weight = torch.ones_like(occlusion)
            if use_prior:  # trusted pairs warp with the fitted two-view pose, the others are left out
                predicted.append(src_from_tgt)
                src_from_tgt = torch.where(trusted[:, v, None, None], fitted[:, v], src_from_tgt)
                pair_weight = trusted[:, v].to(occlusion.dtype).view(-1, 1, 1, 1).expand_as(occlusion)
            residuals = self.appearance_net(registered, target)
            for s in self.scales:
                usable = 1.0
                if off_target is not None:
                    # border padding as the image's warp: only the highlights change what counts
                    seen = warp_image(off_source, outputs[("depth", s)], src_from_tgt, K)[0] > 0.999
                    usable = off_target * seen.to(off_target.dtype)
                warped, _ = warp_image(source, outputs[("depth", s)], src_from_tgt, K)
                if w.light_falloff > 0:
                    warped = warped * near_light_gain(outputs[("depth", s)], src_from_tgt, K, w.light_falloff)
                residual = upsample_to(residuals[s], tuple(target.shape[-2:]))
                refined = self._refine(target, residual, occlusion)
                reprojection = photometric_error(warped, refined)
                # Monodepth2's auto-mask: drop pixels that the unwarped source already explains better
                # (paused camera, texture moving with it); otherwise depth collapses to infinity there.
                automask = (reprojection < photometric_error(source, refined)).to(occlusion.dtype).detach()
                terms["reprojection"] = terms["reprojection"] + _masked_mean(
                    reprojection, occlusion * automask * pair_weight * usable
                )
                constraint = (refined - registered).abs().mean(1, keepdim=True)
                terms["transform_constraint"] = terms["transform_constraint"] + _masked_mean(
                    constraint, occlusion
                )
                terms["transform_smoothness"] = terms["transform_smoothness"] + appearance_smoothness(
                    residual, target, registered, occlusion
                )
        n = V * len(self.scales)
        terms = {k: t / n for k, t in terms.items()}
        disparity_smoothness = sum(
            edge_aware_smoothness(outputs[("disp", s)], _area(target, outputs[("disp", s)].shape[-2:]))
            / (2**s)
            for s in self.scales
        ) / len(self.scales)
        terms["disparity_smoothness"] = disparity_smoothness
        total = (
            terms["reprojection"]
            + w.transform_constraint * terms["transform_constraint"]
            + w.transform_smoothness * terms["transform_smoothness"]
            + w.disparity_smoothness * disparity_smoothness
        )
        if w.illumination > 0:
            off = self._off_highlights(target)
            terms["illumination"] = illumination_decline_loss(
                target,
                outputs[("depth", self.scales[0])],
                K,
                w.illumination_gamma,
                mask * (1 if off is None else off),
                gamma_min=w.illumination_gamma_min,
                use_normals=w.illumination_normals,
            )
            total = total + w.illumination * terms["illumination"]
        if w.scale_band > 0:
            terms["scale_band"] = scale_band_loss(outputs[("depth", self.scales[0])], w.scale_band_mm, mask)
            total = total + w.scale_band * terms["scale_band"]
        if use_prior:
            terms["pose_fit"] = pose_fit_loss(torch.stack(predicted, 1), fitted, trusted)
            total = total + w.pose_fit * terms["pose_fit"]
        log = {k: float(t.detach()) for k, t in terms.items()}
        if use_prior:
            log["trusted_pairs"] = float(trusted.float().mean())
        log["total"] = float(total.detach())
        return total, log
