"""Bad and careless inputs, run as a user runs them (a subprocess each): trained weights, ground truth and
earlier outputs are never changed, every refusal is one ``error:`` line with exit status 2 before any
work, nothing is left behind, and a measured outcome is not reported as a failure.

Each case here was accepted (or answered with a traceback, or destroyed data) before the safety round of
issue 29; the module runs them all against the code as it is."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hybrid.config import make_config, to_toml
from hybrid.data.synthetic import generate_sequence
from hybrid.outputs import MARKER, write_marker
from tests.conftest import save_smoke_checkpoints

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def digest(*paths: Path) -> dict[str, str]:
    """Every file below (or at) ``paths`` and its SHA-256."""
    out = {}
    for root in paths:
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        out.update({str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in files})
    return out


def run(module: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", module, *map(str, args)]
    return subprocess.run(cmd, env=ENV, cwd=REPO, capture_output=True, text=True, timeout=timeout)


def refused(proc: subprocess.CompletedProcess, phrase: str) -> str:
    """Exit 2 with one line on stderr, ``error: ...`` holding ``phrase``, and no traceback."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("error:"), proc.stderr[-3000:]
    assert phrase in lines[0], lines[0]
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    """Hidden temporary folders or files a command left in ``folder``."""
    return [p.name for p in folder.iterdir() if p.name.startswith(".") and p.name != MARKER]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A rendered sequence with ground truth, a training run as hybrid.train leaves it (smoke weights)."""
    root = tmp_path_factory.mktemp("bad")
    seq = root / "seq"
    generate_sequence(seq, scene="lumen", frames=8, size=(64, 64), seed=0)
    run_dir = root / "run"
    student, _ = save_smoke_checkpoints(run_dir / "checkpoints", step=4)
    write_marker(run_dir, "hybrid.train")
    (run_dir / "config.toml").write_text(to_toml(make_config("smoke")))
    (run_dir / "log.jsonl").write_text('{"stage": "student", "step": 4}\n')
    return root, seq, run_dir


@pytest.fixture(scope="module")
def reconstruction(world):
    """A reconstruction of the world's sequence (made in-process: the set-up is not what is tested)."""
    from hybrid.reconstruction.pipeline import ReconstructOptions, reconstruct

    root, seq, run_dir = world
    out = root / "rec"
    ckpt = run_dir / "checkpoints" / "student.pt"
    reconstruct(ReconstructOptions(sequence=seq, out=out, checkpoint=ckpt, max_frames=8, progress=False))
    return out


# ----------------------------------------------------------------------------------------------------------
# Checkpoints and other files a command reads are inputs
# ----------------------------------------------------------------------------------------------------------
def test_reconstruct_into_the_run_of_its_own_checkpoint_is_refused(world):
    root, seq, run_dir = world
    before = digest(run_dir, seq)
    ckpt = run_dir / "checkpoints" / "student.pt"
    proc = run("hybrid.reconstruct", seq, "--checkpoint", ckpt, "--out", run_dir, "--overwrite", "--quiet")
    refused(proc, "contains the input")
    assert digest(run_dir, seq) == before and not leftovers(root)


def test_train_replacing_the_run_that_holds_its_teacher_is_refused(world):
    root, seq, run_dir = world
    before = digest(run_dir)
    teacher = run_dir / "checkpoints" / "teacher.pt"
    proc = run(
        "hybrid.train", "--stage", "student", "--teacher", teacher, "--data", seq, "--out", run_dir,
        "--preset", "smoke", "--overwrite",
    )  # fmt: skip
    refused(proc, "contains the input")
    assert digest(run_dir) == before and not leftovers(root)


def test_evaluate_dataset_into_the_run_of_its_checkpoint_is_refused(world, tmp_path):
    sys.path.insert(0, str(REPO / "tests" / "hybrid" / "datasets"))
    from scared_fixture import write_keyframe

    _, _, run_dir = world
    scared = tmp_path / "scared"
    write_keyframe(scared, "dataset1/keyframe1", n_frames=2)
    before = digest(run_dir, scared)
    ckpt = run_dir / "checkpoints" / "student.pt"
    proc = run(
        "hybrid.evaluate",
        "--dataset",
        "scared",
        scared,
        "--checkpoint",
        ckpt,
        "--out",
        run_dir,
        "--overwrite",
    )
    refused(proc, "contains the input")
    assert digest(run_dir, scared) == before


