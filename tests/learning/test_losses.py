import math

import pytest
import torch

from geometry.photometric import edge_aware_smoothness
from learning.losses import (
    TERM_NAMES,
    LossWeights,
    cost_volume_trust,
    cross_teaching_loss,
    illumination_decline_loss,
    masked_cross_teaching_loss,
    median_align,
    min_reprojection_loss,
    pose_prior_loss,
    scale_band_loss,
    self_teaching_loss,
    smoothness_loss,
    sparse_depth_loss,
    total_loss,
)


def _depth(B=2, H=12, W=16, seed=0, lo=20.0, hi=120.0):
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(B, 1, H, W, generator=g)


# ---------------------------------------------------------------- median alignment


def test_median_align_matches_per_image_median_over_mask():
    src, ref = _depth(seed=1), _depth(seed=2)
    mask = torch.rand(src.shape, generator=torch.Generator().manual_seed(3)) > 0.3
    out = median_align(src, ref, mask)
    for b in range(src.shape[0]):
        m = mask[b]
        torch.testing.assert_close(out[b][m].median(), ref[b][m].median())
        ratio = ref[b][m].median() / src[b][m].median()
        torch.testing.assert_close(out[b], src[b] * ratio)  # a pure per-image scale


def test_median_align_ignores_masked_outliers_and_empty_images_stay_unscaled():
    ref = torch.full((2, 1, 4, 4), 10.0)
    src = torch.full((2, 1, 4, 4), 2.0)
    src[:, :, 0, :] = 1000.0  # outliers, masked out
    mask = torch.ones_like(src, dtype=torch.bool)
    mask[:, :, 0, :] = False
    mask[1] = False  # image 1 has no valid pixel
    out = median_align(src, ref, mask)
    torch.testing.assert_close(out[0, 0, 1:], torch.full((3, 4), 10.0))
    torch.testing.assert_close(out[1], src[1])


# ---------------------------------------------------------------- cross-teaching


def test_cross_teaching_zero_on_identical_and_on_scaled_teacher():
    d = _depth()
    assert cross_teaching_loss(d, d).item() == pytest.approx(0.0, abs=1e-7)
    assert cross_teaching_loss(d, 3.5 * d).item() == pytest.approx(0.0, abs=1e-6)


def test_cross_teaching_hand_value_and_positive():
    student = torch.tensor([[[[1.0, 3.0]]]])
    teacher = torch.tensor([[[[2.0, 2.0]]]])
    # medians: student 1 (lower median of two), teacher 2 -> aligned teacher 1, 1
    # loss = mean(|1-1|/2, |3-1|/4) = 0.25
    assert cross_teaching_loss(student, teacher).item() == pytest.approx(0.25)
    assert cross_teaching_loss(_depth(seed=0), _depth(seed=1)).item() > 0.05


def test_cross_teaching_invariant_to_teacher_scale():
    student, teacher = _depth(seed=0), _depth(seed=1)
    mask = torch.rand(student.shape, generator=torch.Generator().manual_seed(4)) > 0.5
    base = cross_teaching_loss(student, teacher, mask)
    torch.testing.assert_close(cross_teaching_loss(student, 7.0 * teacher, mask), base)
    torch.testing.assert_close(cross_teaching_loss(student, 0.01 * teacher, mask), base)


def test_cross_teaching_gradient_reaches_student_only():
    student = _depth(seed=0).requires_grad_()
    teacher = _depth(seed=1).requires_grad_()
    cross_teaching_loss(student, teacher).backward()
    assert teacher.grad is None
    assert student.grad is not None and student.grad.abs().sum() > 0


def test_cross_teaching_mask_excludes_pixels():
    student, teacher = _depth(seed=0), _depth(seed=1)
    mask = torch.zeros_like(student, dtype=torch.bool)
    mask[:, :, :6] = True
    wild = teacher.clone()
    wild[:, :, 6:] = 1e4  # only outside the mask
    torch.testing.assert_close(
        cross_teaching_loss(student, wild, mask), cross_teaching_loss(student, teacher, mask)
    )


