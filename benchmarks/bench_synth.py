"""Synthetic endoscopy generator speed: frames per second at 320x256 for each scene family.

For each scene (lumen, surface) and seed, ``geometry.synthetic.iter_frames`` builds the scene, trajectory and
appearance once (the "setup": procedural texture and geometry tables), then renders frames one by one; every
frame is traced, shaded and developed exactly as ``python -m hybrid.synth`` does (only the PNG writing is left
out). Reported per scene: the median per-frame wall time and this process's CPU time over all rendered frames
of all seeds, the frames per second they give, the median setup time, and the end-to-end rate of a 30-frame
sequence (setup included). On a shared machine the CPU time is the steadier number.

The threads are whatever the environment sets (OMP_NUM_THREADS and friends untouched); the JSON records them.

    python benchmarks/bench_synth.py                 # table on stdout, JSON in benchmarks/results/synth.json
    python benchmarks/bench_synth.py --frames 10 --seeds 0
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

from geometry.synthetic import SCENES, iter_frames

RESULTS = Path(__file__).resolve().parent / "results" / "synth.json"
TARGET_FPS = 5.0


def bench_scene(scene: str, size: tuple[int, int], frames: int, seeds: list[int]) -> dict:
    wall, cpu, setup = [], [], []
    for seed in seeds:
        t0 = time.perf_counter()
        _, _, _, it = iter_frames(scene, frames + 1, size, seed)
        first = next(it)  # the first frame also pays for lazy set-up (cone blocks, caches)
        setup.append(time.perf_counter() - t0)
        assert first.image.shape == (size[1], size[0], 3)
        for _ in range(frames):
            w0, c0 = time.perf_counter(), time.process_time()
            next(it)
            wall.append(time.perf_counter() - w0)
            cpu.append(time.process_time() - c0)
    frame_wall, frame_cpu = statistics.median(wall), statistics.median(cpu)
    setup_s = statistics.median(setup)
    return {
        "scene": scene,
        "size": list(size),
        "frames_timed": len(wall),
        "seeds": seeds,
        "frame_wall_s_median": frame_wall,
        "frame_wall_s_p90": float(np.percentile(wall, 90)),
        "frame_cpu_s_median": frame_cpu,
        "fps_wall": 1.0 / frame_wall,
        "fps_cpu": 1.0 / frame_cpu,
        "setup_s_median": setup_s,
        "fps_30_frames_with_setup": 30.0 / (setup_s + 29 * frame_wall),
        "meets_target": 1.0 / frame_wall >= TARGET_FPS,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="320x256", help="WIDTHxHEIGHT (default 320x256)")
    p.add_argument("--frames", type=int, default=20, help="timed frames per seed (default 20)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds (default 0 1 2)")
    p.add_argument("--out", type=Path, default=RESULTS, help=f"JSON output (default {RESULTS})")
    args = p.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    rows = [bench_scene(scene, (w, h), args.frames, args.seeds) for scene in SCENES]

    print(
        f"synthetic generator, {w}x{h}, {args.frames} frames x seeds {args.seeds} (target {TARGET_FPS:g} fps)"
    )
    print(
        f"{'scene':<8} {'ms/frame':>9} {'p90':>7} {'cpu ms':>7} {'fps':>6} {'fps cpu':>8} {'setup s':>8} {'30-frame fps':>13}"
    )
    for r in rows:
        print(
            f"{r['scene']:<8} {1e3 * r['frame_wall_s_median']:9.1f} {1e3 * r['frame_wall_s_p90']:7.1f} "
            f"{1e3 * r['frame_cpu_s_median']:7.1f} {r['fps_wall']:6.1f} {r['fps_cpu']:8.1f} "
            f"{r['setup_s_median']:8.2f} {r['fps_30_frames_with_setup']:13.1f}"
        )
    env = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    result = {
        "benchmark": "synth",
        "results": rows,
        "environment": {
            **env,
            "cv2_threads": cv2.getNumThreads(),
            "cpu_count": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0],
            "python": platform.python_version(),
            "numpy": np.__version__,
            "machine": platform.machine(),
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
