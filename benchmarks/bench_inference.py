"""Inference speed at 320x256 for V = 1..5 and 10 source frames, batch and streaming mode.

Batch mode: the target and V sources are given together (V + 1 feature extractions, V pose estimates).
Streaming mode (video): each new frame costs one feature extraction and one pose estimate; the V sources'
features and poses come from the cache. Both use the same model (random weights: speed does not depend on
them), 96 depth bins, one thread by default (``--threads``).

Per-part times (features, pose, cost volume, encoder, decoder) come from forward hooks on the real modules.
Peak memory: each (mode, V) runs in a fresh subprocess and reports its peak resident set size
(``ru_maxrss``) minus the RSS after the model was built, i.e. what inference itself adds.

    python benchmarks/bench_inference.py [--frames 12] [--threads 1] [--out benchmarks/results/inference.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
from pathlib import Path

H, W = 256, 320
PARTS = ("features", "pose", "cost_volume", "encoder", "decoder")


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def run_one(mode: str, V: int, frames: int, threads: int, bins: int) -> dict:
    import torch

    from learning.inference import StreamingDepth, predict_batch
    from learning.model import ModelSettings, MultiFrameDepthModel

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = MultiFrameDepthModel(ModelSettings(num_bins=bins)).eval()
    K = torch.tensor([[[250.0, 0, 159.5], [0, 250.0, 127.5], [0, 0, 1]]])
    video = torch.rand(frames + V, 1, 3, H, W)
    base_rss = _rss_mb()
    records = []
    if mode == "batch":
        for i in range(V, V + frames):
            sources = video[i - V : i].flip(0).transpose(0, 1)  # 1,V,3,H,W: t-1, t-2, ...
            records.append(predict_batch(model, video[i], sources, K)["times"])
    else:
        stream = StreamingDepth(model, K, num_sources=V)
        for i in range(V + frames):
            r = stream.push(video[i])
            if r["sources_used"] == V:  # time only frames with a full cache, like batch mode
                records.append(r["times"])
    warm = records[2:] if len(records) > 4 else records  # first calls pay one-off allocation costs
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {k: 1000 * statistics.median(r[k] for r in warm) for k in (*PARTS, "total")}
    out.update(mode=mode, V=V, fps=1000 / out["total"], peak_extra_mb=max(0.0, peak_mb - base_rss))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--bins", type=int, default=96)
    p.add_argument("--views", default="1,2,3,4,5,10")
    p.add_argument("--out", default=str(Path(__file__).parent / "results" / "inference.json"))
    p.add_argument("--child", nargs=2, metavar=("MODE", "V"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(run_one(args.child[0], int(args.child[1]), args.frames, args.threads, args.bins)))
        return
    rows = []
    for V in [int(v) for v in args.views.split(",")]:
        for mode in ("batch", "streaming"):
            res = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--child",
                    mode,
                    str(V),
                    "--frames",
                    str(args.frames),
                    "--threads",
                    str(args.threads),
                    "--bins",
                    str(args.bins),
                ],
                capture_output=True,
                text=True,
                check=True,
            )
            rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(f"V={V:2d} {mode:9s} total {r['total']:7.1f} ms  {r['fps']:5.2f} fps", flush=True)
    print()
    head = "| V | mode | fps | total ms | " + " | ".join(f"{p} ms" for p in PARTS) + " | peak extra MB |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for r in rows:
        print(
            f"| {r['V']} | {r['mode']} | {r['fps']:.2f} | {r['total']:.1f} | "
            + " | ".join(f"{r[p]:.1f}" for p in PARTS)
            + f" | {r['peak_extra_mb']:.0f} |"
        )
    ratios = {}
    for V in sorted({r["V"] for r in rows}):
        b = next(r for r in rows if r["V"] == V and r["mode"] == "batch")
        s = next(r for r in rows if r["V"] == V and r["mode"] == "streaming")
        ratios[V] = s["fps"] / b["fps"]
        print(f"V={V}: streaming / batch fps = {ratios[V]:.2f}x")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "size": [W, H],
                "bins": args.bins,
                "threads": args.threads,
                "frames": args.frames,
                "machine": platform.processor() or platform.machine(),
                "rows": rows,
                "streaming_over_batch_fps": ratios,
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