# ---------------------------------------------------------------- self-teaching


def test_cost_volume_trust_by_hand():
    """Trusted: the lowest-cost depth within a factor 2 of the teacher's (aligned to the student's scale),
    a lookup frame sees the pixel, and the sample's cost volume is real."""
    student = torch.full((2, 1, 1, 5), 20.0)
    teacher = torch.full((2, 1, 1, 5), 200.0)  # ten times the student's scale: aligned to 20 first
    matching = torch.tensor([20.0, 39.0, 41.0, 10.5, 9.5]).view(1, 1, 1, 5).repeat(2, 1, 1, 1)
    seen = torch.ones(2, 1, 1, 5, dtype=torch.bool)
    seen[0, 0, 0, 0] = False
    trusted = cost_volume_trust(matching, teacher, student, seen, torch.tensor([True, False]))
    assert trusted[0, 0, 0].tolist() == [False, True, False, True, False]
    assert not trusted[1].any()  # an augmented sample: nothing trusted
    mask = torch.ones(2, 1, 1, 5)
    mask[0, 0, 0, 1] = 0
    assert not cost_volume_trust(matching, teacher, student, seen, torch.tensor([True, True]), mask)[
        0, 0, 0, 1
    ]


def test_masked_cross_teaching_counts_untrusted_pixels_over_all_pixels():
    torch.manual_seed(0)
    student, teacher = torch.rand(2, 1, 4, 4) + 0.5, torch.rand(2, 1, 4, 4) + 0.5
    everywhere = masked_cross_teaching_loss(student, teacher, torch.ones(2, 1, 4, 4, dtype=torch.bool))
    assert everywhere == pytest.approx(cross_teaching_loss(student, teacher).item(), rel=1e-6)
    assert masked_cross_teaching_loss(student, teacher, torch.zeros(2, 1, 4, 4, dtype=torch.bool)) == 0
    half = torch.zeros(2, 1, 4, 4, dtype=torch.bool)
    half[..., :2] = True
    aligned = median_align(teacher, student)
    by_hand = ((student - aligned).abs() / (student + aligned))[..., :2].sum() / 32
    assert masked_cross_teaching_loss(student, teacher, half) == pytest.approx(by_hand.item(), rel=1e-6)


def test_self_teaching_zero_on_identical_positive_otherwise():
    d = _depth()
    ones = torch.ones_like(d)
    assert self_teaching_loss(d, d.clone(), ones).item() == 0.0
    assert self_teaching_loss(d, _depth(seed=5), ones).item() > 0.05


def test_self_teaching_hand_value_and_ignores_masked_pixels():
    depth = torch.tensor([[[[1.0, 1.0, 1.0]]]])
    aug = torch.tensor([[[[3.0, 1.0, 500.0]]]])
    mask = torch.tensor([[[[1.0, 1.0, 0.0]]]])
    # (|1-3|/4 + 0) / 2 valid pixels = 0.25; the masked 500 does not count
    assert self_teaching_loss(depth, aug, mask).item() == pytest.approx(0.25)
    aug_changed = aug.clone()
    aug_changed[..., 2] = 0.01
    assert self_teaching_loss(depth, aug_changed, mask).item() == pytest.approx(0.25)


def test_self_teaching_gradient_only_to_augmented_branch_and_not_at_masked_pixels():
    depth = _depth(seed=0).requires_grad_()
    aug = _depth(seed=1).requires_grad_()
    mask = torch.ones_like(depth)
    mask[:, :, :4] = 0
    self_teaching_loss(depth, aug, mask).backward()
    assert depth.grad is None
    assert torch.all(aug.grad[:, :, :4] == 0)
    assert torch.all(aug.grad[:, :, 4:] != 0)


# ---------------------------------------------------------------- smoothness and reprojection


