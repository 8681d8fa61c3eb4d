"""The whole reconstruction of a recorded sequence: depth maps, camera poses, a point cloud, a COLMAP model.

SEQUENCE is a plain sequence folder, a video file or the sinus SfM folder (``hybrid.data.readers``). The
multi-frame model runs in streaming mode (``hybrid.reconstruction.streaming``) with V cached source frames:
each frame is cropped to the field-of-view mask's bounding box (when there is a mask), resized to the
network's input size (the checkpoint config's ``data.width`` x ``data.height``, or ``size``) with K scaled
alongside, and its depth is mapped back to the full input frame (zeros outside the crop and the mask).

The output folder (default ``<name>_reconstruction/`` beside the input folder or video, never inside an
input; ``hybrid.outputs`` has the rules) receives::

    depth/NNNNNN.npy      float32 H,W at the input frame's resolution, in the model's units (see below)
    depth_vis/NNNNNN.png  coloured depth (near = bright)
    poses.txt             TUM world_from_camera, one line per frame (refined when refine is on)
    poses_unrefined.txt   the chained network poses (only with refinement)
    cloud.ply             fused, coloured, voxel-downsampled cloud (binary PLY: MeshLab, Open3D, CloudCompare)
    sparse/               COLMAP model (cameras/images/points3D .bin, written by pycolmap): poses + cloud
    preview.png, cloud.png, trajectory.png, report.html, reconstruction.json

Units: self-supervised monocular depth has no metric scale, so depth and translations are in the model's own
units (nominally mm, since training starts the depth range in mm, but only up to an unknown scale);
``hybrid.evaluation`` compares them with ground truth after median / Sim(3) scaling. Everything is written
into a temporary folder beside the output and renamed into place at the end: a failed run leaves nothing
that looks complete.
"""

from __future__ import annotations

import copy
import logging
import time
from contextlib import closing
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from geometry.camera import write_tum
from geometry.pointcloud import cloud_settings, fuse_depth_maps, write_ply
from geometry.sfm import write_colmap_model
from hybrid.checkpoint import file_sha256
from hybrid.config import apply_overrides
from hybrid.data.files import frame_signature
from hybrid.data.readers import read_sequence
from hybrid.data.sequence import Sequence
from hybrid.errors import ReconstructionError
from hybrid.io import write_json
from hybrid.models import UNTRAINED_WARNING, LoadedModel, default_weights_path, load_model, pick_device
from hybrid.outputs import check_output, finish_output, remove_tree, scratch_dir, temporary_output
from hybrid.reconstruction.frames import FramePlan, frame_names, plan_frames
from hybrid.reconstruction.intrinsics import estimate_intrinsics
from hybrid.reconstruction.odometry import POSE_SOURCES, depth_odometry
from hybrid.reconstruction.report import INFO_NAME, preview_image, render_report
from hybrid.reconstruction.streaming import SKIP_DELTAS, refine_trajectory, run_inference
from hybrid.report import cloud_figure, colorize_depth, image_grid, trajectory_figure
from hybrid.training.adapt import ADAPT_OVERRIDES, AdaptOptions, adapt_student, check_adaptable, find_teacher
from learning.inference import parse_lookup

__all__ = ["REFINE_DEFAULT", "ReconstructOptions", "default_out_dir", "reconstruct"]

logger = logging.getLogger(__name__)

WRITTEN_BY = "hybrid.reconstruct"
DEFAULT_ADAPT_STEPS = 200  # --adapt without a number (chosen in README "Real endoscopy")
ADAPT_DIR = "adapt"  # --adapt writes the adapted student here: student.pt, config.toml, log.jsonl
DEFAULT_VIEWS = 3
# Lookup frames by default: 1 = the previous frames, as the paper; "parallax" = chosen by sweep span.
DEFAULT_LOOKUP = 1
# Pose-graph refinement by default? Chosen from experiments/pose_graph_refinement (README, "Results").
REFINE_DEFAULT = False
# The trajectory's default: PnP odometry on the depth maps lowered the ATE against the chained PoseNet on 5 of 5
# sequences (4 held-out rendered, the real sinus; median ratio 0.29; experiments.pose_graph_refinement).
POSES_DEFAULT = "depth"


