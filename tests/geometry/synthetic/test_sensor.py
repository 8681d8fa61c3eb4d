"""The camera model: pinhole intrinsics, vignetting and light cone, field-of-view mask, sensor response."""

import math

import numpy as np
import pytest

from geometry.synthetic import camera_rays, circular_fov_mask, develop, pinhole_intrinsics, vignetting_map


def test_pinhole_intrinsics_field_of_view_and_centre():
    K = pinhole_intrinsics(320, 256, hfov_deg=90.0)
    assert K[0, 0] == pytest.approx(160.0) and K[1, 1] == pytest.approx(160.0)  # tan(45) = 1
    assert (K[0, 2], K[1, 2]) == (159.5, 127.5)  # pixel centres at integers
    with pytest.raises(ValueError, match="hfov"):
        pinhole_intrinsics(32, 32, hfov_deg=200)


def test_develop_gain_gamma_black_level_and_mask():
    rad = np.full((4, 6, 3), 0.25, np.float32)
    img = develop(rad, gain=2.0, gamma=2.0)
    assert np.all(img == round(255 * math.sqrt(0.5)))
    img = develop(rad, gain=1.0, gamma=1.0, black_level=0.05)
    assert np.all(img == round(255 * (0.25 - 0.05) / 0.95))
    mask = np.zeros((4, 6), bool)
    mask[1:3, 2:4] = True
    img = develop(rad, gain=1.0, gamma=1.0, mask=mask)
    assert np.all(img[~mask] == 0) and np.all(img[mask] == 64)
    assert np.all(develop(rad * 10, gain=1.0) == 255)  # saturates, no wrap-around
    with pytest.raises(ValueError, match="rng"):
        develop(rad, 1.0, noise_std=0.01)


def test_vignetting_and_light_cone():
    K = pinhole_intrinsics(41, 31)
    v = vignetting_map(41, 31, 0.4)
    assert (
        v[15, 20] == pytest.approx(1.0) and v[0, 0] == pytest.approx(0.6) and v[30, 40] == pytest.approx(0.6)
    )
    cone = vignetting_map(41, 31, 0.0, K, light_cone=4.0)
    corner = camera_rays(K, 41, 31)[0]
    assert cone[0, 0] == pytest.approx((1.0 / np.linalg.norm(corner)) ** 4, rel=1e-5)


def test_circular_fov_mask():
    m = circular_fov_mask(320, 256)
    assert m[128, 160] and not m[0, 0] and not m[255, 319]
    assert 0.55 < m.mean() < 0.7
