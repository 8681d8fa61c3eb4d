"""Cost-volume build on the CPU: the warp-all-planes reference vs the chunked build.

Times ``learning.cost_volume.build_cost_volume_reference`` and ``build_cost_volume`` (default cache-sized
steps, and fixed chunk sizes) side by side in one process, interleaved repeat by repeat, at the inference size
(1/4 of 320x256 = 80x64, C = 64, D = 96, batch 1) for V = 1, 2, 5 lookup frames, and forward + backward
(training: gradient into the target features) for V = 2. Speed-up = the reference's median / the variant's
median from the same run. Wall-clock and this thread's CPU time are both recorded: on a shared machine the
CPU time is the steadier of the two.

Variants: ``chunk=auto`` is the default (steps of at most 2 MiB of samples: here 1 plane of 1 source);
``chunk=N`` fixes N planes per step and still splits the sources to fit 2 MiB; ``chunk=N/allV`` warps all
sources of a step in one ``grid_sample`` (no step budget), to show what keeping the step in cache is worth.

Peak memory: each variant runs once more in a fresh subprocess that reports the growth of its resident set
during one call (Linux: VmHWM is reset through /proc/self/clear_refs just before the call, after a tiny
warm-up call of the same function; growth = VmHWM after minus VmRSS before). That counts every page the call
touches (tensors, temporaries, allocator slack), i.e. what a user sees, not a tensor-by-tensor account. The
JSON also gives the largest intermediate each variant holds by construction (``B,D,C,h,w`` per source for the
reference, one step's ``pairs,C,planes,h,w`` for the chunked build).

    python benchmarks/bench_cost_volume.py            # table on stdout, JSON in benchmarks/results/
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from geometry.camera import pose_from_axis_angle
from learning.cost_volume import _step_plan, build_cost_volume, build_cost_volume_reference, depth_bins

RESULTS = Path(__file__).resolve().parent / "results" / "cost_volume.json"
UNLIMITED = 2**62  # max_step_bytes that never splits a step


@dataclass(frozen=True)
class Variant:
    method: str  # "reference" or "chunked"
    chunk: int | None = None  # planes per step (None: sized by the step budget)
    max_step_bytes: int | None = None  # None: the library default (2 MiB on the CPU)

    @property
    def name(self) -> str:
        if self.method == "reference":
            return "reference"
        text = "chunk=" + ("auto" if self.chunk is None else str(self.chunk))
        return text + ("/allV" if self.max_step_bytes == UNLIMITED else "")

    def encode(self) -> str:
        return f"{self.method},{self.chunk or 0},{self.max_step_bytes or 0}"

    @staticmethod
    def decode(text: str) -> Variant:
        method, chunk, step = text.split(",")
        return Variant(method, int(chunk) or None, int(step) or None)


def make_inputs(views: int, channels: int, height: int, width: int, bins: int, seed: int = 0) -> dict:
    """Random features, endoscope-like intrinsics (SCARED's normalised K) and small camera motions."""
    gen = torch.Generator().manual_seed(seed)
    tgt = torch.randn(1, channels, height, width, generator=gen)
    src = torch.randn(1, views, channels, height, width, generator=gen)
    K = torch.tensor(
        [[[0.82 * width, 0.0, 0.5 * width], [0.0, 1.02 * height, 0.5 * height], [0.0, 0.0, 1.0]]]
    )
    rot = 0.02 * torch.randn(views, 3, generator=gen)
    trans = 3.0 * torch.randn(views, 3, generator=gen)  # mm
    src_from_tgt = pose_from_axis_angle(rot, trans).reshape(1, views, 4, 4)
    planes = depth_bins(5.0, 150.0, bins)[0]
    return {"tgt_feat": tgt, "src_feats": src, "src_from_tgt": src_from_tgt, "K": K, "depth_planes": planes}


def run_variant(inputs: dict, variant: Variant, train: bool) -> torch.Tensor:
    """One build (and backward when train); returns the cost volume."""
    tgt = inputs["tgt_feat"].detach().requires_grad_(train)
    args = (tgt, inputs["src_feats"], inputs["src_from_tgt"], inputs["K"], inputs["depth_planes"])
    with torch.set_grad_enabled(train):
        if variant.method == "reference":
            cost = build_cost_volume_reference(*args)
        else:
            cost = build_cost_volume(*args, chunk=variant.chunk, max_step_bytes=variant.max_step_bytes)
        if train:
            cost.sum().backward()
    return cost.detach()


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":"))


def memory_probe(variant: Variant, views: int, train: bool, shape: tuple[int, int, int, int]) -> dict:
    """Runs in a fresh process: peak RSS growth (MB) of one call."""
    channels, height, width, bins = shape
    run_variant(make_inputs(views, channels, 8, 8, bins), variant, train)  # load the code paths, tiny
    inputs = make_inputs(views, channels, height, width, bins)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # resets the peak resident set (VmHWM) to the current RSS
    before = _status_kb("VmRSS")
    run_variant(inputs, variant, train)
    return {"peak_rss_growth_mb": (_status_kb("VmHWM") - before) / 1024}


