"""Behaviour pin: the first training steps' losses on a fixed seed, recorded before a refactor.

Two runs through the command line: the ``smoke`` preset as it is, and the ``smoke`` preset with the
``cpu`` preset's departures from the paper (classical two-view poses in teacher and student, fitted length,
pose prior, wider frame steps, PoseNet from the teacher, cross-teaching 0.5). Every logged term of every
step (teacher flow, teacher depth, student) must equal the recorded value; a refactor that changes what a
step computes fails here. Record anew only for a change of behaviour that is meant, and say so in the commit:

    PIN_LOSSES_WRITE=1 OMP_NUM_THREADS=1 python -m pytest tests/hybrid/test_pinned_losses.py
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PINNED = Path(__file__).with_name("data") / "pinned_losses.json"
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}

RUNS = {
    "smoke": ["--set", "loss.scale_band=0.1"],
    "smoke_with_cpu_departures": [
        "--set",
        "loss.scale_band=0.1",
        "--set",
        "teacher.pose_source=two_view_drop",
        "--set",
        "teacher.frame_step_max=2",
        "--set",
        "data.frame_step_max=2",
        "--set",
        "loss.pose_prior=1.0",
        "--set",
        "loss.pose_prior_in_photometric=true",
        "--set",
        "loss.cross_teaching=0.5",
        "--set",
        "model.pose_init=teacher",
        "--set",
        "optim.max_steps=6",
    ],
}
IGNORED = {"lr", "epoch", "stage", "step"}


def _logged(run_dir: Path) -> dict[str, dict[str, float]]:
    rows = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    out: dict[str, dict[str, float]] = {}
    for r in rows:
        key = f"{r['stage']}@{r['step']}"
        out[key] = {k: v for k, v in r.items() if k not in IGNORED and isinstance(v, int | float)}
    return out


def _train(run_dir: Path, extra: list[str]) -> dict[str, dict[str, float]]:
    cmd = [sys.executable, "-m", "hybrid.train", "--preset", "smoke", "--data", "synthetic"]
    cmd += ["--out", str(run_dir), "--set", "log_every=1", *extra]
    res = subprocess.run(cmd, capture_output=True, text=True, env=ENV, cwd=REPO, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    return _logged(run_dir)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(RUNS))
def test_first_steps_losses_equal_the_recorded_ones(tmp_path, name):
    got = _train(tmp_path / name, RUNS[name])
    if os.environ.get("PIN_LOSSES_WRITE") == "1":
        data = json.loads(PINNED.read_text()) if PINNED.exists() else {}
        data[name] = got
        PINNED.parent.mkdir(exist_ok=True)
        PINNED.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        pytest.skip(f"recorded {name} into {PINNED}")
    want = json.loads(PINNED.read_text())[name]
    assert sorted(got) == sorted(want), "different stages or steps were logged"
    for key, terms in want.items():
        assert sorted(got[key]) == sorted(terms), (key, "different terms were logged")
        for term, value in terms.items():
            assert got[key][term] == pytest.approx(value, rel=2e-4, abs=1e-6), (key, term, got[key], terms)
