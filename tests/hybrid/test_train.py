"""hybrid.train end to end on the smoke preset: it learns, resumes exactly, runs under torchrun, fails clearly."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hybrid.checkpoint import load_checkpoint
from hybrid.config import make_config, to_toml
from hybrid.data.samples import TripletDataset
from hybrid.data.sources import load_sequences
from hybrid.models import build_student
from hybrid.train import main

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def _run(args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "hybrid.train", *args],
        capture_output=True,
        text=True,
        env=ENV,
        cwd=REPO,
        timeout=timeout,
    )


def _losses(run_dir: Path, stage: str) -> dict[int, float]:
    rows = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if r["stage"] == stage}


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path):
    common = [
        "--preset",
        "smoke",
        "--data",
        "synthetic:surface",
        "--stage",
        "student",
        "--set",
        "loss.cross_teaching=0",
        "--set",
        "log_every=1",
        "--set",
        "checkpoint_every=3",
    ]
    full, part = tmp_path / "full", tmp_path / "part"
    assert _run([*common, "--out", str(full), "--set", "optim.max_steps=6"]).returncode == 0
    assert _run([*common, "--out", str(part), "--set", "optim.max_steps=3"]).returncode == 0
    # As if the run had logged steps 4 and 5 and died before their checkpoint: the resume cuts them.
    with open(part / "log.jsonl", "a") as f:
        for step in (4, 5):
            f.write(json.dumps({"stage": "student:student", "step": step, "loss": -1.0}) + "\n")
    res = _run([*common, "--out", str(part), "--resume", "--set", "optim.max_steps=6"])
    assert res.returncode == 0, res.stderr[-3000:]
    assert "resuming" in res.stderr and "student at step 3" in res.stderr
    rows = [json.loads(line) for line in (part / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["stage"] == "student:student"] == [1, 2, 3, 4, 5, 6]  # each once
    a, b = _losses(full, "student:student"), _losses(part, "student:student")
    assert sorted(b) == [1, 2, 3, 4, 5, 6]
    for step in (4, 5, 6):
        assert b[step] == pytest.approx(a[step], rel=1e-5, abs=1e-7), (step, a, b)
    wa = load_checkpoint(full / "checkpoints" / "student.pt")["model"]
    wb = load_checkpoint(part / "checkpoints" / "student.pt")["model"]
    assert all(torch.allclose(wa[k].float(), wb[k].float(), atol=1e-5) for k in wa)
    # a run holds only what hybrid.train writes there, so --overwrite may replace it
    from hybrid.outputs import foreign_files

    assert foreign_files(full, "hybrid.train") == [] and foreign_files(part, "hybrid.train") == []


@pytest.mark.slow
def test_torchrun_two_processes_hold_the_same_weights(tmp_path):
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--standalone",
        "-m",
        "hybrid.train",
        "--preset",
        "smoke",
        "--data",
        "synthetic:surface",
        "--stage",
        "student",
        "--set",
        "loss.cross_teaching=0",
        "--set",
        "optim.max_steps=3",
        "--out",
        str(out),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, env=ENV, cwd=REPO, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["weights_consistent"] is True


def test_bad_inputs_fail_clearly(tmp_path, capsys):
    out = str(tmp_path / "runs" / "run")
    (tmp_path / "empty").mkdir()
    cases = [
        (["--data", str(tmp_path / "missing")], "does not exist"),
        (["--data", str(tmp_path / "empty")], "no images"),
        (["--data", "synthetic", "--set", "loss.nonsense=1"], "no such config key"),
        (["--data", "synthetic", "--set", "data.synth_frames=2"], "at least 3"),
        (
            [
                "--data",
                "synthetic",
                "--set",
                "loss.cross_teaching=0",
                "--set",
                "model.pose_init=teacher",
            ],
            "pass --teacher CKPT",
        ),
    ]
    for extra, message in cases:
        code = main(["--preset", "smoke", "--out", out, "--stage", "student", *extra])
        err = capsys.readouterr().err
        assert code == 2 and message in err, (extra, err)


def test_checkpoint_of_another_model_is_refused(tmp_path, capsys):
    cfg = make_config("smoke")
    from hybrid.checkpoint import save_checkpoint

    model = build_student(cfg)
    save_checkpoint(tmp_path / "student.pt", {"kind": "student", "model": model.state_dict()})
    # A student checkpoint given where the teacher belongs.
    code = main(
        [
            "--preset",
            "smoke",
            "--data",
            "synthetic",
            "--out",
            str(tmp_path / "r"),
            "--stage",
            "student",
            "--teacher",
            str(tmp_path / "student.pt"),
        ]
    )
    assert code == 2 and "expected a 'teacher'" in capsys.readouterr().err
    # Weights of another architecture (more depth bins) under --resume.
    other = build_student(make_config("smoke", overrides=["model.num_bins=24"]))
    run = tmp_path / "r2"
    save_checkpoint(
        run / "checkpoints" / "student_state.pt", {"kind": "student", "model": other.state_dict(), "step": 1}
    )
    (run / "config.toml").write_text(to_toml(make_config("smoke")))
    code = main(
        [
            "--preset",
            "smoke",
            "--data",
            "synthetic",
            "--out",
            str(run),
            "--stage",
            "student",
            "--resume",
            "--set",
            "loss.cross_teaching=0",
        ]
    )
    assert code == 2 and "do not fit this model" in capsys.readouterr().err


def _numbered_sequence(n=12, size=(64, 64)):
    """Frame i is filled with the value 10 * i, so a sample's frames tell which indices it read."""
    from hybrid.data.sequence import Sequence

    images = np.stack([np.full((*size[::-1], 3), 10 * i, np.uint8) for i in range(n)])
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    return Sequence(images=images, K=K, name="numbered")


