"""Shading laws: inverse-square falloff from the light at the camera, Lambert cosine, white glints."""

import numpy as np

from geometry.synthetic import camera_rays, make_plane_scene, pinhole_intrinsics, shade, trace


def _camera_at(position) -> np.ndarray:
    """world_from_camera of a camera at ``position`` looking along +Z (no rotation)."""
    T = np.eye(4)
    T[:3, 3] = position
    return T


def test_inverse_square_falloff():
    # A plane facing the camera, seen from 40 and 80 mm: the centre pixel's radiance per unit albedo drops
    # 4x (the camera moves along the normal, so the point and the angles stay the same).
    scene = make_plane_scene(0.0)
    K = pinhole_intrinsics(33, 33)
    ratios = []
    for dist in (40.0, 80.0):
        hits = trace(scene, K, _camera_at([5.0, 7.0, -dist]), 33, 33)
        rad = shade(hits, wrap=0.0, specular=0.0, sheen=0.0)
        ratios.append(rad[16, 16] / hits.albedo_map()[16, 16])
    assert np.allclose(ratios[0] / ratios[1], 4.0, rtol=1e-4)


def test_lambert_and_specular_terms():
    scene = make_plane_scene(0.0)
    K = pinhole_intrinsics(33, 33)
    hits = trace(scene, K, _camera_at([0.0, 0.0, -20.0]), 33, 33)
    # Without glint, sheen and wrap the centre pixel is albedo * cos * light / r^2 = albedo at 20 mm.
    rad = shade(hits, wrap=0.0, specular=0.0, sheen=0.0, light_rgb=(1, 1, 1))
    assert np.allclose(rad[16, 16], hits.albedo_map()[16, 16], rtol=1e-4)
    # Off-centre the cosine and the longer path both dim it.
    c = camera_rays(K, 33, 33).reshape(33, 33, 3)[16, 0]
    cos = 1.0 / np.linalg.norm(c)
    expected = hits.albedo_map()[16, 0] * cos * cos**2
    assert np.allclose(rad[16, 0], expected, rtol=1e-3)
    # The glint adds the same amount to all channels (white light) where the surface faces the camera.
    flat = shade(hits, wrap=0.0, specular=0.0, sheen=0.0, bump=0.0, light_rgb=(1, 1, 1))
    glint = shade(hits, wrap=0.0, specular=2.0, sheen=0.0, bump=0.0, light_rgb=(1, 1, 1)) - flat
    wet = hits.detail[:, 2].reshape(33, 33)[16, 16]
    assert np.allclose(glint[16, 16], 2.0 * wet, rtol=1e-3)
