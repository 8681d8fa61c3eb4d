"""Depth accuracy on held-out synthetic sequences, swept over the number of test frames V: a trained student
beside its single-frame teacher, constant depth and (``--untrained``) an untrained network.

Held-out sequences (``geometry.synthetic.HELD_OUT_SEEDS``, lumen and surface alternating; training uses seeds
``cfg.seed + i``) are rendered at the checkpoint's input size. The student predicts in streaming mode with V
test frames (the paper's convention: the target and V - 1 cached earlier frames, chosen by ``--lookup`` as
``learning.inference.StreamingDepth``: a frame step, or ``parallax``); V = 1 is single-frame use with an empty
cost volume. Each V is scored on the frames that have V - 1 earlier frames, and the teacher and constant
depth on those same frames. With V = 1 and 2 both swept, each V = 1 row is also scored on V = 2's frames
(``on_v2_frames``), so that V = 1 against V = 2 compares the same frames (the summary's
``v1_worse_than_v2_same_frames``). Metrics follow ``hybrid.evaluation`` (per-frame median scaling,
1e-3 < gt < 150 mm, clamp, 95% CIs over frames); constant depth predicts one value everywhere.

    python -m experiments.accuracy_synthetic CKPT [--teacher TEACHER_CKPT] [--views 1,2,3,4,5,10]
        [--lookup 1|K|parallax] [--sequences 4] [--frames 20] [--test-seeds | --seed-start N] [--untrained]
        [--out experiments/results/accuracy_synthetic.json]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from tqdm import tqdm

from experiments.common import add_output_argument, bootstrap_over_sequences, frames_tensor
from geometry.synthetic import HELD_OUT_SEEDS, TEST_SEEDS, held_out_scene, render_sequence
from hybrid.cli import lookup_argument
from hybrid.evaluation.depth import evaluate_depth
from hybrid.evaluation.tables import format_table
from hybrid.io import write_json
from hybrid.models import build_student, load_model, load_student
from learning.inference import StreamingDepth

SCENES = ("lumen", "surface")


def predict(model, seq, num_sources: int, lookup: int | str = 1) -> list[np.ndarray]:
    """Streaming depth of every frame of ``seq`` with up to ``num_sources`` cached lookup frames."""
    K = torch.from_numpy(seq.K).float()[None]
    stream = StreamingDepth(model, K, num_sources=num_sources, lookup=lookup, mask=seq.mask)
    return [stream.push(frame[None])["depth"][0, 0].numpy() for frame in frames_tensor(seq.images)]


def views_argument(text: str) -> list[int]:
    try:
        values = sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"--views takes a list like 1,2,3, got {text!r}") from None
    if not values or values[0] < 1:
        raise argparse.ArgumentTypeError(f"--views values must be >= 1, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--teacher", help="also score this single-frame teacher checkpoint (teacher.pt)")
    p.add_argument("--views", type=views_argument, default=[1, 2, 3, 4, 5, 10], help="V values, e.g. 1,2,3")
    p.add_argument("--lookup", type=lookup_argument, default=1, help="frame step K or 'parallax' (default 1)")
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--untrained", action="store_true", help="also score an untrained student (seed 0)")
    p.add_argument(
        "--test-seeds",
        action="store_true",
        help="the test sequences (geometry.synthetic.TEST_SEEDS, never used to choose a setting) instead of "
        "the held-out validation ones",
    )
    p.add_argument(
        "--seed-start",
        type=int,
        help=f"first of --sequences consecutive seeds (default: the held-out seeds {HELD_OUT_SEEDS}; 0 with "
        "--frames 60 scores the cpu preset's own training sequences, to measure the generalisation gap)",
    )
    add_output_argument(p, "accuracy_synthetic")
    args = p.parse_args(argv)
    if args.views[-1] > args.frames:
        p.error(f"--views must be at most --frames ({args.frames}), got {args.views[-1]}")
    named = TEST_SEEDS if args.test_seeds else HELD_OUT_SEEDS
    if args.test_seeds and args.seed_start is not None:
        p.error("--test-seeds and --seed-start choose the sequences both: give one")
    if args.seed_start is None and args.sequences > len(named):
        p.error(f"there are {len(named)} such seeds; for more sequences pass --seed-start")
    seeds = (
        list(named[: args.sequences])
        if args.seed_start is None
        else list(range(args.seed_start, args.seed_start + args.sequences))
    )
    torch.set_num_threads(args.threads)
    loaded = load_student(args.checkpoint)
    cfg = loaded.cfg
    models = {"student": loaded.model}
    if args.untrained:
        torch.manual_seed(0)
        models["untrained"] = build_student(cfg).eval()
    # the teacher behind the student's interface, as hybrid.reconstruct runs a teacher checkpoint
    teacher = load_model(args.teacher, kinds=("teacher",)).model if args.teacher else None
    size = (cfg.data.width, cfg.data.height)
    # per sequence: ground truth, scene, and each model's depth maps for each V
    gts, scenes, preds = [], [], []
    for i, seed in enumerate(tqdm(seeds, desc="held-out sequences")):
        scene = held_out_scene(i)
        seq = render_sequence(scene=scene, frames=args.frames, size=size, seed=seed)
        gts.append(list(seq.depths))
        scenes.append(scene)
        with torch.no_grad():
            p_seq = {
                (name, v): predict(model, seq, v - 1, args.lookup)
                for name, model in models.items()
                for v in args.views
            }
            if teacher is not None:
                p_seq[("teacher", 1)] = predict(teacher, seq, 0)
        p_seq[("constant", 1)] = [np.ones_like(d) for d in seq.depths]
        preds.append(p_seq)

    def score(name: str, v_model: int, v_frames: int, only: str | None = None) -> dict:
        first = v_frames - 1  # the frames that have V - 1 earlier frames
        keep = [k for k, s in enumerate(scenes) if only in (None, s)]
        g = [d for k in keep for d in gts[k][first:]]
        pr = [d for k in keep for d in preds[k][(name, v_model)][first:]]
        out = evaluate_depth(g, pr, max_depth=150.0)
        # and per sequence, with an interval by bootstrap over sequences
        per = [
            evaluate_depth(gts[k][first:], preds[k][(name, v_model)][first:], max_depth=150.0) for k in keep
        ]
        out["abs_rel"]["per_sequence"] = [p_["abs_rel"]["mean"] for p_ in per]
        out["abs_rel"]["ci95_sequences"] = bootstrap_over_sequences(
            out["abs_rel"]["per_sequence"], [p_["n_frames"] for p_ in per]
        )
        return out

    rows = []
    for v in args.views:
        entries = [(name, v) for name in models] + [("teacher", 1)] * (teacher is not None)
        entries.append(("constant", 1))
        for name, v_model in entries:
            row = {"V": v, "model": name, "all": score(name, v_model, v)}
            if v == 1 and 2 in args.views:
                # V = 1 alone also holds each sequence's first frame; this pairs it with V = 2's frames
                row["on_v2_frames"] = score(name, v_model, 2)
            for scene in SCENES:
                if scene in scenes:
                    row[scene] = score(name, v_model, v, scene)
            rows.append(row)
    table = {
        f"V={r['V']} {r['model']}" + (" (single frame)" if r["model"] == "teacher" else ""): r["all"]
        for r in rows
    }
    extra = {
        **{
            f"{scene} AbsRel": {
                k: f"{r[scene]['abs_rel']['mean']:.3f}" for k, r in zip(table, rows) if scene in r
            }
            for scene in SCENES
        },
        "frames": {k: str(r["all"]["n_frames"]) for k, r in zip(table, rows)},
    }
    print(format_table(table, ("abs_rel", "sq_rel", "rmse", "a1"), extra_columns=extra))
    figures = summary(rows)
    same = figures.get("v1_worse_than_v2_same_frames")
    if same is not None:
        print(f"student: V = 1 against V = 2 on V = 2's frames: {100 * same:+.1f}% Abs Rel")
    report = {
        "checkpoint": str(args.checkpoint),
        "teacher": args.teacher,
        "step": loaded.step,
        "views": args.views,
        "lookup": args.lookup,
        "sequences": args.sequences,
        "frames": args.frames,
        "seeds": seeds,
        "size": list(size),
        "rows": rows,
        "summary": figures,
    }
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


def summary(rows: list[dict]) -> dict:
    """The issue's three figures where the rows allow: V = 1 against V = 2 (``v1_worse_than_v2``: each on its
    own frames; ``..._same_frames``: both on V = 2's), the student against its teacher at V = 2, and V = 3
    against V = 2 (Abs Rel over the frames of both families; relative changes, positive = better)."""
    ar = {(r["V"], r["model"]): r["all"]["abs_rel"]["mean"] for r in rows}
    out = {}
    if (1, "student") in ar and (2, "student") in ar:
        out["v1_worse_than_v2"] = ar[(1, "student")] / ar[(2, "student")] - 1
        v1 = next(r for r in rows if (r["V"], r["model"]) == (1, "student"))
        if "on_v2_frames" in v1:
            out["v1_worse_than_v2_same_frames"] = (
                v1["on_v2_frames"]["abs_rel"]["mean"] / ar[(2, "student")] - 1
            )
    if (2, "student") in ar and (2, "teacher") in ar:
        out["student_better_than_teacher_v2"] = 1 - ar[(2, "student")] / ar[(2, "teacher")]
    if (2, "student") in ar and (3, "student") in ar:
        out["v3_minus_v2"] = ar[(3, "student")] - ar[(2, "student")]
    return out


if __name__ == "__main__":
    main()
