"""Monodepth2's pose network: ResNet-18 on two stacked frames (6 channels) and a small conv decoder.

Frame order: the network always sees the pair in temporal order, ``forward(earlier, later)``, and returns
``later_from_earlier`` (maps points in the earlier camera to the later camera). For a target frame t,
``src_from_tgt(t, t+1, src_is_later=True)`` is that output directly and ``src_from_tgt(t, t-1, False)`` is the
inverse of ``forward(t-1, t)`` (Monodepth2's ``invert=frame_id < 0``). Hence the estimates of one frame pair
used in both directions are exact inverses of each other by construction.

Output scaling: Monodepth2 multiplies the raw decoder output by 0.01 (rotation in radians, translation in the
scene's unit). Rotations of endoscopes are a few hundredths of a radian per frame, so 0.01 suits them. Scenes
here are in millimetres with motions of a few mm per frame; with 0.01 the raw translation would have to reach
hundreds, which slows learning badly. ``translation_scale`` (default 100) multiplies the translation on top,
so one unit of raw output is 1 mm. (The monocular scale is free, this only keeps it within easy reach.)
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn

from geometry.camera import inverse_se3, pose_from_axis_angle
from learning.resnet import ResNetEncoder

__all__ = ["PoseDecoder", "PoseNet", "POSE_OUTPUT_SCALE"]

POSE_OUTPUT_SCALE = 0.01  # Monodepth2's scaling of the raw decoder output


class PoseDecoder(nn.Module):
    """Monodepth2's pose decoder for one frame pair: 1x1 squeeze, two 3x3 convs, 1x1 to 6, spatial mean.

    ``forward(features B,512,h,w) -> (axis_angle B,3 in rad, translation B,3 in mm)``.
    """

    def __init__(self, num_ch_in: int = 512, translation_scale: float = 100.0):
        super().__init__()
        self.translation_scale = float(translation_scale)
        self.squeeze = nn.Conv2d(num_ch_in, 256, kernel_size=1)
        self.pose_0 = nn.Conv2d(256, 256, kernel_size=3, padding=1)
        self.pose_1 = nn.Conv2d(256, 256, kernel_size=3, padding=1)
        self.pose_2 = nn.Conv2d(256, 6, kernel_size=1)
        self.relu = nn.ReLU()

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.relu(self.squeeze(features))
        x = self.relu(self.pose_0(x))
        x = self.relu(self.pose_1(x))
        out = POSE_OUTPUT_SCALE * self.pose_2(x).mean(dim=(2, 3))
        return out[:, :3], out[:, 3:] * self.translation_scale


class PoseNet(nn.Module):
    """Relative camera motion between two frames (see the module docstring for the conventions).

    Args:
        pretrained_path: optional local torchvision ResNet-18 ``.pth``; conv1 is replicated over the two frames
            and halved. Default random init.
        translation_scale: mm per unit of (0.01-scaled) raw translation output; default 100 (1 mm per unit).
    """

    def __init__(self, pretrained_path: str | Path | None = None, translation_scale: float = 100.0):
        super().__init__()
        self.encoder = ResNetEncoder(num_input_images=2, pretrained_path=pretrained_path)
        self.decoder = PoseDecoder(self.encoder.num_ch_enc[-1], translation_scale=translation_scale)

    def axis_angle_translation(
        self, earlier: torch.Tensor, later: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw motion parameters of ``later_from_earlier``: axis-angle ``B,3`` (rad) and translation ``B,3`` (mm)."""
        if earlier.ndim != 4 or earlier.shape[1] != 3 or earlier.shape != later.shape:
            raise ValueError(
                f"earlier and later must both be B,3,H,W, got {tuple(earlier.shape)} and {tuple(later.shape)}"
            )
        features = self.encoder(torch.cat([earlier, later], dim=1))
        return self.decoder(features[-1])

    def forward(self, earlier: torch.Tensor, later: torch.Tensor) -> torch.Tensor:
        """``earlier, later: B,3,H,W`` in [0, 1] (temporal order) -> ``later_from_earlier`` ``B,4,4``."""
        axis_angle, translation = self.axis_angle_translation(earlier, later)
        return pose_from_axis_angle(axis_angle, translation)

    def src_from_tgt(
        self, tgt: torch.Tensor, src: torch.Tensor, src_is_later: bool | torch.Tensor
    ) -> torch.Tensor:
        """Pose ``B,4,4`` mapping target-camera points to the source camera.

        ``src_is_later``: whether the source frame comes after the target (a bool, or a ``B`` bool tensor for a
        batch that mixes both). The pair is fed in temporal order and the result inverted when the source is
        earlier, so ``src_from_tgt(a, b, True)`` and ``src_from_tgt(b, a, False)`` are exact inverses.
        """
        if isinstance(src_is_later, bool):
            if src_is_later:
                return self(tgt, src)
            return inverse_se3(self(src, tgt))
        flag = src_is_later.to(device=tgt.device, dtype=torch.bool)
        if flag.shape != (tgt.shape[0],):
            raise ValueError(
                f"src_is_later must be a bool or a B = {tgt.shape[0]} tensor, got {tuple(flag.shape)}"
            )
        img_flag = flag.view(-1, 1, 1, 1)
        later_from_earlier = self(torch.where(img_flag, tgt, src), torch.where(img_flag, src, tgt))
        return torch.where(flag.view(-1, 1, 1), later_from_earlier, inverse_se3(later_from_earlier))
