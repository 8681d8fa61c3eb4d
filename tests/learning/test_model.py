"""The full model's training step and its test-time inference (batch and streaming)."""

import numpy as np
import pytest
import torch

from geometry.keypoints import select_keypoints
from geometry.photometric import specular_mask
from geometry.synthetic import render_sequence
from geometry.trajectory import rotation_angle
from geometry.two_view import relative_pose, with_translation_length
from geometry.warp import near_light_gain, warp_image
from learning.inference import StreamingDepth, predict_batch
from learning.losses import LossWeights, illumination_decline_loss, median_align
from learning.model import ModelSettings, MultiFrameDepthModel
from learning.patchmatch import patch_photometric_loss


class _Teacher(torch.nn.Module):
    def predict_depth(self, x):
        return torch.linspace(10, 60, x.shape[-1]).expand(x.shape[0], 1, *x.shape[-2:]).clone()


def _batch(B=2, H=64, W=96, static=(True, False)):
    torch.manual_seed(0)
    imgs = torch.rand(B, 3, 3, H, W)
    kp, kv = select_keypoints(imgs[:, 0], 64)
    K = torch.tensor([[60.0, 0, 47.5], [0, 60, 31.5], [0, 0, 1]]).expand(B, 3, 3)
    return dict(
        images=imgs,
        images_aug=imgs,
        offsets=torch.tensor([[0, -1, 1]] * B),
        loss_sources=torch.tensor([[1, 2]] * B),
        lookup=torch.tensor([[1]] * B),
        lookup_valid=torch.ones(B, 1, dtype=torch.bool),
        static=torch.tensor(static),
        zero_cv=torch.zeros(B, dtype=torch.bool),
        K=K,
        mask=torch.ones(B, 1, H, W),
        keypoints_xy=kp,
        keypoints_valid=kv,
    )


NO_TEACHING = dict(cross_teaching=0.0, self_teaching=0.0)


@pytest.mark.parametrize(
    "settings, weights",
    [
        (dict(), dict()),
        (dict(cost_volume=False, patch="pixel"), NO_TEACHING),  # paper Table 3, row 1
        (dict(patch="pixel"), NO_TEACHING),  # row 2
        (dict(patch="fixed"), dict()),  # Table 5, PM
    ],
    ids=["full", "table3-row1", "table3-row2", "fixed-pm"],
)
def test_training_step_reaches_every_parameter(settings, weights):
    model = MultiFrameDepthModel(ModelSettings(num_bins=8, **settings)).train()
    w = LossWeights(**weights)
    total, log, _ = model.training_losses(_batch(), teacher=_Teacher(), weights=w)
    assert torch.isfinite(total) and set(log) - {"d_min", "d_max", "total"} == set(w.enabled_terms())
    total.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    # The offset generator's first conv gets no gradient while the zero-initialised last conv is zero.
    assert all(n.startswith("patchmatch.offset_generator.conv1") for n in missing), missing


def test_switched_off_terms_are_not_computed():
    """Weight 0 skips a term's forward pass: without a teacher, cross-teaching 0 trains; self-teaching 0
    leaves the appearance simulator's random stream untouched."""
    model = MultiFrameDepthModel(ModelSettings(num_bins=8)).train()
    torch.manual_seed(5)
    _, log, _ = model.training_losses(_batch(), teacher=None, weights=LossWeights(**NO_TEACHING))
    state = torch.get_rng_state()
    assert "cross_teaching" not in log and "self_teaching" not in log
    torch.manual_seed(5)
    model.training_losses(_batch(), teacher=_Teacher(), weights=LossWeights(cross_teaching=0.0))
    assert not torch.equal(torch.get_rng_state(), state)  # the simulator drew its random numbers


