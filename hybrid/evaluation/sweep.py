"""The sweep over the number of test frames V: inference re-run with the reconstruction's model for each V,
scored on the frames that have V earlier frames (the paper's "V test frames" per target)."""

from __future__ import annotations

import logging
from collections.abc import Sequence as SequenceABC

from hybrid.data.sequence import Sequence
from hybrid.errors import HybridError
from hybrid.evaluation.depth import evaluate_depth, sparse_scores
from hybrid.evaluation.inputs import GroundTruth, Reconstruction
from hybrid.models import pick_device, student_from_record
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
) -> dict:
    """Depth scores for each number of test frames V in ``values`` (V counts the target: V = 1 is single-frame
    use; V frames are the target and V - 1 cached earlier frames), each on the frames that have V - 1 earlier
    frames. Returns ``{"results": [...], "skipped": [...]}``; what cannot be done is said in ``notes``."""
    n = len(frames)
    out: dict = {"results": [], "skipped": []}
    values = sorted(set(int(v) for v in values))
    bad = [v for v in values if v < 1]
    if bad:
        raise ValueError(f"numbers of test frames V must be >= 1, got {bad}")
    todo = [v for v in values if v <= n]
    for v in values:
        if v > n:
            reason = f"needs at least {v} frames; the sequence has {n}"
            out["skipped"].append({"V": v, "reason": reason})
            logger.warning("sweep: V = %d skipped: %s", v, reason)
    if not todo:
        return out
    if not gt.sequence.has_depth and sfm_points is None:
        notes.append("frame sweep skipped: the ground truth has neither dense depth nor SfM points")
        return out
    try:
        device = pick_device(device)
        loaded = student_from_record(rec.info["model"], device)
    except HybridError as e:
        notes.append(f"frame sweep skipped: the reconstruction's model cannot be loaded ({e})")
        logger.warning(notes[-1])
        return out
    W, H = rec.info["network_size"]
    plan = plan_frames(frames, W, H)
    for v in todo:
        first = v - 1  # the first frame that has V - 1 earlier frames
        stream = (
            (i, r["depth_full"])
            for i, r in run_inference(loaded.model, plan, v - 1, device, (), progress, desc=f"sweep V={v}")
            if i >= first
        )
        if gt.sequence.has_depth:
            preds = (d for _, d in stream)
            gts = (gt.sequence.depth(i) for i in range(first, n))
            masks = None if gt.sequence.mask is None else (gt.sequence.mask for _ in range(first, n))
            row = evaluate_depth(gts, preds, masks, min_depth, max_depth)
            kind = "dense"
        else:
            cache = dict(stream)
            row = sparse_scores(cache.__getitem__, {i: p for i, p in sfm_points.items() if i >= first})
            kind = "SfM points"
        out["results"].append({"V": v, "kind": kind, "first_frame": first, **row})
    return out
