"""The tables ``python -m hybrid.evaluate`` prints: the paper's layout (each metric with its 95% CI)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

__all__ = ["METRIC_LABELS", "TABLE_KEYS", "format_table", "format_metrics"]

METRIC_LABELS: dict[str, str] = {
    "abs_rel": "Abs Rel",
    "sq_rel": "Sq Rel",
    "rmse": "RMSE",
    "rmse_log": "RMSE log",
    "a1": "d<1.25",
    "a2": "d<1.25^2",
    "a3": "d<1.25^3",
    "mse": "MSE",
    "ate": "ATE",
    "ate_rmse": "ATE RMSE",
    "re": "RE",
}


TABLE_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def _fmt(x: float, digits: int) -> str:
    return "nan" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def format_table(
    rows: Mapping[str, Mapping[str, Mapping]],
    keys: Sequence[str] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1"),
    digits: int | Mapping[str, int] = 3,
    extra_columns: Mapping[str, Mapping[str, str]] | None = None,
    latex: bool = False,
) -> str:
    """The paper's table layout: one row per method, each metric followed by its "95% CIs" column.

    rows: ``{method name: summary}`` where a summary maps metric key -> ``{"mean", "ci95": [lo, hi]}`` (the
    output of ``evaluate_depth`` / ``summarize``). extra_columns: ``{column title: {method name: text}}``,
    placed after the method name (e.g. ``{"V": {"ours": "2"}}``). ``latex`` gives ``&``-separated rows ending
    in ``\\\\`` to paste into a tabular; otherwise columns are padded with spaces.
    """
    extra_columns = extra_columns or {}
    header = ["Method", *extra_columns.keys()]
    for k in keys:
        header += [METRIC_LABELS.get(k, k), "95% CIs"]
    body = []
    for name, summary in rows.items():
        line = [name] + [extra_columns[c].get(name, "-") for c in extra_columns]
        for k in keys:
            d = digits[k] if isinstance(digits, Mapping) else digits
            entry = summary.get(k)
            if entry is None:
                line += ["-", "-"]
                continue
            lo, hi = entry["ci95"]
            line += [_fmt(entry["mean"], d), f"[{_fmt(lo, d)}, {_fmt(hi, d)}]"]
        body.append(line)
    if latex:
        return "\n".join(" & ".join(r) + r" \\" for r in [header, *body])
    widths = [max(len(r[c]) for r in [header, *body]) for c in range(len(header))]

    def fmt_row(r: list[str]) -> str:
        return "  ".join(
            cell.ljust(w) if c == 0 else cell.rjust(w) for c, (cell, w) in enumerate(zip(r, widths))
        )

    rule = "-" * len(fmt_row(header))
    return "\n".join([fmt_row(header), rule, *map(fmt_row, body)])


def format_metrics(m: dict) -> str:
    """The tables ``main`` prints: depth (paper layout, with the V sweep), poses, clouds, COLMAP."""
    s = m["settings"]
    lines = []
    rows, frames = {}, {}
    if "abs_rel" in m:
        name = f"ours V={s['views']} (all frames)"
        rows[name], frames[name] = m, str(m["n_frames"])
    if "depth_constant" in m:
        name = "  constant depth, same frames"
        rows[name], frames[name] = m["depth_constant"], str(m["depth_constant"]["n_frames"])
    if "sfm_depth" in m:
        rows["at SfM points"], frames["at SfM points"] = m["sfm_depth"], str(m["sfm_depth"]["n_frames"])
    if "sfm_depth_constant" in m:
        name = "  constant depth, same points"
        rows[name], frames[name] = m["sfm_depth_constant"], str(m["sfm_depth_constant"]["n_frames"])
    for r in m["sweep"]["results"]:
        name = f"V={r['V']} ({r['kind']})"
        rows[name], frames[name] = r, str(r["n_frames"])
        if "teacher" in r:  # the single-frame teacher on the same frames
            name = f"  teacher, frames of V={r['V']}"
            rows[name], frames[name] = r["teacher"], str(r["teacher"]["n_frames"])
    if "colmap" in m and "depth_agreement" in m["colmap"]:
        rows["at COLMAP points"] = m["colmap"]["depth_agreement"]
        frames["at COLMAP points"] = str(m["colmap"]["depth_agreement"]["n_frames"])
    if rows:
        lines += [
            "Depth (per-frame median scaling)",
            format_table(rows, TABLE_KEYS, extra_columns={"frames": frames}),
        ]
    for sk in m["sweep"]["skipped"]:
        lines.append(f"  sweep V={sk['V']} skipped: {sk['reason']}")
    if "pose" in m:
        u = m["pose"]["units"]
        lines.append(f"\nPoses (units {u})")
        head = (
            f"{'trajectory':<11} {'snippet ATE':>12} {'95% CI':>22} {'snip. RMSE':>11} {'ATE RMSE':>10} "
            f"{'ATE/path':>9} {'RPE t':>9} {'RPE r deg':>9}"
        )
        lines += [head, "-" * len(head)]
        for name, p in m["pose"].items():
            if not isinstance(p, dict):
                continue
            a, r = p["snippet"]["ate"], p["snippet"]["ate_rmse"]
            ci = f"[{a['ci95'][0]:.4g}, {a['ci95'][1]:.4g}]" if a["ci95"][0] is not None else "-"
            rel = p["ate_full"]["relative"]
            lines.append(
                f"{name:<11} {a['mean']:>12.4g} {ci:>22} {r['mean']:>11.4g} {p['ate_full']['rmse']:>10.4g} "
                f"{(rel if rel is not None else float('nan')):>9.3%} {p['rpe']['trans_rmse']:>9.4g} "
                f"{p['rpe']['rot_rmse_deg']:>9.3f}"
            )
    if "cloud" in m:
        c = m["cloud"]
        lines.append(
            f"\nPoint cloud vs the cloud fused from the ground truth (threshold {c['threshold']:.3g})"
        )
        for name in ("trajectory_sim3", "sim3_median_depth_scale"):
            d = c[name]
            lines.append(
                f"  {name:<24} accuracy {d['acc_mean']:.4g}  completeness {d['comp_mean']:.4g}  "
                f"chamfer {d['chamfer']:.4g}  F-score {d['fscore']:.3f}"
            )
        if c.get("scale_consistency") is not None:
            lines.append(f"  trajectory scale / depth scale = {c['scale_consistency']:.3f}")
    if "colmap" in m:
        c = m["colmap"]
        lines.append(
            f"\nCOLMAP: registered {c['registered']} of {c['n_frames']} frames"
            + (
                f", {c['num_points']} points, reprojection error {c['mean_reprojection_error_px']:.2f} px"
                if c["ok"]
                else f" -- {c.get('error')}"
            )
        )
        if "vs_gt" in c:
            g, nw = c["vs_gt"], c["network_vs_gt_on_registered"]
            lines.append(
                f"  COLMAP vs ground truth: ATE RMSE {g['rmse']:.4g} {s['gt_units']} "
                f"({100 * (g['relative'] or float('nan')):.2f}% of the path) over {g['n_frames']} frames; "
                f"network on the same frames: {nw['rmse']:.4g}"
            )
        for name, e in c.get("network_vs_colmap", {}).items():
            lines.append(
                f"  network ({name}) vs COLMAP: ATE RMSE {e['rmse']:.4g} COLMAP units over "
                f"{e['n_frames']} frames ({100 * (e['relative'] or float('nan')):.2f}% of COLMAP's path)"
            )
    for note in m["notes"]:
        lines.append(f"note: {note}")
    return "\n".join(lines)