def test_smoothness_zero_for_constant_disp_and_positive_for_ramp():
    img = torch.rand(2, 3, 12, 16)
    assert smoothness_loss(torch.full((2, 1, 12, 16), 0.3), img).item() == 0.0
    ramp = torch.linspace(0.1, 1.0, 16).view(1, 1, 1, 16).expand(2, 1, 12, 16)
    assert smoothness_loss(ramp, img).item() > 0


def test_smoothness_scale_invariant_edge_aware_and_resizes_image():
    disp = torch.rand(1, 1, 8, 8)
    flat = torch.zeros(1, 3, 8, 8)
    torch.testing.assert_close(smoothness_loss(5.0 * disp, flat), smoothness_loss(disp, flat))
    edges = torch.rand(1, 3, 8, 8)
    assert smoothness_loss(disp, edges) < smoothness_loss(disp, flat)  # image edges lower the penalty
    big = torch.rand(1, 3, 16, 16)
    small = torch.nn.functional.interpolate(big, size=(8, 8), mode="area")
    torch.testing.assert_close(smoothness_loss(disp, big), edge_aware_smoothness(disp, small))


def test_min_reprojection_picks_best_source_and_honours_validity():
    target = torch.rand(1, 3, 10, 10, generator=torch.Generator().manual_seed(0))
    other = torch.rand(1, 3, 10, 10, generator=torch.Generator().manual_seed(1))
    assert min_reprojection_loss(target, torch.stack([other, target], 1)).item() == pytest.approx(
        0.0, abs=1e-6
    )
    assert min_reprojection_loss(target, torch.stack([other, other], 1)).item() > 0.05
    valid = torch.ones(1, 2, 1, 10, 10)
    valid[:, 1] = 0  # the perfect source is invalid everywhere -> the other is used
    bad = min_reprojection_loss(target, torch.stack([other, target], 1), valid)
    torch.testing.assert_close(bad, min_reprojection_loss(target, other.unsqueeze(1)))
    fov = torch.zeros(1, 1, 10, 10)
    assert min_reprojection_loss(target, other.unsqueeze(1), image_mask=fov).item() == 0.0


# ---------------------------------------------------------------- the weighted total


def _terms():
    return {
        "patch": torch.tensor(0.7, requires_grad=True),
        "cross_teaching": torch.tensor(0.3, requires_grad=True),
        "self_teaching": torch.tensor(0.2, requires_grad=True),
        "smoothness": torch.tensor(1.5, requires_grad=True),
        "scale_band": torch.tensor(0.5, requires_grad=True),
        "pose_prior": torch.tensor(0.25, requires_grad=True),
    }


def test_total_matches_hand_sum_with_paper_weights():
    terms = _terms()
    total, log = total_loss(terms, LossWeights(scale_band=0.1))
    expected = 1.0 * 0.7 + 0.02 * 0.3 + 0.002 * 0.2 + 1e-4 * 1.5 + 0.1 * 0.5  # pose prior off by default
    assert total.item() == pytest.approx(expected, rel=1e-6)
    assert log["total"] == pytest.approx(expected, rel=1e-6)
    assert log["cross_teaching"] == pytest.approx(0.3)
    total.backward()
    assert terms["self_teaching"].grad.item() == pytest.approx(0.002)
    assert terms["smoothness"].grad.item() == pytest.approx(1e-4)
    assert terms["scale_band"].grad.item() == pytest.approx(0.1)