def test_pose_prior_term_pulls_only_the_pose_net():
    model = MultiFrameDepthModel(ModelSettings(num_bins=8)).train()
    weights = LossWeights(pose_prior=1.0)
    batch = _batch()
    with pytest.raises(ValueError, match="pose_prior"):
        model.training_losses(batch, teacher=_Teacher(), weights=weights)
    prior = torch.eye(4).expand(2, 2, 4, 4).clone()
    prior[:, 0, 2, 3], prior[:, 1, 2, 3] = 1.0, -1.0  # t-1 ahead of the target, t+1 behind
    batch.update(
        pose_prior=prior,
        pose_prior_valid=torch.ones(2, 2, dtype=torch.bool),
        pose_prior_points=torch.zeros(2, 2, 2, 8, 2),
        pose_prior_weights=torch.zeros(2, 2, 8),
    )
    _, log, _ = model.training_losses(batch, teacher=_Teacher(), weights=weights)
    assert log["pose_prior"] > 0
    model.zero_grad()
    from learning.losses import pose_prior_loss

    offsets = batch["offsets"][0]
    poses = model.predict_poses(batch["images_aug"], batch["offsets"])
    pose_prior_loss(torch.stack([poses[int(offsets[i])] for i in (1, 2)], 1), prior).backward()
    grads = {
        n.split(".")[0] for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0
    }
    assert grads == {"pose_net"}


def test_fitted_prior_length_warps_with_a_pose_the_posenet_does_not_move():
    """prior_pose_in_photometric: trusted pairs warp with the prior's rotation and direction and the length that
    the current depth fits to the prior's correspondences; the PoseNet only enters through the pose-prior term."""
    from geometry.camera import pose_from_axis_angle

    torch.manual_seed(0)
    settings = ModelSettings(num_bins=8, prior_pose_in_photometric=True)
    model = MultiFrameDepthModel(settings).train()
    batch = _batch()
    B, N = 2, 32
    prior = pose_from_axis_angle(torch.zeros(B * 2, 3), torch.tensor([[0.0, 0, -1], [0.0, 0, 1]] * B))
    points_a = torch.rand(B, 2, N, 2) * torch.tensor([90.0, 60.0])
    # Correspondences of a 10 mm wall moved 1 mm along z: a 50 mm depth map fits a 5 mm step, etc.
    K = batch["K"][0]
    centre = K[:2, 2]
    scale = torch.tensor([10.0 / 9.0, 10.0 / 11.0]).view(1, 2, 1, 1)  # z 10 -> 9 (ahead), 10 -> 11 (behind)
    points_b = centre + (points_a - centre) * scale
    batch.update(
        pose_prior=prior.view(B, 2, 4, 4),
        pose_prior_valid=torch.ones(B, 2, dtype=torch.bool),
        pose_prior_points=torch.stack([points_a, points_b], 2),
        pose_prior_weights=torch.ones(B, 2, N),
    )
    with torch.no_grad():
        poses = model.predict_poses(batch["images_aug"], batch["offsets"])
        sources, src_from_tgt, src_valid, zero_cv = model.cost_volume_inputs(
            batch, batch["images_aug"], poses
        )
        outputs = model.depth_net(
            batch["images_aug"][:, 0], sources, src_from_tgt, batch["K"], src_valid, zero_cv
        )
        used, fitted, trusted = model.photometric_poses(batch, outputs, poses)
    assert bool(trusted.all())
    depth = outputs[("depth", 0)]
    # Each depth map is one constant here only approximately, so compare the length to its median / 10.
    expected = depth.flatten(1).median(1).values / 10.0
    torch.testing.assert_close(used[:, 0, 2, 3], -expected, rtol=0.2, atol=0)
    torch.testing.assert_close(used[:, 1, 2, 3], expected, rtol=0.2, atol=0)
    torch.testing.assert_close(used[..., :3, :3], prior.view(B, 2, 4, 4)[..., :3, :3])
    _, log, _ = model.training_losses(batch, teacher=_Teacher(), weights=LossWeights(pose_prior=1.0))
    assert log["pose_prior"] > 0


def test_training_step_updates_learned_range_only_in_train_mode():
    model = MultiFrameDepthModel(ModelSettings(num_bins=8))
    r = model.depth_net.cost_volume.depth_range
    before = (float(r.d_min), float(r.d_max))
    model.train().training_losses(_batch(), teacher=_Teacher())
    assert (float(r.d_min), float(r.d_max)) != before
    after = (float(r.d_min), float(r.d_max))
    model.eval().training_losses(_batch(), teacher=_Teacher())
    assert (float(r.d_min), float(r.d_max)) == after