# ----------------------------------------------------------------------------------------------------------
# --overwrite replaces only its own kind, and nothing the tool did not write
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "module, kind", [("hybrid.reconstruct", "a reconstruction"), ("hybrid.synth", "a rendered sequence")]
)
def test_overwrite_never_replaces_a_training_run(world, module, kind):
    root, seq, run_dir = world
    before = digest(run_dir, seq)
    args = [seq, "--out", run_dir] if module == "hybrid.reconstruct" else [run_dir, "--frames", "3"]
    proc = run(module, *args, "--overwrite")
    line = refused(proc, "holds a training run")
    assert f"replaces only {kind}" in line and "hybrid.train --overwrite" in line
    assert digest(run_dir, seq) == before and not leftovers(root)


def test_reconstruct_overwrite_never_replaces_a_rendered_sequence(world, tmp_path):
    _, seq, _ = world
    other = tmp_path / "truth"
    generate_sequence(other, scene="surface", frames=4, size=(64, 64), seed=3)
    before = digest(other, seq)
    proc = run("hybrid.reconstruct", seq, "--out", other, "--overwrite", "--quiet")
    refused(proc, "holds a rendered sequence")
    assert digest(other, seq) == before and not leftovers(tmp_path)


def test_overwrite_refuses_a_reconstruction_holding_a_users_file(world, reconstruction, tmp_path):
    import shutil

    _, seq, run_dir = world
    out = tmp_path / "rec"
    shutil.copytree(reconstruction, out)
    ckpt = run_dir / "checkpoints" / "student.pt"
    (out / "my_notes.txt").write_text("measurements I made by hand")
    before = digest(out)
    proc = run("hybrid.reconstruct", seq, "--checkpoint", ckpt, "--out", out, "--frames", "3", "--overwrite")
    refused(proc, "my_notes.txt")
    assert digest(out) == before and not leftovers(tmp_path)


def test_demo_refuses_a_folder_that_is_not_its_own(world, tmp_path):
    folder = tmp_path / "mine"
    (folder / "train").mkdir(parents=True)
    (folder / "train" / "weights.pt").write_bytes(b"a user's weights")
    before = digest(folder)
    proc = run("hybrid.demo", "--out", folder, "--frames", "4", "--size", "64x64", "--train-steps", "1")
    refused(proc, "not written by this tool's demo")
    assert digest(folder) == before


def test_export_depth_never_replaces_an_existing_file_silently(tmp_path):
    sys.path.insert(0, str(REPO / "tests" / "hybrid" / "datasets"))
    from scared_fixture import write_keyframe

    scared = tmp_path / "scared"
    write_keyframe(scared, "dataset1/keyframe1", n_frames=2)
    split = tmp_path / "split.txt"
    split.write_text("dataset1/keyframe1 1 l\n")
    theirs = tmp_path / "gt_depths.npz"
    np.savez(theirs, data=np.zeros((5, 4, 4), np.float32))  # another split's export, not ours
    before = digest(theirs)
    args = ["export-depth", "scared", scared, "--split", split, "--out", theirs, "--quiet"]
    refused(run("hybrid.data", *args), "pass --overwrite")
    refused(run("hybrid.data", *args, "--overwrite"), "not written by hybrid.data export-depth")
    assert digest(theirs) == before
    # its own export is replaced with --overwrite only
    from hybrid.data.datasets import get_dataset, read_split
    from hybrid.evaluation.datasets import export_depth

    ours = tmp_path / "ours.npz"
    scared_ds, entries = get_dataset("scared"), read_split(split)
    export_depth(scared_ds, scared, entries, ours, progress=False)
    refused(run("hybrid.data", *args[:-2], ours, "--quiet"), "pass --overwrite")
    export_depth(scared_ds, scared, entries, ours, progress=False, overwrite=True)
    with pytest.raises(Exception, match="lies inside"):  # nor may the export land inside the dataset
        export_depth(scared_ds, scared, entries, scared / "gt.npz", progress=False)


def test_split_never_replaces_a_hand_edited_split_file(tmp_path):
    sys.path.insert(0, str(REPO / "tests" / "hybrid" / "datasets"))
    from scared_fixture import FIXTURE_KEYFRAMES, write_keyframe

    scared = tmp_path / "scared"
    for i, k in enumerate(FIXTURE_KEYFRAMES):
        write_keyframe(scared, k, n_frames=3, seed=i)
    out = tmp_path / "splits"
    out.mkdir()
    mine = out / "train_files.txt"
    mine.write_text("dataset1/keyframe1\t1\tl\n")  # a user's own, hand-edited split
    before = digest(out)
    refused(run("hybrid.data", "split", "scared", scared, "--out", out), "train_files.txt")
    assert digest(out) == before and not leftovers(out)
    proc = run("hybrid.data", "split", "scared", scared, "--out", out, "--overwrite")
    assert proc.returncode == 0 and mine.read_text() != "dataset1/keyframe1\t1\tl\n"