def test_switched_off_terms_contribute_nothing_and_need_not_be_present():
    terms = _terms()
    weights = LossWeights(cross_teaching=0, self_teaching=0)  # the paper's: no scale band, no pose prior
    total, log = total_loss(terms, weights)
    assert total.item() == pytest.approx(0.7 + 1e-4 * 1.5, rel=1e-6)
    assert set(log) == {"patch", "smoothness", "total"}
    total.backward()
    assert terms["cross_teaching"].grad is None and terms["self_teaching"].grad is None
    only = {"patch": torch.tensor(2.0), "smoothness": torch.tensor(1.0)}
    total2, _ = total_loss(only, LossWeights(smoothness=0.5, cross_teaching=0, self_teaching=0))
    assert total2.item() == pytest.approx(2.5)
    patch_only = LossWeights(cross_teaching=0, self_teaching=0, smoothness=0)
    assert total_loss({"patch": torch.tensor(2.0)}, patch_only)[0].item() == 2.0
    assert patch_only.enabled_terms() == ("patch",)
    assert (
        LossWeights(pose_prior=1, scale_band=1, sparse_depth=1, illumination=1).enabled_terms() == TERM_NAMES
    )
    with pytest.raises(ValueError, match="nothing to train"):
        total_loss({}, LossWeights(*(0.0,) * 6))
    with pytest.raises(ValueError, match=">= 0"):
        LossWeights(smoothness=-1.0)


def test_total_rejects_missing_and_unknown_terms():
    with pytest.raises(ValueError, match="self_teaching"):
        total_loss(
            {"patch": torch.tensor(1.0), "cross_teaching": torch.tensor(1.0), "smoothness": torch.tensor(1.0)}
        )
    with pytest.raises(ValueError, match="unknown"):
        total_loss({**_terms(), "cross_teach": torch.tensor(1.0)})
    with pytest.raises(ValueError, match="scalar"):
        total_loss({**_terms(), "patch": torch.ones(2)})


def test_scale_band_is_zero_inside_and_squared_log_distance_outside():
    depth = torch.full((2, 1, 4, 5), 40.0)
    assert scale_band_loss(depth, (20.0, 80.0)).item() == 0.0
    # Medians 10 and 40 mm: mean log median = log 20, on the band's edge.
    depth[0] = 10.0
    assert scale_band_loss(depth, (20.0, 80.0)).item() == pytest.approx(0.0, abs=1e-10)
    depth[1] = 10.0
    assert scale_band_loss(depth, (20.0, 80.0)).item() == pytest.approx(math.log(2) ** 2, rel=1e-5)
    far = torch.full((1, 1, 4, 5), 320.0, requires_grad=True)
    loss = scale_band_loss(far, (20.0, 80.0))
    assert loss.item() == pytest.approx(math.log(4) ** 2, rel=1e-5)
    loss.backward()
    assert far.grad.sum().item() > 0  # gradient descent lowers the depth
    # Pixels outside the mask do not move the median.
    masked = torch.full((1, 1, 4, 5), 40.0)
    masked[..., :3] = 1000.0
    mask = torch.ones_like(masked)
    mask[..., :3] = 0
    assert scale_band_loss(masked, (20.0, 80.0), mask).item() == 0.0
    assert scale_band_loss(masked, (20.0, 80.0)).item() > 0.0
    with pytest.raises(ValueError, match="band"):
        scale_band_loss(depth, (80.0, 20.0))


def _rt(axis_angle, t):
    from geometry.camera import pose_from_axis_angle

    return pose_from_axis_angle(torch.tensor([axis_angle]), torch.tensor([t]))[0]


def test_pose_prior_ignores_scale_and_measures_angles():
    prior = torch.stack([_rt((0.0, 0.02, 0.0), (0.0, 0.0, 1.0)), _rt((0.01, 0.0, 0.0), (1.0, 0.0, 0.0))])[
        None
    ]
    same_up_to_scale = prior.clone()
    same_up_to_scale[..., :3, 3] *= 3.7
    assert pose_prior_loss(same_up_to_scale, prior).item() < 1e-3
    # 10 degrees off in translation direction only: chord 2 sin(5 deg); rotation chord sin(theta/2).
    turned = prior.clone()
    a = math.radians(10)
    turned[0, 0, :3, 3] = torch.tensor([math.sin(a), 0.0, math.cos(a)])
    expected = 2 * math.sin(a / 2) / 2  # one of the two poses is off
    assert pose_prior_loss(turned, prior).item() == pytest.approx(expected, abs=2e-3)
    rotated = prior.clone()
    rotated[0, 1] = _rt((0.01 + 0.1, 0.0, 0.0), (1.0, 0.0, 0.0))
    assert pose_prior_loss(rotated, prior).item() == pytest.approx(math.sin(0.05) / 2, abs=2e-3)
    # Invalid priors do not count; gradients reach the prediction.
    pred = turned.clone().requires_grad_(True)
    assert pose_prior_loss(pred, prior, torch.tensor([[False, True]])).item() < 1e-3
    pose_prior_loss(pred, prior).backward()
    assert pred.grad[0, 0].abs().sum() > 0
    with pytest.raises(ValueError, match="prior"):
        pose_prior_loss(prior, prior[:, :1])


