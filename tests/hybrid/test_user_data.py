"""A user's data is never lost, and every failure is one message: each case is run through a command's
``main`` (or as a subprocess, for Ctrl-C) and must exit 2 (130 for Ctrl-C) with one ``error:`` line and no
traceback, while every file of the input sequence stays byte-identical."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from hybrid import evaluate, reconstruct, synth, train
from hybrid.checkpoint import load_checkpoint, save_checkpoint
from hybrid.config import config_to_dict, make_config, to_toml
from hybrid.data.synthetic import generate_sequence
from hybrid.models import build_student
from hybrid.outputs import MARKER, write_marker

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def digest(folder: Path) -> dict[str, str]:
    """Every file below ``folder`` and its SHA-256."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A sequence with ground truth, another of the same length, and a smoke student checkpoint."""
    root = tmp_path_factory.mktemp("user")
    seq, other = root / "data" / "seq", root / "data" / "other"
    generate_sequence(seq, scene="lumen", frames=6, size=(64, 64), seed=0)
    generate_sequence(other, scene="surface", frames=6, size=(64, 64), seed=5)
    cfg = make_config("smoke")
    torch.manual_seed(0)
    model = build_student(cfg)
    r = model.depth_net.cost_volume.depth_range
    ckpt = save_checkpoint(
        root / "student.pt",
        {
            "kind": "student",
            "model": model.state_dict(),
            "config": config_to_dict(cfg),
            "step": 0,
            "depth_range": [float(r.d_min), float(r.d_max)],
        },
    )
    return root, seq, other, ckpt


@pytest.fixture()
def unwritable(tmp_path):
    """A folder nobody can write into: read-only mode, or (for an administrator, whom modes do not stop) the
    immutable attribute; skipped where neither holds."""
    folder = tmp_path / "locked"
    folder.mkdir()
    (folder / "inside.txt").write_text("x")
    folder.chmod(0o555)
    immutable = False
    try:
        (folder / "probe").touch()
    except OSError:
        pass
    else:
        (folder / "probe").unlink()
        immutable = subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0
        if not immutable:
            folder.chmod(0o755)
            pytest.skip("cannot make a folder read-only here")
    yield folder
    if immutable:
        subprocess.run(["chattr", "-i", str(folder)], check=True)
    folder.chmod(0o755)


def one_error(capsys, phrase: str) -> str:
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and phrase in errors[0] and "Traceback" not in err, err
    return errors[0]


