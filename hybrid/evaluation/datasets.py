"""Evaluation on a public dataset's split (``python -m hybrid.evaluate --dataset NAME ROOT``), laid out as
the paper's Table 1 (depth, per number of test frames V) and Table 7 (5-frame snippet ATE per pose
sequence), with the protocol of ``hybrid.evaluation``.

For each split line (the target frame) and each V, the model sees the target and its V - 1 earlier frames
of the same sequence, as a stream (the cost volume's lookup frames are the cached earlier frames); its depth
at the network size goes back to the full frame (``FramePlan.depth_to_full``, resized as inverse depth like
the anchors' disparity resize) and is scored against the ground truth at full resolution. A target with
fewer than V - 1 earlier frames is not scored for that V (counted in ``n_skipped``), so every V row is honest
about which frames it holds. Ground truth is the dataset's own depth, or an exported file (``gt_depths.npz``,
``data``: ``N,H,W`` in split order, the anchors' format) when given.

Poses: the pose sequences the dataset names (SCARED: the paper's two keyframes), or split files given, run
as whole streams with one lookup frame; the chained poses against the ground truth, snippet ATE as
AF-SfMLearner computes it (their ``sqrt(sum e^2) / N`` and the true RMSE) plus the full-trajectory ATE.
"""

from __future__ import annotations

import logging
import os
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from hybrid.data.datasets import get_dataset, read_split
from hybrid.data.datasets.base import Dataset, SplitEntry
from hybrid.data.sequence import Sequence
from hybrid.errors import EvaluationError, SequenceError
from hybrid.evaluation.depth import DEPTH_METRIC_KEYS, frame_depth_metrics, summarize
from hybrid.evaluation.pose import pose_metrics
from hybrid.evaluation.tables import format_table
from hybrid.io import write_json
from hybrid.models import LoadedModel, default_weights_path, load_model, pick_device
from hybrid.outputs import (
    check_apart_from_inputs,
    check_output,
    check_writable,
    finish_output,
    remove_tree,
    temporary_output,
)
from hybrid.reconstruction.frames import plan_frames
from hybrid.reconstruction.streaming import run_inference
from hybrid.report import colorize_depth, image_grid

__all__ = [
    "DatasetEvalOptions",
    "evaluate_dataset",
    "export_depth",
    "read_exported_depth",
    "depth_rows",
    "format_dataset_tables",
    "latex_rows",
    "WRITTEN_BY",
]

logger = logging.getLogger(__name__)

WRITTEN_BY = "hybrid.evaluate --dataset"
SAMPLE_FRAMES = 4  # rows of samples.png
DEFAULT_VIEWS = (1, 2)

# predictor(window, num_sources) -> full-resolution depth of the window's last frame
Predictor = Callable[[Sequence, int], np.ndarray]


@dataclass
class DatasetEvalOptions:
    """What ``python -m hybrid.evaluate --dataset NAME ROOT`` takes (see its ``--help``)."""

    dataset: str
    root: Path
    out: Path
    checkpoint: Path | None = None
    split: Path | None = None
    gt_depths: Path | None = None
    views: tuple[int, ...] = DEFAULT_VIEWS
    max_depth: float | None = None  # None: the dataset's cap
    min_depth: float = 1e-3
    poses: bool = True
    pose_splits: list[Path] = field(default_factory=list)
    device: str | None = None
    progress: bool = True
    save_predictions: bool = False
    overwrite: bool = False
    method: str | None = None  # the row's name in the tables (default: the checkpoint's)


EXPORT_SIGNATURE = "hybrid.data export-depth"