def test_freezing_late_keeps_the_pose_net_and_the_range_while_the_depth_net_learns():
    torch.manual_seed(0)
    model = MultiFrameDepthModel(ModelSettings(num_bins=8)).train()
    optim = torch.optim.Adam(model.parameters(), lr=1e-3)
    r = model.depth_net.cost_volume.depth_range

    def step() -> None:
        loss, _, _ = model.training_losses(_batch(), teacher=_Teacher())
        optim.zero_grad()
        loss.backward()
        optim.step()

    step()  # Adam has state for every parameter, as late in training
    model.freeze_pose_and_range()
    pose = [p.detach().clone() for p in model.pose_net.parameters()]
    depth = [p.detach().clone() for p in model.depth_net.parameters()]
    rng = (float(r.d_min), float(r.d_max))
    step()
    assert all(torch.equal(a, b) for a, b in zip(pose, model.pose_net.parameters()))
    assert model.train().training and not model.pose_net.training  # batch-norm statistics frozen too
    assert (float(r.d_min), float(r.d_max)) == rng
    assert any(not torch.equal(a, b) for a, b in zip(depth, model.depth_net.parameters()))


def test_cross_teaching_needs_a_teacher():
    model = MultiFrameDepthModel(ModelSettings(num_bins=8))
    with pytest.raises(ValueError, match="teacher"):
        model.training_losses(_batch(), teacher=None)


def test_streaming_equals_batch_forward_with_the_chained_poses():
    torch.manual_seed(0)
    model = MultiFrameDepthModel(ModelSettings(num_bins=8)).eval()
    H, W, V = 64, 96, 3
    K = torch.tensor([[[60.0, 0, 47.5], [0, 60, 31.5], [0, 0, 1]]])
    frames = torch.rand(6, 1, 3, H, W)
    stream = StreamingDepth(model, K, num_sources=V)
    results = [stream.push(f) for f in frames]
    assert [r["sources_used"] for r in results] == [0, 1, 2, 3, 3, 3]
    # Recompute frame 5 in one batched call with its 3 cached sources and the same (chained) poses.
    world = torch.stack([r["world_from_camera"] for r in results])
    src_idx = [2, 3, 4]
    src_from_tgt = torch.stack([torch.linalg.inv(world[i]) @ world[5] for i in src_idx])[None]
    with torch.no_grad():
        ref = model(frames[5], frames[src_idx].transpose(0, 1), src_from_tgt, K)["depth"]
    assert torch.allclose(results[5]["depth"], ref, rtol=1e-4, atol=1e-4)
    # Consecutive poses are the pose network's own estimate.
    with torch.no_grad():
        cur_from_prev = model.pose_net(frames[4], frames[5])
    assert torch.allclose(torch.linalg.inv(world[5]) @ world[4], cur_from_prev[0], atol=1e-4)
    assert set(results[5]["times"]) >= {"features", "pose", "cost_volume", "decoder", "encoder", "total"}


class _SidewaysPoses(torch.nn.Module):
    """A pose network stub: the n-th call says the camera moved ``steps[n]`` mm to the right."""

    def __init__(self, steps):
        super().__init__()
        self.steps = list(steps)

    def forward(self, earlier, later):
        T = torch.eye(4)[None].clone()
        T[0, 0, 3] = -self.steps.pop(0)  # later_from_earlier: points move left as the camera moves right
        return T


