"""Every experiment runs end to end on tiny input (so none can rot) and writes the results it reports."""

from __future__ import annotations

import json

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from experiments import (
    accuracy_synthetic,
    cost_volume_information,
    cost_volume_upper_bound,
    loss_landscape,
    param_counts,
    pose_graph_refinement,
    pose_oracle,
    probe_cost_volume,
    probe_student,
    readme_figure,
    real_adaptation,
    self_calibration,
    shading_contrast,
    specular_highlights,
    student_oracle_poses,
    two_view_pose,
)
from geometry.synthetic import render_sequence
from hybrid.checkpoint import save_checkpoint
from hybrid.config import config_to_dict, make_config
from hybrid.data.sequence import Sequence
from hybrid.data.synthetic import generate_sequence
from hybrid.models import build_student, build_teacher
from hybrid.training import run
from tests.conftest import save_smoke_checkpoints


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """An untrained smoke-preset student and teacher, as hybrid.train writes them (64x64, 16 bins)."""
    root = tmp_path_factory.mktemp("ckpt")
    cfg = make_config("smoke", overrides=["data.synth_frames=6"])
    torch.manual_seed(0)
    student, teacher = build_student(cfg), build_teacher(cfg)
    r = student.depth_net.cost_volume.depth_range
    common = {"config": config_to_dict(cfg), "step": 0}
    save_checkpoint(
        root / "student.pt",
        {
            "kind": "student",
            "model": student.state_dict(),
            "depth_range": [float(r.d_min), float(r.d_max)],
            **common,
        },
    )
    save_checkpoint(root / "teacher.pt", {"kind": "teacher", "model": teacher.state_dict(), **common})
    return root / "student.pt", root / "teacher.pt"


def _written(path) -> dict:
    return json.loads(path.read_text())


def test_accuracy_synthetic(checkpoints, tmp_path):
    student, teacher = checkpoints
    out = tmp_path / "acc.json"
    args = [str(student), "--teacher", str(teacher), "--sequences", "2", "--frames", "4", "--out", str(out)]
    report = accuracy_synthetic.main(args + ["--views", "1,3", "--untrained", "--threads", "1"])
    assert _written(out)["seeds"] == [1000, 1001]
    rows = {(r["V"], r["model"]): r for r in report["rows"]}
    assert set(rows) == {(v, m) for v in (1, 3) for m in ("student", "untrained", "teacher", "constant")}
    # V = 3: only frames 2 and 3 of each sequence have two earlier frames, so 4 frames are scored; V = 1: all 8
    assert all(r["all"]["n_frames"] == (4 if v == 3 else 8) for (v, _), r in rows.items())
    assert all(set(r) >= {"lumen", "surface"} and 0 <= r["all"]["abs_rel"]["mean"] < 1 for r in rows.values())
    # this "trained" student is the untrained one's twin (same seed): the two rows agree
    a, b = rows[(3, "student")]["all"]["abs_rel"]["mean"], rows[(3, "untrained")]["all"]["abs_rel"]["mean"]
    assert a == pytest.approx(b, rel=1e-5)
    # the single-frame rows are one model scored on each V's frames: V = 1 holds frames 0-3, V = 3 frames 2-3
    assert rows[(1, "teacher")]["all"] != rows[(3, "teacher")]["all"]
    assert "v1_worse_than_v2" not in report["summary"]  # no V = 2 row
    # per sequence, and an interval over sequences around the frames' mean
    for r in rows.values():
        ar = r["all"]["abs_rel"]
        lo, hi = ar["ci95_sequences"]
        assert len(ar["per_sequence"]) == 2 and lo - 1e-9 <= ar["mean"] <= hi + 1e-9
        assert min(ar["per_sequence"]) - 1e-9 <= lo <= hi <= max(ar["per_sequence"]) + 1e-9


