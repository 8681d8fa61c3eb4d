"""The camera: pinhole intrinsics, field-of-view mask, vignetting and the sensor response.

:func:`develop` is the camera: exposure gain, vignetting and the light guide's angular falloff, optical
blur, black level, gamma, sensor noise.
"""

from __future__ import annotations

import cv2
import numpy as np

from .tracing import camera_rays

__all__ = ["pinhole_intrinsics", "vignetting_map", "circular_fov_mask", "develop"]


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
