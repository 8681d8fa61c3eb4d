"""Depth metrics against hand computations: median scaling, depth mask, clamp, CIs, sparse agreement."""

import math

import numpy as np
import pytest
from scipy import stats

from geometry.camera import resize_depth as resize_prediction
from hybrid.evaluation.depth import (
    DEPTH_METRIC_KEYS,
    compute_depth_errors,
    evaluate_depth,
    frame_depth_metrics,
    mean_ci95,
    sample_depth,
    sparse_depth_agreement,
)
from hybrid.evaluation.tables import format_table


def test_compute_depth_errors_by_hand():
    e = compute_depth_errors(np.array([2.0, 4.0]), np.array([1.0, 5.0]))
    assert e["abs_rel"] == pytest.approx((1 / 2 + 1 / 4) / 2)
    assert e["sq_rel"] == pytest.approx((1 / 2 + 1 / 4) / 2)  # (gt - pred)^2 / gt = 1/2, 1/4
    assert e["rmse"] == pytest.approx(1.0)
    assert e["mse"] == pytest.approx(1.0)
    assert e["rmse_log"] == pytest.approx(math.sqrt((math.log(2) ** 2 + math.log(4 / 5) ** 2) / 2))
    # ratios max(gt/pred, pred/gt) = 2 and 1.25: 1.25 is not < 1.25, but < 1.25^2; 2 < 1.25^3 = 1.95 fails.
    assert (e["a1"], e["a2"], e["a3"]) == (0.0, 0.5, 0.5)


def test_frame_metrics_mask_median_scaling_and_clamp():
    gt = np.array([[10.0, 20.0, 0.0], [30.0, 200.0, 15.0]])
    pred = np.array([[1.0, 2.0, 9.0], [6.0, 7.0, 1.0]])
    fov = np.array([[1, 1, 1], [1, 1, 0]], bool)  # drops the (1, 2) pixel
    # valid: gt in (1e-3, 50) and in the mask -> gt 10, 20, 30 with pred 1, 2, 6
    errors, ratio = frame_depth_metrics(gt, pred, fov, max_depth=50.0)
    assert ratio == pytest.approx(10.0)  # median(10, 20, 30) / median(1, 2, 6)
    # scaled 10, 20, 60 -> clamped to 10, 20, 50
    g, p = np.array([10.0, 20.0, 30.0]), np.array([10.0, 20.0, 50.0])
    assert errors["abs_rel"] == pytest.approx(np.mean(np.abs(g - p) / g)) == pytest.approx(20 / 30 / 3)
    assert errors["sq_rel"] == pytest.approx(400 / 30 / 3)
    assert errors["rmse"] == pytest.approx(math.sqrt(400 / 3))
    # without the clamp the error would be larger
    assert errors["rmse"] < math.sqrt(900 / 3)


def test_clamp_at_min_depth_and_fixed_scale():
    gt = np.array([[1.0, 1.0, 1.0]])
    pred = np.array([[1.0, 1.0, 1e-9]])
    errors, ratio = frame_depth_metrics(gt, pred, min_depth=0.5, max_depth=10.0)
    assert ratio == 1.0
    assert errors["abs_rel"] == pytest.approx(0.5 / 3)  # the tiny prediction is clamped up to 0.5
    errors, ratio = frame_depth_metrics(gt, pred * 0 + 2.0, median_scaling=False, scale=0.25)
    assert ratio == 0.25 and errors["abs_rel"] == pytest.approx(0.5)


def test_frame_without_valid_pixels():
    assert frame_depth_metrics(np.zeros((2, 2)), np.ones((2, 2))) is None
    with pytest.raises(ValueError, match="same size"):
        frame_depth_metrics(np.ones((2, 2)), np.ones((3, 2)))


def test_evaluate_depth_aggregates_over_frames_with_t_interval():
    gts = [np.full((2, 2), 10.0), np.full((2, 2), 10.0), np.zeros((2, 2))]
    p0 = np.array([[10.0, 10.0], [10.0, 10.0]])  # perfect
    p1 = np.array([[5.0, 5.0], [5.0, 10.0]])  # median 5 -> ratio 2 -> 10, 10, 10, 20: abs_rel 0.25
    out = evaluate_depth(gts, [p0, p1, p0], return_per_frame=True)
    assert out["n_frames"] == 2 and out["n_skipped"] == 1 and out["frame_index"] == [0, 1]
    assert out["per_frame"]["abs_rel"] == pytest.approx([0.0, 0.25])
    assert out["abs_rel"]["mean"] == pytest.approx(0.125)
    sem = np.std([0.0, 0.25], ddof=1) / math.sqrt(2)
    t975_df1 = 12.706204736174698
    assert out["abs_rel"]["ci95"] == pytest.approx([0.125 - t975_df1 * sem, 0.125 + t975_df1 * sem])
    assert set(DEPTH_METRIC_KEYS) <= set(out)
    assert out["scale_ratio"]["median"] == pytest.approx(1.5)