def test_accuracy_synthetic_on_the_test_seeds(checkpoints, tmp_path):
    student, _ = checkpoints
    args = [str(student), "--sequences", "2", "--frames", "3", "--views", "1", "--test-seeds"]
    report = accuracy_synthetic.main(args + ["--out", str(tmp_path / "acc.json"), "--threads", "1"])
    assert report["seeds"] == [2000, 2001]
    with pytest.raises(SystemExit):
        accuracy_synthetic.main([*args, "--seed-start", "5", "--out", str(tmp_path / "b.json")])


def test_accuracy_synthetic_v1_on_v2_frames(checkpoints, tmp_path):
    """V = 1 is also scored on V = 2's frames, so the V = 1 vs V = 2 figure compares the same frames."""
    student, teacher = checkpoints
    args = [str(student), "--teacher", str(teacher), "--sequences", "2", "--frames", "3", "--views", "1,2"]
    report = accuracy_synthetic.main(args + ["--out", str(tmp_path / "acc.json"), "--threads", "1"])
    rows = {(r["V"], r["model"]): r for r in report["rows"]}
    assert (
        rows[(1, "student")]["all"]["n_frames"] == 6 and rows[(1, "student")]["on_v2_frames"]["n_frames"] == 4
    )
    assert "on_v2_frames" not in rows[(2, "student")]
    # the single-frame teacher on V = 2's frames is its V = 2 row exactly; on all frames it differs
    assert rows[(1, "teacher")]["on_v2_frames"] == rows[(2, "teacher")]["all"]
    assert rows[(1, "teacher")]["all"] != rows[(2, "teacher")]["all"]
    v1 = rows[(1, "student")]["on_v2_frames"]["abs_rel"]["mean"]
    v2 = rows[(2, "student")]["all"]["abs_rel"]["mean"]
    assert report["summary"]["v1_worse_than_v2_same_frames"] == pytest.approx(v1 / v2 - 1)


def test_accuracy_synthetic_parallax_lookup(checkpoints, tmp_path):
    student, _ = checkpoints
    out = tmp_path / "acc.json"
    report = accuracy_synthetic.main(
        [str(student), "--sequences", "1", "--frames", "3", "--views", "2", "--lookup", "parallax"]
        + ["--out", str(out), "--threads", "1"]
    )
    assert report["lookup"] == "parallax" and report["rows"][0]["all"]["n_frames"] == 2


def test_probe_cost_volume(checkpoints, tmp_path):
    student, teacher = checkpoints
    out = tmp_path / "probe.json"
    report = probe_cost_volume.main(
        [
            str(student),
            "--teacher",
            str(teacher),
            "--sequences",
            "2",
            "--frames",
            "4",
            "--out",
            str(out),
            "--threads",
            "1",
        ]
    )
    assert set(report["abs_rel"]) == {"posenet poses", "ground-truth poses (scaled)", "zero cost volume"}
    assert len(report["frames"]) == 2 and _written(out)["plane_range_mm"][0] > 0


def test_probe_student(checkpoints, tmp_path):
    student, _ = checkpoints
    report = probe_student.main(
        [
            str(student),
            "--step",
            "2",
            "--samples",
            "0",
            "3",
            "--out",
            str(tmp_path / "p.json"),
            "--threads",
            "1",
        ]
    )
    assert {(r["poses"], r["depth"]) for r in report["rows"]} >= {
        ("student", "student^1"),
        ("ground truth", "ground truth"),
    }
    assert all(np.isfinite(r["patch_loss"]) for r in report["rows"])


def test_pose_oracle_every_mode(tmp_path):
    out = tmp_path / "oracle.json"
    args = ["--preset", "smoke", "--steps", "2", "--every", "1", "--held-out-sequences", "1"]
    args += ["--held-out-frames", "3", "--set", "data.synth_frames=6", "--out", str(out), "--threads", "1"]
    report = pose_oracle.main([*pose_oracle.MODES, *args])
    for mode in pose_oracle.MODES:
        curve = report["modes"][mode]["curve"]
        assert [s for s, _ in curve] == [1, 2] and all(0 < a < 1 for _, a in curve), (mode, curve)
    assert _written(out)["steps"] == 2


