"""The training batch: one contract for whoever builds it (``hybrid.data.samples.TripletDataset``), the models
that read it (``learning.model``, ``learning.teacher``) and the tests.

A batch is a dict of tensors collated from samples; a sample's shapes are the batch's without the leading
``B``. Symbols: ``B`` batch, ``F`` frames (target first, then t-1, t+1, further lookup frames), ``S`` loss
sources (t-1, t+1), ``V`` cost-volume lookup frames, ``N`` keypoints, ``P`` pose-prior correspondences, ``Q`` sparse
structure-from-motion points,
``H, W`` the network's input size. Networks see ``images_aug``; losses compare ``images``.

``depth_gt`` is always present (zeros where a sequence has no depth) with ``depth_gt_valid``, so that a batch
mixing sequences with and without ground truth collates. The keypoint keys are present when the dataset
selects keypoints (the patch losses), the ``pose_prior*`` keys when it computes classical two-view poses,
the ``pose_gt*`` keys when asked for ground-truth poses (oracle experiments; never used in training).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

__all__ = [
    "BatchField",
    "BATCH_FIELDS",
    "ALWAYS_PRESENT",
    "MODEL_KEYS",
    "KEYPOINT_KEYS",
    "POSE_PRIOR_KEYS",
    "SPARSE_KEYS",
    "check_batch",
]


@dataclass(frozen=True)
class BatchField:
    """One key of the batch: its shape (symbols, comma-separated), dtype kind and meaning."""

    shape: str
    dtype: str  # "float", "bool" or "int"
    doc: str
    optional: bool = False


BATCH_FIELDS: dict[str, BatchField] = {
    "images": BatchField("B,F,3,H,W", "float", "frames in [0, 1] at `offsets`, target first"),
    "images_aug": BatchField("B,F,3,H,W", "float", "the same frames after one colour jitter per sample"),
    "offsets": BatchField("B,F", "int", "frame offsets from the target (0, -1, 1, -2, ...), same for all B"),
    "loss_sources": BatchField("B,S", "int", "indices into the frames that the losses warp from"),
    "lookup": BatchField("B,V", "int", "indices into the frames of the cost-volume frames"),
    "lookup_valid": BatchField("B,V", "bool", "False for a lookup frame before the start of the sequence"),
    "static": BatchField("B", "bool", "ManyDepth: lookup frames replaced by the target, identity pose"),
    "zero_cv": BatchField("B", "bool", "ManyDepth: cost volume zeroed"),
    "K": BatchField("B,3,3", "float", "intrinsics in pixels of the frames"),
    "mask": BatchField("B,1,H,W", "float", "field of view (1 = valid pixel)"),
    "index": BatchField("B", "int", "the sample's index in its dataset"),
    "frame_step": BatchField("B", "int", "k of frames t-k, t, t+k"),
    "depth_gt": BatchField("B,1,H,W", "float", "ground-truth depth of the target in mm, 0 where unknown"),
    "depth_gt_valid": BatchField("B,1,H,W", "bool", "where depth_gt holds a measurement"),
    "keypoints_xy": BatchField("B,N,2", "float", "DSO keypoints (x, y) of the target, padded", True),
    "keypoints_valid": BatchField("B,N", "bool", "which keypoints are real (not padding)", True),
    "pose_prior": BatchField(
        "B,S,4,4", "float", "two-view src_from_tgt of the loss sources, unit length", True
    ),
    "pose_prior_valid": BatchField("B,S", "bool", "the two-view check trusts the pose", True),
    "pose_prior_points": BatchField("B,S,2,P,2", "float", "its correspondences: target, source pixels", True),
    "pose_prior_weights": BatchField("B,S,P", "float", "1 for a correspondence, 0 for padding", True),
    "sparse_xy": BatchField("B,Q,2", "float", "structure-from-motion points seen in the target (x, y)", True),
    "sparse_depth": BatchField(
        "B,Q", "float", "their depths in the target, in the reconstruction's unit", True
    ),
    "sparse_valid": BatchField("B,Q", "bool", "which points are real (not padding)", True),
    "pose_gt": BatchField("B,S,4,4", "float", "ground-truth src_from_tgt of the loss sources (probes)", True),
    "pose_gt_valid": BatchField("B,S", "bool", "the sequence has ground-truth poses", True),
}
ALWAYS_PRESENT = tuple(k for k, f in BATCH_FIELDS.items() if not f.optional)  # in every dataset's batch
# What the student's training step reads (plus the keypoints for a patch loss, the prior for its terms).
MODEL_KEYS = (
    "images",
    "images_aug",
    "offsets",
    "loss_sources",
    "lookup",
    "lookup_valid",
    "static",
    "zero_cv",
    "K",
    "mask",
)
KEYPOINT_KEYS = ("keypoints_xy", "keypoints_valid")
POSE_PRIOR_KEYS = ("pose_prior", "pose_prior_valid", "pose_prior_points", "pose_prior_weights")
SPARSE_KEYS = ("sparse_xy", "sparse_depth", "sparse_valid")

_KINDS = {
    "float": lambda t: t.is_floating_point(),
    "bool": lambda t: t.dtype == torch.bool,
    "int": lambda t: not t.is_floating_point() and not t.is_complex() and t.dtype != torch.bool,
}


def check_batch(
    batch: Mapping[str, torch.Tensor], require: tuple[str, ...] = ALWAYS_PRESENT, batched: bool = True
) -> None:
    """Raise ValueError naming the key when ``batch`` breaks the contract: an unknown key, a missing one of
    ``require``, a wrong dtype kind, or a shape whose symbols disagree with another key's. ``batched=False``
    checks one sample (shapes without ``B``)."""
    unknown = sorted(set(batch) - set(BATCH_FIELDS))
    if unknown:
        raise ValueError(f"batch has unknown keys {unknown} (known: {', '.join(BATCH_FIELDS)})")
    missing = [k for k in require if k not in batch]
    if missing:
        raise ValueError(f"batch lacks {missing}")
    sizes: dict[str, tuple[int, str]] = {}
    for key, value in batch.items():
        spec = BATCH_FIELDS[key]
        symbols = spec.shape.split(",")[0 if batched else 1 :]
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"batch[{key!r}] must be a tensor, got {type(value).__name__}")
        if not _KINDS[spec.dtype](value):
            raise ValueError(f"batch[{key!r}] must be a {spec.dtype} tensor, got {value.dtype}")
        if value.ndim != len(symbols):
            raise ValueError(f"batch[{key!r}] must be {','.join(symbols)}, got shape {tuple(value.shape)}")
        for symbol, size in zip(symbols, value.shape):
            if symbol.isdigit():
                if int(symbol) != size:
                    raise ValueError(f"batch[{key!r}] must be {','.join(symbols)}, got {tuple(value.shape)}")
                continue
            seen = sizes.setdefault(symbol, (size, key))
            if seen[0] != size:
                raise ValueError(
                    f"batch[{key!r}] has {symbol} = {size} but batch[{seen[1]!r}] has {symbol} = {seen[0]}"
                )
