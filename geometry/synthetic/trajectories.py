"""Camera trajectories: smooth paths with pauses along the lumen and over the tissue surface.

A speed profile alternates moving segments with pauses of exactly zero motion; the pose is a function of the
progress along the path, so pauses are exact. Lumen cameras travel along the centreline looking ahead;
surface cameras sweep over the tissue at a roughly constant height above its local mean.
"""

from __future__ import annotations

import math

import numpy as np

from .lumen import LumenScene
from .surface import SurfaceScene

__all__ = ["speed_profile", "lumen_trajectory", "surface_trajectory"]


def speed_profile(rng: np.random.Generator, frames: int, mean_speed: float) -> np.ndarray:
    """Per-frame progress ``frames`` (mm from frame i to i+1) with pauses: moving segments of 8-30 frames
    alternate with pauses of 6-12 frames, joined by cosine ramps of 2 frames, so every pause holds at least
    2 frames of exactly zero motion. The first pause starts within the first 16 frames."""
    period, phase = rng.uniform(15, 40), rng.uniform(0, 2 * np.pi)  # drawn first: prefixes stay stable
    moving = np.zeros(frames + 8)
    i, first = 0, True
    while i < moving.size:
        run = int(rng.integers(6, 14)) if first else int(rng.integers(8, 31))
        moving[i : i + run] = 1.0
        i += run + int(rng.integers(6, 13))
        first = False
    ramp = np.hanning(5)[1:-1]  # 3 taps: a pause of length L keeps L - 2 zero frames
    smooth = np.convolve(moving, ramp / ramp.sum(), mode="same")[:frames]
    smooth[smooth < 1e-9] = 0.0
    wobble = 1.0 + 0.25 * np.sin(2 * np.pi * np.arange(frames) / period + phase)
    return mean_speed * smooth * wobble


def _rotation_from_forward(forward: np.ndarray, up_hint: np.ndarray, roll: float) -> np.ndarray:
    """Camera-to-world rotation whose z axis is ``forward``, x = normalize(up_hint x z), then rolled about z."""
    z = forward / np.linalg.norm(forward)
    x = np.cross(up_hint, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    return np.stack([c * x + s * y, -s * x + c * y, z], 1)


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return (
        v * math.cos(angle) + np.cross(axis, v) * math.sin(angle) + axis * (axis @ v) * (1 - math.cos(angle))
    )


def _wave(rng: np.random.Generator, amplitude: float, lam_lo: float, lam_hi: float, terms: int = 2):
    """A smooth random function of path length u (mm): sum of sinusoids, peak amplitude <= ``amplitude``."""
    ks = 2 * np.pi / rng.uniform(lam_lo, lam_hi, terms)
    phases = rng.uniform(0, 2 * np.pi, terms)
    weights = rng.uniform(0.5, 1.0, terms)
    weights *= amplitude / weights.sum()
    return lambda u: float(np.sum(weights * np.sin(ks * u + phases)))


def lumen_trajectory(rng: np.random.Generator, scene: LumenScene, progress: np.ndarray) -> np.ndarray:
    """world_from_camera ``N,4,4`` for a camera travelling along the lumen's centreline (progress ``N`` in
    mm of z): small lateral offsets (<= 1.5 mm), looking at the centreline 30-50 mm ahead with yaw/pitch
    offsets of up to 18 degrees and a slow roll. The pose is a function of progress, so pauses are exact."""
    offset_x, offset_y = _wave(rng, 1.5, 40, 120), _wave(rng, 1.5, 40, 120)
    yaw, pitch = _wave(rng, math.radians(30), 60, 160), _wave(rng, math.radians(30), 60, 160)
    roll0, roll = rng.uniform(0, 2 * np.pi), _wave(rng, math.radians(30), 150, 400)
    look_ahead = rng.uniform(30.0, 50.0)
    poses = np.tile(np.eye(4), (len(progress), 1, 1))
    for i, u in enumerate(progress):
        z = float(u)
        centre = scene.centreline([z])[0].astype(np.float64)
        tangent = scene.tangent([z])[0].astype(np.float64)
        # Offsets in the plane across the tube.
        side = np.cross([0.0, 1.0, 0.0], tangent)
        side /= np.linalg.norm(side)
        up = np.cross(tangent, side)
        position = centre + offset_x(u) * side + offset_y(u) * up
        forward = scene.centreline([z + look_ahead])[0].astype(np.float64) - position
        forward = _rotate(_rotate(forward, up, yaw(u)), side, pitch(u))
        poses[i, :3, :3] = _rotation_from_forward(forward, np.array([0.0, 1.0, 0.0]), roll0 + roll(u))
        poses[i, :3, 3] = position
    return poses


def surface_trajectory(rng: np.random.Generator, scene: SurfaceScene, progress: np.ndarray) -> np.ndarray:
    """world_from_camera ``N,4,4`` for a camera sweeping over the tissue surface (progress ``N`` in mm of
    path): a gently curving path 38-74 mm above the local mean surface, tilted 8-28 degrees, with slow
    tilt, height and roll changes. The pose is a function of progress, so pauses are exact."""
    heading0 = rng.uniform(0, 2 * np.pi)
    heading = _wave(rng, math.radians(60), 80, 250)
    start = rng.uniform(0, 400, 2)
    # Height and tilt ranges keep the far image corner within ~150 mm: H cos(42) / cos(tilt + 42) <= 160.
    height0 = rng.uniform(50.0, 62.0)
    height = _wave(rng, 12.0, 60, 200)
    tilt0, tilt = rng.uniform(math.radians(14), math.radians(22)), _wave(rng, math.radians(6), 60, 200)
    tilt_dir = _wave(rng, math.radians(90), 100, 300)
    roll0, roll = rng.uniform(0, 2 * np.pi), _wave(rng, math.radians(25), 150, 400)
    # Integrate the path on a fine grid of path length, then read it at each frame's progress.
    u_max = float(np.max(progress)) if len(progress) else 0.0
    grid = np.arange(0.0, u_max + 0.5, 0.25)
    angles = np.array([heading0 + heading(u) for u in grid])
    steps = np.diff(grid, prepend=0.0)
    xs = start[0] + np.cumsum(steps * np.cos(angles))
    ys = start[1] + np.cumsum(steps * np.sin(angles))
    poses = np.tile(np.eye(4), (len(progress), 1, 1))
    x_f = np.interp(progress, grid, xs)
    y_f = np.interp(progress, grid, ys)
    mean_z = scene.mean_surface(x_f, y_f).astype(np.float64)
    for i, u in enumerate(progress):
        position = np.array([x_f[i], y_f[i], mean_z[i] - (height0 + height(u))])
        direction = heading0 + heading(u) + tilt_dir(u)
        t = tilt0 + tilt(u)
        forward = np.array(
            [math.sin(t) * math.cos(direction), math.sin(t) * math.sin(direction), math.cos(t)]
        )
        poses[i, :3, :3] = _rotation_from_forward(forward, np.array([0.0, 1.0, 0.0]), roll0 + roll(u))
        poses[i, :3, 3] = position
    return poses