def test_pose_oracle_with_the_light_options(tmp_path):
    args = ["gt_pose", "--preset", "smoke", "--steps", "1", "--every", "1", "--held-out-sequences", "1"]
    args += ["--held-out-frames", "3", "--set", "data.synth_frames=6", "--threads", "1"]
    args += ["--set", "loss.specular_threshold=0.9", "--set", "loss.light_falloff=1.0"]
    report = pose_oracle.main([*args, "--out", str(tmp_path / "o.json")])
    assert 0 < report["modes"]["gt_pose"]["curve"][0][1] < 1


def test_specular_highlights_measures_renders_and_draws(tmp_path):
    figure = tmp_path / "spec.png"
    args = ["--size", "64x48", "--frames", "2", "--keypoints", "64", "--sinus", str(tmp_path / "none")]
    report = specular_highlights.main(args + ["--figure", str(figure), "--out", str(tmp_path / "s.json")])
    rows = report["sequences"]
    assert len(rows) == 4 and not any(name.startswith("real") for name in rows)
    for row in rows.values():
        assert 0 <= row["highlight_share"] <= row["grown_share"] < 0.5
    assert figure.stat().st_size > 1000


def test_shading_contrast_fit_recovers_a_known_gamma():
    # log grey = -(2 / 1.5) log r + a constant per frame + albedo noise: the pooled fit reads gamma 1.5
    # whatever each frame's constant.
    rng = np.random.default_rng(0)
    samples = []
    for offset in (0.0, 2.0, -1.0):
        log_r = np.log(rng.uniform(20, 80, 400))
        samples.append((offset - (2 / 1.5) * log_r + rng.normal(0, 0.05, 400), log_r))
    row = shading_contrast.fit(samples)
    assert row["effective_gamma"] == pytest.approx(1.5, rel=0.02)
    assert row["explained_variance"] > 0.9 and row["frames"] == 3
    with pytest.raises(ValueError, match="usable points"):
        shading_contrast.fit([(np.zeros(3), np.zeros(3))])


def test_shading_contrast_counts_only_lit_unclipped_points_in_the_frame():
    image = np.full((40, 60, 3), 120, np.uint8)
    image[:, :10] = 2  # dark
    image[:, 50:] = 255  # clipped
    K = np.array([[50.0, 0, 30], [0, 50.0, 20], [0, 0, 1]])
    xy = np.array([[5.0, 20], [30, 20], [55, 20], [70, 20], [30, 10]])
    log_grey, log_r = shading_contrast.frame_samples(image, K, xy, np.full(5, 40.0))
    assert len(log_r) == 2  # the two mid-grey points inside the frame
    assert log_r[0] == pytest.approx(np.log(40.0)) and log_r[1] == pytest.approx(np.log(40 * np.sqrt(1.04)))
    assert log_grey == pytest.approx(np.log(120 / 255), abs=1e-3)


def test_shading_contrast_measures_renders(tmp_path):
    args = ["--size", "64x48", "--frames", "3", "--keypoints", "64", "--sinus", str(tmp_path / "none")]
    report = shading_contrast.main([*args, "--appearance", "shadowing=0", "--out", str(tmp_path / "s.json")])
    assert report["appearance"] == {"shadowing": 0.0} and len(report["sequences"]) == 4
    for row in report["sequences"].values():
        assert row["slope"] < 0  # nearer is brighter under the endoscope's own light


def test_cost_volume_information(tmp_path):
    out = tmp_path / "info.json"
    report = cost_volume_information.main(
        ["--sizes", "64x64", "--steps", "1", "2", "--strides", "4", "--planes", "8", "--frames", "4"]
        + ["--sequences", "2", "--window", "3", "--out", str(out), "--threads", "1"]
    )
    rows = report["rows"]
    assert [(r["features"], r["step"]) for r in rows] == [
        (f, s) for f in ("gradients", "resnet") for s in (1, 2)
    ]
    for r in rows:
        assert r["feature_size"] == [16, 16] and r["sweep_span_px_median"] > 0
        assert all(0 < r[f"{s}_{k}"] < 5 for s in ("lumen", "surface") for k in ("cv", "constant"))
    # two frames apart the camera has moved about twice as far: about twice the sweep
    g1, g2 = rows[0]["sweep_span_px_median"], rows[1]["sweep_span_px_median"]
    assert 1.3 < g2 / g1 < 3.0
    assert _written(out)["rows"] == rows