def default_out_dir(sequence_path: Path) -> Path:
    """``<name>_reconstruction/`` beside the input (a folder ``seq/`` or a video ``seq.mp4``), never inside it."""
    path = Path(sequence_path).absolute()
    stem = path.stem if path.is_file() else path.name
    return path.with_name(f"{stem}_reconstruction")


def _missing_intrinsics_message(seq: Sequence, path: Path) -> str:
    where = path.with_name("intrinsics.txt") if path.is_file() else path / "intrinsics.txt"
    return (
        f"{path}: the camera intrinsics are unknown. Provide them as {where} (3 rows of 3 numbers: "
        "'fx 0 cx' / '0 fy cy' / '0 0 1', in pixels of the frames, pixel centres at integer coordinates), "
        "or pass --estimate-intrinsics to estimate them with COLMAP self-calibration"
    )


@dataclass
class ReconstructOptions:
    """What ``python -m hybrid.reconstruct`` takes (see its ``--help``)."""

    sequence: Path
    out: Path | None = None
    checkpoint: Path | None = None
    views: int | None = None  # V, the paper's test frames per target (the target and V - 1 earlier frames);
    # None: DEFAULT_VIEWS for a student, 1 for a single-frame teacher
    lookup: int | str = DEFAULT_LOOKUP  # which earlier frames: a frame step k, or "parallax"
    refine: bool = REFINE_DEFAULT
    max_frames: int | None = None  # use only the first N frames
    size: tuple[int, int] | None = None  # (width, height) network input override
    estimate_intrinsics: bool = False
    device: str | None = None
    overwrite: bool = False
    progress: bool = True
    default_weights: Path | None = None
    adapt: int | None = None  # fine-tune the student on this sequence for this many steps first (--adapt)
    adapt_teacher: Path | None = None  # the teacher for its cross-teaching (None: the run's own, if found)
    adapt_overrides: tuple[str, ...] | None = None  # config keys for the adaptation (None: ADAPT_OVERRIDES)
    # cross-teaching toward the run's teacher, "self" (the unadapted student), or "auto" (the teacher if found)
    adapt_anchor: str = "auto"
    adapt_sfm: bool = True  # adapt toward the sequence's own COLMAP poses and sparse depths
    adapt_sfm_weights: tuple[float, float] = (1.0, 1.0)  # their loss weights: pose prior, sparse depth
    adapt_seed: int = 0  # the adaptation's sample order and augmentations
    # the trajectory: "depth" (PnP odometry on the depth maps), "network" (the chained PoseNet), or None for
    # "network" with refine (the pose graph refines the network's edges) and "depth" without
    poses: str | None = None


def reconstruct_inputs(opts: ReconstructOptions) -> list[Path]:
    """Every file the reconstruction reads: the sequence, the weights (given, or the default ones), the
    adaptation's teacher (given, or the run's own); the output may be, contain or lie inside none of them."""
    inputs = [Path(opts.sequence)]
    weights = (
        Path(opts.checkpoint) if opts.checkpoint else Path(opts.default_weights or default_weights_path())
    )
    if opts.checkpoint or weights.is_file():
        inputs.append(weights)
    if opts.adapt is not None:
        teacher = opts.adapt_teacher or (find_teacher(weights) if opts.checkpoint else None)
        if teacher is not None:
            inputs.append(Path(teacher))
    return inputs


