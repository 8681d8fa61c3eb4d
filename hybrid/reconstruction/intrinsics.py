"""Camera intrinsics of a sequence that has none: COLMAP self-calibration, or a documented prior when it fails.

The prior (:data:`PRIOR_HFOV_DEG`): the field of view's width (the mask's bounding box, or the frame) spans
80 degrees, square pixels, the principal point at the field of view's centre. Rigid sinus endoscopes and
laparoscopes see 70-90 degrees (the real sinus sequence in ``shared/``: 75 degrees across its round view); a
wrong focal length scales depth and bends the trajectory, so it is used with a warning and never silently.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator

import cv2
import numpy as np

from geometry.camera import resize_intrinsics
from geometry.sfm import SfmError, run_colmap
from hybrid.data.sequence import Sequence
from hybrid.errors import ReconstructionError

__all__ = [
    "estimate_intrinsics",
    "prior_intrinsics",
    "MEASURED_ACCURACY",
    "PLAUSIBLE_HFOV_DEG",
    "PRIOR_HFOV_DEG",
]

logger = logging.getLogger(__name__)


# What experiments/self_calibration.py measured (experiments/results/self_calibration.json), quoted with
# every estimate so that a user knows how far to trust it.
MEASURED_ACCURACY = (
    "on 4 realistic rendered test sequences (30 frames, 320x256) the focal length came within 7-18% of the "
    "truth on 3 and 19 times too long on the fourth, where only 5 frames registered (SIMPLE_PINHOLE; "
    "SIMPLE_RADIAL: 5-135%, one failure); on the real sinus frames, whose camera barely moves, it was 6.8 "
    "times too long"
)
PLAUSIBLE_HFOV_DEG = (45.0, 150.0)  # endoscopes see 70-140 degrees; outside this the estimate is suspect
MIN_REGISTERED_FRACTION = 0.5  # fewer registered frames: the estimate comes with a warning
PRIOR_HFOV_DEG = 80.0  # the fallback: the field of view's width spans this many degrees


def prior_intrinsics(seq: Sequence, hfov_deg: float = PRIOR_HFOV_DEG) -> np.ndarray:
    """K of the prior: the width of the field of view (the mask's bounding box, or the whole frame) spans
    ``hfov_deg`` degrees; square pixels; principal point at the centre of that box."""
    H, W = seq.size
    x0, y0, w, h = 0, 0, W, H
    if seq.mask is not None and seq.mask.any():
        ys, xs = np.nonzero(seq.mask)
        x0, y0, w, h = xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1
    f = (w / 2) / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, x0 + (w - 1) / 2], [0.0, f, y0 + (h - 1) / 2], [0.0, 0.0, 1.0]])


def estimate_intrinsics(
    seq: Sequence,
    work_dir: str | os.PathLike,
    camera_model: str = "SIMPLE_PINHOLE",
    max_frames: int = 60,
    max_size: int = 1024,
    num_threads: int = 2,
    seed: int = 0,
    fallback: bool = True,
) -> tuple[np.ndarray, dict]:
    """Estimate K by COLMAP self-calibration: SIFT, sequential matching and incremental mapping with the focal
    length (and the radial term of SIMPLE_RADIAL) refined by bundle adjustment; principal point fixed at the
    image centre. Returns K (3x3, pixels of ``seq``'s frames, pixel centres at integers) and a summary with
    how sure it is: the frames registered, the horizontal field of view and whether an endoscope could have
    it, and what the method measured on scenes with a known K (:data:`MEASURED_ACCURACY`).

    SIMPLE_PINHOLE is the default: on rendered, distortion-free frames SIMPLE_RADIAL traded the focal length
    against a spurious distortion (``experiments/self_calibration.py``).

    At most ``max_frames`` frames (evenly subsampled) go to COLMAP, shrunk so that their larger side is at
    most ``max_size`` (``geometry.sfm.run_colmap`` with ``K=None``). Only the pinhole part is used
    downstream; a large radial term is reported. Features on saturated pixels (specular highlights) and
    outside the mask are ignored.

    When COLMAP registers fewer than 3 frames, K is :func:`prior_intrinsics` and the summary says so
    (``method``, ``fallback`` True, ``warning`` with COLMAP's reason), unless ``fallback`` is False: then
    ReconstructionError.
    """
    n = len(seq)
    step = max(1, math.ceil(n / max_frames))
    indices = list(range(0, n, step))
    H, W = seq.size
    s = min(1.0, max_size / max(H, W))
    size = (max(8, round(W * s)), max(8, round(H * s)))  # (W, H) of the frames COLMAP sees

    def frames() -> Iterator[np.ndarray]:  # one frame in memory at a time
        for i in indices:
            im = seq.image(i)
            yield cv2.resize(im, size, interpolation=cv2.INTER_AREA) if s < 1.0 else im

    mask = None
    if seq.mask is not None:
        mask = cv2.resize(seq.mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)
    failure = (
        f"{seq.source or seq.name}: COLMAP self-calibration registered fewer than 3 of {len(indices)} frames "
        "(too little texture or camera motion)"
    )
    try:
        res = run_colmap(
            frames(),
            None,
            work_dir,
            image_names=[f"{i:06d}.png" for i in indices],
            mask=mask,
            num_threads=num_threads,
            max_num_features=4096,
            overlap=10,
            min_model_size=3,
            init_min_tri_angle=4.0,  # endoscopic motion is slow: small baselines
            seed=seed,
            camera_model=camera_model,
            mask_saturated=True,
        )
    except SfmError as e:
        return _fall_back(seq, f"{failure}: {e}", len(indices), fallback)
    if len(res.registered) < 3:
        return _fall_back(seq, failure, len(indices), fallback)
    K = resize_intrinsics(res.K, (size[1], size[0]), (H, W))
    hfov = math.degrees(2 * math.atan(W / (2 * K[0, 0])))
    lo, hi = PLAUSIBLE_HFOV_DEG
    info = {
        "method": f"COLMAP self-calibration ({camera_model}, focal refined by bundle adjustment)",
        "camera_params": [float(v) for v in res.camera_params],
        "registered": len(res.registered),
        "frames_used": len(indices),
        "colmap_size": list(size),
        "hfov_deg": hfov,
        "plausible": lo <= hfov <= hi,
        "accuracy": MEASURED_ACCURACY,
    }
    if not info["plausible"]:
        info["warning"] = (
            f"the estimated horizontal field of view, {hfov:.0f} degrees, is outside what endoscopes see "
            f"({lo:.0f}-{hi:.0f}): the estimate is probably wrong (too little camera motion?); provide "
            "intrinsics.txt"
        )
    elif len(res.registered) < MIN_REGISTERED_FRACTION * len(indices):
        info["warning"] = (
            f"COLMAP registered only {len(res.registered)} of {len(indices)} frames: the focal length rests on "
            "few views and may be far off (on a rendered sequence with 5 of 30 it was 19 times too long); "
            "provide intrinsics.txt"
        )
    elif camera_model == "SIMPLE_RADIAL" and abs(float(res.extra_params[0])) > 0.05:
        info["warning"] = (
            f"radial distortion k1 = {float(res.extra_params[0]):.3f} is large; the network assumes undistorted "
            "frames, so undistort them first for accurate geometry"
        )
    logger.info(
        "estimated K by %s: fx %.1f fy %.1f cx %.1f cy %.1f (%d frames registered)",
        info["method"],
        K[0, 0],
        K[1, 1],
        K[0, 2],
        K[1, 2],
        info["registered"],
    )
    return K, info


def _fall_back(seq: Sequence, why: str, frames_used: int, fallback: bool) -> tuple[np.ndarray, dict]:
    if not fallback:
        raise ReconstructionError(f"{why}; provide intrinsics.txt instead")
    K = prior_intrinsics(seq)
    W = seq.size[1]
    info = {
        "method": f"the field-of-view prior ({PRIOR_HFOV_DEG:.0f} degrees across the view; COLMAP failed)",
        "fallback": True,
        "registered": 0,
        "frames_used": frames_used,
        "hfov_deg": math.degrees(2 * math.atan(W / (2 * K[0, 0]))),
        "plausible": True,
        "accuracy": "a prior, not a measurement: depth scale and trajectory shape are only as right as it",
        "warning": f"{why}; intrinsics fall back to the field-of-view prior (the view's width spans "
        f"{PRIOR_HFOV_DEG:.0f} degrees, hybrid.reconstruction.intrinsics); provide intrinsics.txt for "
        "accurate geometry",
    }
    return K, info