def test_cost_volume_information_with_a_students_poses(checkpoints, tmp_path):
    out = tmp_path / "info.json"
    student, _ = checkpoints
    args = ["--poses-from", str(student), "--steps", "2", "--strides", "4", "--planes", "8"]
    args += ["--frames", "4", "--sequences", "2", "--window", "3", "--features", "gradients"]
    report = cost_volume_information.main([*args, "--out", str(out), "--threads", "1"])
    rows = report["rows"]
    modes = ["truth", "posenet", "posenet_direction", "posenet_refined", "two_view", "pnp"]
    assert [r["poses"] for r in rows] == modes
    assert 0 <= rows[5]["pnp_ok_fraction"] <= 1
    assert "direction_error_deg_median" not in rows[0]
    assert all(0 <= r["direction_error_deg_median"] <= 180 for r in rows[1:])
    assert all(r["size"] == [64, 64] for r in rows)  # the checkpoint's size, not --sizes
    # the true length is kept where only the direction is estimated: the sweep spans stay comparable
    assert all(0 < r["sweep_span_px_median"] < 10 * rows[0]["sweep_span_px_median"] for r in rows)
    truth_cv = [rows[0][f"{s}_cv"] for s in ("lumen", "surface")]
    assert [rows[4][f"{s}_constant"] for s in ("lumen", "surface")] == [
        rows[0][f"{s}_constant"] for s in ("lumen", "surface")
    ]
    assert all(0 < v < 5 for v in truth_cv)
    assert _written(out)["poses_from"] == str(student)


def test_cost_volume_information_pnp_against_the_true_depth_finds_the_true_pose(tmp_path):
    """On a textured render PnP against the true depth recovers the pose: its plane sweep scores as the
    true-pose one (same planes), which an identity pose (PnP failing everywhere) would not."""
    out = tmp_path / "info.json"
    args = ["--sizes", "128x96", "--steps", "3", "--strides", "4", "--planes", "16", "--frames", "6"]
    args += ["--sequences", "2", "--window", "3", "--features", "gradients", "--pose-modes", "truth"]
    report = cost_volume_information.main([*args, "pnp_true_depth", "--out", str(out), "--threads", "1"])
    truth, pnp = report["rows"]
    assert pnp["poses"] == "pnp_true_depth" and pnp["pnp_ok_fraction"] > 0.5
    assert pnp["direction_error_deg_median"] < 20
    for s in ("lumen", "surface"):
        assert abs(pnp[f"{s}_cv"] - truth[f"{s}_cv"]) < 0.5 * truth[f"{s}_constant"]


def test_cost_volume_upper_bound(tmp_path):
    out = tmp_path / "bound.json"
    args = ["--preset", "smoke", "--steps", "2", "--every", "1", "--held-out-sequences", "1"]
    args += ["--held-out-frames", "4", "--lookup-step", "2", "--set", "data.synth_frames=6"]
    report = cost_volume_upper_bound.main([*args, "--out", str(out), "--threads", "1"])
    for name in cost_volume_upper_bound.VARIANTS:
        curve = report["variants"][name]["curve"]
        assert [c[0] for c in curve] == [1, 2] and all(0 < a < 1 and 0 < b < 1 for _, a, b in curve)
        # fewer evaluations than --tail: the mean of all of them
        assert report["variants"][name]["tail_mean"] == pytest.approx(
            [(curve[0][1] + curve[1][1]) / 2, (curve[0][2] + curve[1][2]) / 2]
        )
    # the two variants train different networks from one initialisation
    assert (
        report["variants"]["zero_cost_volume"]["curve"] != report["variants"]["gt_pose_cost_volume"]["curve"]
    )
    assert _written(out)["lookup_step"] == 2


