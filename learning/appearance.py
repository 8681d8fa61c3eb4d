"""Appearance simulator for self-teaching (paper Sec. "Self-teaching").

Random gamma correction, colour jitter and random masking, built from ``kornia.augmentation``. The
simulated frames build the second cost volume; the self-teaching loss compares the depth from them with the
depth from the original frames, restricted to the unoccluded mask R.

Choices the paper leaves open (decided here):

- Masking touches only the TARGET frame (the paper: "randomly crop some portions on target frame"); the
  masked rectangles are filled with ``mask_value`` and R is 1 where the target was left alone. Sources are
  never masked, so R is exactly the region where the target still shows the scene.
- Gamma and colour jitter are drawn independently for every frame by default (``frame_mode="independent"``):
  the paper's purpose is immunity to *inter-frame* brightness fluctuations in the cost volume, and a change
  shared by all frames would leave feature matching almost untouched. ``frame_mode="shared"`` applies one
  draw to the target and all sources of a sample (a global illumination change; different across samples).
- Reproducibility: kornia samples from torch's global RNG, so ``torch.manual_seed`` fixes the result; passing
  ``seed=`` to :meth:`AppearanceSimulator.forward` draws from a forked RNG seeded with it and leaves the
  global RNG state untouched.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Literal

import kornia.augmentation as KA
import torch
from torch import nn

__all__ = ["AppearanceSimulator"]

logger = logging.getLogger(__name__)

FrameMode = Literal["independent", "shared"]


class AppearanceSimulator(nn.Module):
    """Simulate brightness fluctuations and occlusions on a target frame and its source frames.

    Args:
        gamma: range of the gamma exponent (kornia ``RandomGamma``; < 1 brightens, > 1 darkens).
        gain: range of the multiplicative gain of the gamma curve.
        brightness, contrast, saturation, hue: colour jitter strengths (kornia ``ColorJitter``, torchvision
            semantics: a factor drawn from [1 - s, 1 + s], hue shift from [-hue, hue]).
        p_gamma, p_jitter: probability per frame (or per sample in shared mode) of each photometric step.
        mask_scale: range of the area fraction of each masked rectangle (kornia ``RandomErasing``).
        mask_ratio: range of the aspect ratio of each rectangle.
        num_masks: number of independent rectangles tried per target.
        p_mask: probability of each rectangle.
        mask_value: fill value of the masked pixels.
        frame_mode: "independent" (own draw per frame) or "shared" (one draw per sample for all its frames).
    """

    def __init__(
        self,
        gamma: tuple[float, float] = (0.6, 1.6),
        gain: tuple[float, float] = (0.8, 1.2),
        brightness: float = 0.3,
        contrast: float = 0.3,
        saturation: float = 0.3,
        hue: float = 0.05,
        p_gamma: float = 0.8,
        p_jitter: float = 0.8,
        mask_scale: tuple[float, float] = (0.02, 0.15),
        mask_ratio: tuple[float, float] = (0.3, 3.3),
        num_masks: int = 2,
        p_mask: float = 0.5,
        mask_value: float = 0.0,
        frame_mode: FrameMode = "independent",
    ):
        super().__init__()
        if frame_mode not in ("independent", "shared"):
            raise ValueError(f"frame_mode must be 'independent' or 'shared', got {frame_mode!r}")
        if num_masks < 0:
            raise ValueError(f"num_masks must be >= 0, got {num_masks}")
        if not 0.0 <= mask_value <= 1.0:
            raise ValueError(f"mask_value must lie in [0, 1], got {mask_value}")
        self.frame_mode = frame_mode
        same = frame_mode == "shared"
        self.gamma = KA.RandomGamma(gamma=gamma, gain=gain, p=p_gamma, same_on_batch=same)
        self.jitter = KA.ColorJitter(brightness, contrast, saturation, hue, p=p_jitter, same_on_batch=same)
        self.erasers = nn.ModuleList(
            KA.RandomErasing(scale=mask_scale, ratio=mask_ratio, value=mask_value, p=p_mask)
            for _ in range(num_masks)
        )

    def _photometric(self, frames: torch.Tensor) -> torch.Tensor:
        return self.jitter(self.gamma(frames)).clamp(0.0, 1.0)

    def _mask_target(self, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, _, H, W = target.shape
        unoccluded = target.new_ones(B, 1, H, W)
        for eraser in self.erasers:
            target = eraser(target)
            # Same rectangles on a field of ones: 0 exactly where this eraser filled the target.
            unoccluded = eraser(unoccluded, params=eraser._params)
        return target, (unoccluded > 0.5).to(target.dtype)

    def forward(
        self, target: torch.Tensor, sources: torch.Tensor, seed: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Transform the frames of one training sample batch.

        Args:
            target: ``B,3,H,W`` in [0, 1].
            sources: ``B,V,3,H,W`` in [0, 1] (V >= 0).
            seed: if given, draw from a forked RNG seeded with it (the global RNG is left as it was).
        Returns:
            target_aug ``B,3,H,W``, sources_aug ``B,V,3,H,W`` (both in [0, 1]) and the unoccluded mask R
            ``B,1,H,W`` (float 1 = target pixel not masked, 0 = masked).
        """
        if target.ndim != 4 or target.shape[1] != 3:
            raise ValueError(f"target must be B,3,H,W, got {tuple(target.shape)}")
        if sources.ndim != 5 or sources.shape[0] != target.shape[0] or sources.shape[2:] != target.shape[1:]:
            raise ValueError(
                f"sources must be B,V,3,H,W matching target {tuple(target.shape)}, got {tuple(sources.shape)}"
            )
        devices = [target.device] if target.device.type == "cuda" else []
        rng = torch.random.fork_rng(devices=devices) if seed is not None else contextlib.nullcontext()
        with rng:
            if seed is not None:
                torch.manual_seed(seed)
            return self._simulate(target, sources)

    def _simulate(
        self, target: torch.Tensor, sources: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        B, V, C, H, W = sources.shape
        frames = torch.cat([target.unsqueeze(1), sources], dim=1)  # B,1+V,3,H,W
        if self.frame_mode == "independent":
            frames = self._photometric(frames.reshape(B * (1 + V), C, H, W)).reshape(B, 1 + V, C, H, W)
        else:
            # same_on_batch=True makes one draw per call, so one call per sample covers all its frames.
            frames = torch.stack([self._photometric(frames[b]) for b in range(B)])
        target_aug, unoccluded = self._mask_target(frames[:, 0])
        return target_aug, frames[:, 1:], unoccluded