def test_min_reprojection_auto_mask_drops_pixels_the_unwarped_source_explains():
    torch.manual_seed(0)
    target = torch.rand(1, 3, 16, 16)
    good = target.clone()
    good[..., :8] = torch.rand(1, 3, 16, 8)  # left half: the warp is wrong there
    unwarped = torch.rand(1, 3, 16, 16)
    unwarped[..., :8] = target[..., :8]  # ... and the unwarped source matches it (a static region)
    plain = min_reprojection_loss(target, good[:, None])
    masked = min_reprojection_loss(target, good[:, None], identity=unwarped[:, None])
    assert plain > 0.05
    assert masked < 0.2 * plain  # only the right half, where the warp is right, is left


# ---------------------------------------------------------------- sparse SfM depth


def _sparse_points(B=2, N=20, H=12, W=16, seed=1):
    g = torch.Generator().manual_seed(seed)
    xy = torch.stack([torch.rand(B, N, generator=g) * (W - 1), torch.rand(B, N, generator=g) * (H - 1)], -1)
    return xy, torch.ones(B, N, dtype=torch.bool)


def test_sparse_depth_is_zero_for_any_scale_of_the_reference_and_matches_a_hand_value():
    depth = _depth()
    B, _, H, W = depth.shape
    xy, valid = _sparse_points()
    # the reference at integer pixels: bilinear sampling is then exact
    xy = xy.round()
    at = depth[torch.arange(B)[:, None], 0, xy[..., 1].long(), xy[..., 0].long()]
    assert sparse_depth_loss(depth, xy, at / 7.0, valid).item() == pytest.approx(0.0, abs=1e-6)
    # one image's references perturbed: the mean |log ratio - its median| by hand
    g = torch.Generator().manual_seed(3)
    factor = torch.exp(0.2 * torch.randn(B, xy.shape[1], generator=g))
    ref = at * factor * 3.0
    r = (at.log() - ref.log()).double()
    hand = (r - r.median(dim=1, keepdim=True).values).abs().mean()
    assert sparse_depth_loss(depth, xy, ref, valid).item() == pytest.approx(hand.item(), rel=1e-5)


def test_sparse_depth_samples_between_pixels_and_drops_invalid_outside_and_thin_images():
    H, W = 8, 10
    depth = (1.0 + torch.arange(W, dtype=torch.float32)).expand(1, 1, H, W).clone()  # depth = 1 + x
    xy = torch.tensor([[[2.5, 3.0], [4.25, 1.0], [7.0, 6.5], [0.0, 0.0], [5.5, 2.0], [20.0, 1.0]]])
    ref = 1.0 + xy[..., 0]  # exactly the bilinear value at each point
    valid = torch.ones(1, 6, dtype=torch.bool)
    ref_bad = ref.clone()
    ref_bad[0, 5] = 1e3  # outside the image: ignored
    assert sparse_depth_loss(depth, xy, ref_bad, valid).item() == pytest.approx(0.0, abs=1e-6)
    ref_bad[0, 0] = 1e3  # inside and valid: counted
    assert sparse_depth_loss(depth, xy, ref_bad, valid).item() > 0.5
    valid[0, 0] = False  # marked padding: ignored again
    assert sparse_depth_loss(depth, xy, ref_bad, valid).item() == pytest.approx(0.0, abs=1e-6)
    # fewer than min_points usable points: the image does not count (0 with a graph)
    d = depth.clone().requires_grad_(True)
    loss = sparse_depth_loss(d, xy, ref_bad, valid, min_points=6)
    assert loss.item() == 0.0 and loss.requires_grad
    with pytest.raises(ValueError, match="points_xy"):
        sparse_depth_loss(depth, xy[0], ref, valid)


