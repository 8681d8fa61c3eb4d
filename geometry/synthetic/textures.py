"""Procedural tissue texture on periodic grids: spectral noise, mip-mapped albedo, bump slopes and wetness.

Texture (albedo, bump slopes, wetness) lives in the surface's own coordinates (lumen: arc length along the
wall profile and section angle; surface: X, Y), mip-mapped, so a surface point has the same albedo from
every viewpoint: warping one rendered frame into another with the true depth and poses is exact up to
interpolation, disocclusion and lighting.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "WRAP_PAD",
    "PeriodicGrid",
    "TissueTexture",
    "make_tissue_texture",
    "remap_points",
    "spectral_noise",
]

_REMAP_COLS = 1024  # cv2.remap needs maps narrower than SHRT_MAX, so point lists are folded into rows
WRAP_PAD = 2  # wrap padding (texels) around periodic grids so bilinear lookups never need a border rule


# ----------------------------------------------------------------------------------------------------------
# Periodic grids and bilinear lookups
# ----------------------------------------------------------------------------------------------------------
def _wrap_pad(grid: np.ndarray) -> np.ndarray:
    pad = [(WRAP_PAD, WRAP_PAD), (WRAP_PAD, WRAP_PAD)] + [(0, 0)] * (grid.ndim - 2)
    return np.ascontiguousarray(np.pad(grid, pad, mode="wrap"), dtype=np.float32)


def remap_points(padded: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a wrap-padded periodic grid at texel coordinates (``N``) already reduced modulo
    the period; returns ``N`` or ``N,C`` float32."""
    n = col.size
    rows = max(1, -(-n // _REMAP_COLS))
    mx = np.full(rows * _REMAP_COLS, WRAP_PAD, np.float32)
    my = np.full(rows * _REMAP_COLS, WRAP_PAD, np.float32)
    mx[:n] = col + WRAP_PAD
    my[:n] = row + WRAP_PAD
    out = cv2.remap(
        padded,
        mx.reshape(rows, _REMAP_COLS),
        my.reshape(rows, _REMAP_COLS),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return out.reshape(rows * _REMAP_COLS, -1)[:n] if out.ndim == 3 else out.reshape(-1)[:n]


@dataclass
class PeriodicGrid:
    """A periodic 2-D field (``h,w`` or ``h,w,C``) with texel size ``texel_mm`` (u, v) in mm."""

    padded: np.ndarray
    texel_mm: tuple[float, float]
    shape: tuple[int, int]

    @classmethod
    def from_array(cls, grid: np.ndarray, texel_mm: tuple[float, float]) -> PeriodicGrid:
        return cls(_wrap_pad(grid), (float(texel_mm[0]), float(texel_mm[1])), grid.shape[:2])

    def sample(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        h, w = self.shape
        col = np.mod(u / self.texel_mm[0], w).astype(np.float32)
        row = np.mod(v / self.texel_mm[1], h).astype(np.float32)
        return remap_points(self.padded, col, row)


def spectral_noise(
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

    levels: list[PeriodicGrid]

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
    """Procedural mucosa: warm pink-red albedo with large paler and redder areas, a faint mottle and stipple,
    and thin dark-red vessels (zero-crossing ridges of band-passed noise, a finer scale branching off
    near the larger, present only in patches), plus gentle bump slopes and wetness. ``strength="strong"`` adds high-contrast multi-scale blotches so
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
        return spectral_noise(rng, shape, texel_mm, (band[0] * feature_scale, band[1] * feature_scale))

    # Base colour varies a little per scene (hue and saturation of the mucosa). Large-scale tone: paler,
    # less saturated mucosa over bone and cartilage against redder, better perfused areas, tens of mm wide.
    base = np.array(base_rgb, np.float32) * rng.uniform(0.985, 1.015, 3).astype(np.float32)
    tone = noise((25.0, 100.0))
    pale = _smoothstep(tone, -0.4, 1.4)[..., None]
    pale_rgb = base * np.array([1.03, 1.22, 1.24], np.float32)  # pink-white, still red-dominant
    albedo = base[None, None, :] * (1.0 - pale) + pale_rgb[None, None, :] * pale
    # Low-contrast mottling and a fine stipple (the mucosa's glands), far weaker than the shading.
    albedo *= (1.0 + 0.035 * noise((5.0, 25.0)) + 0.06 * noise((0.6, 2.5)))[..., None]
    hue = noise((10.0, 40.0))
    albedo[..., 1] *= 1.0 + 0.04 * hue
    albedo[..., 2] *= 1.0 + 0.05 * hue

    # Vessels: distance to the zero set of band-passed noise ~ |n| / |grad n|; a Gaussian profile of that
    # distance draws curved lines of a physical width. Larger vessels run in patches (smoothstep of coarse
    # noise) that keep large areas free of them; thinner ones branch off near them (a second, finer zero
    # set, kept within a few mm of the larger vessels), so they read as a tree rather than loose curves.
    # Thin, dark red, sparser on the pale mucosa.
    red_area = 1.0 - 0.5 * pale[..., 0]
    n = noise((12.0, 45.0))
    nu, nv = _periodic_gradient(n, texel_mm)
    dist_main = np.abs(n) / np.sqrt(nu**2 + nv**2 + 1e-6)
    patch_noise = noise((10.0, 50.0))
    patch = _smoothstep(patch_noise, 0.0, 0.7) * red_area
    width = feature_scale * 0.08 * (1.0 + 0.4 * np.tanh(patch_noise))
    vessels = 0.55 * patch * np.exp(-0.5 * (dist_main / width) ** 2)
    n = noise((2.5, 9.0))
    nu, nv = _periodic_gradient(n, texel_mm)
    dist = np.abs(n) / np.sqrt(nu**2 + nv**2 + 1e-6)
    near_main = np.exp(-0.5 * (dist_main / (3.0 * feature_scale)) ** 2)
    fine = 0.4 * patch * near_main * np.exp(-0.5 * (dist / (0.045 * feature_scale)) ** 2)
    vessels = np.maximum(vessels, fine)
    vessel_tint = np.array([0.3, 0.75, 0.65], np.float32)  # vessels darken green/blue most: dark red
    albedo *= 1.0 - vessels[..., None] * vessel_tint[None, None, :]

    if strength == "strong":
        blotch = 0.55 * noise((0.8, 3.0)) + 0.45 * noise((3.0, 10.0))
        tint = noise((2.0, 8.0))
        albedo *= (0.55 + 0.45 * np.tanh(1.6 * blotch))[..., None]
        albedo[..., 1] *= 1.0 + 0.25 * np.tanh(tint)
        albedo[..., 2] *= 1.0 - 0.2 * np.tanh(tint)

    # Gentle relief of the wet film (a few mm, a small slope): it breaks the highlights on smooth tissue
    # into a few irregular blobs instead of perfect ellipses, without the glitter of fine bumps. Wetness is
    # high almost everywhere, with a few drier patches.
    bu, bv = _periodic_gradient(noise((6.0, 24.0)), texel_mm)
    slope_scale = 0.03 / feature_scale / max(float(np.sqrt((bu**2 + bv**2).mean())), 1e-9)
    wet = 0.5 + 0.5 * _smoothstep(noise((10.0, 40.0)), -0.8, 0.8)
    detail = np.stack([slope_scale * bu, slope_scale * bv, wet], -1).astype(np.float32)
    albedo = np.clip(albedo, 0.0, 1.0).astype(np.float32)

    pyramid = [np.concatenate([albedo, detail], -1)]
    for _ in range(levels - 1):
        pyramid.append(_downsample2(pyramid[-1]))
    return TissueTexture(
        [PeriodicGrid.from_array(g, (texel_mm[0] * 2**k, texel_mm[1] * 2**k)) for k, g in enumerate(pyramid)]
    )