def test_streaming_lookup_by_frame_step_and_by_parallax():
    torch.manual_seed(0)
    model = MultiFrameDepthModel(ModelSettings(num_bins=8, d_min_init=10.0, d_max_init=150.0)).eval()
    K = torch.tensor([[[60.0, 0, 47.5], [0, 60, 31.5], [0, 0, 1]]])  # 15 px at the 1/4 matching features
    frames = torch.rand(6, 1, 3, 64, 96)
    # a frame step of 2: frames t-2, t-4; before they exist, those that do, else the earliest frame
    stream = StreamingDepth(model, K, num_sources=2, lookup=2)
    ages = [stream.push(f)["source_ages"] for f in frames]
    assert ages == [[], [1], [2], [2], [2, 4], [2, 4]]
    # by parallax: a slow drift, a jump, a pause. A sideways move of t mm sweeps 15 t (1/10 - 1/150) = 1.4 t px.
    model.pose_net = _SidewaysPoses([0.5, 0.5, 0.5, 2.0, 0.1])
    stream = StreamingDepth(model, K, num_sources=1, lookup="parallax", min_sweep_px=2.0)
    results = [stream.push(f) for f in frames]
    ages = [r["source_ages"] for r in results]
    # frame 2: none reaches 2 px, the widest (frame 0); frame 3: frame 0 (1.5 mm); frame 5: frame 3 (2.1 mm)
    assert ages == [[], [1], [2], [3], [1], [2]]
    assert results[5]["sweep_px"][0] == pytest.approx(15 * 2.1 * (1 / 10 - 1 / 150), rel=1e-3)
    # the chosen frame is the one the cost volume matched against
    world = [r["world_from_camera"] for r in results]
    with torch.no_grad():
        ref = model(frames[5], frames[3][None], (torch.linalg.inv(world[3]) @ world[5])[None, None], K)
    assert torch.allclose(results[5]["depth"], ref["depth"], atol=1e-4)
    with pytest.raises(ValueError, match="parallax"):
        StreamingDepth(model, K, lookup="far")
    # V - 1 above the default buffer of 8 frames widens the buffer (the V = 10 row of the sweep)
    assert StreamingDepth(model, K, num_sources=9, lookup="parallax").cache.maxlen == 9
    with pytest.raises(ValueError, match="buffer"):
        StreamingDepth(model, K, num_sources=9, lookup="parallax", buffer=4)
    # matching at 1/2 measures the sweep in its own pixels: twice the 1/4 figure
    half = MultiFrameDepthModel(
        ModelSettings(num_bins=8, d_min_init=10.0, d_max_init=150.0, matching="gradients", matching_stride=2)
    ).eval()
    half.pose_net = _SidewaysPoses([2.1])
    stream = StreamingDepth(half, K, num_sources=1, lookup="parallax")
    last = [stream.push(f) for f in frames[:2]][-1]
    assert last["sweep_px"][0] == pytest.approx(30 * 2.1 * (1 / 10 - 1 / 150), rel=1e-3)


def test_the_teacher_runs_as_a_single_frame_model():
    from learning.inference import SingleFrameModel
    from learning.teacher import AFTeacher

    torch.manual_seed(0)
    teacher = AFTeacher().freeze()
    single = SingleFrameModel(teacher).eval()
    K = torch.tensor([[[60.0, 0, 47.5], [0, 60, 31.5], [0, 0, 1]]])
    frames = torch.rand(3, 1, 3, 64, 96)
    stream = StreamingDepth(single, K, num_sources=0)
    results = [stream.push(f) for f in frames]
    with torch.no_grad():
        assert torch.equal(results[2]["depth"], teacher.predict_depth(frames[2]))
        cur_from_prev = teacher.pose_net(frames[1], frames[2])
    world = [r["world_from_camera"] for r in results]
    assert torch.allclose(torch.linalg.inv(world[2]) @ world[1], cur_from_prev[0], atol=1e-4)
    assert all(r["sources_used"] == 0 for r in results)
    assert set(results[2]["times"]) >= {"encoder", "pose", "decoder", "total"}
    with pytest.raises(ValueError, match="single-frame"):
        single(frames[0], frames[1][None], torch.eye(4)[None, None], K)


@pytest.mark.parametrize("V", [1, 4])
def test_predict_batch_any_number_of_sources(V):
    model = MultiFrameDepthModel(ModelSettings(num_bins=8)).eval()
    K = torch.tensor([[[60.0, 0, 47.5], [0, 60, 31.5], [0, 0, 1]]])
    out = predict_batch(model, torch.rand(1, 3, 64, 96), torch.rand(1, V, 3, 64, 96), K)
    assert out["depth"].shape == (1, 1, 64, 96) and out["src_from_tgt"].shape == (1, V, 4, 4)
    assert out["times"]["cost_volume"] > 0
    single = predict_batch(model, torch.rand(1, 3, 64, 96), None, K)
    assert single["src_from_tgt"] is None and single["times"]["cost_volume"] == 0


# ---------------------------------------------------------------------------------- defects of issue 12
def test_the_teacher_sees_the_frames_it_was_trained_on_not_the_colour_jittered_ones():
    seen = []

    class Recording(_Teacher):
        def predict_depth(self, x):
            seen.append(x.clone())
            return super().predict_depth(x)

    batch = _batch()
    batch["images_aug"] = (batch["images"] * 0.7 + 0.1).clamp(0, 1)  # a colour jitter
    MultiFrameDepthModel(ModelSettings(num_bins=8)).train().training_losses(batch, teacher=Recording())
    assert len(seen) == 1 and torch.equal(seen[0], batch["images"][:, 0])


