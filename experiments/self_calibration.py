"""How close does COLMAP self-calibration (``hybrid.reconstruct --estimate-intrinsics``) get to the true focal
length? On held-out rendered sequences with the default, low-contrast endoscopic texture (K known) and on
the real sinus frames (K known), for each camera model COLMAP can self-calibrate: the focal length's
relative error, the frames registered, the radial term. The messages of ``--estimate-intrinsics`` quote
these figures.

    python -m experiments.self_calibration [--sequences 4] [--frames 30] [--size 320x256] [--sinus DIR]
        [--models SIMPLE_RADIAL SIMPLE_PINHOLE] [--out experiments/results/self_calibration.json]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from experiments.common import add_output_argument, held_out_sequences
from geometry.synthetic import held_out_scene
from hybrid.cli import size_argument
from hybrid.data.readers import read_sequence
from hybrid.data.sequence import Sequence
from hybrid.errors import ReconstructionError
from hybrid.io import write_json
from hybrid.reconstruction.intrinsics import estimate_intrinsics

SINUS = Path(__file__).resolve().parents[2] / "shared" / "data" / "sinus-liu-seg13"


def calibrate(seq: Sequence, model: str) -> dict:
    """Self-calibrate ``seq`` (its K hidden) and compare with its true K."""
    K_true = seq.require_K()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="selfcal-") as tmp:
        try:
            K, info = estimate_intrinsics(replace(seq, K=None), tmp, camera_model=model, fallback=False)
        except ReconstructionError as e:
            return {"ok": False, "error": str(e), "seconds": time.perf_counter() - t0}
    return {
        "ok": True,
        "focal_error": float(K[0, 0] / K_true[0, 0] - 1.0),
        "fx": float(K[0, 0]),
        "fx_true": float(K_true[0, 0]),
        "registered": info["registered"],
        "frames_used": info["frames_used"],
        "camera_params": info["camera_params"],
        "seconds": time.perf_counter() - t0,
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--size", type=size_argument(lo=32, hi=4096), default=(320, 256), metavar="WxH")
    p.add_argument("--models", nargs="+", default=["SIMPLE_RADIAL", "SIMPLE_PINHOLE"])
    p.add_argument("--sinus", default=str(SINUS), help="the sinus SfM folder ('' to skip)")
    add_output_argument(p, "self_calibration")
    args = p.parse_args(argv)
    cases = []
    for i, s in enumerate(held_out_sequences(args.size, args.frames, args.sequences)):
        seq = Sequence(images=s.images, K=s.K, name=f"{held_out_scene(i)} seed {s.seed}")
        cases.append((seq.name, "rendered", seq))
    if args.sinus and Path(args.sinus).is_dir():
        cases.append(("real sinus", "real", read_sequence(args.sinus)))
    rows = []
    for name, kind, seq in cases:
        for model in args.models:
            row = {
                "sequence": name,
                "kind": kind,
                "frames": len(seq),
                "model": model,
                **calibrate(seq, model),
            }
            rows.append(row)
            what = (
                f"focal error {100 * row['focal_error']:+.1f}%, {row['registered']} frames"
                if row["ok"]
                else "failed"
            )
            print(f"{name:20s} {model:15s} {what}")
    summary = {}
    for model in args.models:
        for kind in ("rendered", "real"):
            sel = [r for r in rows if r["model"] == model and r["kind"] == kind]
            if not sel:
                continue
            errs = [abs(r["focal_error"]) for r in sel if r["ok"]]
            summary[f"{model} {kind}"] = {
                "runs": len(sel),
                "failed": sum(not r["ok"] for r in sel),
                "median_abs_focal_error": float(np.median(errs)) if errs else None,
                "max_abs_focal_error": float(np.max(errs)) if errs else None,
            }
    for key, v in summary.items():
        med = "-" if v["median_abs_focal_error"] is None else f"{100 * v['median_abs_focal_error']:.1f}%"
        print(
            f"{key:28s} median |focal error| {med} over {v['runs'] - v['failed']} runs, {v['failed']} failed"
        )
    report = {"size": list(args.size), "frames": args.frames, "rows": rows, "summary": summary}
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
