"""Procedural tissue texture: band-limited periodic noise, texture strength and tissue colour."""

import numpy as np
import pytest

from geometry.synthetic import make_tissue_texture
from geometry.synthetic.textures import spectral_noise


def test_spectral_noise_is_periodic_unit_and_band_limited():
    rng = np.random.default_rng(0)
    n = spectral_noise(rng, (256, 256), (0.5, 0.5), (8.0, 32.0))
    assert n.std() == pytest.approx(1.0, rel=1e-3)
    # Periodic: the wrap-around step is no larger than a step inside.
    assert np.abs(n[:, 0] - n[:, -1]).mean() < 2 * np.abs(np.diff(n, axis=1)).mean()
    power = np.abs(np.fft.rfft2(n)) ** 2
    f = np.hypot(*np.meshgrid(np.fft.rfftfreq(256, 0.5), np.fft.fftfreq(256, 0.5)))
    in_band = (f > 1 / 64) & (f < 1 / 4)
    assert power[in_band].sum() > 0.95 * power.sum()


def test_texture_strength_option():
    rng = np.random.default_rng
    soft = make_tissue_texture(rng(0), (128, 128), (0.2, 0.2), "endoscopic", levels=2)
    strong = make_tissue_texture(rng(0), (128, 128), (0.2, 0.2), "strong", levels=2)
    a_soft, a_strong = soft.levels[0].padded[..., :3], strong.levels[0].padded[..., :3]

    def detail(a):  # mean brightness step between neighbouring texels: what feature detectors see
        return np.abs(np.diff(a.mean(-1), axis=1)).mean()

    assert a_strong.mean(-1).std() > 2 * a_soft.mean(-1).std()
    assert detail(a_strong) > 3 * detail(a_soft)
    # Tissue colour: red-dominant.
    assert (a_soft[..., 0] > 1.8 * a_soft[..., 1]).mean() > 0.95
    with pytest.raises(ValueError, match="strength"):
        make_tissue_texture(rng(0), (64, 64), (0.2, 0.2), "bold", levels=2)