def reconstruct(opts: ReconstructOptions) -> dict:
    """Run the whole reconstruction (see the module docstring); returns the ``reconstruction.json`` dict.

    Raises SequenceError, CheckpointError or ReconstructionError for bad input; nothing is left at the
    output path on failure.
    """
    wall0 = time.perf_counter()
    path = Path(opts.sequence)
    seq = read_sequence(path)
    out = Path(opts.out) if opts.out else default_out_dir(path)
    check_output(out, WRITTEN_BY, reconstruct_inputs(opts), opts.overwrite)
    if opts.max_frames is not None:
        if opts.max_frames < 1:
            raise ReconstructionError(f"--frames must be >= 1, got {opts.max_frames}")
        seq = seq.subset(range(min(opts.max_frames, len(seq))))
    try:
        lookup = parse_lookup(opts.lookup)
    except ValueError as e:
        raise ReconstructionError(f"--lookup: {e}") from None
    if seq.K is None and not opts.estimate_intrinsics:
        raise ReconstructionError(_missing_intrinsics_message(seq, path))
    if seq.K is not None and opts.estimate_intrinsics:
        raise ReconstructionError(
            f"{path}: comes with its intrinsics (fx {seq.K[0, 0]:g}, fy {seq.K[1, 1]:g}), which "
            "--estimate-intrinsics would ignore: drop the flag to use them, or move intrinsics.txt away to "
            "estimate K instead"
        )
    if opts.adapt is not None and min(opts.adapt_sfm_weights) < 0:
        raise ReconstructionError(f"--adapt-sfm-weights are loss weights, >= 0, got {opts.adapt_sfm_weights}")
    if opts.adapt is not None:
        check_adaptable(opts.adapt, len(seq), path)  # before any work
    if opts.poses is None:
        opts = replace(opts, poses="network" if opts.refine else POSES_DEFAULT)
    if opts.poses not in POSE_SOURCES:
        raise ReconstructionError(f"--poses must be one of {', '.join(POSE_SOURCES)}, got {opts.poses!r}")
    if opts.poses == "depth" and opts.refine:
        raise ReconstructionError(
            "--poses depth takes each step from the depth maps; --refine refines the network's own pose edges: "
            "use one of them"
        )

    device = pick_device(opts.device)
    loaded = load_model(opts.checkpoint, device, opts.default_weights)
    views = opts.views if opts.views is not None else (1 if loaded.single_frame else DEFAULT_VIEWS)
    if int(views) < 1:
        raise ReconstructionError(f"--views must be >= 1 (1 = single frame), got {views}")
    if loaded.single_frame and int(views) != 1:
        raise ReconstructionError(
            f"{opts.checkpoint}: a single-frame teacher checkpoint runs with --views 1 only, got --views {views}"
        )
    if opts.adapt is not None and loaded.kind != "student":
        raise ReconstructionError(
            f"{opts.checkpoint}: --adapt fine-tunes a student checkpoint (student.pt); this one is a {loaded.kind}"
        )
    V = int(views) - 1  # cached lookup frames of the cost volume
    if len(seq) < V + 1:
        raise ReconstructionError(
            f"{path}: {len(seq)} frame(s), but --views {V + 1} needs at least {V + 1}; pass a smaller --views"
        )
    if isinstance(lookup, int) and V > 0 and lookup * V > len(seq) - 1:
        raise ReconstructionError(
            f"{path}: --lookup {lookup} with --views {V + 1} takes frames up to {lookup * V} before the target, "
            f"but the sequence has {len(seq)} frames: no frame would get its lookup frames; pass a smaller "
            "--lookup (or --lookup parallax)"
        )
    if opts.adapt is not None:  # the adaptation's config, checked before any work
        apply_overrides(
            copy.deepcopy(loaded.cfg),
            list(ADAPT_OVERRIDES if opts.adapt_overrides is None else opts.adapt_overrides),
        )
    width, height = opts.size or (loaded.cfg.data.width, loaded.cfg.data.height)

    warnings: list[str] = []
    if loaded.untrained:
        warnings.append(UNTRAINED_WARNING)

    tmp = temporary_output(out)
    try:
        intrinsics = {"source": "intrinsics given with the sequence"}
        if seq.K is None:
            logger.info("estimating intrinsics with COLMAP self-calibration (--estimate-intrinsics)")
            K_est, est = estimate_intrinsics(seq, scratch_dir(tmp / "_intrinsics"))
            remove_tree(tmp / "_intrinsics")
            intrinsics = {"source": "ESTIMATED by " + est["method"], **est}
            by = (
                "the field-of-view prior (COLMAP self-calibration failed)"
                if est.get("fallback")
                else f"COLMAP self-calibration ({est['registered']} of {est['frames_used']} frames registered)"
            )
            warnings.append(
                f"intrinsics were estimated by {by}: fx {K_est[0, 0]:.1f}, fy {K_est[1, 1]:.1f}, "
                f"cx {K_est[0, 2]:.1f}, cy {K_est[1, 2]:.1f} px, a horizontal field of view of "
                f"{est['hfov_deg']:.0f} degrees. How sure: {est['accuracy']}"
                + (f". {est['warning']}" if "warning" in est else "")
            )

            seq = replace(seq, K=K_est)
        plan = plan_frames(seq, width, height)
        adaptation = None
        if opts.adapt is not None:
            before = loaded.model
            loaded, adaptation = _adapt(loaded, seq, opts, tmp, out, device)
            cv2.imwrite(
                str(tmp / ADAPT_DIR / "before_after.png"),
                cv2.cvtColor(_before_after(before, loaded.model, plan, device), cv2.COLOR_RGB2BGR),
            )
        info = _run_and_write(
            seq, plan, loaded, V, lookup, opts, tmp, device, warnings, intrinsics, path, wall0, adaptation
        )
        finish_output(tmp, out, WRITTEN_BY)
    except BaseException:
        remove_tree(tmp)
        raise
    logger.info("wrote %s", out)
    info["out"] = str(out)
    return info


