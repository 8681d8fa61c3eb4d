"""Per-seed camera and light parameters of a synthetic sequence.

Appearance is drawn per seed within the envelope of real sinus endoscopy (``tools/frame_stats.py``):
exposure flicker, auto-exposure, vignetting and the light guide's falloff, the camera response and the
tissue's glints and sheen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Appearance", "sample_appearance"]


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
    gamma, black_level, noise_std, blur_sigma: the camera response (``geometry.synthetic.sensor.develop``).
    specular, shininess, sheen, wrap: the glint, its exponent, the broad wet sheen and the Lambert wrap
        (``geometry.synthetic.shading.shade``).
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


def sample_appearance(rng: np.random.Generator, scene: str) -> Appearance:
    """Per-seed appearance spread over the envelope of real sinus sequences (flicker 5-13%, dark 3-7%,
    specular 0.6-2.8% of pixels)."""
    brightness = rng.uniform(0.38, 0.47) if scene == "lumen" else rng.uniform(0.40, 0.48)
    return Appearance(
        flicker=float(rng.uniform(0.05, 0.12)),
        brightness=float(brightness),
        auto_exposure=float(rng.uniform(0.5, 0.85)),
        vignetting=float(rng.uniform(0.25, 0.45) if scene == "lumen" else rng.uniform(0.2, 0.4)),
        light_cone=float(rng.uniform(0.0, 2.0) if scene == "lumen" else rng.uniform(5.0, 9.0)),
        gamma=float(rng.uniform(1.7, 1.9)),
        noise_std=float(rng.uniform(0.004, 0.008)),
        blur_sigma=float(rng.uniform(0.5, 0.8)),
        specular=float(rng.uniform(3.5, 5.5) if scene == "lumen" else rng.uniform(1.5, 2.5)),
        shininess=float(rng.uniform(40.0, 90.0)),
        sheen=float(rng.uniform(0.06, 0.2)),
        wrap=float(rng.uniform(0.0, 0.12)),
        black_level=float(rng.uniform(0.006, 0.016)),
    )
