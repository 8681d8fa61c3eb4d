"""Ray-surface intersection of one view: camera rays, a cone pre-pass over pixel blocks, per-pixel marching,
and geometry and texture at the hits.

Intersection (:func:`trace`): a cone pre-pass over 4x4 pixel blocks finds how far each block's rays are
free of surface; then every ray is sphere-traced on f or g (:mod:`geometry.synthetic.marching`).

Depth is the camera-frame z of the hit point (not the ray length); rays that hit nothing within
``max_range_mm`` get depth 0 (invalid, as ``gt > 1e-3`` masks it in evaluation) and black colour. Lumen
walls close every view (the centreline bends), so in practice every lumen ray hits; the surface scene is an
infinite periodic field, so every ray pointing into it hits.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from .arrays import normalized_rows, rotate_rows, row_dot
from .lumen import LumenScene
from .marching import cone_march
from .surface import SurfaceScene

__all__ = ["SurfaceHits", "camera_rays", "trace"]

_CONE_BLOCK = 4  # pixels per side of the blocks whose rays share a cone pre-pass


def camera_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame rays ``H*W,3`` (float32) ``K^-1 [u, v, 1]`` with z = 1, pixels in row-major order."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3,3, got {K.shape}")
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 0)
    return np.linalg.solve(K, pix).T.astype(np.float32)


@dataclass
class SurfaceHits:
    """Results of :func:`trace` for one view. Per pixel (``N = H*W``, row-major): ``hit`` and ``depth``; per
    hit pixel (``M``, the pixels ``index``): everything else."""

    width: int
    height: int
    hit: np.ndarray  # N bool
    depth: np.ndarray  # N float32 mm (camera z), 0 where no hit
    index: np.ndarray  # M pixel indices of the hits
    distance: np.ndarray  # M float32 mm (ray length = distance to the co-located light)
    dirs: np.ndarray  # M,3 world ray directions (unit)
    normals: np.ndarray  # M,3 unit world normals facing the camera
    tangent_u: np.ndarray  # M,3 unit tangents along the texture's u axis
    tangent_v: np.ndarray  # M,3 unit tangents along the texture's v axis
    albedo: np.ndarray  # M,3 linear reflectance
    detail: np.ndarray  # M,3 bump slopes u, v and wetness

    def depth_map(self) -> np.ndarray:
        """``H,W`` float32 depth in mm (0 = no hit)."""
        return self.depth.reshape(self.height, self.width)

    def albedo_map(self) -> np.ndarray:
        """``H,W,3`` float32 linear albedo (0 = no hit)."""
        out = np.zeros((self.width * self.height, 3), np.float32)
        out[self.index] = self.albedo
        return out.reshape(self.height, self.width, 3)


_BLOCK_CACHE: dict = {}


def _cone_blocks(rays_cam: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block index per pixel (``N``), unit block-centre rays ``M,3`` (camera frame) and the half-angle of the
    cone around each that contains all its pixels' rays (``M``, with a 2% margin). Cached per ray set."""
    # Fingerprint: a strided sample of the rays is enough to tell ray sets of one size apart.
    key = (width, height, hashlib.sha1(np.ascontiguousarray(rays_cam[::61])).hexdigest())
    if key not in _BLOCK_CACHE:
        if len(_BLOCK_CACHE) > 8:
            _BLOCK_CACHE.clear()
        _BLOCK_CACHE[key] = _cone_blocks_uncached(rays_cam, width, height)
    return _BLOCK_CACHE[key]