def _adapt(
    loaded: LoadedModel, seq: Sequence, opts: ReconstructOptions, tmp: Path, out: Path, device: torch.device
) -> tuple[LoadedModel, dict]:
    """The student fine-tuned on ``seq`` (``hybrid.training.adapt``), its weights in ``tmp/adapt/``; the
    model's record names where they will lie once the output is in place (``out/adapt/student.pt``), which is
    what ``hybrid.evaluate`` reloads."""
    logger.info("adapting the student to %s for %d steps (--adapt)", seq.source or seq.name, opts.adapt)
    result = adapt_student(
        loaded.model,
        loaded.cfg,
        seq,
        tmp / ADAPT_DIR,
        AdaptOptions(
            steps=int(opts.adapt),
            teacher=opts.adapt_teacher,
            anchor=opts.adapt_anchor,
            overrides=ADAPT_OVERRIDES if opts.adapt_overrides is None else tuple(opts.adapt_overrides),
            seed=opts.adapt_seed,
            sfm=opts.adapt_sfm,
            sfm_pose_weight=opts.adapt_sfm_weights[0],
            sfm_depth_weight=opts.adapt_sfm_weights[1],
        ),
        device,
        checkpoint=loaded.checkpoint,
        progress=opts.progress,
    )
    before = loaded.record()
    summary = {
        **result.summary,
        "checkpoint": f"{ADAPT_DIR}/student.pt",
        "from": str(loaded.checkpoint),
        "from_sha256": before.get("sha256"),
        "from_model_card": before.get("model_card"),
    }
    final = (Path(out) / ADAPT_DIR / "student.pt").absolute()
    adapted = replace(
        loaded,
        model=result.model,
        source="adapted",
        checkpoint=final,
        weights_dtype="float32",
        sha256=file_sha256(result.checkpoint),  # the file moves into place, bytes unchanged, at the end
    )
    return adapted, summary