def test_mean_ci95_large_sample_matches_normal_interval():
    v = np.random.default_rng(0).normal(3.0, 1.0, 5000)
    mean, lo, hi = mean_ci95(v)
    half = 1.96 * v.std(ddof=1) / math.sqrt(len(v))
    assert (hi - lo) / 2 == pytest.approx(half, rel=1e-3)
    assert mean_ci95([2.0]) == (2.0, 2.0, 2.0)
    assert all(math.isnan(x) for x in mean_ci95([]))
    m, lo, hi = mean_ci95([1.0, 2.0, 4.0])
    ref = stats.t.interval(0.95, 2, loc=7 / 3, scale=stats.sem([1.0, 2.0, 4.0]))
    assert (lo, hi) == pytest.approx(ref)


def test_sample_depth_is_bilinear_at_integer_pixel_centres():
    depth = np.add.outer(np.arange(4.0) * 10, np.arange(5.0))  # depth = 10 y + x
    xy = np.array([[0.0, 0.0], [1.5, 2.25], [4.0, 3.0], [4.2, 1.0], [-0.1, 0.0]])
    s = sample_depth(depth, xy)
    assert s[:3] == pytest.approx([0.0, 24.0, 34.0])
    assert np.isnan(s[3:]).all()


def test_sparse_depth_agreement_scale_free_and_sensitive():
    h, w = 20, 30
    true_depth = np.add.outer(np.linspace(40, 60, h), np.linspace(0, 10, w))
    rng = np.random.default_rng(1)
    xy = [rng.uniform([0, 0], [w - 1, h - 1], (50, 2)) for _ in range(2)]
    z = [sample_depth(true_depth, p) * 0.01 for p in xy]  # COLMAP units: arbitrary scale
    out = sparse_depth_agreement([true_depth * 3, true_depth], xy, z)
    assert out["n_frames"] == 2
    assert out["abs_rel"]["mean"] == pytest.approx(0.0, abs=1e-12)
    assert out["a1"]["mean"] == 1.0
    assert out["scale_ratio"]["median"] == pytest.approx((0.01 / 3 + 0.01) / 2)  # median of two ratios
    bumped = true_depth.copy()
    bumped[:, : w // 2] *= 1.5  # half the image wrong by 50%
    bad = sparse_depth_agreement([bumped, bumped], xy, z)
    assert bad["abs_rel"]["mean"] > 0.1
    # a frame with too few points is skipped
    few = sparse_depth_agreement([true_depth, true_depth], [xy[0], xy[1][:3]], [z[0], z[1][:3]])
    assert few["n_frames"] == 1 and few["n_skipped"] == 1


def test_resize_prediction_resizes_inverse_depth():
    pred = np.full((4, 6), 20.0, np.float32)
    out = resize_prediction(pred, (8, 12))
    assert out.shape == (8, 12) and np.allclose(out, 20.0)
    two = np.array([[10.0, 10.0, 40.0, 40.0]] * 2, np.float32)
    mid = resize_prediction(two, (2, 3))[0, 1]
    # bilinear in inverse depth: between 1/10 and 1/40 (halfway would give 16 mm, not 25 mm)
    assert 1 / 40 < 1 / mid < 1 / 10 and mid == pytest.approx(16.0, rel=1e-5)


def test_format_table_layout():
    s = {"abs_rel": {"mean": 0.0594, "ci95": [0.0561, 0.0627]}, "a1": {"mean": 0.97, "ci95": [0.96, 0.98]}}
    text = format_table({"Ours": s, "Base": {}}, keys=("abs_rel", "a1"), extra_columns={"V": {"Ours": "2"}})
    lines = text.splitlines()
    assert lines[0].split()[:4] == ["Method", "V", "Abs", "Rel"]
    assert "0.059" in lines[2] and "[0.056, 0.063]" in lines[2] and "0.970" in lines[2]
    assert lines[3].split()[:3] == ["Base", "-", "-"]
    latex = format_table({"Ours": s}, keys=("abs_rel",), latex=True).splitlines()
    assert latex[1] == r"Ours & 0.059 & [0.056, 0.063] \\"
