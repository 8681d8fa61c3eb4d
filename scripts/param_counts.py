"""Print parameter counts of the project's networks (ResNet-18, encoders, DepthNet, PoseNet, teacher).

Usage: ``python scripts/param_counts.py``. Reference: torchvision's resnet18 has 11,689,512 parameters
(11,176,512 without its 1000-class fc).
"""

from __future__ import annotations

import importlib
import sys

import torch


def count(module: torch.nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (optionally only those with requires_grad)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def main() -> int:
    from learning.depth_net import DepthNet
    from learning.pose_net import PoseNet
    from learning.resnet import ResNetEncoder, resnet18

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
    try:
        teacher_mod = importlib.import_module("learning.teacher")
        teacher = teacher_mod.AFTeacher()
    except Exception as exc:  # the teacher is optional here: report why it is missing
        print(f"(teacher not counted: {type(exc).__name__}: {exc})", file=sys.stderr)
    else:
        rows.append(("AFTeacher (all branches)", teacher))
        for name, child in teacher.named_children():
            rows.append((f"  {name}", child))
    width = max(len(name) for name, _ in rows)
    for name, module in rows:
        print(f"{name:<{width}}  {count(module):>12,}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