def _frame_indices(sample):
    return [round(float(im.mean()) * 255 / 10) for im in sample["images"]]


def test_frame_steps_pick_frames_t_minus_k_t_t_plus_k_inside_the_sequence():
    seq = _numbered_sequence()
    plain = TripletDataset([seq], 64, 64, num_lookup=2, num_keypoints=0, color_aug=False)
    wide = TripletDataset([seq], 64, 64, num_lookup=2, num_keypoints=0, color_aug=False, frame_step_max=3)
    steps = []
    for i in range(len(wide)):
        s, t = wide.index[i]
        a, b = plain[i], wide[i]
        k = int(b["frame_step"])
        steps.append(k)
        assert int(a["frame_step"]) == 1
        assert _frame_indices(a)[:3] == [t, t - 1, t + 1]
        assert 1 <= k <= min(3, t, len(seq) - 1 - t)
        got = _frame_indices(b)
        assert got[:3] == [t, t - k, t + k]
        # The second lookup frame t - 2k, or the target itself (marked invalid) before the start.
        assert got[3] == (t - 2 * k if t - 2 * k >= 0 else t)
        assert bool(b["lookup_valid"][1]) == (t - 2 * k >= 0)
        # The step has its own random stream: the other draws equal those of the step-1 dataset.
        assert bool(a["static"]) == bool(b["static"]) and bool(a["zero_cv"]) == bool(b["zero_cv"])
    assert set(steps) == {1, 2, 3}
    with pytest.raises(ValueError, match="frame_step_max"):
        TripletDataset([seq], 64, 64, num_keypoints=0, frame_step_max=0)


def test_dataset_pose_prior_is_the_two_view_pose_of_each_loss_source():
    from geometry.two_view import relative_pose
    from hybrid.data.samples import PRIOR_POINTS

    cfg = make_config("smoke")
    cfg.data.synth_frames = 8
    seq = load_sequences(["synthetic:lumen"], cfg)
    ds = TripletDataset(seq, 64, 64, num_keypoints=0, color_aug=False, frame_step_max=2, pose_prior=True)
    sample = ds[3]
    assert sample["pose_prior"].shape == (2, 4, 4) and sample["pose_prior_valid"].dtype == torch.bool
    s, t = ds.index[3]
    k = int(sample["frame_step"])
    for f, j in ((1, t - k), (2, t + k)):
        est = relative_pose(
            sample["images"][0].permute(1, 2, 0).numpy(),
            sample["images"][f].permute(1, 2, 0).numpy(),
            sample["K"].numpy(),
        )
        np.testing.assert_allclose(sample["pose_prior"][f - 1].numpy(), est.b_from_a, atol=1e-6)
        assert bool(sample["pose_prior_valid"][f - 1]) == est.ok
        n = len(est.points_a)
        assert sample["pose_prior_points"].shape == (2, 2, PRIOR_POINTS, 2)
        assert sample["pose_prior_weights"][f - 1].sum() == n
        np.testing.assert_allclose(sample["pose_prior_points"][f - 1, 0, :n].numpy(), est.points_a)
        np.testing.assert_allclose(sample["pose_prior_points"][f - 1, 1, :n].numpy(), est.points_b)
        assert (s, t, j) in ds._prior_cache
    assert "pose_prior" not in TripletDataset(seq, 64, 64, num_keypoints=0)[3]


class _Constant(torch.utils.data.Dataset):
    """Four samples of one number: enough for the loop to step, log and schedule."""

    def __len__(self):
        return 4

    def __getitem__(self, i):
        return {"x": torch.tensor([1.0])}

    def set_epoch(self, epoch):
        pass


class _Quadratic(torch.nn.Module):
    def __init__(self, w: torch.nn.Parameter):
        super().__init__()
        self.w, self.log = w, {}

    def forward(self, batch):
        return (self.w * batch["x"]).square().sum()


