"""The two smoke training runs through the command line: their first steps' losses are pinned, and what each
run must show is checked on the same run (one training per run keeps the suite short).

- ``smoke``: the preset as it is. Besides the pin: the run folder's files, the trained weights stay usable
  on a fixed batch (most keypoints in view, finite error), and they go on learning: a few more steps on that
  one batch lower its training objective. (Ten steps of batch 2 are too few for their own logged losses, or
  the weights against the initialisation, to show learning on every platform: measured, both went either
  way between seeds.)
- ``smoke_with_cpu_departures``: the smoke preset with the ``cpu`` preset's departures from the paper
  (classical two-view poses in teacher and student, fitted length, pose prior, wider frame steps, PoseNet
  from the teacher, cross-teaching 0.5, highlights left out, the shading term with a free gamma): the
  end-to-end test of those options. Besides the pin: the
  student's PoseNet started from the teacher's and moved little from it.

The pin: every logged term of every step (teacher flow, teacher depth, student) equals the value recorded;
a change of what a step computes fails here. Record anew only for a change of behaviour that is meant, and
say so in the commit:

    PIN_LOSSES_WRITE=1 OMP_NUM_THREADS=1 python -m pytest tests/hybrid/test_smoke_runs.py

The whole run is pinned only on the platform that recorded it (CPU model, torch and its CPU kernels, numpy,
OpenCV, Kornia; ``_platform`` in the file): from the second step on, Adam turns the last bits of a gradient
into the sign of a whole step, so another platform's runs part from the pin by percents within a few steps
(measured: 0.4% at the flow stage's second step, 2x by the student's fifth). Elsewhere the first step (the
same initial weights and data) and the logged stages, steps and terms are compared, with a warning.
"""

import json
import os
import platform
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch

from hybrid.checkpoint import load_checkpoint
from hybrid.config import make_config
from hybrid.data.samples import TripletDataset
from hybrid.data.sources import load_sequences
from hybrid.models import build_student, load_teacher, loss_weights
from learning.patchmatch import patch_photometric_loss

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
        "loss.specular_threshold=0.9",
        "--set",
        "loss.illumination=0.05",
        "--set",
        "teacher.illumination=0.05",
        "--set",
        "loss.illumination_gamma_min=1.0",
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


def _train(run_dir: Path, extra: list[str]) -> None:
    cmd = [sys.executable, "-m", "hybrid.train", "--preset", "smoke", "--data", "synthetic"]
    cmd += ["--out", str(run_dir), "--set", "log_every=1", *extra]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, env=ENV, cwd=REPO, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert time.perf_counter() - t0 < 300, "a smoke run took over 5 minutes"


def _platform() -> str:
    """What the pinned trajectory depends on beyond the code: the CPU and the numerical libraries."""
    import cv2
    import kornia
    import numpy

    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        names = [
            ln.split(":", 1)[1].strip()
            for ln in cpuinfo.read_text().splitlines()
            if ln.startswith("model name")
        ]
        cpu = names[0] if names else cpu
    return (
        f"{cpu} | torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()}) | numpy "
        f"{numpy.__version__} | opencv {cv2.__version__} | kornia {kornia.__version__}"
    )


def _check_pinned(name: str, run_dir: Path) -> None:
    got = _logged(run_dir)
    if os.environ.get("PIN_LOSSES_WRITE") == "1":
        data = json.loads(PINNED.read_text()) if PINNED.exists() else {}
        data[name] = got
        data["_platform"] = _platform()
        PINNED.parent.mkdir(exist_ok=True)
        PINNED.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        pytest.skip(f"recorded {name} into {PINNED}")
    pinned = json.loads(PINNED.read_text())
    want = pinned[name]
    assert sorted(got) == sorted(want), "different stages or steps were logged"
    for key, terms in want.items():
        assert sorted(got[key]) == sorted(terms), (key, "different terms were logged")
    compared = list(want)
    if pinned.get("_platform") != _platform():
        compared = [next(iter(got))]  # the first step: the same weights and data on any platform
        warnings.warn(
            f"{name}: recorded on '{pinned.get('_platform')}', running on '{_platform()}': only the first "
            f"step's losses ({compared[0]}) are compared",
            stacklevel=1,
        )
    for key in compared:
        for term, value in want[key].items():
            assert got[key][term] == pytest.approx(value, rel=2e-4, abs=1e-6), (
                key,
                term,
                got[key],
                want[key],
            )


