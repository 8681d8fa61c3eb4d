"""How a full input frame maps to the network input (crop to the field of view, resize, K alongside) and
the network's depth back to the full frame."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geometry.camera import crop_intrinsics, resize_depth, resize_intrinsics
from hybrid.data.sequence import Sequence
from hybrid.errors import ReconstructionError

__all__ = ["FramePlan", "plan_frames", "frame_names"]


@dataclass(frozen=True)
class FramePlan:
    """How a full input frame maps to the network input, and the network's depth back to the full frame.

    Attributes:
        full_hw: (H, W) of the input frames; crop: (x0, y0, w, h) window of the full frame that the network
        sees (the mask's bounding box, or the whole frame); net_hw: network input (H, W); K_full / K_net: 3x3
        intrinsics of the full frames and of the network input; mask: ``H,W`` bool field of view of the full
        frames or None.
    """

    full_hw: tuple[int, int]
    crop: tuple[int, int, int, int]
    net_hw: tuple[int, int]
    K_full: np.ndarray
    K_net: np.ndarray
    mask: np.ndarray | None
    net_sequence: Sequence = field(repr=False)

    def network_image(self, i: int) -> np.ndarray:
        """Frame i as the network sees it: RGB uint8 ``net_h, net_w, 3``."""
        return self.net_sequence.image(i)

    def depth_to_full(self, depth_net: np.ndarray) -> np.ndarray:
        """Network depth ``net_h, net_w`` -> float32 ``H,W`` of the full frame (0 outside the crop / mask).

        Resized as inverse depth (``geometry.camera.resize_depth``), with the pixel-centre convention
        that K follows, so a pixel keeps its ray.
        """
        depth_net = np.asarray(depth_net, dtype=np.float32)
        if depth_net.shape != self.net_hw:
            raise ValueError(f"network depth must be {self.net_hw}, got {depth_net.shape}")
        x0, y0, w, h = self.crop
        out = np.zeros(self.full_hw, np.float32)
        out[y0 : y0 + h, x0 : x0 + w] = resize_depth(depth_net, (h, w))
        if self.mask is not None:
            out[~self.mask] = 0.0
        return out


def plan_frames(seq: Sequence, width: int, height: int) -> FramePlan:
    """Crop to the mask's bounding box (when masked), resize to ``width`` x ``height``; needs K."""
    K = seq.require_K()
    if width % 32 or height % 32 or width <= 0 or height <= 0:
        raise ReconstructionError(
            f"network input size must be positive multiples of 32, got {width}x{height}"
        )
    H, W = seq.size
    if seq.mask is not None and not seq.mask.all():
        cropped = seq.cropped_to_mask()  # the crop training uses too (hybrid.data.samples.TripletDataset)
        crop = cropped.ops[-1].x0, cropped.ops[-1].y0, cropped.size[1], cropped.size[0]
    else:
        crop = (0, 0, W, H)
        cropped = seq
    net = cropped.resized(width, height)
    K_net = resize_intrinsics(crop_intrinsics(K, crop[0], crop[1]), (crop[3], crop[2]), (height, width))
    return FramePlan((H, W), crop, (height, width), np.asarray(K, float), K_net, seq.mask, net)


def frame_names(seq: Sequence) -> list[str]:
    """Image names for the COLMAP model: the frames' file names, or ``000000.png ...`` for videos/arrays."""
    if isinstance(seq.images, list):
        names = [Path(p).name for p in seq.images]
        if len(set(names)) == len(names):
            return names
    return [f"{i:06d}.png" for i in range(len(seq))]