def _cone_blocks_uncached(rays_cam: np.ndarray, width: int, height: int):
    b = _CONE_BLOCK
    nbx, nby = -(-width // b), -(-height // b)
    ys, xs = np.divmod(np.arange(width * height), width)
    block = (ys // b) * nbx + xs // b
    unit = rays_cam / np.linalg.norm(rays_cam, axis=1, keepdims=True)
    centres = np.zeros((nbx * nby, 3))
    np.add.at(centres, block, unit)
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    cos = np.full(nbx * nby, 1.0)
    np.minimum.at(cos, block, np.clip((unit * centres[block]).sum(1), -1.0, 1.0))
    return block, centres.astype(np.float32), (np.arccos(cos) * 1.02 + 1e-6).astype(np.float32)


def trace(
    scene: LumenScene | SurfaceScene,
    K: np.ndarray,
    world_from_camera: np.ndarray,
    width: int,
    height: int,
    rays_cam: np.ndarray | None = None,
    pixel_mask: np.ndarray | None = None,
    shadowing: float = 1.0,
) -> SurfaceHits:
    """Intersect every pixel's ray with the scene and look up geometry and texture at the hits.

    A cone pre-pass over 4x4 pixel blocks finds, per block, how far all its rays are free of surface, and
    the per-pixel march starts there.

    Args: K ``3,3``; world_from_camera ``4,4``; rays_cam optional ``H*W,3`` from :func:`camera_rays` (reuse it
    across frames); pixel_mask optional ``H,W`` bool: only these pixels are traced (the rest miss); shadowing:
    exponent on the scene's light access, which darkens the albedo in crevices (0: none).
    Returns :class:`SurfaceHits`.
    """
    T = np.asarray(world_from_camera, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"world_from_camera must be 4,4, got {T.shape}")
    if rays_cam is None:
        rays_cam = camera_rays(K, width, height)
    if rays_cam.shape != (width * height, 3):
        raise ValueError(f"rays_cam must be {width * height},3, got {rays_cam.shape}")
    n = width * height
    ray_len = np.sqrt(row_dot(rays_cam, rays_cam))
    dirs = rotate_rows((rays_cam / ray_len[:, None]).astype(np.float32), T[:3, :3])
    origin = T[:3, 3].astype(np.float32)
    block, centres, alpha = _cone_blocks(rays_cam, width, height)
    centre_dirs = rotate_rows(centres, T[:3, :3])
    t_block = cone_march(
        scene.ball,
        origin,
        centre_dirs,
        alpha,
        scene.start_plane(origin, centre_dirs, alpha),
        scene.max_range_mm,
    )
    t_start = np.where(np.isfinite(t_block), t_block, 0.0).astype(np.float32)[block]
    t_hit = np.full(n, np.inf, np.float32)
    todo = np.arange(n) if pixel_mask is None else np.nonzero(np.asarray(pixel_mask).ravel())[0]
    t_hit[todo] = scene.march(origin, dirs[todo], t_start[todo])
    hit = np.isfinite(t_hit)
    idx = np.nonzero(hit)[0]
    th = t_hit[idx]
    p = origin[None, :] + th[:, None] * dirs[idx]
    depth = np.zeros(n, np.float32)
    depth[idx] = th / ray_len[idx]  # camera z = range * cos(angle to the optical axis)

    if isinstance(scene, LumenScene):
        nrm, c, s = scene.normals(p)
        u, v = scene.texture_coords(p[:, 2], c, s)
        tv = np.stack([-s, c, np.zeros_like(c)], -1)
        tu = np.zeros_like(nrm)
        tu[:, 2] = 1.0
    else:
        sd = scene.surface(p[:, 0], p[:, 1])
        nrm = np.stack([sd[:, 1], sd[:, 2], -np.ones_like(th)], -1)  # grad of S - Z, toward the camera
        nrm = normalized_rows(nrm)
        u, v = p[:, 0], p[:, 1]
        tu = np.stack([np.ones_like(th), np.zeros_like(th), sd[:, 1]], -1)
        tv = np.stack([np.zeros_like(th), np.ones_like(th), sd[:, 2]], -1)
    # Make the tangents orthogonal to the normal (Gram-Schmidt) so bump mapping stays in the tangent plane.
    tu = normalized_rows(tu - row_dot(tu, nrm)[:, None] * nrm, 1e-12)
    tv = normalized_rows(tv - row_dot(tv, nrm)[:, None] * nrm - row_dot(tv, tu)[:, None] * tu, 1e-12)

    # Pixel footprint on the surface for texture filtering: range / f, stretched by obliquity.
    f = float(K[0, 0])
    cos_view = np.clip(-row_dot(nrm, dirs[idx]), 0.15, 1.0)
    footprint = th / f / np.sqrt(cos_view)
    alb, det = scene.texture.sample(u.astype(np.float32), v.astype(np.float32), footprint.astype(np.float32))
    if isinstance(scene, LumenScene):
        access = scene.light_access(p[:, 2], c, s)
    else:
        access = scene.light_access(p[:, 0], p[:, 1])
    if shadowing != 1.0:
        access = access ** np.float32(shadowing)
    alb = alb * access[:, None]

    return SurfaceHits(width, height, hit, depth, idx, th, dirs[idx], nrm, tu, tv, alb, det)
