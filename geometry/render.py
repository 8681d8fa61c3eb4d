"""Procedural endoscopy renderer: ray-surface intersection and shading (numpy + OpenCV, no learning).

Two scene families, both deterministic for a ``numpy.random.Generator``:

- :class:`LumenScene` (colon-like): a tube around a smooth helical centreline ``z -> (cx(z), cy(z))`` whose
  radius is a Fourier series in the section angle, ``R(z, theta) = a0 + sum_k a_k cos k theta + b_k sin k
  theta`` (k <= 3), tabulated along z: a slowly varying base radius, a non-circular section and crescent
  haustral folds (radius dips 2.5-4.5 mm half-width) that occlude the wall behind them. ``f = R - rho``
  (rho: distance to the centreline in the z-plane) is positive inside.
- :class:`SurfaceScene` (SCARED-like tissue): a periodic height field ``Z = S(X, Y)`` (smooth bumps and
  rounded lobes with occluding edges) seen from 40-150 mm along +Z; ``g = S(X, Y) - Z``.

Intersection (:func:`trace`): a cone pre-pass over 4x4 pixel blocks finds how far each block's rays are
free of surface; then every ray is sphere-traced on f or g with rigorous step bounds (Lipschitz bounds of
the tabulated profile over +-2 mm windows; ``g / (d_z + max|grad S| |d_xy|)`` for the height field),
accelerated by capped secant steps, checked with exact signs and refined by Illinois false position.
Against fixed 0.05 mm steps the hit distances agree to ~1e-5 mm except on a few silhouette pixels (a test).

Texture (albedo, bump slopes, wetness) lives in the surface's own coordinates (lumen: arc length along the
wall profile and section angle; surface: X, Y), mip-mapped, so a surface point has the same albedo from
every viewpoint: warping one rendered frame into another with the true depth and poses is exact up to
interpolation, disocclusion and lighting.

Shading (:func:`shade`): a point light at the camera centre with inverse-square falloff, a wrapped Lambert
term and a broad wet sheen on the geometric normal, and a sharp Blinn-Phong glint on bump-mapped normals
(half vector = view vector for a co-located light) that gives small saturated spots. :func:`develop` is the
camera: exposure gain, vignetting and the light guide's angular falloff, optical blur, black level, gamma,
sensor noise.

Conventions: millimetres; camera frame x right, y down, z forward; ``world_from_camera`` ``4,4``; K in
pixels with pixel centres at integer coordinates. Depth is the camera-frame z of the hit point (not the ray
length); rays that hit nothing within ``max_range_mm`` get depth 0 (invalid, as ``gt > 1e-3`` masks it in
evaluation) and black colour. Lumen walls close every view (the centreline bends), so in practice every
lumen ray hits; the surface scene is an infinite periodic field, so every ray pointing into it hits.

Performance note: no BLAS in the per-frame path. On this 2-core machine OpenBLAS worker threads that spin
after even a tiny matrix product roughly halved the speed of the numpy code around them.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

__all__ = [
    "TissueTexture",
    "LumenScene",
    "SurfaceScene",
    "SurfaceHits",
    "pinhole_intrinsics",
    "camera_rays",
    "make_tissue_texture",
    "make_lumen_scene",
    "lumen_from_profile",
    "make_cylinder_scene",
    "make_surface_scene",
    "surface_from_height",
    "make_plane_scene",
    "trace",
    "shade",
    "develop",
    "vignetting_map",
    "circular_fov_mask",
]

log = logging.getLogger(__name__)

_REMAP_COLS = 1024  # cv2.remap needs maps narrower than SHRT_MAX, so point lists are folded into rows
_PAD = 2  # wrap padding (texels) around periodic grids so bilinear lookups never need a border rule


def _rotate_rows(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for ``N,3`` float32 rows and a ``3,3`` rotation, without BLAS (whose idle worker threads
    spin on this 2-core machine and cost more than the product)."""
    R = np.asarray(R, np.float32)
    out = np.empty(v.shape, np.float32)
    for i in range(3):
        out[:, i] = v[:, 0] * R[i, 0] + v[:, 1] * R[i, 1] + v[:, 2] * R[i, 2]
    return out


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of ``N,3`` arrays (einsum: numpy's sum over a length-3 axis is slow)."""
    return np.einsum("ij,ij->i", a, b)


def _normalized(a: np.ndarray, eps: float = 0.0) -> np.ndarray:
    return a / (np.sqrt(_dot(a, a))[:, None] + eps)


# ----------------------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------------------
def pinhole_intrinsics(width: int, height: int, hfov_deg: float = 72.0) -> np.ndarray:
    """Pinhole K ``3,3`` (float64, square pixels) with the given horizontal field of view.

    The principal point is the image centre in the integer-pixel-centre convention ((W-1)/2, (H-1)/2).
    """
    if width < 2 or height < 2:
        raise ValueError(f"image size must be at least 2x2, got {width}x{height}")
    if not 10.0 <= hfov_deg <= 170.0:
        raise ValueError(f"hfov_deg must be in [10, 170], got {hfov_deg}")
    f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def camera_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame rays ``H*W,3`` (float32) ``K^-1 [u, v, 1]`` with z = 1, pixels in row-major order."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3,3, got {K.shape}")
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 0)
    return np.linalg.solve(K, pix).T.astype(np.float32)


def vignetting_map(
    width: int, height: int, strength: float, K: np.ndarray | None = None, light_cone: float = 0.0
) -> np.ndarray:
    """Radial gain ``H,W`` (float32): lens vignetting ``1 - strength * (r / r_corner)^2`` times the light
    guide's angular falloff ``cos(angle to the optical axis)^light_cone`` (needs K). The light sits at the
    camera, so its falloff over directions is a fixed image-space gain too."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((x - (width - 1) / 2) ** 2 + (y - (height - 1) / 2) ** 2) / (
        ((width - 1) / 2) ** 2 + ((height - 1) / 2) ** 2
    )
    gain = np.clip(1.0 - strength * r2, 0.0, 1.0)
    if light_cone > 0:
        if K is None:
            raise ValueError("light_cone needs K")
        rays = camera_rays(K, width, height)
        cos_axis = 1.0 / np.linalg.norm(rays, axis=1)  # rays have z = 1
        gain = gain * cos_axis.reshape(height, width) ** light_cone
    return gain.astype(np.float32)


def circular_fov_mask(width: int, height: int, radius_frac: float = 0.62) -> np.ndarray:
    """Circular field-of-view mask ``H,W`` (bool) of radius ``radius_frac * half-diagonal``, as in real
    endoscopes; 0.62 keeps about 75% of a 5:4 frame and clips its corners."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    r = np.sqrt((x - (width - 1) / 2) ** 2 + (y - (height - 1) / 2) ** 2)
    return r <= radius_frac * np.hypot((width - 1) / 2, (height - 1) / 2)


# ----------------------------------------------------------------------------------------------------------
# Periodic grids and bilinear lookups
# ----------------------------------------------------------------------------------------------------------
def _wrap_pad(grid: np.ndarray) -> np.ndarray:
    pad = [(_PAD, _PAD), (_PAD, _PAD)] + [(0, 0)] * (grid.ndim - 2)
    return np.ascontiguousarray(np.pad(grid, pad, mode="wrap"), dtype=np.float32)


