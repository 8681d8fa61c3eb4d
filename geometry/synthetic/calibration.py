"""Per-seed calibration of the camera: the glint strength and black level that put a sequence's specular
and dark fractions where real endoscope frames have them.

How much of a view clips on glints or sinks into the dark far field depends on what the camera happens to
look at (a wall facing it, or down a long lumen) far more than on any single camera parameter, so fixed
parameter ranges leave some seeds far outside the envelope of real frames (``tools/frame_stats.py``). As an
endoscope's video processor adapts to the scene, :func:`calibrate` sets its parameters per sequence: it
renders a low-resolution preview of the first :data:`CALIBRATION_FRAMES` poses (exposure as in the
sequence, no noise, blur or flicker), then bisects the glint strength (its lobe widening above the sampled strength) for a
target fraction of saturated pixels, lowers the exposure set-point when walls clip even without glints,
bisects the black level for a target fraction of dark pixels and the red gain (auto white balance) for a
target red/green, all drawn per seed
(:func:`draw_targets`). It reads only the first poses, so a shorter sequence stays the prefix of a longer
one, and it never touches the geometry.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .appearance import Appearance
from .lumen import LumenScene
from .sensor import circular_fov_mask, pinhole_intrinsics, vignetting_map
from .shading import shade
from .surface import SurfaceScene
from .tracing import camera_rays, trace

__all__ = [
    "CALIBRATION_FRAMES",
    "CALIBRATION_TARGETS",
    "draw_targets",
]

#: Poses of the preview (the first ones of the sequence).
CALIBRATION_FRAMES = 24
#: Per-seed target ranges (uniform): fraction of pixels saturated in every channel (``> 0.9``, specular
#: spots) and darker than 0.08 (far field, crevices), and the mean red over mean green, inside the real
#: envelope (0.6-2.8%, 2.7-7%, 1.62-1.72).
CALIBRATION_TARGETS: dict[str, tuple[float, float]] = {
    "specular": (0.010, 0.016),
    "dark": (0.040, 0.050),
    "red_green": (1.65, 1.69),
    "flat": (0.53, 0.57),
}
_SPECULAR_RANGE = (0.02, 8.0)  # the glint strength may move this far from the sampled one (factor)
_BLACK_RANGE = (0.0, 0.05)
_RED_RANGE = (0.5, 2.0)
_PREVIEW_WIDTH = 80


def draw_targets(rng: np.random.Generator) -> dict[str, float]:
    """Specular and dark fraction targets of one sequence, from :data:`CALIBRATION_TARGETS`."""
    return {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in CALIBRATION_TARGETS.items()}


def _bisect(f, lo: float, hi: float, target: float, steps: int = 12) -> float:
    """The x in [lo, hi] where the increasing function f meets target (an end when it cannot)."""
    if f(lo) >= target:
        return lo
    if f(hi) <= target:
        return hi
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < target else (lo, mid)
    return 0.5 * (lo + hi)


def calibrate(
    scene: LumenScene | SurfaceScene,
    poses: np.ndarray,
    size: tuple[int, int],
    hfov_deg: float,
    fov_mask: bool,
    look: Appearance,
    targets: dict[str, float],
    fixed: tuple[str, ...] = (),
    flicker: np.ndarray | None = None,
) -> Appearance:
    """``look`` with ``specular`` and ``black_level`` set so that a preview of the first poses (``N,4,4``)
    meets ``targets`` (``specular``, ``dark``, ``red_green``); names in ``fixed`` are left as they are.
    ``flicker`` holds the sequence's per-frame exposure factors (display units), applied as in the frames."""
    free = [name for name in ("specular", "black_level", "red_balance") if name not in fixed]
    if not free:
        return look
    # At least 64 rows, so that a round field of view on a wide frame is not too coarse for the glints.
    width = min(int(size[0]), max(_PREVIEW_WIDTH, round(64 * int(size[0]) / int(size[1]))))
    height = max(8, round(int(size[1]) * width / int(size[0])))
    K = pinhole_intrinsics(width, height, hfov_deg)
    mask = circular_fov_mask(width, height) if fov_mask else np.ones((height, width), bool)
    rays = camera_rays(K, width, height)
    vignette = vignetting_map(width, height, look.vignetting, K, look.light_cone)[mask][:, None]
    # Every second pose of the first CALIBRATION_FRAMES. The glint of any lobe exponent follows from two:
    # G(s) = G(s0) (G(2 s0) / G(s0))^((s - s0) / s0), since G(s) = F (n_b . l)^s.
    hits = [trace(scene, K, T, width, height, rays, pixel_mask=mask) for T in poses[:CALIBRATION_FRAMES:2]]
    kw = dict(wrap=look.wrap, sheen=look.sheen)
    matte = [shade(h, specular=0.0, **kw)[mask] * vignette for h in hits]
    s0 = look.shininess
    g1 = [shade(h, specular=1.0, shininess=s0, **kw)[mask] * vignette - m for h, m in zip(hits, matte)]
    g2 = [shade(h, specular=1.0, shininess=2 * s0, **kw)[mask] * vignette - m for h, m in zip(hits, matte)]
    ratio = [np.where(a > 1e-12, np.clip(b / np.maximum(a, 1e-12), 0.0, 1.0), 0.0) for a, b in zip(g1, g2)]

    def glints(specular: float) -> tuple[float, list[np.ndarray]]:
        """The glint of strength ``specular``: above the sampled strength its lobe also widens (views with
        no tissue facing the camera get broader glints rather than none)."""
        shininess = s0 / max(1.0, math.sqrt(specular / max(look.specular, 1e-6)))
        power = np.float32((shininess - s0) / s0)
        return shininess, [np.where(r > 0, a * np.maximum(r, 1e-30) ** power, 0.0) for a, r in zip(g1, ratio)]

    def frames(specular: float, black: float, brightness: float, red: float = 1.0) -> list[np.ndarray]:
        out, reference = [], None
        balance = np.array([red, 1.0, 1.0], np.float32)
        for k, (m, glint) in enumerate(zip(matte, glints(specular)[1])):
            radiance = (m + np.float32(specular) * glint) * balance
            lum = 0.3 * radiance[:, 0] + 0.59 * radiance[:, 1] + 0.11 * radiance[:, 2]
            current = float(np.mean(np.clip(lum, 0, None) ** (1.0 / look.gamma))) + 1e-6
            target_gain = (brightness / current) ** look.gamma
            reference = target_gain if reference is None else reference
            gain = math.exp(
                look.auto_exposure * math.log(target_gain) + (1 - look.auto_exposure) * math.log(reference)
            )
            if flicker is not None:
                gain *= float(flicker[min(2 * k, len(flicker) - 1)]) ** look.gamma
            x = (radiance * np.float32(gain) - np.float32(black)) / np.float32(1.0 - black)
            out.append(np.clip(x, 0.0, 1.0) ** np.float32(1.0 / look.gamma))
        return out

    specular, black, brightness, shininess = look.specular, look.black_level, look.brightness, look.shininess

    def saturated(specular: float, brightness: float) -> float:
        return float(np.mean([(x > 0.9).all(1).mean() for x in frames(specular, black, brightness)]))

    if "specular" in free and specular > 0:
        lo, hi = (math.log(specular * f) for f in _SPECULAR_RANGE)
        specular = math.exp(
            _bisect(lambda s: saturated(math.exp(s), brightness), lo, hi, targets["specular"])
        )
        shininess = glints(specular)[0]
        if "brightness" not in fixed and saturated(specular, brightness) > 1.2 * targets["specular"]:
            # Walls clip even without glints: the exposure's set-point comes down (by at most 40%).
            brightness = _bisect(
                lambda b: saturated(specular, b), 0.6 * brightness, brightness, targets["specular"]
            )
    if "black_level" in free:

        def dark(b: float) -> float:
            return float(np.mean([(x.mean(1) < 0.08).mean() for x in frames(specular, b, brightness)]))

        black = _bisect(dark, *_BLACK_RANGE, targets["dark"])
    red = look.red_balance
    if "red_balance" in free:  # auto white balance

        def red_green(r: float) -> float:
            xs = frames(specular, black, brightness, r)
            return float(np.mean([x[:, 0].mean() / max(float(x[:, 1].mean()), 1e-6) for x in xs]))

        red = _bisect(red_green, *_RED_RANGE, targets["red_green"])
    return replace(
        look,
        specular=float(specular),
        shininess=float(shininess),
        black_level=float(black),
        brightness=float(brightness),
        red_balance=float(red),
    )
