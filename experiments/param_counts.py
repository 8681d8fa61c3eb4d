"""Print parameter counts of the project's networks (ResNet-18, encoders, DepthNet, PoseNet, teacher).

Usage: ``python -m experiments.param_counts``. Reference: torchvision's resnet18 has 11,689,512 parameters
(11,176,512 without its 1000-class fc).
"""

from __future__ import annotations

import torch

from learning.depth_net import DepthNet
from learning.pose_net import PoseNet
from learning.resnet import ResNetEncoder, resnet18
from learning.teacher import AFTeacher


def count(module: torch.nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (optionally only those with requires_grad)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def main(argv: list[str] | None = None) -> dict[str, int]:
    depth_net = DepthNet()
    pose_net = PoseNet()
    rows: list[tuple[str, torch.nn.Module]] = [
        ("ResNet-18 (with fc, torchvision: 11,689,512)", resnet18()),
        ("ResNet-18 encoder (no fc)", ResNetEncoder()),
        ("ResNet-18 encoder, 2 stacked frames", ResNetEncoder(num_input_images=2)),
        ("DepthNet", depth_net),
        ("  feature extractor (conv1..layer1)", depth_net.feature_extractor),
        ("  cost-volume reduce conv", depth_net.reduce_conv),
        (
            "  encoder tail (layer2..layer4)",
            torch.nn.ModuleList([depth_net.layer2, depth_net.layer3, depth_net.layer4]),
        ),
        ("  depth decoder", depth_net.decoder),
        ("PoseNet", pose_net),
        ("  pose decoder", pose_net.decoder),
    ]
    teacher = AFTeacher()
    rows.append(("AFTeacher (all branches)", teacher))
    rows += [(f"  {name}", child) for name, child in teacher.named_children()]
    width = max(len(name) for name, _ in rows)
    counts = {}
    for name, module in rows:
        counts[name.strip()] = count(module)
        print(f"{name:<{width}}  {count(module):>12,}")
    return counts


if __name__ == "__main__":
    main()
