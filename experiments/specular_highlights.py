"""How much of a frame is specular highlight, and how many keypoints sit on one: the real sinus sequence
against the held-out renders, with a picture.

A highlight is where the wet surface mirrors the light guide (``geometry.photometric.specular_mask``: every
channel at least ``--threshold``, grown by ``W / 64`` pixels). It moves with the camera, not with the tissue,
so no depth warps it onto itself; DSO's gradient keypoints are drawn to its edges. ``loss.specular_threshold``
leaves highlights out of the photometric terms and keeps keypoints off them (docs/multi_frame.md 3d).

    python -m experiments.specular_highlights [--size 128x96] [--threshold 0.9] [--keypoints 384]
        [--sinus DIR] [--figure docs/images/specular_highlights.png]
        [--out experiments/results/specular_highlights.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import torch

from experiments.common import add_output_argument, frames_tensor, held_out_sequences
from geometry.keypoints import select_keypoints
from geometry.photometric import specular_mask
from hybrid.cli import size_argument
from hybrid.data.sinus import read_sinus
from hybrid.io import write_json

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SINUS = Path(__file__).resolve().parents[2] / "shared" / "data" / "sinus-liu-seg13"
FIGURE = Path(__file__).resolve().parents[1] / "docs" / "images" / "specular_highlights.png"


def highlight_stats(images: torch.Tensor, threshold: float, keypoints: int) -> tuple[dict, tuple]:
    """Shares over frames ``N,3,H,W``: of pixels that are highlights (bare and grown), and of the unmasked
    DSO keypoints that fall on a grown highlight. Also returns the first frame's (mask, keypoints, on)."""
    bare = specular_mask(images, threshold, radius=0)
    grown = specular_mask(images, threshold)
    kp, kv = select_keypoints(images, keypoints, seed=0)
    ix = kp.round().long()
    on = grown[torch.arange(len(images))[:, None], 0, ix[..., 1], ix[..., 0]] & kv
    stats = {
        "highlight_share": float(bare.float().mean()),
        "grown_share": float(grown.float().mean()),
        "keypoints_on_highlights": float(on.sum() / kv.sum().clamp(min=1)),
    }
    return stats, (grown[0, 0].numpy(), kp[0][kv[0]].numpy(), on[0][kv[0]].numpy())


def _panel(ax, image: np.ndarray, example: tuple, title: str) -> None:
    mask, kp, on = example
    shown = image.astype(np.float32) / 255
    shown[mask] = 0.5 * shown[mask] + 0.5 * np.array([1.0, 0.0, 1.0])
    ax.imshow(shown)
    ax.scatter(kp[~on, 0], kp[~on, 1], s=4, c="lime", linewidths=0)
    ax.scatter(kp[on, 0], kp[on, 1], s=6, c="red", linewidths=0)
    ax.set_title(title, fontsize=8)
    ax.axis("off")


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=size_argument(), default=(128, 96), help="WxH the frames are measured at")
    p.add_argument("--threshold", type=float, default=0.9)
    p.add_argument("--keypoints", type=int, default=384)
    p.add_argument("--frames", type=int, default=20, help="frames of each held-out render")
    p.add_argument("--sinus", type=Path, default=SINUS, help="a sinus SfM folder (skipped when absent)")
    p.add_argument("--figure", type=Path, default=FIGURE)
    add_output_argument(p, "specular_highlights")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    W, H = args.size
    rows, examples = {}, []
    if args.sinus.is_dir():
        real = read_sinus(args.sinus).sequence
        frames = np.stack(
            [cv2.resize(real.image(i), (W, H), interpolation=cv2.INTER_AREA) for i in range(len(real))]
        )
        stats, example = highlight_stats(frames_tensor(frames), args.threshold, args.keypoints)
        rows[f"real: {args.sinus.name}"] = stats
        examples.append((frames[0], example, f"real {args.sinus.name}"))
    for seq in held_out_sequences((W, H), args.frames):
        stats, example = highlight_stats(frames_tensor(seq.images), args.threshold, args.keypoints)
        rows[f"rendered: {seq.scene}-{seq.seed}"] = stats
        examples.append((seq.images[0], example, f"rendered {seq.scene}-{seq.seed}"))
    for name, s in rows.items():
        print(
            f"{name:28s} highlights {100 * s['highlight_share']:5.2f}% (grown {100 * s['grown_share']:5.2f}%), "
            f"keypoints on them {100 * s['keypoints_on_highlights']:5.1f}%"
        )
    fig, axes = plt.subplots(1, len(examples), figsize=(2.4 * len(examples), 2.4 * H / W + 0.4))
    for ax, (image, example, title) in zip(np.atleast_1d(axes), examples):
        _panel(ax, image, example, title)
    fig.suptitle("specular highlights (magenta, grown) and DSO keypoints (red: on a highlight)", fontsize=9)
    fig.tight_layout()
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=110)
    plt.close(fig)
    report = {"size": [W, H], "threshold": args.threshold, "keypoints": args.keypoints, "sequences": rows}
    write_json(args.out, report)
    print(f"wrote {args.out} and {args.figure}")
    return report


if __name__ == "__main__":
    main()
