"""AF-SfMLearner-style teacher: flow helpers, depth output, stage-wise losses and gradient isolation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from learning.batch import POSE_PRIOR_KEYS
from learning.flow import (
    FlowNet,
    appearance_smoothness,
    field_smoothness,
    flow_occlusion_mask,
    warp_with_flow,
)
from learning.losses import illumination_decline_loss
from learning.teacher import AFTeacher, TeacherLossWeights

torch.set_num_threads(1)

SUBNETS = ("depth_encoder", "depth_decoder", "pose_net", "flow_net", "appearance_net")
TRAINED = {"flow": {"flow_net"}, "depth": {"depth_encoder", "depth_decoder", "pose_net", "appearance_net"}}


def _texture(B: int, H: int, W: int, seed: int = 0) -> torch.Tensor:
    """Smooth random texture in [0.1, 0.9] (blurred noise, so SSIM and bilinear warps behave)."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(B, 3, H // 4 + 1, W // 4 + 1, generator=g)
    tex = F.interpolate(noise, size=(H, W), mode="bicubic", align_corners=True)
    return (0.1 + 0.8 * (tex - tex.amin()) / (tex.amax() - tex.amin())).clamp(0, 1)


def _intrinsics(B: int, H: int, W: int) -> torch.Tensor:
    K = torch.tensor([[0.8 * W, 0.0, (W - 1) / 2], [0.0, 0.8 * W, (H - 1) / 2], [0.0, 0.0, 1.0]])
    return K.expand(B, 3, 3).clone()


