"""python -m hybrid.reconstruct: every output is written and consistent with the model, the depth maps and the
poses; frames map to the network input and back; refinement uses the skip edges the right way round; bad input
fails with exit status 2, one message and no output folder."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from geometry.camera import read_tum, resize_intrinsics
from geometry.pointcloud import fuse_depth_maps, read_ply
from geometry.sfm import read_colmap_model
from geometry.trajectory import absolute_trajectory_error
from hybrid import models
from hybrid import reconstruct as rc
from hybrid.checkpoint import save_checkpoint
from hybrid.config import config_to_dict, make_config
from hybrid.data.readers import read_sequence
from hybrid.data.sequence import Sequence
from hybrid.data.synthetic import generate_sequence
from hybrid.models import build_student, build_teacher, load_student, model_from_record
from hybrid.reconstruction import pipeline
from hybrid.reconstruction.frames import plan_frames
from hybrid.reconstruction.report import INFO_NAME
from hybrid.reconstruction.streaming import SequenceInference, refine_trajectory, run_inference

N, W, H = 10, 128, 96


def _save_student(path: Path, cfg, kind: str = "student", seed: int = 0) -> Path:
    torch.manual_seed(seed)
    model = build_student(cfg)
    r = model.depth_net.cost_volume.depth_range
    payload = {"kind": kind, "step": 0, "config": config_to_dict(cfg), "model": model.state_dict()}
    payload["depth_range"] = [float(r.d_min), float(r.d_max)]
    return save_checkpoint(path, payload)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("recon")
    generate_sequence(root / "seq", scene="lumen", frames=N, size=(W, H), seed=0)
    ckpt = _save_student(root / "student.pt", make_config("smoke"))
    return root, root / "seq", ckpt


@pytest.fixture(scope="module")
def recon(data):
    root, seq, ckpt = data
    out = root / "out"
    assert rc.main([str(seq), "--checkpoint", str(ckpt), "--out", str(out), "--refine", "--quiet"]) == 0
    return out, json.loads((out / INFO_NAME).read_text())


def _no_leftovers(parent: Path, name: str) -> None:
    assert not (parent / name).exists()
    assert not [p for p in parent.iterdir() if p.name.startswith(f".{name}.")], list(parent.iterdir())


def test_every_output_is_written_and_consistent(data, recon):
    _, seq_dir, _ = data
    out, info = recon
    seq = read_sequence(seq_dir)

    depths = sorted((out / "depth").glob("*.npy"))
    assert [p.name for p in depths] == [f"{i:06d}.npy" for i in range(N)]
    for p in depths:
        d = np.load(p)
        assert d.dtype == np.float32 and d.shape == (H, W)  # input resolution, not the network's 64x64
        assert np.isfinite(d).all() and (d > 0).all()  # no mask: every pixel has a depth
    vis = sorted((out / "depth_vis").glob("*.png"))
    assert len(vis) == N and cv2.imread(str(vis[0])).shape == (H, W, 3)

    _, poses = read_tum(out / "poses.txt")
    _, unrefined = read_tum(out / "poses_unrefined.txt")
    assert len(poses) == len(unrefined) == N
    assert len([ln for ln in (out / "poses.txt").read_text().splitlines() if not ln.startswith("#")]) == N
    assert np.allclose(unrefined[0], np.eye(4)) and np.allclose(poses[0], np.eye(4), atol=1e-5)
    assert not np.allclose(poses, unrefined, atol=1e-6)  # the pose graph moved something

    # cloud.ply is the fusion of the written depth maps with poses.txt and the sequence's K
    points, colours = read_ply(out / "cloud.ply")
    assert len(points) == info["cloud"]["num_points"] > 1000 and colours is not None
    cs = info["cloud"]
    ref, _ = fuse_depth_maps(
        lambda i: np.load(depths[i]),
        seq.K,
        poses,
        seq.image,
        stride=cs["stride"],
        voxel_size=cs["voxel_size"],
    )
    assert np.allclose(np.sort(points, 0), np.sort(ref, 0), atol=1e-3 * cs["voxel_size"] + 1e-4)
    # ... so a pixel of frame 0 back-projected by hand lies within one voxel of the cloud
    u, v = 40, 30
    z = np.load(depths[0])[v, u]
    p = z * np.linalg.solve(seq.K, [u, v, 1.0])
    assert np.linalg.norm(points - p, axis=1).min() < np.sqrt(3) * cs["voxel_size"]

    model = read_colmap_model(out / "sparse", info["frame_names"])
    assert model.registered.tolist() == list(range(N)) and model.size == (W, H)
    assert np.allclose(model.K, seq.K) and np.allclose(model.world_from_camera, poses, atol=1e-6)
    assert len(model.points) == len(points)

    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64") >= 4  # preview, colour bar, cloud, trajectory
    for name in ("depth/", "poses.txt", "cloud.ply", "sparse/", "reconstruction.json"):
        assert f'<a href="{name}">' in html, name  # every output file is linked
    assert "colour scale" in html and "cloud.ply, " in html
    timing_rows = html.split("seconds (all frames)")[1].split("</table>")[0].split("<tr>")
    assert "total (wall clock)" in timing_rows[-1]
    # Reconstruction does not evaluate: comparing with the sequence's poses is hybrid.evaluate's job.
    assert "trajectory_vs_gt" not in info and "ATE RMSE" not in html
    assert (
        info["fps"]["total"] > 0 and (info["views"], info["num_sources"]) == (3, 2) and info["refine"] is True
    )
    assert info["network_size"] == [64, 64] and info["input_size"] == [W, H]


def test_depth_is_the_networks_prediction_mapped_back(data, recon):
    """Frame 0 has no source frame: its depth is the single-frame forward pass, resized as inverse depth."""
    _, seq_dir, ckpt = data
    out, info = recon
    loaded = load_student(ckpt)
    plan = plan_frames(read_sequence(seq_dir), 64, 64)
    image = torch.from_numpy(plan.network_image(0)).permute(2, 0, 1)[None].float() / 255
    K = torch.tensor(plan.K_net, dtype=torch.float32)[None]
    with torch.no_grad():
        depth = loaded.model(image, None, None, K)["depth"][0, 0].numpy()
    expected = cv2.resize(1 / depth, (W, H), interpolation=cv2.INTER_LINEAR)
    assert np.allclose(np.load(out / "depth" / "000000.npy"), 1 / expected, rtol=1e-5)
    assert np.allclose(info["K_network"], plan.K_net)


def test_frame_plan_crops_to_the_mask_and_maps_depth_back():
    h, w = 40, 60
    mask = np.zeros((h, w), bool)
    yy, xx = np.mgrid[:h, :w]
    mask[((xx - 29.5) / 20) ** 2 + ((yy - 19.5) / 16) ** 2 <= 1] = True  # ellipse, bbox x 10..49, y 4..35
    ys, xs = np.nonzero(mask)
    K = np.array([[50.0, 0, 29.5], [0, 50.0, 19.5], [0, 0, 1]])
    images = np.random.default_rng(0).integers(0, 255, (2, h, w, 3), dtype=np.uint8)
    plan = plan_frames(Sequence(images=images, K=K, mask=mask), 32, 32)
    x0, y0, cw, ch = plan.crop
    assert (x0, y0, x0 + cw - 1, y0 + ch - 1) == (xs.min(), ys.min(), xs.max(), ys.max())
    assert plan.network_image(0).shape == (32, 32, 3)
    # a 3D point projects to matching pixels: full frame -> crop -> resize (pixel centres at integers)
    X = np.array([3.0, -2.0, 40.0])
    u, v = (K @ X)[:2] / X[2]
    un, vn = (plan.K_net @ X)[:2] / X[2]
    assert un == pytest.approx((u - x0 + 0.5) * 32 / cw - 0.5) and vn == pytest.approx(
        (v - y0 + 0.5) * 32 / ch - 0.5
    )
    full = plan.depth_to_full(np.full((32, 32), 7.0, np.float32))
    assert full.shape == (h, w)
    assert np.allclose(full[mask], 7.0) and (full[~mask] == 0).all()


class _OraclePoseNet(nn.Module):
    """Ground-truth relative poses plus fixed noise per frame pair, found by matching the input images."""

    def __init__(self, frames: list[torch.Tensor], world_from_camera: np.ndarray, seed: int):
        super().__init__()
        self.frames, self.T, self.seed = frames, world_from_camera, seed

    def _index(self, image: torch.Tensor) -> int:
        return next(i for i, f in enumerate(self.frames) if torch.equal(f, image))

    def forward(self, earlier: torch.Tensor, later: torch.Tensor) -> torch.Tensor:
        from scipy.spatial.transform import Rotation

        i, j = self._index(earlier), self._index(later)
        later_from_earlier = np.linalg.inv(self.T[j]) @ self.T[i]
        if self.seed is None:
            return torch.tensor(later_from_earlier, dtype=torch.float32)[None]
        rng = np.random.default_rng([self.seed, i, j])
        noise = np.eye(4)
        noise[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix()
        noise[:3, 3] = rng.normal(0, 0.15 * np.linalg.norm(later_from_earlier[:3, 3]) + 0.05, 3)
        return torch.tensor(noise @ later_from_earlier, dtype=torch.float32)[None]


def _oracle_run(ckpt, plan, seq, noise_seed):
    frames = [torch.from_numpy(plan.network_image(i)).permute(2, 0, 1)[None].float() / 255 for i in range(N)]
    model = load_student(ckpt).model
    model.pose_net = _OraclePoseNet(frames, seq.world_from_camera, noise_seed)
    inference = SequenceInference(model, plan.K_net, num_sources=2)
    for i in range(N):
        inference.push(plan.network_image(i))
    unrefined = np.stack(inference.poses)
    return inference, unrefined, refine_trajectory(inference.edges, unrefined)


def test_refinement_with_skip_edges_lowers_the_ate_of_noisy_odometry(data):
    """End to end through SequenceInference and the pose graph: exact relative poses give back the exact
    trajectory (a skip edge taken the wrong way round would pull it away), noisy ones drift less."""
    _, seq_dir, ckpt = data
    seq = read_sequence(seq_dir)
    plan = plan_frames(seq, 64, 64)
    gt = seq.world_from_camera
    inference, unrefined, refined = _oracle_run(ckpt, plan, seq, None)
    assert set(inference.edges) == {(t, t + d) for d in (1, 2, 4) for t in range(N - d)}
    expected = np.linalg.inv(gt[0]) @ gt  # frame 0 is the world
    assert np.allclose(unrefined, expected, atol=1e-4) and np.allclose(refined, expected, atol=1e-4)
    gains = []
    for seed in range(3):
        _, unrefined, refined = _oracle_run(ckpt, plan, seq, seed)
        before = absolute_trajectory_error(unrefined, gt)["rmse"]
        gains.append(absolute_trajectory_error(refined, gt)["rmse"] / before)
    assert np.mean(gains) < 0.85, gains


def test_video_input_writes_beside_the_video(data, tmp_path):
    _, seq_dir, ckpt = data
    seq = read_sequence(seq_dir)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    for i in range(4):
        writer.write(cv2.cvtColor(seq.image(i), cv2.COLOR_RGB2BGR))
    writer.release()
    shutil.copy(seq_dir / "intrinsics.txt", tmp_path / "intrinsics.txt")
    assert rc.main([str(video), "--checkpoint", str(ckpt), "--views", "2", "--no-refine", "--quiet"]) == 0
    out = tmp_path / "clip_reconstruction"
    assert np.load(out / "depth" / "000003.npy").shape == (H, W)
    assert not (out / "poses_unrefined.txt").exists() and len(read_tum(out / "poses.txt")[1]) == 4


def test_without_weights_a_fresh_model_runs_with_a_loud_warning(data, tmp_path, monkeypatch, caplog):
    _, seq_dir, _ = data
    monkeypatch.setattr(models, "default_weights_path", lambda: tmp_path / "weights" / "default.pt")
    out = tmp_path / "out"
    args = [
        str(seq_dir),
        "--out",
        str(out),
        "--frames",
        "3",
        "--views",
        "2",
        "--size",
        "64x64",
        "--quiet",
    ]
    assert rc.main(args) == 0
    assert "MEANINGLESS" in caplog.text
    assert "MEANINGLESS" in (out / "report.html").read_text()
    info = json.loads((out / INFO_NAME).read_text())
    assert info["model"]["source"] == "untrained" and info["num_frames"] == 3
    # hybrid.evaluate rebuilds the very same untrained weights from reconstruction.json
    rebuilt = model_from_record(info["model"])
    plan = plan_frames(read_sequence(seq_dir), 64, 64)
    _, first = next(run_inference(rebuilt.model, plan, 1, skip_deltas=(), progress=False))
    assert np.array_equal(first["depth_full"], np.load(out / "depth" / "000000.npy"))


def _bad_case(root: Path, seq_dir: Path, ckpt: Path, case: str) -> tuple[list[str], str]:
    if case == "missing checkpoint":
        return [str(seq_dir), "--checkpoint", str(root / "nope.pt")], "checkpoint not found"
    if case == "teacher checkpoint with --views 3":
        cfg = make_config("smoke")
        payload = {"kind": "teacher", "step": 0, "config": config_to_dict(cfg)}
        teacher = save_checkpoint(root / "t.pt", {**payload, "model": build_teacher(cfg).state_dict()})
        return [str(seq_dir), "--checkpoint", str(teacher), "--views", "3"], "--views 1 only"
    if case == "other architecture":
        cfg = make_config("smoke")
        path = _save_student(root / "other.pt", make_config("smoke", overrides=["model.num_bins=8"]))
        ck = torch.load(path, weights_only=True)
        ck["config"] = config_to_dict(cfg)  # claims 16 bins, holds 8-bin weights
        torch.save(ck, path)
        return [str(seq_dir), "--checkpoint", str(path)], "do not fit this model"
    if case == "no intrinsics":
        bare = root / "bare"
        shutil.copytree(seq_dir / "images", bare / "images")
        return [str(bare), "--checkpoint", str(ckpt)], "--estimate-intrinsics"
    if case == "too few frames":
        return [str(seq_dir), "--checkpoint", str(ckpt), "--views", "11"], "needs at least 11"
    if case == "depth poses with --refine":
        return [str(seq_dir), "--checkpoint", str(ckpt), "--poses", "depth", "--refine"], "use one of them"
    raise AssertionError(case)


@pytest.mark.parametrize(
    "case",
    [
        "missing checkpoint",
        "teacher checkpoint with --views 3",
        "other architecture",
        "no intrinsics",
        "too few frames",
        "depth poses with --refine",
    ],
)
def test_bad_input_exits_2_with_one_message_and_no_output(data, tmp_path, capsys, case):
    _, seq_dir, ckpt = data
    args, phrase = _bad_case(tmp_path, seq_dir, ckpt, case)
    out = tmp_path / "result"
    assert rc.main([*args, "--out", str(out), "--quiet"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and phrase in err[0], err
    if case == "no intrinsics":
        assert "intrinsics.txt" in err[0]
    _no_leftovers(tmp_path, "result")


def test_a_failure_while_writing_leaves_no_output(data, tmp_path, monkeypatch, capsys):
    _, seq_dir, ckpt = data

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(pipeline, "write_colmap_model", broken)
    code = rc.main([str(seq_dir), "--checkpoint", str(ckpt), "--out", str(tmp_path / "result"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == ["error: disk full"]
    _no_leftovers(tmp_path, "result")


def test_an_existing_output_needs_overwrite_and_only_ours_is_replaced(data, tmp_path, capsys):
    _, seq_dir, ckpt = data
    out = tmp_path / "result"
    args = [str(seq_dir), "--checkpoint", str(ckpt), "--out", str(out), "--frames", "3", "--quiet"]
    assert rc.main(args) == 0
    old_cloud = (out / "cloud.ply").stat().st_mtime_ns
    assert rc.main(args) == 2 and "--overwrite" in capsys.readouterr().err
    assert rc.main([*args, "--overwrite"]) == 0
    assert (out / "cloud.ply").stat().st_mtime_ns != old_cloud  # replaced
    # a file the tool did not write there is named, and the folder is not replaced until it is gone
    (out / "old.txt").write_text("x")
    assert rc.main([*args, "--overwrite"]) == 2 and "old.txt" in capsys.readouterr().err
    assert (out / "old.txt").read_text() == "x"
    (out / "old.txt").unlink()
    assert rc.main([*args, "--overwrite"]) == 0 and (out / "cloud.ply").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".result.")]  # no temporary folder left
    # a folder this tool did not write is never replaced, --overwrite or not
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    code = rc.main([*args[:3], "--out", str(mine), "--overwrite", "--quiet"])
    assert code == 2 and "not written by this tool" in capsys.readouterr().err
    assert sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]


@pytest.mark.slow
def test_estimate_intrinsics_by_colmap_self_calibration(tmp_path):
    seq_dir = tmp_path / "strong"
    generate_sequence(seq_dir, scene="surface", frames=16, size=(256, 192), seed=0, texture="strong")
    bare = tmp_path / "bare"
    shutil.copytree(seq_dir / "images", bare / "images")
    ckpt = _save_student(tmp_path / "s.pt", make_config("smoke"))
    out = tmp_path / "out"
    assert (
        rc.main([str(bare), "--checkpoint", str(ckpt), "--estimate-intrinsics", "--out", str(out), "--quiet"])
        == 0
    )
    info = json.loads((out / INFO_NAME).read_text())
    K_true = np.loadtxt(seq_dir / "intrinsics.txt")
    K = np.array(info["K_full"])
    assert info["intrinsics"]["source"].startswith("ESTIMATED") and info["intrinsics"]["registered"] >= 12
    assert K[0, 0] == pytest.approx(K_true[0, 0], rel=0.03) and np.allclose(K[:2, 2], K_true[:2, 2])
    assert "estimated by COLMAP self-calibration" in (out / "report.html").read_text()


def test_prior_intrinsics_span_the_view():
    from hybrid.reconstruction.intrinsics import PRIOR_HFOV_DEG, prior_intrinsics

    mask = np.zeros((90, 160), bool)
    mask[5:85, 40:120] = True  # an 80-pixel view at x 40..119
    K = prior_intrinsics(Sequence(images=np.zeros((2, 90, 160, 3), np.uint8), K=None, mask=mask))
    f = 40 / np.tan(np.radians(PRIOR_HFOV_DEG / 2))
    np.testing.assert_allclose(K, [[f, 0, 79.5], [0, f, 44.5], [0, 0, 1]])


def test_an_estimate_from_few_registered_frames_comes_with_a_warning(monkeypatch, tmp_path):
    from types import SimpleNamespace

    from hybrid.reconstruction import intrinsics

    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])  # a plausible 65-degree view
    fake = SimpleNamespace(registered=[0, 1, 2, 3], K=K, camera_params=[100.0, 63.5, 47.5], extra_params=[])
    monkeypatch.setattr(intrinsics, "run_colmap", lambda frames, *a, **k: (list(frames), fake)[1])
    seq = Sequence(images=np.zeros((10, 96, 128, 3), np.uint8), K=None)
    _, info = intrinsics.estimate_intrinsics(seq, tmp_path)
    assert info["plausible"] and "registered only 4 of 10 frames" in info["warning"]
    fake.registered = list(range(6))
    assert "warning" not in intrinsics.estimate_intrinsics(seq, tmp_path)[1]


def test_estimate_intrinsics_falls_back_to_the_prior_with_one_warning(tmp_path, capfd):
    """Frames COLMAP cannot use: the prior, said once; none of COLMAP's own lines reach the terminal."""
    yy, xx = np.mgrid[:96, :128]
    frames = np.stack([np.dstack([130 + 0 * xx + i, 60 + xx // 8, 50 + yy // 8]) for i in range(6)])
    frames = frames.astype(np.uint8)
    frames[:, (xx - 64) ** 2 + (yy - 48) ** 2 > 44**2] = 0  # a round view, found from the frames
    bare = tmp_path / "flat"
    (bare / "images").mkdir(parents=True)
    for i, im in enumerate(frames):
        cv2.imwrite(str(bare / "images" / f"{i:06d}.png"), im[:, :, ::-1])
    ckpt = _save_student(tmp_path / "s.pt", make_config("smoke"))
    out = tmp_path / "out"
    code = rc.main(
        [str(bare), "--checkpoint", str(ckpt), "--estimate-intrinsics", "--out", str(out), "--quiet"]
    )
    err = capfd.readouterr().err
    assert code == 0
    info = json.loads((out / INFO_NAME).read_text())["intrinsics"]
    assert info["fallback"] and info["registered"] == 0 and "prior" in info["method"]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert sum("field-of-view prior" in ln for ln in lines) == 1 and "features per image" in err
    assert not any(ln[:1] in "IWEF" and ln[1:9].isdigit() for ln in lines), err  # glog's "W20261215 ..."
    K = np.array(json.loads((out / INFO_NAME).read_text())["K_full"])
    np.testing.assert_allclose(K[0, 0], 44.5 / np.tan(np.radians(40)), rtol=0.05)


def test_an_unknown_lookup_is_a_usage_error(data, tmp_path, capsys):
    _, seq_dir, ckpt = data
    with pytest.raises(SystemExit) as e:
        rc.main([str(seq_dir), "--checkpoint", str(ckpt), "--lookup", "far", "--out", str(tmp_path / "r")])
    assert (
        e.value.code == 2 and "--lookup: lookup must be 'parallax' or a frame step" in capsys.readouterr().err
    )
    assert not (tmp_path / "r").exists()


def test_poses_from_the_depth_maps_chain_pnp_steps_and_say_where_the_network_filled_in(data, tmp_path):
    from geometry.two_view import depth_relative_pose
    from hybrid.reconstruction.odometry import depth_odometry

    _, seq_dir, ckpt = data
    out = tmp_path / "rec"
    assert (
        rc.main([str(seq_dir), "--checkpoint", str(ckpt), "--out", str(out), "--quiet"]) == 0
    )  # the default
    info = json.loads((out / INFO_NAME).read_text())
    src = info["poses"]
    assert src["source"] == "depth" and src["steps"] == info["num_frames"] - 1
    assert len(src["depth_scales"]) == info["num_frames"] and src["depth_scales"][0] == 1.0
    assert src["skip_edges"] > 0
    _, poses = read_tum(out / "poses.txt")
    assert np.isfinite(poses).all()
    assert src["network_steps"] == []  # textured rendered frames: PnP worked on every step
    seq = read_sequence(seq_dir)
    depth_of = lambda i: np.load(out / "depth" / f"{i:06d}.npy")  # noqa: E731
    mask = plan_frames(seq, 64, 64).mask
    # the written trajectory is the odometry of the written depth maps (the network's poses are not used)
    again, _ = depth_odometry(
        seq, depth_of, np.asarray(info["K_full"]), mask, np.tile(np.eye(4), (len(seq), 1, 1))
    )
    assert np.allclose(again, poses, atol=1e-5)
    # and the plain chain's first step is the PnP pose of the first depth map (scale 1)
    chain, _ = depth_odometry(seq, depth_of, np.asarray(info["K_full"]), mask, again, skip_deltas=())
    w = src["width"]
    h = max(8, round(seq.size[0] * w / seq.size[1]))
    K = resize_intrinsics(np.asarray(info["K_full"]), seq.size, (h, w))
    small = [cv2.resize(seq.image(i), (w, h), interpolation=cv2.INTER_AREA) for i in (0, 1)]
    depth = cv2.resize(depth_of(0), (w, h), interpolation=cv2.INTER_NEAREST)
    step = depth_relative_pose(small[0], small[1], depth, K, None if mask is None else _eroded(mask, w, h))
    assert np.allclose(np.linalg.inv(chain[1]) @ chain[0], step.b_from_a, atol=1e-5)


def _eroded(mask: np.ndarray, w: int, h: int) -> np.ndarray:
    small = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
    return cv2.erode(small, np.ones((9, 9), np.uint8)) > 0
