"""SCARED-like tissue scenes: a periodic height field seen from 40-150 mm.

:class:`SurfaceScene` (SCARED-like tissue): a periodic height field ``Z = S(X, Y)`` (smooth bumps and
rounded lobes with occluding edges) seen from 40-150 mm along +Z; ``g = S(X, Y) - Z``. Deterministic for a
``numpy.random.Generator``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .arrays import running_max
from .marching import LOCAL_WINDOW_MM, march_rays
from .textures import PeriodicGrid, TissueTexture, make_tissue_texture, spectral_noise

__all__ = ["SurfaceScene", "make_surface_scene", "surface_from_height", "make_plane_scene"]


@dataclass
class SurfaceScene:
    """Periodic height field ``Z = S(X, Y)`` (world Z points away from the camera, into the tissue)."""

    height: PeriodicGrid  # 3 channels: S, dS/dX, dS/dY
    march_grid: PeriodicGrid  # 2 channels: S and max |grad S| over a +-2 mm window (step bounds)
    height_lowpass: PeriodicGrid  # S blurred over ~20 mm (keeps cameras at a distance from the local surface)
    s_min: float
    max_slope: float
    texture: TissueTexture
    max_range_mm: float = 600.0
    occlusion: PeriodicGrid | None = None  # light reaching crevices, 0-1, multiplies the albedo

    def light_access(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """How much light reaches the surface at X, Y ``N`` (1 in the open, less in crevices), baked into the
        surface like its texture (the light guide sits a few mm off the lens, so crevices lie in shadow)."""
        if self.occlusion is None:
            return np.ones(np.size(x), np.float32)
        return self.occlusion.sample(x, y)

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
        local = np.minimum(g / (dz + sg[:, 1] * dxy), LOCAL_WINDOW_MM / dxy)
        return g, np.maximum(local, g / (dz + self.max_slope * dxy))

    def ball(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """g and the radius of a ball around each point free of surface: g / sqrt(1 + |grad S|^2) (the 3-D
        Lipschitz bound of S(X, Y) - Z), locally within the +-2 mm window."""
        sg = self.march_grid.sample(x, y)
        g = sg[:, 0] - z
        local = np.minimum(g / np.sqrt(1.0 + sg[:, 1] ** 2), LOCAL_WINDOW_MM)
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
        t_hit[go] = march_rays(self.field, origin, dirs[go], t0[go], self.max_range_mm)
        return t_hit


def make_surface_scene(rng: np.random.Generator, texture: str = "endoscopic") -> SurfaceScene:
    """A random tissue surface, periodic over 409.6 mm: smooth bumps (4 mm std at 60-200 mm wavelengths,
    0.15 mm at 15-40 mm) and rounded lobes 8-14 mm high whose edges (a few mm wide) occlude."""
    n, texel = 1024, 0.4
    shape, tex_mm = (n, n), (texel, texel)
    s = 4.0 * spectral_noise(rng, shape, tex_mm, (60.0, 200.0)) + 0.15 * spectral_noise(
        rng, shape, tex_mm, (15.0, 40.0)
    )
    # Lobes: rounded plateaus (a sigmoid of coarse noise) that rise toward the camera and occlude the
    # tissue behind their edges when seen obliquely, like turbinates or bowel loops.
    lobe_src = spectral_noise(rng, shape, tex_mm, (70.0, 250.0))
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
    # Crevices: where the surface lies deeper than its 15 mm mean (a valley at the foot of a lobe) less of
    # the light reaches it.
    occlusion = np.exp(-0.25 * np.maximum(s - low, 0.0)).astype(np.float32)
    win = 2 * int(np.ceil(LOCAL_WINDOW_MM / texel_mm)) + 5  # covers +-window plus interpolation
    slope_local = running_max(running_max(slope, win, 0, "wrap"), win, 1, "wrap") * 1.02 + 1e-4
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
        PeriodicGrid.from_array(np.stack([s, sx, sy], -1), tex_mm),
        PeriodicGrid.from_array(np.stack([s, slope_local], -1), tex_mm),
        PeriodicGrid.from_array(low, tex_mm),
        float(s.min()) - 0.05,
        max_slope,
        tex,
        occlusion=PeriodicGrid.from_array(occlusion, tex_mm),
    )


def make_plane_scene(
    depth_mm: float = 60.0, rng: np.random.Generator | None = None, texture: str = "endoscopic"
) -> SurfaceScene:
    """A flat tissue plane Z = ``depth_mm`` (closed-form depth: a camera at the origin looking along +Z
    sees depth ``depth_mm`` at every pixel)."""
    return surface_from_height(
        np.full((64, 64), float(depth_mm)), 6.4, rng or np.random.default_rng(0), texture
    )