def test_smoothness_is_averaged_over_the_scales_like_the_photometric_term():
    from learning.losses import smoothness_loss

    model = MultiFrameDepthModel(ModelSettings(num_bins=8)).eval()
    batch = _batch()
    weights = LossWeights(cross_teaching=0, self_teaching=0)
    _, log, outputs = model.training_losses(batch, weights=weights, update_range=False)
    scales = model.depth_net.scales
    with torch.no_grad():
        per_scale = [
            float(smoothness_loss(outputs[("disp", s)], batch["images"][:, 0])) / 2**s for s in scales
        ]
    assert log["smoothness"] == pytest.approx(sum(per_scale) / len(scales), rel=1e-5)


def test_the_static_camera_augmentation_keeps_the_predicted_pose():
    """ManyDepth: the lookup frames become the target, but the pose stays the predicted one."""
    model = MultiFrameDepthModel(ModelSettings(num_bins=8)).eval()
    batch = _batch(static=(True, False))
    with torch.no_grad():
        poses = model.predict_poses(batch["images_aug"], batch["offsets"])
        sources, src_from_tgt, _, _ = model.cost_volume_inputs(batch, batch["images_aug"], poses)
    assert torch.equal(sources[0, 0], batch["images_aug"][0, 0])  # static: the target itself
    assert torch.equal(sources[1, 0], batch["images_aug"][1, 1])
    torch.testing.assert_close(src_from_tgt[:, 0], poses[-1])  # the predicted pose, static or not
    assert not torch.allclose(src_from_tgt[0, 0], torch.eye(4))


def test_the_patch_mean_leaves_out_keypoints_that_no_source_sees():
    torch.manual_seed(3)
    model = MultiFrameDepthModel(ModelSettings(num_bins=8)).eval()
    B, H, W = 1, 64, 96
    batch = _batch(B=B, H=H, W=W, static=(False,))
    batch["images"] = torch.rand(B, 3, 3, H, W)
    xs = torch.cat([torch.linspace(8, 24, 16), torch.linspace(60, 88, 16)])  # left, right
    batch["keypoints_xy"] = torch.stack([xs, torch.full_like(xs, 32.0)], -1)[None]
    batch["keypoints_valid"] = torch.ones(B, 32, dtype=torch.bool)
    depth = torch.full((B, 1, H, W), 50.0)
    outputs = {("depth", s): depth for s in model.depth_net.scales}
    outputs["penultimate"] = torch.zeros(B, 16, H, W)
    # Both sources see the scene 24 mm to the left (29 px at 50 mm): the left keypoints leave their view.
    pose = torch.eye(4).repeat(B, 2, 1, 1)
    pose[..., 0, 3] = -24.0
    got = model.photometric_term(batch, outputs, {}, src_from_tgt=pose)
    support = model.patchmatch(outputs["penultimate"], batch["keypoints_xy"])
    args = (batch["images"][:, 0], batch["images"][:, 1:3], depth)
    kp = (batch["K"], batch["keypoints_xy"], batch["keypoints_valid"], support)
    _, per, counted = patch_photometric_loss(*args, pose, *kp, image_mask=batch["mask"], return_counted=True)
    _, ident = patch_photometric_loss(*args, torch.eye(4).expand_as(pose), *kp, image_mask=batch["mask"])
    assert not counted[0, :16].any() and counted[0, 16:].all()
    keep = counted & (per < ident)
    assert keep.any()
    assert float(got.detach()) == pytest.approx(float(per[keep].mean().detach()), rel=1e-5)
    # inside a region (the consistency mask's trusted pixels) only the keypoints there count
    region = torch.zeros(B, 1, H, W, dtype=torch.bool)
    region[..., 72:] = True
    inside = model.photometric_term(batch, outputs, {}, src_from_tgt=pose, region=region)
    there = keep & (batch["keypoints_xy"][..., 0] >= 71.5)
    assert there.any() and there.sum() < keep.sum()
    assert float(inside.detach()) == pytest.approx(float(per[there].mean().detach()), rel=1e-5)


