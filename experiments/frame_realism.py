"""Do rendered frames pass for real? ``tools/frame_stats.py`` (in ../shared) on the generator's defaults, for
every seed of each family, against the envelope of the real sinus sequences; and a side-by-side picture of
real and rendered frames.

    python -m experiments.frame_realism [--seeds 10] [--frames 20] [--size 320x256] [--fov-seeds 2]
        [--tool ../shared/tools/frame_stats.py] [--sinus DIR] [--figure docs/images/real_vs_rendered.png]
        [--out experiments/results/frame_realism.json]

The envelope is that of the two real sinus sequences of ``../shared/DESIGN.md``: seg13 (r/g 1.72, sat 0.6%,
dark 2.7%, flat 50%, flicker 4.8%) and another one (1.62, 2.8%, 7%, 60%, 13.5%). ``centre/rim`` is reported
but not judged (one real value only: 0.94 on seg13). ``--fov-seeds`` adds that many seeds of each family on
a 16:9 frame (448x252) with a round field of view (``--fov-mask``), measured inside the mask.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import re
import tempfile
import time
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np

from experiments.common import add_output_argument
from geometry.synthetic import SCENES, render_sequence
from hybrid.cli import size_argument
from hybrid.io import write_json

SHARED = Path(__file__).resolve().parents[2] / "shared"
TOOL = SHARED / "tools" / "frame_stats.py"
SINUS = SHARED / "data" / "sinus-liu-seg13"
#: [low, high] of each judged statistic over the real sinus sequences (DESIGN.md).
ENVELOPE = {
    "r/g": (1.62, 1.72),
    "sat": (0.006, 0.028),
    "dark": (0.027, 0.07),
    "flat": (0.50, 0.60),
    "flicker": (0.048, 0.135),
}
WIDE = (448, 252)  # 16:9, for the round field of view
_FIELD = re.compile(r"([a-z][a-z0-9/]*)=([-+0-9.]+)(?=\s|$)")


def load_tool(path: str | Path = TOOL) -> ModuleType:
    """``frame_stats.py`` as a module, loaded by path; a clear error when it is not there."""
    path = Path(path)
    if not path.is_file():
        raise SystemExit(
            f"frame_stats tool not found at {path}: pass --tool PATH (it lives in ../shared/tools)"
        )
    spec = importlib.util.spec_from_file_location("frame_stats", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def measure(tool: ModuleType, folder: str | Path) -> dict[str, float]:
    """The tool's figures for one folder (its printed line, parsed): frames, r/g, centre/rim, sat, dark,
    flat, grad50, flicker."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        tool.stats(str(folder))
    line = out.getvalue().strip().splitlines()[-1]
    return {k: float(v) for k, v in _FIELD.findall(line.split(": ", 1)[1])}


def write_frames(folder: Path, images: np.ndarray, mask: np.ndarray | None) -> Path:
    """A minimal sequence folder (images/*.png, mask.png) that the tool reads."""
    (folder / "images").mkdir(parents=True)
    for i, im in enumerate(images):
        cv2.imwrite(str(folder / "images" / f"{i:06d}.png"), im[:, :, ::-1])
    if mask is not None:
        cv2.imwrite(str(folder / "mask.png"), mask.astype(np.uint8) * 255)
    return folder


def judge(stats: dict[str, float]) -> dict[str, bool]:
    """Whether each statistic of :data:`ENVELOPE` lies inside it."""
    return {k: bool(lo <= stats[k] <= hi) for k, (lo, hi) in ENVELOPE.items()}


