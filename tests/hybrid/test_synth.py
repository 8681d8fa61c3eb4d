"""The synthetic sequence command and folder writer (``python -m hybrid.synth``, ``generate_sequence``).

The generator itself (ground truth, appearance, trajectories) is tested in tests/geometry/synthetic/.
"""

import numpy as np
import pytest

from geometry.synthetic import render_sequence
from hybrid import synth
from hybrid.data.readers import read_sequence


def test_cli_writes_a_readable_sequence(tmp_path, capsys):
    out = tmp_path / "seq"
    rc = synth.main(
        [str(out), "--scene", "lumen", "--frames", "3", "--size", "48x40", "--seed", "4", "--quiet"]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert str(out) in text and "3 frames 48x40" in text
    seq = read_sequence(out)
    ref = render_sequence("lumen", frames=3, size=(48, 40), seed=4)
    assert len(seq) == 3 and seq.size == (40, 48)
    assert np.allclose(seq.K, ref.K)
    assert np.allclose(seq.world_from_camera, ref.world_from_camera, atol=1e-6)
    for i in range(3):
        assert np.array_equal(seq.image(i), ref.images[i])
        assert np.allclose(seq.depth(i), ref.depths[i])


def test_cli_fov_mask_is_written(tmp_path):
    out = tmp_path / "masked"
    assert (
        synth.main(
            [str(out), "--scene", "surface", "--frames", "1", "--size", "40x32", "--fov-mask", "--quiet"]
        )
        == 0
    )
    assert (out / "mask.png").exists()
    assert read_sequence(out).mask is not None


@pytest.mark.parametrize(
    "args, message",
    [
        (["--size", "64"], "WIDTHxHEIGHT"),
        (["--size", "4x4"], "[8, 4096]"),
        (["--frames", "0"], "--frames"),
        (["--scene", "kidney"], "invalid choice"),
    ],
)
def test_cli_rejects_bad_arguments(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as e:
        synth.main([str(tmp_path / "x"), *args])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert synth.main([str(out), "--frames", "1", "--size", "32x24", "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert synth.main([str(out), "--frames", "1", "--size", "32x24", "--quiet", "--overwrite"]) == 2
    assert "not written by this tool" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
