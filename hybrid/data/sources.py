"""Training data by name: ``--data`` entries (sequence folders, videos, folders of sequence folders, or
registry names such as ``synthetic[:lumen|:surface]``) -> sequences.

``synthetic`` renders ``data.synth_sequences`` sequences of ``data.synth_frames`` frames at the training size
with seeds ``seed, seed + 1, ...`` (alternating lumen and surface unless one family is named); the
held-out evaluation seeds (``geometry.synthetic.HELD_OUT_SEEDS``) lie far above them. The datasets issue
adds SCARED, Hamlyn, ... to :data:`DATA_SOURCES`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from geometry.synthetic import SCENES, render_sequence
from hybrid.config import TrainConfig
from hybrid.data.readers import read_sequence
from hybrid.data.sequence import Sequence
from hybrid.errors import SequenceError

__all__ = ["DATA_SOURCES", "load_sequences", "synthetic_sequences", "folder_sequences"]


def synthetic_sequences(spec: str, cfg: TrainConfig) -> list[Sequence]:
    """Sequences for ``synthetic``, ``synthetic:lumen`` or ``synthetic:surface`` (rendered in memory)."""
    _, _, scene = spec.partition(":")
    scenes = [scene] if scene else list(SCENES)
    if any(s not in SCENES for s in scenes):
        raise SequenceError(
            f"{spec}: unknown synthetic scene (use synthetic, synthetic:lumen, synthetic:surface)"
        )
    out = []
    for i in range(cfg.data.synth_sequences):
        scene_i = scenes[i % len(scenes)]
        r = render_sequence(
            scene=scene_i,
            frames=cfg.data.synth_frames,
            size=(cfg.data.width, cfg.data.height),
            seed=cfg.seed + i,
        )
        out.append(
            Sequence(
                images=r.images,
                K=r.K,
                depths=r.depths,
                world_from_camera=r.world_from_camera,
                mask=r.mask,
                name=f"synthetic-{scene_i}-{cfg.seed + i}",
            )
        )
    return out


def folder_sequences(spec: str, cfg: TrainConfig | None = None) -> list[Sequence]:
    """The sequence at ``spec`` (folder, video, sinus folder), or every sequence folder inside it."""
    path = Path(spec)
    if not path.exists():
        raise SequenceError(f"{path}: data path does not exist")
    try:
        return [read_sequence(path)]
    except SequenceError as first:
        subs = sorted(p for p in path.iterdir() if p.is_dir()) if path.is_dir() else []
        seqs = []
        for sub in subs:
            try:
                seqs.append(read_sequence(sub))
            except SequenceError:
                continue
        if not seqs:
            raise first from None
        return seqs


DATA_SOURCES: dict[str, Callable[[str, TrainConfig], list[Sequence]]] = {"synthetic": synthetic_sequences}


def load_sequences(specs: list[str], cfg: TrainConfig) -> list[Sequence]:
    """Sequences for ``--data`` entries (registry names like ``synthetic:lumen``, or paths)."""
    if not specs:
        raise SequenceError("--data: no data given")
    seqs: list[Sequence] = []
    for spec in specs:
        loader = DATA_SOURCES.get(spec.split(":", 1)[0])
        seqs.extend(loader(spec, cfg) if loader and not Path(spec).exists() else folder_sequences(spec, cfg))
    return seqs