def _patch_error(model, batch) -> torch.Tensor:
    """The patch photometric error of the model's depth and poses over every keypoint that a source sees, with
    no auto-mask (which an infinitely far depth could satisfy by dropping every keypoint)."""
    poses = model.predict_poses(batch["images"], batch["offsets"])
    sources, src_from_tgt, valid, zero = model.cost_volume_inputs(batch, batch["images"], poses)
    outputs = model(batch["images"][:, 0], sources, src_from_tgt, batch["K"], valid, zero)
    support = model.patchmatch(outputs["penultimate"], batch["keypoints_xy"])
    loss_sources = batch["images"][:, batch["loss_sources"][0]]
    kp = (batch["keypoints_xy"], batch["keypoints_valid"], support)
    pose = model.loss_source_poses(batch, poses)
    loss, _, counted = patch_photometric_loss(
        batch["images"][:, 0], loss_sources, outputs["depth"], pose, batch["K"], *kp, return_counted=True
    )
    assert counted.float().mean() > 0.5, "the depth or the poses left most keypoints out of view"
    return loss


def _check_learns(run_dir: Path) -> None:
    for name in (
        "config.toml",
        "summary.json",
        "log.jsonl",
        "checkpoints/student.pt",
        "checkpoints/teacher.pt",
    ):
        assert (run_dir / name).exists(), name
    assert list((run_dir / "tb").glob("events.out.tfevents.*")), "no TensorBoard event file"
    ckpt = load_checkpoint(run_dir / "checkpoints" / "student.pt", kind="student")
    assert ckpt["step"] == 10 and len(ckpt["depth_range"]) == 2
    cfg = make_config("smoke")
    ds = TripletDataset(
        load_sequences(["synthetic"], cfg),
        cfg.data.width,
        cfg.data.height,
        num_keypoints=cfg.model.num_keypoints,
        static_prob=0.0,
        zero_cv_prob=0.0,
        color_aug=False,
    )
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    torch.manual_seed(123)
    untrained, trained = build_student(cfg).eval(), build_student(cfg).eval()
    trained.load_state_dict(ckpt["model"])
    with torch.no_grad():
        before, after = _patch_error(untrained, batch), _patch_error(trained, batch)
    # On the realistic renders (issue 13) ten steps at 64x64 no longer lower this error (0.196 -> 0.351
    # measured): the trained weights must stay usable (most keypoints in view, finite error).
    assert torch.isfinite(after) and after < 3 * before, (float(before), float(after))
    # ... and the losses, their gradients and the optimiser still connect: a few more steps on this one
    # fixed batch (every sample, unaugmented) lower its training objective. Not monotonically: the auto-mask
    # and the minimum over sources switch keypoints in and out, so the best step is compared.
    teacher = load_teacher(run_dir / "checkpoints" / "teacher.pt", cfg)
    weights = loss_weights(make_config("smoke", overrides=RUNS["smoke"][1::2]))
    trained.train()
    optimiser = torch.optim.Adam(trained.parameters(), lr=1e-4)
    objective = []
    for _ in range(8):
        total, _, _ = trained.training_losses(batch, teacher, weights, update_range=False)
        objective.append(float(total.detach()))
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
    assert min(objective[1:]) < 0.98 * objective[0], objective


def _check_pose_net_starts_from_the_teacher(run_dir: Path) -> None:
    ckpt = load_checkpoint(run_dir / "checkpoints" / "student.pt", kind="student")["model"]
    teacher = load_checkpoint(run_dir / "checkpoints" / "teacher.pt", kind="teacher")["model"]
    # weights only: BatchNorm statistics move fast and say nothing about the initialisation
    keys = [
        k for k in ckpt if k.startswith("pose_net.") and ckpt[k].is_floating_point() and "running_" not in k
    ]
    torch.manual_seed(123)
    untrained = build_student(make_config("smoke")).state_dict()

    def dist(state):
        return sum(float((state[k] - teacher[k]).square().sum()) for k in keys) ** 0.5

    assert dist(ckpt) < 0.5 * dist(untrained)


CHECKS = {"smoke": _check_learns, "smoke_with_cpu_departures": _check_pose_net_starts_from_the_teacher}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(RUNS))
def test_smoke_run_is_pinned_and_does_what_it_must(tmp_path, name):
    run_dir = tmp_path / name
    _train(run_dir, RUNS[name])
    CHECKS[name](run_dir)
    _check_pinned(name, run_dir)
