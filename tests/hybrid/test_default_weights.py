"""The shipped default weights: the float16 packing, the file in the package and its card, the outputs that
name them, and ``hybrid.demo`` on them."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from hybrid import demo
from hybrid.checkpoint import HALF_PRECISION, file_sha256, save_checkpoint
from hybrid.config import config_to_dict, make_config
from hybrid.data.synthetic import generate_sequence
from hybrid.evaluation.pipeline import EvaluateOptions, evaluate
from hybrid.models import (
    build_student,
    default_card_path,
    default_weights_path,
    load_model,
    pack_student_weights,
)
from hybrid.reconstruction.pipeline import ReconstructOptions, reconstruct
from hybrid.reconstruction.report import INFO_NAME
from learning.inference import StreamingDepth

FIGURES = default_weights_path().with_name("default.json")


@pytest.fixture(scope="module")
def smoke_student(tmp_path_factory) -> Path:
    """A smoke-preset student checkpoint as hybrid.train writes it, its weights moved off the init."""
    cfg = make_config("smoke")
    torch.manual_seed(0)
    model = build_student(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 1e-3)
    r = model.depth_net.cost_volume.depth_range
    path = tmp_path_factory.mktemp("smoke_student") / "student.pt"
    return save_checkpoint(
        path,
        {
            "kind": "student",
            "stage": "",
            "step": 7,
            "epoch": 0,
            "config": config_to_dict(cfg),
            "model": model.state_dict(),
            "depth_range": [float(r.d_min), float(r.d_max)],
        },
    )


def test_packing_halves_the_parameters_keeps_the_buffers_and_loads_back_to_float32(smoke_student, tmp_path):
    dest = tmp_path / "w" / "default.pt"
    info = pack_student_weights(smoke_student, dest, {"commit": "abc"})
    raw = torch.load(dest, weights_only=True)
    src = torch.load(smoke_student, weights_only=True)["model"]
    params = {n for n, _ in build_student(make_config("smoke")).named_parameters()}
    assert raw["weights_dtype"] == HALF_PRECISION and raw["provenance"] == {"commit": "abc"}
    assert raw["step"] == 7 and raw["kind"] == "student"
    for k, v in raw["model"].items():
        if k in params:
            assert v.dtype == torch.float16, k
        else:  # batch-norm statistics and the depth range keep their precision
            assert v.dtype == src[k].dtype and torch.equal(v, src[k]), k
    assert info["sha256"] == file_sha256(dest) and info["bytes"] == dest.stat().st_size
    assert info["parameters"] == sum(src[k].numel() for k in params)
    assert dest.stat().st_size < 0.6 * smoke_student.stat().st_size
    loaded = load_model(dest)
    assert loaded.weights_dtype == HALF_PRECISION
    state = loaded.model.state_dict()
    for k in params:  # float32 in memory, equal to the float16 rounding of the original
        assert state[k].dtype == torch.float32
        assert torch.equal(state[k], src[k].half().float()), k
    # the depth it predicts moves by float16 rounding only
    fp32 = load_model(smoke_student).model
    K = torch.tensor([[[50.0, 0, 32], [0, 50, 32], [0, 0, 1]]])
    frames = torch.rand(3, 1, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a = [StreamingDepth(fp32, K, num_sources=1).push(f)["depth"] for f in frames]
        b = [StreamingDepth(loaded.model, K, num_sources=1).push(f)["depth"] for f in frames]
    for da, db in zip(a, b):
        assert not torch.equal(da, db)  # the rounding is there
        assert ((db - da).abs() / da).max() < 1e-2


def test_outputs_name_the_default_weights_by_sha256_and_card(smoke_student, tmp_path):
    weights = tmp_path / "w" / "default.pt"
    pack_student_weights(smoke_student, weights)
    seq_dir = tmp_path / "seq"
    generate_sequence(seq_dir, scene="lumen", frames=4, size=(64, 64), seed=3)
    out = tmp_path / "rec"
    reconstruct(
        ReconstructOptions(
            sequence=seq_dir, out=out, default_weights=weights, views=2, refine=False, progress=False
        )
    )
    model = json.loads((out / INFO_NAME).read_text())["model"]
    assert model["source"] == "default" and model["sha256"] == file_sha256(weights)
    assert model["weights_dtype"] == HALF_PRECISION
    assert model["model_card"] == (str(default_card_path()) if default_card_path().is_file() else None)
    assert model["sha256"] in (out / "report.html").read_text()
    m = evaluate(EvaluateOptions(reconstruction=out, gt=seq_dir, sweep=(), progress=False))
    assert m["settings"]["model_sha256"] == model["sha256"]
    # constant depth, scored beside the model on the same frames, by the same protocol
    assert m["depth_constant"]["n_frames"] == m["n_frames"] == 4
    assert 0 < m["depth_constant"]["abs_rel"]["mean"] < 1


# ----------------------------------------------------------------------------------------------------------
# The file that ships
# ----------------------------------------------------------------------------------------------------------
def test_the_shipped_file_loads_safely_and_matches_its_card():
    path = default_weights_path()
    assert path.is_file(), f"{path}: the default weights do not ship"
    assert path.stat().st_size < 60e6
    figures = json.loads(FIGURES.read_text())
    sha = file_sha256(path)
    assert figures["weights"]["sha256"] == sha
    card = default_card_path().read_text()
    assert sha in card
    # the card's figures are default.json's
    test_v2 = figures["test"]["rows"]["V=2 student"]["abs_rel"]
    assert f"{test_v2:.4f}" in card
    raw = torch.load(path, weights_only=True)
    assert raw["weights_dtype"] == HALF_PRECISION and raw["kind"] == "student"
    loaded = load_model(None)
    assert loaded.source == "default" and not loaded.untrained and loaded.cfg.preset == "cpu"
    assert loaded.record()["sha256"] == sha


@pytest.mark.slow
def test_reconstruct_without_checkpoint_reproduces_the_cards_check_figure(tmp_path, caplog):
    """``hybrid.reconstruct SEQ`` on a fresh clone: the default weights, no untrained warning, and the
    card's Abs Rel on its check sequence to 1e-3 (the float16 round trip included)."""
    figures = json.loads(FIGURES.read_text())
    check = figures["check"]
    spec = check["sequence"]
    seq_dir = tmp_path / "seq"
    generate_sequence(
        seq_dir, scene=spec["scene"], frames=spec["frames"], size=tuple(spec["size"]), seed=spec["seed"]
    )
    out = tmp_path / "rec"
    info = reconstruct(ReconstructOptions(sequence=seq_dir, out=out, progress=False))
    assert "MEANINGLESS" not in caplog.text and not any("NO TRAINED" in w for w in info["warnings"])
    assert info["model"]["source"] == "default" and info["views"] == check["views"]
    m = evaluate(EvaluateOptions(reconstruction=out, gt=seq_dir, sweep=(), progress=False))
    assert m["abs_rel"]["mean"] == pytest.approx(check["abs_rel"], abs=1e-3)
    # and the weights have learned depth: far better than one depth everywhere
    assert m["abs_rel"]["mean"] < 0.8 * m["depth_constant"]["abs_rel"]["mean"]