def _plane_views(translation: tuple[float, float, float], brightest: float):
    """A smooth texture on a plane at 50 mm and the source camera's ``src_from_tgt`` translation: the
    batch, the source ``1,3,64,96``, the depth, the pose ``1,4,4`` and the outputs of every scale."""
    torch.manual_seed(0)
    B, H, W = 1, 64, 96
    batch = _batch(B=B, H=H, W=W, static=(False,))
    source = torch.nn.functional.interpolate(torch.rand(B, 3, 9, 13), size=(H, W), mode="bicubic")
    source = source.clamp(0.05, brightest)
    depth = torch.full((B, 1, H, W), 50.0)
    pose = torch.eye(4).repeat(B, 1, 1)
    pose[:, :3, 3] = torch.tensor(translation)
    outputs = {("depth", s): depth for s in range(4)}
    outputs["penultimate"] = torch.zeros(B, 16, H, W)
    return batch, source, depth, pose, outputs


@pytest.mark.parametrize("patch", ["learnable", "pixel"])
def test_light_falloff_lets_the_photometric_term_match_a_camera_that_carries_its_light(patch):
    # Both sources were taken 6 mm nearer a plane at 50 mm and are brighter by the near-light gain: with the
    # gain the true depth and pose explain the target far better than under brightness constancy.
    batch, source, depth, pose, outputs = _plane_views((0.0, 0.0, -6.0), brightest=0.95)
    warped, _ = warp_image(source, depth, pose, batch["K"])
    target = warped * near_light_gain(depth, pose, batch["K"], 1.0)
    batch["images"] = torch.stack([target, source, source], 1)
    batch["keypoints_xy"], batch["keypoints_valid"] = select_keypoints(target, 64)
    poses = pose[:, None].repeat(1, 2, 1, 1)
    terms = {}
    for light in (0.0, 1.0):
        model = MultiFrameDepthModel(ModelSettings(num_bins=8, patch=patch, light_falloff=light)).eval()
        terms[light] = float(model.photometric_term(batch, outputs, {}, src_from_tgt=poses).detach())
    assert terms[1.0] < 0.3 * terms[0.0]


@pytest.mark.parametrize("patch", ["learnable", "pixel"])
def test_specular_threshold_keeps_glints_out_of_the_photometric_term(patch):
    # A plane seen from two positions, with glints that stay where the light guide mirrors (they do not
    # move with the tissue, nor stay put): left out, the loss is what it is without glints; counted, it rises.
    batch, source, depth, pose, outputs = _plane_views((3.0, 0.0, 0.0), brightest=0.8)
    target, _ = warp_image(source, depth, pose, batch["K"])
    glinting = [x.clone() for x in (target, source)]
    for x, du in zip(glinting, (0, 5)):  # the tissue moves 3.6 px between the views, the glints 5
        for v in range(8, 56, 8):
            for u in range(8, 80, 8):
                x[..., v : v + 2, u + du : u + du + 2] = 1.0
    poses = pose[:, None].repeat(1, 2, 1, 1)

    def term(images, threshold):
        batch["images"] = torch.stack([images[0], images[1], images[1]], 1)
        usable = ~specular_mask(images[0], threshold) if threshold > 0 else None  # as the dataset selects
        batch["keypoints_xy"], batch["keypoints_valid"] = select_keypoints(images[0], 64, mask=usable)
        settings = ModelSettings(num_bins=8, patch=patch, specular_threshold=threshold)
        model = MultiFrameDepthModel(settings).eval()
        return float(model.photometric_term(batch, outputs, {}, src_from_tgt=poses).detach())

    clean, masked, counted = term((target, source), 0.9), term(glinting, 0.9), term(glinting, 0.0)
    assert masked == pytest.approx(clean, abs=2e-3)
    assert counted > clean + 5e-3


def test_the_illumination_term_scores_the_finest_depth_off_the_highlights():
    model = MultiFrameDepthModel(ModelSettings(num_bins=8, specular_threshold=0.9)).train()
    batch = _batch()
    batch["images"][:, 0, :, 10:14, 20:24] = 1.0  # a glint on each target
    weights = LossWeights(illumination=0.05, **NO_TEACHING)
    torch.manual_seed(0)
    _, log, outputs = model.training_losses(batch, teacher=None, weights=weights)
    target = batch["images"][:, 0]
    lit = batch["mask"] * ~specular_mask(target, 0.9)
    expected = illumination_decline_loss(target, outputs["depth"].detach(), batch["K"], 2.2, lit)
    assert log["illumination"] == pytest.approx(float(expected), rel=1e-5)
    assert log["illumination"] != pytest.approx(
        float(illumination_decline_loss(target, outputs["depth"].detach(), batch["K"], 2.2, batch["mask"])),
        rel=1e-4,
    )


