"""Per-seed camera and light parameters of a synthetic sequence.

Appearance is drawn per seed within the envelope of real sinus endoscopy (``tools/frame_stats.py``):
exposure flicker, auto-exposure, vignetting and the light guide's falloff, the camera response and the
tissue's glints and sheen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["APPEARANCE_RANGES", "Appearance", "sample_appearance"]


@dataclass(frozen=True)
class Appearance:
    """Camera and light parameters of one sequence (see :func:`geometry.synthetic.shading.shade` and
    :func:`geometry.synthetic.sensor.develop`).

    flicker: relative std of the per-frame exposure gain in display units (exposure hunting; half
        frame-to-frame jitter, half a slow AR(1) drift).
    brightness: auto-exposure set-point, mean display value of the frame.
    auto_exposure: 0 = fixed exposure (that of frame 0), 1 = every frame driven to the set-point.
    vignetting, light_cone: lens vignetting strength and the light guide's falloff exponent (cos^k of the
        angle to the optical axis), see :func:`geometry.synthetic.sensor.vignetting_map`.
    gamma, black_level, noise_std, blur_sigma, sharpen: the camera response and the video processor's edge
        enhancement (``geometry.synthetic.sensor.develop``).
    motion_blur: the exposure as a fraction of the frame interval: each frame is smeared along the image
        motion since the previous one by this fraction of it (``geometry.synthetic.sensor.motion_blur``).
    red_balance: the white balance's gain on red relative to green and blue (set by the calibration).
    specular, shininess, sheen, wrap: the glint, its exponent, the broad wet sheen and the Lambert wrap
        (``geometry.synthetic.shading.shade``).
    shadowing: exponent on the scene's light access (crevices and the foot of folds, which the light guide
        a few mm off the lens reaches less): 1 as modelled, 0 no such shadows.
    """

    flicker: float = 0.08
    brightness: float = 0.45
    auto_exposure: float = 0.7
    vignetting: float = 0.35
    light_cone: float = 2.0
    gamma: float = 1.8
    noise_std: float = 0.006
    blur_sigma: float = 0.6
    specular: float = 3.0
    shininess: float = 60.0
    sheen: float = 0.12
    wrap: float = 0.06
    black_level: float = 0.012
    sharpen: float = 0.0
    motion_blur: float = 0.0
    red_balance: float = 1.0
    shadowing: float = 1.0


#: Per-family ranges (uniform) of the per-seed appearance, tuned so that ``tools/frame_stats.py`` of the
#: defaults lies inside the envelope of real sinus sequences for every seed (``experiments.frame_realism``).
APPEARANCE_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "lumen": {
        "flicker": (0.085, 0.105),
        "brightness": (0.40, 0.46),
        "auto_exposure": (0.5, 0.85),
        "vignetting": (0.05, 0.15),
        "light_cone": (3.0, 5.0),
        "gamma": (2.1, 2.2),
        "noise_std": (0.004, 0.007),
        "blur_sigma": (0.5, 0.7),
        "specular": (12.0, 18.0),
        "shininess": (150.0, 250.0),
        "sheen": (0.1, 0.2),
        "wrap": (0.0, 0.12),
        "black_level": (0.008, 0.01),
        "sharpen": (0.8, 1.2),
        "motion_blur": (0.2, 0.45),
    },
    "surface": {
        "flicker": (0.085, 0.105),
        "brightness": (0.42, 0.48),
        "auto_exposure": (0.5, 0.85),
        "vignetting": (0.1, 0.25),
        "light_cone": (1.0, 3.0),
        "gamma": (1.7, 1.9),
        "noise_std": (0.004, 0.007),
        "blur_sigma": (0.5, 0.7),
        "specular": (3.0, 5.0),
        "shininess": (200.0, 350.0),
        "sheen": (0.05, 0.12),
        "wrap": (0.0, 0.12),
        "black_level": (0.008, 0.016),
        "sharpen": (0.2, 0.5),
        "motion_blur": (0.2, 0.45),
    },
}


def sample_appearance(rng: np.random.Generator, scene: str) -> Appearance:
    """Per-seed appearance drawn from :data:`APPEARANCE_RANGES` of the family (``"lumen"`` or
    ``"surface"``), within the envelope of real sinus sequences (flicker 5-13%, dark 3-7%, specular
    0.6-2.8% of pixels)."""
    ranges = APPEARANCE_RANGES["lumen" if scene == "lumen" else "surface"]
    return Appearance(**{name: float(rng.uniform(lo, hi)) for name, (lo, hi) in ranges.items()})