def test_sparse_depth_gradient_pulls_only_the_sampled_pixels_toward_the_reference_shape():
    depth = _depth(B=1).double().requires_grad_(True)
    xy = torch.tensor([[[3.0, 4.0], [8.0, 2.0], [12.0, 9.0], [5.0, 10.0], [14.0, 6.0]]], dtype=torch.double)
    at = depth.detach()[0, 0, xy[0, :, 1].long(), xy[0, :, 0].long()][None]
    ref = at.clone()
    ref[0, 0] *= 1.5  # the first point should be deeper
    loss = sparse_depth_loss(depth, xy, ref, torch.ones(1, 5, dtype=torch.bool))
    loss.backward()
    grad = depth.grad[0, 0]
    assert grad[4, 3] < 0  # gradient descent raises the too-shallow point
    touched = torch.zeros_like(grad, dtype=torch.bool)
    touched[xy[0, :, 1].long(), xy[0, :, 0].long()] = True
    assert (grad[~touched] == 0).all()
    torch.autograd.gradcheck(
        lambda d: sparse_depth_loss(d, xy + 0.3, ref, torch.ones(1, 5, dtype=torch.bool)),
        (depth.detach().clone().requires_grad_(True),),
    )


def _lit_tilted_plane(H=48, W=64, f=50.0, gamma=2.2):
    """A tilted Lambertian plane under a light at the camera centre, displayed with ``gamma``: image and
    its true depth (``1,3,H,W``, ``1,1,H,W``) and K."""
    K = torch.tensor([[[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]]])
    v, u = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    rays = torch.stack([(u - K[0, 0, 2]) / f, (v - K[0, 1, 2]) / f, torch.ones_like(u)])  # z = 1
    normal = torch.tensor([0.4, 0.25, -1.0])
    normal = normal / normal.norm()
    t = -30.0 / (normal[:, None, None] * rays).sum(0)  # the plane n.X = -30 (mm)
    points = rays * t
    r = points.norm(dim=0)
    cos = (-(normal[:, None, None] * points).sum(0) / r).abs()
    radiance = 400.0 * 0.6 * cos / r**2
    image = (radiance.clamp(max=0.98**gamma) ** (1 / gamma)).expand(3, H, W)[None]
    return image, points[2][None, None], K


def test_illumination_decline_prefers_the_depth_that_explains_the_shading():
    image, depth, K = _lit_tilted_plane()
    assert 0.1 < image.min() and image.max() < 0.99  # every pixel counts
    at_truth = illumination_decline_loss(image, depth, K, gamma=2.2)
    assert at_truth < 0.01
    # free of the scale (the gain and the albedo absorb it) ...
    assert illumination_decline_loss(image, 3 * depth, K, gamma=2.2) == pytest.approx(
        float(at_truth), abs=1e-4
    )
    # ... but not of the depth's contrast
    med = depth.median()
    for contrast in (0.5, 1.5):
        wrong = med * (depth / med) ** contrast
        assert illumination_decline_loss(image, wrong, K, gamma=2.2) > at_truth + 0.02
    assert (
        illumination_decline_loss(image, torch.full_like(depth, float(med)), K, gamma=2.2) > at_truth + 0.05
    )