def test_the_illumination_term_leaves_out_the_cos_without_normals():
    batch = _batch()
    weights = LossWeights(illumination=0.05, **NO_TEACHING)
    logs = {}
    for normals in (True, False):
        torch.manual_seed(0)  # the same weights, so the same depth: only the term differs
        model = MultiFrameDepthModel(ModelSettings(num_bins=8, illumination_normals=normals)).train()
        torch.manual_seed(0)
        _, logs[normals], outputs = model.training_losses(batch, teacher=None, weights=weights)
        depth, target = outputs["depth"].detach(), batch["images"][:, 0]
        expected = illumination_decline_loss(
            target, depth, batch["K"], 2.2, batch["mask"], use_normals=normals
        )
        assert logs[normals]["illumination"] == pytest.approx(float(expected), rel=1e-5)
    assert logs[False]["illumination"] != pytest.approx(logs[True]["illumination"], rel=1e-4)


def test_consistency_mask_moves_cross_teaching_to_the_untrusted_pixels():
    torch.manual_seed(0)
    settings = dict(num_bins=8, d_min_init=5.0, d_max_init=80.0)
    dense = MultiFrameDepthModel(ModelSettings(**settings))
    masked = MultiFrameDepthModel(ModelSettings(**settings, consistency_mask=True))
    masked.load_state_dict(dense.state_dict())
    batch = _batch(static=(True, False))
    weights = LossWeights(self_teaching=0.0, cross_teaching=0.5)
    _, log_dense, _ = dense.eval().training_losses(batch, _Teacher(), weights)
    _, log_masked, out = masked.eval().training_losses(batch, _Teacher(), weights)
    # the static-camera sample is never trusted; the masked term is a part of the dense one
    assert 0 <= log_masked["cv_trusted"] <= 0.5 and "cv_trusted" not in log_dense
    assert log_masked["cross_teaching"] <= log_dense["cross_teaching"] + 1e-6
    trusted = masked.cost_volume_trust(batch, out, _Teacher().predict_depth(batch["images"][:, 0]))
    assert not trusted[0].any()
    assert log_masked["cv_trusted"] == pytest.approx(float(trusted.float().mean()))


def test_the_range_can_follow_the_teachers_depth_in_the_students_scale():
    """ManyDepth's range: the single-frame network's depth extremes (median-aligned to the student), widened."""
    torch.manual_seed(0)
    settings = dict(num_bins=8, range_momentum=0.0, range_margin=0.1, range_source="teacher")
    model = MultiFrameDepthModel(ModelSettings(**settings)).train()
    batch = _batch(static=(False, False))
    weights = LossWeights(self_teaching=0.0, cross_teaching=0.5)
    _, _, out = model.training_losses(batch, _Teacher(), weights)
    teacher = _Teacher().predict_depth(batch["images"][:, 0])
    aligned = median_align(teacher, out["depth"].detach())
    lo = aligned.flatten(1).amin(1).mean() * 0.9
    hi = aligned.flatten(1).amax(1).mean() * 1.1
    r = model.depth_net.cost_volume.depth_range
    assert float(r.d_min) == pytest.approx(float(lo), rel=1e-5) and float(r.d_max) == pytest.approx(
        float(hi), rel=1e-5
    )
    # the teacher's spread (60 / 10), not the untrained student's nearly constant depth
    assert float(r.d_max) / float(r.d_min) > 6.0
    with pytest.raises(ValueError, match="range_source"):
        ModelSettings(range_source="colmap")


def _rotation_z(angle: float) -> torch.Tensor:
    T = torch.eye(4)
    T[0, 0] = T[1, 1] = torch.cos(torch.tensor(angle))
    T[0, 1] = -torch.sin(torch.tensor(angle))
    T[1, 0] = torch.sin(torch.tensor(angle))
    return T


