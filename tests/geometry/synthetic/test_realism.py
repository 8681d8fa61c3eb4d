"""The generator's defaults pass ``tools/frame_stats.py`` (../shared) inside the envelope of real sinus
frames (DESIGN.md): two seeds of each family, at the default size. Skipped without ../shared."""

import numpy as np
import pytest

from experiments.frame_realism import ENVELOPE, TOOL, load_tool, measure, write_frames
from geometry.synthetic import render_sequence


@pytest.fixture(scope="module")
def frame_stats():
    if not TOOL.is_file():
        pytest.skip(f"{TOOL} is not here")
    return load_tool(TOOL)


def _measure(tool, images, folder):
    return measure(tool, write_frames(folder, images, None))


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
