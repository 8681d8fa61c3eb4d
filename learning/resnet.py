"""ResNet-18 with torchvision-compatible parameter names, and the Monodepth2-style encoder built on it.

torchvision does not import on every machine this project runs on, so the network is written here. Its
module names (``conv1, bn1, relu, maxpool, layer1..layer4`` with blocks ``[i].conv1/bn1/conv2/bn2`` and
``downsample.0/downsample.1``, ``avgpool, fc``) and its initialisation follow torchvision's ``resnet.py``, so
``model.load_state_dict(torch.load("resnet18-f37072fd.pth"))`` works and ImageNet weights can be used from a
local file. A multi-image variant (``num_input_images > 1``, e.g. two stacked frames for the PoseNet) takes
``3 * n`` input channels; its pretrained first convolution is the ImageNet one replicated ``n`` times along the
input channels and divided by ``n`` (Monodepth2), so that ``n`` identical frames give the ImageNet response.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn as nn

__all__ = [
    "conv3x3",
    "conv1x1",
    "BasicBlock",
    "ResNet",
    "resnet18",
    "load_imagenet_weights",
    "normalize_image",
    "ResNetEncoder",
    "IMAGENET_STYLE_MEAN",
    "IMAGENET_STYLE_STD",
]

log = logging.getLogger(__name__)

# Monodepth2 normalises every channel with these instead of the per-channel ImageNet statistics.
IMAGENET_STYLE_MEAN = 0.45
IMAGENET_STYLE_STD = 0.225


def conv3x3(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    """3x3 convolution, padding 1, no bias (torchvision's)."""
    return nn.Conv2d(in_planes, out_planes, kernel_size=3, stride=stride, padding=1, bias=False)


def conv1x1(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    """1x1 convolution, no bias (torchvision's)."""
    return nn.Conv2d(in_planes, out_planes, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 conv-BN layers with an identity (or 1x1 conv-BN ``downsample``) shortcut.

    ``x: B,inplanes,H,W -> B,planes,ceil(H/stride),ceil(W/stride)``.
    """

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = conv3x3(inplanes, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """torchvision's ResNet (BasicBlock variants) with ``3 * num_input_images`` input channels.

    ``forward(x: B,3n,H,W) -> B,num_classes`` logits. Encoders use the stages directly (see ResNetEncoder).
    """

    def __init__(
        self,
        layers: tuple[int, int, int, int] = (2, 2, 2, 2),
        num_classes: int = 1000,
        num_input_images: int = 1,
    ):
        super().__init__()
        if num_input_images < 1:
            raise ValueError(f"num_input_images must be >= 1, got {num_input_images}")
        self.num_input_images = num_input_images
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3 * num_input_images, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(64, layers[0])
        self.layer2 = self._make_layer(128, layers[1], stride=2)
        self.layer3 = self._make_layer(256, layers[2], stride=2)
        self.layer4 = self._make_layer(512, layers[3], stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(512 * BasicBlock.expansion, num_classes)

        # torchvision's initialisation (the fc keeps nn.Linear's default).
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def _make_layer(self, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes * BasicBlock.expansion:
            downsample = nn.Sequential(
                conv1x1(self.inplanes, planes * BasicBlock.expansion, stride),
                nn.BatchNorm2d(planes * BasicBlock.expansion),
            )
        layers = [BasicBlock(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * BasicBlock.expansion
        layers += [BasicBlock(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


def resnet18(num_input_images: int = 1, num_classes: int = 1000) -> ResNet:
    """Randomly initialised ResNet-18 taking ``3 * num_input_images`` channels (11,689,512 parameters at n=1)."""
    return ResNet((2, 2, 2, 2), num_classes=num_classes, num_input_images=num_input_images)


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise FileNotFoundError(f"ImageNet weights file not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt file, pickle with objects, not a torch file at all
        raise ValueError(f"cannot read {path} as a torch state dict: {exc}") from exc
    # Plain torchvision files are the state dict itself; training checkpoints often wrap it.
    if isinstance(obj, Mapping) and not any(isinstance(v, torch.Tensor) for v in obj.values()):
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{path} does not hold a state dict of tensors (got {type(obj).__name__})")
    return {k.removeprefix("module."): v for k, v in obj.items()}


def load_imagenet_weights(model: ResNet, path: str | Path, num_input_images: int = 1) -> None:
    """Load a local torchvision-format ResNet state dict (``.pth``) into ``model`` in place.

    For ``num_input_images > 1`` the file's 3-channel ``conv1.weight`` is replicated ``n`` times along the input
    channels and divided by ``n``. ``fc.*`` is skipped when the model has no fc or its shape differs (another
    number of classes). Raises FileNotFoundError / ValueError naming the file when it is missing, unreadable
    or does not fit the architecture (missing, unexpected or mis-shaped keys).
    """
    path = Path(path)
    state = dict(_read_state_dict(path))
    n = num_input_images
    if "conv1.weight" in state and n > 1:
        w = state["conv1.weight"]
        if w.ndim != 4 or w.shape[1] != 3:
            raise ValueError(f"{path}: conv1.weight has shape {tuple(w.shape)}, expected 64,3,7,7")
        state["conv1.weight"] = torch.cat([w] * n, dim=1) / n

    own = model.state_dict()
    fc_keys = [k for k in state if k.startswith("fc.")]
    if any(k not in own or own[k].shape != state[k].shape for k in fc_keys):
        for k in fc_keys:
            del state[k]
        log.info("%s: fc weights skipped (model has no fc or a different number of classes)", path)
    own_fc = [k for k in own if k.startswith("fc.")]
    missing = [k for k in own if k not in state and k not in own_fc]
    unexpected = [k for k in state if k not in own]
    mismatched = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in state
        if k in own and state[k].shape != own[k].shape
    ]
    if missing or unexpected or mismatched:
        raise ValueError(
            f"{path} does not fit this ResNet (num_input_images={n}): "
            f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}, mismatched {mismatched[:5]}"
        )
    model.load_state_dict(state, strict=False)
    log.info("loaded ImageNet weights from %s (num_input_images=%d)", path, n)


def normalize_image(images: torch.Tensor) -> torch.Tensor:
    """Monodepth2's input normalisation ``(x - 0.45) / 0.225`` for images in [0, 1]."""
    return (images - IMAGENET_STYLE_MEAN) / IMAGENET_STYLE_STD


class ResNetEncoder(nn.Module):
    """Monodepth2's ResNet-18 encoder (no fc): stage outputs at 1/2, 1/4, 1/8, 1/16, 1/32.

    Parameters are held under ``self.encoder`` with torchvision's names (11,176,512 parameters at n=1).
    ``pretrained_path``: optional local torchvision ``.pth``; default random (torchvision) initialisation.
    """

    num_ch_enc = (64, 64, 128, 256, 512)

    def __init__(self, num_input_images: int = 1, pretrained_path: str | Path | None = None):
        super().__init__()
        self.num_input_images = num_input_images
        self.encoder = resnet18(num_input_images)
        if pretrained_path is not None:
            load_imagenet_weights(self.encoder, pretrained_path, num_input_images)
        # The classifier is never used; dropping it keeps it out of the optimiser and the parameter count.
        del self.encoder.fc
        del self.encoder.avgpool

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """``images: B,3n,H,W`` in [0, 1] -> ``[B,64,H/2,W/2, B,64,H/4, B,128,H/8, B,256,H/16, B,512,H/32]``."""
        expected = 3 * self.num_input_images
        if images.ndim != 4 or images.shape[1] != expected:
            raise ValueError(f"images must be B,{expected},H,W, got {tuple(images.shape)}")
        e = self.encoder
        x = e.relu(e.bn1(e.conv1(normalize_image(images))))
        features = [x]
        features.append(e.layer1(e.maxpool(x)))
        features.append(e.layer2(features[-1]))
        features.append(e.layer3(features[-1]))
        features.append(e.layer4(features[-1]))
        return features
