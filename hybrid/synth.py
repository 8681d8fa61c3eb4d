"""Synthetic endoscopy sequences with ground truth: ``python -m hybrid.synth OUT --scene lumen ...``.

Scenes, ray casting and shading live in :mod:`geometry.render`; this module adds what makes a *sequence*:
smooth camera trajectories with pauses, auto-exposure with per-frame flicker, per-seed appearance within
the envelope of real sinus endoscopy (``tools/frame_stats.py``), and the plain sequence folder writer.

Everything is deterministic for a seed: the scene, trajectory, appearance and per-frame flicker come from
independent child streams of ``numpy.random.SeedSequence(seed)`` and sensor noise from
``default_rng([seed, frame])``, so a shorter sequence is the prefix of a longer one with the same seed.

Ground truth: depth in mm is the camera-frame z of the visible surface (float32, 0 outside the field-of-view
mask); poses are world_from_camera; K is a pinhole for the image size. Warping frame t+1 into frame t with
them is exact up to interpolation, lighting and camera effects.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from geometry.render import (
    LumenScene,
    SurfaceScene,
    camera_rays,
    circular_fov_mask,
    develop,
    make_lumen_scene,
    make_surface_scene,
    pinhole_intrinsics,
    shade,
    trace,
    vignetting_map,
)

__all__ = [
    "SCENES",
    "TEXTURES",
    "Appearance",
    "SyntheticSequence",
    "sample_appearance",
    "speed_profile",
    "lumen_trajectory",
    "surface_trajectory",
    "RenderedFrame",
    "iter_frames",
    "render_sequence",
    "generate_sequence",
    "main",
]

log = logging.getLogger(__name__)

SCENES = ("lumen", "surface")
TEXTURES = ("endoscopic", "strong")


# ----------------------------------------------------------------------------------------------------------
# Appearance
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Appearance:
    """Camera and light parameters of one sequence (see :func:`geometry.render.shade` and ``develop``).

    flicker: relative std of the per-frame exposure gain in display units (exposure hunting; half
        frame-to-frame jitter, half a slow AR(1) drift).
    brightness: auto-exposure set-point, mean display value of the frame.
    auto_exposure: 0 = fixed exposure (that of frame 0), 1 = every frame driven to the set-point.
    vignetting, light_cone: lens vignetting strength and the light guide's falloff exponent (cos^k of the
        angle to the optical axis), see ``geometry.render.vignetting_map``.
    gamma, black_level, noise_std, blur_sigma: the camera response (``geometry.render.develop``).
    specular, shininess, sheen, wrap: the glint, its exponent, the broad wet sheen and the Lambert wrap
        (``geometry.render.shade``).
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


# ----------------------------------------------------------------------------------------------------------
# Trajectories
# ----------------------------------------------------------------------------------------------------------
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
    yaw, pitch = _wave(rng, math.radians(18), 60, 160), _wave(rng, math.radians(18), 60, 160)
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