@pytest.mark.parametrize(
    "where, phrase",
    [
        ("the input", "is the input"),
        ("inside the input", "lies inside the input"),
        ("around the input", "contains the input"),
        ("a folder of the user's", "not written by this tool"),
    ],
)
def test_reconstruct_never_writes_over_an_input_or_a_foreign_folder(world, capsys, where, phrase):
    root, seq, _, ckpt = world
    before = digest(root / "data")
    foreign = root / "mine"
    foreign.mkdir(exist_ok=True)
    (foreign / "notes.txt").write_text("mine")
    out = {
        "the input": seq,
        "inside the input": seq / "images" / "rec",
        "around the input": root / "data",
        "a folder of the user's": foreign,
    }[where]
    code = reconstruct.main(
        [str(seq), "--checkpoint", str(ckpt), "--out", str(out), "--overwrite", "--quiet"]
    )
    assert code == 2
    one_error(capsys, phrase)
    assert digest(root / "data") == before and (foreign / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


def test_reconstruct_writes_beside_the_input_by_default(world):
    root, seq, _, ckpt = world
    before = digest(seq)
    assert reconstruct.main([str(seq), "--checkpoint", str(ckpt), "--quiet"]) == 0
    out = seq.with_name("seq_reconstruction")
    assert (out / "reconstruction.json").is_file() and json.loads((out / MARKER).read_text())["written_by"]
    assert digest(seq) == before
    assert oct(out.stat().st_mode & 0o777) != oct(0o700)  # normal permissions, not mkdtemp's


def test_every_command_says_it_cannot_write_and_loses_nothing(world, unwritable, capsys):
    root, seq, _, ckpt = world
    before = digest(seq)
    out = unwritable / "out"
    cases = [
        (reconstruct.main, [str(seq), "--checkpoint", str(ckpt), "--out", str(out), "--quiet"]),
        (synth.main, [str(out), "--frames", "2", "--size", "32x32", "--quiet"]),
        (train.main, ["--preset", "smoke", "--data", str(seq), "--out", str(out)]),
    ]
    for main, args in cases:
        assert main(args) == 2, main.__module__
        one_error(capsys, "cannot write there")
    assert digest(seq) == before and sorted(p.name for p in unwritable.iterdir()) == ["inside.txt"]


def test_evaluate_refuses_before_any_work_where_it_cannot_write(world, tmp_path, capsys):
    root, seq, _, ckpt = world
    rec = tmp_path / "rec"
    assert reconstruct.main([str(seq), "--checkpoint", str(ckpt), "--out", str(rec), "--quiet"]) == 0
    os.chmod(rec, 0o555)
    locked = subprocess.run(["chattr", "+i", str(rec)], capture_output=True).returncode == 0
    try:
        try:
            (rec / "probe").touch()
        except OSError:
            pass
        else:
            (rec / "probe").unlink()
            pytest.skip("cannot make a folder read-only here")
        assert evaluate.main([str(rec), "--gt", str(seq), "--quiet"]) == 2
        one_error(capsys, "cannot write there")
    finally:
        if locked:
            subprocess.run(["chattr", "-i", str(rec)], check=True)
        os.chmod(rec, 0o755)


def test_evaluate_refuses_wrong_or_broken_ground_truth(world, tmp_path, capsys):
    root, seq, other, ckpt = world
    rec = tmp_path / "rec"
    assert reconstruct.main([str(seq), "--checkpoint", str(ckpt), "--out", str(rec), "--quiet"]) == 0
    # the ground truth of another sequence with as many frames
    assert evaluate.main([str(rec), "--gt", str(other), "--quiet"]) == 2
    one_error(capsys, "not the reconstruction's input")
    # the reconstruction folder given as its own ground truth
    assert evaluate.main([str(rec), "--gt", str(rec), "--quiet"]) == 2
    one_error(capsys, "is the reconstruction folder")
    # NaN in the ground-truth depth: named, with the frames and the pixels
    broken = tmp_path / "broken"
    generate_sequence(broken, scene="lumen", frames=6, size=(64, 64), seed=0)
    depth = np.load(broken / "depth" / "000003.npy")
    depth[:2, :5] = np.nan
    np.save(broken / "depth" / "000003.npy", depth)
    assert evaluate.main([str(rec), "--gt", str(broken), "--views", "", "--quiet"]) == 2
    line = one_error(capsys, "NaN")
    assert "3 (10 pixels)" in line
    assert not (rec / "metrics.json").exists()


def _run_dir(root: Path) -> Path:
    """A finished-looking run folder: marker, config and a student state."""
    run = root / "run"
    (run / "checkpoints").mkdir(parents=True)
    write_marker(run, "hybrid.train")
    (run / "config.toml").write_text(to_toml(make_config("smoke")))
    save_checkpoint(run / "checkpoints" / "student_state.pt", {"kind": "student", "model": {}, "step": 7})
    return run


def test_train_never_clobbers_a_run_nor_starts_afresh_on_resume(world, tmp_path, capsys):
    root, seq, _, _ = world
    run = _run_dir(tmp_path)
    before = digest(run)
    assert train.main(["--preset", "smoke", "--data", str(seq), "--out", str(run)]) == 2
    one_error(capsys, "already holds a run (student at step 7)")
    empty = tmp_path / "empty"
    assert train.main(["--data", str(seq), "--out", str(empty), "--resume"]) == 2
    one_error(capsys, "--resume found no run")
    assert train.main(["--preset", "smoke", "--data", str(seq), "--out", str(seq / "run")]) == 2
    one_error(capsys, "lies inside the input")
    assert train.main(["--data", str(seq), "--out", str(run), "--resume", "--preset", "cpu"]) == 2
    one_error(capsys, "trained with --preset smoke")
    assert train.main(["--data", str(seq), "--out", str(tmp_path / "new")]) == 2
    one_error(capsys, "--preset is required")
    assert digest(run) == before and not empty.exists() and not (tmp_path / "new").exists()


def test_resume_truncates_the_log_to_the_checkpoint(tmp_path):
    from hybrid.training.run import truncate_log

    log = tmp_path / "log.jsonl"
    rows = [("teacher:flow", 1), ("teacher:depth", 2), ("student:student", 1), ("student:student", 2)]
    rows += [("student:student", 3)]
    log.write_text("".join(json.dumps({"stage": s, "step": k, "loss": 0.1}) + "\n" for s, k in rows))
    truncate_log(log, {"teacher": 2, "student": 2})
    kept = [(r["stage"], r["step"]) for r in map(json.loads, log.read_text().splitlines())]
    assert kept == rows[:4]


def _wait_for(predicate, proc, timeout: float = 300.0) -> None:
    t0 = time.time()
    while not predicate():
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.time() - t0 < timeout, "timed out"
        time.sleep(0.2)


@pytest.mark.slow
def test_ctrl_c_in_training_keeps_the_last_checkpoint_and_exits_130(tmp_path):
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "hybrid.train",
        "--preset",
        "smoke",
        "--data",
        "synthetic",
        "--out",
        str(run),
    ]
    cmd += ["--set", "checkpoint_every=1"]
    proc = subprocess.Popen(cmd, env=ENV, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: (run / "checkpoints" / "teacher_state.pt").is_file(), proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err[-2000:]
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert last.startswith("interrupted:") and "--resume" in last and "Traceback" not in err
    assert load_checkpoint(run / "checkpoints" / "teacher_state.pt", kind="teacher")["step"] >= 1
    assert not list(run.rglob("*.tmp"))


@pytest.mark.slow
def test_ctrl_c_in_reconstruction_leaves_nothing_and_exits_130(world, tmp_path):
    root, _, _, ckpt = world
    seq = tmp_path / "long"
    generate_sequence(seq, scene="surface", frames=40, size=(256, 192), seed=1)
    before = digest(seq)
    out = tmp_path / "rec"
    cmd = [sys.executable, "-m", "hybrid.reconstruct", str(seq), "--checkpoint", str(ckpt), "--out", str(out)]
    proc = subprocess.Popen(cmd, env=ENV, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: any(p.name.startswith(".rec.") for p in tmp_path.iterdir()), proc)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("interrupted:") and "Traceback" not in err
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".rec.")]
    assert digest(seq) == before