@pytest.mark.slow
def test_demo_reconstructs_with_the_default_weights_and_prints_them_beside_constant_depth(tmp_path, capsys):
    out = tmp_path / "demo"
    assert demo.main(["--out", str(out), "--frames", "6", "--size", "160x128"]) == 0
    text = capsys.readouterr().out
    line = next(x for x in text.splitlines() if x.startswith("Abs Rel of the default model"))
    found = re.search(r": (\d+\.\d+) \[.*constant depth's (\d+\.\d+) on the same (\d+) frames", line)
    assert found, line
    ours, const = float(found.group(1)), float(found.group(2))
    assert ours < 0.8 * const  # trained weights: far better than one depth everywhere
    assert not (out / "train").exists()  # no training without --train-steps
    info = json.loads((out / "reconstruction" / INFO_NAME).read_text())
    assert info["model"]["source"] == "default" and info["model"]["sha256"][:12] in line
    m = json.loads((out / "reconstruction" / "metrics.json").read_text())
    assert float(f"{m['abs_rel']['mean']:.3f}") == ours and int(found.group(3)) == m["n_frames"] == 6


def test_demo_refuses_contradicting_options(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        demo.main(["--out", str(tmp_path / "d"), "--train-steps", "0"])
    assert e.value.code == 2 and "--train-steps must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        demo.main(["--out", str(tmp_path / "d"), "--train-steps", "3", "--checkpoint", "x.pt"])
    assert e.value.code == 2 and "use one of them" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
