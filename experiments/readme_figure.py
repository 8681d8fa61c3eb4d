"""The README's picture: a real frame, its predicted depth, the camera trajectory and the fused point cloud,
from one ``hybrid.reconstruct`` run (by default on the first frames of the real sinus sequence in
``../shared``).

    python -m experiments.readme_figure --checkpoint runs/cpu/checkpoints/student.pt
        [--sequence ../shared/data/sinus-liu-seg13] [--max-frames 20] [--out docs/images/sinus_reconstruction.png]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from geometry.camera import read_tum  # noqa: E402
from geometry.pointcloud import read_ply  # noqa: E402
from hybrid.data.readers import read_sequence  # noqa: E402
from hybrid.reconstruction.pipeline import ReconstructOptions, reconstruct  # noqa: E402
from hybrid.reconstruction.report import INFO_NAME  # noqa: E402
from hybrid.report import cloud_view  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SINUS = REPO.parent / "shared" / "data" / "sinus-liu-seg13"


def figure(recon: Path, sequence: Path, frame: int, out: Path) -> Path:
    """Compose the four panels of the reconstruction folder ``recon`` into ``out`` (PNG)."""
    info = json.loads((recon / INFO_NAME).read_text())
    seq = read_sequence(sequence)
    x0, y0, w, h = info["crop"]
    image = seq.image(frame)[y0 : y0 + h, x0 : x0 + w]
    vis = plt.imread(recon / "depth_vis" / f"{frame:06d}.png")[y0 : y0 + h, x0 : x0 + w]
    _, poses = read_tum(recon / "poses.txt")
    points, colours = read_ply(recon / "cloud.ply")
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.2), gridspec_kw={"width_ratios": [1, 1, 1, 1.2]})
    axes[0].imshow(image)
    axes[0].set_title(f"frame {frame} ({info['sequence_name']})")
    axes[1].imshow(vis)
    axes[1].set_title("predicted depth (bright = near)")
    for ax in axes[:2]:
        ax.axis("off")
    centres = poses[:, :3, 3]
    axes[2].plot(centres[:, 0], centres[:, 2], "-o", ms=2)
    axes[2].plot(centres[:1, 0], centres[:1, 2], "o", color="black", ms=5, label="first frame")
    axes[2].set_title(f"camera path, {len(poses)} frames (top view)")
    axes[2].set_xlabel("x (model units)")
    axes[2].set_ylabel("z (model units)")
    axes[2].set_aspect("equal", adjustable="datalim")
    axes[2].legend(loc="best", fontsize=8)
    cloud_view(points, colours, axes[3])
    axes[3].set_title(f"fused cloud, {len(points):,} points")
    model = info["model"]
    fig.suptitle(
        f"hybrid.reconstruct, V = {info['num_sources'] + 1}, model: {model['source']}"
        + (f" (step {model['step']}, preset {model['preset']})" if model.get("step") is not None else ""),
        fontsize=10,
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--checkpoint", type=Path, help="student checkpoint (default: the installed default weights)"
    )
    p.add_argument("--sequence", type=Path, default=SINUS)
    p.add_argument("--max-frames", type=int, default=20)
    p.add_argument("--frame", type=int, default=10, help="the frame shown")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "images" / "sinus_reconstruction.png")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="readme-figure-") as tmp:
        recon = Path(tmp) / "reconstruction"
        reconstruct(
            ReconstructOptions(
                sequence=args.sequence, out=recon, checkpoint=args.checkpoint, max_frames=args.max_frames
            )
        )
        path = figure(recon, args.sequence, min(args.frame, args.max_frames - 1), args.out)
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