def test_two_view_pose(checkpoints, tmp_path):
    student, _ = checkpoints
    args = [
        "--steps",
        "2",
        "--size",
        "64",
        "64",
        "--frames",
        "6",
        "--sequences",
        "2",
        "--checkpoint",
        str(student),
    ]
    report = two_view_pose.main(args + ["--out", str(tmp_path / "tv.json"), "--threads", "1"])
    assert report["results"]["step2"]["pairs"] > 0 and "posenet" in report["results"]["step2"]


def test_loss_landscape(tmp_path):
    args = ["--steps", "1", "--size", "64", "64", "--frames", "4", "--sequences", "1", "--keypoints", "32"]
    args += [
        "--light-falloff",
        "0",
        "1",
        "--gamma-min",
        "1.0",
        "--without-cos",
        "--appearance",
        "specular=0",
        "flicker=0",
    ]
    report = loss_landscape.main(args + ["--out", str(tmp_path / "ll.json"), "--threads", "1"])
    losses = report["results"]["lumen"]["step1"]
    assert set(losses["pixel_automask"]) >= {"gt", "constant", "pose:identity"}
    assert report["appearance"] == {"specular": 0.0, "flicker": 0.0}
    # The near-light gain changes the loss of every variant (exponent 1 against brightness constancy).
    assert losses["pixel_automask_light1"]["gt"] != losses["pixel_automask"]["gt"]
    assert losses["illumination"]["pose:identity"] == losses["illumination"]["gt"]  # it sees no pose
    # a free gamma fits each frame at least as well as the fixed one
    assert losses["illumination_gamma1"]["gt"] <= losses["illumination"]["gt"] + 1e-9
    assert losses["illumination_gamma1_nocos"]["gt"] != losses["illumination_gamma1"]["gt"]
    for bad in ("glare=1", "specular=high"):
        with pytest.raises(SystemExit):
            loss_landscape.main(args[:10] + ["--appearance", bad, "--out", str(tmp_path / "x.json")])


def test_param_counts():
    counts = param_counts.main([])
    assert counts["ResNet-18 (with fc, torchvision: 11,689,512)"] == 11_689_512
    assert counts["DepthNet"] == 14_421_460


def test_readme_figure_on_a_round_field_of_view(checkpoints, tmp_path):
    student, _ = checkpoints
    seq = tmp_path / "seq"
    generate_sequence(seq, scene="lumen", frames=5, size=(96, 64), seed=2, fov_mask=True)
    out = tmp_path / "figure.png"
    args = ["--checkpoint", str(student), "--sequence", str(seq), "--max-frames", "5", "--frame", "3"]
    assert readme_figure.main(args + ["--out", str(out)]) == out
    image = plt.imread(out)
    assert image.shape[1] > 3 * image.shape[0] and image.std() > 0.05  # four panels, not blank


def test_pose_graph_refinement(checkpoints, tmp_path):
    student, _ = checkpoints
    args = [
        student.as_posix(),
        "--sequences",
        "1",
        "--frames",
        "6",
        "--sinus",
        "",
        "--out",
        str(tmp_path / "r.json"),
    ]
    report = pose_graph_refinement.main(args + ["--threads", "1"])
    row = report["rows"][0]
    assert row["frames"] == 6 and row["chained"]["ate_rmse"] > 0 and row["refined"]["ate_rmse"] > 0
    assert report["refinement_lowers_ate_in"] in ("0 of 1", "1 of 1")
    assert row["depth"]["ate_rmse"] > 0 and row["ate_ratio_depth_over_chained"] == pytest.approx(
        row["depth"]["ate_rmse"] / row["chained"]["ate_rmse"]
    )


@pytest.mark.slow
def test_self_calibration(tmp_path):
    args = ["--sequences", "1", "--frames", "12", "--size", "192x160", "--models", "SIMPLE_PINHOLE"]
    report = self_calibration.main(args + ["--sinus", "", "--out", str(tmp_path / "s.json")])
    (row,) = report["rows"]
    assert row["model"] == "SIMPLE_PINHOLE" and row["kind"] == "rendered"
    # On 12 realistic low-texture frames COLMAP may fail or self-calibrate far off (a 49x focal length was
    # seen); the smoke test checks the row, not COLMAP's accuracy.
    assert row["ok"] is False or (
        row["fx_true"] > 0 and row["focal_error"] == pytest.approx(row["fx"] / row["fx_true"] - 1)
    )
    assert report["summary"]["SIMPLE_PINHOLE rendered"]["runs"] == 1


