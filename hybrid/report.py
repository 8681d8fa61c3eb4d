"""Self-contained HTML reports (images embedded as PNG data URIs) and the pictures that go in them.

A report is one file a person can open anywhere: no server, no sibling files.
"""

from __future__ import annotations

import base64
import html
import io
import os
from collections.abc import Mapping
from collections.abc import Sequence as SequenceABC
from pathlib import Path

import cv2
import numpy as np

from geometry.files import write_text_atomic
from hybrid.data.sequence import Sequence

__all__ = [
    "colorize_depth",
    "depth_colour_bar",
    "cloud_view",
    "cloud_figure",
    "image_grid",
    "trajectory_figure",
    "HtmlReport",
    "png_bytes",
    "sequence_report",
]


def colorize_depth(
    depth: np.ndarray, vmin: float | None = None, vmax: float | None = None, mask: np.ndarray | None = None
) -> np.ndarray:
    """Colour a depth map ``H,W`` (near = bright yellow, far = dark purple: OpenCV's magma on inverse depth).

    vmin / vmax default to the 2nd and 98th percentiles of the valid depths; invalid pixels are black.
    Returns RGB uint8 ``H,W,3``.
    """
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= mask.astype(bool)
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    lo = float(np.percentile(depth[valid], 2)) if vmin is None else vmin
    hi = float(np.percentile(depth[valid], 98)) if vmax is None else vmax
    hi = max(hi, lo * (1 + 1e-6) + 1e-6)
    inv = np.where(valid, 1.0 / np.clip(depth, lo, hi), 1.0 / hi)
    norm = (inv - 1.0 / hi) / (1.0 / lo - 1.0 / hi)
    bgr = cv2.applyColorMap(np.clip(norm * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    rgb = bgr[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def _figure_bytes(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def depth_colour_bar(vmin: float, vmax: float, units: str, width: float = 6.0) -> bytes:
    """PNG of the colour scale of :func:`colorize_depth` from ``vmin`` to ``vmax`` (its 2nd-98th percentile
    range), labelled in ``units``; ticks at evenly spaced depths (the colours run in inverse depth)."""
    plt = _pyplot()
    ramp_depth = np.linspace(vmin, vmax, 256, dtype=np.float32)[None].repeat(12, 0)
    fig, ax = plt.subplots(figsize=(width, 0.9))
    ax.imshow(colorize_depth(ramp_depth, vmin, vmax), aspect="auto", extent=(vmin, vmax, 0, 1))
    ax.set_yticks([])
    ax.set_xlabel(f"depth ({units}); near = bright")
    fig.tight_layout()
    return _figure_bytes(fig)


def cloud_view(points: np.ndarray, colours: np.ndarray | None, ax, tilt_deg: float = 35.0, max_points=60000):
    """Draw the cloud on a matplotlib axis, seen from above the first camera: rotated ``tilt_deg`` about x,
    orthographic, far points first (at most ``max_points``, evenly subsampled)."""
    points = np.asarray(points, dtype=np.float64)
    step = max(1, len(points) // max_points)
    points = points[::step]
    colours = None if colours is None else np.asarray(colours)[::step]
    c, s = np.cos(np.radians(tilt_deg)), np.sin(np.radians(tilt_deg))
    p = points @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T
    order = np.argsort(-p[:, 2])
    rgb = None if colours is None else colours[order] / 255.0
    ax.scatter(p[order, 0], p[order, 1], c=rgb, s=0.6, linewidths=0)
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.axis("off")


def cloud_figure(points: np.ndarray, colours: np.ndarray | None, title: str = "") -> bytes:
    """PNG of :func:`cloud_view`."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 5))
    cloud_view(points, colours, ax)
    ax.set_title(title)
    fig.tight_layout()
    return _figure_bytes(fig)


def image_grid(images: SequenceABC[np.ndarray], cols: int = 5, pad: int = 2) -> np.ndarray:
    """Tile RGB uint8 images of one size into a grid (row-major), separated by ``pad`` white pixels."""
    if not images:
        raise ValueError("image_grid needs at least one image")
    h, w = images[0].shape[:2]
    rows = (len(images) + cols - 1) // cols
    cols = min(cols, len(images))
    out = np.full((rows * (h + pad) - pad, cols * (w + pad) - pad, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        im = im if im.ndim == 3 else np.repeat(im[..., None], 3, 2)
        out[r * (h + pad) : r * (h + pad) + h, c * (w + pad) : c * (w + pad) + w] = im
    return out


def png_bytes(image: np.ndarray) -> bytes:
    """Encode an RGB uint8 image as PNG."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def trajectory_figure(trajectories: Mapping[str, np.ndarray], title: str = "Camera trajectory") -> bytes:
    """Top and side views of camera centres ``N,3`` per named trajectory, as PNG bytes (matplotlib, Agg)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for name, xyz in trajectories.items():
        xyz = np.asarray(xyz)
        axes[0].plot(xyz[:, 0], xyz[:, 2], ".-", label=name, markersize=3)
        axes[1].plot(xyz[:, 0], xyz[:, 1], ".-", label=name, markersize=3)
        for ax, (a, b) in zip(axes, [(0, 2), (0, 1)]):
            ax.plot(xyz[0, a], xyz[0, b], "o", color="k", markersize=5)
    axes[0].set(xlabel="x", ylabel="z", title="top (x-z)")
    axes[1].set(xlabel="x", ylabel="y", title="front (x-y)")
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{title} (black dot: first frame)")
    fig.tight_layout()
    return _figure_bytes(fig)


class HtmlReport:
    """Build a one-file HTML report: headings, paragraphs, tables and embedded images."""

    def __init__(self, title: str):
        self.title = title
        self._parts: list[str] = []

    def heading(self, text: str, level: int = 2) -> None:
        self._parts.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def text(self, text: str) -> None:
        self._parts.append(f"<p>{html.escape(text)}</p>")

    def image(self, image: np.ndarray | bytes, caption: str = "") -> None:
        data = image if isinstance(image, bytes) else png_bytes(image)
        b64 = base64.b64encode(data).decode("ascii")
        self._parts.append(
            f'<figure><img src="data:image/png;base64,{b64}" style="max-width:100%">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        )

    def links(self, items: SequenceABC[tuple[str, str]]) -> None:
        """A list of links ``(relative path, what it is)`` to files beside the report."""
        lis = "".join(
            f'<li><a href="{html.escape(href)}">{html.escape(href)}</a>: {html.escape(what)}</li>'
            for href, what in items
        )
        self._parts.append(f"<ul>{lis}</ul>")

    def table(self, header: SequenceABC[str], rows: SequenceABC[SequenceABC[object]]) -> None:
        def cell(v: object) -> str:
            return html.escape(f"{v:.4g}" if isinstance(v, float) else str(v))

        head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>" for r in rows)
        self._parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")

    def render(self) -> str:
        style = (
            "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
            "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
            "figcaption{font-size:90%;color:#555}"
        )
        return (
            f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(self.title)}</title>"
            f"<style>{style}</style></head><body><h1>{html.escape(self.title)}</h1>"
            + "\n".join(self._parts)
            + "</body></html>"
        )

    def write(self, path: str | os.PathLike) -> Path:
        """Write atomically (temp file + rename) and return the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return write_text_atomic(path, self.render())


def sequence_report(seq: Sequence, path: Path, title: str) -> Path:
    """Frames, depth and trajectory of a sequence with ground truth, as one HTML file."""
    n = len(seq)
    pick = np.unique(np.linspace(0, n - 1, min(n, 10)).round().astype(int))
    rep = HtmlReport(title)
    rep.text(f"{n} frames of {seq.width}x{seq.height} px; units {seq.units}; source {seq.source}.")
    rep.heading("Frames")
    rep.image(image_grid([seq.image(i) for i in pick], cols=5), f"frames {', '.join(map(str, pick))}")
    if seq.has_depth:
        depths = [seq.depth(i) for i in pick]
        valid = np.concatenate([d[d > 0] for d in depths])
        lo, hi = np.percentile(valid, [2, 98]) if valid.size else (1.0, 2.0)
        rep.heading("Ground-truth depth")
        rep.image(
            image_grid([colorize_depth(d, lo, hi) for d in depths], cols=5),
            f"depth {lo:.0f}-{hi:.0f} {seq.units} (bright = near)",
        )
        rep.table(
            ["frame", "min", "median", "max"],
            [
                [int(i), float(d[d > 0].min()), float(np.median(d[d > 0])), float(d.max())]
                for i, d in zip(pick, depths)
                if (d > 0).any()
            ],
        )
    if seq.has_poses:
        centres = seq.world_from_camera[:, :3, 3]
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        rep.heading("Camera trajectory")
        rep.image(trajectory_figure({"ground truth": centres}), "camera centres")
        rep.text(
            f"path length {steps.sum():.1f} {seq.units}; per-frame motion median {np.median(steps):.2f}, "
            f"max {steps.max():.2f}; {int((steps < 0.05 * max(np.median(steps), 1e-9)).sum())} paused frames"
        )
    return rep.write(path)
