"""The generator's defaults pass ``tools/frame_stats.py`` (../shared) inside the envelope of real sinus
frames (DESIGN.md): two seeds of each family, at the default size. Skipped without ../shared."""

import contextlib
import importlib.util
import io
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from geometry.synthetic import render_sequence

TOOL = Path(__file__).resolve().parents[3].parent / "shared" / "tools" / "frame_stats.py"
ENVELOPE = {
    "r/g": (1.62, 1.72),
    "sat": (0.006, 0.028),
    "dark": (0.027, 0.07),
    "flat": (0.5, 0.6),
    "flicker": (0.048, 0.135),
}


@pytest.fixture(scope="module")
def frame_stats():
    if not TOOL.is_file():
        pytest.skip(f"{TOOL} is not here")
    spec = importlib.util.spec_from_file_location("frame_stats", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _measure(tool, images, folder: Path) -> dict:
    (folder / "images").mkdir(parents=True)
    for i, im in enumerate(images):
        cv2.imwrite(str(folder / "images" / f"{i:06d}.png"), im[:, :, ::-1])
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        tool.stats(str(folder))
    return {
        k: float(v) for k, v in re.findall(r"([a-z][a-z/0-9]*)=([-0-9.]+)", out.getvalue().split(": ", 1)[1])
    }


@pytest.mark.parametrize("family", ["lumen", "surface"])
@pytest.mark.parametrize("seed", [3, 11])
def test_defaults_are_inside_the_real_envelope(family, seed, frame_stats, tmp_path):
    seq = render_sequence(family, frames=24, size=(320, 256), seed=seed)
    stats = _measure(frame_stats, seq.images, tmp_path / "seq")
    outside = {k: stats[k] for k, (lo, hi) in ENVELOPE.items() if not lo <= stats[k] <= hi}
    assert not outside, (stats, outside)


def test_the_envelope_test_can_fail(frame_stats, tmp_path):
    # Without the camera's calibration and with glints off the same frames leave the envelope.
    seq = render_sequence("surface", frames=6, size=(320, 256), seed=3, specular=0.0, sheen=0.0, flicker=0.0)
    stats = _measure(frame_stats, seq.images, tmp_path / "seq")
    assert stats["sat"] < ENVELOPE["sat"][0] and stats["flicker"] < ENVELOPE["flicker"][0]
    assert np.isfinite(list(stats.values())).all()