@pytest.mark.parametrize("mode", ["posenet", "two_view"])
def test_two_view_cost_volume_poses_take_the_trusted_prior_with_the_posenet_length(mode):
    """The cost volume warps as the photometric term does: the classical rotation and direction where the
    lookup frame's prior is trusted, the PoseNet's length; the PoseNet's pose where it is not."""
    torch.manual_seed(0)
    model = MultiFrameDepthModel(ModelSettings(num_bins=8, cost_volume_poses=mode)).eval()
    batch = _batch(static=(False, False))
    prior = torch.eye(4).repeat(2, 2, 1, 1)
    prior[:, 0] = _rotation_z(0.1)
    prior[:, 0, :3, 3] = torch.tensor([0.0, 0.6, -0.8])  # unit translation, as the dataset's
    batch["pose_prior"] = prior
    batch["pose_prior_valid"] = torch.tensor([[True, True], [False, True]])
    with torch.no_grad():
        poses = model.predict_poses(batch["images_aug"], batch["offsets"])
        _, src_from_tgt, _, _ = model.cost_volume_inputs(batch, batch["images_aug"], poses)
    posenet = poses[-1]
    if mode == "posenet":
        torch.testing.assert_close(src_from_tgt[:, 0], posenet)
        return
    length = posenet[0, :3, 3].norm()
    torch.testing.assert_close(src_from_tgt[0, 0, :3, :3], prior[0, 0, :3, :3])
    torch.testing.assert_close(src_from_tgt[0, 0, :3, 3], prior[0, 0, :3, 3] * length)
    torch.testing.assert_close(src_from_tgt[1, 0], posenet[1])  # not trusted: the PoseNet's pose
    assert not torch.allclose(src_from_tgt[0, 0], posenet[0], atol=1e-3)


def test_streaming_with_two_view_cost_volume_poses_matches_with_the_classical_pose():
    seq = render_sequence(scene="lumen", frames=8, size=(128, 96), seed=1000)
    K = torch.from_numpy(seq.K).float()[None]
    frames = [torch.from_numpy(im).permute(2, 0, 1)[None].float() / 255 for im in seq.images]
    torch.manual_seed(0)
    model = MultiFrameDepthModel(ModelSettings(num_bins=8, cost_volume_poses="two_view")).eval()
    stream = StreamingDepth(model, K, num_sources=1, lookup=3, mask=seq.mask)
    results = [stream.push(f) for f in frames]
    assert results[0]["two_view_sources"] == 0  # no source yet
    t = next(i for i in range(3, 8) if results[i]["two_view_sources"] == 1)
    world = [r["world_from_camera"] for r in results]
    chained = torch.linalg.inv(world[t - 3]) @ world[t]
    image = lambda i: frames[i][0].permute(1, 2, 0).numpy()  # noqa: E731
    est = relative_pose(image(t), image(t - 3), seq.K.astype(float), mask=seq.mask)
    assert est.ok
    classical = with_translation_length(torch.from_numpy(est.b_from_a).float(), chained[:3, 3].norm())
    with torch.no_grad():
        run = lambda pose: model(frames[t], frames[t - 3][None], pose[None, None], K)["depth"]  # noqa: E731
        with_classical, with_chained = run(classical), run(chained)
    torch.testing.assert_close(results[t]["depth"], with_classical, atol=1e-4, rtol=1e-4)
    assert not torch.allclose(with_classical, with_chained, atol=1e-4)
    # and the classical rotation and direction are the true ones
    true = torch.from_numpy(np.linalg.inv(seq.world_from_camera[t - 3]) @ seq.world_from_camera[t]).float()
    assert float(rotation_angle((classical[:3, :3] @ true[:3, :3].T).numpy())) < 0.05
    cos = torch.nn.functional.cosine_similarity(classical[:3, 3], true[:3, 3], dim=0)
    assert float(cos) > 0.9


def test_a_posenet_student_streams_without_classical_poses():
    torch.manual_seed(0)
    model = MultiFrameDepthModel(ModelSettings(num_bins=8)).eval()
    K = torch.tensor([[[60.0, 0, 47.5], [0, 60, 31.5], [0, 0, 1]]])
    stream = StreamingDepth(model, K, num_sources=1)
    assert not stream.two_view
    assert [stream.push(torch.rand(1, 3, 64, 96))["two_view_sources"] for _ in range(3)] == [0, 0, 0]