def test_each_teacher_stage_of_the_paper_preset_starts_at_its_learning_rate(tmp_path):
    """AF-SfMLearner restarts the step schedule for each stage: the depth stage starts at teacher.lr (1e-4)
    and drops x0.1 after optim.lr_step_epochs of its own epochs, not of the flow stage's."""
    from hybrid.training.loop import Dist, Loop, total_steps

    cfg = make_config("paper")
    cfg.log_every, cfg.checkpoint_every = 1, 10**6
    loop = Loop(tmp_path, cfg, Dist(), torch.device("cpu"), _Constant())
    w = torch.nn.Parameter(torch.ones(1))
    spe = loop.steps_per_epoch(2)
    flow = total_steps(cfg.teacher.flow_epochs, 0, spe)
    depth = total_steps(cfg.teacher.depth_epochs, 0, spe)
    for stage, first, stop in (("flow", 0, flow), ("depth", flow, flow + depth)):
        loop.run(
            "teacher", _Quadratic(w), [w], stop, 2, cfg.teacher.lr, lambda: {"model": {}}, None, first, stage
        )
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    lr = {(r["stage"], r["step"]): r["lr"] for r in rows}  # the rate of the step after the logged one
    assert lr[("teacher:flow", 1)] == pytest.approx(1e-4)
    assert lr[("teacher:depth", flow + 1)] == pytest.approx(1e-4)  # it was 1e-5
    step_epochs = cfg.optim.lr_step_epochs
    assert lr[("teacher:depth", flow + step_epochs * spe - 1)] == pytest.approx(1e-4)
    assert lr[("teacher:depth", flow + step_epochs * spe)] == pytest.approx(1e-5)


def test_static_camera_and_zeroed_cost_volume_each_take_a_quarter_of_the_samples():
    seq = _numbered_sequence()
    ds = TripletDataset([seq], 64, 64, num_keypoints=0, color_aug=False)
    static = zero = both = n = 0
    for epoch in range(100):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            s = ds[i]
            static, zero, both = (
                static + bool(s["static"]),
                zero + bool(s["zero_cv"]),
                both + bool(s["static"] & s["zero_cv"]),
            )
            n += 1
    assert n == 1000 and both == 0
    assert abs(static / n - 0.25) < 0.035 and abs(zero / n - 0.25) < 0.035, (static / n, zero / n)  # was 0.19


def test_the_student_freezes_its_pose_net_and_range_at_the_configured_step(tmp_path):
    out = tmp_path / "run"
    common = ["--preset", "smoke", "--data", "synthetic", "--stage", "student", "--out", str(out)]
    overrides = [
        "loss.cross_teaching=0",
        "model.pose_init=random",
        "optim.freeze_pose_range_step=4",
        "keep_last=2",
    ]
    assert main([*common, *[a for o in overrides for a in ("--set", o)]]) == 0
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    d_min = {r["step"]: r["d_min"] for r in rows if r["stage"].startswith("student")}
    assert len({d_min[s] for s in range(1, 5)}) == 4  # the range moves until the freeze
    assert len({d_min[s] for s in range(5, 11)}) == 1  # then it stays
    final = load_checkpoint(out / "checkpoints" / "student.pt", kind="student")["model"]
    snap = load_checkpoint(out / "checkpoints" / "student-step0000005.pt", kind="student")["model"]
    pose = [k for k in final if k.startswith("pose_net.")]
    depth = [k for k in final if k.startswith("depth_net.") and final[k].is_floating_point()]
    assert pose and all(torch.equal(final[k], snap[k]) for k in pose)
    assert any(not torch.equal(final[k], snap[k]) for k in depth)


def test_a_student_only_run_resumes_with_the_teacher_it_was_started_with(tmp_path):
    cfg = make_config("smoke")
    torch.manual_seed(0)
    teacher = tmp_path / "elsewhere" / "teacher.pt"
    teacher.parent.mkdir()
    from hybrid.checkpoint import save_checkpoint
    from hybrid.config import config_to_dict
    from hybrid.models import build_teacher

    save_checkpoint(
        teacher,
        {
            "kind": "teacher",
            "model": build_teacher(cfg).state_dict(),
            "config": config_to_dict(cfg),
            "step": 0,
        },
    )
    out = tmp_path / "run"
    common = ["--preset", "smoke", "--data", "synthetic:surface", "--stage", "student", "--out", str(out)]
    assert main([*common, "--teacher", str(teacher), "--set", "optim.max_steps=2"]) == 0
    assert (out / "teacher_path.txt").read_text().strip() == str(teacher.resolve())
    assert main([*common, "--resume", "--set", "optim.max_steps=3"]) == 0  # no --teacher this time
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["stage"] == "student:student"] == [1, 2, 3]
    assert "cross_teaching" in rows[-1]  # the teacher was there: cross-teaching ran