def render_and_measure(tool, scene: str, seed: int, frames: int, size, fov_mask: bool = False) -> dict:
    """Render one sequence with the defaults and measure it; a result row."""
    t0 = time.perf_counter()
    seq = render_sequence(scene, frames=frames, size=size, seed=seed, fov_mask=fov_mask)
    seconds = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="realism-") as tmp:
        stats = measure(tool, write_frames(Path(tmp) / "seq", seq.images, seq.mask))
    inside = judge(stats)
    return {
        "scene": scene,
        "seed": seed,
        "size": list(size),
        "fov_mask": fov_mask,
        "frames": frames,
        "stats": stats,
        "inside": inside,
        "all_inside": all(inside.values()),
        "render_seconds": seconds,
    }


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    tile = tile.copy()
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    tile[: h + 10, : w + 10] = 0
    cv2.putText(tile, text, (5, h + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def _fit(image: np.ndarray, tile: tuple[int, int]) -> np.ndarray:
    """``image`` (RGB) scaled to fit ``tile`` (W, H), centred on black."""
    w, h = tile
    scale = min(w / image.shape[1], h / image.shape[0])
    size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
    small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    out = np.zeros((h, w, 3), np.uint8)
    y, x = (h - size[1]) // 2, (w - size[0]) // 2
    out[y : y + size[1], x : x + size[0]] = small
    return out


def make_figure(path: Path, sinus: Path, frames: int = 20, tile: tuple[int, int] = (352, 198)) -> Path:
    """Real sinus frames (masked, as they are) beside rendered lumen and surface frames of the defaults:
    16:9 with the round field of view, and the default 320x256 frames. Labelled, written as PNG."""
    files = sorted(f for f in sinus.glob("*.jpg") if "mask" not in f.name)
    if not files:
        raise SystemExit(f"no real frames (*.jpg) in {sinus}: pass --sinus DIR")
    mask = cv2.imread(str(sinus / "undistorted_mask.bmp"), cv2.IMREAD_GRAYSCALE)
    rows = []
    real = []
    for f in (files[0], files[len(files) // 2], files[-1]):
        im = cv2.imread(str(f))[:, :, ::-1]
        if mask is not None:
            im = im * (mask[..., None] > 127)
        real.append(_label(_fit(im, tile), f"real sinus {f.stem}"))
    rows.append(real)
    for scene, seed in (("lumen", 0), ("surface", 0)):
        seq = render_sequence(scene, frames=frames, size=WIDE, seed=seed, fov_mask=True)
        rows.append(
            [
                _label(_fit(seq.images[i], tile), f"rendered {scene} {seed}, frame {i}")
                for i in (0, frames // 2, frames - 1)
            ]
        )
    plain = []
    for scene, seed in (("lumen", 1), ("surface", 1), ("lumen", 2)):
        seq = render_sequence(scene, frames=2, size=(320, 256), seed=seed)
        plain.append(_label(_fit(seq.images[0], tile), f"rendered {scene} {seed}, 320x256"))
    rows.append(plain)
    picture = np.vstack([np.hstack(r) for r in rows])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), picture[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return path


def _row_text(name: str, stats: dict[str, float], inside: dict[str, bool] | None) -> str:
    cells = []
    for k in ("r/g", "sat", "dark", "flat", "flicker"):
        mark = "" if inside is None or inside[k] else "*"
        cells.append(f"{stats[k]:>8.4f}{mark:1s}")
    return f"{name:<22s}" + " ".join(cells) + f" {stats.get('centre/rim', float('nan')):>8.2f}"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 of each family")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--size", type=size_argument(lo=32, hi=4096), default=(320, 256), metavar="WxH")
    p.add_argument(
        "--fov-seeds", type=int, default=2, help="seeds on a 16:9 frame with a round field of view"
    )
    p.add_argument("--tool", default=str(TOOL), help="path of frame_stats.py")
    p.add_argument("--sinus", default=str(SINUS), help="the real sinus folder ('' to skip it)")
    p.add_argument("--figure", type=Path, default=None, help="also write the side-by-side picture here")
    add_output_argument(p, "frame_realism")
    args = p.parse_args(argv)
    tool = load_tool(args.tool)
    rows = []
    for scene in SCENES:
        for seed in range(args.seeds):
            rows.append(render_and_measure(tool, scene, seed, args.frames, args.size))
        for seed in range(args.fov_seeds):
            rows.append(render_and_measure(tool, scene, seed, args.frames, WIDE, fov_mask=True))
    real = None
    if args.sinus and Path(args.sinus).is_dir():
        real = measure(tool, args.sinus)
    report = {
        "question": "are frame_stats of the generator's defaults inside the envelope of real sinus frames?",
        "envelope": {k: list(v) for k, v in ENVELOPE.items()},
        "real_seg13": real,
        "frames": args.frames,
        "size": list(args.size),
        "rows": rows,
        "all_inside": all(r["all_inside"] for r in rows),
        "inside_count": sum(r["all_inside"] for r in rows),
    }
    print(
        f"{'sequence':<22s}{'r/g':>8s}  {'sat':>8s}  {'dark':>8s}  {'flat':>8s}  {'flicker':>8s} centre/rim"
    )
    lo = {k: v[0] for k, v in ENVELOPE.items()}
    hi = {k: v[1] for k, v in ENVELOPE.items()}
    print(_row_text("envelope low", lo, None) + "\n" + _row_text("envelope high", hi, None))
    if real is not None:
        print(_row_text("real seg13", real, None))
    for r in rows:
        name = f"{r['scene']} {r['seed']}" + (" 16:9 round" if r["fov_mask"] else "")
        print(_row_text(name, r["stats"], r["inside"]))
    print(f"inside the envelope: {report['inside_count']} of {len(rows)} (* = outside)")
    if args.figure is not None:
        if not (args.sinus and Path(args.sinus).is_dir()):
            raise SystemExit("--figure needs the real sinus frames (--sinus DIR)")
        report["figure"] = str(make_figure(args.figure, Path(args.sinus), args.frames))
        print(f"wrote {report['figure']}")
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
