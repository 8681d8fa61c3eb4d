"""ResNet-18: torchvision's parameter names and counts, weight loading, the multi-image rule, a gradcheck."""

from __future__ import annotations

import pytest
import torch

from learning.resnet import BasicBlock, ResNetEncoder, load_imagenet_weights, resnet18

torch.set_num_threads(1)


def _num_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# torchvision's resnet18().state_dict() keys of the stem and of layer2 (the first stage with a downsample),
# written out by hand from torchvision/models/resnet.py: conv1, bn1, layerN.i.{conv1,bn1,conv2,bn2},
# layerN.0.downsample.{0 (conv1x1), 1 (BatchNorm2d)}, fc.
_BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
_TORCHVISION_KEYS_SAMPLE = (
    ["conv1.weight"]
    + [f"bn1.{s}" for s in _BN]
    + ["layer2.0.conv1.weight", "layer2.0.conv2.weight", "layer2.0.downsample.0.weight"]
    + [f"layer2.0.downsample.1.{s}" for s in _BN]
    + [f"layer2.1.bn2.{s}" for s in _BN]
    + ["layer4.1.conv2.weight", "fc.weight", "fc.bias"]
)


def test_parameter_counts_match_torchvision():
    assert _num_params(resnet18()) == 11_689_512  # torchvision's documented figure for resnet18
    assert _num_params(ResNetEncoder()) == 11_689_512 - (512 * 1000 + 1000)  # 11,176,512: no fc
    # Two stacked frames: conv1 gains 64 * 3 * 7 * 7 weights.
    assert _num_params(ResNetEncoder(num_input_images=2)) == 11_176_512 + 64 * 3 * 7 * 7


def test_state_dict_names_are_torchvision():
    keys = list(resnet18().state_dict())
    for k in _TORCHVISION_KEYS_SAMPLE:
        assert k in keys, k
    # torchvision's resnet18 has 122 entries: 20 convs (1 stem + 16 in blocks + 3 downsample), 20 BatchNorms
    # with 5 entries each, and fc weight and bias.
    assert len(keys) == 122
    # No downsample where torchvision has none (layer1 keeps the channel count and stride).
    assert not any(k.startswith("layer1.0.downsample") for k in keys)
    assert not any(".downsample." in k for k in keys if k.startswith(("layer2.1", "layer3.1", "layer4.1")))
    enc_keys = list(ResNetEncoder().state_dict())
    assert all(k.startswith("encoder.") for k in enc_keys)
    assert {k.removeprefix("encoder.") for k in enc_keys} == {k for k in keys if not k.startswith("fc.")}


def test_stage_shapes_and_batch_sizes():
    enc = ResNetEncoder().eval()
    for b in (1, 2):
        feats = enc(torch.rand(b, 3, 64, 96))
        assert [tuple(f.shape) for f in feats] == [
            (b, 64, 32, 48),
            (b, 64, 16, 24),
            (b, 128, 8, 12),
            (b, 256, 4, 6),
            (b, 512, 2, 3),
        ]
    with pytest.raises(ValueError, match="B,3,H,W"):
        enc(torch.rand(1, 6, 64, 64))
    assert tuple(resnet18()(torch.rand(2, 3, 64, 64)).shape) == (2, 1000)


def _torchvision_file(tmp_path, seed: int = 0):
    """A torchvision-format file: a ResNet-18 state dict (random but distinct weights and BN statistics)."""
    torch.manual_seed(seed)
    src = resnet18()
    with torch.no_grad():
        for name, buf in src.named_buffers():
            if name.endswith("running_mean"):
                buf.normal_()
            elif name.endswith("running_var"):
                buf.uniform_(0.5, 2.0)
    path = tmp_path / "resnet18-imagenet.pth"
    torch.save(src.state_dict(), path)
    return src, path


def test_load_torchvision_state_dict(tmp_path):
    src, path = _torchvision_file(tmp_path)
    dst = resnet18()
    load_imagenet_weights(dst, path)
    for (k, a), (k2, b) in zip(src.state_dict().items(), dst.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(a, b), k
    x = torch.rand(2, 3, 64, 64)
    assert torch.equal(src.eval()(x), dst.eval()(x))

    enc = ResNetEncoder(pretrained_path=path).eval()
    assert torch.equal(enc.encoder.layer3[1].conv2.weight, src.layer3[1].conv2.weight)
    assert torch.equal(enc.encoder.bn1.running_var, src.bn1.running_var)


def test_multi_image_conv1_replicated_and_scaled(tmp_path):
    src, path = _torchvision_file(tmp_path)
    w = src.conv1.weight
    for n in (2, 3):
        dst = resnet18(num_input_images=n)
        load_imagenet_weights(dst, path, num_input_images=n)
        assert dst.conv1.weight.shape == (64, 3 * n, 7, 7)
        assert torch.allclose(dst.conv1.weight, torch.cat([w] * n, dim=1) / n)
        assert torch.equal(dst.layer1[0].conv1.weight, src.layer1[0].conv1.weight)
    # The point of the rule: n identical frames give the single-image network's response.
    enc1 = ResNetEncoder(pretrained_path=path).eval()
    enc2 = ResNetEncoder(num_input_images=2, pretrained_path=path).eval()
    x = torch.rand(1, 3, 64, 64)
    assert torch.allclose(enc1(x)[-1], enc2(torch.cat([x, x], 1))[-1], atol=1e-5)


def test_loading_skips_foreign_fc_and_reports_bad_files(tmp_path):
    src, path = _torchvision_file(tmp_path)
    dst = resnet18(num_classes=10)
    fc_before = dst.fc.weight.clone()
    load_imagenet_weights(dst, path)  # a 1000-class fc does not fit: skipped, the rest loads
    assert torch.equal(dst.fc.weight, fc_before)
    assert torch.equal(dst.conv1.weight, src.conv1.weight)

    with pytest.raises(FileNotFoundError, match="missing.pth"):
        load_imagenet_weights(resnet18(), tmp_path / "missing.pth")
    bad = tmp_path / "garbage.pth"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="garbage.pth"):
        load_imagenet_weights(resnet18(), bad)
    partial = {k: v for k, v in src.state_dict().items() if not k.startswith("layer4")}
    torch.save(partial, tmp_path / "partial.pth")
    with pytest.raises(ValueError, match=r"partial\.pth.*missing \['layer4"):
        load_imagenet_weights(resnet18(), tmp_path / "partial.pth")
    # A checkpoint wrapping the state dict (and a DataParallel "module." prefix) still loads.
    torch.save(
        {"state_dict": {f"module.{k}": v for k, v in src.state_dict().items()}}, tmp_path / "wrapped.pth"
    )
    dst = resnet18()
    load_imagenet_weights(dst, tmp_path / "wrapped.pth")
    assert torch.equal(dst.layer4[1].bn2.weight, src.layer4[1].bn2.weight)


def test_basic_block_gradcheck():
    torch.manual_seed(0)
    down = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 1, stride=2, bias=False), torch.nn.BatchNorm2d(4))
    block = BasicBlock(3, 4, stride=2, downsample=down).double()
    x = torch.randn(2, 3, 5, 5, dtype=torch.float64, requires_grad=True)
    # Train mode: BatchNorm uses the batch statistics, which are part of the function being checked.
    assert torch.autograd.gradcheck(block, (x,), eps=1e-6, atol=1e-5)
    block.eval()
    assert torch.autograd.gradcheck(block, (x,), eps=1e-6, atol=1e-5)
    assert tuple(block(x).shape) == (2, 4, 3, 3)
