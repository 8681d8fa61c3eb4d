"""Remake the shipped default weights (``hybrid/weights/default.pt``), their figures and their model card.

One command re-ships the default after a preset change (``make weights``):

1. the ``cpu`` student, trained from scratch by the README's command (``python -m hybrid.train --preset cpu
   --data synthetic --out RUN``) unless ``RUN`` already holds it; the commit it was trained at is recorded in
   ``RUN/provenance.json`` (or given by ``--trained-at`` for a run made by hand);
2. its weights in float16 (``hybrid.models.pack_student_weights``) and their sha256;
3. the figures: Abs Rel on the held-out rendered validation seeds and on the test seeds that chose nothing
   (V = 1, 2, 3, beside the run's teacher and constant depth; 95% intervals over frames and by bootstrap
   over sequences), ``hybrid.reconstruct`` + ``hybrid.evaluate`` with no ``--checkpoint`` on ``make demo``'s
   sequence and on the small check sequence of the test suite, the float16 round trip, the network's
   frames/s, and on the real sinus sequence (``../shared``, when present) before and after ``--adapt`` with
   each cross-teaching anchor;
4. ``hybrid/weights/default.json`` (the figures, read by the tests) and ``hybrid/weights/MODEL_CARD.md``.

    python -m experiments.default_weights [--run runs/default] [--trained-at COMMIT] [--weights-dir DIR]
        [--adapt-seeds 0 1] [--no-real] [--threads 2] [--quick --preset smoke (the smoke test)]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from experiments.accuracy_synthetic import predict
from experiments.common import bootstrap_over_sequences
from experiments.real_adaptation import SINUS
from experiments.real_adaptation import run as real_adaptation
from geometry.synthetic import HELD_OUT_SEEDS, SCENES, TEST_SEEDS, render_sequence
from hybrid.checkpoint import load_checkpoint
from hybrid.config import config_to_dict, make_config
from hybrid.data.synthetic import generate_sequence
from hybrid.evaluation.depth import evaluate_depth
from hybrid.evaluation.pipeline import EvaluateOptions, evaluate
from hybrid.io import write_json
from hybrid.models import default_weights_path, load_model, load_student, pack_student_weights
from hybrid.reconstruction.pipeline import ReconstructOptions, reconstruct

ROOT = Path(__file__).resolve().parents[1]
TRAIN_COMMAND = ["-m", "hybrid.train", "--preset", "cpu", "--data", "synthetic"]
VIEWS = (1, 2, 3)
FRAMES = 20
# The test suite's check (tests/hybrid/test_default_weights.py): hybrid.reconstruct with no --checkpoint on
# this rendered sequence, scored by hybrid.evaluate; the figure must come back to 1e-3.
CHECK_SEQUENCE = {"scene": "lumen", "frames": 8, "size": [128, 96], "seed": TEST_SEEDS[0]}
# make demo's sequence (hybrid.demo's defaults)
DEMO_SEQUENCE = {"scene": "lumen", "frames": 24, "size": [320, 256], "seed": 7}
ADAPT_VARIANTS = {"sfm": "teacher", "sfm_self_anchor": "self", "sfm_no_anchor": "none"}


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


def train(run: Path) -> dict:
    """The README's command into ``run``; the commit and platform it ran on go to ``run/provenance.json``."""
    if git("status", "--porcelain", "--untracked-files=no"):
        raise SystemExit(
            "the working tree has uncommitted changes: commit them, so the card can name the commit"
        )
    provenance = {
        "command": "python " + " ".join([*TRAIN_COMMAND, "--out", str(run)]),
        "commit": git("rev-parse", "HEAD"),
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "platform": platform_summary(),
    }
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *TRAIN_COMMAND, "--out", str(run)], cwd=ROOT, check=True)
    provenance["minutes"] = (time.perf_counter() - t0) / 60
    write_json(run / "provenance.json", provenance)
    return provenance


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def platform_summary() -> dict:
    import cv2
    import kornia

    return {
        "cpu": cpu_name(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "kornia": kornia.__version__,
        "threads": torch.get_num_threads(),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
    }


def rendered_accuracy(
    student, teacher, seeds: tuple[int, ...], size: tuple[int, int], frames: int = FRAMES
) -> dict:
    """Abs Rel of the student at each V (on the frames with V - 1 earlier frames), its teacher and constant
    depth on the same frames, over the sequences of ``seeds`` (lumen and surface alternating)."""
    per_seq = []
    for i, seed in enumerate(seeds):
        seq = render_sequence(scene=SCENES[i % 2], frames=frames, size=size, seed=seed)
        with torch.no_grad():
            maps = {("student", v): predict(student, seq, v - 1) for v in VIEWS}
            if teacher is not None:
                maps[("teacher", 1)] = predict(teacher, seq, 0)
        maps[("constant", 1)] = [np.ones_like(d) for d in seq.depths]
        per_seq.append((list(seq.depths), maps))
    rows = {}
    for v in VIEWS:
        for name, v_model in [("student", v), ("teacher", 1), ("constant", 1)]:
            if name == "teacher" and teacher is None:
                continue
            first = v - 1
            scores = [evaluate_depth(g[first:], m[(name, v_model)][first:]) for g, m in per_seq]
            allf = evaluate_depth(
                [d for g, _ in per_seq for d in g[first:]],
                [d for _, m in per_seq for d in m[(name, v_model)][first:]],
            )
            rows[f"V={v} {name}"] = {
                "abs_rel": allf["abs_rel"]["mean"],
                "ci95_frames": allf["abs_rel"]["ci95"],
                "ci95_sequences": bootstrap_over_sequences(
                    [s["abs_rel"]["mean"] for s in scores], [s["n_frames"] for s in scores]
                ),
                "per_sequence": [s["abs_rel"]["mean"] for s in scores],
                "rmse": allf["rmse"]["mean"],
                "a1": allf["a1"]["mean"],
                "frames": allf["n_frames"],
            }
            if (
                v == 1 and 2 in VIEWS
            ):  # V = 1 against V = 2 on the same frames (each sequence's first left out)
                rows[f"V={v} {name}"]["abs_rel_on_v2_frames"] = evaluate_depth(
                    [d for g, _ in per_seq for d in g[1:]],
                    [d for _, m in per_seq for d in m[(name, v_model)][1:]],
                )["abs_rel"]["mean"]
    return {"seeds": list(seeds), "frames_per_sequence": frames, "size": list(size), "rows": rows}


def reconstruct_figure(
    spec: dict, checkpoint: Path | None, work: Path, default_weights: Path, figure: Path | None = None
) -> dict:
    """``hybrid.reconstruct`` with default settings on the rendered sequence ``spec``, scored by
    ``hybrid.evaluate``: Abs Rel of the model and of constant depth, frames/s."""
    seq_dir = work / f"{spec['scene']}_{spec['seed']}_{spec['frames']}"
    if not seq_dir.exists():
        generate_sequence(
            seq_dir, scene=spec["scene"], frames=spec["frames"], size=tuple(spec["size"]), seed=spec["seed"]
        )
    rec = work / f"rec_{seq_dir.name}_{checkpoint.stem if checkpoint else 'default'}"
    info = reconstruct(
        ReconstructOptions(
            sequence=seq_dir,
            out=rec,
            checkpoint=checkpoint,
            default_weights=default_weights,
            progress=False,
            overwrite=True,
        )
    )
    m = evaluate(EvaluateOptions(reconstruction=rec, gt=seq_dir, sweep=(), progress=False))
    if figure is not None:
        demo_figure(seq_dir, rec, figure)
    return {
        "sequence": spec,
        "views": info["views"],
        "abs_rel": m["abs_rel"]["mean"],
        "ci95_frames": m["abs_rel"]["ci95"],
        "constant_abs_rel": m["depth_constant"]["abs_rel"]["mean"],
        "frames": m["n_frames"],
        "fps_overall": info["fps"]["total"],
        "fps_network": info["fps"]["network"],
        "model": {k: info["model"].get(k) for k in ("source", "sha256", "weights_dtype")},
    }


def demo_figure(seq_dir: Path, rec_dir: Path, out: Path, frames: tuple[int, ...] = (4, 12, 20)) -> Path:
    """Rendered frames, their true depth and the default weights' depth (median-scaled, one colour scale
    per frame) from ``make demo``'s reconstruction: what the shipped weights produce."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hybrid.data.readers import read_sequence
    from hybrid.evaluation.inputs import read_reconstruction

    seq, rec = read_sequence(seq_dir), read_reconstruction(rec_dir)
    frames = tuple(i for i in frames if i < len(seq)) or (len(seq) - 1,)
    fig, axes = plt.subplots(3, len(frames), figsize=(3.2 * len(frames), 7.2), squeeze=False)
    for c, i in enumerate(frames):
        gt, pred = seq.depth(i), rec.depth(i)
        valid = gt > 0
        pred = pred * np.median(gt[valid]) / np.median(pred[valid])
        lo, hi = np.percentile(gt[valid], [2, 98])
        axes[0, c].imshow(seq.image(i))
        axes[0, c].set_title(f"frame {i}")
        axes[1, c].imshow(np.where(valid, gt, np.nan), cmap="magma_r", vmin=lo, vmax=hi)
        axes[2, c].imshow(pred, cmap="magma_r", vmin=lo, vmax=hi)
    axes[1, 0].set_ylabel("true depth")
    axes[2, 0].set_ylabel("default weights")
    for a in axes.ravel():
        a.set_xticks([])
        a.set_yticks([])
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def network_speed(model, size: tuple[int, int], repeats: int = 5, frames: int = FRAMES) -> dict:
    """Frames/s of the streaming network alone at each V on a rendered sequence (best of ``repeats``, after
    one pass to warm up)."""
    seq = render_sequence(scene="lumen", frames=frames, size=size, seed=HELD_OUT_SEEDS[0])
    out = {}
    with torch.no_grad():
        predict(model, seq, max(VIEWS) - 1)
        for v in VIEWS:
            best = np.inf
            for _ in range(repeats):
                t0 = time.perf_counter()
                predict(model, seq, v - 1)
                best = min(best, time.perf_counter() - t0)
            out[f"V={v}"] = frames / best
    return {"frames_per_s": out, "size": list(size), "threads": torch.get_num_threads()}


def real_figures(
    weights: Path, teacher: Path | None, seeds: list[int], steps: int = 200, frames: int | None = None
) -> dict | None:
    """The real sinus sequence before and after ``--adapt`` (200 steps, its COLMAP targets) with each
    cross-teaching anchor: the run's teacher, the unadapted student (self), none."""
    if not SINUS.is_dir():
        return None
    variants = [v for v, anchor in ADAPT_VARIANTS.items() if teacher is not None or anchor != "teacher"]
    rep = real_adaptation(weights, teacher, SINUS, steps, variants, frames, False, tuple(seeds))
    rows = rep["rows"]

    def entry(row: dict) -> dict:
        return {
            "abs_rel": row["abs_rel"]["mean"],
            "abs_rel_range": [row["abs_rel"].get("min"), row["abs_rel"].get("max")],
            "ate_over_path": row["ate_over_path_depth_poses"],
            "ate_over_path_range": row.get("ate_over_path_depth_poses_range"),
            "seconds": row.get("seconds"),
        }

    def mean_row(name: str) -> dict:
        return rows[f"{name}@mean"] if len(seeds) > 1 else rows[name]

    out = {
        "sequence": str(SINUS.name),
        "seeds": seeds,
        "steps": steps,
        "frames": frames,
        "before": entry(rows["student"]),
        "constant_abs_rel": rows["student"]["constant_abs_rel"]["mean"],
        "colmap_depth_abs_rel": rows["colmap_depth"]["abs_rel"]["mean"],
        "after": {ADAPT_VARIANTS[v]: entry(mean_row(v)) for v in variants},
    }
    if "teacher" in rows:
        out["teacher_single_frame"] = entry(rows["teacher"])
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, default=Path("runs/default"), help="the cpu run (trained if absent)")
    p.add_argument("--trained-at", help="the commit a run made by hand was trained at (else its provenance)")
    p.add_argument(
        "--trained-threads", type=int, help="the torch threads a run made by hand was trained with"
    )
    p.add_argument("--weights-dir", type=Path, default=default_weights_path().parent)
    p.add_argument("--adapt-seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--no-real", dest="real", action="store_false", help="skip the real sinus figures")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--preset", default="cpu", help="the preset the run must be (smoke for the smoke test)")
    p.add_argument("--quick", action="store_true", help="a smoke run: tiny sequences, one adaptation step")
    p.add_argument(
        "--figure",
        type=Path,
        default=ROOT / "docs" / "images" / "default_weights_demo.png",
        help="the picture of make demo's frames, true depth and the default weights' depth",
    )
    p.add_argument(
        "--only",
        choices=["speed", "card"],
        help="refresh one part of the shipped figures from default.json (speed: measure it again; card: "
        "rewrite MODEL_CARD.md) without retraining or rescoring",
    )
    args = p.parse_args(argv)
    if args.only:
        return refresh(args)
    frames, n_seq = (4, 2) if args.quick else (FRAMES, None)
    check, demo_spec = (
        ({**CHECK_SEQUENCE, "frames": 4}, {**DEMO_SEQUENCE, "frames": 4, "size": [160, 128]})
        if args.quick
        else (CHECK_SEQUENCE, DEMO_SEQUENCE)
    )
    torch.set_num_threads(args.threads)
    run = args.run
    student_ckpt, teacher_ckpt = run / "checkpoints" / "student.pt", run / "checkpoints" / "teacher.pt"
    prov_file = run / "provenance.json"
    if not student_ckpt.is_file():
        provenance = train(run)
    elif prov_file.is_file():
        provenance = json.loads(prov_file.read_text())
    elif args.trained_at:
        provenance = {
            "command": "python " + " ".join([*TRAIN_COMMAND, "--out", str(run)]),
            "commit": args.trained_at,
            "platform": {**platform_summary(), "threads": args.trained_threads, "OMP_NUM_THREADS": None},
        }
        write_json(prov_file, provenance)
    else:
        raise SystemExit(
            f"{run}: no provenance.json; pass --trained-at COMMIT (the commit it was trained at)"
        )
    ckpt = load_checkpoint(student_ckpt, kind="student", mmap=True)
    if ckpt["config"] != config_to_dict(make_config(args.preset)):
        raise SystemExit(
            f"{student_ckpt}: its config is not this commit's {args.preset} preset; train it afresh"
        )
    teacher_ckpt = teacher_ckpt if teacher_ckpt.is_file() else None

    weights = args.weights_dir / "default.pt"
    packed = pack_student_weights(
        student_ckpt,
        weights,
        {
            "command": provenance["command"],
            "trained_at_commit": provenance["commit"],
            "packed_at_commit": git("rev-parse", "HEAD"),
            "source_step": int(ckpt["step"]),
        },
    )
    print(f"wrote {weights}: {packed['bytes'] / 1e6:.1f} MB, sha256 {packed['sha256']}")
    shipped = load_student(weights)
    cfg = shipped.cfg
    size = (cfg.data.width, cfg.data.height)
    teacher = load_model(teacher_ckpt, kinds=("teacher",)).model if teacher_ckpt else None
    figures: dict = {
        "weights": {**packed, "file": weights.name, "step": shipped.step, "dtype": "float16"},
        "provenance": provenance,
        "measured_on": platform_summary(),
        "model": {
            "preset": cfg.preset,
            "input_size": list(size),
            "trained_views": cfg.data.num_lookup + 1,
            "depth_range_mm": shipped.record()["depth_range"],
            "training_sequences": cfg.data.synth_sequences,
            "training_seeds": list(range(cfg.seed, cfg.seed + cfg.data.synth_sequences)),
            "training_frames": cfg.data.synth_frames,
        },
    }
    print("scoring the rendered validation and test sequences ...")
    figures["validation"] = rendered_accuracy(shipped.model, teacher, HELD_OUT_SEEDS[:n_seq], size, frames)
    figures["test"] = rendered_accuracy(shipped.model, teacher, TEST_SEEDS[:n_seq], size, frames)
    with tempfile.TemporaryDirectory(prefix="default-weights-") as tmp:
        work = Path(tmp)
        figures["check"] = reconstruct_figure(check, None, work, weights)
        figures["check_float32"] = reconstruct_figure(check, student_ckpt, work, weights)
        figures["demo"] = reconstruct_figure(demo_spec, None, work, weights, args.figure)
    figures["speed"] = network_speed(shipped.model, size, 1 if args.quick else 3, frames)
    if args.real:
        print("the real sinus sequence before and after --adapt (minutes) ...")
        figures["real"] = real_figures(
            weights, teacher_ckpt, args.adapt_seeds, *((1, 6) if args.quick else (200, None))
        )
    write_json(args.weights_dir / "default.json", figures)
    card = args.weights_dir / "MODEL_CARD.md"
    card.write_text(model_card(figures), encoding="utf-8")
    print(f"wrote {args.weights_dir / 'default.json'} and {card}")
    return figures