def test_direct_alignment_recovers_a_perturbed_pose_on_rendered_frames():
    """refine_pose with the true depth pulls a pose 3 degrees and 30% of its length off back toward the truth."""
    from experiments.common import frames_tensor, held_out_sequences
    from geometry.camera import pose_from_axis_angle

    seq = held_out_sequences((128, 96), 4, 1)[0]
    images, K = frames_tensor(seq.images), torch.from_numpy(seq.K).float()[None]
    true = torch.from_numpy(np.linalg.inv(seq.world_from_camera[0]) @ seq.world_from_camera[3]).float()[None]
    off = pose_from_axis_angle(torch.tensor([[0.0, 0.05, 0.0]]), 0.3 * true[:, :3, 3]) @ true
    depth = torch.from_numpy(seq.depths[3]).float()[None, None]
    refined = cost_volume_information.refine_pose(images[3:4], images[0:1], depth, off, K, iterations=150)

    def error(T):
        return (T[0, :3, 3] - true[0, :3, 3]).norm() + (T[0, :3, :3] - true[0, :3, :3]).norm() * 10

    assert error(refined) < 0.5 * error(off)


def test_real_adaptation(checkpoints, tmp_path, sinus_dir):
    student, teacher = checkpoints
    out = tmp_path / "r.json"
    args = [str(student), "--teacher", str(teacher), "--sequence", str(sinus_dir), "--frames", "6"]
    args += [
        "--steps",
        "1",
        "--variants",
        "self_anchor",
        "sfm",
        "--no-colmap",
        "--out",
        str(out),
        "--threads",
        "1",
    ]
    report = real_adaptation.main(args)
    rows = report["rows"]
    assert set(rows) == {"teacher", "student", "self_anchor", "sfm", "colmap_depth"}
    assert _written(out)["rows"].keys() == rows.keys()
    assert rows["sfm"]["sfm_weights"] == [1.0, 1.0] and rows["self_anchor"]["sfm_weights"] is None
    for r in rows.values():
        assert (
            0 < r["abs_rel"]["mean"] < 1 and 0 < r["constant_abs_rel"]["mean"] < 1 and r["ate_over_path"] >= 0
        )
    assert rows["self_anchor"]["anchor"] == "self" and rows["self_anchor"]["seconds"] > 0


def test_student_oracle_poses_warps_with_the_truth_everywhere():
    cfg = make_config("smoke")
    r = render_sequence(scene="lumen", frames=6, size=(64, 64), seed=3)
    seq = Sequence(images=r.images, K=r.K, depths=r.depths, world_from_camera=r.world_from_camera)
    torch.manual_seed(0)
    model = build_student(cfg)
    with student_oracle_poses.ground_truth_poses():
        dataset = run.build_dataset([seq], cfg)
        batch = default_collate([dataset[i] for i in (1, 2, 3)])
        poses = model.predict_poses(batch["images_aug"], batch["offsets"])
        _, cv_poses, _, _ = model.cost_volume_inputs(batch, batch["images_aug"], poses)
        photometric = model.photometric_poses(batch, {}, poses)[0]
    # the lookup t-k is the first loss source: its true pose, not the PoseNet's
    torch.testing.assert_close(cv_poses[:, 0], batch["pose_gt"][:, 0])
    torch.testing.assert_close(photometric, batch["pose_gt"])
    assert not torch.allclose(cv_poses[:, 0], poses[-1].detach(), atol=1e-3)
    # outside the context the library is untouched
    assert "pose_gt" not in run.build_dataset([seq], cfg)[1]


