"""python -m hybrid.evaluate: metrics.json matches direct calls of the metric functions on the written files,
a perfect (oracle) reconstruction scores perfectly, the V sweep re-runs the same inference, COLMAP and the sinus
SfM ground truth are compared, and bad input fails with exit status 2."""

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from geometry.camera import read_tum, write_tum
from geometry.sfm import SfmError, read_colmap_model
from geometry.trajectory import Sim3, absolute_trajectory_error, relative_pose_error, snippet_ate
from hybrid import evaluate as ev
from hybrid import reconstruct as rc
from hybrid.checkpoint import save_checkpoint
from hybrid.config import config_to_dict, make_config
from hybrid.data.readers import read_sequence
from hybrid.data.synthetic import generate_sequence
from hybrid.evaluation import colmap as colmap_check_module
from hybrid.evaluation.depth import evaluate_depth
from hybrid.models import build_student, build_teacher
from hybrid.reconstruction.report import INFO_NAME

N, W, H = 10, 128, 96
DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def _checkpoint(path: Path) -> Path:
    cfg = make_config("smoke")
    torch.manual_seed(0)
    model = build_student(cfg)
    return save_checkpoint(
        path,
        {
            "kind": "student",
            "step": 0,
            "config": config_to_dict(cfg),
            "model": model.state_dict(),
            "depth_range": [10.0, 150.0],
        },
    )


def _reconstruct(seq: Path, ckpt: Path, out: Path, *extra: str) -> Path:
    assert rc.main([str(seq), "--checkpoint", str(ckpt), "--out", str(out), "--quiet", *extra]) == 0
    return out


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    seq = root / "seq"
    generate_sequence(seq, scene="lumen", frames=N, size=(W, H), seed=0)
    ckpt = _checkpoint(root / "student.pt")
    out = _reconstruct(seq, ckpt, root / "rec", "--refine")
    assert ev.main([str(out), "--gt", str(seq), "--views", "1,3,20", "--quiet"]) == 0
    return root, seq, ckpt, out, json.loads((out / "metrics.json").read_text())


def _gt_depths(seq_dir: Path, frames=range(N)):
    seq = read_sequence(seq_dir)
    return [seq.depth(i) for i in frames]


def _pred_depths(out: Path, frames=range(N)):
    return [np.load(out / "depth" / f"{i:06d}.npy") for i in frames]


def test_metrics_json_has_the_required_keys_and_cis(evaluated):
    *_, m = evaluated
    for k in DEPTH_KEYS:
        lo, hi = m[k]["ci95"]
        assert lo <= m[k]["mean"] <= hi and lo < hi, (k, m[k])
    assert m["n_frames"] == N
    assert {"pose", "cloud", "sweep", "settings", "notes"} <= set(m)
    s = m["settings"]
    assert (s["max_depth"], s["min_depth"], s["views"], s["gt_units"]) == (150.0, 1e-3, 3, "mm")
    assert set(m["pose"]) == {"units", "refined", "unrefined"}
    for name in ("refined", "unrefined"):
        p = m["pose"][name]
        assert {"ate", "ate_rmse", "re"} <= set(p["snippet"]) and {"rmse", "relative"} <= set(p["ate_full"])
        assert {"trans_rmse", "rot_rmse_deg"} <= set(p["rpe"])
    assert {"trajectory_sim3", "sim3_median_depth_scale"} <= set(m["cloud"])
    assert [r["V"] for r in m["sweep"]["results"]] == [1, 3]
    assert m["sweep"]["skipped"] == [{"V": 20, "reason": "needs at least 20 frames; the sequence has 10"}]


def test_depth_metrics_equal_a_direct_call_on_the_written_files(evaluated):
    _, seq, _, out, m = evaluated
    direct = evaluate_depth(_gt_depths(seq), _pred_depths(out), max_depth=150.0)
    for k in DEPTH_KEYS:
        assert m[k]["mean"] == pytest.approx(direct[k]["mean"], rel=1e-12)
        assert m[k]["ci95"] == pytest.approx(direct[k]["ci95"], rel=1e-12)
    # the sweep's V = 3 re-runs the reconstruction's own inference (V = 3: two cached earlier frames):
    # the same depth on the frames that have both
    row = next(r for r in m["sweep"]["results"] if r["V"] == 3)
    direct = evaluate_depth(_gt_depths(seq, range(2, N)), _pred_depths(out, range(2, N)), max_depth=150.0)
    assert row["n_frames"] == N - 2
    for k in DEPTH_KEYS:
        assert row[k]["mean"] == pytest.approx(direct[k]["mean"], rel=1e-5)


