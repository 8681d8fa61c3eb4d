"""What the experiments share: the held-out synthetic sequences, frames as tensors, the results folder."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from geometry.synthetic import (
    HELD_OUT_SEEDS,
    Appearance,
    SyntheticSequence,
    held_out_scene,
    render_sequence,
)

RESULTS = Path(__file__).resolve().parent / "results"


def held_out_sequences(
    size: tuple[int, int],
    frames: int,
    count: int = len(HELD_OUT_SEEDS),
    only: Sequence[int] | None = None,
    **appearance_overrides,
) -> list[SyntheticSequence]:
    """The first ``count`` held-out sequences (``geometry.synthetic.HELD_OUT_SEEDS``, lumen and surface
    alternating), or those at the indices ``only``, at ``size`` (W, H), ``frames`` frames each; keyword
    overrides change single appearance fields of every sequence (``geometry.synthetic.Appearance``, e.g.
    ``specular=0``)."""
    if not 1 <= count <= len(HELD_OUT_SEEDS):
        raise ValueError(f"there are {len(HELD_OUT_SEEDS)} held-out sequences, asked for {count}")
    indices = range(count) if only is None else list(only)
    if not indices or not all(0 <= i < len(HELD_OUT_SEEDS) for i in indices):
        raise ValueError(f"held-out sequence indices must lie in 0..{len(HELD_OUT_SEEDS) - 1}, got {indices}")
    return [
        render_sequence(
            scene=held_out_scene(i), frames=frames, size=size, seed=HELD_OUT_SEEDS[i], **appearance_overrides
        )
        for i in indices
    ]


def frames_tensor(images: np.ndarray) -> torch.Tensor:
    """RGB uint8 ``N,H,W,3`` -> float ``N,3,H,W`` in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255


def add_output_argument(parser: argparse.ArgumentParser, name: str) -> None:
    """``--out`` (default ``experiments/results/NAME.json``) and ``--threads``."""
    parser.add_argument("--out", type=Path, default=RESULTS / f"{name}.json", help="results JSON")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")


def add_appearance_argument(parser: argparse.ArgumentParser) -> None:
    """``--appearance FIELD=VALUE ...``: rendering overrides of ``geometry.synthetic.Appearance``; read them
    with :func:`appearance_overrides`."""
    parser.add_argument(
        "--appearance",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="rendering overrides of geometry.synthetic.Appearance (e.g. specular=0 shadowing=0): which image "
        "effect moves the result",
    )


def appearance_overrides(parser: argparse.ArgumentParser, items: Sequence[str]) -> dict[str, float]:
    """``FIELD=VALUE`` strings -> keyword overrides for :func:`held_out_sequences`; a bad one is a usage
    error of ``parser``."""
    overrides = {}
    for item in items:
        key, sep, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = None
        if not sep or key not in Appearance.__dataclass_fields__ or number is None:
            parser.error(
                f"--appearance takes FIELD=VALUE with a field of geometry.synthetic.Appearance and a number, "
                f"got {item!r}"
            )
        overrides[key] = number
    return overrides


def bootstrap_over_sequences(values, weights, draws: int = 10000, seed: int = 0) -> list[float]:
    """95% interval of the ``weights``-weighted mean of per-sequence ``values``, resampling whole sequences
    (consecutive frames of one sequence are not independent, so an interval over frames is too narrow)."""
    v, w = np.asarray(values, float), np.asarray(weights, float)
    idx = np.random.default_rng(seed).integers(0, len(v), (draws, len(v)))
    means = (v[idx] * w[idx]).sum(1) / w[idx].sum(1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]
