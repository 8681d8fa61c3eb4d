"""Building blocks shared by the networks: Monodepth2's padded 3x3 convolution, its conv-ELU unit, and the
one skip decoder that DepthNet, the teacher's depth branch and its flow and appearance branches use."""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Conv3x3", "ConvBlock", "SkipDecoder", "upsample_to"]


class Conv3x3(nn.Module):
    """3x3 convolution with reflection padding (Monodepth2); replicate padding on 1-pixel maps (32-pixel input)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mode = "reflect" if min(x.shape[-2:]) > 1 else "replicate"
        return self.conv(F.pad(x, (1, 1, 1, 1), mode=mode))


class ConvBlock(nn.Module):
    """Conv3x3 followed by ELU (Monodepth2's decoder unit)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = Conv3x3(in_channels, out_channels)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.nonlin(self.conv(x))


def upsample_to(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of ``B,C,h,w`` to ``size`` (H, W); returns ``x`` itself when it already has that size."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


Activation = Literal["sigmoid", "tanh", "none"]


class SkipDecoder(nn.Module):
    """Monodepth2 / ManyDepth decoder with skip connections and one output head per scale.

    ``forward(features)`` with the 5 encoder maps at 1/2 .. 1/32 -> ``({s: B,C,H/2^s,W/2^s}, penultimate)``:
    the heads' outputs (after ``activation``) for ``s`` in ``scales``, and the scale-0 decoder map ``B,16,H,W``
    that feeds the last head (the learnable patchmatch reads it).

    Heads are named ``convs.{head_name}_{s}`` ("dispconv" for depth, as Monodepth2's parameter names; "out"
    for the teacher's flow and appearance fields). ``init_std`` (optional) starts the heads with N(0, std)
    weights and zero bias, so a field starts near zero (no flow, no correction) as in AF-SfMLearner.
    """

    num_ch_dec = (16, 32, 64, 128, 256)

    def __init__(
        self,
        num_ch_enc: tuple[int, ...] = (64, 64, 128, 256, 512),
        num_output_channels: int = 1,
        scales: tuple[int, ...] = (0, 1, 2, 3),
        activation: Activation = "sigmoid",
        head_name: str = "dispconv",
        init_std: float | None = None,
        use_skips: bool = True,
    ):
        super().__init__()
        if len(num_ch_enc) != 5:
            raise ValueError(f"num_ch_enc must list 5 encoder stages, got {num_ch_enc}")
        if not scales or any(s not in range(4) for s in scales):
            raise ValueError(f"scales must be a non-empty subset of 0..3, got {scales}")
        if activation not in ("sigmoid", "tanh", "none"):
            raise ValueError(f"activation must be 'sigmoid', 'tanh' or 'none', got {activation!r}")
        self.num_ch_enc = tuple(num_ch_enc)
        self.scales = tuple(sorted(scales))
        self.activation = activation
        self.head_name = head_name
        self.use_skips = use_skips
        convs: dict[str, nn.Module] = {}
        for i in range(4, -1, -1):
            ch_in = self.num_ch_enc[-1] if i == 4 else self.num_ch_dec[i + 1]
            convs[f"upconv_{i}_0"] = ConvBlock(ch_in, self.num_ch_dec[i])
            ch_in = self.num_ch_dec[i] + (self.num_ch_enc[i - 1] if use_skips and i > 0 else 0)
            convs[f"upconv_{i}_1"] = ConvBlock(ch_in, self.num_ch_dec[i])
        for s in self.scales:
            head = Conv3x3(self.num_ch_dec[s], num_output_channels)
            if init_std is not None:
                nn.init.normal_(head.conv.weight, std=init_std)
                nn.init.zeros_(head.conv.bias)
            convs[f"{head_name}_{s}"] = head
        self.convs = nn.ModuleDict(convs)

    def heads(self) -> dict[int, Conv3x3]:
        """The output convolution of each scale."""
        return {s: self.convs[f"{self.head_name}_{s}"] for s in self.scales}

    def forward(self, features: list[torch.Tensor]) -> tuple[dict[int, torch.Tensor], torch.Tensor]:
        if len(features) != 5:
            raise ValueError(f"expected 5 encoder feature maps, got {len(features)}")
        outputs: dict[int, torch.Tensor] = {}
        x = features[-1]
        for i in range(4, -1, -1):
            x = F.interpolate(self.convs[f"upconv_{i}_0"](x), scale_factor=2, mode="nearest")
            if self.use_skips and i > 0:
                x = torch.cat([x, features[i - 1]], dim=1)
            x = self.convs[f"upconv_{i}_1"](x)
            if i in self.scales:
                out = self.convs[f"{self.head_name}_{i}"](x)
                if self.activation == "sigmoid":
                    out = torch.sigmoid(out)
                elif self.activation == "tanh":
                    out = torch.tanh(out)
                outputs[i] = out
        return outputs, x
