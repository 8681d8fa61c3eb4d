"""Colon-like lumen scenes: a tube around a helical centreline with a Fourier-series section and folds.

:class:`LumenScene` (colon-like): a tube around a smooth helical centreline ``z -> (cx(z), cy(z))`` whose
radius is a Fourier series in the section angle, ``R(z, theta) = a0 + sum_k a_k cos k theta + b_k sin k
theta`` (k <= 3), tabulated along z: a slowly varying base radius, a non-circular section and organic
folds (partial, oblique ridges at irregular spacing, 2.2-5 mm half-width) that occlude the wall behind them.
The wall at the foot of a fold gets less light (``LumenScene.light_access``). ``f = R - rho``
(rho: distance to the centreline in the z-plane) is positive inside. Deterministic for a
``numpy.random.Generator``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from .arrays import normalized_rows, running_max, running_min
from .marching import LOCAL_WINDOW_MM, march_rays
from .textures import WRAP_PAD, TissueTexture, make_tissue_texture, remap_points

__all__ = ["LumenScene", "make_lumen_scene", "lumen_from_profile", "make_cylinder_scene"]

log = logging.getLogger(__name__)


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
    occlusion: np.ndarray | None = None  # T,A float32: light reaching the wall (0-1) at those angles

    def __post_init__(self) -> None:
        # Rows clamp (z), columns wrap (angle) for the bilinear arc-length lookup.
        arc = np.pad(self.arc_length, ((0, 0), (WRAP_PAD, WRAP_PAD)), mode="wrap")
        self._arc_padded = np.ascontiguousarray(np.pad(arc, ((WRAP_PAD, WRAP_PAD), (0, 0)), mode="edge"))
        self._occlusion_padded = None
        if self.occlusion is not None:
            occ = np.pad(self.occlusion, ((0, 0), (WRAP_PAD, WRAP_PAD)), mode="wrap")
            self._occlusion_padded = np.ascontiguousarray(
                np.pad(occ, ((WRAP_PAD, WRAP_PAD), (0, 0)), mode="edge"), dtype=np.float32
            )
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
        lower estimate of f and the radius ``N`` of a ball free of wall (for :func:`march_rays`; ``dz``, the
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
        step = np.maximum(np.minimum(f / lip_local, LOCAL_WINDOW_MM), np.maximum(f / lip_global, axis_step))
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
        return normalized_rows(g, 1e-12), c, s

    def texture_coords(self, z: np.ndarray, c: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Texture (u, v) in mm of wall points at z with section angle cos/sin ``c, s``: u is the arc length
        along the wall profile (so fold faces are not stretched), v the angle times ``radius_ref``."""
        theta = np.arctan2(s, c)
        n_angles = self.arc_length.shape[1]
        col = np.mod(theta * (n_angles / (2 * np.pi)), n_angles).astype(np.float32)
        row = np.clip((z - self.z0) / self.dz, 0, self.arc_length.shape[0] - 1).astype(np.float32)
        return remap_points(self._arc_padded, col, row), theta * self.radius_ref

    def light_access(self, z: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
        """How much light reaches wall points at z with section angle cos/sin ``c, s`` (``N``): 1 in the
        open, less in the crevice at the foot of a fold (the light guide sits a few mm off the lens, so the
        wall just beside a fold lies in its shadow). Baked into the wall like its texture."""
        if self._occlusion_padded is None:
            return np.ones(np.size(z), np.float32)
        n_angles = self.arc_length.shape[1]
        col = np.mod(np.arctan2(s, c) * (n_angles / (2 * np.pi)), n_angles).astype(np.float32)
        row = np.clip((z - self.z0) / self.dz, 0, self.arc_length.shape[0] - 1).astype(np.float32)
        return remap_points(self._occlusion_padded, col, row)

    def ball(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower estimate of f and the radius of a ball around each point free of wall (every term of the
        marching step bounds the distance in all directions)."""
        return self.field(x, y, z, None, True)

    def march(self, origin: np.ndarray, dirs: np.ndarray, t_start: np.ndarray | None = None) -> np.ndarray:
        """Ray parameter ``N`` of the first wall crossing from ``origin`` ``3`` along unit ``dirs`` ``N,3``,
        searching from ``t_start`` (``N``, a parameter known to lie before the wall; default 0)."""
        t0 = np.zeros(dirs.shape[0], np.float32) if t_start is None else t_start
        return march_rays(self.field, origin, dirs, t0, self.max_range_mm)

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
    outer wall within ~150 mm); folds every 8-40 mm, 2.2-5 mm in half-width, each over part of the
    circumference and oblique to the axis (by up to 7 mm), that narrow the lumen by up to 15-40% of its
    radius but leave at least 9.5 mm from the centreline to the wall.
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

    # Folds, organic rather than rings: irregular spacing, each a ridge over part of the circumference
    # (angular profile floor + (1 - floor) ((1 + cos(theta - phi)) / 2)^p), oblique to the axis (its crest
    # at z = zc + tilt cos(theta - psi)), with its own depth and width; projected onto the section's
    # harmonics 0..3 at each z and scaled down where it would leave less than inner_min to the centreline.
    a0 = r0.copy()
    a1, b1 = np.zeros_like(z), np.zeros_like(z)
    a2, b2 = r0 * h2c, r0 * h2s
    a3, b3 = r0 * h3c, r0 * h3s
    inner_min = 9.5
    angles = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
    zc = z_lo + fold_rng.uniform(3.0, 20.0)
    while zc < z_hi:
        half_width = fold_rng.uniform(2.2, 5.0)
        depth_frac, power = fold_rng.uniform(0.15, 0.4), fold_rng.uniform(1.0, 3.0)
        phi, floor = fold_rng.uniform(0, 2 * np.pi), fold_rng.uniform(0.0, 0.4)
        tilt, psi = fold_rng.uniform(0.0, 7.0), fold_rng.uniform(0, 2 * np.pi)
        reach = half_width + tilt
        near = slice(
            max(int((zc - reach - z_lo) / dz) - 1, 0), min(int((zc + reach - z_lo) / dz) + 2, z.size)
        )
        i = int(np.clip(round((zc - z_lo) / dz), 0, z.size - 1))
        crest = zc + tilt * np.cos(angles - psi)
        profile = floor + (1.0 - floor) * ((1.0 + np.cos(angles - phi)) / 2.0) ** power
        dip = r0[i] * depth_frac * _bump_profile((z[near, None] - crest[None]) / half_width) * profile[None]
        harm = np.fft.rfft(dip, axis=1) / angles.size  # R = c0 + sum_k 2 Re(c_k) cos + (-2 Im(c_k)) sin
        fold = [harm[:, 0].real] + [f for k in (1, 2, 3) for f in (2 * harm[:, k].real, -2 * harm[:, k].imag)]
        now = [c[near] for c in (a0, a1, b1, a2, b2, a3, b3)]

        lo_s, hi_s = 0.0, 1.0

        def inner(scale: float, now=now, fold=fold) -> float:
            c = [x - scale * d for x, d in zip(now, fold)]
            return float((c[0] - sum(np.hypot(c[2 * k - 1], c[2 * k]) for k in (1, 2, 3))).min())

        if inner(1.0) < inner_min:  # the inner radius is concave in the scale: bisect for the largest
            for _ in range(12):
                mid = 0.5 * (lo_s + hi_s)
                lo_s, hi_s = (mid, hi_s) if inner(mid) >= inner_min else (lo_s, mid)
            hi_s = lo_s
        for c, d in zip((a0, a1, b1, a2, b2, a3, b3), fold):
            c[near] -= hi_s * d
        zc += fold_rng.uniform(8.0, 40.0)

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
    win = 2 * int(np.ceil(LOCAL_WINDOW_MM / dz)) + 5  # covers +-window plus interpolation
    bounds = np.stack(
        [
            running_max(r_theta, win),
            running_max(r_z, win) * 1.02,
            running_max(c_slope, win),
            running_min(r_inner, win),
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
    # Crevices: the wall beside a fold lies deeper than the fold's crest within +-6 mm along z; the deeper,
    # the less light reaches it.
    radius_at = np.einsum("kt,ka->ta", coeffs[2:], np.stack(trig))  # T,64
    valley = radius_at - running_min(radius_at, 2 * int(round(6.0 / dz)) + 1, axis=0)
    occlusion = np.exp(-0.4 * valley)

    v_texels = 1024
    tex = make_tissue_texture(
        rng,
        (v_texels, 2048),
        (0.1, 2 * np.pi * radius_ref / v_texels),
        texture,
        feature_scale=0.8,
        base_rgb=(0.84, 0.27, 0.225),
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
        occlusion=occlusion.astype(np.float32),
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