@torch.no_grad()
def _before_after(
    before: torch.nn.Module, after: torch.nn.Module, plan: FramePlan, device: torch.device, count: int = 4
) -> np.ndarray:
    """Frames (top), their single-frame depth before adaptation (middle) and after it (bottom), each depth map
    coloured on its own 2-98 percentile range (the two models' scales differ), at the network's size."""
    n = len(plan.net_sequence)
    picks = np.unique(np.linspace(0, n - 1, min(n, count)).round().astype(int))
    K = torch.from_numpy(plan.K_net).float()[None].to(device)
    rows: list[list[np.ndarray]] = [[], [], []]
    for i in picks:
        image = plan.network_image(int(i))
        x = torch.from_numpy(image).permute(2, 0, 1).float()[None].to(device) / 255
        rows[0].append(image)
        for row, model in ((rows[1], before), (rows[2], after)):
            depth = model.eval()(x, None, None, K)["depth"][0, 0].cpu().numpy()
            row.append(colorize_depth(depth, mask=plan.net_sequence.mask))
    return image_grid(rows[0] + rows[1] + rows[2], cols=len(picks))


def _lookup_summary(inference) -> dict:
    """How far back the lookup frames were and how much parallax they gave (median over the frames)."""
    ages = [np.mean(a) for a in inference.source_ages if a]
    spans = [np.mean(s) for s in inference.sweep_px if s]
    if not ages:
        return {"frames_with_lookup": 0}
    return {
        "frames_with_lookup": len(ages),
        "median_age": float(np.median(ages)),
        "median_sweep_px": float(np.median(spans)),
    }


