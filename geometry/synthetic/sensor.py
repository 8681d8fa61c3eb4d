"""The camera: pinhole intrinsics, field-of-view mask, vignetting and the sensor response.

:func:`develop` is the camera: exposure gain, vignetting and the light guide's angular falloff, optical
blur, black level, gamma, sensor noise.
"""

from __future__ import annotations

import cv2
import numpy as np

from .tracing import camera_rays

__all__ = [
    "pinhole_intrinsics",
    "vignetting_map",
    "circular_fov_mask",
    "motion_displacement",
    "motion_blur",
    "develop",
    "develop_adaptive",
    "flat_fraction",
]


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
    """Circular field-of-view mask ``H,W`` (bool), centred, as in real endoscopes: radius ``radius_frac *
    half-diagonal`` but at most half the frame height, so a 5:4 or 4:3 frame loses its corners (about 62%
    of a 5:4 frame is inside) and a wide frame (16:9, like the real sinus video) shows the whole circle,
    its diameter the frame height, with black on both sides."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    r = np.sqrt((x - (width - 1) / 2) ** 2 + (y - (height - 1) / 2) ** 2)
    return r <= min(radius_frac * np.hypot((width - 1) / 2, (height - 1) / 2), height / 2)


def motion_displacement(
    depth: np.ndarray, K: np.ndarray, earlier_from_camera: np.ndarray, rays: np.ndarray | None = None
) -> np.ndarray:
    """Image displacement ``H,W,2`` (float32, pixels) from each pixel to where its surface point was in an
    earlier view: project ``depth`` (``H,W`` camera z, 0 = none: no displacement) with the ``4,4``
    ``earlier_from_camera`` transform. ``rays`` are :func:`camera_rays` of K (computed when None)."""
    h, w = depth.shape
    if rays is None:
        rays = camera_rays(K, w, h)
    R = np.asarray(earlier_from_camera[:3, :3], np.float32)
    t = np.asarray(earlier_from_camera[:3, 3], np.float32)
    d = depth.reshape(-1)
    p = [rays[:, 0] * d, rays[:, 1] * d, d]
    q = [R[i, 0] * p[0] + R[i, 1] * p[1] + R[i, 2] * p[2] + t[i] for i in range(3)]
    valid = (d > 0) & (q[2] > 1e-3)
    z = np.where(valid, q[2], 1.0)
    u = K[0, 0] * q[0] / z + K[0, 2]
    v = K[1, 1] * q[1] / z + K[1, 2]
    ys, xs = np.divmod(np.arange(h * w), w)
    out = np.stack([np.where(valid, u - xs, 0.0), np.where(valid, v - ys, 0.0)], -1)
    return out.reshape(h, w, 2).astype(np.float32)


def motion_blur(
    image: np.ndarray, displacement: np.ndarray, exposure: float, max_px: float, taps: int = 5
) -> np.ndarray:
    """Linear motion blur of ``H,W,C`` float32 ``image``: the mean of ``taps`` samples along ``exposure`` times
    the per-pixel ``displacement`` (``H,W,2``, toward where the point was a frame earlier), its length
    capped at ``max_px``. What a sensor integrates while the camera moves during a fraction ``exposure`` of
    the frame interval (first-order: the image at the frame's time, shifted)."""
    length = np.sqrt((displacement**2).sum(-1)) * exposure
    if exposure <= 0 or float(length.max()) < 0.25:
        return image
    scale = np.minimum(1.0, max_px / np.maximum(length, 1e-6))[..., None] * np.float32(exposure)
    step = displacement * scale
    h, w = image.shape[:2]
    x, y = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    out = np.zeros_like(image)
    for k in range(taps):
        s = np.float32((k + 0.5) / taps)
        out += cv2.remap(
            image, x + s * step[..., 0], y + s * step[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )
    return out / np.float32(taps)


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
    sharpen: float = 0.0,
) -> np.ndarray:
    """Camera response: ``clip((x - black) / (1 - black))^(1/gamma)`` of ``x = gain * vignette * radiance``
    after an optional Gaussian optical blur, plus Gaussian sensor noise (display units), then the video
    processor's edge enhancement (unsharp masking, ``sharpen`` times the detail above a 1.5-pixel blur),
    quantised to ``H,W,3`` uint8 RGB. The black level crushes the dim far field as endoscope video
    processing does. Pixels outside ``mask`` (``H,W`` bool, a field-of-view circle) are black."""
    img = _response(radiance, gain, vignette, gamma, noise_std, blur_sigma, rng, black_level)
    return _finish(img, _detail(img, sharpen), sharpen, mask)


def develop_adaptive(
    radiance: np.ndarray,
    gain: float,
    vignette: np.ndarray | None,
    gamma: float,
    noise_std: float,
    blur_sigma: float,
    rng: np.random.Generator | None,
    mask: np.ndarray | None,
    black_level: float,
    flat_target: float,
    previous: float | None = None,
    max_sharpen: float = 3.0,
    min_sharpen: float = -0.8,
) -> tuple[np.ndarray, float]:
    """:func:`develop` with adaptive edge enhancement: the strength in [``min_sharpen``, ``max_sharpen``]
    (below 0: a mild smoothing, the processor's noise reduction) that makes the frame's flat share
    (:func:`flat_fraction`) ``flat_target``, averaged with the ``previous`` frame's (a processor adapts
    smoothly). Returns the frame and the strength used."""
    img = _response(radiance, gain, vignette, gamma, noise_std, blur_sigma, rng, black_level)
    detail = _detail(img, 1.0)
    lo, hi = min_sharpen, max_sharpen
    if flat_fraction(_finish(img, detail, hi, mask), mask) > flat_target:
        lo = hi
    elif flat_fraction(_finish(img, detail, lo, mask), mask) >= flat_target:
        for _ in range(5):
            mid = 0.5 * (lo + hi)
            lo, hi = (
                (mid, hi) if flat_fraction(_finish(img, detail, mid, mask), mask) > flat_target else (lo, mid)
            )
        lo = 0.5 * (lo + hi)
    strength = lo if previous is None else 0.5 * (lo + previous)
    return _finish(img, detail, strength, mask), float(strength)


def flat_fraction(image: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Share of low-texture pixels of an ``H,W,3`` uint8 frame as ``tools/frame_stats.py`` counts them:
    gradient magnitude (Sobel / 8 of the grey image, resized to 320 px wide) below 0.01 inside the eroded
    field of view."""
    h, w = image.shape[:2]
    size = (320, max(1, round(h * 320 / w)))
    small = image if (w, h) == size else cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    gray = small.astype(np.float32).mean(2) / 255.0
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    m = np.ones(gray.shape, np.uint8)
    if mask is not None:
        m = cv2.resize(mask.astype(np.uint8) * 255, size, interpolation=cv2.INTER_NEAREST) > 127
        m = m.astype(np.uint8)
    inner = cv2.erode(m, np.ones((5, 5), np.uint8)) > 0
    return float((np.sqrt(gx**2 + gy**2)[inner] < 0.01).mean())


def _response(radiance, gain, vignette, gamma, noise_std, blur_sigma, rng, black_level) -> np.ndarray:
    """Gain, vignetting, optical blur, black level, gamma and noise: float display values ``H,W,3``."""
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
    return img


def _detail(img: np.ndarray, sharpen: float) -> np.ndarray | None:
    return img - cv2.GaussianBlur(img, (0, 0), 1.5) if sharpen > 0 else None


def _finish(
    img: np.ndarray, detail: np.ndarray | None, sharpen: float, mask: np.ndarray | None
) -> np.ndarray:
    if sharpen != 0 and detail is not None:
        img = img + np.float32(sharpen) * detail
    if mask is not None:
        img = img * mask[..., None]
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