def refresh(args: argparse.Namespace) -> dict:
    """``--only``: the shipped figures with one part measured again (speed) or the card rewritten."""
    path = args.weights_dir / "default.json"
    figures = json.loads(path.read_text())
    if args.only == "speed":
        torch.set_num_threads(args.threads)
        shipped = load_student(args.weights_dir / "default.pt")
        figures["speed"] = network_speed(shipped.model, (shipped.cfg.data.width, shipped.cfg.data.height))
        figures["measured_on"] = {**figures["measured_on"], "speed": platform_summary()}
        write_json(path, figures)
    (args.weights_dir / "MODEL_CARD.md").write_text(model_card(figures), encoding="utf-8")
    print(f"wrote {path.name if args.only == 'speed' else ''} {args.weights_dir / 'MODEL_CARD.md'}")
    return figures


# ----------------------------------------------------------------------------------------------------------
# The card
# ----------------------------------------------------------------------------------------------------------
def _ci(lo_hi: list[float]) -> str:
    return f"[{lo_hi[0]:.3f}, {lo_hi[1]:.3f}]"


def _accuracy_table(acc: dict) -> list[str]:
    rows = acc["rows"]
    has_teacher = "V=1 teacher" in rows
    lines = [
        "| V | frames | student Abs Rel | 95% CI over frames | 95% CI over sequences |"
        + (" teacher (single frame) |" if has_teacher else "")
        + " constant depth |",
        "|---|---|---|---|---|" + ("---|" if has_teacher else "") + "---|",
    ]
    for v in VIEWS:
        s = rows[f"V={v} student"]
        line = f"| {v} | {s['frames']} | {s['abs_rel']:.4f} | {_ci(s['ci95_frames'])} | {_ci(s['ci95_sequences'])} |"
        if has_teacher:
            line += f" {rows[f'V={v} teacher']['abs_rel']:.4f} |"
        line += f" {rows[f'V={v} constant']['abs_rel']:.4f} |"
        lines.append(line)
    return lines


