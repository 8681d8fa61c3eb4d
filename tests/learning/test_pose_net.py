"""PoseNet: SE(3) outputs, frame-order convention (exact inverses), output scaling, gradients, weights."""

from __future__ import annotations

import math

import pytest
import torch

from learning.pose_net import PoseNet
from learning.resnet import resnet18

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def net() -> PoseNet:
    torch.manual_seed(0)
    return PoseNet()


def _assert_se3(T: torch.Tensor) -> None:
    R = T[:, :3, :3]
    eye = torch.eye(3).expand_as(R)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(T.shape[0]), atol=1e-5)
    assert torch.equal(T[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(T.shape[0], 4))


@pytest.mark.parametrize("batch", [1, 2])
def test_shapes_and_rigid_output(net, batch):
    net.eval()
    a, b = torch.rand(2, batch, 3, 64, 96)
    T = net(a, b)
    assert T.shape == (batch, 4, 4)
    _assert_se3(T)
    with pytest.raises(ValueError, match="B,3,H,W"):
        net(a, b[:, :, :32])


@pytest.mark.parametrize("train", [False, True])
def test_both_directions_are_exact_inverses(net, train):
    net.train(train)
    torch.manual_seed(1)
    t, t_next = torch.rand(2, 2, 3, 64, 64)
    with torch.no_grad():
        next_from_t = net.src_from_tgt(t, t_next, src_is_later=True)  # target t, source t+1
        t_from_next = net.src_from_tgt(t_next, t, src_is_later=False)  # target t+1, source t (earlier)
        # The network saw the pair in temporal order: the later-source pose is forward(earlier, later).
        assert torch.equal(next_from_t, net(t, t_next))
    assert torch.allclose(next_from_t @ t_from_next, torch.eye(4).expand(2, 4, 4), atol=1e-6)
    assert torch.allclose(t_from_next @ next_from_t, torch.eye(4).expand(2, 4, 4), atol=1e-6)
    # The motion is not trivially the identity (otherwise the check above would be empty).
    assert (next_from_t[:, :3, 3].abs() > 1e-4).all()


def test_per_sample_direction_flag_matches_bools(net):
    net.eval()
    torch.manual_seed(2)
    tgt, src = torch.rand(2, 2, 3, 64, 64)
    with torch.no_grad():
        mixed = net.src_from_tgt(tgt, src, torch.tensor([True, False]))
        later = net.src_from_tgt(tgt[:1], src[:1], True)
        earlier = net.src_from_tgt(tgt[1:], src[1:], False)
    assert torch.allclose(mixed[:1], later, atol=1e-6)
    assert torch.allclose(mixed[1:], earlier, atol=1e-6)
    with pytest.raises(ValueError, match="src_is_later"):
        net.src_from_tgt(tgt, src, torch.tensor([True, False, True]))


def test_output_scaling_rotation_and_translation():
    """With the last conv's weights zeroed, the raw output is its bias: check 0.01 and translation_scale."""
    for scale in (1.0, 100.0):
        net = PoseNet(translation_scale=scale).eval()
        with torch.no_grad():
            net.decoder.pose_2.weight.zero_()
            net.decoder.pose_2.bias.copy_(torch.tensor([0.0, 0.0, 50.0, 1.0, -2.0, 3.0]))
            aa, t = net.axis_angle_translation(*torch.rand(2, 1, 3, 64, 64))
            T = net(*torch.rand(2, 1, 3, 64, 64))
        assert torch.allclose(aa, torch.tensor([[0.0, 0.0, 0.5]]))  # 0.01 * 50 rad about z
        assert torch.allclose(t, 0.01 * scale * torch.tensor([[1.0, -2.0, 3.0]]))
        c, s = math.cos(0.5), math.sin(0.5)
        R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        assert torch.allclose(T[0, :3, :3], R, atol=1e-6)
        assert torch.allclose(T[0, :3, 3], t[0])  # [R | t]: rotate, then translate


def test_default_translation_reaches_millimetres():
    """The default scale (100) gives mm-size translations at initialisation, not hundredths of a mm."""
    torch.manual_seed(0)
    net = PoseNet().eval()
    with torch.no_grad():
        _, t = net.axis_angle_translation(*torch.rand(2, 4, 3, 64, 64))
    magnitude = t.norm(dim=1).mean().item()
    assert 0.01 < magnitude < 5.0, magnitude  # about 0.08 mm here; Monodepth2 scaling alone gives 0.0008


def test_gradients_reach_every_parameter():
    torch.manual_seed(3)
    net = PoseNet().train()
    a, b = torch.rand(2, 2, 3, 64, 64)
    T = net.src_from_tgt(a, b, False)
    (T[:, :3, :3].sum() + T[:, :3, 3].pow(2).sum()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_pretrained_weights_two_frame_rule(tmp_path):
    torch.manual_seed(4)
    src = resnet18()
    path = tmp_path / "resnet18.pth"
    torch.save(src.state_dict(), path)
    net = PoseNet(pretrained_path=path)
    w = src.conv1.weight
    assert torch.allclose(net.encoder.encoder.conv1.weight, torch.cat([w, w], 1) / 2)
    assert torch.equal(net.encoder.encoder.layer2[0].downsample[0].weight, src.layer2[0].downsample[0].weight)


def test_parameter_count(net):
    """6-channel ResNet-18 encoder (11,185,920) + Monodepth2's pose decoder for one pair, by hand."""
    decoder = (512 * 256 + 256) + 2 * (256 * 256 * 9 + 256) + (256 * 6 + 6)
    assert sum(p.numel() for p in net.decoder.parameters()) == decoder == 1_313_030
    assert sum(p.numel() for p in net.parameters()) == 11_185_920 + decoder
