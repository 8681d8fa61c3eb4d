"""Is the self-supervised student held back by its poses or by its losses? The student stage trained as
``hybrid.train --stage student`` does, except that every pose it warps with is the ground truth: the cost
volume's lookup pose and the poses of the photometric term (so the depth takes the true millimetre scale and
the cost volume's planes mean the same depths as the network's output). Nothing else changes: the same
teacher, cross-teaching, augmentations and overrides.

If this student still scores the same with its cost volume zeroed (``experiments.probe_cost_volume``) and no
better than its teacher, no pose estimate, however good, makes the cost volume matter at this setting, and
the losses are what is missing; if it beats the teacher through its cost volume, the poses are.

    python -m experiments.student_oracle_poses --teacher TEACHER_CKPT --out RUN_DIR [--preset cpu]
        [--data synthetic] [--set KEY=VALUE ...]

It writes a run directory like ``hybrid.train``'s (``RUN_DIR/checkpoints/student.pt``), to be scored by
``experiments.accuracy_synthetic`` (V = 1: its single-frame depth) and ``experiments.probe_cost_volume``
(its cost volume from ground-truth poses against zeros). Synthetic data only: real videos have no true poses.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
from pathlib import Path
from unittest import mock

import torch

from hybrid.training import run
from hybrid.training.run import TrainOptions, run_training
from learning.model import MultiFrameDepthModel


def true_lookup_poses(batch: dict, src_from_tgt: torch.Tensor) -> torch.Tensor:
    """``src_from_tgt`` ``B,V,4,4`` of the lookup frames with each replaced by its ground-truth pose.

    The dataset gives true poses for the loss sources (t-k, t+k) only, so every lookup frame must be one of
    them (``data.num_lookup=1``: the lookup is t-k)."""
    lookup = batch["lookup"][0].tolist()
    sources = batch["loss_sources"][0].tolist()
    if not set(lookup) <= set(sources):
        raise ValueError("the oracle needs data.num_lookup=1 (ground truth exists for t-k and t+k only)")
    if not bool(batch["pose_gt_valid"].all()):
        raise ValueError("the oracle needs sequences with ground-truth poses (synthetic data)")
    truth = batch["pose_gt"][:, [sources.index(i) for i in lookup]]
    return truth.to(src_from_tgt.dtype)


@contextlib.contextmanager
def ground_truth_poses():
    """While active, training datasets carry ``pose_gt`` and the student warps (cost volume and photometric
    term) with it instead of its PoseNet's or the fitted two-view poses."""
    build_dataset = run.build_dataset
    cost_volume_inputs = MultiFrameDepthModel.cost_volume_inputs

    def dataset_with_truth(sequences, cfg):
        dataset = build_dataset(sequences, cfg)
        dataset.ground_truth_poses = True
        return dataset

    def oracle_cost_volume_inputs(self, batch, images_aug, poses):
        sources, src_from_tgt, valid, zero_cv = cost_volume_inputs(self, batch, images_aug, poses)
        return sources, true_lookup_poses(batch, src_from_tgt), valid, zero_cv

    def oracle_photometric_poses(self, batch, outputs, poses):
        return batch["pose_gt"].to(batch["images"].dtype), None, None

    with (
        mock.patch.object(run, "build_dataset", dataset_with_truth),
        mock.patch.object(MultiFrameDepthModel, "cost_volume_inputs", oracle_cost_volume_inputs),
        mock.patch.object(MultiFrameDepthModel, "photometric_poses", oracle_photometric_poses),
    ):
        yield


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--teacher", type=Path, help="the trained teacher (teacher.pt); needed for cross-teaching")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--data", nargs="+", default=["synthetic"])
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    opts = TrainOptions(
        data=args.data,
        out=args.out,
        preset=args.preset,
        stage="student",
        overrides=args.overrides,
        overwrite=args.overwrite,
        teacher=args.teacher,
    )
    with ground_truth_poses():
        return run_training(opts)


if __name__ == "__main__":
    main()