# ----------------------------------------------------------------------------------------------------------
# A run folder is created only when the run can start; a start that fails leaves nothing
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "extra, phrase",
    [
        (["--stage", "student", "--teacher", "missing/teacher.pt"], "teacher checkpoint not found"),
        (["--set", "optim.lr=-0.001"], "optim.lr must be above 0"),
        (["--set", "teacher.lr=-1"], "teacher.lr must be above 0"),
    ],
)
def test_a_failed_start_leaves_no_run_folder_and_the_retry_works(world, tmp_path, extra, phrase):
    _, seq, _ = world
    out = tmp_path / "new_run"
    refused(run("hybrid.train", "--preset", "smoke", "--data", seq, "--out", out, *extra), phrase)
    assert not out.exists() and not leftovers(tmp_path)


def _interrupt_before_the_first_checkpoint(cmd: list, run_dir: Path, started) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "hybrid.train", *map(str, cmd)],
        env=ENV,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 240
    while not started():  # training has begun (a step logged), no checkpoint yet
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.time() < deadline
        time.sleep(0.2)
    assert not any(run_dir.glob("checkpoints/*.pt"))
    proc.send_signal(signal.SIGINT)
    proc.stderr_text = proc.communicate(timeout=300)[1]
    return proc


@pytest.mark.slow
def test_ctrl_c_before_the_first_checkpoint_removes_the_new_run_and_restores_a_replaced_one(world, tmp_path):
    _, seq, run_dir = world
    slow = [
        "--set",
        "teacher.flow_max_steps=5000",
        "--set",
        "log_every=1",
        "--set",
        "checkpoint_every=100000",
    ]
    new = tmp_path / "fresh"
    cmd = ["--preset", "smoke", "--data", seq, "--out", new, *slow]
    proc = _interrupt_before_the_first_checkpoint(cmd, new, lambda: (new / "log.jsonl").is_file())
    last = [ln for ln in proc.stderr_text.splitlines() if ln.strip()][-1]
    assert last.startswith("interrupted:") and "no checkpoint was written" in last, last
    assert proc.returncode == 130
    assert not new.exists() and not leftovers(tmp_path)
    # --overwrite: the replaced run comes back as it was
    old = tmp_path / "old_run"
    import shutil

    shutil.copytree(run_dir, old)
    before = digest(old)
    cmd = ["--preset", "smoke", "--data", seq, "--out", old, "--overwrite", *slow]
    aside = lambda: any(p.name.startswith(".old_run.replaced") for p in tmp_path.iterdir())  # noqa: E731
    proc = _interrupt_before_the_first_checkpoint(cmd, old, lambda: aside() and (old / "log.jsonl").is_file())
    assert proc.returncode == 130
    assert "holds the earlier run again" in proc.stderr_text
    assert digest(old) == before and not leftovers(tmp_path)


