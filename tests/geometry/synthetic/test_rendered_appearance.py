"""Appearance of rendered sequences: exposure flicker, specular spots, tissue colour, texture strength, mask.

(Named after what it tests rather than ``appearance.py``: pytest needs unique test file names across the
test folders, which have no ``__init__.py``, and tests/learning/test_appearance.py exists.)
"""

import cv2
import numpy as np
import pytest

from geometry.synthetic import render_sequence


def test_exposure_flicker():
    plain = render_sequence("lumen", frames=12, size=(64, 48), seed=2, flicker=0.0, noise_std=0.0)
    flick = render_sequence("lumen", frames=12, size=(64, 48), seed=2, flicker=0.1, noise_std=0.0)
    rel = lambda s: s.images.reshape(12, -1).mean(1).std() / s.images.mean()  # noqa: E731
    assert rel(flick) > 0.04 and rel(flick) > 1.5 * rel(plain)
    # Geometry is untouched by the camera response.
    assert np.array_equal(plain.depths, flick.depths)


@pytest.mark.parametrize("family", ["lumen", "surface"])
def test_specular_spots(family, request, seq_size):
    seq = request.getfixturevalue(f"{family}_seq")
    saturated = (seq.images > 0.9 * 255).all(-1)  # frame_stats' definition of a specular pixel
    assert 0.0005 < saturated.mean() < 0.05
    matte = render_sequence(family, frames=24, size=seq_size, seed=1, specular=0.0, sheen=0.0)
    assert (matte.images > 0.9 * 255).all(-1).mean() < 0.2 * saturated.mean()


def test_red_tissue_and_dark_far_field(lumen_seq):
    rgb = lumen_seq.images.reshape(-1, 3).astype(float).mean(0)
    assert 1.4 < rgb[0] / rgb[1] < 2.0
    # The far lumen is dark: brightness falls with depth.
    gray = lumen_seq.images.mean(-1)
    near, far = (
        lumen_seq.depths < np.percentile(lumen_seq.depths, 20),
        lumen_seq.depths > np.percentile(lumen_seq.depths, 95),
    )
    assert gray[far].mean() < 0.35 * gray[near].mean()


def test_strong_texture_is_matchable_by_sift():
    sift = cv2.SIFT_create()
    matcher = cv2.BFMatcher()

    def matches(seq):
        a, b = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in seq.images[:2])
        (_, da), (kb, db) = sift.detectAndCompute(a, None), sift.detectAndCompute(b, None)
        if da is None or db is None or len(kb) < 2:
            return 0
        pairs = matcher.knnMatch(da, db, k=2)
        return sum(1 for p in pairs if len(p) == 2 and p[0].distance < 0.75 * p[1].distance)

    kw = dict(frames=2, size=(320, 256), seed=3)
    soft = render_sequence("surface", texture="endoscopic", **kw)
    strong = render_sequence("surface", texture="strong", **kw)
    assert matches(strong) > 150 and matches(strong) > 2 * matches(soft)


def test_fov_mask():
    seq = render_sequence("surface", frames=2, size=(64, 48), seed=0, fov_mask=True)
    assert seq.mask is not None and seq.mask.shape == (48, 64) and 0.5 < seq.mask.mean() < 0.8
    assert (seq.images[:, ~seq.mask] == 0).all() and (seq.depths[:, ~seq.mask] == 0).all()
    assert (seq.depths[:, seq.mask] > 0).all()


def test_shadowing_override_only_brightens():
    # Rendering without the crevices' shadows (Appearance.shadowing = 0) leaves the geometry and brightens
    # the frames where light reaches less; the default (1) is the scene as modelled.
    kw = dict(frames=2, size=(64, 48), seed=3, flicker=0.0, auto_exposure=0.0)
    shadowed = render_sequence("surface", **kw)
    lit = render_sequence("surface", shadowing=0.0, **kw)
    assert np.array_equal(shadowed.depths, lit.depths)
    assert lit.images.astype(float).mean() > shadowed.images.astype(float).mean()
