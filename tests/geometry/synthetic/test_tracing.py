"""Ray-surface intersection: closed-form depths, agreement with brute-force marching, texture at the hits."""

import math

import numpy as np
import pytest

from geometry.synthetic import (
    camera_rays,
    circular_fov_mask,
    make_cylinder_scene,
    make_lumen_scene,
    make_plane_scene,
    make_surface_scene,
    pinhole_intrinsics,
    trace,
)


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
    rays = camera_rays(K, w, h)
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
    return make_lumen_scene(np.random.default_rng(3), z_range=(-60.0, 400.0))


@pytest.fixture(scope="module")
def surface():
    return make_surface_scene(np.random.default_rng(4))


def test_camera_rays_reproject_to_their_pixels():
    K = pinhole_intrinsics(40, 30, 70.0)
    rays = camera_rays(K, 40, 30)
    assert np.allclose(rays[:, 2], 1.0)
    pix = (K @ rays.T).T
    v, u = np.divmod(np.arange(40 * 30), 40)
    assert np.allclose(pix[:, 0], u, atol=1e-4) and np.allclose(pix[:, 1], v, atol=1e-4)


def test_cylinder_depth_matches_closed_form():
    # Camera on the axis of a tube of radius 15: a ray at angle a to the axis meets the wall at depth
    # 15 / tan(a) = 15 / |(x, y)| in normalised image coordinates.
    scene = make_cylinder_scene(15.0)
    K = pinhole_intrinsics(64, 48, 80.0)
    hits = trace(scene, K, np.eye(4), 64, 48)
    rays = camera_rays(K, 64, 48)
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
    scene = make_plane_scene(60.0)
    K = pinhole_intrinsics(48, 40, 70.0)
    hits = trace(scene, K, np.eye(4), 48, 40)
    assert hits.hit.all() and np.allclose(hits.depth, 60.0, atol=1e-3)
    assert np.allclose(hits.normals, [0.0, 0.0, -1.0], atol=1e-5)
    # Tilt the camera by 20 degrees: a camera ray r (z = 1) points along R r in the world and meets the
    # plane Z = 60 at t = 60 / (R r)_z, which is also its camera depth.
    T = _look([0.0, 0.0, 0.0], [0.0, math.sin(math.radians(20)), math.cos(math.radians(20))])
    hits = trace(scene, K, T, 48, 40)
    rays = camera_rays(K, 48, 40)
    world = rays @ T[:3, :3].T
    ref = 60.0 / world[:, 2]
    assert hits.hit.all() and np.allclose(hits.depth, ref, rtol=1e-4)


@pytest.mark.parametrize("scene_name", ["lumen", "surface"])
def test_marching_agrees_with_brute_force(scene_name, lumen, surface, request):
    # The accelerated march (cone pre-pass, sphere tracing with secant steps, Illinois refinement) against
    # fixed 0.05 mm steps: the same first crossing on all but a few silhouette pixels.
    w, h = 48, 40
    K = pinhole_intrinsics(w, h)
    if scene_name == "lumen":
        scene = lumen
        z = 40.0
        centre = scene.centreline([z])[0].astype(float)
        ahead = scene.centreline([z + 40.0])[0].astype(float)
        T = _look(centre + [1.0, -0.5, 0.0], ahead - centre + [4.0, 2.0, 0.0])
    else:
        scene = surface
        T = _look([30.0, -20.0, scene.s_min - 45.0], [0.2, 0.3, 1.0])
    hits = trace(scene, K, T, w, h)
    ref = _brute_force(scene, T, _world_rays(K, T, w, h), t_max=scene.max_range_mm)
    assert np.array_equal(np.isfinite(ref), hits.hit)
    err = np.abs(hits.distance - ref[hits.index])
    # (cv2.remap interpolates at 1/32 texel, so the height field itself is exact to ~0.01 mm)
    assert np.median(err) < 5e-3
    assert (err > 0.05).mean() < 0.01, (err > 0.05).sum()


def test_every_lumen_ray_hits_the_wall_within_range(lumen):
    K = pinhole_intrinsics(64, 52)
    for z in (0.0, 75.0, 150.0):
        centre = lumen.centreline([z])[0].astype(float)
        hits = trace(lumen, K, _look(centre, lumen.tangent([z])[0]), 64, 52)
        assert hits.hit.all()
        assert 5.0 < hits.depth.min() and hits.depth.max() < 200.0


def test_pixel_mask_limits_tracing():
    scene = make_plane_scene(50.0)
    K = pinhole_intrinsics(32, 24)
    mask = circular_fov_mask(32, 24)
    hits = trace(scene, K, np.eye(4), 32, 24, pixel_mask=mask)
    assert np.array_equal(hits.hit.reshape(24, 32), mask)


def test_texture_is_attached_to_the_surface(surface):
    # The same surface point seen from two cameras gets the same albedo (surface coordinates, not screen).
    # A narrow field of view keeps both views on the finest mip level, so filtering cannot differ.
    K = pinhole_intrinsics(40, 32, hfov_deg=10.0)
    T1 = _look([0.0, 0.0, surface.s_min - 50.0], [0.0, 0.0, 1.0])
    h1 = trace(surface, K, T1, 40, 32)
    k = len(h1.index) // 3
    point = T1[:3, 3] + h1.distance[k] * h1.dirs[k]
    T2 = _look(point + [8.0, -5.0, -45.0], [-8.0, 5.0, 45.0])
    # Every pixel of the second view gets the ray through that point (custom camera rays, z = 1).
    d = T2[:3, :3].T @ (point - T2[:3, 3])
    rays = np.tile((d / d[2]).astype(np.float32), (40 * 32, 1))
    h2 = trace(surface, K, T2, 40, 32, rays_cam=rays)
    assert np.allclose(h2.dirs[0] * h2.distance[0] + T2[:3, 3], point, atol=1e-3)
    assert np.allclose(h2.albedo[0], h1.albedo[k], atol=2e-3)


def test_shadowing_scales_the_light_access_of_crevices(surface):
    # Shadowing is an exponent on the scene's light access: 1 is the scene as modelled, 0 lights crevices
    # fully (albedo = texture), 0.5 takes the square root of the darkening; geometry is untouched.
    K = pinhole_intrinsics(40, 32, hfov_deg=60.0)
    T = _look([0.0, 0.0, surface.s_min - 60.0], [0.0, 0.0, 1.0])
    full, none, half = (trace(surface, K, T, 40, 32, shadowing=s) for s in (1.0, 0.0, 0.5))
    assert np.array_equal(full.depth, none.depth)
    access = full.albedo[:, 0] / none.albedo[:, 0]
    assert access.min() < 0.9 and access.max() <= 1.0 + 1e-5  # some crevice in view, nothing brightened
    assert np.allclose(half.albedo[:, 0] / none.albedo[:, 0], np.sqrt(access), rtol=1e-4)