def test_student_oracle_poses_refuses_lookups_without_truth():
    batch = {
        "lookup": torch.tensor([[1, 3]]),
        "loss_sources": torch.tensor([[1, 2]]),
        "pose_gt": torch.eye(4).expand(1, 2, 4, 4),
        "pose_gt_valid": torch.ones(1, 2, dtype=torch.bool),
    }
    with pytest.raises(ValueError, match="num_lookup=1"):
        student_oracle_poses.true_lookup_poses(batch, torch.eye(4).expand(1, 2, 4, 4))


def test_student_oracle_poses_trains_a_student(checkpoints, tmp_path):
    _, teacher = checkpoints
    out = tmp_path / "oracle"
    args = ["--preset", "smoke", "--teacher", str(teacher), "--out", str(out), "--threads", "1"]
    student_oracle_poses.main([*args, "--set", "optim.max_steps=2", "--set", "data.synth_frames=6"])
    assert (out / "checkpoints" / "student.pt").is_file()


@pytest.mark.slow
def test_default_weights_packs_scores_and_writes_the_card(tmp_path):
    from experiments import default_weights
    from hybrid.checkpoint import file_sha256

    run_dir = tmp_path / "run"
    save_smoke_checkpoints(run_dir / "checkpoints", step=3)  # the remake insists on the preset's exact config
    weights_dir = tmp_path / "weights"
    args = ["--run", str(run_dir), "--weights-dir", str(weights_dir), "--preset", "smoke", "--quick"]
    args += ["--figure", str(tmp_path / "demo.png")]
    with pytest.raises(SystemExit, match="--trained-at"):  # a run made by hand must name its commit
        default_weights.main(args + ["--threads", "1"])
    # the real sinus part is experiments.real_adaptation's, smoke-tested on its own; its card rows below
    figures = default_weights.main(args + ["--trained-at", "0123abc", "--threads", "1", "--no-real"])
    written = _written(weights_dir / "default.json")
    assert (
        written["weights"]["sha256"]
        == file_sha256(weights_dir / "default.pt")
        == figures["weights"]["sha256"]
    )
    assert written["provenance"]["commit"] == "0123abc"
    rows = written["test"]["rows"]
    assert {"V=1 student", "V=2 student", "V=3 student", "V=2 teacher", "V=2 constant"} <= set(rows)
    lo, hi = rows["V=2 student"]["ci95_sequences"]
    assert lo <= rows["V=2 student"]["abs_rel"] <= hi and len(rows["V=2 student"]["per_sequence"]) == 2
    # the check is what hybrid.reconstruct gives with no --checkpoint: the packed weights, by their hash
    assert written["check"]["model"] == {
        "source": "default",
        "sha256": written["weights"]["sha256"],
        "weights_dtype": "float16",
    }
    assert written["check_float32"]["model"]["weights_dtype"] == "float32"
    assert plt.imread(tmp_path / "demo.png").shape[0] > 100  # the picture of what the weights produce
    card = (weights_dir / "MODEL_CARD.md").read_text()
    assert written["weights"]["sha256"] in card and "0123abc" in card
    assert f"{rows['V=2 student']['abs_rel']:.4f}" in card
    assert "real sinus" not in card
    # the card's real rows, from figures shaped as real_figures writes them
    entry = {"abs_rel": 0.05, "abs_rel_range": [0.04, 0.06], "ate_over_path": 0.013, "seconds": 300.0}
    real = {
        "sequence": "sinus-liu-seg13",
        "seeds": [0, 1],
        "steps": 200,
        "frames": None,
        "before": {**entry, "abs_rel": 0.084},
        "constant_abs_rel": 0.109,
        "colmap_depth_abs_rel": 0.058,
        "after": {"teacher": {**entry, "abs_rel": 0.042}, "self": {**entry, "abs_rel": 0.039}, "none": entry},
    }
    card = default_weights.model_card({**written, "real": real})
    assert "As shipped: **0.084**" in card
    assert "| the unadapted student (`self`) | 0.039 (0.040-0.060) | 1.30% | 300 |" in card
    assert (
        "sparse Abs Rel is 0.039, against 0.042 with the teacher (-7.1%); the shipped default loses nothing"
        in card
    )
