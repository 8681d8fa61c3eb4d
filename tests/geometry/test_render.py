"""The renderer: closed-form depths, agreement with brute-force marching, shading laws, camera response."""

import math

import numpy as np
import pytest

from geometry import render as R


def _look(position, forward, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """world_from_camera with the camera z axis along ``forward``."""
    z = np.asarray(forward, float) / np.linalg.norm(forward)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = position
    return T


def _world_rays(K, T, w, h) -> np.ndarray:
    rays = R.camera_rays(K, w, h)
    return ((rays / np.linalg.norm(rays, axis=1, keepdims=True)) @ T[:3, :3].T).astype(np.float32)


def _brute_force(scene, T, dirs, t_max, dt=0.05) -> np.ndarray:
    """First crossing by fixed 0.05 mm steps and linear interpolation: a slow, simple reference."""
    o = T[:3, 3].astype(np.float32)

    def g(t, d):
        p = o + t[:, None] * d
        return scene.field(p[:, 0], p[:, 1], p[:, 2], d[:, 2], False)[0]

    n = len(dirs)
    t0 = scene.start_plane(o, dirs)
    hit = np.full(n, np.inf, np.float32)
    act = np.nonzero(np.isfinite(t0))[0]
    t = t0[act]
    prev = g(t, dirs[act])
    while act.size and t.min() < t_max:
        tn = t + dt
        val = g(tn, dirs[act])
        cross = val <= 0
        hit[act[cross]] = t[cross] + dt * prev[cross] / (prev[cross] - val[cross])
        act, t, prev = act[~cross], tn[~cross], val[~cross]
    return hit


@pytest.fixture(scope="module")
def lumen():
    return R.make_lumen_scene(np.random.default_rng(3), z_range=(-60.0, 400.0))


@pytest.fixture(scope="module")
def surface():
    return R.make_surface_scene(np.random.default_rng(4))


# ----------------------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------------------
def test_pinhole_intrinsics_field_of_view_and_centre():
    K = R.pinhole_intrinsics(320, 256, hfov_deg=90.0)
    assert K[0, 0] == pytest.approx(160.0) and K[1, 1] == pytest.approx(160.0)  # tan(45) = 1
    assert (K[0, 2], K[1, 2]) == (159.5, 127.5)  # pixel centres at integers
    with pytest.raises(ValueError, match="hfov"):
        R.pinhole_intrinsics(32, 32, hfov_deg=200)


def test_camera_rays_reproject_to_their_pixels():
    K = R.pinhole_intrinsics(40, 30, 70.0)
    rays = R.camera_rays(K, 40, 30)
    assert np.allclose(rays[:, 2], 1.0)
    pix = (K @ rays.T).T
    v, u = np.divmod(np.arange(40 * 30), 40)
    assert np.allclose(pix[:, 0], u, atol=1e-4) and np.allclose(pix[:, 1], v, atol=1e-4)


# ----------------------------------------------------------------------------------------------------------
# Intersection
# ----------------------------------------------------------------------------------------------------------
def test_cylinder_depth_matches_closed_form():
    # Camera on the axis of a tube of radius 15: a ray at angle a to the axis meets the wall at depth
    # 15 / tan(a) = 15 / |(x, y)| in normalised image coordinates.
    scene = R.make_cylinder_scene(15.0)
    K = R.pinhole_intrinsics(64, 48, 80.0)
    hits = R.trace(scene, K, np.eye(4), 64, 48)
    rays = R.camera_rays(K, 64, 48)
    ref = 15.0 / np.hypot(rays[:, 0], rays[:, 1])
    reachable = ref * np.linalg.norm(rays, axis=1) < scene.max_range_mm
    assert hits.hit[reachable].all() and not hits.hit[~reachable].any()
    assert np.allclose(hits.depth[reachable], ref[reachable], rtol=1e-4)
    # Normals point from the wall to the axis; the wall point's tangent along u is the axis.
    p = hits.dirs * hits.distance[:, None]
    radial = p[:, :2] / np.linalg.norm(p[:, :2], axis=1, keepdims=True)
    assert np.allclose(hits.normals[:, :2], -radial, atol=1e-4) and np.allclose(
        hits.normals[:, 2], 0, atol=1e-4
    )
    assert np.allclose(np.abs(hits.tangent_u[:, 2]), 1.0, atol=1e-4)


def test_plane_depth_is_constant_and_tilted_plane_matches_closed_form():
    scene = R.make_plane_scene(60.0)
    K = R.pinhole_intrinsics(48, 40, 70.0)
    hits = R.trace(scene, K, np.eye(4), 48, 40)
    assert hits.hit.all() and np.allclose(hits.depth, 60.0, atol=1e-3)
    assert np.allclose(hits.normals, [0.0, 0.0, -1.0], atol=1e-5)
    # Tilt the camera by 20 degrees: a camera ray r (z = 1) points along R r in the world and meets the
    # plane Z = 60 at t = 60 / (R r)_z, which is also its camera depth.
    T = _look([0.0, 0.0, 0.0], [0.0, math.sin(math.radians(20)), math.cos(math.radians(20))])
    hits = R.trace(scene, K, T, 48, 40)
    rays = R.camera_rays(K, 48, 40)
    world = rays @ T[:3, :3].T
    ref = 60.0 / world[:, 2]
    assert hits.hit.all() and np.allclose(hits.depth, ref, rtol=1e-4)


@pytest.mark.parametrize("scene_name", ["lumen", "surface"])
def test_marching_agrees_with_brute_force(scene_name, lumen, surface, request):
    # The accelerated march (cone pre-pass, sphere tracing with secant steps, Illinois refinement) against
    # fixed 0.05 mm steps: the same first crossing on all but a few silhouette pixels.
    w, h = 48, 40
    K = R.pinhole_intrinsics(w, h)
    if scene_name == "lumen":
        scene = lumen
        z = 40.0
        centre = scene.centreline([z])[0].astype(float)
        ahead = scene.centreline([z + 40.0])[0].astype(float)
        T = _look(centre + [1.0, -0.5, 0.0], ahead - centre + [4.0, 2.0, 0.0])
    else:
        scene = surface
        T = _look([30.0, -20.0, scene.s_min - 45.0], [0.2, 0.3, 1.0])
    hits = R.trace(scene, K, T, w, h)
    ref = _brute_force(scene, T, _world_rays(K, T, w, h), t_max=scene.max_range_mm)
    assert np.array_equal(np.isfinite(ref), hits.hit)
    err = np.abs(hits.distance - ref[hits.index])
    # (cv2.remap interpolates at 1/32 texel, so the height field itself is exact to ~0.01 mm)
    assert np.median(err) < 5e-3
    assert (err > 0.05).mean() < 0.01, (err > 0.05).sum()


def test_every_lumen_ray_hits_the_wall_within_range(lumen):
    K = R.pinhole_intrinsics(64, 52)
    for z in (0.0, 75.0, 150.0):
        centre = lumen.centreline([z])[0].astype(float)
        hits = R.trace(lumen, K, _look(centre, lumen.tangent([z])[0]), 64, 52)
        assert hits.hit.all()
        assert 5.0 < hits.depth.min() and hits.depth.max() < 200.0


def test_pixel_mask_limits_tracing():
    scene = R.make_plane_scene(50.0)
    K = R.pinhole_intrinsics(32, 24)
    mask = R.circular_fov_mask(32, 24)
    hits = R.trace(scene, K, np.eye(4), 32, 24, pixel_mask=mask)
    assert np.array_equal(hits.hit.reshape(24, 32), mask)


# ----------------------------------------------------------------------------------------------------------
# Texture and shading
# ----------------------------------------------------------------------------------------------------------
def test_texture_is_attached_to_the_surface(surface):
    # The same surface point seen from two cameras gets the same albedo (surface coordinates, not screen).
    # A narrow field of view keeps both views on the finest mip level, so filtering cannot differ.
    K = R.pinhole_intrinsics(40, 32, hfov_deg=10.0)
    T1 = _look([0.0, 0.0, surface.s_min - 50.0], [0.0, 0.0, 1.0])
    h1 = R.trace(surface, K, T1, 40, 32)
    k = len(h1.index) // 3
    point = T1[:3, 3] + h1.distance[k] * h1.dirs[k]
    T2 = _look(point + [8.0, -5.0, -45.0], [-8.0, 5.0, 45.0])
    # Every pixel of the second view gets the ray through that point (custom camera rays, z = 1).
    d = T2[:3, :3].T @ (point - T2[:3, 3])
    rays = np.tile((d / d[2]).astype(np.float32), (40 * 32, 1))
    h2 = R.trace(surface, K, T2, 40, 32, rays_cam=rays)
    assert np.allclose(h2.dirs[0] * h2.distance[0] + T2[:3, 3], point, atol=1e-3)
    assert np.allclose(h2.albedo[0], h1.albedo[k], atol=2e-3)


def test_inverse_square_falloff():
    # A plane facing the camera, seen from 40 and 80 mm: the centre pixel's radiance per unit albedo drops
    # 4x (the camera moves along the normal, so the point and the angles stay the same).
    scene = R.make_plane_scene(0.0)
    K = R.pinhole_intrinsics(33, 33)
    ratios = []
    for dist in (40.0, 80.0):
        hits = R.trace(scene, K, _look([5.0, 7.0, -dist], [0, 0, 1]), 33, 33)
        rad = R.shade(hits, wrap=0.0, specular=0.0, sheen=0.0)
        ratios.append(rad[16, 16] / hits.albedo_map()[16, 16])
    assert np.allclose(ratios[0] / ratios[1], 4.0, rtol=1e-4)


def test_lambert_and_specular_terms():
    scene = R.make_plane_scene(0.0)
    K = R.pinhole_intrinsics(33, 33)
    hits = R.trace(scene, K, _look([0.0, 0.0, -20.0], [0, 0, 1]), 33, 33)
    # Without glint, sheen and wrap the centre pixel is albedo * cos * light / r^2 = albedo at 20 mm.
    rad = R.shade(hits, wrap=0.0, specular=0.0, sheen=0.0, light_rgb=(1, 1, 1))
    assert np.allclose(rad[16, 16], hits.albedo_map()[16, 16], rtol=1e-4)
    # Off-centre the cosine and the longer path both dim it.
    c = R.camera_rays(K, 33, 33).reshape(33, 33, 3)[16, 0]
    cos = 1.0 / np.linalg.norm(c)
    expected = hits.albedo_map()[16, 0] * cos * cos**2
    assert np.allclose(rad[16, 0], expected, rtol=1e-3)
    # The glint adds the same amount to all channels (white light) where the surface faces the camera.
    flat = R.shade(hits, wrap=0.0, specular=0.0, sheen=0.0, bump=0.0, light_rgb=(1, 1, 1))
    glint = R.shade(hits, wrap=0.0, specular=2.0, sheen=0.0, bump=0.0, light_rgb=(1, 1, 1)) - flat
    wet = hits.detail[:, 2].reshape(33, 33)[16, 16]
    assert np.allclose(glint[16, 16], 2.0 * wet, rtol=1e-3)


def test_spectral_noise_is_periodic_unit_and_band_limited():
    rng = np.random.default_rng(0)
    n = R._spectral_noise(rng, (256, 256), (0.5, 0.5), (8.0, 32.0))
    assert n.std() == pytest.approx(1.0, rel=1e-3)
    # Periodic: the wrap-around step is no larger than a step inside.
    assert np.abs(n[:, 0] - n[:, -1]).mean() < 2 * np.abs(np.diff(n, axis=1)).mean()
    power = np.abs(np.fft.rfft2(n)) ** 2
    f = np.hypot(*np.meshgrid(np.fft.rfftfreq(256, 0.5), np.fft.fftfreq(256, 0.5)))
    in_band = (f > 1 / 64) & (f < 1 / 4)
    assert power[in_band].sum() > 0.95 * power.sum()


def test_texture_strength_option():
    rng = np.random.default_rng
    soft = R.make_tissue_texture(rng(0), (128, 128), (0.2, 0.2), "endoscopic", levels=2)
    strong = R.make_tissue_texture(rng(0), (128, 128), (0.2, 0.2), "strong", levels=2)
    a_soft, a_strong = soft.levels[0].padded[..., :3], strong.levels[0].padded[..., :3]

    def detail(a):  # mean brightness step between neighbouring texels: what feature detectors see
        return np.abs(np.diff(a.mean(-1), axis=1)).mean()

    assert a_strong.mean(-1).std() > 2 * a_soft.mean(-1).std()
    assert detail(a_strong) > 3 * detail(a_soft)
    # Tissue colour: red-dominant.
    assert (a_soft[..., 0] > 1.8 * a_soft[..., 1]).mean() > 0.95
    with pytest.raises(ValueError, match="strength"):
        R.make_tissue_texture(rng(0), (64, 64), (0.2, 0.2), "bold", levels=2)


def test_scenes_are_deterministic_per_seed():
    a = R.make_lumen_scene(np.random.default_rng(7), z_range=(-60.0, 200.0))
    b = R.make_lumen_scene(np.random.default_rng(7), z_range=(-60.0, 200.0))
    c = R.make_lumen_scene(np.random.default_rng(8), z_range=(-60.0, 200.0))
    assert np.array_equal(a.coeffs, b.coeffs) and np.array_equal(
        a.texture.levels[0].padded, b.texture.levels[0].padded
    )
    assert not np.allclose(a.coeffs, c.coeffs)
    # A longer tube keeps the shape, folds and texture of the common part.
    d = R.make_lumen_scene(np.random.default_rng(7), z_range=(-60.0, 400.0))
    common = a.coeffs.shape[1] - 100
    assert np.allclose(a.coeffs[:, :common], d.coeffs[:, :common])
    assert np.array_equal(a.texture.levels[0].padded, d.texture.levels[0].padded)


# ----------------------------------------------------------------------------------------------------------
# Camera response
# ----------------------------------------------------------------------------------------------------------
def test_develop_gain_gamma_black_level_and_mask():
    rad = np.full((4, 6, 3), 0.25, np.float32)
    img = R.develop(rad, gain=2.0, gamma=2.0)
    assert np.all(img == round(255 * math.sqrt(0.5)))
    img = R.develop(rad, gain=1.0, gamma=1.0, black_level=0.05)
    assert np.all(img == round(255 * (0.25 - 0.05) / 0.95))
    mask = np.zeros((4, 6), bool)
    mask[1:3, 2:4] = True
    img = R.develop(rad, gain=1.0, gamma=1.0, mask=mask)
    assert np.all(img[~mask] == 0) and np.all(img[mask] == 64)
    assert np.all(R.develop(rad * 10, gain=1.0) == 255)  # saturates, no wrap-around
    with pytest.raises(ValueError, match="rng"):
        R.develop(rad, 1.0, noise_std=0.01)


def test_vignetting_and_light_cone():
    K = R.pinhole_intrinsics(41, 31)
    v = R.vignetting_map(41, 31, 0.4)
    assert (
        v[15, 20] == pytest.approx(1.0) and v[0, 0] == pytest.approx(0.6) and v[30, 40] == pytest.approx(0.6)
    )
    cone = R.vignetting_map(41, 31, 0.0, K, light_cone=4.0)
    corner = R.camera_rays(K, 41, 31)[0]
    assert cone[0, 0] == pytest.approx((1.0 / np.linalg.norm(corner)) ** 4, rel=1e-5)


def test_circular_fov_mask():
    m = R.circular_fov_mask(320, 256)
    assert m[128, 160] and not m[0, 0] and not m[255, 319]
    assert 0.55 < m.mean() < 0.7
