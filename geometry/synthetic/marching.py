"""Ray marching: sphere tracing with rigorous step bounds, secant acceleration and Illinois refinement, and
cone marching for the per-block pre-pass of :func:`geometry.synthetic.tracing.trace`.

Every ray is sphere-traced on the scene's field (f for the lumen, g for the height field) with rigorous step
bounds (Lipschitz bounds of the tabulated profile over +-2 mm windows; ``g / (d_z + max|grad S| |d_xy|)``
for the height field), accelerated by capped secant steps, checked with exact signs and refined by Illinois
false position. Against fixed 0.05 mm steps the hit distances agree to ~1e-5 mm except on a few silhouette
pixels (a test).
"""

from __future__ import annotations

import logging

import numpy as np

__all__ = ["LOCAL_WINDOW_MM", "cone_march", "march_rays"]

log = logging.getLogger(__name__)

LOCAL_WINDOW_MM = 2.0  # half-size of the windows over which local step bounds hold (steps are capped to it)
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


def march_rays(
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


def cone_march(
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
