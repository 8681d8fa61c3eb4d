"""Camera intrinsics of a sequence that has none: COLMAP self-calibration."""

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

__all__ = ["estimate_intrinsics"]

logger = logging.getLogger(__name__)


def estimate_intrinsics(
    seq: Sequence,
    work_dir: str | os.PathLike,
    camera_model: str = "SIMPLE_RADIAL",
    max_frames: int = 60,
    max_size: int = 1024,
    num_threads: int = 2,
    seed: int = 0,
) -> tuple[np.ndarray, dict]:
    """Estimate K by COLMAP self-calibration: SIFT, sequential matching and incremental mapping with the focal
    length (and the radial term of SIMPLE_RADIAL) refined by bundle adjustment; principal point fixed at the
    image centre. Returns K (3x3, pixels of ``seq``'s frames, pixel centres at integers) and a summary.

    At most ``max_frames`` frames (evenly subsampled) go to COLMAP, shrunk so that their larger side is at
    most ``max_size`` (``geometry.sfm.run_colmap`` with ``K=None``). Only the pinhole part is used
    downstream; a large radial term is reported. Raises ReconstructionError when COLMAP cannot register at
    least 3 frames.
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
        "(too little texture or camera motion); provide intrinsics.txt instead"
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
        )
    except SfmError as e:
        raise ReconstructionError(failure) from e
    if len(res.registered) < 3:
        raise ReconstructionError(failure)
    K = resize_intrinsics(res.K, (size[1], size[0]), (H, W))
    info = {
        "method": f"COLMAP self-calibration ({camera_model}, focal refined by bundle adjustment)",
        "camera_params": [float(v) for v in res.camera_params],
        "registered": len(res.registered),
        "frames_used": len(indices),
        "colmap_size": list(size),
    }
    if camera_model == "SIMPLE_RADIAL" and abs(float(res.extra_params[0])) > 0.05:
        info["warning"] = (
            f"radial distortion k1 = {float(res.extra_params[0]):.3f} is large; the network assumes undistorted "
            "frames, so undistort them first for accurate geometry"
        )
        logger.warning(info["warning"])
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