def test_the_teacher_beside_the_sweep_equals_its_own_reconstruction(evaluated, tmp_path, capsys):
    """hybrid.reconstruct runs a teacher checkpoint as a single-frame model (V = 1); hybrid.evaluate
    --teacher scores it on each sweep row's frames; both agree with a direct call on the written files."""
    root, seq, ckpt, out, _ = evaluated
    cfg = make_config("smoke")
    torch.manual_seed(1)
    teacher = save_checkpoint(
        tmp_path / "teacher.pt",
        {
            "kind": "teacher",
            "step": 0,
            "config": config_to_dict(cfg),
            "model": build_teacher(cfg).state_dict(),
        },
    )
    t_out = _reconstruct(seq, teacher, tmp_path / "teacher_rec")
    info = json.loads((t_out / INFO_NAME).read_text())
    assert info["views"] == 1 and info["model"]["kind"] == "teacher" and "depth_range" not in info["model"]
    assert ev.main([str(out), "--gt", str(seq), "--views", "1,3", "--teacher", str(teacher), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "teacher, frames of V=3" in printed
    m = json.loads((out / "metrics.json").read_text())
    for row in m["sweep"]["results"]:
        first = row["V"] - 1
        direct = evaluate_depth(
            _gt_depths(seq, range(first, N)), _pred_depths(t_out, range(first, N)), max_depth=150.0
        )
        assert row["teacher"]["n_frames"] == N - first
        assert row["teacher"]["abs_rel"]["mean"] == pytest.approx(direct["abs_rel"]["mean"], rel=1e-5)
        assert row["teacher"]["abs_rel"]["mean"] != pytest.approx(row["abs_rel"]["mean"], rel=1e-3)
    # the teacher's own reconstruction sweeps V = 1 only
    assert ev.main([str(t_out), "--gt", str(seq), "--views", "1,3", "--quiet"]) == 0
    m = json.loads((t_out / "metrics.json").read_text())
    assert [r["V"] for r in m["sweep"]["results"]] == [1]
    assert "single-frame" in m["sweep"]["skipped"][0]["reason"]


def test_the_sweep_chooses_lookup_frames_as_the_reconstruction_did(evaluated, tmp_path):
    _, seq, ckpt, _, _ = evaluated
    out = _reconstruct(seq, ckpt, tmp_path / "rec_step2", "--views", "2", "--lookup", "2")
    info = json.loads((out / INFO_NAME).read_text())
    assert info["lookup"] == 2 and info["lookup_frames"]["median_age"] == 2
    assert ev.main([str(out), "--gt", str(seq), "--views", "2", "--quiet"]) == 0
    row = json.loads((out / "metrics.json").read_text())["sweep"]["results"][0]
    direct = evaluate_depth(_gt_depths(seq, range(1, N)), _pred_depths(out, range(1, N)), max_depth=150.0)
    assert row["abs_rel"]["mean"] == pytest.approx(direct["abs_rel"]["mean"], rel=1e-5)


def test_pose_metrics_equal_direct_calls(evaluated):
    _, seq, _, out, m = evaluated
    gt = read_sequence(seq).world_from_camera
    for name, file in (("refined", "poses.txt"), ("unrefined", "poses_unrefined.txt")):
        T = read_tum(out / file)[1]
        p = m["pose"][name]
        snip = snippet_ate(T, gt, 5)
        assert p["snippet"]["ate"]["mean"] == pytest.approx(snip["ate"]["mean"])
        assert p["snippet"]["ate_rmse"]["mean"] == pytest.approx(snip["ate_rmse"]["mean"])
        assert p["ate_full"]["rmse"] == pytest.approx(absolute_trajectory_error(T, gt)["rmse"])
        assert p["rpe"]["trans_rmse"] == pytest.approx(relative_pose_error(T, gt)["trans_rmse"])
    html = (out / "report.html").read_text()
    assert "Evaluation" in html and "snippet ATE" in html and "sweep V = 3" in html


def test_an_oracle_reconstruction_scores_perfectly(evaluated, tmp_path):
    """Ground-truth depth at half scale and ground-truth poses under a similarity: every error is ~0."""
    _, seq_dir, _, out, _ = evaluated
    oracle = tmp_path / "oracle"
    shutil.copytree(out, oracle)
    seq = read_sequence(seq_dir)
    for i in range(N):
        np.save(oracle / "depth" / f"{i:06d}.npy", (0.5 * seq.depth(i)).astype(np.float32))
    sim = Sim3(0.5, Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix(), np.array([5.0, -3.0, 2.0]))
    poses = sim.apply_poses(seq.world_from_camera)
    write_tum(oracle / "poses.txt", poses)
    write_tum(oracle / "poses_unrefined.txt", poses)
    assert ev.main([str(oracle), "--gt", str(seq_dir), "--views", "", "--quiet"]) == 0
    m = json.loads((oracle / "metrics.json").read_text())
    assert m["abs_rel"]["mean"] < 1e-6 and m["rmse"]["mean"] < 1e-4 and m["a1"]["mean"] == 1.0
    assert m["scale_ratio"]["median"] == pytest.approx(2.0)
    for name in ("refined", "unrefined"):
        p = m["pose"][name]
        assert (
            p["ate_full"]["rmse"] < 1e-6
            and p["snippet"]["ate"]["mean"] < 1e-6
            and p["rpe"]["trans_rmse"] < 1e-6
        )
    c = m["cloud"]
    assert c["scale_consistency"] == pytest.approx(1.0, abs=1e-6)
    for name in ("trajectory_sim3", "sim3_median_depth_scale"):
        assert c[name]["acc_median"] < c["voxel_size"] and c[name]["fscore"] > 0.99, c[name]


def test_colmap_on_the_default_low_texture_scene_reports_registration_and_gap(evaluated, capsys):
    """The default (endoscopic) texture starves SIFT: the report says how many frames COLMAP registered and,
    when it registered enough, how far its trajectory is from the ground truth."""
    _, seq, _, out, _ = evaluated
    rc_code = ev.main([str(out), "--gt", str(seq), "--colmap", "--views", "", "--quiet"])
    m = json.loads((out / "metrics.json").read_text())
    c = m["colmap"]
    html = (out / "report.html").read_text()
    printed = capsys.readouterr()
    assert f"COLMAP registered {c['registered']} of {N} frames" in html
    assert f"COLMAP: registered {c['registered']} of {N} frames" in printed.out
    if c["ok"]:
        assert rc_code == 0 and "COLMAP vs ground truth" in html and c["vs_gt"]["rmse"] > 0
    else:  # a measured outcome: said, recorded, the network's metrics kept, exit status 0
        assert rc_code == 0 and c["error"] and "WARNING: COLMAP could not be compared" in printed.err
        assert m["abs_rel"]["mean"] > 0 and "pose" in m


def test_a_colmap_failure_is_recorded_and_keeps_the_network_results(evaluated, tmp_path, monkeypatch, capsys):
    _, seq, _, out, _ = evaluated
    copy = tmp_path / "rec"
    shutil.copytree(out, copy)

    def fails(*args, **kwargs):
        raise SfmError("COLMAP registered no frame: 10 images, 12 SIFT features per image; too few features")

    monkeypatch.setattr(colmap_check_module, "colmap_sequence", fails)
    assert ev.main([str(copy), "--gt", str(seq), "--colmap", "--views", "", "--quiet"]) == 0
    err = capsys.readouterr().err.splitlines()
    assert not any(ln.startswith("error:") for ln in err)
    warned = [ln for ln in err if ln.startswith("WARNING: COLMAP could not be compared")]
    assert (
        len(warned) == 1
        and "COLMAP registered no frame" in warned[0]
        and "colmap.registered = 0" in warned[0]
    )
    m = json.loads((copy / "metrics.json").read_text())
    assert (
        m["colmap"]["ok"] is False
        and m["colmap"]["registered"] == 0
        and "too few features" in m["colmap"]["error"]
    )
    assert m["abs_rel"]["mean"] > 0 and m["pose"]["refined"]["ate_full"]["rmse"] > 0  # the network's results
    assert (
        "COLMAP registered 0 of 10 frames: COLMAP registered no frame" in (copy / "report.html").read_text()
    )


@pytest.mark.slow
def test_colmap_on_a_textured_scene_agrees_with_the_ground_truth(tmp_path):
    seq = tmp_path / "strong"
    generate_sequence(seq, scene="surface", frames=16, size=(256, 192), seed=0, texture="strong")
    out = _reconstruct(seq, _checkpoint(tmp_path / "s.pt"), tmp_path / "rec", "--refine")
    assert ev.main([str(out), "--gt", str(seq), "--colmap", "--views", "", "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    c = m["colmap"]
    assert c["ok"] and c["registered"] >= 14, c
    assert c["vs_gt"]["relative"] < 0.02  # COLMAP's trajectory is within 2% of the path length
    assert c["depth_agreement"]["n_frames"] >= 10
    # the network-vs-COLMAP ATE is the direct computation against the saved COLMAP model
    info = json.loads((out / INFO_NAME).read_text())
    colmap = read_colmap_model(out / "colmap", info["frame_names"])
    T = read_tum(out / "poses.txt")[1]
    assert c["network_vs_colmap"]["refined"]["rmse"] == pytest.approx(
        absolute_trajectory_error(T, colmap.world_from_camera)["rmse"], rel=1e-6
    )


@pytest.mark.slow
def test_sinus_sequence_end_to_end_with_sfm_ground_truth(tmp_path, capsys, sinus_dir):
    out = _reconstruct(
        sinus_dir,
        _checkpoint(tmp_path / "s.pt"),
        tmp_path / "rec",
        "--frames",
        "12",
        "--size",
        "128x96",
        "--refine",
    )
    assert np.load(out / "depth" / "000000.npy").shape == (1080, 1920)
    code = ev.main(
        [
            str(out),
            "--gt",
            str(sinus_dir),
            "--colmap",
            "--views",
            "1,2,20",
            "--colmap-max-size",
            "640",
            "--quiet",
        ]
    )
    printed = capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    assert "abs_rel" not in m and any("dense depth metrics skipped" in n for n in m["notes"])
    assert m["settings"]["gt_units"] == "sfm" and m["pose"]["units"] == "sfm"
    assert m["sfm_depth"]["n_frames"] >= 10 and "at SfM points" in printed
    assert m["pose"]["refined"]["ate_full"]["n_frames"] == 12
    assert "COLMAP: registered" in printed
    assert code == (0 if m["colmap"]["ok"] else 2)
    if m["colmap"]["ok"]:
        assert "COLMAP vs ground truth" in printed and "network (refined) vs COLMAP" in printed

    # The same figures computed here from the raw files, sharing no code with hybrid.evaluate.
    hand = _sinus_scores_by_hand(sinus_dir, out, 12)
    assert m["sfm_depth"]["abs_rel"]["mean"] == pytest.approx(hand["abs_rel"], abs=1e-6)
    assert m["sfm_depth_constant"]["abs_rel"]["mean"] == pytest.approx(hand["constant"], abs=1e-6)
    assert m["sfm_depth"]["n_frames"] == hand["n_frames"]
    assert m["pose"]["refined"]["ate_full"]["rmse"] == pytest.approx(hand["ate_rmse"], rel=1e-6)  # poses.txt
    assert "constant depth, same points" in printed


def _sinus_scores_by_hand(root: Path, rec: Path, n: int) -> dict:
    """Sparse Abs Rel (bilinear depth at each SfM point seen in a frame, per-frame median scaling), the same
    for constant depth, and the ATE RMSE of the camera centres after a Umeyama Sim(3), from the raw files."""
    ids = [int(v) for v in (root / "visible_view_indexes").read_text().split()][:n]
    fx, fy, cx, cy = (float(v) for v in (root / "camera_intrinsics_per_view").read_text().split()[:4])
    text = (root / "motion.yaml").read_text()
    nums = [float(v) for v in re.findall(r"[xyzw]:\s*(-?[\d.eE+-]+)", text)]
    pose = np.array(nums).reshape(-1, 7)[:n]  # position x y z, orientation x y z w
    lines = (root / "structure.ply").read_text().splitlines()
    count = int(next(ln for ln in lines if ln.startswith("element vertex")).split()[-1])
    start = lines.index("end_header") + 1
    points = np.array([[float(v) for v in ln.split()[:3]] for ln in lines[start : start + count]])
    seen: dict[int, list[int]] = {i: [] for i in range(n)}
    p = -1
    for v in (int(x) for x in (root / "view_indexes_per_point").read_text().split()):
        if v < 0:
            p += 1
        elif v in ids:
            seen[ids.index(v)].append(p)

    def rot(q):  # x, y, z, w -> R
        x, y, z, w = q / np.linalg.norm(q)
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )

    abs_rel, constant = [], []
    for i in range(n):
        depth = np.load(rec / "depth" / f"{i:06d}.npy").astype(np.float64)
        cam = (points[seen[i]] - pose[i, :3]) @ rot(pose[i, 3:])  # R^T (X - c), row-wise
        z = cam[:, 2]
        u, v = fx * cam[:, 0] / z + cx, fy * cam[:, 1] / z + cy
        preds, gts = [], []
        for uu, vv, zz in zip(u, v, z):
            x0, y0 = int(np.floor(uu)), int(np.floor(vv))
            if zz <= 0 or x0 < 0 or y0 < 0 or x0 + 1 >= depth.shape[1] or y0 + 1 >= depth.shape[0]:
                continue
            quad = depth[y0 : y0 + 2, x0 : x0 + 2]
            ax, ay = uu - x0, vv - y0
            weights = np.array([[(1 - ax) * (1 - ay), ax * (1 - ay)], [(1 - ax) * ay, ax * ay]])
            if (quad[weights > 0] <= 0).any():
                continue  # touches a pixel without prediction
            preds.append(float((quad * weights).sum()))
            gts.append(zz)
        if len(gts) < 5:
            continue
        preds, gts = np.array(preds), np.array(gts)
        preds *= np.median(gts) / np.median(preds)
        abs_rel.append(np.mean(np.abs(gts - preds) / gts))
        constant.append(np.mean(np.abs(gts - np.median(gts)) / gts))
    # ATE: Umeyama Sim(3) of the network's camera centres onto the SfM ones
    rows = [
        ln for ln in (rec / "poses.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")
    ]
    est = np.array([[float(v) for v in ln.split()[1:4]] for ln in rows])
    ref = pose[:, :3]
    me, mr = est.mean(0), ref.mean(0)
    E, R_ = est - me, ref - mr
    U, S, Vt = np.linalg.svd(R_.T @ E / n)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    Rm = U @ D @ Vt
    scale = np.trace(np.diag(S) @ D) / (E**2).sum(1).mean()
    aligned = scale * E @ Rm.T + mr
    ate = float(np.sqrt(((aligned - ref) ** 2).sum(1).mean()))
    return {
        "abs_rel": float(np.mean(abs_rel)),
        "constant": float(np.mean(constant)),
        "n_frames": len(abs_rel),
        "ate_rmse": ate,
    }


def test_bad_input_exits_2_with_one_message(evaluated, tmp_path, capsys):
    root, seq, _, out, _ = evaluated
    # not a reconstruction folder
    assert ev.main([str(tmp_path), "--gt", str(seq), "--quiet"]) == 2
    # ground truth of another size
    small = tmp_path / "small"
    generate_sequence(small, scene="lumen", frames=N, size=(64, 64), seed=0)
    assert ev.main([str(out), "--gt", str(small), "--quiet"]) == 2
    # ground truth with nothing to compare
    bare = tmp_path / "bare"
    shutil.copytree(seq / "images", bare / "images")
    shutil.copy(seq / "intrinsics.txt", bare / "intrinsics.txt")
    assert ev.main([str(out), "--gt", str(bare), "--quiet"]) == 2
    errors = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 3
    assert "reconstruction.json" in errors[0] and "64x64" in errors[1] and "--colmap" in errors[2]
    assert not (tmp_path / "metrics.json").exists()