def _anchor_paragraph(real: dict) -> list[str]:
    after = real["after"]
    names = {
        "teacher": "the run's teacher (`--adapt-teacher`)",
        "self": "the unadapted student (`self`)",
        "none": "no cross-teaching",
    }
    lines = [
        f"| `--adapt` ({real['steps']} steps, its COLMAP targets), cross-teaching toward "
        "| sparse Abs Rel (mean over seeds, range) "
        "| ATE / path, default trajectory | seconds |",
        "|---|---|---|---|",
    ]
    for anchor, e in after.items():
        lo, hi = e["abs_rel_range"]
        rng = f" ({lo:.3f}-{hi:.3f})" if lo is not None and len(real["seeds"]) > 1 else ""
        ate = e["ate_over_path"]
        lines.append(f"| {names[anchor]} | {e['abs_rel']:.3f}{rng} | {100 * ate:.2f}% | {e['seconds']:.0f} |")
    if "teacher" in after and "self" in after:
        t, s = after["teacher"]["abs_rel"], after["self"]["abs_rel"]
        verdict = (
            f"With the unadapted student as anchor, sparse Abs Rel is {s:.3f}, against {t:.3f} with the "
            f"teacher ({100 * (s / t - 1):+.1f}%); "
            + ("the shipped default loses nothing by it. " if s <= t + 0.003 else "the teacher would help. ")
        )
    else:
        verdict = ""
    lines += [
        "",
        verdict
        + "The teacher is not shipped: its depth network alone would add about 28 MB in float16, past "
        "the 60 MB the repository allows for the default. Without a teacher, `--adapt` pulls toward the "
        "student as it was before adapting (`--adapt-anchor auto`, the default, picks `self` when no "
        "teacher is given or lies beside the checkpoint).",
    ]
    return lines


