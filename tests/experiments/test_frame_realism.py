"""Smoke test of experiments.frame_realism: the table, the JSON and the picture (skipped without ../shared)."""

import json

import pytest

from experiments import frame_realism


def test_frame_realism_smoke(tmp_path):
    if not frame_realism.TOOL.is_file() or not frame_realism.SINUS.is_dir():
        pytest.skip("needs ../shared (frame_stats.py and the sinus frames)")
    out, figure = tmp_path / "r.json", tmp_path / "fig.png"
    report = frame_realism.main(
        ["--seeds", "1", "--frames", "4", "--size", "96x80", "--fov-seeds", "1", "--out", str(out)]
        + ["--figure", str(figure)]
    )
    saved = json.loads(out.read_text())
    assert len(saved["rows"]) == 4 and saved["envelope"]["sat"] == [0.006, 0.028]
    assert {r["scene"] for r in saved["rows"]} == {"lumen", "surface"}
    for row in saved["rows"]:
        assert set(row["inside"]) == set(frame_realism.ENVELOPE) and row["stats"]["frames"] == 4
    assert saved["real_seg13"]["r/g"] == pytest.approx(1.72, abs=0.01)
    assert report["inside_count"] == sum(r["all_inside"] for r in saved["rows"])
    assert figure.is_file() and figure.stat().st_size < 1_000_000


def test_missing_tool_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="frame_stats tool not found"):
        frame_realism.main(["--tool", str(tmp_path / "nope.py"), "--out", str(tmp_path / "r.json")])