def test_illumination_decline_counts_only_lit_unclipped_pixels_and_reaches_the_depth():
    image, depth, K = _lit_tilted_plane()
    mask = torch.zeros_like(depth)
    assert float(illumination_decline_loss(image, depth * 0.5 + 10, K, mask=mask)) == 0.0
    dark = image.clone()
    dark[..., :, : image.shape[-1] // 2] = 0.01  # below the dark floor: not counted, not wrong
    left_out = illumination_decline_loss(dark, depth, K, gamma=2.2)
    assert left_out < 0.01
    d = depth.clone().requires_grad_()
    illumination_decline_loss(image, d * (1 + 0.1 * torch.rand_like(d)), K).backward()
    assert d.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="image must be B,3,H,W"):
        illumination_decline_loss(image[:, :1], depth, K)


def test_illumination_decline_free_gamma_fits_a_camera_of_unknown_gamma():
    # Shown with gamma 1.2, the shading has more contrast than gamma 2.2 reads into it: the fixed-gamma term
    # scores a depth of exaggerated contrast (log depth x 2.2 / 1.2) below the truth; the free gamma (1.2 is
    # one of the 7 tried) scores the truth best, a constant depth worst.
    image, depth, K = _lit_tilted_plane(gamma=1.2)
    med = depth.median()
    exaggerated = med * (depth / med) ** (2.2 / 1.2)
    assert illumination_decline_loss(image, exaggerated, K, gamma=2.2) < illumination_decline_loss(
        image, depth, K, gamma=2.2
    )
    free = dict(gamma=2.2, gamma_min=1.0, gamma_steps=7)
    at_truth = illumination_decline_loss(image, depth, K, **free)
    assert at_truth < 0.01
    for contrast in (0.5, 2.2 / 1.2 + 0.5):
        wrong = med * (depth / med) ** contrast
        assert illumination_decline_loss(image, wrong, K, **free) > at_truth + 0.01
    assert illumination_decline_loss(image, torch.full_like(depth, float(med)), K, **free) > at_truth + 0.05
    # one gamma is the fixed term, and the gradient reaches the depth through the chosen gamma
    assert illumination_decline_loss(image, exaggerated, K, gamma=1.6, gamma_min=1.6, gamma_steps=2) == (
        pytest.approx(float(illumination_decline_loss(image, exaggerated, K, gamma=1.6)), rel=1e-6)
    )
    d = exaggerated.clone().requires_grad_()
    illumination_decline_loss(image, d, K, **free).backward()
    assert d.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="gamma_min"):
        illumination_decline_loss(image, depth, K, gamma=2.2, gamma_min=2.5)
    # 0, the configs' "fixed", is the fixed gamma
    assert illumination_decline_loss(image, depth, K, gamma=2.2, gamma_min=0.0) == illumination_decline_loss(
        image, depth, K, gamma=2.2
    )


def test_illumination_decline_free_gamma_picks_each_image_its_own():
    # A batch of two cameras (gamma 1.2 and 2.2): each image is scored with its own best gamma, so the
    # batch's loss at the truth stays as low as each image's alone.
    low, depth, K = _lit_tilted_plane(gamma=1.2)
    high, _, _ = _lit_tilted_plane(gamma=2.2)
    images, depths, Ks = torch.cat([low, high]), torch.cat([depth, depth]), torch.cat([K, K])
    free = dict(gamma=2.2, gamma_min=1.2, gamma_steps=6)
    assert illumination_decline_loss(images, depths, Ks, **free) < 0.01
    assert illumination_decline_loss(images, depths, Ks, gamma=2.2) > 0.05


def test_illumination_decline_without_normals_leaves_out_the_surface_angle():
    # The tilted plane's shading holds cos(theta): with the normals the truth explains it, without them the
    # cos is left unexplained (the loss rises).
    image, depth, K = _lit_tilted_plane()
    with_normals = illumination_decline_loss(image, depth, K)
    without = illumination_decline_loss(image, depth, K, use_normals=False)
    assert with_normals < 0.01 < without
    d = depth.clone().requires_grad_()
    illumination_decline_loss(image, d * (1 + 0.1 * torch.rand_like(d)), K, use_normals=False).backward()
    assert d.grad.abs().sum() > 0