# ----------------------------------------------------------------------------------------------------------
# Sequences
# ----------------------------------------------------------------------------------------------------------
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
    scene_ss, traj_ss, look_ss, flicker_ss = np.random.SeedSequence([seed, family]).spawn(4)
    speed_ss, path_ss = traj_ss.spawn(2)  # the speed profile draws more numbers for longer sequences
    speed_rng, traj_rng = np.random.default_rng(speed_ss), np.random.default_rng(path_ss)
    mean_speed = speed_rng.uniform(1.0, 2.4) if scene_name == "lumen" else speed_rng.uniform(1.0, 2.6)
    steps = speed_profile(speed_rng, frames, mean_speed)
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
    # Flicker: half frame-to-frame jitter, half slow hunting (AR(1), 0.8), scaled to the requested std.
    frng = np.random.default_rng(flicker_ss)
    jitter, slow = np.zeros(frames), np.zeros(frames)
    for i in range(frames):  # frame by frame, so a shorter sequence gets the same first factors
        jitter[i] = frng.standard_normal()
        slow[i] = (0.8 * slow[i - 1] if i else 0.0) + 0.6 * frng.standard_normal()
    flick = (jitter + slow) / math.sqrt(2.0)
    flick = np.clip(flick, -2.5, 2.5) * look.flicker
    return scene, poses, look, 1.0 + flick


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
    sc, poses, look, flicker = _plan(
        scene, int(frames), int(seed), texture, appearance, **appearance_overrides
    )
    K = pinhole_intrinsics(width, height, hfov_deg)
    mask = circular_fov_mask(width, height) if fov_mask else None
    rays = camera_rays(K, width, height)
    vignette = vignetting_map(width, height, look.vignetting, K, look.light_cone)
    # Auto-exposure meters a coarse subsample of pixels: the gain must not depend on noise.
    meter = np.zeros((height, width), bool)
    meter[::4, ::4] = True
    if mask is not None:
        meter &= mask
    state = {"reference": None}

    def frames_iter() -> Iterator[RenderedFrame]:
        for i, T in enumerate(poses):
            hits = trace(sc, K, T, width, height, rays, pixel_mask=mask)
            radiance = shade(
                hits, wrap=look.wrap, specular=look.specular, shininess=look.shininess, sheen=look.sheen
            )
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
            image = develop(
                radiance,
                gain,
                vignette,
                look.gamma,
                look.noise_std,
                look.blur_sigma,
                np.random.default_rng([int(seed), i]),
                mask,
                look.black_level,
            )
            depth = hits.depth_map()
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
    progress: bool = False,
    appearance: Appearance | None = None,
    **appearance_overrides,
) -> SyntheticSequence:
    """Render a sequence in memory (see :class:`SyntheticSequence`); ``size`` is (width, height).

    ``appearance`` replaces the per-seed camera parameters; keyword overrides change single fields
    (``flicker=0, noise_std=0`` give brightness changes from lighting alone).
    """
    K, mask, look, it = iter_frames(
        scene, frames, size, seed, texture, hfov_deg, fov_mask, appearance, **appearance_overrides
    )
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=frames, desc=f"render {scene}", unit="frame")
    out = list(it)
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
    from hybrid.data.sequence import SequenceWriter

    K, mask, look, it = iter_frames(
        scene, frames, size, seed, texture, hfov_deg, fov_mask, appearance, **appearance_overrides
    )
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=frames, desc=f"render {scene}", unit="frame")
    depth_lo, depth_hi, means = np.inf, 0.0, []
    start = time.perf_counter()
    with SequenceWriter(out_dir, K, mask=mask, overwrite=overwrite) as writer:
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


# ----------------------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------------------
def _parse_size(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"size must look like WIDTHxHEIGHT (e.g. 320x256), got {text!r}")
    w, h = int(parts[0]), int(parts[1])
    if not (8 <= w <= 4096 and 8 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"width and height must be in [8, 4096], got {w}x{h}")
    return w, h


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.synth",
        description="Render a synthetic endoscopy sequence with depth, poses and intrinsics into a plain "
        "sequence folder.",
    )
    p.add_argument("out", type=Path, help="output folder (must not exist or be empty, unless --overwrite)")
    p.add_argument(
        "--scene", choices=SCENES, default="lumen", help="lumen (colon-like tube) or surface (tissue)"
    )
    p.add_argument("--frames", type=int, default=30, help="number of frames (default 30)")
    p.add_argument("--size", type=_parse_size, default=(320, 256), help="WIDTHxHEIGHT (default 320x256)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--texture",
        choices=TEXTURES,
        default="endoscopic",
        help="endoscopic (low contrast, default) or strong (high contrast, for SIFT / COLMAP)",
    )
    p.add_argument(
        "--hfov", type=float, default=72.0, help="horizontal field of view in degrees (default 72)"
    )
    p.add_argument("--fov-mask", action="store_true", help="black circular border, written as mask.png")
    p.add_argument("--no-flicker", action="store_true", help="constant exposure gain noise (flicker 0)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error(f"--frames must be >= 1, got {args.frames}")
    if not 10.0 <= args.hfov <= 170.0:
        parser.error(f"--hfov must be in [10, 170] degrees, got {args.hfov}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"{args.out} exists and is not a folder")
    if args.out.is_dir() and any(args.out.iterdir()) and not args.overwrite:
        parser.error(f"{args.out} exists and is not empty (use --overwrite to replace it)")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from hybrid.data.sequence import exit_on_sequence_error

    overrides = {"flicker": 0.0} if args.no_flicker else {}
    with exit_on_sequence_error():
        summary = generate_sequence(
            args.out,
            scene=args.scene,
            frames=args.frames,
            size=args.size,
            seed=args.seed,
            texture=args.texture,
            hfov_deg=args.hfov,
            fov_mask=args.fov_mask,
            overwrite=args.overwrite,
            progress=not args.quiet,
            **overrides,
        )
    lo, hi = summary["depth_mm"]
    print(f"wrote {summary['path']}")
    print(
        f"{summary['scene']} seed {summary['seed']}: {summary['frames']} frames {args.size[0]}x{args.size[1]}, "
        f"texture {summary['texture']}, depth {lo:.1f}-{hi:.1f} mm, mean brightness "
        f"{summary['mean_brightness']:.2f}, {summary['frames'] / summary['seconds']:.1f} frames/s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
