"""Speed of the DSO-style keypoint selector on 320x256 frames (CPU, or CUDA when asked and available).

Times ``select_keypoints`` (2000 points) on one frame, median over ``--runs`` runs after warm-up, with one
thread and with torch's default thread count; also a batch of 12 (the paper's batch size) per frame.
Frames: skimage's astronaut (textured) and, when ``shared/data/sinus-liu-seg13`` is there, a real sinus
endoscopy frame cropped to its field of view, with its mask (low texture: more cell-size iterations).

    python benchmarks/bench_keypoints.py [--runs 50] [--device cpu|cuda] [--out benchmarks/results/keypoints.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import skimage.data
import torch

from geometry.keypoints import select_keypoints

H, W = 256, 320
NUM_POINTS = 2000
REPO = Path(__file__).resolve().parents[1]
SINUS_DIRS = [REPO / "shared/data/sinus-liu-seg13", REPO.parent / "shared/data/sinus-liu-seg13"]


def astronaut_frame() -> tuple[torch.Tensor, None]:
    img = cv2.resize(skimage.data.astronaut(), (W, H), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0, None


def sinus_frame() -> tuple[torch.Tensor, torch.Tensor] | None:
    """First sinus frame cropped to the field of view's bounding box and resized, with its mask."""
    for folder in SINUS_DIRS:
        files = sorted(folder.glob("*.jpg")) if folder.is_dir() else []
        if files:
            break
    else:
        return None
    rgb = cv2.imread(str(files[0]))[:, :, ::-1]
    n, labels, stats, _ = cv2.connectedComponentsWithStats((rgb.max(2) > 15).astype(np.uint8))
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h = stats[k, :4]
    crop = cv2.resize(np.ascontiguousarray(rgb[y : y + h, x : x + w]), (W, H), interpolation=cv2.INTER_AREA)
    mask = cv2.resize((labels[y : y + h, x : x + w] == k).astype(np.uint8), (W, H), cv2.INTER_NEAREST)
    image = torch.from_numpy(crop.copy()).permute(2, 0, 1)[None].float() / 255.0
    return image, torch.from_numpy(mask).float()[None, None]


def time_ms(images: torch.Tensor, mask: torch.Tensor | None, runs: int) -> tuple[float, float]:
    """(median, min) milliseconds of one ``select_keypoints`` call, after 5 warm-up calls."""
    sync = torch.cuda.synchronize if images.is_cuda else (lambda: None)
    for _ in range(5):
        select_keypoints(images, NUM_POINTS, mask=mask)
    times = []
    for _ in range(runs):
        sync()
        t0 = time.perf_counter()
        select_keypoints(images, NUM_POINTS, mask=mask)
        sync()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times), 1e3 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks/results/keypoints.json")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("CUDA requested but not available")

    frames = {"astronaut": astronaut_frame()}
    sinus = sinus_frame()
    if sinus is not None:
        frames["sinus_fov_masked"] = sinus
    default_threads = torch.get_num_threads()
    thread_settings = sorted({1, default_threads}) if args.device == "cpu" else [default_threads]

    rows = []
    for name, (image, mask) in frames.items():
        image = image.to(args.device)
        mask = None if mask is None else mask.to(args.device)
        found = int(select_keypoints(image, NUM_POINTS, mask=mask)[1].sum())
        batch = image.expand(12, -1, -1, -1).contiguous()
        batch_mask = None if mask is None else mask.expand(12, -1, -1, -1).contiguous()
        for threads in thread_settings:
            torch.set_num_threads(threads)
            one_median, one_min = time_ms(image, mask, args.runs)
            twelve_median, _ = time_ms(batch, batch_mask, max(5, args.runs // 5))
            rows.append(
                {
                    "frame": name,
                    "height": H,
                    "width": W,
                    "num_points": NUM_POINTS,
                    "points_found": found,
                    "device": args.device,
                    "threads": threads,
                    "ms_per_frame_median": round(one_median, 3),
                    "ms_per_frame_min": round(one_min, 3),
                    "ms_per_frame_in_batch_of_12": round(twelve_median / 12, 3),
                }
            )
    torch.set_num_threads(default_threads)

    load = os.getloadavg()[0]  # timings on a shared machine depend on it
    print(f"select_keypoints, {W}x{H}, N={NUM_POINTS}, {args.runs} runs, 1-min load average {load:.2f}")
    header = ("frame", "device", "threads", "points", "median ms", "min ms", "ms/frame@B12")
    print("{:18s} {:6s} {:>7s} {:>6s} {:>9s} {:>7s} {:>12s}".format(*header))
    for r in rows:
        print(
            f"{r['frame']:18s} {r['device']:6s} {r['threads']:7d} {r['points_found']:6d} "
            f"{r['ms_per_frame_median']:9.2f} {r['ms_per_frame_min']:7.2f} "
            f"{r['ms_per_frame_in_batch_of_12']:12.2f}"
        )
    meta = {
        "torch": torch.__version__,
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "default_threads": default_threads,
        "load_average_1min": round(load, 2),
        "cuda_device": torch.cuda.get_device_name() if args.device == "cuda" else None,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report = {"benchmark": "keypoints", "meta": meta, "results": rows}
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