def export_depth(
    dataset: Dataset,
    root: Path,
    entries: list[SplitEntry],
    out: Path,
    progress: bool = True,
    overwrite: bool = False,
    inputs: tuple = (),
) -> Path:
    """The ground-truth depth of each split entry (full resolution, mm, 0 = none), stacked in split order
    into ``out`` (``.npz`` with ``data`` ``N,H,W`` float32, the anchors' ``gt_depths.npz``, ``frames``, the
    split lines, and ``written_by``). An existing ``out`` is replaced only with ``overwrite`` and only when
    this command wrote it; ``out`` may not be one of ``inputs`` (the split file) nor lie inside ``root``."""
    out = Path(out)
    check_apart_from_inputs(out, [root, *inputs])
    if out.exists():
        if not overwrite:
            raise SequenceError(f"{out}: exists; pass --overwrite to replace it, or choose another --out")
        try:
            with np.load(out, allow_pickle=False) as f:
                ours = "written_by" in f.files and str(f["written_by"]) == EXPORT_SIGNATURE
                old_frames = len(f["frames"]) if "frames" in f.files else None
        except (OSError, ValueError):
            ours, old_frames = False, None
        if not ours:
            raise SequenceError(
                f"{out}: exists and was not written by hybrid.data export-depth, so --overwrite does not "
                "replace it; choose another --out or delete it yourself"
            )
        logger.warning("replacing %s (a depth export of %s frames)", out, old_frames)
    check_writable(out.parent)
    depths, lines = [], []
    targets = dataset.evaluation_targets(Path(root), entries)
    for entry, seq, p in tqdm(targets, total=len(entries), desc="export depth", disable=not progress):
        if not seq.has_depth:
            raise SequenceError(f"{seq.source}: no ground-truth depth for split line '{entry.line()}'")
        depths.append(seq.depth(p))
        lines.append(entry.line())
    shapes = {d.shape for d in depths}
    if len(shapes) > 1:
        raise SequenceError(
            f"{root}: the split's frames have several sizes ({sorted(shapes)}); export per size"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial.npz")
    try:
        np.savez_compressed(
            tmp,
            data=np.stack(depths).astype(np.float32),
            frames=np.array(lines),
            written_by=np.array(EXPORT_SIGNATURE),
        )
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def read_exported_depth(path: Path, entries: list[SplitEntry]) -> np.ndarray:
    """``data`` of an exported depth file, checked against the split (count, and lines when recorded)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            data = f["data"]
            frames = f["frames"] if "frames" in f.files else None
    except (OSError, ValueError, KeyError) as e:
        raise EvaluationError(f"{path}: not a depth export with a 'data' array ({e})") from None
    if data.ndim != 3 or len(data) != len(entries):
        raise EvaluationError(
            f"{path}: holds {data.shape[0] if data.ndim == 3 else data.shape} depth maps, the split lists "
            f"{len(entries)} frames; export it from the same split"
        )
    if frames is not None and [str(f) for f in frames] != [e.line() for e in entries]:
        first = next(i for i, (f, e) in enumerate(zip(frames, entries)) if str(f) != e.line())
        raise EvaluationError(
            f"{path}: exported from another split (line {first + 1}: '{frames[first]}' vs '{entries[first].line()}')"
        )
    return data


def model_predictor(loaded: LoadedModel, device) -> Predictor:
    """The model as a predictor: a window of frames -> the last frame's depth at full resolution."""
    W, H = loaded.cfg.data.width, loaded.cfg.data.height

    def predict(window: Sequence, num_sources: int) -> np.ndarray:
        plan = plan_frames(window, W, H)
        last = None
        for _, r in run_inference(loaded.model, plan, num_sources, device, (), progress=False, lookup=1):
            last = r["depth_full"]
        return last

    return predict


def depth_rows(
    dataset: Dataset,
    root: Path,
    entries: list[SplitEntry],
    predictor: Predictor,
    views: tuple[int, ...],
    min_depth: float,
    max_depth: float,
    gt_depths: np.ndarray | None = None,
    progress: bool = True,
    predictions: dict[int, list] | None = None,
    samples: list | None = None,
) -> list[dict]:
    """One summary per V: the metrics (mean and 95% CI over frames), ``n_frames``, ``n_skipped`` and the
    median-scaling ratios. With ``predictions`` (a dict), each V's full-resolution predictions are stored
    in it in split order (None for a skipped frame). With ``samples`` (a list), up to
    :data:`SAMPLE_FRAMES` evenly spread targets of the largest V are appended as ``(image, gt, pred)``."""
    per_v = {v: defaultdict(list) for v in views}
    ratios = {v: [] for v in views}
    skipped = {v: [] for v in views}
    if predictions is not None:
        for v in views:
            predictions[v] = []
    sample_at = set(np.linspace(0, len(entries) - 1, min(SAMPLE_FRAMES, len(entries))).round().astype(int))
    targets = dataset.evaluation_targets(Path(root), entries)
    for n, (entry, seq, p) in enumerate(
        tqdm(targets, total=len(entries), desc="depth", unit="frame", disable=not progress)
    ):
        gt = gt_depths[n] if gt_depths is not None else _gt_depth(seq, p, entry)
        if gt.shape != seq.size:
            raise EvaluationError(
                f"ground-truth depth {n} ('{entry.line()}') is {gt.shape}, the frames are {seq.size}"
            )
        for v in views:
            if p < v - 1:
                skipped[v].append(entry.line())
                if predictions is not None:
                    predictions[v].append(None)
                continue
            pred = predictor(seq.subset(range(p - v + 1, p + 1)), v - 1)
            if predictions is not None:
                predictions[v].append(pred)
            if samples is not None and v == views[-1] and n in sample_at:
                samples.append((seq.image(p), gt, pred))
            res = frame_depth_metrics(gt, pred, seq.mask, min_depth, max_depth)
            if res is None:
                skipped[v].append(entry.line())
                continue
            errors, ratio = res
            for k in DEPTH_METRIC_KEYS:
                per_v[v][k].append(errors[k])
            ratios[v].append(ratio)
    rows = []
    for v in views:
        if not ratios[v]:
            rows.append({"V": v, "n_frames": 0, "n_skipped": len(skipped[v]), "skipped": skipped[v][:20]})
            continue
        r = np.asarray(ratios[v])
        row = {"V": v, **summarize(per_v[v]), "n_frames": len(r), "n_skipped": len(skipped[v])}
        row["scale_ratio"] = {"median": float(np.median(r)), "std": float(np.std(r / np.median(r)))}
        row["skipped"] = skipped[v][:20]
        rows.append(row)
    return rows


def samples_figure(samples: list, width: int = 256) -> np.ndarray:
    """A row per sample: the frame, its ground-truth depth, the prediction after median scaling (one colour
    scale per row, the ground truth's) and the absolute relative error (black 0, bright 0.3 and above)."""
    rows = []
    for image, gt, pred in samples:
        valid = (gt > 0) & np.isfinite(pred) & (pred > 0)
        scaled = pred * (np.median(gt[valid]) / np.median(pred[valid])) if valid.any() else pred
        lo, hi = np.percentile(gt[valid], [2, 98]) if valid.any() else (None, None)
        err = np.where(valid, np.abs(scaled - gt) / np.where(valid, gt, 1), 0)
        err_vis = cv2.applyColorMap(np.clip(err / 0.3 * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
        err_vis = err_vis[..., ::-1].copy()
        err_vis[~valid] = 0
        tiles = [image, colorize_depth(gt, lo, hi), colorize_depth(scaled, lo, hi), err_vis]
        h = int(round(image.shape[0] * width / image.shape[1]))
        rows += [cv2.resize(np.ascontiguousarray(t), (width, h), interpolation=cv2.INTER_AREA) for t in tiles]
    grid = image_grid(rows, cols=4)
    header = np.full((22, grid.shape[1], 3), 255, np.uint8)
    titles = ("frame", "ground truth", "prediction, median-scaled", "abs rel error, 0-0.3")
    for c, title in enumerate(titles):
        cv2.putText(header, title, (c * (width + 2) + 4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    return np.concatenate([header, grid], axis=0)


def _gt_depth(seq: Sequence, p: int, entry: SplitEntry) -> np.ndarray:
    if not seq.has_depth:
        raise EvaluationError(
            f"{seq.source}: no ground-truth depth for split line '{entry.line()}' (check the dataset with "
            "python -m hybrid.data check)"
        )
    return seq.depth(p)


def pose_rows(
    dataset: Dataset, root: Path, pose_splits: list[Path], loaded: LoadedModel, device, progress: bool
) -> list[dict]:
    """Snippet ATE (Table 7) for each pose sequence: the dataset's own (``pose_sequences``) or the frames
    each file of ``pose_splits`` lists (one sequence a file)."""
    jobs: list[tuple[str, Sequence]] = []
    if pose_splits:
        for path in pose_splits:
            entries = read_split(path)
            folders = {e.folder for e in entries}
            if len(folders) != 1:
                raise EvaluationError(f"{path}: a pose split lists one sequence, got {len(folders)}")
            targets = list(dataset.evaluation_targets(Path(root), entries)) if entries else []
            seq = targets[0][1]
            jobs.append((entries[0].folder, seq.subset([p for _, _, p in targets])))
    else:
        for i in dataset.pose_sequences(Path(root)):
            seq = dataset.read(Path(root), i)  # read once: candidates without poses are left out here
            if seq.has_poses:
                jobs.append((i, seq))
            else:
                logger.info("%s: no ground-truth poses; not in the pose evaluation", i)
    W, H = loaded.cfg.data.width, loaded.cfg.data.height
    rows = []
    for name, seq in jobs:
        if not seq.has_poses:
            logger.warning("%s: no ground-truth poses; pose evaluation skipped", name)
            continue
        if len(seq) < 3:
            logger.warning("%s: %d frames; pose evaluation needs at least 3", name, len(seq))
            continue
        plan = plan_frames(seq, W, H)
        T = [
            r["world_from_camera"]
            for _, r in run_inference(loaded.model, plan, 1, device, (), progress, name)
        ]
        metrics = pose_metrics(np.stack(T), seq.world_from_camera)
        rows.append({"sequence": name, "n_frames": len(seq), **metrics})
    return rows


TABLE1_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1")  # the paper's Table 1 columns


def _mean_ci(entry: dict, digits: int) -> list[str]:
    lo, hi = entry["ci95"]
    return [f"{entry['mean']:.{digits}f}", f"[{lo:.{digits}f}, {hi:.{digits}f}]"]


def latex_rows(m: dict) -> str:
    """The rows to paste into the paper's tabulars: Table 1 (``Method & V & Abs Rel & 95% CIs & ... & delta &
    95% CIs``, one row per V, 3 digits) and Table 7 (``Method & Res-18 & ATE & 95% CIs`` per pose sequence in
    the order evaluated, 4 digits)."""
    method = m["settings"]["method"]
    lines = [
        f"% {m['settings']['dataset_title']} depth: Table 1 (Method & V & Abs Rel & CI & Sq Rel & CI & RMSE "
        "& CI & RMSE log & CI & delta & CI)"
    ]
    for r in m["depth"]:
        if r["n_frames"]:
            cells = [method, str(r["V"])] + [c for k in TABLE1_KEYS for c in _mean_ci(r[k], 3)]
            lines.append(" & ".join(cells) + r" \\")
    if m.get("pose"):
        names = ", ".join(r["sequence"] for r in m["pose"])
        lines.append(f"% poses: Table 7 (Method & Backbone & ATE & CI per sequence: {names})")
        cells = [method, "Res-18"] + [c for r in m["pose"] for c in _mean_ci(r["snippet"]["ate"], 4)]
        lines.append(" & ".join(cells) + r" \\")
    return "\n".join(lines)


def format_dataset_tables(m: dict) -> str:
    """Table 1 (depth per V) and Table 7 (snippet ATE per sequence) as the terminal shows them."""
    s = m["settings"]
    method = s["method"]
    out = [
        f"{s['dataset_title']} depth ({s['n_split_frames']} split frames, cap {s['max_depth']:g} mm, per-frame "
        "median scaling; the paper's Table 1 layout)"
    ]
    if m["depth"]:
        tab_rows, v_col, n_col = {}, {}, {}
        for r in m["depth"]:
            key = f"{method} [V={r['V']}]"
            tab_rows[key] = r if r["n_frames"] else {}
            v_col[key] = str(r["V"])
            n_col[key] = f"{r['n_frames']}" + (f" (-{r['n_skipped']})" if r["n_skipped"] else "")
        out.append(format_table(tab_rows, keys=TABLE1_KEYS, extra_columns={"V": v_col, "frames": n_col}))
    if m.get("pose"):
        out.append("")
        out.append(
            "poses: 5-frame snippet ATE (AF-SfMLearner's sqrt(sum e^2)/N, mm), the paper's Table 7 layout"
        )
        pose_rows_ = {r["sequence"]: r["snippet"] for r in m["pose"]}
        out.append(format_table(pose_rows_, keys=("ate", "ate_rmse"), digits=4))
    return "\n".join(out)


def evaluate_dataset(opts: DatasetEvalOptions, predictor: Predictor | None = None) -> dict:
    """Evaluate a checkpoint (or ``predictor``, for tests and other models) on a dataset's split; writes
    ``metrics.json``, ``tables.txt``, ``tables.tex`` (:func:`latex_rows`), ``samples.png``
    (:func:`samples_figure`, the largest V) and, with ``save_predictions``,
    ``predictions_V{v}.npz`` into ``opts.out`` (built beside it and moved there when complete). Returns the
    metrics."""
    dataset = get_dataset(opts.dataset)
    root = Path(opts.root)
    dataset.check_root(root)
    if any(v < 1 for v in opts.views):
        raise EvaluationError(f"--views values must be >= 1 (1 = single frame), got {list(opts.views)}")
    # every file it reads is an input: the output may be, contain or lie inside none of them
    inputs = [root, *(Path(x) for x in (opts.split, opts.gt_depths) if x), *map(Path, opts.pose_splits)]
    inputs.append(Path(opts.checkpoint) if opts.checkpoint else default_weights_path())
    check_output(opts.out, WRITTEN_BY, inputs=inputs, overwrite=opts.overwrite)
    entries = read_split(opts.split) if opts.split else dataset.default_split(root, "test")
    if not entries:
        raise EvaluationError(f"{root}: no frames with ground-truth depth to evaluate on")
    max_depth = dataset.max_depth if opts.max_depth is None else float(opts.max_depth)
    gt = read_exported_depth(Path(opts.gt_depths), entries) if opts.gt_depths else None
    device = pick_device(opts.device)
    loaded = None
    if predictor is None:
        loaded = load_model(opts.checkpoint, device)
        if loaded.single_frame and any(v > 1 for v in opts.views):
            raise EvaluationError(f"{loaded.checkpoint}: a single-frame teacher; evaluate it with --views 1")
        predictor = model_predictor(loaded, device)
    method = opts.method or (Path(loaded.checkpoint).stem if loaded and loaded.checkpoint else "model")
    views = tuple(sorted(set(int(v) for v in opts.views)))
    predictions: dict | None = {} if opts.save_predictions else None
    samples: list = []
    depth = depth_rows(
        dataset,
        root,
        entries,
        predictor,
        views,
        opts.min_depth,
        max_depth,
        gt,
        opts.progress,
        predictions,
        samples,
    )
    pose = []
    if opts.poses and loaded is not None and not loaded.single_frame:
        pose = pose_rows(dataset, root, list(opts.pose_splits), loaded, device, opts.progress)
    metrics = {
        "depth": depth,
        "pose": pose,
        "settings": {
            "dataset": dataset.name,
            "dataset_title": dataset.title,
            "root": str(root.absolute()),
            "split": str(opts.split) if opts.split else None,
            "n_split_frames": len(entries),
            "gt_depths": str(opts.gt_depths) if opts.gt_depths else None,
            "views": list(views),
            "min_depth": opts.min_depth,
            "max_depth": max_depth,
            "method": method,
            "model": loaded.record() if loaded is not None else None,
        },
    }
    tmp = temporary_output(opts.out)
    try:
        write_json(tmp / "metrics.json", metrics)
        (tmp / "tables.txt").write_text(format_dataset_tables(metrics) + "\n")
        (tmp / "tables.tex").write_text(latex_rows(metrics) + "\n")
        if samples:
            cv2.imwrite(str(tmp / "samples.png"), cv2.cvtColor(samples_figure(samples), cv2.COLOR_RGB2BGR))
        for v, preds in (predictions or {}).items():
            shape = next((p.shape for p in preds if p is not None), (0, 0))
            stack = np.stack([p if p is not None else np.zeros(shape, np.float32) for p in preds])
            np.savez_compressed(tmp / f"predictions_V{v}.npz", data=stack.astype(np.float32))
        finish_output(tmp, opts.out, WRITTEN_BY)
    except BaseException:
        remove_tree(tmp)
        raise
    return metrics
