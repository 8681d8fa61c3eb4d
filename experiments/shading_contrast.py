"""How much image brightness falls with distance to the camera: the real sinus sequence against the renders.

Under the endoscope's own light, display brightness ``grey = (albedo cos / r^2)^(1/gamma)``, so within a
frame ``log grey`` falls with ``log r`` at the slope ``-2 / gamma``: the effective gamma ``-2 / slope`` is how
much depth contrast the shading asks for (the illumination-decline term, ``learning.losses``, assumes
``loss.illumination_gamma``). The camera's tone curve, its black level, vignetting and shadows in crevices
move it. Measured at points with known depth: the real sequence's SfM points (``hybrid.data.sinus``), the
renders' DSO keypoints with their true depth; grey is smoothed (Gaussian of ``W / 320``) to average the
texture, and points that are dark, clipped or on a highlight do not count. The fit pools frames with a free
constant for each (``log grey`` and ``log r`` centred in each frame); the cos term is left out on both
sides alike (no normals at SfM points).

    python -m experiments.shading_contrast [--size 256x192] [--frames 20] [--sinus DIR]
        [--appearance FIELD=VALUE ...] [--out experiments/results/shading_contrast.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from experiments.common import (
    add_appearance_argument,
    add_output_argument,
    appearance_overrides,
    frames_tensor,
    held_out_sequences,
)
from geometry.keypoints import select_keypoints
from geometry.photometric import specular_mask
from hybrid.cli import size_argument
from hybrid.data.sinus import read_sinus
from hybrid.io import write_json

SINUS = Path(__file__).resolve().parents[2] / "shared" / "data" / "sinus-liu-seg13"
DARK, CLIPPED = 0.04, 0.99


def smoothed_grey(image: np.ndarray) -> np.ndarray:
    """``H,W,3`` uint8 -> ``H,W`` float mean of the channels in [0, 1], Gaussian-smoothed by ``W / 320``."""
    grey = image.astype(np.float32).mean(-1) / 255
    return cv2.GaussianBlur(grey, (0, 0), max(image.shape[1] / 320, 0.5))


def frame_samples(image: np.ndarray, K: np.ndarray, xy: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, ...]:
    """``log grey`` and ``log r`` (r: distance to the camera) at pixels ``xy`` ``M,2`` of depth ``z`` ``M``,
    for the points that count (inside the frame, lit, unclipped, off highlights)."""
    H, W = image.shape[:2]
    ix, iy = np.round(xy[:, 0]).astype(int), np.round(xy[:, 1]).astype(int)
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H) & (z > 0)
    ix, iy, x, zz = ix[inside], iy[inside], xy[inside], z[inside]
    grey = smoothed_grey(image)[iy, ix]
    frame = frames_tensor(image[None])
    highlight = specular_mask(frame, 0.9)[0, 0].numpy()[iy, ix]
    clipped = image[iy, ix].max(-1) >= 255 * CLIPPED
    ok = (grey > DARK) & ~clipped & ~highlight
    rays = np.stack([(x[:, 0] - K[0, 2]) / K[0, 0], (x[:, 1] - K[1, 2]) / K[1, 1]], -1)
    r = zz * np.sqrt(1 + (rays**2).sum(-1))
    return np.log(grey[ok]), np.log(r[ok])


def fit(samples: list[tuple[np.ndarray, np.ndarray]], min_points: int = 10) -> dict:
    """Pooled slope of ``log grey`` on ``log r`` with a constant per frame, its effective gamma, the share
    of the brightness variance the distance explains, and the spread of the per-frame slopes."""
    xs, ys, per_frame = [], [], []
    for log_grey, log_r in samples:
        if len(log_r) < min_points:
            continue
        x, y = log_r - log_r.mean(), log_grey - log_grey.mean()
        xs.append(x)
        ys.append(y)
        per_frame.append(float((x * y).sum() / max((x * x).sum(), 1e-12)))
    if not xs:
        raise ValueError(f"no frame has {min_points} usable points")
    x, y = np.concatenate(xs), np.concatenate(ys)
    slope = float((x * y).sum() / (x * x).sum())
    explained = float(1 - ((y - slope * x) ** 2).sum() / (y * y).sum())
    return {
        "slope": slope,
        "effective_gamma": float(-2 / slope) if slope < 0 else float("inf"),
        "explained_variance": explained,
        "per_frame_slope_quartiles": [float(q) for q in np.percentile(per_frame, [25, 50, 75])],
        "log_r_std": float(x.std()),
        "frames": len(xs),
        "points": int(len(x)),
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=size_argument(), default=(256, 192), help="WxH of the renders")
    p.add_argument("--frames", type=int, default=20, help="frames of each held-out render")
    p.add_argument("--keypoints", type=int, default=384, help="DSO keypoints per rendered frame")
    p.add_argument("--sinus", type=Path, default=SINUS, help="a sinus SfM folder (skipped when absent)")
    add_appearance_argument(p)
    add_output_argument(p, "shading_contrast")
    args = p.parse_args(argv)
    overrides = appearance_overrides(p, args.appearance)
    torch.set_num_threads(args.threads)
    rows = {}
    if args.sinus.is_dir():
        sinus = read_sinus(args.sinus)
        real, obs = sinus.sequence, sinus.observations()
        K = real.require_K()
        samples = [
            frame_samples(real.image(i), K, obs.xy[obs.frame == i], obs.z[obs.frame == i])
            for i in range(len(real))
        ]
        rows[f"real: {args.sinus.name} (SfM points)"] = fit(samples)
    for seq in held_out_sequences(tuple(args.size), args.frames, **overrides):
        kp, kv = select_keypoints(frames_tensor(seq.images), args.keypoints, seed=0)
        samples = []
        for i, image in enumerate(seq.images):
            xy = kp[i][kv[i]].numpy()
            ix, iy = np.round(xy[:, 0]).astype(int), np.round(xy[:, 1]).astype(int)
            samples.append(frame_samples(image, seq.K, xy, seq.depths[i][iy, ix]))
        rows[f"rendered: {seq.scene}-{seq.seed} (keypoints)"] = fit(samples)
    for name, r in rows.items():
        q = r["per_frame_slope_quartiles"]
        print(
            f"{name:40s} slope {r['slope']:+.3f} (frames {q[0]:+.2f} / {q[1]:+.2f} / {q[2]:+.2f}), "
            f"effective gamma {r['effective_gamma']:.2f}, explained {100 * r['explained_variance']:4.1f}%, "
            f"log r std {r['log_r_std']:.3f}"
        )
    report = {"size": list(args.size), "frames": args.frames, "appearance": overrides, "sequences": rows}
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
