"""The sweep over the number of test frames V: inference re-run with the reconstruction's model for each V,
scored on the frames that have V - 1 earlier frames (the paper's "V test frames" per target), with the
single-frame teacher's scores on the same frames beside each row when a teacher checkpoint is given."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence as SequenceABC

from hybrid.data.sequence import Sequence
from hybrid.errors import HybridError
from hybrid.evaluation.depth import evaluate_depth, sparse_scores
from hybrid.evaluation.inputs import GroundTruth, Reconstruction
from hybrid.models import load_model, model_from_record, pick_device
from hybrid.reconstruction.frames import plan_frames
from hybrid.reconstruction.streaming import run_inference

__all__ = ["frame_sweep"]

logger = logging.getLogger(__name__)


def frame_sweep(
    rec: Reconstruction,
    frames: Sequence,
    gt: GroundTruth,
    values: SequenceABC[int],
    notes: list[str],
    sfm_points: dict | None,
    min_depth: float = 1e-3,
    max_depth: float = 150.0,
    device: str | None = None,
    progress: bool = True,
    teacher: str | os.PathLike | None = None,
) -> dict:
    """Depth scores for each number of test frames V in ``values`` (V counts the target: V = 1 is single-frame
    use; V frames are the target and V - 1 cached earlier frames, chosen as the reconstruction chose them),
    each on the frames that have V - 1 earlier frames. With ``teacher`` (a teacher checkpoint), each row also
    holds that single-frame model's scores on the same frames (``"teacher"``). Returns ``{"results": [...],
    "skipped": [...]}``; what cannot be done is said in ``notes``."""
    n = len(frames)
    out: dict = {"results": [], "skipped": []}
    values = sorted(set(int(v) for v in values))
    bad = [v for v in values if v < 1]
    if bad:
        raise ValueError(f"numbers of test frames V must be >= 1, got {bad}")
    try:
        device = pick_device(device)
        loaded = model_from_record(rec.info["model"], device) if values else None
    except HybridError as e:
        notes.append(f"frame sweep skipped: the reconstruction's model cannot be loaded ({e})")
        logger.warning(notes[-1])
        return out
    todo = []
    for v in values:
        reason = None
        if v > n:
            reason = f"needs at least {v} frames; the sequence has {n}"
        elif v > 1 and loaded.single_frame:
            reason = "the reconstruction's model is single-frame (a teacher checkpoint)"
        if reason:
            out["skipped"].append({"V": v, "reason": reason})
            logger.warning("sweep: V = %d skipped: %s", v, reason)
        else:
            todo.append(v)
    if not todo:
        return out
    if not gt.sequence.has_depth and sfm_points is None:
        notes.append("frame sweep skipped: the ground truth has neither dense depth nor SfM points")
        return out
    single = load_model(teacher, device, kinds=("teacher",)) if teacher else None
    W, H = rec.info["network_size"]
    plan = plan_frames(frames, W, H)
    lookup = rec.info.get("lookup", 1)

    def score(model, num_sources: int, first: int, desc: str) -> tuple[str, dict]:
        """``model`` with ``num_sources`` lookup frames, scored on frames ``first`` onwards."""
        inference = run_inference(model, plan, num_sources, device, (), progress, desc=desc, lookup=lookup)
        stream = ((i, r["depth_full"]) for i, r in inference if i >= first)
        if gt.sequence.has_depth:
            preds = (d for _, d in stream)
            gts = (gt.sequence.depth(i) for i in range(first, n))
            masks = None if gt.sequence.mask is None else (gt.sequence.mask for _ in range(first, n))
            return "dense", evaluate_depth(gts, preds, masks, min_depth, max_depth)
        cache = dict(stream)
        return "SfM points", sparse_scores(
            cache.__getitem__, {i: p for i, p in sfm_points.items() if i >= first}
        )

    for v in todo:
        first = v - 1  # the first frame that has V - 1 earlier frames
        kind, row = score(loaded.model, v - 1, first, f"sweep V={v}")
        result = {"V": v, "kind": kind, "first_frame": v - 1, **row}
        if single is not None:
            result["teacher"] = score(single.model, 0, first, f"teacher, frames of V={v}")[1]
        out["results"].append(result)
    if single is not None:
        out["teacher_checkpoint"] = str(single.checkpoint)
    return out
