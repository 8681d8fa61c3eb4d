"""The reconstruction's HTML report: the run's settings and timings, depth previews and the trajectory.

``build_report`` returns the report for further sections (``hybrid.evaluation`` adds its metrics);
``render_report`` writes it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from hybrid.report import HtmlReport, depth_colour_bar, image_grid

__all__ = ["INFO_NAME", "OUTPUT_FILES", "build_report", "render_report", "preview_image"]

INFO_NAME = "reconstruction.json"
OUTPUT_FILES = (
    ("depth/", "depth maps, float32 .npy at the input resolution (model units)"),
    ("depth_vis/", "the depth maps in colour"),
    ("poses.txt", "camera poses, TUM world_from_camera"),
    ("poses_unrefined.txt", "the chained network poses before the pose graph"),
    ("cloud.ply", "fused point cloud (binary PLY)"),
    ("sparse/", "COLMAP model: cameras, images and points3D .bin"),
    ("reconstruction.json", "settings, timings, warnings, the model used"),
    ("adapt/student.pt", "the student adapted to this sequence (--adapt): pass it to --checkpoint"),
    ("adapt/log.jsonl", "the adaptation's losses, step by step"),
    ("adapt/before_after.png", "depth before and after the adaptation"),
    ("metrics.json", "the evaluation's metrics (hybrid.evaluate)"),
    ("colmap/", "COLMAP's own reconstruction (hybrid.evaluate --colmap)"),
    ("preview.png", "frames and depth"),
    ("cloud.png", "a view of the cloud"),
    ("trajectory.png", "camera centres"),
    ("evaluation.png", "trajectories aligned to the reference (hybrid.evaluate)"),
)


def build_report(recon_dir: str | os.PathLike) -> HtmlReport:
    """The report of the reconstruction in ``recon_dir`` (its ``reconstruction.json`` and pictures)."""
    recon_dir = Path(recon_dir)
    info = json.loads((recon_dir / INFO_NAME).read_text())
    rep = HtmlReport(f"Reconstruction of {info['sequence_name']}")
    for w in info.get("warnings", []):
        rep.heading(f"WARNING: {w}", 2)
    rep.heading("Run", 2)
    model = info["model"]
    rows = [
        ("sequence", info["sequence"]),
        ("frames", info["num_frames"]),
        ("input size (W x H)", "x".join(map(str, info["input_size"]))),
        ("network input (W x H)", "x".join(map(str, info["network_size"]))),
        ("crop (x0, y0, w, h)", ", ".join(map(str, info["crop"]))),
        ("model", model["source"] + (f": {model['checkpoint']}" if model.get("checkpoint") else "")),
        *([("weights sha256", model["sha256"])] if model.get("sha256") else []),
        *([("model card", model["model_card"])] if model.get("model_card") else []),
        ("test frames V (the target and V - 1 earlier frames)", info["num_sources"] + 1),
        (
            "pose-graph refinement",
            "on (skip pairs " + ", ".join(map(str, info["skip_deltas"])) + ")" if info["refine"] else "off",
        ),
        ("intrinsics", info["intrinsics"]["source"]),
        ("units", info["units"]),
        (
            "frames per second",
            f"{info['fps']['total']:.2f} overall, {info['fps']['network']:.2f} network only",
        ),
    ]
    rep.table(["setting", "value"], rows)
    timings = dict(info["timings"])
    wall = timings.pop("wall", None)
    rep.table(
        ["part", "seconds (all frames)"],
        [(k, float(v)) for k, v in timings.items()] + ([("total (wall clock)", float(wall))] if wall else []),
    )
    a = info.get("adaptation")
    if a:
        rep.heading("Adaptation", 2)
        rows = [
            ("steps x batch", f"{a['steps']} x {a['batch_size']} ({a['triplets']} triplets, lr {a['lr']:g})"),
            ("from", a.get("from")),
            ("seconds", f"{a['seconds']:.0f}"),
            (
                "photometric error before -> after",
                f"{a['photometric_before']:.4f} -> {a['photometric_after']:.4f} "
                f"({100 * a['photometric_change']:+.1f}%)",
            ),
            ("cross-teaching weight", a["cross_teaching"]),
            ("the video's own COLMAP reconstruction as targets", _sfm_row(a)),
        ] + [("note", n) for n in a.get("notes", [])]
        rep.table(["adaptation (self-supervised, no ground truth)", "value"], rows)
        if (recon_dir / "adapt" / "before_after.png").is_file():
            rep.image(
                (recon_dir / "adapt" / "before_after.png").read_bytes(),
                "frames (top), single-frame depth before adaptation (middle) and after (bottom); each map on "
                "its own colour range, bright = near",
            )
    rep.heading("Files", 2)
    rep.links([(name, what) for name, what in OUTPUT_FILES if (recon_dir / name).exists()])
    if (recon_dir / "preview.png").is_file():
        rep.heading("Depth", 2)
        rep.image(
            (recon_dir / "preview.png").read_bytes(),
            "frames (top) and predicted depth (bottom; bright = near)",
        )
        if info.get("depth_vis_range"):
            lo, hi = info["depth_vis_range"]
            rep.image(
                depth_colour_bar(lo, hi, "model units, nominally mm"), "colour scale of every depth picture"
            )
    if (recon_dir / "cloud.png").is_file():
        rep.heading("Point cloud", 2)
        rep.image(
            (recon_dir / "cloud.png").read_bytes(), f"cloud.ply, {info['cloud']['num_points']:,} points"
        )
    if (recon_dir / "trajectory.png").is_file():
        rep.heading("Trajectory", 2)
        rep.image((recon_dir / "trajectory.png").read_bytes(), "camera centres")
    return rep


def render_report(recon_dir: str | os.PathLike) -> Path:
    """(Re-)write ``recon_dir/report.html`` (see :func:`build_report`)."""
    return build_report(recon_dir).write(Path(recon_dir) / "report.html")


def preview_image(images: list[np.ndarray], depths: list[np.ndarray], tile_width: int = 240) -> np.ndarray:
    """Frames on the top row, their coloured depth maps below, each tile ``tile_width`` pixels wide."""
    h, w = images[0].shape[:2]
    tw = min(tile_width, w)
    th = max(1, round(h * tw / w))
    top = [cv2.resize(im, (tw, th), interpolation=cv2.INTER_AREA) for im in images]
    bottom = [cv2.resize(d, (tw, th), interpolation=cv2.INTER_NEAREST) for d in depths]
    return image_grid(top + bottom, cols=len(images))


def _sfm_row(a: dict) -> str:
    sfm = a.get("sfm")
    if not sfm:
        return "none"
    w = a.get("loss_weights", {})
    return (
        f"{sfm['registered']} of {sfm['frames']} frames registered, {sfm['points']} points, "
        f"{sfm['median_points_per_frame']:.0f} per frame (weights: pose prior {w.get('pose_prior', 0):g}, "
        f"sparse depth {w.get('sparse_depth', 0):g})"
    )
