"""Optical flow and appearance flow (AF-SfMLearner's "position" and "transform" networks) and the flow
operations the teacher's losses use: registration by flow, occlusion by forward splatting, smoothness.

- ``FlowNet(reference, other)[s]`` is ``B,2,H/2^s,W/2^s`` (dx, dy) in full-resolution pixels: reference pixel
  p corresponds to pixel p + flow(p) of ``other``. The backward flow (source -> target) gives the occlusion
  mask: target pixels that no source pixel lands on (forward splatting) are occluded in that source.
- ``AppearanceFlowNet(registered, target)[s]``: flow-registered source and target -> a brightness residual
  ``B,3`` (tanh) that corrects the target where it is unoccluded.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from geometry.camera import pixel_grid
from geometry.warp import pixels_to_grid
from learning.layers import SkipDecoder, upsample_to
from learning.resnet import ResNetEncoder

__all__ = [
    "FlowNet",
    "AppearanceFlowNet",
    "warp_with_flow",
    "flow_occlusion_mask",
    "field_smoothness",
    "appearance_smoothness",
]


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
        self.decoder = SkipDecoder(
            self.encoder.num_ch_enc, 2, scales, activation="none", head_name="out", init_std=1e-5
        )

    def forward(self, reference: torch.Tensor, other: torch.Tensor) -> dict[int, torch.Tensor]:
        _check_pair(reference, other, "reference and other")
        return self.decoder(self.encoder(torch.cat([reference, other], dim=1)))[0]

    @staticmethod
    def full_resolution(fields: dict[int, torch.Tensor], size: tuple[int, int]) -> dict[int, torch.Tensor]:
        """Bilinearly upsample every scale's field to ``size`` (values are already full-resolution pixels)."""
        return {s: upsample_to(f, size) for s, f in fields.items()}


class AppearanceFlowNet(nn.Module):
    """Appearance flow (AF-SfMLearner's transform network): a brightness residual in [-1, 1] per pixel.

    ``forward(registered, target)`` (``B,3,H,W``: the source registered onto the target by optical flow, and
    the target) -> ``{s: B,3,H/2^s,W/2^s}``, the correction that makes the target look lit like the source.
    """

    def __init__(self, scales: tuple[int, ...] = (0, 1, 2, 3), pretrained_path: str | Path | None = None):
        super().__init__()
        self.encoder = ResNetEncoder(num_input_images=2, pretrained_path=pretrained_path)
        self.decoder = SkipDecoder(
            self.encoder.num_ch_enc, 3, scales, activation="tanh", head_name="out", init_std=1e-5
        )

    def forward(self, registered: torch.Tensor, target: torch.Tensor) -> dict[int, torch.Tensor]:
        _check_pair(registered, target, "registered and target")
        return self.decoder(self.encoder(torch.cat([registered, target], dim=1)))[0]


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
