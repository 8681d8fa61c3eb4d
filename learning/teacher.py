"""Single-frame AF-SfMLearner-style teacher for cross-teaching (Shao et al. 2022, "Self-supervised monocular
depth and ego-motion estimation in endoscopy: appearance flow to the rescue").

Four networks, each a ResNet-18 encoder (``learning.resnet.ResNetEncoder``) with a Monodepth2-style decoder:

- ``depth_encoder`` / ``depth_decoder``: single-frame depth (``DepthDecoder``, sigmoid disparity converted by
  ``disp_to_depth`` in the fixed range ``min_depth .. max_depth``).
- ``pose_net``: ``learning.pose_net.PoseNet`` on the frame pair.
- ``flow_net`` (AF-SfMLearner's "position" network): two stacked frames -> dense optical flow at 4 scales.
  ``flow_net(reference, other)[s]`` is ``B,2,H/2^s,W/2^s`` (dx, dy) in full-resolution pixels: reference pixel
  p corresponds to pixel p + flow(p) of ``other``. The backward flow (source -> target) gives the occlusion
  mask: target pixels that no source pixel lands on (forward splatting) are occluded in that source.
- ``appearance_net`` (the "transform" network): flow-registered source and target -> a brightness residual
  ``B,3`` (tanh) that corrects the target where it is unoccluded:
  ``refined = clamp(target + residual * occ)``.

Stage-wise training (AF-SfMLearner's trainer alternates the two per batch; the training loop decides):

- stage ``"flow"``: only ``flow_net`` learns: photometric error between the flow-registered source and the
  refined target (appearance net frozen), masked by the occlusion mask, plus edge-aware flow smoothness.
- stage ``"depth"``: depth, pose and appearance nets learn, ``flow_net`` is frozen: photometric error between
  the depth-and-pose-warped source and the refined target (masked), the transform constraint
  |refined - registered|, the appearance residual's smoothness (edge-aware on the target-registration
  residual), and edge-aware smoothness of the mean-normalised disparity.

Not in AF-SfMLearner: ``pose_source="two_view"`` warps each pair that has a trustworthy classical two-view
pose (``geometry.two_view``: rotation and direction from the essential matrix) with that pose, its length
fitted to the current (detached) depth map by :func:`geometry.two_view.fitted_priors`; the other
pairs use the PoseNet ("two_view") or are left out ("two_view_drop"). The PoseNet then learns that pose (the
``pose_fit`` term: rotation and direction chords plus the log-length gap). In ``scripts/pose_oracle.py``
(this depth net alone, 300 steps, held-out synthetic frames; mean of the last three evaluations) the dense
loss reaches Abs Rel 0.120 with the true poses, 0.149 with the two-view rotation and direction and the true
length, 0.140 with the fitted length; supervised by the true depth, 0.083. The full teacher with its own
PoseNet peaked at 0.186 and then degraded to 0.207 (depth and pose co-adapt); with ``two_view_drop``, 0.134.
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

from geometry.camera import pixel_grid
from geometry.photometric import edge_aware_smoothness, photometric_error
from geometry.two_view import fitted_priors
from geometry.warp import pixels_to_grid, warp_image
from learning.depth_net import Conv3x3, ConvBlock, DepthDecoder, disp_to_depth, init_disparity_bias
from learning.losses import pose_fit_loss, scale_band_loss
from learning.pose_net import PoseNet
from learning.resnet import ResNetEncoder

__all__ = [
    "TeacherLossWeights",
    "FieldDecoder",
    "FlowNet",
    "AppearanceFlowNet",
    "warp_with_flow",
    "flow_occlusion_mask",
    "field_smoothness",
    "appearance_smoothness",
    "AFTeacher",
]

logger = logging.getLogger(__name__)

Stage = Literal["flow", "depth"]
POSE_SOURCES = ("posenet", "two_view", "two_view_drop")
_SIZE_MULTIPLE = 32  # five stride-2 encoder stages; the decoders' x2 upsampling must land on the skips


@dataclass(frozen=True)
class TeacherLossWeights:
    """AF-SfMLearner's defaults (options.py): position_smoothness, transform_constraint, transform_smoothness,
    disparity_smoothness."""

    flow_smoothness: float = 1e-3
    transform_constraint: float = 0.01
    transform_smoothness: float = 0.01
    disparity_smoothness: float = 1e-4
    # Not in AF-SfMLearner: the gauge term of learning.losses.scale_band_loss (0 = off). Without it, a cpu
    # run with frame steps up to 3 saturated at max_depth (300 mm) everywhere within 300 depth steps.
    scale_band: float = 0.1
    scale_band_mm: tuple[float, float] = (20.0, 80.0)
    # Not in AF-SfMLearner: with pose_source "two_view*", pull of the PoseNet toward the fitted classical pose.
    pose_fit: float = 1.0


class FieldDecoder(nn.Module):
    """Monodepth2-style skip decoder that outputs a dense field per scale (optical flow or a brightness
    residual).

    ``forward(features)`` with the 5 encoder maps -> ``{s: B,C,H/2^s,W/2^s}`` for ``s`` in ``scales``. The
    output convs start with N(0, ``init_std``) weights and zero bias, so the field starts near zero (no flow,
    no correction) as in AF-SfMLearner's position decoder; ``activation`` "tanh" bounds a brightness
    residual.
    """

    num_ch_dec = (16, 32, 64, 128, 256)

    def __init__(
        self,
        num_ch_enc: tuple[int, ...],
        num_output_channels: int,
        scales: tuple[int, ...] = (0, 1, 2, 3),
        activation: Literal["none", "tanh"] = "none",
        init_std: float = 1e-5,
    ):
        super().__init__()
        if len(num_ch_enc) != 5:
            raise ValueError(f"num_ch_enc must list 5 encoder stages, got {num_ch_enc}")
        if not scales or any(s not in range(4) for s in scales):
            raise ValueError(f"scales must be a non-empty subset of 0..3, got {scales}")
        if activation not in ("none", "tanh"):
            raise ValueError(f"activation must be 'none' or 'tanh', got {activation!r}")
        self.scales = tuple(sorted(scales))
        self.activation = activation
        convs: dict[str, nn.Module] = {}
        for i in range(4, -1, -1):
            ch_in = num_ch_enc[-1] if i == 4 else self.num_ch_dec[i + 1]
            convs[f"upconv_{i}_0"] = ConvBlock(ch_in, self.num_ch_dec[i])
            ch_in = self.num_ch_dec[i] + (num_ch_enc[i - 1] if i > 0 else 0)
            convs[f"upconv_{i}_1"] = ConvBlock(ch_in, self.num_ch_dec[i])
        for s in self.scales:
            head = Conv3x3(self.num_ch_dec[s], num_output_channels)
            nn.init.normal_(head.conv.weight, std=init_std)
            nn.init.zeros_(head.conv.bias)
            convs[f"out_{s}"] = head
        self.convs = nn.ModuleDict(convs)

    def forward(self, features: list[torch.Tensor]) -> dict[int, torch.Tensor]:
        if len(features) != 5:
            raise ValueError(f"expected 5 encoder feature maps, got {len(features)}")
        outputs: dict[int, torch.Tensor] = {}
        x = features[-1]
        for i in range(4, -1, -1):
            x = F.interpolate(self.convs[f"upconv_{i}_0"](x), scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], dim=1)
            x = self.convs[f"upconv_{i}_1"](x)
            if i in self.scales:
                out = self.convs[f"out_{i}"](x)
                outputs[i] = torch.tanh(out) if self.activation == "tanh" else out
        return outputs


def _check_pair(a: torch.Tensor, b: torch.Tensor, names: str) -> None:
    if a.ndim != 4 or a.shape[1] != 3 or a.shape != b.shape:
        raise ValueError(f"{names} must both be B,3,H,W, got {tuple(a.shape)} and {tuple(b.shape)}")


class FlowNet(nn.Module):
    """Optical flow from two stacked frames (AF-SfMLearner's position encoder + decoder).

    ``forward(reference, other)`` (``B,3,H,W`` each) -> ``{s: B,2,H/2^s,W/2^s}``: (dx, dy) displacements in
    full-resolution pixels, reference pixel p <-> ``other`` pixel p + flow(p). Use :meth:`full_resolution`
    for the fields upsampled to H,W.
    """

    def __init__(self, scales: tuple[int, ...] = (0, 1, 2, 3), pretrained_path: str | Path | None = None):
        super().__init__()
        self.encoder = ResNetEncoder(num_input_images=2, pretrained_path=pretrained_path)
        self.decoder = FieldDecoder(self.encoder.num_ch_enc, 2, scales, activation="none", init_std=1e-5)

    def forward(self, reference: torch.Tensor, other: torch.Tensor) -> dict[int, torch.Tensor]:
        _check_pair(reference, other, "reference and other")
        return self.decoder(self.encoder(torch.cat([reference, other], dim=1)))

    @staticmethod
    def full_resolution(fields: dict[int, torch.Tensor], size: tuple[int, int]) -> dict[int, torch.Tensor]:
        """Bilinearly upsample every scale's field to ``size`` (values are already full-resolution pixels)."""
        return {s: _upsample(f, size) for s, f in fields.items()}


class AppearanceFlowNet(nn.Module):
    """Appearance flow (AF-SfMLearner's transform network): a brightness residual in [-1, 1] per pixel.

    ``forward(registered, target)`` (``B,3,H,W``: the source registered onto the target by optical flow, and
    the target) -> ``{s: B,3,H/2^s,W/2^s}``, the correction that makes the target look lit like the source.
    """

    def __init__(self, scales: tuple[int, ...] = (0, 1, 2, 3), pretrained_path: str | Path | None = None):
        super().__init__()
        self.encoder = ResNetEncoder(num_input_images=2, pretrained_path=pretrained_path)
        self.decoder = FieldDecoder(self.encoder.num_ch_enc, 3, scales, activation="tanh", init_std=1e-5)

    def forward(self, registered: torch.Tensor, target: torch.Tensor) -> dict[int, torch.Tensor]:
        _check_pair(registered, target, "registered and target")
        return self.decoder(self.encoder(torch.cat([registered, target], dim=1)))


def _upsample(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def _area(image: torch.Tensor, size: torch.Size) -> torch.Tensor:
    return image if image.shape[-2:] == size else F.interpolate(image, size=size, mode="area")


def warp_with_flow(image: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Sample ``image`` ``B,C,H,W`` at p + flow(p) (``flow`` ``B,2,H,W`` in pixels): the image registered onto
    the flow's reference frame. Bilinear, border padding, ``align_corners=True``."""
    if (
        flow.ndim != 4
        or flow.shape[1] != 2
        or flow.shape[0] != image.shape[0]
        or flow.shape[-2:] != image.shape[-2:]
    ):
        raise ValueError(f"flow must be B,2,H,W matching image {tuple(image.shape)}, got {tuple(flow.shape)}")
    H, W = image.shape[-2:]
    pix = pixel_grid(H, W, device=flow.device, dtype=flow.dtype).unsqueeze(0) + flow.permute(0, 2, 3, 1)
    grid = pixels_to_grid(pix, H, W).to(image.dtype)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)


def flow_occlusion_mask(flow_backward: torch.Tensor, threshold: float = 0.95) -> torch.Tensor:
    """Occlusion mask from forward splatting of the backward flow (AF-SfMLearner's ``occu_mask_backward``).

    ``flow_backward`` ``B,2,H,W``: source pixel q lands at q + flow(q) in the target. Every source pixel
    splats unit weight bilinearly onto its four target neighbours; a target pixel that collects more than
    ``threshold`` is visible in the source. Returns ``B,1,H,W`` float (1 = unoccluded), without gradient.
    """
    if flow_backward.ndim != 4 or flow_backward.shape[1] != 2:
        raise ValueError(f"flow_backward must be B,2,H,W, got {tuple(flow_backward.shape)}")
    flow = flow_backward.detach()
    B, _, H, W = flow.shape
    pos = pixel_grid(H, W, device=flow.device, dtype=flow.dtype).unsqueeze(0) + flow.permute(0, 2, 3, 1)
    x, y = pos[..., 0].reshape(B, -1), pos[..., 1].reshape(B, -1)
    x0, y0 = torch.floor(x), torch.floor(y)
    collected = flow.new_zeros(B, H * W)
    for dx in (0.0, 1.0):
        for dy in (0.0, 1.0):
            xi, yi = x0 + dx, y0 + dy
            weight = (1 - (x - xi).abs()) * (1 - (y - yi).abs())
            inside = (xi >= 0) & (xi <= W - 1) & (yi >= 0) & (yi <= H - 1)
            index = (yi.clamp(0, H - 1) * W + xi.clamp(0, W - 1)).long()
            collected.scatter_add_(1, index, weight * inside.to(weight.dtype))
    return (collected.view(B, 1, H, W) > threshold).to(flow.dtype)


def field_smoothness(field: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware first-order smoothness of a signed field ``B,C,h,w`` (flow), not mean-normalised; the image
    ``B,3,H,W`` is area-resized to the field's size. Returns a scalar."""
    if image.shape[-2:] != field.shape[-2:]:
        image = F.interpolate(image, size=field.shape[-2:], mode="area")
    grad_fx = (field[..., :, :-1] - field[..., :, 1:]).abs()
    grad_fy = (field[..., :-1, :] - field[..., 1:, :]).abs()
    grad_ix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    grad_iy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (grad_fx * torch.exp(-grad_ix)).mean() + (grad_fy * torch.exp(-grad_iy)).mean()


def appearance_smoothness(
    residual: torch.Tensor, target: torch.Tensor, registered: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Smoothness of the brightness residual ``B,3,H,W``, relaxed where the target-registration difference has
    edges (AF-SfMLearner's ``get_smooth_bright``), averaged over the unoccluded ``mask`` ``B,1,H,W``."""
    diff = target - registered
    grad_rx = (residual[..., :, :-1] - residual[..., :, 1:]).abs().mean(1, keepdim=True)
    grad_ry = (residual[..., :-1, :] - residual[..., 1:, :]).abs().mean(1, keepdim=True)
    grad_dx = (diff[..., :, :-1] - diff[..., :, 1:]).abs().mean(1, keepdim=True)
    grad_dy = (diff[..., :-1, :] - diff[..., 1:, :]).abs().mean(1, keepdim=True)
    mask_x, mask_y = mask[..., :, :-1], mask[..., :-1, :]
    smooth_x = (grad_rx * torch.exp(-grad_dx) * mask_x).sum() / mask_x.sum().clamp(min=1.0)
    smooth_y = (grad_ry * torch.exp(-grad_dy) * mask_y).sum() / mask_y.sum().clamp(min=1.0)
    return smooth_x + smooth_y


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
        pose_source: "posenet" (AF-SfMLearner), "two_view" or "two_view_drop" (see the module docstring; the
            depth stage then needs the ``prior`` of :meth:`teacher_losses`).
    """

    def __init__(
        self,
        scales: tuple[int, ...] = (0, 1, 2, 3),
        min_depth: float = 1.0,
        max_depth: float = 300.0,
        translation_scale: float = 100.0,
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
        self.depth_decoder = DepthDecoder(self.depth_encoder.num_ch_enc, scales=self.scales)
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
        outputs = self.depth_decoder(self.depth_encoder(image))
        for s in self.scales:
            outputs[("depth", s)] = disp_to_depth(
                _upsample(outputs[("disp", s)], (H, W)), self.min_depth, self.max_depth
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
            backward_flow = _upsample(self.flow_net(source, target)[self.scales[0]], size)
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
                ``B,V,N`` (:class:`hybrid.data.samples.TripletDataset` with ``pose_prior=True``).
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

    @staticmethod
    def _refine(target: torch.Tensor, residual: torch.Tensor, occlusion: torch.Tensor) -> torch.Tensor:
        """Brightness-corrected target: the residual applies only where the target is unoccluded."""
        return (target + _upsample(residual, tuple(target.shape[-2:])) * occlusion).clamp(0.0, 1.0)

    def _flow_stage_losses(
        self, target: torch.Tensor, sources: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        w = self.loss_weights
        V = sources.shape[1]
        registration = target.new_zeros(())
        smoothness = target.new_zeros(())
        for v in range(V):
            source = sources[:, v]
            native, flows, occlusion = self._flow_and_occlusion(target, source, mask)
            registered = {s: warp_with_flow(source, flows[s]) for s in self.scales}
            with _frozen(self.appearance_net):  # the refined target is the (fixed) goal of the registration
                residuals = self.appearance_net(registered[self.scales[0]], target)
            for s in self.scales:
                refined = self._refine(target, residuals[s], occlusion)
                registration = registration + _masked_mean(
                    photometric_error(registered[s], refined), occlusion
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
            keys = ("pose_prior", "pose_prior_valid", "pose_prior_points", "pose_prior_weights")
            fitted, trusted = fitted_priors(outputs[("depth", self.scales[0])], *(prior[k] for k in keys), K)
        for v in range(V):
            source = sources[:, v]
            with _frozen(self.flow_net):
                _, flows, occlusion = self._flow_and_occlusion(target, source, mask)
                registered = warp_with_flow(source, flows[self.scales[0]])
            src_from_tgt = self.pose_net.src_from_tgt(target, source, is_later[v])
            pair_weight = torch.ones_like(occlusion)
            if use_prior:
                predicted.append(src_from_tgt)
                src_from_tgt = torch.where(trusted[:, v, None, None], fitted[:, v], src_from_tgt)
                if self.pose_source == "two_view_drop":
                    pair_weight = trusted[:, v].to(occlusion.dtype).view(-1, 1, 1, 1).expand_as(occlusion)
            residuals = self.appearance_net(registered, target)
            for s in self.scales:
                warped, _ = warp_image(source, outputs[("depth", s)], src_from_tgt, K)
                residual = _upsample(residuals[s], tuple(target.shape[-2:]))
                refined = self._refine(target, residual, occlusion)
                reprojection = photometric_error(warped, refined)
                # Monodepth2's auto-mask: drop pixels that the unwarped source already explains better
                # (paused camera, texture moving with it); otherwise depth collapses to infinity there.
                automask = (reprojection < photometric_error(source, refined)).to(occlusion.dtype).detach()
                terms["reprojection"] = terms["reprojection"] + _masked_mean(
                    reprojection, occlusion * automask * pair_weight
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