def measure_memory(variant: Variant, views: int, train: bool, args: argparse.Namespace) -> dict:
    cmd = [
        sys.executable, __file__, "--memory-probe", variant.encode(), str(views), str(int(train)),
        "--channels", str(args.channels), "--height", str(args.height), "--width", str(args.width),
        "--bins", str(args.bins), "--threads", str(args.threads),
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def time_variants(inputs: dict, variants: list[Variant], train: bool, repeats: int) -> dict[str, dict]:
    """Interleaved wall-clock and thread-CPU timings (ms), after one warm-up call each."""
    for variant in variants:
        run_variant(inputs, variant, train)
    times = {v.name: {"wall": [], "cpu": []} for v in variants}
    for _ in range(repeats):
        for variant in variants:
            wall, cpu = time.perf_counter(), time.thread_time()
            run_variant(inputs, variant, train)
            times[variant.name]["cpu"].append(1000.0 * (time.thread_time() - cpu))
            times[variant.name]["wall"].append(1000.0 * (time.perf_counter() - wall))
    return times


def largest_intermediate_mb(variant: Variant, views: int, args: argparse.Namespace) -> tuple[float, tuple]:
    plane_bytes = 4 * args.channels * args.height * args.width  # one plane of one source, float32
    if variant.method == "reference":
        return args.bins * plane_bytes / 2**20, ()  # one source's B,D,C,h,w warp
    hw = args.height * args.width
    plan = _step_plan(views, args.bins, args.channels, hw, 4, variant.chunk, variant.max_step_bytes, "cpu")
    return plan[0] * plan[1] * plane_bytes / 2**20, plan


HEADER = (
    f"{'V':>2} {'mode':<15} {'variant':<12} {'wall ms':>8} {'x ref':>6} {'cpu ms':>8} {'x ref':>6}"
    f" {'largest MB':>10} {'peak RSS +MB':>12} {'max |diff|':>10}"
)


def format_row(row: dict) -> str:
    mem = row.get("peak_rss_growth_mb")
    return (
        f"{row['views']:>2} {row['mode']:<15} {row['variant']:<12} {row['median_ms']:>8.1f}"
        f" {row['speedup_vs_reference']:>5.2f}x {row['median_cpu_ms']:>8.1f} {row['speedup_cpu_time']:>5.2f}x"
        f" {row['largest_intermediate_mb']:>10.1f} {'-' if mem is None else f'{mem:.1f}':>12}"
        f" {row['max_abs_diff_vs_reference']:>10.1e}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--views", type=int, nargs="*", default=[1, 2, 5])
    parser.add_argument("--train-views", type=int, nargs="*", default=[2], help="V for forward+backward rows")
    parser.add_argument("--chunks", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32])
    parser.add_argument(
        "--all-sources-chunks", type=int, nargs="*", default=[1, 8], help="chunks run as /allV"
    )
    parser.add_argument("--channels", type=int, default=64)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=80)
    parser.add_argument("--bins", type=int, default=96)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 = one CPU core)")
    parser.add_argument("--no-memory", action="store_true", help="skip the subprocess memory probes")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--memory-probe", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    shape = (args.channels, args.height, args.width, args.bins)

    if args.memory_probe:
        variant, views, train = args.memory_probe
        print(json.dumps(memory_probe(Variant.decode(variant), int(views), bool(int(train)), shape)))
        return

    variants = [Variant("reference"), Variant("chunked")]
    variants += [Variant("chunked", c) for c in args.chunks]
    variants += [Variant("chunked", c, UNLIMITED) for c in args.all_sources_chunks]
    rows = []
    print(HEADER)
    print("-" * len(HEADER))
    for views, train in [(v, False) for v in args.views] + [(v, True) for v in args.train_views]:
        inputs = make_inputs(views, *shape)
        reference = run_variant(inputs, variants[0], False)
        times = time_variants(inputs, variants, train, args.repeats)
        ref_wall = statistics.median(times["reference"]["wall"])
        ref_cpu = statistics.median(times["reference"]["cpu"])
        for variant in variants:
            wall, cpu = (
                statistics.median(times[variant.name]["wall"]),
                statistics.median(times[variant.name]["cpu"]),
            )
            largest, plan = largest_intermediate_mb(variant, views, args)
            row = {
                "views": views,
                "mode": "train (fwd+bwd)" if train else "inference",
                "variant": variant.name,
                "plan_planes_sources_gridblock": list(plan),
                "median_ms": wall,
                "min_ms": min(times[variant.name]["wall"]),
                "median_cpu_ms": cpu,
                "speedup_vs_reference": ref_wall / wall,
                "speedup_cpu_time": ref_cpu / cpu,
                "largest_intermediate_mb": largest,
                "max_abs_diff_vs_reference": float(
                    (run_variant(inputs, variant, False) - reference).abs().max()
                ),
            }
            if not args.no_memory:
                row.update(measure_memory(variant, views, train, args))
            rows.append(row)
            print(format_row(row), flush=True)

    result = {
        "description": "cost-volume build, reference (warp all planes, then reduce) vs chunked; batch 1",
        "size": {"channels": args.channels, "height": args.height, "width": args.width, "bins": args.bins},
        "threads": args.threads,
        "repeats": args.repeats,
        "timing": "median ms per call (wall clock and this thread's CPU time), variants interleaved in one "
        "process; speed-up = reference median / variant median, same run",
        "memory": "peak RSS growth (MB) of one call in a fresh process (VmHWM reset via /proc/self/clear_refs, "
        "minus VmRSS before the call)",
        "torch": torch.__version__,
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average_at_end": os.getloadavg(),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(args.out)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
