"""Synthetic sequences (``geometry.synthetic``) written as plain sequence folders with their ground truth."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from geometry.synthetic import Appearance, iter_frames
from hybrid.data.writer import SequenceWriter

__all__ = ["generate_sequence"]


def generate_sequence(
    out_dir: str | Path,
    scene: str = "lumen",
    frames: int = 30,
    size: tuple[int, int] = (320, 256),
    seed: int = 0,
    texture: str = "endoscopic",
    hfov_deg: float = 72.0,
    fov_mask: bool = False,
    overwrite: bool = False,
    progress: bool = False,
    appearance: Appearance | None = None,
    **appearance_overrides,
) -> dict:
    """Render a sequence frame by frame into a plain sequence folder (images/, depth/*.npy, poses.txt,
    intrinsics.txt, mask.png with ``fov_mask``), written atomically. Returns a summary dict."""
    K, mask, look, it = iter_frames(
        scene, frames, size, seed, texture, hfov_deg, fov_mask, appearance, **appearance_overrides
    )
    depth_lo, depth_hi, means = np.inf, 0.0, []
    start = time.perf_counter()
    # the writer checks the output folder first, before a progress bar or a rendered frame
    with SequenceWriter(out_dir, K, mask=mask, overwrite=overwrite, written_by="hybrid.synth") as writer:
        if progress:
            from tqdm import tqdm

            it = tqdm(it, total=frames, desc=f"render {scene}", unit="frame")
        for f in it:
            writer.add(f.image, depth_mm=f.depth, world_from_camera=f.world_from_camera)
            valid = f.depth > 0
            if valid.any():
                depth_lo = min(depth_lo, float(f.depth[valid].min()))
                depth_hi = max(depth_hi, float(f.depth[valid].max()))
            means.append(float((f.image if mask is None else f.image[mask]).mean()) / 255.0)
    seconds = time.perf_counter() - start
    return {
        "path": str(out_dir),
        "scene": scene,
        "frames": int(frames),
        "size": (int(size[0]), int(size[1])),
        "seed": int(seed),
        "texture": texture,
        "depth_mm": (depth_lo, depth_hi),
        "mean_brightness": float(np.mean(means)),  # inside the field-of-view mask
        "seconds": seconds,
        "appearance": look,
    }
