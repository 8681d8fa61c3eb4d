"""Every experiment runs end to end on tiny input (so none can rot) and writes the results it reports."""

from __future__ import annotations

import json

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch

from experiments import (
    accuracy_synthetic,
    loss_landscape,
    param_counts,
    pose_graph_refinement,
    pose_oracle,
    probe_cost_volume,
    probe_student,
    readme_figure,
    self_calibration,
    two_view_pose,
)
from hybrid.checkpoint import save_checkpoint
from hybrid.config import config_to_dict, make_config
from hybrid.data.synthetic import generate_sequence
from hybrid.models import build_student, build_teacher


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
    report = accuracy_synthetic.main(args + ["--views", "3", "--threads", "1"])
    assert _written(out)["seeds"] == [1000, 1001] and set(report["by_scene"]) == {"lumen", "surface"}
    rows = report["results"]
    assert set(rows) == {"trained", "untrained", "constant", "teacher (single frame)"}
    # V = 3: only frames 2 and 3 of each sequence have two earlier frames, so 4 frames are scored
    assert all(rows[k]["n_frames"] == 4 and 0 <= rows[k]["abs_rel"]["mean"] < 1 for k in rows)
    # this "trained" student is the untrained one's twin (same seed): the two rows agree
    assert rows["trained"]["abs_rel"]["mean"] == pytest.approx(rows["untrained"]["abs_rel"]["mean"], rel=1e-5)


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
    report = loss_landscape.main(args + ["--out", str(tmp_path / "ll.json"), "--threads", "1"])
    margins = report["results"]["lumen"]["step1"]["pixel_automask"]
    assert set(margins) >= {"gt", "constant", "pose:identity"}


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


@pytest.mark.slow
def test_self_calibration(tmp_path):
    args = ["--sequences", "1", "--frames", "12", "--size", "192x160", "--models", "SIMPLE_PINHOLE"]
    report = self_calibration.main(args + ["--sinus", "", "--out", str(tmp_path / "s.json")])
    (row,) = report["rows"]
    assert row["model"] == "SIMPLE_PINHOLE" and row["kind"] == "rendered"
    assert row["ok"] is False or (row["fx_true"] > 0 and abs(row["focal_error"]) < 10)
    assert report["summary"]["SIMPLE_PINHOLE rendered"]["runs"] == 1
