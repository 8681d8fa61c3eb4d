"""Per-video adaptation: the library call, the teacher it finds, ``reconstruct --adapt`` and its bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from hybrid import reconstruct as rc
from hybrid.checkpoint import load_checkpoint, save_checkpoint
from hybrid.config import config_to_dict, make_config
from hybrid.data.readers import read_sequence
from hybrid.data.synthetic import generate_sequence
from hybrid.models import build_student, build_teacher, load_model
from hybrid.reconstruction.report import INFO_NAME
from hybrid.training.adapt import (
    AdaptOptions,
    adapt_student,
    find_teacher,
    photometric_error,
    probe_dataset,
    sfm_notes,
)


def _save(path: Path, cfg, kind: str) -> Path:
    torch.manual_seed(0)
    model = build_student(cfg) if kind == "student" else build_teacher(cfg)
    payload = {"kind": kind, "step": 0, "config": config_to_dict(cfg), "model": model.state_dict()}
    if kind == "student":
        r = model.depth_net.cost_volume.depth_range
        payload["depth_range"] = [float(r.d_min), float(r.d_max)]
    return save_checkpoint(path, payload)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("adapt")
    generate_sequence(root / "seq", scene="surface", frames=8, size=(128, 96), seed=3)
    cfg = make_config("smoke")
    run = root / "run" / "checkpoints"
    run.mkdir(parents=True)
    student = _save(run / "student.pt", cfg, "student")
    _save(run / "teacher.pt", cfg, "teacher")
    return root, root / "seq", student


def test_adaptation_changes_a_copy_writes_its_weights_and_reports(world, tmp_path):
    _, seq_dir, student = world
    loaded = load_model(student)
    before = {k: v.clone() for k, v in loaded.model.state_dict().items()}
    seq = read_sequence(seq_dir)
    res = adapt_student(loaded.model, loaded.cfg, seq, tmp_path / "a", AdaptOptions(steps=4), "cpu", student)
    # the caller's model is untouched; the adapted one differs and is what was written
    assert all(torch.equal(v, loaded.model.state_dict()[k]) for k, v in before.items())
    written = load_checkpoint(res.checkpoint, kind="student")
    assert any(not torch.equal(written["model"][k], v) for k, v in before.items() if v.is_floating_point())
    assert all(torch.equal(written["model"][k], v) for k, v in res.model.state_dict().items())
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["config.toml", "log.jsonl", "student.pt"]
    s = res.summary
    assert s["steps"] == 4 and s["triplets"] == 6 and "cross-teaching from the teacher" in s["notes"][0]
    assert np.isfinite(s["photometric_before"]) and np.isfinite(s["photometric_after"])
    assert s["photometric_change"] == pytest.approx(
        (s["photometric_after"] - s["photometric_before"]) / s["photometric_before"]
    )
    # the after-figure is the adapted model's error, recomputed
    probe = probe_dataset(seq, loaded.cfg)
    assert len(probe) == 6
    assert photometric_error(res.model, probe, torch.device("cpu")) == pytest.approx(
        s["photometric_after"], rel=1e-5
    )


def test_photometric_error_is_lower_with_the_true_depth_than_with_a_wrong_one(world):
    """The error measures geometry: the truth beats a depth map a factor off (same poses)."""
    from geometry.warp import warp_image
    from learning.losses import min_reprojection_loss

    _, seq_dir, _ = world
    seq = read_sequence(seq_dir)
    probe = probe_dataset(seq, make_config("smoke"))
    sample = probe[3]
    t = probe.index[3][1]
    images = sample["images"][None]
    T = seq.world_from_camera
    depth = torch.from_numpy(seq.resized(64, 64).depth(t))[None, None].float()
    errs = []
    for scale in (1.0, 3.0):
        warped, valid = [], []
        for f, j in ((1, t - 1), (2, t + 1)):
            pose = torch.from_numpy(np.linalg.inv(T[j]) @ T[t]).float()[None]
            w, v = warp_image(images[:, f], depth * scale, pose, sample["K"][None])
            warped.append(w)
            valid.append(v)
        errs.append(float(min_reprojection_loss(images[:, 0], torch.stack(warped, 1), torch.stack(valid, 1))))
    assert errs[0] < errs[1]


def test_find_teacher(world, tmp_path):
    _, _, student = world
    assert find_teacher(student) == student.with_name("teacher.pt")
    lone = tmp_path / "run2" / "checkpoints"
    lone.mkdir(parents=True)
    s2 = lone / "student.pt"
    s2.write_bytes(student.read_bytes())
    assert find_teacher(s2) is None
    (tmp_path / "run2" / "teacher_path.txt").write_text(f"{student.with_name('teacher.pt')}\n")
    assert find_teacher(s2) == student.with_name("teacher.pt")


def test_teacher_anchor_without_a_teacher_means_no_cross_teaching_and_says_so(world, tmp_path):
    _, seq_dir, student = world
    lone = tmp_path / "lone.pt"
    lone.write_bytes(student.read_bytes())
    loaded = load_model(lone)
    opts = AdaptOptions(steps=1, anchor="teacher")
    res = adapt_student(loaded.model, loaded.cfg, read_sequence(seq_dir), tmp_path / "a", opts, "cpu", lone)
    assert res.summary["cross_teaching"] == 0 and "cross-teaching is off" in res.summary["notes"][0]


def test_reconstruct_adapt_writes_the_adapted_checkpoint_and_the_figures(world, tmp_path, capsys):
    _, seq_dir, student = world
    out = tmp_path / "rec"
    code = rc.main([str(seq_dir), "--checkpoint", str(student), "--adapt", "3", "--out", str(out), "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0 and "adapted for 3 steps" in printed and "photometric error" in printed
    info = json.loads((out / INFO_NAME).read_text())
    a = info["adaptation"]
    assert a["steps"] == 3 and (out / a["checkpoint"]).is_file()
    # the model record names the adapted weights, so hybrid.evaluate reruns the adapted model
    assert Path(info["model"]["checkpoint"]) == (out / "adapt" / "student.pt").absolute()
    assert info["model"]["source"] == "adapted"
    html = (out / "report.html").read_text()
    assert "Adaptation" in html and f"{a['photometric_before']:.4f}" in html
    assert "own COLMAP reconstruction as targets" in html  # what COLMAP found, or "none"
    picture = cv2.imread(str(out / "adapt" / "before_after.png"))
    assert picture is not None and picture.shape[0] > 3 * 64 and "depth before adaptation" in html


@pytest.mark.parametrize("case", ["zero steps", "too short", "teacher checkpoint"])
def test_reconstruct_adapt_bad_input_is_one_message_and_nothing_written(world, tmp_path, capsys, case):
    root, seq_dir, student = world
    args = [str(seq_dir), "--checkpoint", str(student), "--adapt", "5"]
    if case == "zero steps":
        args[-1], phrase = "0", "--adapt takes a number of steps >= 1"
    elif case == "too short":
        args += ["--frames", "4"]
        phrase = "--adapt needs at least 5"
    else:
        args[2], phrase = str(student.with_name("teacher.pt")), "fine-tunes a student checkpoint"
    out = tmp_path / "rec"
    code = rc.main([*args, "--out", str(out), "--quiet"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and phrase in err[0], err
    assert not out.exists() and not any(p.name.startswith(".rec") for p in tmp_path.iterdir())


def test_self_anchor_needs_no_teacher_and_is_the_unadapted_student(world, tmp_path):
    from hybrid.training.adapt import FrozenAnchor

    _, seq_dir, student = world
    lone = tmp_path / "lone.pt"
    lone.write_bytes(student.read_bytes())
    loaded = load_model(lone)
    seq = read_sequence(seq_dir)
    probe = probe_dataset(seq, loaded.cfg)
    sample = probe[0]
    anchor = FrozenAnchor(loaded.model, sample["K"].numpy())
    image = sample["images"][None, 0]
    with torch.no_grad():
        want = loaded.model(image, None, None, sample["K"][None])["depth"]
    assert torch.equal(anchor.predict_depth(image), want)
    anchor.train()
    assert not anchor.training and not any(p.requires_grad for p in anchor.parameters())

    opts = AdaptOptions(steps=2, anchor="self")
    res = adapt_student(loaded.model, loaded.cfg, seq, tmp_path / "a", opts, "cpu", lone)
    assert res.summary["cross_teaching"] > 0 and res.summary["anchor"] == "self"
    assert any("anchor: self" in note for note in res.summary["notes"])
    with pytest.raises(Exception, match="anchor must be one of"):
        adapt_student(loaded.model, loaded.cfg, seq, tmp_path / "b", AdaptOptions(steps=1, anchor="x"), "cpu")


def test_the_default_anchor_is_the_teacher_when_found_else_the_unadapted_student(world, tmp_path):
    """``auto`` (the default): a run's student finds its teacher; the shipped default weights, alone, anchor
    to themselves instead of adapting without cross-teaching."""
    _, seq_dir, student = world
    lone = tmp_path / "lone.pt"
    lone.write_bytes(student.read_bytes())
    seq = read_sequence(seq_dir)
    assert AdaptOptions().anchor == "auto"
    for ckpt, want, phrase in (
        (student, "teacher", "cross-teaching from the teacher"),
        (lone, "self", "anchor: self"),
    ):
        loaded = load_model(ckpt)
        opts = AdaptOptions(steps=1, sfm=False)
        res = adapt_student(loaded.model, loaded.cfg, seq, tmp_path / want, opts, "cpu", ckpt)
        assert res.summary["anchor"] == want and res.summary["cross_teaching"] > 0
        assert any(phrase in note for note in res.summary["notes"]), res.summary["notes"]
    assert any("no teacher given or found" in note for note in res.summary["notes"])


def test_adaptation_uses_the_videos_own_colmap_reconstruction_and_says_so(world, tmp_path):
    from geometry.synthetic import render_sequence
    from hybrid.data.sequence import Sequence

    _, _, student = world
    loaded = load_model(student)
    # strongly textured frames, large enough for COLMAP to register them reliably (the 128x96 fixture is not)
    r = render_sequence(scene="surface", frames=10, size=(320, 256), seed=0, texture="strong")
    seq = Sequence(images=r.images, K=r.K, name="textured")
    res = adapt_student(loaded.model, loaded.cfg, seq, tmp_path / "a", AdaptOptions(steps=2), "cpu", student)
    s = res.summary
    assert s["sfm"] is not None and s["sfm"]["registered"] >= 8 and s["sfm"]["frames"] == 10
    assert s["loss_weights"]["sparse_depth"] == 1.0 and s["loss_weights"]["pose_prior"] == 1.0
    assert any(n.startswith("COLMAP registered") for n in s["notes"])
    toml = (tmp_path / "a" / "config.toml").read_text()
    assert "sparse_depth = 1.0" in toml and "pose_prior_in_photometric = true" in toml
    assert not (tmp_path / "a" / "_sfm").exists()  # COLMAP's work folder is not left behind
    logged = [json.loads(ln) for ln in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert any("sparse_depth" in row for row in logged)
    # switched off: the paper's losses only, the two-view prior off as before
    off = adapt_student(
        loaded.model, loaded.cfg, seq, tmp_path / "b", AdaptOptions(steps=2, sfm=False), "cpu", student
    )
    assert off.summary["sfm"] is None and off.summary["loss_weights"]["sparse_depth"] == 0
    assert off.summary["loss_weights"]["pose_prior"] == 0


def test_adaptation_goes_on_without_colmap_when_it_reconstructs_nothing(world, tmp_path, caplog):
    from hybrid.data.sequence import Sequence

    _, seq_dir, student = world
    loaded = load_model(student)
    textured = read_sequence(seq_dir)
    # featureless frames: SIFT finds nothing, COLMAP fails
    flat = Sequence(images=np.full((6, 96, 128, 3), 120, np.uint8), K=textured.K, name="flat")
    res = adapt_student(loaded.model, loaded.cfg, flat, tmp_path / "a", AdaptOptions(steps=2), "cpu", student)
    s = res.summary
    assert (
        s["sfm"] is None and s["loss_weights"]["sparse_depth"] == 0 and s["loss_weights"]["pose_prior"] == 0
    )
    assert any("COLMAP could not reconstruct the sequence" in n for n in s["notes"])
    assert "COLMAP could not reconstruct" in caplog.text
    assert res.checkpoint.is_file() and not (tmp_path / "a" / "_sfm").exists()


def test_a_partial_colmap_reconstruction_is_reported_as_such():
    full = sfm_notes({"registered": 35, "frames": 35, "points": 570})
    assert len(full) == 1 and "registered 35 of 35 frames (570 points)" in full[0]
    partial = sfm_notes({"registered": 12, "frames": 35, "points": 90})
    assert len(partial) == 2 and "only 12 of 35 frames" in partial[1] and "other 23" in partial[1]
    assert len(sfm_notes({"registered": 18, "frames": 35, "points": 90})) == 1  # just over half


def test_photometric_error_leaves_out_highlights_as_the_models_term_does(world):
    """With the model's specular threshold set, pixels at or above it do not count: a threshold every pixel
    reaches leaves nothing to measure (0), the clipped glints alone change the figure."""
    import dataclasses

    _, seq_dir, _ = world
    cfg = make_config("smoke")
    probe = probe_dataset(read_sequence(seq_dir), cfg)
    torch.manual_seed(0)
    model = build_student(cfg)
    cpu = torch.device("cpu")
    plain = photometric_error(model, probe, cpu)
    assert plain > 0
    model.settings = dataclasses.replace(model.settings, specular_threshold=1e-6)
    assert photometric_error(model, probe, cpu) == 0.0
    # the render's glints clip (every channel 1.0): leaving only those out changes the figure
    assert max(float(probe[i]["images"].amin(1).max()) for i in range(len(probe))) == 1.0
    model.settings = dataclasses.replace(model.settings, specular_threshold=1.0)
    assert 0 < photometric_error(model, probe, cpu) != pytest.approx(plain, rel=1e-4)