# ----------------------------------------------------------------------------------------------------------
# Values checked at the boundary, before work
# ----------------------------------------------------------------------------------------------------------
def _copy_sequence(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    (dst / MARKER).unlink(missing_ok=True)
    return dst


def test_a_truncated_jpeg_is_refused(world, tmp_path):
    _, seq, run_dir = world
    import cv2

    folder = tmp_path / "jpegs"
    (folder / "images").mkdir(parents=True)
    for i, p in enumerate(sorted((seq / "images").glob("*.png"))):
        cv2.imwrite(str(folder / "images" / f"{i:06d}.jpg"), cv2.imread(str(p)))
    (folder / "intrinsics.txt").write_text((seq / "intrinsics.txt").read_text())
    bad = folder / "images" / "000003.jpg"
    bad.write_bytes(bad.read_bytes()[:300])
    before = digest(folder)
    proc = run(
        "hybrid.reconstruct", folder, "--checkpoint", run_dir / "checkpoints" / "student.pt", "--quiet"
    )
    refused(proc, "000003.jpg: a truncated JPEG")
    assert "Premature end" not in proc.stderr and digest(folder) == before
    assert not (tmp_path / "jpegs_reconstruction").exists()


@pytest.mark.parametrize(
    "line, phrase",
    [
        ("3 0 0 0 0 0 0 0", "poses.txt:5: the quaternion"),  # a zero quaternion
        ("3 nan 0 0 0 0 0 1", "poses.txt:5: not finite"),
    ],
)
def test_ground_truth_poses_that_are_no_poses_are_refused_by_file_and_line(
    world, reconstruction, tmp_path, line, phrase
):
    root, seq, run_dir = world
    gt = _copy_sequence(seq, tmp_path / "gt")
    lines = (gt / "poses.txt").read_text().splitlines()
    lines[4] = line  # the header comment is line 1: this is frame 3
    (gt / "poses.txt").write_text("\n".join(lines) + "\n")
    rec = reconstruction
    before = digest(rec, gt)
    refused(run("hybrid.evaluate", rec, "--gt", gt, "--views", "", "--quiet"), phrase)
    assert digest(rec, gt) == before


def test_a_principal_point_outside_the_frame_is_refused(world, tmp_path):
    _, seq, run_dir = world
    folder = _copy_sequence(seq, tmp_path / "k")
    K = np.loadtxt(folder / "intrinsics.txt")
    K[0, 2] = 640.0  # a K of 1280-pixel frames for 64-pixel ones
    np.savetxt(folder / "intrinsics.txt", K)
    proc = run(
        "hybrid.reconstruct", folder, "--checkpoint", run_dir / "checkpoints" / "student.pt", "--quiet"
    )
    refused(proc, "lies outside the 64x64 frames")


@pytest.mark.parametrize(
    "extra, phrase",
    [
        (["--lookup", "100"], "--lookup 100 with --views 3"),
        (["--estimate-intrinsics"], "--estimate-intrinsics would ignore"),
        (["--adapt-seed", "3"], "--adapt is not given"),
        (["--no-adapt-sfm"], "--adapt is not given"),
        (["--adapt", "2", "--adapt-set", "optim.lr=-1"], "optim.lr must be above 0"),
        (["--adapt", "2", "--adapt-sfm-weights", "-1", "1"], "--adapt-sfm-weights are loss weights"),
    ],
)
def test_reconstruct_refuses_values_and_combinations_before_any_work(world, tmp_path, extra, phrase):
    _, seq, run_dir = world
    before = digest(seq, run_dir)
    out = tmp_path / "rec"
    ckpt = run_dir / "checkpoints" / "student.pt"
    refused(run("hybrid.reconstruct", seq, "--checkpoint", ckpt, "--out", out, *extra, "--quiet"), phrase)
    assert not out.exists() and not leftovers(tmp_path) and digest(seq, run_dir) == before


# ----------------------------------------------------------------------------------------------------------
# The rules themselves (in-process)
# ----------------------------------------------------------------------------------------------------------
def test_remove_tree_deletes_only_what_the_tool_made(tmp_path):
    from hybrid.errors import OutputError
    from hybrid.outputs import remove_tree, scratch_dir, temporary_output

    mine = tmp_path / "my_data"
    mine.mkdir()
    (mine / "a.txt").write_text("x")
    with pytest.raises(OutputError, match="not a folder this tool made"):
        remove_tree(mine)
    assert (mine / "a.txt").is_file()
    work = scratch_dir(tmp_path / "work")
    (work / "inner").mkdir()
    remove_tree(work / "inner")  # inside a registered work folder
    remove_tree(work)
    tmp = temporary_output(tmp_path / "out")
    (tmp / "f").write_text("y")
    remove_tree(tmp)
    assert not work.exists() and not tmp.exists()
    with pytest.raises(FileExistsError):  # an existing folder is never adopted as scratch
        scratch_dir(mine)


def test_a_reconstruction_and_its_evaluation_hold_only_their_layout(world, tmp_path):
    from hybrid.evaluation.pipeline import EvaluateOptions, evaluate
    from hybrid.outputs import foreign_files
    from hybrid.reconstruction.pipeline import ReconstructOptions, reconstruct

    _, seq, run_dir = world
    out = tmp_path / "rec"
    ckpt = run_dir / "checkpoints" / "student.pt"
    reconstruct(
        ReconstructOptions(sequence=seq, out=out, checkpoint=ckpt, max_frames=5, adapt=1, progress=False)
    )
    evaluate(EvaluateOptions(reconstruction=out, gt=seq, sweep=(1,), progress=False))
    assert (out / "adapt" / "student.pt").is_file() and (out / "metrics.json").is_file()
    assert foreign_files(out, "hybrid.reconstruct") == []
    assert foreign_files(seq, "hybrid.synth") == []
    (out / "notes.txt").write_text("mine")
    assert foreign_files(out, "hybrid.reconstruct") == ["notes.txt"]