def _run_and_write(
    seq: Sequence,
    plan: FramePlan,
    loaded: LoadedModel,
    V: int,
    lookup: int | str,
    opts: ReconstructOptions,
    tmp: Path,
    device: torch.device,
    warnings: list[str],
    intrinsics: dict,
    path: Path,
    wall0: float,
    adaptation: dict | None = None,
) -> dict:
    """Inference, refinement, cloud, COLMAP model, pictures, reconstruction.json and report, all into ``tmp``."""
    n = len(seq)
    (tmp / "depth").mkdir()
    (tmp / "depth_vis").mkdir()
    skip = SKIP_DELTAS if opts.refine else ()
    preview_idx = sorted(set(np.linspace(0, n - 1, min(n, 6)).round().astype(int).tolist()))
    preview_images, preview_depths, signatures = [], [], []
    medians = []
    vis_range = None
    inference = None
    net_t0 = time.perf_counter()
    with closing(run_inference(loaded.model, plan, V, device, skip, opts.progress, lookup=lookup)) as frames:
        for i, res in frames:
            inference = res["inference"]
            depth = res["depth_full"]
            np.save(tmp / "depth" / f"{i:06d}.npy", depth)
            valid = depth > 0
            if vis_range is None and valid.any():  # one colour scale for the whole sequence (no flicker)
                vis_range = (float(np.percentile(depth[valid], 2)), float(np.percentile(depth[valid], 98)))
            vis = colorize_depth(depth, *(vis_range or (None, None)), mask=plan.mask)
            cv2.imwrite(str(tmp / "depth_vis" / f"{i:06d}.png"), cv2.cvtColor(vis, cv2.COLOR_RGB2BGR))
            medians.append(float(np.median(depth[valid])) if valid.any() else np.nan)
            image = seq.image(i)
            signatures.append(frame_signature(image))
            if i in preview_idx:
                x0, y0, cw, ch = plan.crop  # the preview drops the black border around a round field of view
                preview_images.append(image[y0 : y0 + ch, x0 : x0 + cw])
                preview_depths.append(vis[y0 : y0 + ch, x0 : x0 + cw])
    stream_seconds = time.perf_counter() - net_t0
    unrefined = np.stack(inference.poses)
    times = dict(inference.times)

    pose_source: dict = {"source": "network"}
    if opts.poses == "depth":
        t0 = time.perf_counter()
        unrefined, pose_source = depth_odometry(
            seq, lambda i: np.load(tmp / "depth" / f"{i:06d}.npy"), plan.K_full, plan.mask, unrefined
        )
        times["depth_odometry"] = time.perf_counter() - t0
        if pose_source["network_steps"]:
            warnings.append(
                f"--poses depth: PnP failed on {len(pose_source['network_steps'])} of {pose_source['steps']} "
                "steps, which keep the network's pose (frames: "
                + ", ".join(f"{i}->{i + 1}" for i in pose_source["network_steps"][:10])
                + (" ..." if len(pose_source["network_steps"]) > 10 else "")
                + ")"
            )
    t0 = time.perf_counter()
    poses = refine_trajectory(inference.edges, unrefined) if opts.refine else unrefined
    times["pose_graph"] = time.perf_counter() - t0
    write_tum(tmp / "poses.txt", poses)
    if opts.refine:
        write_tum(tmp / "poses_unrefined.txt", unrefined)

    t0 = time.perf_counter()
    median_depth = float(np.nanmedian(medians)) if np.isfinite(medians).any() else 1.0
    cs = cloud_settings(plan.full_hw, median_depth)
    try:
        points, colours = fuse_depth_maps(
            lambda i: np.load(tmp / "depth" / f"{i:06d}.npy"),
            plan.K_full,
            poses,
            images=seq.image,
            masks=plan.mask,
            stride=cs["stride"],
            voxel_size=cs["voxel_size"],
        )
    except ValueError as e:
        raise ReconstructionError(f"{path}: {e}") from None
    write_ply(tmp / "cloud.ply", points, colours)
    (tmp / "cloud.png").write_bytes(
        cloud_figure(points, colours, "fused cloud, seen from above the first camera")
    )
    times["cloud"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    names = frame_names(seq)
    H, W = plan.full_hw
    keep = (
        np.random.default_rng(0).permutation(len(points))[:200_000] if len(points) > 200_000 else slice(None)
    )
    write_colmap_model(
        tmp / "sparse",
        plan.K_full,
        (W, H),
        poses,
        points[keep],
        colours[keep] if colours is not None else None,
        names,
    )
    times["colmap_model"] = time.perf_counter() - t0

    trajectories = {"depth odometry" if opts.poses == "depth" else "network": unrefined[:, :3, 3]}
    if opts.refine:
        trajectories["refined"] = poses[:, :3, 3]
    (tmp / "trajectory.png").write_bytes(trajectory_figure(trajectories))
    if preview_images:
        cv2.imwrite(
            str(tmp / "preview.png"),
            cv2.cvtColor(preview_image(preview_images, preview_depths), cv2.COLOR_RGB2BGR),
        )

    wall = time.perf_counter() - wall0
    network_seconds = sum(v for k, v in times.items() if k in ("total", "skip_pose"))
    info = {
        "sequence": str(path.resolve()),
        "sequence_name": seq.name or path.name,
        "num_frames": n,
        "max_frames": opts.max_frames,
        "frame_names": names,
        "frame_signatures": signatures,  # so that hybrid.evaluate can tell another sequence's ground truth
        "views": V + 1,
        "num_sources": V,
        "lookup": lookup,
        "lookup_frames": _lookup_summary(inference),
        "refine": bool(opts.refine),
        "poses": pose_source,
        "skip_deltas": list(SKIP_DELTAS) if opts.refine else [],
        "input_size": [W, H],
        "network_size": [plan.net_hw[1], plan.net_hw[0]],
        "crop": list(plan.crop),
        "has_mask": plan.mask is not None,
        "K_full": plan.K_full,
        "K_network": plan.K_net,
        "intrinsics": intrinsics,
        "units": "model (self-supervised: unknown scale, nominally mm)",
        "model": loaded.record(),
        "adaptation": adaptation,
        "device": str(device),
        "fps": {
            "total": n / wall,
            "network": n / max(network_seconds, 1e-9),
            "streaming": n / stream_seconds,
        },
        "timings": {**times, "wall": wall},
        "cloud": {**cs, "num_points": int(len(points)), "median_depth": median_depth},
        "depth_vis_range": vis_range,
        "warnings": warnings,
        "notes": list(seq.notes),
    }
    write_json(tmp / INFO_NAME, info)
    render_report(tmp)
    return info