def _shifted_pair(B: int, H: int, W: int, shift: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Target and a source whose content is the target's moved ``shift`` pixels left: target pixel x shows
    up at source pixel x - shift (a fronto-parallel plane seen by a camera translating sideways)."""
    wide = _texture(B, H, W + shift, seed)
    return wide[..., :W], wide[..., shift:]


@pytest.fixture(scope="module")
def teacher() -> AFTeacher:
    torch.manual_seed(0)
    return AFTeacher()


# ---------------------------------------------------------------------------------------- flow helpers


def test_warp_with_flow_registers_a_known_shift():
    target, source = _shifted_pair(2, 16, 24, shift=3)
    flow = torch.zeros(2, 2, 16, 24)
    flow[:, 0] = -3.0  # target pixel p is source pixel p - 3
    registered = warp_with_flow(source, flow)
    torch.testing.assert_close(registered[..., 3:], target[..., 3:])
    # Sub-pixel flow interpolates linearly (align_corners=True: integer pixel centres).
    flow_half = torch.zeros(2, 2, 16, 24)
    flow_half[:, 0] = 0.5
    expected = 0.5 * (source[..., :-1] + source[..., 1:])
    torch.testing.assert_close(warp_with_flow(source, flow_half)[..., :-1], expected)


def test_occlusion_mask_from_backward_flow():
    B, H, W = 2, 8, 10
    assert torch.all(flow_occlusion_mask(torch.zeros(B, 2, H, W)) == 1)
    backward = torch.zeros(B, 2, H, W)
    backward[:, 0] = 2.0  # source pixel q lands at q + 2: target columns 0, 1 receive nothing
    mask = flow_occlusion_mask(backward)
    assert torch.all(mask[..., :2] == 0) and torch.all(mask[..., 2:] == 1)
    backward = torch.zeros(B, 2, H, W)
    backward[:, 1] = -1.5  # vertical, sub-pixel: the last 2 rows collect < 0.95
    mask = flow_occlusion_mask(backward)
    assert torch.all(mask[..., -2:, :] == 0) and torch.all(mask[..., :-2, :] == 1)
    # Two source regions folding onto one target region leave the region they vacated occluded.
    fold = torch.zeros(1, 2, H, W)
    fold[:, 0, :, 5:] = -2.0  # columns 5.. move onto 3..; target columns 8, 9 are not hit
    mask = flow_occlusion_mask(fold)
    assert torch.all(mask[..., 8:] == 0) and torch.all(mask[..., :8] == 1)


def test_smoothness_helpers_zero_for_constant_fields_and_mask_respected():
    image = _texture(1, 16, 16)
    assert field_smoothness(torch.full((1, 2, 16, 16), 3.0), image).item() == 0.0
    ramp = torch.linspace(0, 4, 16).view(1, 1, 1, 16).expand(1, 2, 16, 16)
    assert field_smoothness(ramp, image).item() > 0
    assert field_smoothness(ramp[..., ::2, ::2], image).item() > 0  # image resized to the field
    residual = torch.zeros(1, 3, 16, 16)
    residual[..., 8:] = 0.5  # a step between columns 7 and 8
    ones = torch.ones(1, 1, 16, 16)
    assert appearance_smoothness(residual, image, image, ones).item() > 0
    masked = ones.clone()
    masked[..., 6:10] = 0  # the step is inside the occluded band
    assert appearance_smoothness(residual, image, image, masked).item() == 0.0


def test_field_heads_start_near_zero(teacher):
    target, source = _shifted_pair(1, 64, 64, shift=2)
    with torch.no_grad():
        flows = teacher.flow_net(target, source)
        residuals = teacher.appearance_net(source, target)
    assert set(flows) == {0, 1, 2, 3} and flows[0].shape == (1, 2, 64, 64) and flows[3].shape == (1, 2, 8, 8)
    assert max(f.abs().max().item() for f in flows.values()) < 1e-2
    assert residuals[0].shape == (1, 3, 64, 64) and residuals[0].abs().max().item() < 1e-2
    full = FlowNet.full_resolution(flows, (64, 64))
    assert all(f.shape == (1, 2, 64, 64) for f in full.values())


# ---------------------------------------------------------------------------------------- depth


def test_predict_depth_shape_and_range(teacher):
    teacher.eval()
    for B, H, W in ((2, 64, 64), (1, 32, 96)):
        with torch.no_grad():
            depth = teacher.predict_depth(_texture(B, H, W))
        assert depth.shape == (B, 1, H, W)
        assert torch.isfinite(depth).all()
        assert depth.min() >= teacher.min_depth and depth.max() <= teacher.max_depth
    with pytest.raises(ValueError, match="multiples of 32"):
        teacher.predict_depth(torch.rand(1, 3, 48, 64))


def test_depth_range_is_the_fixed_conversion():
    net = AFTeacher(min_depth=2.0, max_depth=50.0).eval()
    with torch.no_grad():
        net.depth_decoder.convs["dispconv_0"].conv.weight.zero_()
        net.depth_decoder.convs["dispconv_0"].conv.bias.fill_(50.0)  # sigmoid -> 1: the nearest depth
        assert torch.allclose(net.predict_depth(torch.rand(1, 3, 32, 32)), torch.tensor(2.0))
        net.depth_decoder.convs["dispconv_0"].conv.bias.fill_(-50.0)  # sigmoid -> 0: the farthest
        assert torch.allclose(net.predict_depth(torch.rand(1, 3, 32, 32)), torch.tensor(50.0), rtol=1e-4)


# ---------------------------------------------------------------------------------------- stage losses


def _grads(teacher: AFTeacher) -> dict[str, float | None]:
    """Per sub-network: None if no parameter got a gradient, else the largest absolute gradient."""
    out = {}
    for name in SUBNETS:
        grads = [p.grad for p in getattr(teacher, name).parameters() if p.grad is not None]
        out[name] = max(g.abs().max().item() for g in grads) if grads else None
    return out


@pytest.mark.parametrize("stage", ["flow", "depth"])
def test_stage_losses_finite_and_gradients_reach_only_the_stage(teacher, stage):
    teacher.train()
    teacher.zero_grad(set_to_none=True)
    B, H, W = 2, 64, 64
    target, s1 = _shifted_pair(B, H, W, shift=2, seed=1)
    _, s0 = _shifted_pair(B, H, W, shift=2, seed=2)
    sources = torch.stack([s0, s1], dim=1)
    frozen = "appearance_net" if stage == "flow" else "flow_net"
    bn = next(m for m in getattr(teacher, frozen).modules() if isinstance(m, torch.nn.BatchNorm2d))
    stats = bn.running_mean.clone()
    total, terms = teacher.teacher_losses(target, sources, (-1, 1), _intrinsics(B, H, W), stage)
    assert total.ndim == 0 and torch.isfinite(total)
    assert all(isinstance(v, float) and v == v and abs(v) < 1e6 for v in terms.values())
    expected = (
        {"registration", "flow_smoothness"}
        if stage == "flow"
        else {
            "reprojection",
            "transform_constraint",
            "transform_smoothness",
            "disparity_smoothness",
        }
    )
    assert set(terms) == expected | {"total"}
    assert terms["total"] == pytest.approx(total.item())
    total.backward()
    grads = _grads(teacher)
    for name in SUBNETS:
        if name in TRAINED[stage]:
            assert grads[name] is not None and grads[name] > 0, name
        else:
            assert grads[name] is None, name
    # the frozen network ran in eval mode (running stats untouched) and its mode was restored
    assert torch.equal(bn.running_mean, stats)
    assert getattr(teacher, frozen).training
    teacher.zero_grad(set_to_none=True)


def test_image_mask_removes_pixels_from_the_masked_terms(teacher):
    teacher.eval()
    B, H, W = 1, 64, 64
    target, source = _shifted_pair(B, H, W, shift=2)
    K = _intrinsics(B, H, W)
    with torch.no_grad():
        _, full = teacher.teacher_losses(target, source.unsqueeze(1), [1], K, "depth")
        half_mask = torch.zeros(B, 1, H, W)
        half_mask[..., : W // 2] = 1
        _, half = teacher.teacher_losses(target, source.unsqueeze(1), [1], K, "depth", image_mask=half_mask)
        _, none = teacher.teacher_losses(
            target, source.unsqueeze(1), [1], K, "depth", image_mask=0 * half_mask
        )
        _, flow_none = teacher.teacher_losses(
            target, source.unsqueeze(1), [1], K, "flow", image_mask=0 * half_mask
        )
    assert full["reprojection"] != pytest.approx(half["reprojection"])
    # with nothing valid, every masked term is 0 (not NaN); the disparity smoothness is unmasked
    for name in ("reprojection", "transform_constraint", "transform_smoothness"):
        assert none[name] == 0.0
    assert none["disparity_smoothness"] == pytest.approx(full["disparity_smoothness"])
    assert flow_none["registration"] == 0.0


def _losses_with(teacher: AFTeacher, target, sources, K, stage, **weights) -> tuple[torch.Tensor, dict]:
    """The teacher's stage losses (no grad) with some loss weights changed for the call."""
    saved = teacher.loss_weights
    teacher.loss_weights = dataclasses.replace(saved, **weights)
    try:
        with torch.no_grad():
            return teacher.teacher_losses(target, sources, [1], K, stage)
    finally:
        teacher.loss_weights = saved


def test_light_falloff_changes_only_the_depth_stage_reprojection(teacher):
    teacher.eval()
    B, H, W = 1, 64, 64
    target, source = _shifted_pair(B, H, W, shift=2)
    K = _intrinsics(B, H, W)
    logs = {
        light: _losses_with(teacher, target, source.unsqueeze(1), K, "depth", light_falloff=light)[1]
        for light in (0.0, 1.0)
    }
    assert logs[1.0]["reprojection"] != pytest.approx(logs[0.0]["reprojection"], rel=1e-4)
    for name in ("transform_constraint", "disparity_smoothness"):
        assert logs[1.0][name] == pytest.approx(logs[0.0][name])


def test_specular_threshold_changes_the_teacher_only_where_there_are_glints(teacher):
    teacher.eval()
    B, H, W = 1, 64, 64
    target, source = _shifted_pair(B, H, W, shift=2)  # values <= 0.9: no glint
    K = _intrinsics(B, H, W)
    glinting = [x.clone() for x in (target, source)]
    for x, du in zip(glinting, (0, 5)):
        x[..., 20:23, 30 + du : 33 + du] = 1.0
    logs = {
        (threshold, name, stage): _losses_with(
            teacher, t, src.unsqueeze(1), K, stage, specular_threshold=threshold
        )[1]
        for threshold in (0.0, 0.9)
        for name, (t, src) in (("clean", (target, source)), ("glints", glinting))
        for stage in ("flow", "depth")
    }
    for stage, term in (("flow", "registration"), ("depth", "reprojection")):
        assert logs[0.9, "clean", stage][term] == pytest.approx(logs[0.0, "clean", stage][term])
        assert logs[0.9, "glints", stage][term] != pytest.approx(logs[0.0, "glints", stage][term], rel=1e-3)


def test_the_illumination_term_adds_to_the_depth_stage_with_its_weight(teacher):
    teacher.eval()
    B, H, W = 1, 64, 64
    target, source = _shifted_pair(B, H, W, shift=2)
    K = _intrinsics(B, H, W)
    total_off, off = _losses_with(teacher, target, source.unsqueeze(1), K, "depth", illumination=0.0)
    total_on, on = _losses_with(teacher, target, source.unsqueeze(1), K, "depth", illumination=0.5)
    with torch.no_grad():
        depth = teacher.predict_depth(target)
    assert "illumination" not in off and on["illumination"] > 0
    assert on["illumination"] == pytest.approx(float(illumination_decline_loss(target, depth, K)), rel=1e-4)
    assert float(total_on - total_off) == pytest.approx(0.5 * on["illumination"], rel=1e-4)
    # Without the normals the term is the distance fall-off alone: another figure, the one the loss gives.
    _, flat = _losses_with(
        teacher, target, source.unsqueeze(1), K, "depth", illumination=0.5, illumination_normals=False
    )
    expected = float(illumination_decline_loss(target, depth, K, use_normals=False))
    assert flat["illumination"] == pytest.approx(expected, rel=1e-4)
    assert flat["illumination"] != pytest.approx(on["illumination"], rel=1e-3)


def test_per_sample_offsets_match_the_shared_ones(teacher):
    teacher.eval()
    B, H, W = 2, 32, 32
    target, source = _shifted_pair(B, H, W, shift=1)
    K = _intrinsics(B, H, W)
    with torch.no_grad():
        shared, _ = teacher.teacher_losses(target, source.unsqueeze(1), (-1,), K, "depth")
        per_sample, _ = teacher.teacher_losses(
            target, source.unsqueeze(1), torch.tensor([[-1], [-1]]), K, "depth"
        )
    torch.testing.assert_close(shared, per_sample)


def test_bad_arguments_raise(teacher):
    target, source = _shifted_pair(1, 32, 32, shift=1)
    K = _intrinsics(1, 32, 32)
    with pytest.raises(ValueError, match="stage"):
        teacher.teacher_losses(target, source.unsqueeze(1), (1,), K, "pose")
    with pytest.raises(ValueError, match="non-zero"):
        teacher.teacher_losses(target, source.unsqueeze(1), (0,), K, "depth")
    with pytest.raises(ValueError, match="src_offsets"):
        teacher.teacher_losses(target, source.unsqueeze(1), (-1, 1), K, "depth")
    with pytest.raises(ValueError, match="sources"):
        teacher.teacher_losses(target, source, (1,), K, "depth")
    with pytest.raises(ValueError, match="K"):
        teacher.teacher_losses(target, source.unsqueeze(1), (1,), K[0], "depth")


def test_set_stage_and_freeze():
    net = AFTeacher()
    net.set_stage("flow")
    assert net.flow_net.training and all(p.requires_grad for p in net.flow_net.parameters())
    assert not net.depth_encoder.training and not any(p.requires_grad for p in net.pose_net.parameters())
    assert {id(p) for p in net.stage_parameters("flow")} == {id(p) for p in net.flow_net.parameters()}
    net.set_stage("depth")
    assert not net.flow_net.training and not any(p.requires_grad for p in net.flow_net.parameters())
    assert net.appearance_net.training and all(p.requires_grad for p in net.depth_decoder.parameters())
    n_depth = sum(p.numel() for p in net.stage_parameters("depth"))
    assert n_depth + sum(p.numel() for p in net.flow_net.parameters()) == sum(
        p.numel() for p in net.parameters()
    )
    net.freeze()
    assert not net.training and not any(p.requires_grad for p in net.parameters())
    with pytest.raises(ValueError):
        net.stage_modules("all")


@pytest.mark.slow
def test_a_few_steps_lower_both_stages():
    """10 Adam steps per stage (lr 1e-4, AF-SfMLearner's) on a tiny shifted pair lower that stage's loss, flow
    first, then depth with the flow frozen. (~0.2 s and ~0.5 s a step on one CPU core: the cost is the 37 M
    trained parameters, not the pixels.)"""
    torch.manual_seed(0)
    net = AFTeacher()
    B, H, W = 1, 32, 64
    target, source = _shifted_pair(B, H, W, shift=2)
    sources, K = source.unsqueeze(1), _intrinsics(B, H, W)
    for stage in ("flow", "depth"):
        net.set_stage(stage)
        optimiser = torch.optim.Adam(net.stage_parameters(stage), lr=1e-4)
        history = []
        for _ in range(10):
            total, _ = net.teacher_losses(target, sources, (1,), K, stage)
            optimiser.zero_grad()
            total.backward()
            optimiser.step()
            history.append(total.item())
        assert max(history[-3:]) < 0.8 * history[0], (stage, history)


def test_scale_band_pulls_a_teacher_at_max_depth_back():
    """A teacher whose depth sits at max_depth (the collapse seen on a cpu run) gets a gradient back."""
    torch.manual_seed(0)
    t = AFTeacher(min_depth=0.5, max_depth=300.0, loss_weights=TeacherLossWeights(scale_band=0.1))
    t.train()
    B, H, W = 2, 64, 64
    target, s1 = _shifted_pair(B, H, W, shift=2, seed=1)
    _, s0 = _shifted_pair(B, H, W, shift=2, seed=2)
    sources = torch.stack([s0, s1], dim=1)
    with torch.no_grad():
        for name, module in t.depth_decoder.convs.items():
            if name.startswith("dispconv_"):
                module.conv.bias.fill_(-30.0)  # sigmoid ~ 0: depth = max_depth everywhere
    _, terms = t.teacher_losses(target, sources, (-1, 1), _intrinsics(B, H, W), "depth")
    assert terms["scale_band"] == pytest.approx(math.log(300.0 / 80.0) ** 2, rel=1e-3)
    off = AFTeacher(min_depth=0.5, max_depth=300.0)  # AF-SfMLearner's weights: no scale band
    _, terms_off = off.teacher_losses(target, sources, (-1, 1), _intrinsics(B, H, W), "depth")
    assert "scale_band" not in terms_off


# ------------------------------------------------------------------------------------ two-view pose source
@pytest.fixture(scope="module")
def prior_batch() -> dict:
    """Two rendered lumen targets with sources 3 frames before and after, and their two-view poses (all
    trusted), as the batch keys of learning.batch."""
    from geometry.synthetic import render_sequence
    from geometry.two_view import prior_tensors, relative_pose

    r = render_sequence(scene="lumen", frames=16, size=(128, 96), seed=1000)
    K = torch.from_numpy(r.K).float()
    samples = []
    for t in range(3, len(r.images) - 3):
        frames = [r.images[t], r.images[t - 3], r.images[t + 3]]
        priors = [prior_tensors(relative_pose(frames[0], f, r.K), 256) for f in frames[1:]]
        if not all(p[1] for p in priors):
            continue
        samples.append(
            {
                "images": torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255,
                "K": K,
                "mask": torch.ones(1, 96, 128),
                "pose_prior": torch.stack([p[0] for p in priors]),
                "pose_prior_valid": torch.tensor([p[1] for p in priors]),
                "pose_prior_points": torch.stack([p[2] for p in priors]),
                "pose_prior_weights": torch.stack([p[3] for p in priors]),
            }
        )
    assert len(samples) >= 2
    return torch.utils.data.default_collate(samples[:2])


def _prior_losses(t: AFTeacher, batch: dict) -> dict:
    prior = {k: batch[k] for k in POSE_PRIOR_KEYS}
    images = batch["images"]
    _, terms = t.teacher_losses(
        images[:, 0], images[:, 1:3], (-1, 1), batch["K"], "depth", batch["mask"], prior
    )
    return terms


def test_two_view_pose_source_warps_with_the_fitted_prior_not_the_posenet(prior_batch):
    torch.manual_seed(0)
    teachers = {src: AFTeacher(pose_source=src) for src in ("two_view_drop", "posenet")}
    teachers["posenet"].load_state_dict(teachers["two_view_drop"].state_dict())
    before = {src: _prior_losses(t, prior_batch) for src, t in teachers.items()}
    for t in teachers.values():
        with torch.no_grad():
            for p in t.pose_net.parameters():
                p.add_(0.05 * torch.randn_like(p))
    after = {src: _prior_losses(t, prior_batch) for src, t in teachers.items()}
    # Every pair is trusted: the warp ignores the PoseNet, whose distance to the fitted pose is a loss term.
    assert before["two_view_drop"]["trusted_pairs"] == 1.0
    assert after["two_view_drop"]["reprojection"] == pytest.approx(
        before["two_view_drop"]["reprojection"], rel=1e-5
    )
    assert after["two_view_drop"]["pose_fit"] != pytest.approx(before["two_view_drop"]["pose_fit"], rel=1e-3)
    assert after["posenet"]["reprojection"] != pytest.approx(before["posenet"]["reprojection"], rel=1e-3)
    assert "pose_fit" not in before["posenet"]


def test_two_view_drop_leaves_untrusted_pairs_out_and_needs_the_prior(prior_batch):
    torch.manual_seed(0)
    t = AFTeacher(pose_source="two_view_drop")
    untrusted = dict(prior_batch, pose_prior_valid=torch.zeros_like(prior_batch["pose_prior_valid"]))
    terms = _prior_losses(t, untrusted)
    assert terms["trusted_pairs"] == 0.0 and terms["reprojection"] == 0.0 and terms["pose_fit"] == 0.0
    assert _prior_losses(t, prior_batch)["reprojection"] > 0
    images = prior_batch["images"]
    with pytest.raises(ValueError, match="two-view prior"):
        t.teacher_losses(images[:, 0], images[:, 1:3], (-1, 1), prior_batch["K"], "depth")
    with pytest.raises(ValueError, match="pose_source"):
        AFTeacher(pose_source="colmap")
