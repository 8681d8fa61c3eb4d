"""Shading of traced hits: a point light at the camera centre with wet, glinting tissue.

Shading (:func:`shade`): a point light at the camera centre with inverse-square falloff, a wrapped Lambert
term and a broad wet sheen on the geometric normal, and a sharp Blinn-Phong glint on bump-mapped normals
(half vector = view vector for a co-located light) that gives small saturated spots.
"""

from __future__ import annotations

import numpy as np

from .arrays import normalized_rows, row_dot
from .tracing import SurfaceHits

__all__ = ["shade"]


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
        nb = normalized_rows(nb)
        to_light = -hits.dirs
        ndl = np.clip(row_dot(n, to_light), 0.0, 1.0)
        nbdl = np.clip(row_dot(nb, to_light), 0.0, 1.0)
        diffuse = (ndl + wrap) / (1.0 + wrap) * (ndl > 0)
        spec = det[:, 2] * (specular * nbdl**shininess + sheen * ndl**sheen_shininess) * (ndl > 0)
        falloff = light_mm2 / np.maximum(hits.distance, 1.0) ** 2
        light = np.asarray(light_rgb, np.float32)[None, :]
        out[idx] = falloff[:, None] * light * (hits.albedo * diffuse[:, None] + spec[:, None])
    return out.reshape(hits.height, hits.width, 3)
