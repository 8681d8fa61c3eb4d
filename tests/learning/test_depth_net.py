"""DepthNet: shapes, depth range, cost-volume wiring and ablations, gradients, the learned range, weights."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from learning.cost_volume import lowest_cost_depth
from learning.depth_net import (
    DepthNet,
    FeatureExtractor,
    disp_to_depth,
    feature_intrinsics,
    standardise_cost,
)
from learning.layers import SkipDecoder
from learning.resnet import resnet18

torch.set_num_threads(1)


def _K(batch: int, H: int, W: int, f: float = 64.0) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
    return K.expand(batch, 3, 3).clone()


def _translation(batch: int, V: int, tx: float) -> torch.Tensor:
    T = torch.eye(4).expand(batch, V, 4, 4).clone()
    T[..., 0, 3] = tx
    return T


def _inputs(batch: int, H: int, W: int, V: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(batch, 3, H, W, generator=g)
    sources = torch.rand(batch, V, 3, H, W, generator=g)
    poses = _translation(batch, V, 2.0)
    poses[:, 1:, 0, 3] = -2.0
    return target, sources, poses, _K(batch, H, W)


@pytest.fixture(scope="module")
def net() -> DepthNet:
    torch.manual_seed(0)
    return DepthNet()


@pytest.mark.parametrize(
    ("H", "W", "batch"), [(256, 320, 1), (256, 320, 2), (64, 96, 1), (64, 96, 2), (32, 32, 1)]
)
def test_output_shapes(net, H, W, batch):
    net.eval()
    target, sources, poses, K = _inputs(batch, H, W)
    with torch.no_grad():
        out = net(target, sources, poses, K)
    for s in (0, 1, 2, 3):
        assert out[("disp", s)].shape == (batch, 1, H // 2**s, W // 2**s)
        assert out[("depth", s)].shape == (batch, 1, H, W)
    assert out["depth"] is out[("depth", 0)]
    assert out["penultimate"].shape == (batch, 16, H, W)
    assert out["cost_volume"].shape == (batch, 96, H // 4, W // 4)
    assert [tuple(f.shape[1:]) for f in out["features"]] == [
        (64, H // 2, W // 2),
        (64, H // 4, W // 4),
        (128, H // 8, W // 8),
        (256, H // 16, W // 16),
        (512, H // 32, W // 32),
    ]
    # "penultimate" is the map the scale-0 disparity conv reads.
    disp0 = torch.sigmoid(net.decoder.convs["dispconv_0"](out["penultimate"]))
    assert torch.allclose(disp0, out[("disp", 0)], atol=1e-6)


def test_rejects_bad_shapes(net):
    target, sources, poses, K = _inputs(1, 64, 64)
    with pytest.raises(ValueError, match="multiples of 32"):
        net(torch.rand(1, 3, 48, 64))
    with pytest.raises(ValueError, match="sources"):
        net(target, sources[:, :, :, :32], poses, K)
    with pytest.raises(ValueError, match="src_from_tgt"):
        net(target, sources, poses[:, :1], K)
    with pytest.raises(ValueError, match="K must be"):
        net(target, sources, poses, None)
    with pytest.raises(ValueError, match="zero_cost_volume"):
        net(target, sources, poses, K, zero_cost_volume=torch.tensor([True, False]))


def test_disp_to_depth_by_hand():
    disp = torch.tensor([0.0, 0.5, 1.0])
    scaled, depth = disp_to_depth(disp, 1.0, 300.0)
    assert torch.allclose(depth, torch.tensor([300.0, 1.0 / (1 / 300 + 0.5 * (1 - 1 / 300)), 1.0]))
    assert torch.allclose(scaled * depth, torch.ones(3))
    with pytest.raises(ValueError):
        disp_to_depth(disp, 5.0, 1.0)


def test_depth_inside_fixed_range_not_learned_range():
    torch.manual_seed(1)
    net = DepthNet(d_min=20.0, d_max=60.0, min_depth=0.5, max_depth=200.0).eval()
    target, sources, poses, K = _inputs(2, 64, 64)
    with torch.no_grad():
        # Push the decoder to both sigmoid tails: depth must still stay inside [min_depth, max_depth], and it
        # may leave the cost-volume range (which only places the planes).
        for bias in (-30.0, 0.0, 30.0):
            for s in (0, 1, 2, 3):
                net.decoder.convs[f"dispconv_{s}"].conv.bias.fill_(bias)
            out = net(target, sources, poses, K)
            for s in (0, 1, 2, 3):
                d = out[("depth", s)]
                assert d.min() >= 0.5 - 1e-4 and d.max() <= 200.0 + 1e-2
        assert out["depth"].max() < 20.0  # disp -> 1: depth near min_depth, below the learned d_min
    assert torch.allclose(out["depth"], torch.full_like(out["depth"], 0.5), rtol=1e-3)


@pytest.mark.parametrize(
    "matching, aggregation, normalisation, stride",
    [
        ("learned", 1, "none", 4),
        ("gradients", 1, "none", 4),
        ("gradients", 3, "standardise", 4),
        ("gradients", 1, "none", 2),
        ("gradients", 5, "standardise", 2),
    ],
)
def test_cost_volume_matches_a_known_shift(matching, aggregation, normalisation, stride):
    """A textured fronto-parallel plane seen after a sideways move: the cheapest plane is the true depth,
    with either kind of matching features, aggregated and standardised or not.

    fx = 64 px, tx = 8 mm, shift 16 px -> depth fx * tx / 16 = 32 mm. Catches a K not scaled to the 1/4
    feature map (the match would land at 4x the depth) and a wrong pose direction (no match at all).
    """
    torch.manual_seed(2)
    net = DepthNet(
        d_min=5.0,
        d_max=150.0,
        matching=matching,
        cost_aggregation=aggregation,
        cost_normalisation=normalisation,
        matching_stride=stride,
    ).eval()
    texture = F.interpolate(torch.rand(1, 3, 32, 36), scale_factor=4, mode="bilinear", align_corners=False)
    target, source = texture[..., 16:144], texture[..., 0:128]  # source(x + 16) = target(x)
    K = _K(1, 128, 128)
    poses = _translation(1, 1, 8.0)
    with torch.no_grad():
        out = net(target, source.unsqueeze(1), poses, K)
    assert out["cost_volume"].shape[-2:] == (32, 32)  # the encoder's 1/4, whatever the matching stride
    depth = lowest_cost_depth(out["cost_volume"], net.cost_volume.depth_planes())[0, 0]
    interior = depth[4:-4, 8:-4]  # the left columns of the target are out of the source's view
    assert abs(interior.median().item() - 32.0) < 2.0
    assert ((interior - 32.0).abs() < 4.0).float().mean() > 0.8
    if aggregation > 1 or normalisation != "none" or stride != 4:
        return
    # Same cost volume as calling the module directly on the 1/4 features with K / 4.
    with torch.no_grad():
        direct = net.cost_volume(
            net.match_features(target), net.match_features(source).unsqueeze(1), poses, feature_intrinsics(K)
        )
    assert torch.allclose(direct, out["cost_volume"], atol=1e-6)


def test_cost_aggregation_and_standardisation_transform_the_raw_cost_volume():
    torch.manual_seed(0)
    plain = DepthNet(num_bins=8).eval()
    target, sources, poses, K = _inputs(2, 64, 64, seed=5)
    valid = torch.tensor([[True, True], [False, False]])  # sample 1 has no lookup frame: its costs are 0
    with torch.no_grad():
        raw = plain(target, sources, poses, K, src_valid=valid)["cost_volume"]
        for window, norm in ((3, "none"), (1, "standardise"), (5, "standardise")):
            net = DepthNet(num_bins=8, cost_aggregation=window, cost_normalisation=norm).eval()
            net.load_state_dict(plain.state_dict())  # the options add no parameters
            cost = net(target, sources, poses, K, src_valid=valid)["cost_volume"]
            want = F.avg_pool2d(raw, window, 1, window // 2, count_include_pad=False) if window > 1 else raw
            if norm == "standardise":
                want = standardise_cost(want)
                assert cost[0].mean(0).abs().max() < 1e-5
                # unit spread over the planes, shrunk by the floor (1e-3) where the raw spread is small
                pre = (
                    F.avg_pool2d(raw, window, 1, window // 2, count_include_pad=False) if window > 1 else raw
                )
                s = pre[0].std(0)
                assert torch.allclose(cost[0].std(0), s / (s + 1e-3), atol=1e-4)
            assert torch.allclose(cost, want, atol=1e-5)
            assert torch.equal(cost[1], torch.zeros_like(cost[1]))  # no source: still an empty cost volume
    with pytest.raises(ValueError, match="odd"):
        DepthNet(cost_aggregation=4)
    with pytest.raises(ValueError, match="matching"):
        DepthNet(matching="sift")


def test_matching_at_half_resolution_averages_the_finer_cost_volume_down_to_a_quarter():
    """matching_stride=2: the plane sweep runs on 1/2 gradient features with K / 2, then one centred average
    (the aggregation window, at least 3) steps the costs down to the encoder's 1/4 grid."""
    torch.manual_seed(0)
    target, sources, poses, K = _inputs(1, 64, 64, seed=3)
    for window in (1, 5):
        net = DepthNet(num_bins=8, matching="gradients", matching_stride=2, cost_aggregation=window).eval()
        with torch.no_grad():
            cost = net(target, sources, poses, K)["cost_volume"]
            fine = net.cost_volume(
                net.match_features(target),
                net.match_features(sources.flatten(0, 1)).unflatten(0, sources.shape[:2]),
                poses,
                feature_intrinsics(K, 2),
            )
        assert fine.shape[-2:] == (32, 32) and cost.shape[-2:] == (16, 16)
        k = max(window, 3)
        assert torch.allclose(cost, F.avg_pool2d(fine, k, 2, k // 2, count_include_pad=False), atol=1e-6)
        assert net.match_features(target).shape[-2:] == (32, 32)
    with pytest.raises(ValueError, match="gradients"):
        DepthNet(matching_stride=2)
    with pytest.raises(ValueError, match="matching_stride"):
        DepthNet(matching="gradients", matching_stride=8)


def test_feature_intrinsics_divides_by_stride():
    K = _K(2, 64, 96)
    K4 = feature_intrinsics(K)
    assert torch.allclose(K4[:, :2], K[:, :2] / 4) and torch.equal(K4[:, 2], K[:, 2])


def _capture_encoder_input(net: DepthNet) -> tuple[list, torch.utils.hooks.RemovableHandle]:
    seen: list = []
    handle = net.reduce_conv.register_forward_pre_hook(lambda m, args: seen.append(args[0].detach().clone()))
    return seen, handle


def test_zero_cost_volume_and_no_cost_volume_ablation(net):
    net.eval()
    target, sources, poses, K = _inputs(2, 64, 64, seed=3)
    seen, handle = _capture_encoder_input(net)
    with torch.no_grad():
        out = net(target, sources, poses, K, zero_cost_volume=torch.tensor([True, False]))
        out_none = net(target)  # no lookup frames at all
    handle.remove()
    enc_in = seen[0]
    assert enc_in.shape == (2, 64 + 96, 16, 16)
    assert torch.equal(enc_in[0, 64:], torch.zeros_like(enc_in[0, 64:]))  # zeroed sample
    assert enc_in[1, 64:].abs().min() > 0  # the other keeps its (positive) matching costs
    assert torch.equal(out["cost_volume"][0], torch.zeros(96, 16, 16))
    assert torch.equal(seen[1][:, 64:], torch.zeros(2, 96, 16, 16))

    ablated = DepthNet(use_cost_volume=False).eval()
    ablated.load_state_dict(net.state_dict())  # same parameters: the ablation only changes the input
    seen, handle = _capture_encoder_input(ablated)
    with torch.no_grad():
        out_ablated = ablated(target, sources, poses, K)
    handle.remove()
    assert seen[0].shape == (2, 64 + 96, 16, 16)
    assert torch.equal(seen[0][:, 64:], torch.zeros(2, 96, 16, 16))
    assert torch.equal(out_ablated["cost_volume"], torch.zeros(2, 96, 16, 16))
    # In eval mode the zeroed sample, the no-lookup call and the ablation give the same depth.
    assert torch.allclose(out_ablated["depth"][0], out["depth"][0], atol=1e-5)
    assert torch.allclose(out_ablated["depth"], out_none["depth"], atol=1e-5)
    assert not torch.allclose(out_ablated["depth"][1], out["depth"][1], atol=1e-5)


@pytest.mark.parametrize("matching", ["learned", "gradients"])
def test_source_feature_cache_gives_the_same_output(net, matching):
    if matching == "gradients":
        plain = net
        net = DepthNet(matching="gradients", cost_aggregation=3, cost_normalisation="standardise")
        net.load_state_dict(plain.state_dict())
    net.eval()
    target, sources, poses, K = _inputs(2, 64, 64, seed=4)
    valid = torch.tensor([[True, True], [True, False]])
    with torch.no_grad():
        a = net(target, sources, poses, K, src_valid=valid)
        cache = net.match_features(sources.flatten(0, 1)).unflatten(0, (2, 2))
        b = net(target, None, poses, K, src_valid=valid, source_features=cache)
    assert torch.allclose(a["cost_volume"], b["cost_volume"], atol=1e-6)
    assert torch.allclose(a["depth"], b["depth"], atol=1e-5)


def test_gradients_reach_every_parameter_but_not_the_lookup_branch():
    torch.manual_seed(5)
    net = DepthNet().train()
    target, sources, poses, K = _inputs(2, 64, 64, seed=5)
    sources.requires_grad_(True)
    out = net(target, sources, poses, K)
    loss = sum(out[("disp", s)].mean() for s in (0, 1, 2, 3)) + out["penultimate"].mean()
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert sources.grad is None  # lookup frames: no gradient by design

    # The cost volume passes gradient to the target's matching features, none to cached lookup features.
    net.zero_grad()
    cache = (
        net.match_features(sources.detach().flatten(0, 1)).unflatten(0, (2, 2)).detach().requires_grad_(True)
    )
    out = net(target, None, poses, K, source_features=cache)
    out["cost_volume"].sum().backward()
    assert net.feature_extractor.layer1[1].conv2.weight.grad.abs().sum() > 0
    assert net.layer2[0].conv1.weight.grad is None  # the cost volume is upstream of the encoder tail
    assert cache.grad is None


def test_forward_never_updates_the_learned_range():
    torch.manual_seed(6)
    net = DepthNet(d_min=5.0, d_max=150.0)
    target, sources, poses, K = _inputs(1, 64, 64, seed=6)
    rng = net.cost_volume.depth_range
    for mode in (True, False):
        net.train(mode)
        out = net(target, sources, poses, K)
        assert (rng.d_min.item(), rng.d_max.item()) == (5.0, 150.0)
    net.eval()
    net.update_depth_range(out["depth"])  # frozen at evaluation
    assert (rng.d_min.item(), rng.d_max.item()) == (5.0, 150.0)
    net.train()
    depth = torch.full((1, 1, 8, 8), 40.0)
    depth[..., 0, 0] = 20.0
    net.update_depth_range(depth)  # the training loop's explicit call: EMA with momentum 0.99
    assert rng.d_min.item() == pytest.approx(0.99 * 5.0 + 0.01 * 20.0)
    assert rng.d_max.item() == pytest.approx(0.99 * 150.0 + 0.01 * 40.0)
    assert {"cost_volume.depth_range.d_min", "cost_volume.depth_range.d_max"} <= set(net.state_dict())


def test_pretrained_weights_reach_feature_extractor_and_encoder(tmp_path):
    torch.manual_seed(7)
    src = resnet18()
    path = tmp_path / "resnet18.pth"
    torch.save(src.state_dict(), path)
    net = DepthNet(pretrained_path=path)
    assert torch.equal(net.feature_extractor.conv1.weight, src.conv1.weight)
    assert torch.equal(net.feature_extractor.layer1[0].bn1.weight, src.layer1[0].bn1.weight)
    assert torch.equal(net.layer4[1].conv2.weight, src.layer4[1].conv2.weight)
    with pytest.raises(FileNotFoundError, match="nowhere.pth"):
        DepthNet(pretrained_path=tmp_path / "nowhere.pth")


def test_decoder_and_extractor_standalone():
    fe = FeatureExtractor().eval()
    half, quarter = fe(torch.rand(2, 3, 64, 96))
    assert half.shape == (2, 64, 32, 48) and quarter.shape == (2, 64, 16, 24)
    dec = SkipDecoder(scales=(0, 2))
    feats = [torch.rand(1, c, 64 // 2**i, 64 // 2**i) for i, c in enumerate((64, 64, 128, 256, 512), start=1)]
    out, penultimate = dec(feats)
    assert set(out) == {0, 2} and penultimate.shape == (1, 16, 64, 64)
    assert out[2].shape == (1, 1, 16, 16)
    assert ((out[0] > 0) & (out[0] < 1)).all()
    assert sorted(dict(dec.named_parameters())) == sorted(
        [f"convs.upconv_{i}_{j}.conv.conv.{w}" for i in range(5) for j in (0, 1) for w in ("weight", "bias")]
        + [f"convs.dispconv_{s}.conv.{w}" for s in (0, 2) for w in ("weight", "bias")]
    )  # Monodepth2's parameter names


def test_parameter_count(net):
    """ResNet-18 without fc + reduce conv (3x3, 160 -> 64, bias) + Monodepth2's decoder (3,152,724)."""
    total = sum(p.numel() for p in net.parameters())
    reduce_conv = (64 + 96) * 64 * 9 + 64
    decoder = sum(p.numel() for p in net.decoder.parameters())
    assert decoder == 3_152_724
    assert total == 11_176_512 + reduce_conv + decoder == 14_421_460
