"""The evaluation's part of the HTML report (metrics tables, the aligned trajectories) and its figure."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from geometry.trajectory import align_trajectory
from hybrid.evaluation.inputs import GroundTruth, Reconstruction
from hybrid.reconstruction.report import build_report
from hybrid.report import HtmlReport, trajectory_figure

__all__ = ["add_metrics_section", "render_report", "trajectory_comparison"]


def _fmt(x, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def _ci(entry: dict | None, digits: int = 4) -> tuple[str, str]:
    if not entry:
        return "-", "-"
    lo, hi = entry.get("ci95", [None, None])
    return _fmt(entry.get("mean"), digits), f"[{_fmt(lo, digits)}, {_fmt(hi, digits)}]"


def add_metrics_section(rep: HtmlReport, m: dict, recon_dir: Path) -> None:
    """The metrics of ``metrics.json`` (``m``) as tables, and ``evaluation.png`` when present."""
    rep.heading("Evaluation", 2)
    s = m.get("settings", {})
    rep.text(
        f"Ground truth: {s.get('gt')} (units {s.get('gt_units')}); depth range ({s.get('min_depth')}, "
        f"{s.get('max_depth')}), per-frame median scaling."
    )
    if s.get("model_sha256"):
        rep.text(
            f"Model: {s.get('model')} weights {s.get('model_checkpoint')} (sha256 {s['model_sha256']})"
            + (f", model card {s['model_card']}" if s.get("model_card") else "")
            + "."
        )
    for note in m.get("notes", []):
        rep.text(note)
    keys = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
    header = ["rows", "frames"] + [h for k in keys for h in (k, "95% CI")]
    depth_rows = []
    if "abs_rel" in m:
        depth_rows.append(
            ["dense depth, V = " + str(s.get("views")), m.get("n_frames")]
            + [c for k in keys for c in _ci(m.get(k))]
        )
    if "depth_constant" in m:
        d = m["depth_constant"]
        depth_rows.append(
            ["constant depth, same frames", d.get("n_frames")] + [c for k in keys for c in _ci(d.get(k))]
        )
    for row in m.get("sweep", {}).get("results", []):
        depth_rows.append(
            [f"sweep V = {row['V']} ({row['kind']})", row.get("n_frames")]
            + [c for k in keys for c in _ci(row.get(k))]
        )
        if "teacher" in row:
            t = row["teacher"]
            depth_rows.append(
                [f"teacher (single frame), frames of V = {row['V']}", t.get("n_frames")]
                + [c for k in keys for c in _ci(t.get(k))]
            )
    if "sfm_depth" in m:
        d = m["sfm_depth"]
        depth_rows.append(["at SfM points", d.get("n_frames")] + [c for k in keys for c in _ci(d.get(k))])
    if "sfm_depth_constant" in m:
        d = m["sfm_depth_constant"]
        depth_rows.append(
            ["constant depth, same points", d.get("n_frames")] + [c for k in keys for c in _ci(d.get(k))]
        )
    if "colmap" in m and "depth_agreement" in m["colmap"]:
        d = m["colmap"]["depth_agreement"]
        depth_rows.append(["at COLMAP points", d.get("n_frames")] + [c for k in keys for c in _ci(d.get(k))])
    if depth_rows:
        rep.heading("Depth", 3)
        rep.table(header, depth_rows)
    for sk in m.get("sweep", {}).get("skipped", []):
        rep.text(f"sweep: V = {sk['V']} skipped: {sk['reason']}")
    if "pose" in m:
        rep.heading("Camera poses", 3)
        rows = []
        for name, p in m["pose"].items():
            if not isinstance(p, dict) or "ate_full" not in p:
                continue
            rows.append(
                [
                    name,
                    *_ci(p["snippet"]["ate"]),
                    *_ci(p["snippet"]["ate_rmse"]),
                    p["ate_full"]["rmse"],
                    p["ate_full"]["relative"],
                    p["rpe"]["trans_rmse"],
                    p["rpe"]["rot_rmse_deg"],
                ]
            )
        rep.table(
            [
                "trajectory",
                "snippet ATE (AF-SfMLearner)",
                "95% CI",
                "snippet ATE RMSE",
                "95% CI",
                "full ATE RMSE (Sim3)",
                "ATE / path",
                "RPE trans RMSE",
                "RPE rot RMSE (deg)",
            ],
            rows,
        )
    if "cloud" in m:
        rep.heading("Point cloud", 3)
        rows = [
            (k, v["acc_mean"], v["comp_mean"], v["chamfer"], v.get("fscore"))
            for k, v in m["cloud"].items()
            if isinstance(v, dict) and "chamfer" in v
        ]
        rep.table(["alignment", "accuracy (mean)", "completeness (mean)", "chamfer", "F-score"], rows)
    if "colmap" in m:
        c = m["colmap"]
        rep.heading("COLMAP check", 3)
        rep.text(
            f"COLMAP registered {c.get('registered', 0)} of {c.get('n_frames')} frames"
            + (
                f" ({c['num_points']} points, reprojection error {c['mean_reprojection_error_px']:.2f} px)."
                if c.get("ok")
                else f": {c.get('error', 'failed')}."
            )
        )
        if c.get("vs_gt"):
            g = c["vs_gt"]
            rep.text(
                f"COLMAP vs ground truth: ATE RMSE {g['rmse']:.4g} {s.get('gt_units')} over {g['n_frames']} "
                f"frames ({100 * g['relative']:.2f}% of the path length); the network over the same frames: "
                f"{c['network_vs_gt_on_registered']['rmse']:.4g}."
            )
        rows = [(k, v["rmse"], v["n_frames"]) for k, v in c.get("network_vs_colmap", {}).items()]
        if rows:
            rep.table(["network trajectory vs COLMAP", "ATE RMSE (COLMAP units)", "frames"], rows)
    if (recon_dir / "evaluation.png").is_file():
        rep.image(
            (recon_dir / "evaluation.png").read_bytes(),
            "trajectories after Sim(3) alignment to the reference",
        )


def render_report(recon_dir: str | os.PathLike, metrics: dict) -> Path:
    """(Re-)write ``recon_dir/report.html``: the reconstruction's report followed by ``metrics``."""
    recon_dir = Path(recon_dir)
    rep = build_report(recon_dir)
    add_metrics_section(rep, metrics, recon_dir)
    return rep.write(recon_dir / "report.html")


def trajectory_comparison(
    rec: Reconstruction, gt: GroundTruth, colmap_poses: np.ndarray | None
) -> bytes | None:
    """PNG of the network's trajectories (and COLMAP's) Sim(3)-aligned to the ground truth (or to COLMAP)."""
    ref, ref_name = None, ""
    if gt.sequence.has_poses:
        ref, ref_name = gt.sequence.world_from_camera, "ground truth"
    elif colmap_poses is not None:
        ref, ref_name = colmap_poses, "COLMAP"
    if ref is None:
        return None
    traj = {ref_name: ref[:, :3, 3]}
    for name, T in rec.trajectories().items():
        traj[f"network {name}"] = align_trajectory(T, ref, "sim3")[0][:, :3, 3]
    if colmap_poses is not None and ref_name != "COLMAP":
        traj["COLMAP"] = align_trajectory(colmap_poses, ref, "sim3")[0][:, :3, 3]
    return trajectory_figure(traj, title=f"Trajectories aligned to {ref_name} (Sim(3))")
