"""Lumen and surface scenes: deterministic per seed, stable under a longer tube, occluding folds."""

import numpy as np

from geometry.synthetic import make_lumen_scene, surface_from_height
from geometry.synthetic.textures import WRAP_PAD, spectral_noise


def test_scenes_are_deterministic_per_seed():
    a = make_lumen_scene(np.random.default_rng(7), z_range=(-60.0, 200.0))
    b = make_lumen_scene(np.random.default_rng(7), z_range=(-60.0, 200.0))
    c = make_lumen_scene(np.random.default_rng(8), z_range=(-60.0, 200.0))
    assert np.array_equal(a.coeffs, b.coeffs) and np.array_equal(
        a.texture.levels[0].padded, b.texture.levels[0].padded
    )
    assert not np.allclose(a.coeffs, c.coeffs)
    # A longer tube keeps the shape, folds and texture of the common part.
    d = make_lumen_scene(np.random.default_rng(7), z_range=(-60.0, 400.0))
    common = a.coeffs.shape[1] - 100
    assert np.allclose(a.coeffs[:, :common], d.coeffs[:, :common])
    assert np.array_equal(a.texture.levels[0].padded, d.texture.levels[0].padded)


def test_lumen_folds_occlude(lumen_seq):
    # Folds hide the wall behind them: neighbouring pixels whose depths differ by more than 30%.
    d = lumen_seq.depths
    jump = np.maximum(d[:, :, 1:] / d[:, :, :-1], d[:, :, :-1] / d[:, :, 1:])
    assert (jump > 1.3).any(axis=(1, 2)).mean() > 0.5


def test_surface_step_bounds_cover_the_slopes_of_their_window():
    # March grid channel 1 bounds |grad S| over +-2 mm around each texel (sphere tracing relies on it).
    n, texel = 64, 0.5
    s = 3.0 * spectral_noise(np.random.default_rng(0), (n, n), (texel, texel), (4.0, 16.0))
    scene = surface_from_height(s, texel, np.random.default_rng(1))
    inner = (slice(WRAP_PAD, -WRAP_PAD), slice(WRAP_PAD, -WRAP_PAD))
    march, height = scene.march_grid.padded[inner], scene.height.padded[inner]
    assert np.allclose(march[..., 0], s, atol=1e-5) and np.allclose(height[..., 0], s, atol=1e-5)
    slope = np.hypot(height[..., 1], height[..., 2])
    half = int(np.ceil(2.0 / texel))
    for dy in range(-half, half + 1):
        for dx in range(-half, half + 1):
            assert (march[..., 1] >= np.roll(slope, (dy, dx), axis=(0, 1))).all()
    assert scene.max_slope >= slope.max() and scene.s_min < s.min()
