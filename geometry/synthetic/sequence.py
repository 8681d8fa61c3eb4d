"""Synthetic endoscopy sequences with ground truth, in memory: scene, trajectory, appearance and frames.

This module makes a *sequence* from the scenes, ray casting and shading of the package: smooth camera
trajectories with pauses, auto-exposure with per-frame flicker and per-seed appearance within the envelope
of real sinus endoscopy (``tools/frame_stats.py``). The sequence folder writer and the command line are
``hybrid.synth``.

Everything is deterministic for a seed: the scene, trajectory, appearance and per-frame flicker come from
independent child streams of ``numpy.random.SeedSequence(seed)`` and sensor noise from
``default_rng([seed, frame])``, so a shorter sequence is the prefix of a longer one with the same seed.

Ground truth: depth in mm is the camera-frame z of the visible surface (float32, 0 outside the field-of-view
mask); poses are world_from_camera; K is a pinhole for the image size. Warping frame t+1 into frame t with
them is exact up to interpolation, lighting and camera effects.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from .appearance import Appearance, sample_appearance
from .calibration import CALIBRATION_FRAMES, calibrate, draw_targets
from .lumen import make_lumen_scene
from .sensor import (
    circular_fov_mask,
    develop,
    develop_adaptive,
    motion_blur,
    motion_displacement,
    pinhole_intrinsics,
    vignetting_map,
)
from .shading import shade
from .surface import make_surface_scene
from .tracing import camera_rays, trace
from .trajectories import lumen_trajectory, speed_profile, surface_trajectory

__all__ = ["SCENES", "TEXTURES", "SyntheticSequence", "RenderedFrame", "iter_frames", "render_sequence"]

SCENES = ("lumen", "surface")
TEXTURES = ("endoscopic", "strong")


@dataclass
class SyntheticSequence:
    """In-memory rendered sequence.

    images ``N,H,W,3`` uint8 RGB; depths ``N,H,W`` float32 mm (camera z, 0 = no surface or outside the
    mask); world_from_camera ``N,4,4`` float64; K ``3,3`` float64 in pixels of the images; mask ``H,W``
    bool field of view or None; albedo ``N,H,W,3`` float32 surface reflectance (only when requested);
    gains ``N`` exposure gains; appearance the camera parameters used.
    """

    images: np.ndarray
    depths: np.ndarray
    world_from_camera: np.ndarray
    K: np.ndarray
    mask: np.ndarray | None
    albedo: np.ndarray | None
    gains: np.ndarray
    appearance: Appearance
    scene: str
    seed: int
    texture: str

    @property
    def poses(self) -> np.ndarray:
        """Alias of ``world_from_camera``."""
        return self.world_from_camera

    def __len__(self) -> int:
        return len(self.images)


@dataclass
class RenderedFrame:
    """One frame from :func:`iter_frames`: RGB uint8 ``H,W,3``, depth ``H,W`` mm, ``4,4`` world_from_camera,
    linear albedo ``H,W,3`` and the exposure gain."""

    image: np.ndarray
    depth: np.ndarray
    world_from_camera: np.ndarray
    albedo: np.ndarray
    gain: float


def _check_args(scene: str, frames: int, size: tuple[int, int], texture: str) -> None:
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
    if texture not in TEXTURES:
        raise ValueError(f"texture must be one of {TEXTURES}, got {texture!r}")
    if int(frames) < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if len(size) != 2 or min(size) < 8 or max(size) > 4096:
        raise ValueError(f"size must be (width, height) with each in [8, 4096], got {size}")


def _plan(scene_name: str, frames: int, seed: int, texture: str, appearance: Appearance | None, **overrides):
    """Scene, poses, appearance and flicker factors of a sequence (all from the seed)."""
    # The family is part of the entropy, so lumen and surface sequences of one seed differ in every respect.
    family = SCENES.index(scene_name)
    scene_ss, traj_ss, look_ss, flicker_ss, target_ss = np.random.SeedSequence([seed, family]).spawn(5)
    speed_ss, path_ss = traj_ss.spawn(2)  # the speed profile draws more numbers for longer sequences
    speed_rng, traj_rng = np.random.default_rng(speed_ss), np.random.default_rng(path_ss)
    mean_speed = speed_rng.uniform(1.0, 2.4) if scene_name == "lumen" else speed_rng.uniform(1.0, 2.6)
    # Poses beyond the last frame: frame 0's motion blur reads the motion toward frame 1 and the camera's
    # calibration the first CALIBRATION_FRAMES poses (a shorter sequence stays the prefix of a longer one,
    # as the speed profile is).
    steps = speed_profile(speed_rng, max(frames, CALIBRATION_FRAMES) + 1, mean_speed)
    progress = np.concatenate([[0.0], np.cumsum(steps)[:-1]])
    if scene_name == "lumen":
        # The tube must reach ~200 mm beyond the last camera; rounded so nearby lengths share a scene.
        z_hi = 400.0 + 200.0 * math.ceil(max(progress[-1] + 250.0 - 400.0, 0.0) / 200.0)
        scene = make_lumen_scene(np.random.default_rng(scene_ss), z_range=(-60.0, z_hi), texture=texture)
        poses = lumen_trajectory(traj_rng, scene, progress)
    else:
        scene = make_surface_scene(np.random.default_rng(scene_ss), texture=texture)
        poses = surface_trajectory(traj_rng, scene, progress)
    look = (
        appearance
        if appearance is not None
        else sample_appearance(np.random.default_rng(look_ss), scene_name)
    )
    look = replace(look, **overrides) if overrides else look
    targets = None if appearance is not None else draw_targets(np.random.default_rng(target_ss))
    # Flicker: half frame-to-frame jitter, half slow hunting (AR(1), 0.8), scaled to the requested std.
    frng = np.random.default_rng(flicker_ss)
    n_flicker = max(frames, CALIBRATION_FRAMES)  # the calibration's preview reads them too
    jitter, slow = np.zeros(n_flicker), np.zeros(n_flicker)
    for i in range(n_flicker):  # frame by frame, so a shorter sequence gets the same first factors
        jitter[i] = frng.standard_normal()
        slow[i] = (0.8 * slow[i - 1] if i else 0.0) + 0.6 * frng.standard_normal()
    flick = (jitter + slow) / math.sqrt(2.0)
    flick = np.clip(flick, -2.5, 2.5) * look.flicker
    return scene, poses, look, 1.0 + flick, targets


def iter_frames(
    scene: str = "lumen",
    frames: int = 30,
    size: tuple[int, int] = (320, 256),
    seed: int = 0,
    texture: str = "endoscopic",
    hfov_deg: float = 72.0,
    fov_mask: bool = False,
    appearance: Appearance | None = None,
    **appearance_overrides,
) -> tuple[np.ndarray, np.ndarray | None, Appearance, Iterator[RenderedFrame]]:
    """K, mask, appearance and an iterator over rendered frames (image, depth, pose, albedo, gain).

    ``appearance_overrides`` replace fields of the sampled :class:`Appearance` (e.g. ``flicker=0``).
    """
    _check_args(scene, frames, size, texture)
    width, height = int(size[0]), int(size[1])
    sc, poses, look, flicker, targets = _plan(
        scene, int(frames), int(seed), texture, appearance, **appearance_overrides
    )
    if targets is not None:  # sampled appearance: the camera adapts to the scene (calibration.py)
        fixed = tuple(appearance_overrides)
        look = calibrate(sc, poses, size, hfov_deg, fov_mask, look, targets, fixed, flicker)
    K = pinhole_intrinsics(width, height, hfov_deg)
    mask = circular_fov_mask(width, height) if fov_mask else None
    rays = camera_rays(K, width, height)
    vignette = vignetting_map(width, height, look.vignetting, K, look.light_cone)
    # Auto-exposure meters a coarse subsample of pixels: the gain must not depend on noise.
    meter = np.zeros((height, width), bool)
    meter[::4, ::4] = True
    if mask is not None:
        meter &= mask
    state = {"reference": None, "sharpen": None}
    adaptive = targets is not None and "sharpen" not in appearance_overrides

    def frames_iter() -> Iterator[RenderedFrame]:
        for i in range(int(frames)):
            T = poses[i]
            hits = trace(sc, K, T, width, height, rays, pixel_mask=mask, shadowing=look.shadowing)
            radiance = shade(
                hits, wrap=look.wrap, specular=look.specular, shininess=look.shininess, sheen=look.sheen
            )
            if look.red_balance != 1.0:
                radiance[..., 0] *= np.float32(look.red_balance)
            metered = radiance[meter]
            lum = (0.3 * metered[:, 0] + 0.59 * metered[:, 1] + 0.11 * metered[:, 2]) * vignette[meter]
            # Display brightness scales as gain^(1/gamma): find the gain that meets the set-point, blend it
            # with frame 0's in log space (partial auto-exposure), then apply the flicker.
            current = float(np.mean(np.clip(lum, 0, None) ** (1.0 / look.gamma))) + 1e-6
            target_gain = (look.brightness / current) ** look.gamma
            if state["reference"] is None:
                state["reference"] = target_gain
            gain = (
                math.exp(
                    look.auto_exposure * math.log(target_gain)
                    + (1 - look.auto_exposure) * math.log(state["reference"])
                )
                * flicker[i] ** look.gamma
            )
            depth = hits.depth_map()
            # Motion blur along the image motion since the previous frame (frame 0: the motion toward
            # frame 1, reversed); pauses stay sharp. Capped at 1.2% of the width.
            # ``earlier_from_camera`` for frame 0 is the inverse of its motion to frame 1: inv(T0) T1.
            earlier_from_camera = np.linalg.inv(poses[i - 1]) @ T if i else np.linalg.inv(T) @ poses[1]
            if look.motion_blur > 0:
                shift = motion_displacement(depth, K, earlier_from_camera, rays)
                radiance = motion_blur(radiance, shift, look.motion_blur, 0.012 * width)

            args = (radiance, gain, vignette, look.gamma, look.noise_std, look.blur_sigma)
            args += (np.random.default_rng([int(seed), i]), mask, look.black_level)
            if adaptive:
                # Adaptive edge enhancement toward the sequence's target flat share (calibration.py).
                image, state["sharpen"] = develop_adaptive(*args, targets["flat"], state["sharpen"])
            else:
                image = develop(*args, look.sharpen)
            albedo = hits.albedo_map()
            if mask is not None:
                depth = np.where(mask, depth, 0.0).astype(np.float32)
                albedo = albedo * mask[..., None]
            yield RenderedFrame(image, depth, T, albedo, gain)

    return K, mask, look, frames_iter()


def render_sequence(
    scene: str = "lumen",
    frames: int = 30,
    size: tuple[int, int] = (320, 256),
    seed: int = 0,
    texture: str = "endoscopic",
    hfov_deg: float = 72.0,
    fov_mask: bool = False,
    return_albedo: bool = False,
    progress: Callable[[Iterator[RenderedFrame]], Iterable[RenderedFrame]] | None = None,
    appearance: Appearance | None = None,
    **appearance_overrides,
) -> SyntheticSequence:
    """Render a sequence in memory (see :class:`SyntheticSequence`); ``size`` is (width, height).

    ``appearance`` replaces the per-seed camera parameters; keyword overrides change single fields
    (``flicker=0, noise_std=0`` give brightness changes from lighting alone). ``progress`` wraps the frame
    iterator, e.g. ``lambda it: tqdm(it, total=frames)`` for a progress bar (the package itself imports
    numpy and OpenCV only).
    """
    K, mask, look, it = iter_frames(
        scene, frames, size, seed, texture, hfov_deg, fov_mask, appearance, **appearance_overrides
    )
    out = list(it if progress is None else progress(it))
    return SyntheticSequence(
        images=np.stack([f.image for f in out]),
        depths=np.stack([f.depth for f in out]),
        world_from_camera=np.stack([f.world_from_camera for f in out]),
        K=K,
        mask=mask,
        albedo=np.stack([f.albedo for f in out]) if return_albedo else None,
        gains=np.array([f.gain for f in out]),
        appearance=look,
        scene=scene,
        seed=int(seed),
        texture=texture,
    )