def _cost_volume_line(rows: dict) -> str:
    v1, v2 = rows["V=1 student"]["abs_rel_on_v2_frames"], rows["V=2 student"]["abs_rel"]
    change = 100 * (v1 / v2 - 1)
    figures = f"test seeds, on V = 2's frames: V = 1 {v1:.4f}, V = 2 {v2:.4f}, V = 1 {change:+.1f}%"
    if abs(change) < 2:
        return (
            f"- Its cost volume adds almost nothing ({figures}): it behaves as a single-frame network, and "
            "more frames (V) do not help (README, *Results*)."
        )
    return f"- Its cost volume matters ({figures}): give it V >= 2 (the default is 3)."


def model_card(f: dict) -> str:
    w, prov, m = f["weights"], f["provenance"], f["model"]
    real = f.get("real")
    lines = [
        "# Model card: the default weights (`hybrid/weights/default.pt`)",
        "",
        "Written by `make weights` (`python -m experiments.default_weights`); every figure below is in "
        "`default.json` beside this card and comes from that command. Do not edit by hand.",
        "",
        "## What it is",
        f"- The multi-frame student of the `{m['preset']}` preset: ResNet-18 encoders, a plane-sweep cost "
        "volume over log-intensity gradients with a learned depth range, the DepthNet, the PoseNet and the "
        "learnable-patchmatch offset generator (the paper's architecture at a CPU budget; README, *Train*).",
        f"- {w['parameters'] / 1e6:.1f} M parameters, stored in float16 ({w['bytes'] / 1e6:.1f} MB; batch-norm "
        "statistics and the depth range in float32), read back to float32 by `hybrid.models.load_model`.",
        f"- Input {m['input_size'][0]}x{m['input_size'][1]} (frames are resized, round fields of view cropped "
        f"first); trained with V = {m['trained_views']} (the target and one lookup frame); runs with any V "
        "(`hybrid.reconstruct --views`, default 3). Learned plane range "
        f"{m['depth_range_mm'][0]:.1f}-{m['depth_range_mm'][1]:.1f} (model units).",
        f"- sha256 `{w['sha256']}`, step {w['step']}.",
        "",
        "## How it was made",
        f"- `{prov['command']}` (README, *Train*), from scratch, at commit `{prov['commit']}`"
        + (f", {prov['minutes']:.0f} minutes" if prov.get("minutes") else "")
        + ". The training is deterministic on one platform; it ran on "
        + ", ".join(f"{k} {v}" for k, v in prov.get("platform", {}).items())
        + ".",
        "- Remake: `make weights` trains, converts, hashes and rewrites this card and `default.json`. Ship new "
        "weights only when a preset change improves these figures.",
        "",
        "## Training data",
        f"- Rendered only: {m['training_sequences']} sequences of the project's synthetic generator "
        f"(`geometry.synthetic`, seeds {m['training_seeds'][0]}-{m['training_seeds'][-1]}, lumen and surface "
        f"alternating, {m['training_frames']} frames each). No real frame, no public dataset, no ImageNet "
        "initialisation. The renders are made by the project itself (MIT).",
        "",
        "## What it measures",
        f"Rendered sequences never trained on, {f['test']['frames_per_sequence']} frames each at "
        f"{m['input_size'][0]}x{m['input_size'][1]}, "
        "each V scored on the frames that have V - 1 earlier frames, per-frame median scaling, depth in "
        "(1e-3, 150) mm. The **test** seeds "
        f"({f['test']['seeds'][0]}-{f['test']['seeds'][-1]}, `geometry.synthetic.TEST_SEEDS`) chose nothing:",
        "",
        *_accuracy_table(f["test"]),
        "",
        f"The **validation** seeds ({', '.join(map(str, f['validation']['seeds']))}, "
        "`HELD_OUT_SEEDS`) chose the preset's settings, so they flatter it:",
        "",
        *_accuracy_table(f["validation"]),
        "",
        "`hybrid.reconstruct SEQ` with no `--checkpoint` (these weights, V = 3), scored by `hybrid.evaluate`:",
        "",
        "| rendered sequence (`python -m hybrid.synth`) | frames | Abs Rel [95% CI over frames] | constant depth | frames/s overall |",
        "|---|---|---|---|---|",
    ]
    for key, label in (("demo", "`make demo`'s"), ("check", "the test suite's check")):
        c = f[key]
        s = c["sequence"]
        lines.append(
            f"| {label}: {s['scene']}, seed {s['seed']}, {s['size'][0]}x{s['size'][1]} | {c['frames']} | "
            f"{c['abs_rel']:.4f} {_ci(c['ci95_frames'])} | {c['constant_abs_rel']:.4f} | {c['fps_overall']:.1f} |"
        )
    d16, d32 = f["check"]["abs_rel"], f["check_float32"]["abs_rel"]
    sp = f["speed"]
    lines += [
        "",
        f"The float16 round trip moves the check's Abs Rel from {d32:.5f} (the float32 training checkpoint) to "
        f"{d16:.5f}.",
        "",
        f"Network speed (streaming, {sp['size'][0]}x{sp['size'][1]}, {sp['threads']} CPU threads, "
        f"{f['measured_on']['cpu']}): "
        + ", ".join(f"{k} {v:.1f} frames/s" for k, v in sp["frames_per_s"].items())
        + ".",
        "",
    ]
    if real:
        b = real["before"]
        lines += [
            "### The real sinus sequence",
            "",
            f"`../shared/data/{real['sequence']}` ({real['frames'] or 35} in-vivo frames, Liu et al., GPL-3.0, "
            "research use; never "
            "trained on). Sparse Abs Rel at its SfM points, ATE RMSE over the path length after Sim(3) "
            "alignment (`python -m experiments.real_adaptation hybrid/weights/default.pt --variants ...`). "
            f"As shipped: **{b['abs_rel']:.3f}**, ATE {100 * b['ate_over_path']:.2f}% of the path; "
            f"constant depth {real['constant_abs_rel']:.3f}; COLMAP's own points interpolated "
            f"{real['colmap_depth_abs_rel']:.3f}"
            + (
                f"; the run's single-frame teacher {real['teacher_single_frame']['abs_rel']:.3f}"
                if "teacher_single_frame" in real
                else ""
            )
            + f". After `--adapt`, seeds {', '.join(map(str, real['seeds']))}:",
            "",
            *_anchor_paragraph(real),
            "",
            "The adapted figures are circular in part: `--adapt` fits the video's own COLMAP reconstruction, "
            "and the reference is another SfM reconstruction of the same frames (docs/real_endoscopy.md).",
            "",
        ]
    lines += [
        "## Licence",
        "MIT, as the project. The weights were trained on rendered frames only; no third-party data is in them.",
        "",
        "## What it is not good for",
        "- It has never seen a real frame, SCARED, Hamlyn, SERV-CT, EndoSLAM, C3VD or any real camera: its depth "
        "on real tissue is a sim-to-real transfer (the sinus figures above), not a trained result. Fine-tune "
        "on your videos (`--adapt`, or `hybrid.train --data synthetic clips/`).",
        "- Its scale is relative: depth is self-supervised, nominally mm, and every score above is after "
        "per-frame median scaling. Do not read absolute distances from it.",
        f"- It runs at {m['input_size'][0]}x{m['input_size'][1]}: fine structure is lost, and larger "
        "`--size` values are outside its training.",
        _cost_volume_line(f["test"]["rows"]),
        "- It assumes a pinhole camera: undistort frames with strong lens distortion first and give their "
        "intrinsics (`intrinsics.txt`).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