def _remap(padded: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a wrap-padded periodic grid at texel coordinates (``N``) already reduced modulo
    the period; returns ``N`` or ``N,C`` float32."""
    n = col.size
    rows = max(1, -(-n // _REMAP_COLS))
    mx = np.full(rows * _REMAP_COLS, _PAD, np.float32)
    my = np.full(rows * _REMAP_COLS, _PAD, np.float32)
    mx[:n] = col + _PAD
    my[:n] = row + _PAD
    out = cv2.remap(
        padded,
        mx.reshape(rows, _REMAP_COLS),
        my.reshape(rows, _REMAP_COLS),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(rows * _REMAP_COLS, -1)[:n] if out.ndim == 3 else out.reshape(-1)[:n]


@dataclass
class _PeriodicGrid:
    """A periodic 2-D field (``h,w`` or ``h,w,C``) with texel size ``texel_mm`` (u, v) in mm."""

    padded: np.ndarray
    texel_mm: tuple[float, float]
    shape: tuple[int, int]

    @classmethod
    def from_array(cls, grid: np.ndarray, texel_mm: tuple[float, float]) -> _PeriodicGrid:
        return cls(_wrap_pad(grid), (float(texel_mm[0]), float(texel_mm[1])), grid.shape[:2])

    def sample(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        h, w = self.shape
        col = np.mod(u / self.texel_mm[0], w).astype(np.float32)
        row = np.mod(v / self.texel_mm[1], h).astype(np.float32)
        return _remap(self.padded, col, row)


def _spectral_noise(
    rng: np.random.Generator,
    shape: tuple[int, int],
    texel_mm: tuple[float, float],
    band_mm: tuple[float, float],
) -> np.ndarray:
    """Periodic band-passed Gaussian noise ``h,w`` (float32, unit std) with wavelengths in ``band_mm``
    (shortest, longest). White noise is drawn directly in the frequency domain (one inverse FFT)."""
    h, w = shape
    fv = np.fft.fftfreq(h, d=texel_mm[1]).astype(np.float32)[:, None]
    fu = np.fft.rfftfreq(w, d=texel_mm[0]).astype(np.float32)[None, :]
    f2 = fu**2 + fv**2
    lo, hi = band_mm
    filt = np.exp(-0.5 * f2 * lo**2) - np.exp(-0.5 * f2 * hi**2)  # difference of Gaussian low-passes
    re = rng.standard_normal(f2.shape, dtype=np.float32)
    im = rng.standard_normal(f2.shape, dtype=np.float32)
    field = np.fft.irfft2((re + 1j * im) * filt, s=shape).astype(np.float32)
    return field / max(float(field.std()), 1e-12)


def _periodic_gradient(field: np.ndarray, texel_mm: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Central differences (per mm) along u (axis 1) and v (axis 0) of a periodic field."""
    du = (np.roll(field, -1, axis=1) - np.roll(field, 1, axis=1)) / np.float32(2 * texel_mm[0])
    dv = (np.roll(field, -1, axis=0) - np.roll(field, 1, axis=0)) / np.float32(2 * texel_mm[1])
    return du, dv


def _smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


# ----------------------------------------------------------------------------------------------------------
# Tissue texture
# ----------------------------------------------------------------------------------------------------------
@dataclass
class TissueTexture:
    """Mip-mapped periodic tissue texture in surface coordinates (u, v) in mm.

    Each level holds 6 channels: linear RGB albedo, then (d bump / du, d bump / dv, wetness), where the bump
    slopes perturb shading normals and wetness scales the specular lobes. Level k has texels 2^k times
    larger (box-filtered).
    """

    levels: list[_PeriodicGrid]

    @property
    def texel_mm(self) -> tuple[float, float]:
        return self.levels[0].texel_mm

    def sample(self, u: np.ndarray, v: np.ndarray, footprint_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Albedo ``N,3`` and detail ``N,3`` at surface coordinates ``u, v`` (``N``), filtered for a pixel
        footprint of ``footprint_mm`` (``N``) by blending the two nearest mip levels."""
        n_levels = len(self.levels)
        lam = np.clip(
            np.log2(np.maximum(footprint_mm, 1e-6) / min(self.texel_mm)), 0.0, n_levels - 1.0 - 1e-6
        )
        lower = lam.astype(np.intp)
        frac = (lam - lower).astype(np.float32)[:, None]
        out = np.empty((u.size, 6), np.float32)
        tu, tv = self.levels[0].texel_mm
        for k in range(n_levels - 1):
            use = np.nonzero(lower == k)[0]
            if use.size == 0:
                continue
            uk, vk, fk = u[use], v[use], frac[use]
            # Level k texel centres sit at (i + 0.5) 2^k - 0.5 level-0 texels: shift by half a level-0 texel.
            a = self.levels[k].sample(uk - 0.5 * tu * (2**k - 1), vk - 0.5 * tv * (2**k - 1))
            b = self.levels[k + 1].sample(
                uk - 0.5 * tu * (2 ** (k + 1) - 1), vk - 0.5 * tv * (2 ** (k + 1) - 1)
            )
            out[use] = a + fk * (b - a)
        return out[:, :3], out[:, 3:]


def _downsample2(grid: np.ndarray) -> np.ndarray:
    h, w = grid.shape[:2]
    return grid.reshape(h // 2, 2, w // 2, 2, *grid.shape[2:]).mean(axis=(1, 3))


def make_tissue_texture(
    rng: np.random.Generator,
    shape: tuple[int, int],
    texel_mm: tuple[float, float],
    strength: str = "endoscopic",
    levels: int = 4,
    feature_scale: float = 1.0,
    base_rgb: tuple[float, float, float] = (0.80, 0.317, 0.257),
) -> TissueTexture:
    """Procedural mucosa: warm pink-red albedo with low-contrast mottling, large homogeneous areas and thin
    dark-red vessel networks (zero-crossing ridges of band-passed noise, two scales, present only in
    patches), plus bump slopes and wetness. ``strength="strong"`` adds high-contrast multi-scale blotches so
    that SIFT finds and matches features.

    Args: shape ``(h, w)`` texels (both divisible by ``2**(levels-1)``); texel_mm (u, v) size in mm;
    feature_scale multiplies every feature size (wavelengths, vessel widths); base_rgb is the mean linear
    albedo before mottling and vessels (jittered by +-1.5% per channel).
    """
    if strength not in ("endoscopic", "strong"):
        raise ValueError(f"texture strength must be 'endoscopic' or 'strong', got {strength!r}")
    h, w = shape
    if h % 2 ** (levels - 1) or w % 2 ** (levels - 1):
        raise ValueError(f"texture shape {shape} must be divisible by {2 ** (levels - 1)}")

    def noise(band):
        return _spectral_noise(rng, shape, texel_mm, (band[0] * feature_scale, band[1] * feature_scale))

    # Base colour varies a little per scene (hue and saturation of the mucosa).
    base = np.array(base_rgb, np.float32) * rng.uniform(0.985, 1.015, 3).astype(np.float32)
    mottle = noise((4.0, 25.0))
    hue = noise((8.0, 40.0))
    albedo = base[None, None, :] * (1.0 + 0.1 * mottle)[..., None]
    albedo[..., 1] *= 1.0 + 0.06 * hue
    albedo[..., 2] *= 1.0 + 0.08 * hue

    # Vessels: distance to the zero set of band-passed noise ~ |n| / |grad n|; a Gaussian profile of that
    # distance draws curved lines of a physical width. Patches (smoothstep of coarse noise) keep large areas
    # homogeneous.
    vessels = np.zeros(shape, np.float32)
    for band, width_mm, contrast, coverage in (((10.0, 40.0), 0.2, 0.5, 0.4), ((3.0, 10.0), 0.1, 0.3, 0.25)):
        n = noise(band)
        nu, nv = _periodic_gradient(n, texel_mm)
        dist = np.abs(n) / np.sqrt(nu**2 + nv**2 + 1e-6)
        patch_noise = noise((15.0, 60.0))
        patch = _smoothstep(patch_noise, 1.0 - 2.0 * coverage, 1.4 - 2.0 * coverage)
        width = feature_scale * width_mm * (1.0 + 0.3 * np.tanh(patch_noise))
        line = np.exp(-0.5 * (dist / width) ** 2)
        vessels = np.maximum(vessels, contrast * patch * line)
    vessel_tint = np.array([0.35, 0.75, 0.65], np.float32)  # vessels darken green/blue most: dark red
    albedo *= 1.0 - vessels[..., None] * vessel_tint[None, None, :]

    if strength == "strong":
        blotch = 0.55 * noise((0.8, 3.0)) + 0.45 * noise((3.0, 10.0))
        tint = noise((2.0, 8.0))
        albedo *= (0.55 + 0.45 * np.tanh(1.6 * blotch))[..., None]
        albedo[..., 1] *= 1.0 + 0.25 * np.tanh(tint)
        albedo[..., 2] *= 1.0 - 0.2 * np.tanh(tint)

    # Fine bumps (mucosal relief) for specular glints, and wet/dry patches.
    bu, bv = _periodic_gradient(noise((3.0, 10.0)), texel_mm)
    slope_scale = 0.025 / feature_scale / max(float(np.sqrt((bu**2 + bv**2).mean())), 1e-9)
    wet = 0.15 + 0.85 * _smoothstep(noise((4.0, 16.0)), 0.3, 1.5)
    detail = np.stack([slope_scale * bu, slope_scale * bv, wet], -1).astype(np.float32)
    albedo = np.clip(albedo, 0.0, 1.0).astype(np.float32)

    pyramid = [np.concatenate([albedo, detail], -1)]
    for _ in range(levels - 1):
        pyramid.append(_downsample2(pyramid[-1]))
    return TissueTexture(
        [_PeriodicGrid.from_array(g, (texel_mm[0] * 2**k, texel_mm[1] * 2**k)) for k, g in enumerate(pyramid)]
    )


# ----------------------------------------------------------------------------------------------------------
# Ray marching
# ----------------------------------------------------------------------------------------------------------
_CHUNK = 16384  # rays per evaluation batch: keeps temporaries in cache (about 1.5x faster than whole images)


def _evaluate_chunked(evaluate, x, y, z, dz, bound: bool):
    n = x.shape[0]
    if n <= _CHUNK:
        return evaluate(x, y, z, dz, bound)
    val = np.empty(n, np.float32)
    step = np.empty(n, np.float32) if bound else None
    for s in range(0, n, _CHUNK):
        e = s + _CHUNK
        v, st = evaluate(x[s:e], y[s:e], z[s:e], dz[s:e], bound)
        val[s:e] = v
        if bound:
            step[s:e] = st
    return val, step


def _march(
    evaluate,
    origin: np.ndarray,
    dirs: np.ndarray,
    t_start: np.ndarray,
    max_range: float,
    max_steps: int = 400,
    refinements: int = 3,
    secant_gain: float = 2.0,
) -> np.ndarray:
    """First root along rays ``origin + t dirs`` of a function g, positive on the camera side.

    ``evaluate(x, y, z, d_z, bound)`` (point coordinates and the rays' z direction, each ``N``) returns,
    with ``bound``, a lower estimate of g and a step that cannot pass the surface (a sphere-tracing
    distance bound), and without it the exact g (and None). Where the last two samples predict the root
    further on (secant), steps grow to at most ``secant_gain`` times the bound (this is what makes oblique
    approaches converge); every step is at least ``max(0.05, 0.004 t)`` mm (about a pixel footprint at the
    default field of view), growing for the few rays that graze a wall for long. Both can skip only
    slivers about a pixel thin. The bracket is checked with the exact g (walking on where the estimate
    crossed early) and refined by Illinois false position. Returns t ``N`` (inf where no crossing lies
    within ``max_range``).
    """
    ox, oy, oz = (float(v) for v in origin)
    dxs, dys, dzs = (np.ascontiguousarray(c, np.float32) for c in dirs.T)

    def min_step(t, scale=1.0):
        return np.maximum(0.05, 0.004 * t) * scale

    def at(t, dx, dy, dz):
        return ox + t * dx, oy + t * dy, oz + t * dz

    def exact(idx, t):
        dx, dy, dz = dxs[idx], dys[idx], dzs[idx]
        return _evaluate_chunked(evaluate, *at(t, dx, dy, dz), dz, False)[0]

    n = dirs.shape[0]
    lo_all = np.zeros(n, np.float32)
    hi_all = np.full(n, np.inf, np.float32)
    g_lo_all = np.full(n, np.inf, np.float32)  # the lower estimate of g at lo (> 0, so exact g > 0 too)
    active = np.arange(n)
    dx, dy, dz = dxs, dys, dzs
    t = t_start.astype(np.float32)
    t_prev = t.copy()
    g_prev = np.full(n, np.inf, np.float32)
    for it in range(max_steps):
        if active.size == 0:
            break
        val, step = _evaluate_chunked(evaluate, *at(t, dx, dy, dz), dz, True)
        crossed = val <= 0
        falling = (val < g_prev) & (val > 0)
        secant = np.where(falling, val * (t - t_prev) / np.where(falling, g_prev - val, 1.0), 0.0)
        # The few rays still marching after 32 steps graze a wall: let their minimum step grow (each
        # iteration costs the same fixed overhead however few rays remain).
        tail = 2.0 ** max(0, (it - 32) // 8)
        step = np.maximum(np.maximum(step, np.minimum(secant, secant_gain * step)), min_step(t, tail))
        t_next = t + step
        done = crossed | (t_next >= max_range)
        if done.any():
            idx = np.nonzero(crossed)[0]
            lo_all[active[idx]] = t_prev[idx]
            hi_all[active[idx]] = t[idx]
            g_lo_all[active[idx]] = g_prev[idx]
            keep = np.nonzero(~done)[0]
            active, t_prev, t, g_prev = active[keep], t[keep], t_next[keep], val[keep]
            dx, dy, dz = dx[keep], dy[keep], dz[keep]
        else:
            t_prev, t, g_prev = t, t_next, val
    if active.size:  # rays still marching (long grazing paths): hand them to the exact walk below
        lo_all[active], hi_all[active], g_lo_all[active] = t_prev, t, g_prev

    idx = np.nonzero(np.isfinite(hi_all))[0]
    lo, hi, g_lo, g_hi = lo_all[idx], hi_all[idx], g_lo_all[idx], exact(idx, hi_all[idx])
    first = np.nonzero(~np.isfinite(g_lo))[0]  # crossed at the first sample: no estimate at lo yet
    if first.size:
        g_lo[first] = exact(idx[first], lo[first])
    # Where the lower estimate crossed before the surface did, walk on with exact signs.
    for walk in range(max_steps):
        ahead = np.nonzero(g_hi > 0)[0]
        if ahead.size == 0:
            break
        ta, ia = hi[ahead], idx[ahead]
        _, step = evaluate(*at(ta, dxs[ia], dys[ia], dzs[ia]), dzs[ia], True)
        t_new = ta + np.maximum(step, min_step(ta, 2.0 ** max(0, (walk - 12) // 6)))
        lo[ahead], g_lo[ahead] = ta, g_hi[ahead]
        hi[ahead] = t_new
        g_hi[ahead] = np.where(t_new < max_range, exact(ia, t_new), -1.0)
        hi[ahead[t_new >= max_range]] = np.inf
    # Illinois false position on [lo, hi] with g(lo) > 0 >= g(hi).
    ok = np.isfinite(hi) & (g_hi <= 0) & (g_lo > 0)
    if (~ok).any():
        log.debug("%d rays found no crossing", int((~ok).sum()))
    idx, lo, hi, g_lo, g_hi = idx[ok], lo[ok], hi[ok], g_lo[ok], g_hi[ok]
    side = np.zeros(idx.size, np.int8)
    for _ in range(refinements):
        tm = hi - g_hi * (hi - lo) / np.minimum(g_hi - g_lo, -1e-12)
        gm = exact(idx, tm)
        pos = gm > 0
        g_hi = np.where(pos & (side == 1), 0.5 * g_hi, g_hi)
        g_lo = np.where(~pos & (side == -1), 0.5 * g_lo, g_lo)
        lo, g_lo = np.where(pos, tm, lo), np.where(pos, gm, g_lo)
        hi, g_hi = np.where(pos, hi, tm), np.where(pos, g_hi, gm)
        side = np.where(pos, 1, -1).astype(np.int8)
    t_hit = np.full(n, np.inf, np.float32)
    t_hit[idx] = hi - g_hi * (hi - lo) / np.minimum(g_hi - g_lo, -1e-12)
    return t_hit


def _cone_march(
    ball,
    origin: np.ndarray,
    dirs: np.ndarray,
    alpha: np.ndarray,
    t_start: np.ndarray,
    max_range: float,
    max_steps: int = 96,
) -> np.ndarray:
    """Cone marching: how far a cone of half-angle ``alpha`` (``N``) around each ray stays free of surface.

    ``ball(x, y, z) -> (g, radius)`` gives balls free of surface around points. A step from t by
    ``(radius - t alpha) / (1 + alpha)`` keeps every ray inside the cone within the ball, so each ray of the
    cone is free up to the returned t (``N``), which therefore is a safe start for all of them.
    """
    t = t_start.astype(np.float32).copy()
    active = np.nonzero(np.isfinite(t))[0]
    for _ in range(max_steps):
        if active.size == 0:
            break
        ta = t[active]
        p = origin + ta[:, None] * dirs[active]
        g, radius = ball(p[:, 0], p[:, 1], p[:, 2])
        delta = (radius - ta * alpha[active]) / (1.0 + alpha[active])
        go = (g > 0) & (delta > np.maximum(0.05, 0.004 * ta)) & (ta + delta < max_range)
        t[active[go]] = ta[go] + delta[go]
        active = active[go]
    return t


_CONE_BLOCK = 4  # pixels per side of the blocks whose rays share a cone pre-pass


# ----------------------------------------------------------------------------------------------------------
# Lumen scene
# ----------------------------------------------------------------------------------------------------------
_LOCAL_WINDOW_MM = 2.0  # half-size of the windows over which local step bounds hold (steps are capped to it)


@dataclass
class LumenScene:
    """Tube around a centreline, tabulated along z (``z0 + i * dz``).

    ``coeffs`` rows: cx, cy (centreline), then the radius as a Fourier series in the cross-section angle
    ``R = a0 + sum_k a_k cos(k theta) + b_k sin(k theta)``, k = 1..3 (base radius, non-circular section and
    crescent folds all fold into these): rows a0, a1, b1, a2, b2, a3, b3. ``derivs``: their z-derivatives.
    ``bounds`` rows (max/min over a +-2 mm window): max sum k |c_k| (dR/dtheta), max |dR/dz|, max |c'|, min
    inner radius; ``global_bounds`` the same over the whole tube.
    """

    z0: float
    dz: float
    coeffs: np.ndarray  # 9,T float32
    derivs: np.ndarray  # 9,T float32
    bounds: np.ndarray  # 4,T float32
    global_bounds: tuple[float, float, float, float]
    radius_ref: float  # converts the arc angle to the texture's v coordinate (mm)
    texture: TissueTexture
    arc_length: np.ndarray  # T,A float32: wall arc length along z at A section angles (texture u, mm)
    max_range_mm: float = 400.0

    def __post_init__(self) -> None:
        # Rows clamp (z), columns wrap (angle) for the bilinear arc-length lookup.
        arc = np.pad(self.arc_length, ((0, 0), (_PAD, _PAD)), mode="wrap")
        self._arc_padded = np.ascontiguousarray(np.pad(arc, ((_PAD, _PAD), (0, 0)), mode="edge"))
        self._coeff_delta = np.diff(self.coeffs, axis=1)
        self._deriv_delta = np.diff(self.derivs, axis=1)
        # Marching reads a 4x finer table by nearest lookup (one gather instead of two plus a blend); the
        # error that costs is bounded below and subtracted.
        self._fine_dz = self.dz / 4
        z = self.z0 + self.dz * np.arange(self.coeffs.shape[1])
        zf = np.arange(z[0], z[-1], self._fine_dz)
        rows = [np.interp(zf, z, r) for r in self.coeffs] + [np.interp(zf, z, r) for r in self.bounds[:3]]
        self._fine = np.stack(rows).astype(np.float32)
        self._fine_scale = np.float32(1.0 / self._fine_dz)
        self._fine_offset = np.float32(0.5 - self.z0 / self._fine_dz)  # + 0.5: round to the nearest node

    @property
    def z_range(self) -> tuple[float, float]:
        return self.z0, self.z0 + self.dz * (self.coeffs.shape[1] - 1)

    def _lookup(self, table: np.ndarray, delta: np.ndarray, z: np.ndarray) -> np.ndarray:
        s = (z - self.z0) / self.dz
        i0 = np.clip(np.floor(s), 0, table.shape[1] - 2).astype(np.intp)
        w = np.clip(s - i0, 0.0, 1.0).astype(np.float32)
        return table[:, i0] + w * delta[:, i0]

    def centreline(self, z) -> np.ndarray:
        """Centreline points ``N,3`` at world z ``N``."""
        z = np.asarray(z, np.float32).ravel()
        row = self._lookup(self.coeffs, self._coeff_delta, z)
        return np.stack([row[0], row[1], z], -1)

    def tangent(self, z) -> np.ndarray:
        """Unit centreline tangents ``N,3`` at world z ``N``."""
        z = np.asarray(z, np.float32).ravel()
        d = self._lookup(self.derivs, self._deriv_delta, z)
        t = np.stack([d[0], d[1], np.ones_like(z)], -1)
        return t / np.linalg.norm(t, axis=1, keepdims=True)

    def inner_radius(self, z) -> np.ndarray:
        """Smallest distance from the centreline to the wall in the cross-section at each z (``N``)."""
        z = np.asarray(z, np.float32).ravel()
        row = self._lookup(self.coeffs, self._coeff_delta, z)
        return row[2] - np.hypot(row[3], row[4]) - np.hypot(row[5], row[6]) - np.hypot(row[7], row[8])

    def field(
        self, x: np.ndarray, y: np.ndarray, z: np.ndarray, dz: np.ndarray | None = None, bound: bool = False
    ):
        """f = R(z, theta) - rho ``N`` (> 0 inside) at world points (x, y, z), and None. With ``bound``: a
        lower estimate of f and the radius ``N`` of a ball free of wall (for :func:`_march`; ``dz``, the
        rays' z direction, is not needed here)."""
        if bound:
            i = (z * self._fine_scale + self._fine_offset).astype(np.int32)
            row = np.take(self._fine, i, axis=1, mode="clip")
        else:
            row = self._lookup(self.coeffs, self._coeff_delta, z)
        qx, qy = x - row[0], y - row[1]
        rho = np.sqrt(qx * qx + qy * qy) + 1e-6
        inv_rho = 1.0 / rho
        c, s = qx * inv_rho, qy * inv_rho
        c2, s2 = c * c - s * s, 2.0 * c * s
        c3, s3 = c * c2 - s * s2, s * c2 + c * s2
        f = row[2] + row[3] * c + row[4] * s + row[5] * c2 + row[6] * s2 + row[7] * c3 + row[8] * s3 - rho
        if not bound:
            return f, None
        # |grad f| <= sqrt(1 + (R_t / rho)^2 + ((1 + R_t / rho) |c'| + |R_z|)^2)  (x-y parts of grad rho and
        # grad theta are orthogonal). |df/dz| at fixed x, y <= (1 + R_t / rho) |c'| + |R_z| bounds the error
        # of the nearest lookup (half a fine step in z); near the axis the angular part of that error is at
        # most the variation of R over the section (<= 2 R_t). Local bounds hold within the +-2 mm window,
        # so those steps are capped to it.
        rt = row[9] * inv_rho
        m = rt * row[11]
        dfdz = (row[10] + row[11]) + m
        half = 0.5 * self._fine_dz
        f = f - np.minimum(half * dfdz, half * (row[10] + row[11]) + 2.0 * row[9])
        lip_local = np.sqrt(1.0 + rt * rt + dfdz * dfdz)
        # Global bound, loosened to a + b / rho by sqrt(x^2 + y^2 + z^2) <= x + y + z (it matters only far
        # from the wall, where the capped local step is too short).
        g_rt, g_rz, g_cp, g_rin = self.global_bounds
        lip_global = (1.0 + g_cp + g_rz) + (g_rt * (1.0 + g_cp)) * inv_rho
        # Near the axis the wall is at least (min inner radius - rho) / sqrt(1 + |c'|^2) away.
        axis_step = (g_rin - rho) * (1.0 / math.sqrt(1.0 + g_cp * g_cp))
        step = np.maximum(np.minimum(f / lip_local, _LOCAL_WINDOW_MM), np.maximum(f / lip_global, axis_step))
        return f, step

    def normals(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit inward wall normals ``N,3`` (the gradient of f) and cos/sin of the section angle (``N``)."""
        z = p[:, 2]
        row = self._lookup(self.coeffs, self._coeff_delta, z)
        der = self._lookup(self.derivs, self._deriv_delta, z)
        qx, qy = p[:, 0] - row[0], p[:, 1] - row[1]
        rho = np.sqrt(qx * qx + qy * qy) + 1e-6
        c, s = qx / rho, qy / rho
        c2, s2 = c * c - s * s, 2.0 * c * s
        c3, s3 = c * c2 - s * s2, s * c2 + c * s2
        r_t = -row[3] * s + row[4] * c - 2 * row[5] * s2 + 2 * row[6] * c2 - 3 * row[7] * s3 + 3 * row[8] * c3
        r_z = der[2] + der[3] * c + der[4] * s + der[5] * c2 + der[6] * s2 + der[7] * c3 + der[8] * s3
        dcx, dcy = der[0], der[1]
        gx = -r_t * s / rho - c
        gy = r_t * c / rho - s
        gz = r_t * (s * dcx - c * dcy) / rho + r_z + (c * dcx + s * dcy)
        g = np.stack([gx, gy, gz], -1)
        return _normalized(g, 1e-12), c, s

    def texture_coords(self, z: np.ndarray, c: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Texture (u, v) in mm of wall points at z with section angle cos/sin ``c, s``: u is the arc length
        along the wall profile (so fold faces are not stretched), v the angle times ``radius_ref``."""
        theta = np.arctan2(s, c)
        n_angles = self.arc_length.shape[1]
        col = np.mod(theta * (n_angles / (2 * np.pi)), n_angles).astype(np.float32)
        row = np.clip((z - self.z0) / self.dz, 0, self.arc_length.shape[0] - 1).astype(np.float32)
        return _remap(self._arc_padded, col, row), theta * self.radius_ref

    def ball(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower estimate of f and the radius of a ball around each point free of wall (every term of the
        marching step bounds the distance in all directions)."""
        return self.field(x, y, z, None, True)

    def march(self, origin: np.ndarray, dirs: np.ndarray, t_start: np.ndarray | None = None) -> np.ndarray:
        """Ray parameter ``N`` of the first wall crossing from ``origin`` ``3`` along unit ``dirs`` ``N,3``,
        searching from ``t_start`` (``N``, a parameter known to lie before the wall; default 0)."""
        t0 = np.zeros(dirs.shape[0], np.float32) if t_start is None else t_start
        return _march(self.field, origin, dirs, t0, self.max_range_mm)

    def start_plane(
        self, origin: np.ndarray, dirs: np.ndarray, alpha: np.ndarray | None = None
    ) -> np.ndarray:
        """Where marching may start (``N``): at the camera, inside the tube (for any ray)."""
        return np.zeros(dirs.shape[0], np.float32)


def _bump_profile(s: np.ndarray) -> np.ndarray:
    """(1 - s^2)^3 on |s| < 1: a smooth (C^2), compact fold cross-section."""
    return np.where(np.abs(s) < 1, 1.0 - s * s, 0.0) ** 3


def make_lumen_scene(
    rng: np.random.Generator,
    z_range: tuple[float, float] = (-60.0, 400.0),
    texture: str = "endoscopic",
    mean_radius_mm: float | None = None,
) -> LumenScene:
    """A random colon-like lumen covering world z in ``z_range`` (the camera travels along +z).

    Base radius 15-21 mm; a helical centreline (radius of curvature ~70-150 mm, so forward rays meet the
    outer wall within ~150 mm); crescent haustral folds every 18-35 mm, 2.5-4.5 mm in half-width, that narrow
    the lumen by 20-38% of its radius but leave at least 9.5 mm from the centreline to the wall.
    """
    z_lo, z_hi = float(z_range[0]), float(z_range[1])
    if z_hi - z_lo < 50:
        raise ValueError(f"z_range must span at least 50 mm, got {z_range}")
    # Separate streams: a longer tube adds folds at its end but keeps the shape, folds and texture of the
    # common part.
    rng, fold_rng, tex_rng = rng.spawn(3)
    dz = 0.1
    z = np.arange(z_lo, z_hi + dz, dz)
    rm = float(mean_radius_mm) if mean_radius_mm is not None else float(rng.uniform(15.0, 21.0))

    # Centreline: a main helix plus a weaker one of the other hand (curvature never vanishes).
    amp1, lam1, ph1 = rng.uniform(14.0, 22.0), rng.uniform(200.0, 280.0), rng.uniform(0, 2 * np.pi)
    amp2, lam2, ph2 = rng.uniform(0.0, 0.15) * amp1, rng.uniform(240.0, 320.0), rng.uniform(0, 2 * np.pi)
    k1, k2 = 2 * np.pi / lam1, -2 * np.pi / lam2
    cx = amp1 * np.cos(k1 * z + ph1) + amp2 * np.cos(k2 * z + ph2)
    cy = amp1 * np.sin(k1 * z + ph1) + amp2 * np.sin(k2 * z + ph2)

    def smooth_series(n_terms, lam_lo, lam_hi):
        val = np.zeros_like(z)
        for _ in range(n_terms):
            k = 2 * np.pi / rng.uniform(lam_lo, lam_hi)
            val += rng.uniform(0.5, 1.0) * np.sin(k * z + rng.uniform(0, 2 * np.pi))
        return val / np.sqrt(n_terms * 0.29)  # ~unit std

    r0 = rm * (1.0 + 0.08 * smooth_series(3, 40.0, 160.0))
    h2c, h2s, h3c, h3s = (0.035 * smooth_series(2, 60.0, 200.0) for _ in range(4))

    # Crescent folds: A(z) ((1 - e) + e ((1 + cos(theta - phi)) / 2)^2) expands into harmonics 0..2.
    a0 = r0.copy()
    a1, b1 = np.zeros_like(z), np.zeros_like(z)
    a2, b2 = r0 * h2c, r0 * h2s
    a3, b3 = r0 * h3c, r0 * h3s
    inner_min = 9.5
    zc = z_lo + fold_rng.uniform(5.0, 25.0)
    while zc < z_hi:
        half_width = fold_rng.uniform(2.5, 4.5)
        i = int(np.clip(round((zc - z_lo) / dz), 0, z.size - 1))
        r_section = r0[i] - np.hypot(a2[i], b2[i]) - np.hypot(a3[i], b3[i])  # narrowest, before this fold
        depth = min(r0[i] * fold_rng.uniform(0.2, 0.38), max(r_section - inner_min, 0.0))
        near = slice(max(i - int(half_width / dz) - 2, 0), i + int(half_width / dz) + 3)
        amp = np.zeros_like(z)
        amp[near] = depth * _bump_profile((z[near] - zc) / half_width)
        phi, ecc = fold_rng.uniform(0, 2 * np.pi), fold_rng.uniform(0.3, 0.85)
        a0 -= amp * (1.0 - 5.0 * ecc / 8.0)
        a1 -= amp * ecc / 2 * np.cos(phi)
        b1 -= amp * ecc / 2 * np.sin(phi)
        a2 -= amp * ecc / 8 * np.cos(2 * phi)
        b2 -= amp * ecc / 8 * np.sin(2 * phi)
        zc += fold_rng.uniform(18.0, 35.0)

    coeffs = np.stack([cx, cy, a0, a1, b1, a2, b2, a3, b3])
    if (
        coeffs[2] - sum(np.hypot(coeffs[3 + 2 * k], coeffs[4 + 2 * k]) for k in range(3))
    ).min() < inner_min - 1:
        log.warning("lumen narrows below %.1f mm", inner_min - 1)
    return lumen_from_profile(z_lo, dz, coeffs, rm, tex_rng, texture)


def lumen_from_profile(
    z0: float,
    dz: float,
    coeffs: np.ndarray,
    radius_ref: float,
    rng: np.random.Generator,
    texture: str = "endoscopic",
) -> LumenScene:
    """A :class:`LumenScene` from its tabulated profile (``9,T``: cx, cy, a0, a1, b1, a2, b2, a3, b3 at
    z = z0 + i dz; see :class:`LumenScene`), with step bounds, texture coordinates and a tissue texture
    drawn from ``rng``. ``radius_ref`` sets the texture's angular scale (mm per radian)."""
    coeffs = np.asarray(coeffs, np.float64)
    if coeffs.ndim != 2 or coeffs.shape[0] != 9 or coeffs.shape[1] < 8:
        raise ValueError(f"coeffs must be 9,T with T >= 8, got {coeffs.shape}")
    derivs = np.gradient(coeffs, dz, axis=1)
    amps = [np.hypot(coeffs[3 + 2 * k], coeffs[4 + 2 * k]) for k in range(3)]
    damps = [np.hypot(derivs[3 + 2 * k], derivs[4 + 2 * k]) for k in range(3)]
    r_theta = sum((k + 1) * a for k, a in enumerate(amps))
    r_z = np.abs(derivs[2]) + sum(damps)
    c_slope = np.hypot(derivs[0], derivs[1])
    r_inner = coeffs[2] - sum(amps)
    if r_inner.min() <= 0:
        raise ValueError("the lumen profile closes (inner radius <= 0)")
    win = 2 * int(np.ceil(_LOCAL_WINDOW_MM / dz)) + 5  # covers +-window plus interpolation
    bounds = np.stack(
        [
            ndimage.maximum_filter1d(r_theta, win, mode="nearest"),
            ndimage.maximum_filter1d(r_z, win, mode="nearest") * 1.02,
            ndimage.maximum_filter1d(c_slope, win, mode="nearest"),
            ndimage.minimum_filter1d(r_inner, win, mode="nearest"),
        ]
    )
    global_bounds = (
        float(r_theta.max()),
        float(r_z.max() * 1.02),
        float(c_slope.max()),
        float(r_inner.min()),
    )

    # Texture u: arc length along the wall profile R(z) at fixed angle (trapezoid rule), on 64 angles.
    angles = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    trig = [np.ones_like(angles)]
    for k in range(1, 4):
        trig += [np.cos(k * angles), np.sin(k * angles)]
    r_z_at = np.einsum("kt,ka->ta", derivs[2:], np.stack(trig))  # T,64
    speed = np.sqrt(1.0 + r_z_at**2)
    arc = z0 + np.concatenate([np.zeros((1, angles.size)), np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dz, 0)])

    v_texels = 1024
    tex = make_tissue_texture(
        rng,
        (v_texels, 2048),
        (0.1, 2 * np.pi * radius_ref / v_texels),
        texture,
        feature_scale=0.8,
        base_rgb=(0.80, 0.33, 0.265),
    )
    return LumenScene(
        float(z0),
        float(dz),
        coeffs.astype(np.float32),
        derivs.astype(np.float32),
        bounds.astype(np.float32),
        global_bounds,
        float(radius_ref),
        tex,
        arc.astype(np.float32),
    )


def make_cylinder_scene(
    radius_mm: float = 15.0,
    z_range: tuple[float, float] = (-50.0, 400.0),
    rng: np.random.Generator | None = None,
    texture: str = "endoscopic",
) -> LumenScene:
    """A straight circular tube of ``radius_mm`` along the z axis (a scene with a closed-form depth:
    from a camera on the axis, a ray at angle a to it meets the wall at depth radius / tan a)."""
    dz = 0.1
    z = np.arange(z_range[0], z_range[1] + dz, dz)
    coeffs = np.zeros((9, z.size))
    coeffs[2] = radius_mm
    return lumen_from_profile(z_range[0], dz, coeffs, radius_mm, rng or np.random.default_rng(0), texture)


# ----------------------------------------------------------------------------------------------------------
# Surface scene
# ----------------------------------------------------------------------------------------------------------
@dataclass
class SurfaceScene:
    """Periodic height field ``Z = S(X, Y)`` (world Z points away from the camera, into the tissue)."""

    height: _PeriodicGrid  # 3 channels: S, dS/dX, dS/dY
    march_grid: _PeriodicGrid  # 2 channels: S and max |grad S| over a +-2 mm window (step bounds)
    height_lowpass: (
        _PeriodicGrid  # S blurred over ~20 mm (keeps cameras at a distance from the local surface)
    )
    s_min: float
    max_slope: float
    texture: TissueTexture
    max_range_mm: float = 600.0

    def surface(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """S, dS/dX, dS/dY ``N,3`` at X, Y ``N``."""
        return self.height.sample(x, y)

    def mean_surface(self, x, y) -> np.ndarray:
        """Local mean surface height ``N`` (S low-passed over ~20 mm)."""
        return self.height_lowpass.sample(
            np.asarray(x, np.float32).ravel(), np.asarray(y, np.float32).ravel()
        )

    def field(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, dz: np.ndarray, bound: bool = False):
        """g = S(X, Y) - Z ``N`` (> 0 on the camera side) at points (x, y, z), and None; with ``bound`` a safe
        step along rays with z direction ``dz``: g falls at most ``d_z + max|grad S| |d_xy|`` per unit of
        ray length."""
        if not bound:
            return self.march_grid.sample(x, y)[:, 0] - z, None
        sg = self.march_grid.sample(x, y)
        g = sg[:, 0] - z
        dxy = np.sqrt(np.maximum(1.0 - dz * dz, 1e-8))
        local = np.minimum(g / (dz + sg[:, 1] * dxy), _LOCAL_WINDOW_MM / dxy)
        return g, np.maximum(local, g / (dz + self.max_slope * dxy))

    def ball(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """g and the radius of a ball around each point free of surface: g / sqrt(1 + |grad S|^2) (the 3-D
        Lipschitz bound of S(X, Y) - Z), locally within the +-2 mm window."""
        sg = self.march_grid.sample(x, y)
        g = sg[:, 0] - z
        local = np.minimum(g / np.sqrt(1.0 + sg[:, 1] ** 2), _LOCAL_WINDOW_MM)
        return g, np.maximum(local, g / math.sqrt(1.0 + self.max_slope**2))

    def start_plane(
        self, origin: np.ndarray, dirs: np.ndarray, alpha: np.ndarray | None = None
    ) -> np.ndarray:
        """Where marching may start (``N``): the plane Z = S_min, above which there is no surface (inf for
        rays that do not point into the tissue). With ``alpha`` (``N``), where every ray within that angle
        of each direction may start (the steepest one reaches the plane first)."""
        dz = dirs[:, 2]
        if alpha is not None:
            dz = np.cos(np.maximum(np.arccos(np.clip(dz, -1.0, 1.0)) - alpha, 0.0))
        down = dz > 1e-3
        t0 = np.full(dirs.shape[0], np.inf, np.float32)
        t0[down] = np.maximum((self.s_min - origin[2]) / dz[down], 0.0)
        return t0

    def march(self, origin: np.ndarray, dirs: np.ndarray, t_start: np.ndarray | None = None) -> np.ndarray:
        """Ray parameter ``N`` of the first surface crossing from ``origin`` ``3`` along unit ``dirs``,
        searching from ``t_start`` (``N``, known to lie before the surface; default the S_min plane)."""
        t0 = self.start_plane(origin, dirs)
        if t_start is not None:
            t0 = np.maximum(t0, t_start)
        t_hit = np.full(dirs.shape[0], np.inf, np.float32)
        go = np.nonzero(np.isfinite(t0))[0]
        t_hit[go] = _march(self.field, origin, dirs[go], t0[go], self.max_range_mm)
        return t_hit


def make_surface_scene(rng: np.random.Generator, texture: str = "endoscopic") -> SurfaceScene:
    """A random tissue surface, periodic over 409.6 mm: smooth bumps (4 mm std at 60-200 mm wavelengths,
    0.4 mm at 15-40 mm) and rounded lobes 8-14 mm high whose edges (a few mm wide) occlude."""
    n, texel = 1024, 0.4
    shape, tex_mm = (n, n), (texel, texel)
    s = 4.0 * _spectral_noise(rng, shape, tex_mm, (60.0, 200.0)) + 0.4 * _spectral_noise(
        rng, shape, tex_mm, (15.0, 40.0)
    )
    # Lobes: rounded plateaus (a sigmoid of coarse noise) that rise toward the camera and occlude the
    # tissue behind their edges when seen obliquely, like turbinates or bowel loops.
    lobe_src = _spectral_noise(rng, shape, tex_mm, (70.0, 250.0))
    s -= rng.uniform(8.0, 14.0) / (1.0 + np.exp(-(lobe_src - rng.uniform(-0.3, 0.3)) / 0.3))
    # Smooth a little (a 0.16 mm Gaussian) so bilinear normals stay smooth.
    fv = np.fft.fftfreq(n, d=texel)[:, None]
    fu = np.fft.rfftfreq(n, d=texel)[None, :]
    s = np.fft.irfft2(np.fft.rfft2(s.astype(np.float32)) * np.exp(-0.5 * (fu**2 + fv**2)), s=shape)
    return surface_from_height(s, texel, rng, texture)


def surface_from_height(
    height_mm: np.ndarray, texel_mm: float, rng: np.random.Generator, texture: str = "endoscopic"
) -> SurfaceScene:
    """A :class:`SurfaceScene` from a periodic height grid ``n,n`` (Z of the surface at X, Y = j, i texels),
    with spectral slopes, step bounds, a 15 mm low-pass for camera placement and a tissue texture from
    ``rng``."""
    s = np.asarray(height_mm, np.float64)
    if s.ndim != 2 or s.shape[0] != s.shape[1] or s.shape[0] % 2:
        raise ValueError(f"height_mm must be a square n,n grid with even n, got {s.shape}")
    n = s.shape[0]
    shape, tex_mm = s.shape, (float(texel_mm), float(texel_mm))
    spec = np.fft.rfft2(s)
    fv = np.fft.fftfreq(n, d=texel_mm)[:, None]
    fu = np.fft.rfftfreq(n, d=texel_mm)[None, :]
    sx = np.fft.irfft2(spec * (2j * np.pi * fu), s=shape).astype(np.float32)
    sy = np.fft.irfft2(spec * (2j * np.pi * fv), s=shape).astype(np.float32)
    low = np.fft.irfft2(spec * np.exp(-2 * np.pi**2 * (fu**2 + fv**2) * 15.0**2), s=shape).astype(np.float32)
    s = s.astype(np.float32)
    slope = np.sqrt(sx**2 + sy**2)
    win = 2 * int(np.ceil(_LOCAL_WINDOW_MM / texel_mm)) + 5  # covers +-window plus interpolation
    slope_local = ndimage.maximum_filter(slope, size=win, mode="wrap") * 1.02 + 1e-4
    max_slope = float(slope.max() * 1.02) + 1e-4
    # Organ surfaces seen from 40-150 mm: coarser features than the near lumen wall.
    tex = make_tissue_texture(
        rng,
        (1024, 1024),
        (0.3, 0.3),
        texture,
        feature_scale=2.0,
        base_rgb=(0.80, 0.31, 0.25),
    )
    return SurfaceScene(
        _PeriodicGrid.from_array(np.stack([s, sx, sy], -1), tex_mm),
        _PeriodicGrid.from_array(np.stack([s, slope_local], -1), tex_mm),
        _PeriodicGrid.from_array(low, tex_mm),
        float(s.min()) - 0.05,
        max_slope,
        tex,
    )


def make_plane_scene(
    depth_mm: float = 60.0, rng: np.random.Generator | None = None, texture: str = "endoscopic"
) -> SurfaceScene:
    """A flat tissue plane Z = ``depth_mm`` (closed-form depth: a camera at the origin looking along +Z
    sees depth ``depth_mm`` at every pixel)."""
    return surface_from_height(
        np.full((64, 64), float(depth_mm)), 6.4, rng or np.random.default_rng(0), texture
    )


# ----------------------------------------------------------------------------------------------------------
# Tracing and shading
# ----------------------------------------------------------------------------------------------------------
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
) -> SurfaceHits:
    """Intersect every pixel's ray with the scene and look up geometry and texture at the hits.

    A cone pre-pass over 4x4 pixel blocks finds, per block, how far all its rays are free of surface, and
    the per-pixel march starts there.

    Args: K ``3,3``; world_from_camera ``4,4``; rays_cam optional ``H*W,3`` from :func:`camera_rays` (reuse it
    across frames); pixel_mask optional ``H,W`` bool: only these pixels are traced (the rest miss).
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
    ray_len = np.sqrt(_dot(rays_cam, rays_cam))
    dirs = _rotate_rows((rays_cam / ray_len[:, None]).astype(np.float32), T[:3, :3])
    origin = T[:3, 3].astype(np.float32)
    block, centres, alpha = _cone_blocks(rays_cam, width, height)
    centre_dirs = _rotate_rows(centres, T[:3, :3])
    t_block = _cone_march(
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
        nrm = _normalized(nrm)
        u, v = p[:, 0], p[:, 1]
        tu = np.stack([np.ones_like(th), np.zeros_like(th), sd[:, 1]], -1)
        tv = np.stack([np.zeros_like(th), np.ones_like(th), sd[:, 2]], -1)
    # Make the tangents orthogonal to the normal (Gram-Schmidt) so bump mapping stays in the tangent plane.
    tu = _normalized(tu - _dot(tu, nrm)[:, None] * nrm, 1e-12)
    tv = _normalized(tv - _dot(tv, nrm)[:, None] * nrm - _dot(tv, tu)[:, None] * tu, 1e-12)

    # Pixel footprint on the surface for texture filtering: range / f, stretched by obliquity.
    f = float(K[0, 0])
    cos_view = np.clip(-_dot(nrm, dirs[idx]), 0.15, 1.0)
    footprint = th / f / np.sqrt(cos_view)
    alb, det = scene.texture.sample(u.astype(np.float32), v.astype(np.float32), footprint.astype(np.float32))

    return SurfaceHits(width, height, hit, depth, idx, th, dirs[idx], nrm, tu, tv, alb, det)


def shade(
    hits: SurfaceHits,
    light_mm2: float = 400.0,
    wrap: float = 0.05,
    specular: float = 2.0,
    shininess: float = 120.0,
    sheen: float = 0.12,
    sheen_shininess: float = 12.0,
    bump: float = 1.0,
    light_rgb=(1.0, 0.97, 0.92),
) -> np.ndarray:
    """Linear radiance ``H,W,3`` (float32, unscaled) under a point light at the camera centre.

    ``light_mm2 / r^2 * (albedo * lambert + wetness * (specular (n_b . l)^shininess + sheen (n .
    l)^sheen_shininess))``: a wrapped Lambert term and a broad wet sheen on the geometric normal ``n``, and a
    sharp Blinn-Phong glint on bump-mapped normals ``n_b`` (small saturated spots); for a co-located light
    the half vector is the view vector. ``light_mm2`` sets the scale: 1 at 20 mm for the default.
    """
    idx = hits.index
    out = np.zeros((hits.hit.size, 3), np.float32)
    if idx.size:
        n = hits.normals
        det = hits.detail
        nb = n - bump * (det[:, :1] * hits.tangent_u + det[:, 1:2] * hits.tangent_v)
        nb = _normalized(nb)
        to_light = -hits.dirs
        ndl = np.clip(_dot(n, to_light), 0.0, 1.0)
        nbdl = np.clip(_dot(nb, to_light), 0.0, 1.0)
        diffuse = (ndl + wrap) / (1.0 + wrap) * (ndl > 0)
        spec = det[:, 2] * (specular * nbdl**shininess + sheen * ndl**sheen_shininess) * (ndl > 0)
        falloff = light_mm2 / np.maximum(hits.distance, 1.0) ** 2
        light = np.asarray(light_rgb, np.float32)[None, :]
        out[idx] = falloff[:, None] * light * (hits.albedo * diffuse[:, None] + spec[:, None])
    return out.reshape(hits.height, hits.width, 3)


def develop(
    radiance: np.ndarray,
    gain: float,
    vignette: np.ndarray | None = None,
    gamma: float = 2.2,
    noise_std: float = 0.0,
    blur_sigma: float = 0.0,
    rng: np.random.Generator | None = None,
    mask: np.ndarray | None = None,
    black_level: float = 0.0,
) -> np.ndarray:
    """Camera response: ``clip((x - black) / (1 - black))^(1/gamma)`` of ``x = gain * vignette * radiance``
    after an optional Gaussian optical blur, plus Gaussian sensor noise (display units), quantised to
    ``H,W,3`` uint8 RGB. The black level crushes the dim far field as endoscope video processing does.
    Pixels outside ``mask`` (``H,W`` bool, a field-of-view circle) are black."""
    if radiance.ndim != 3 or radiance.shape[2] != 3:
        raise ValueError(f"radiance must be H,W,3, got {radiance.shape}")
    img = radiance * np.float32(gain)
    if vignette is not None:
        img = img * vignette[..., None]
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    if black_level > 0:
        img = (img - np.float32(black_level)) / np.float32(1.0 - black_level)
    img = np.clip(img, 0.0, 1.0) ** np.float32(1.0 / gamma)
    if noise_std > 0:
        if rng is None:
            raise ValueError("noise_std > 0 needs an rng (determinism)")
        # Mostly luminance noise with a little chroma, as in a debayered sensor.
        lum = rng.standard_normal(img.shape[:2], dtype=np.float32)[..., None]
        chroma = rng.standard_normal(img.shape, dtype=np.float32)
        img = img + np.float32(noise_std) * (0.8 * lum + 0.35 * chroma)
    if mask is not None:
        img = img * mask[..., None]
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
