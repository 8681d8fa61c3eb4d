"""``python -m hybrid.reconstruct SEQUENCE``: depth maps, camera poses, a point cloud and a COLMAP model.

    python -m hybrid.reconstruct SEQUENCE [--checkpoint CKPT] [--frames V] [--out DIR] [--no-refine]
        [--max-frames N] [--size WxH] [--estimate-intrinsics] [--device {cpu,cuda,mps}] [--overwrite]

SEQUENCE is a plain sequence folder, a video file or the sinus SfM folder (``hybrid.data.sequence``). The
multi-frame model runs in streaming mode (``learning.inference.StreamingDepth``) with V cached source frames:
each frame is cropped to the field-of-view mask's bounding box (when there is a mask), resized to the
network's input size (the checkpoint config's ``data.width`` x ``data.height``, or ``--size``) with K scaled
alongside, and its depth is mapped back to the full input frame (zeros outside the crop and the mask).

The camera poses chain the PoseNet's consecutive relative poses; with ``--refine`` (the default) a gtsam
Pose3 graph adds skip edges (t, t+2) and (t, t+4), estimated by the PoseNet directly on those frame pairs,
under a Huber loss, optimised with Levenberg-Marquardt (``geometry.posegraph``).

DIR (default ``SEQUENCE/reconstruction/``; for a video ``<video stem>_reconstruction/`` beside it) receives::

    depth/NNNNNN.npy      float32 H,W at the input frame's resolution, in the model's units (see below)
    depth_vis/NNNNNN.png  coloured depth (near = bright)
    poses.txt             TUM world_from_camera, one line per frame (refined when --refine)
    poses_unrefined.txt   the chained network poses (only with --refine)
    cloud.ply             fused, coloured, voxel-downsampled cloud (binary PLY: MeshLab, Open3D, CloudCompare)
    sparse/               COLMAP model (cameras/images/points3D .bin, written by pycolmap): poses + cloud
    preview.png, trajectory.png, report.html, reconstruction.json

Units: self-supervised monocular depth has no metric scale, so depth and translations are in the model's own
units (nominally mm, since training starts the depth range in mm, but only up to an unknown scale);
``hybrid.evaluate`` compares them after median / Sim(3) scaling. Everything is written into a temporary
folder beside DIR and renamed into place at the end: a failed run leaves nothing that looks complete.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from geometry.camera import crop_intrinsics, inverse_se3, resize_intrinsics, write_tum
from geometry.pointcloud import backproject_depth, voxel_downsample, write_ply
from geometry.posegraph import refine_pose_graph
from geometry.sfm import SfmError, run_colmap, write_colmap_model
from geometry.trajectory import absolute_trajectory_error, align_trajectory, path_length
from hybrid.checkpoint import CheckpointError, load_checkpoint, load_state_strict
from hybrid.config import ConfigError, TrainConfig, config_from_dict, config_to_dict, make_config
from hybrid.data.sequence import Sequence, SequenceError, read_sequence
from hybrid.metrics import resize_prediction
from hybrid.report import HtmlReport, colorize_depth, image_grid, trajectory_figure
from learning.inference import StreamingDepth
from learning.model import MultiFrameDepthModel

__all__ = [
    "ReconstructionError",
    "LoadedModel",
    "FramePlan",
    "SequenceInference",
    "DEFAULT_WEIGHTS",
    "INFO_NAME",
    "load_model",
    "model_for_info",
    "plan_frames",
    "frame_names",
    "run_inference",
    "refine_trajectory",
    "cloud_settings",
    "fuse_cloud",
    "estimate_intrinsics",
    "ReconstructOptions",
    "default_out_dir",
    "reconstruct",
    "render_report",
    "write_json",
    "to_json",
    "main",
]

logger = logging.getLogger("hybrid.reconstruct")

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_WEIGHTS = REPO_ROOT / "weights" / "default.pt"
INFO_NAME = "reconstruction.json"
UNTRAINED_PRESET = "cpu"  # architecture and input size of the fallback model when no checkpoint exists
UNTRAINED_SEED = 0  # so that hybrid.evaluate can rebuild exactly the same untrained weights
SKIP_DELTAS = (2, 4)
UNTRAINED_WARNING = (
    "NO TRAINED WEIGHTS: the model is freshly initialised (no --checkpoint given and no weights/default.pt), "
    "so these depth maps, poses and the point cloud are MEANINGLESS. Train one with `python -m hybrid.train` "
    "and pass --checkpoint."
)


class ReconstructionError(RuntimeError):
    """A reconstruction that cannot be made (bad input, failed estimation); the message says what to do."""


# ----------------------------------------------------------------------------------------------------------
# JSON helpers (shared with hybrid.evaluate)
# ----------------------------------------------------------------------------------------------------------
def to_json(value):
    """Plain JSON values from numpy scalars / arrays, tuples and paths; non-finite floats become None."""
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: str | os.PathLike, data: dict) -> Path:
    """Write ``to_json(data)`` atomically (temp file + rename); strict JSON (no NaN)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(to_json(data), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


# ----------------------------------------------------------------------------------------------------------
# Model
# ----------------------------------------------------------------------------------------------------------
@dataclass
class LoadedModel:
    """A student model in eval mode and where it came from (``source``: checkpoint, default or untrained)."""

    model: MultiFrameDepthModel
    cfg: TrainConfig
    source: str
    checkpoint: Path | None
    step: int | None = None

    @property
    def untrained(self) -> bool:
        return self.source == "untrained"


def _build_student(cfg: TrainConfig) -> MultiFrameDepthModel:
    from hybrid.train import build_student  # hybrid.train pulls in the training stack; import when needed

    return build_student(cfg)


def load_model(
    checkpoint: str | os.PathLike | None,
    device: torch.device | str = "cpu",
    default_weights: str | os.PathLike | None = None,
) -> LoadedModel:
    """The student to run: ``checkpoint``; else ``weights/default.pt`` when it exists; else a freshly
    initialised model (preset ``cpu``, seed 0) with a loud warning.

    Raises ``CheckpointError`` for a missing or unreadable file, a teacher checkpoint, or weights of another
    architecture.
    """
    device = torch.device(device)
    default = Path(default_weights) if default_weights is not None else DEFAULT_WEIGHTS
    path, source = (Path(checkpoint), "checkpoint") if checkpoint else (default, "default")
    if checkpoint is None and not default.is_file():
        logger.warning("!" * 100)
        logger.warning(UNTRAINED_WARNING)
        logger.warning("!" * 100)
        cfg = make_config(UNTRAINED_PRESET)
        with torch.random.fork_rng(
            devices=[]
        ):  # seeded (evaluate rebuilds it) without touching the caller's RNG
            torch.manual_seed(UNTRAINED_SEED)
            model = _build_student(cfg)
        return LoadedModel(model.to(device).eval(), cfg, "untrained", None)
    ckpt = load_checkpoint(path, kind="student", map_location="cpu")
    if "config" not in ckpt:
        raise CheckpointError(f"{path}: student checkpoint without a config entry (written by hybrid.train?)")
    try:
        cfg = config_from_dict(ckpt["config"], str(path))
    except ConfigError as e:
        raise CheckpointError(f"{path}: its config does not fit this version: {e}") from None
    try:
        model = _build_student(cfg)
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: cannot build the model its config describes: {e}") from None
    load_state_strict(model, ckpt["model"], path)
    step = ckpt.get("step")
    logger.info("loaded %s (step %s, preset %s)", path, step, cfg.preset)
    return LoadedModel(
        model.to(device).eval(), cfg, source, path.resolve(), None if step is None else int(step)
    )


def model_for_info(info: dict, device: torch.device | str = "cpu") -> LoadedModel:
    """Rebuild the model a reconstruction used, from its ``reconstruction.json`` entries."""
    model = info["model"]
    if model["source"] == "untrained":
        cfg = config_from_dict(model["config"], INFO_NAME)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(model.get("seed", UNTRAINED_SEED))
            student = _build_student(cfg)
        return LoadedModel(student.to(device).eval(), cfg, "untrained", None)
    return load_model(model["checkpoint"], device)


# ----------------------------------------------------------------------------------------------------------
# Frames -> network input -> depth back in the full frame
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FramePlan:
    """How a full input frame maps to the network input, and the network's depth back to the full frame.

    Attributes:
        full_hw: (H, W) of the input frames; crop: (x0, y0, w, h) window of the full frame that the network
        sees (the mask's bounding box, or the whole frame); net_hw: network input (H, W); K_full / K_net: 3x3
        intrinsics of the full frames and of the network input; mask: ``H,W`` bool field of view of the full
        frames or None.
    """

    full_hw: tuple[int, int]
    crop: tuple[int, int, int, int]
    net_hw: tuple[int, int]
    K_full: np.ndarray
    K_net: np.ndarray
    mask: np.ndarray | None
    net_sequence: Sequence = field(repr=False)

    def network_image(self, i: int) -> np.ndarray:
        """Frame i as the network sees it: RGB uint8 ``net_h, net_w, 3``."""
        return self.net_sequence.image(i)

    def depth_to_full(self, depth_net: np.ndarray) -> np.ndarray:
        """Network depth ``net_h, net_w`` -> float32 ``H,W`` of the full frame (0 outside the crop / mask).

        Resized as inverse depth (``hybrid.metrics.resize_prediction``), with the pixel-centre convention
        that K follows, so a pixel keeps its ray.
        """
        depth_net = np.asarray(depth_net, dtype=np.float32)
        if depth_net.shape != self.net_hw:
            raise ValueError(f"network depth must be {self.net_hw}, got {depth_net.shape}")
        x0, y0, w, h = self.crop
        out = np.zeros(self.full_hw, np.float32)
        out[y0 : y0 + h, x0 : x0 + w] = resize_prediction(depth_net, (h, w))
        if self.mask is not None:
            out[~self.mask] = 0.0
        return out


def plan_frames(seq: Sequence, width: int, height: int) -> FramePlan:
    """Crop to the mask's bounding box (when masked), resize to ``width`` x ``height``; needs K."""
    K = seq.require_K()
    if width % 32 or height % 32 or width <= 0 or height <= 0:
        raise ReconstructionError(
            f"network input size must be positive multiples of 32, got {width}x{height}"
        )
    H, W = seq.size
    if seq.mask is not None:
        ys, xs = np.nonzero(seq.mask)
        if len(xs) == 0:
            raise SequenceError(f"{seq.source or seq.name}: the field-of-view mask is empty")
        crop = (int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))
        cropped = seq.cropped(*crop)
    else:
        crop = (0, 0, W, H)
        cropped = seq
    net = cropped.resized(width, height)
    K_net = resize_intrinsics(crop_intrinsics(K, crop[0], crop[1]), (crop[3], crop[2]), (height, width))
    return FramePlan((H, W), crop, (height, width), np.asarray(K, float), K_net, seq.mask, net)


def frame_names(seq: Sequence) -> list[str]:
    """Image names for the COLMAP model: the frames' file names, or ``000000.png ...`` for videos/arrays."""
    if isinstance(seq.images, list):
        names = [Path(p).name for p in seq.images]
        if len(set(names)) == len(names):
            return names
    return [f"{i:06d}.png" for i in range(len(seq))]


# ----------------------------------------------------------------------------------------------------------
# Inference
# ----------------------------------------------------------------------------------------------------------
def _to_tensor(image: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float().div(255.0).to(device)


class SequenceInference:
    """Frame-by-frame depth and poses with V cached sources, plus the pose-graph edges.

    ``push(image)`` takes an RGB uint8 frame at the network's input size and returns ``depth`` (float32
    ``h,w``), ``world_from_camera`` (4x4, chained; frame 0 is the world), ``sources_used`` and ``times``
    (seconds per part). ``edges`` collects ``{(i, j): i_from_j}``: the consecutive ones from the chain and,
    for each d in ``skip_deltas``, (t - d, t) from the PoseNet on that frame pair.
    """

    def __init__(
        self,
        model: MultiFrameDepthModel,
        K_net: np.ndarray,
        num_sources: int,
        device: torch.device | str = "cpu",
        skip_deltas: tuple[int, ...] = SKIP_DELTAS,
    ):
        self.device = torch.device(device)
        self.model = model
        K = torch.as_tensor(np.asarray(K_net), dtype=torch.float32, device=self.device)[None]
        self.stream = StreamingDepth(model, K, num_sources=num_sources)
        self.skip_deltas = tuple(int(d) for d in skip_deltas)
        self.recent: deque = deque(maxlen=max(self.skip_deltas, default=0) or 1)
        self.poses: list[np.ndarray] = []
        self.edges: dict[tuple[int, int], np.ndarray] = {}
        self.times: dict[str, float] = {}

    @torch.no_grad()
    def push(self, image: np.ndarray) -> dict:
        frame = _to_tensor(image, self.device)
        out = self.stream.push(frame)
        t = len(self.poses)
        T = out["world_from_camera"].double().cpu().numpy()
        if t > 0:
            self.edges[(t - 1, t)] = np.linalg.inv(self.poses[-1]) @ T
        times = dict(out["times"])
        t0 = time.perf_counter()
        for d in self.skip_deltas:
            if t - d >= 0:
                # PoseNet(earlier, later) -> later_from_earlier; the edge (t - d, t) carries (t - d)_from_t.
                later_from_earlier = self.model.pose_net(self.recent[-d], frame)
                self.edges[(t - d, t)] = inverse_se3(later_from_earlier)[0].double().cpu().numpy()
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        times["skip_pose"] = time.perf_counter() - t0
        for k, v in times.items():
            self.times[k] = self.times.get(k, 0.0) + float(v)
        if self.skip_deltas:
            self.recent.append(frame)
        self.poses.append(T)
        return {
            "depth": out["depth"][0, 0].float().cpu().numpy(),
            "world_from_camera": T,
            "sources_used": out["sources_used"],
            "times": times,
        }


def run_inference(
    model: MultiFrameDepthModel,
    plan: FramePlan,
    num_sources: int,
    device: torch.device | str = "cpu",
    skip_deltas: tuple[int, ...] = SKIP_DELTAS,
    progress: bool = True,
    desc: str = "depth",
) -> Iterator[tuple[int, dict]]:
    """Yield ``(i, result)`` per frame, where result is ``SequenceInference.push``'s dict plus ``depth_full``
    (float32 at the input resolution). The ``SequenceInference`` is the generator's ``inference`` attribute
    after the first frame; see ``reconstruct`` for the usage."""
    from tqdm import tqdm

    inference = SequenceInference(model, plan.K_net, num_sources, device, skip_deltas)
    n = len(plan.net_sequence)
    for i in tqdm(range(n), desc=desc, unit="frame", disable=not progress, file=sys.stderr, mininterval=0.5):
        result = inference.push(plan.network_image(i))
        result["depth_full"] = plan.depth_to_full(result["depth"])
        result["inference"] = inference
        yield i, result


def refine_trajectory(edges: dict, initial: np.ndarray) -> np.ndarray:
    """Pose-graph refinement of ``initial`` ``N,4,4`` from relative-pose ``edges`` (gtsam, Huber, LM).

    An edge spanning d frames gets weight 1/d (sigmas x sqrt(d)): its translation is about d times longer
    and so is the network's error on it, as for a chain of d consecutive estimates. On noisy synthetic
    odometry this lowers the refined ATE by about a tenth more than equal weights.
    """
    if len(initial) < 3:
        return np.array(initial, copy=True)
    weights = {(i, j): 1.0 / abs(j - i) for i, j in edges}
    return refine_pose_graph(edges, initial, weights=weights)


# ----------------------------------------------------------------------------------------------------------
# Point cloud
# ----------------------------------------------------------------------------------------------------------
def cloud_settings(full_hw: tuple[int, int], median_depth: float, points_per_frame: int = 20000) -> dict:
    """Pixel stride (about ``points_per_frame`` points a frame) and voxel size (0.5% of the median depth)."""
    stride = max(1, math.ceil(math.sqrt(full_hw[0] * full_hw[1] / points_per_frame)))
    voxel = max(0.005 * float(median_depth), 1e-9)
    return {"stride": int(stride), "voxel_size": voxel}


def fuse_cloud(
    depth_of: Callable[[int], np.ndarray],
    image_of: Callable[[int], np.ndarray] | None,
    K: np.ndarray,
    world_from_camera: np.ndarray,
    mask: np.ndarray | None,
    stride: int,
    voxel_size: float,
    depth_scale: float = 1.0,
    max_points: int = 2_000_000,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Fuse per-frame depth maps into one voxel-downsampled cloud without holding all frames in memory.

    depth_of(i) / image_of(i): ``H,W`` depth and RGB uint8 ``H,W,3`` of frame i; depths are multiplied by
    ``depth_scale``; frames with a non-finite pose are skipped. Returns ``(points M,3, colours M,3 or None)``.
    """
    points: list[np.ndarray] = []
    colours: list[np.ndarray] = []
    count = 0
    for i, T in enumerate(np.asarray(world_from_camera, dtype=np.float64)):
        if not np.isfinite(T).all():
            continue
        image = image_of(i) if image_of is not None else None
        p, c = backproject_depth(depth_of(i) * depth_scale, K, T, image, mask, stride)
        points.append(p)
        if c is not None:
            colours.append(c)
        count += len(p)
        if count > max_points:  # keep memory bounded on long sequences: merge what we have so far
            merged = voxel_downsample(
                np.concatenate(points), np.concatenate(colours) if colours else None, voxel_size
            )
            points, colours = [merged[0]], [merged[1]] if merged[1] is not None else []
            count = len(merged[0])
    if not points:
        raise ReconstructionError("no frame has a finite pose: cannot fuse a point cloud")
    return voxel_downsample(np.concatenate(points), np.concatenate(colours) if colours else None, voxel_size)


# ----------------------------------------------------------------------------------------------------------
# Intrinsics by COLMAP self-calibration
# ----------------------------------------------------------------------------------------------------------
def estimate_intrinsics(
    seq: Sequence,
    work_dir: str | os.PathLike,
    camera_model: str = "SIMPLE_RADIAL",
    max_frames: int = 60,
    max_size: int = 1024,
    num_threads: int = 2,
    seed: int = 0,
) -> tuple[np.ndarray, dict]:
    """Estimate K by COLMAP self-calibration: SIFT, sequential matching and incremental mapping with the focal
    length (and the radial term of SIMPLE_RADIAL) refined by bundle adjustment; principal point fixed at the
    image centre. Returns K (3x3, pixels of ``seq``'s frames, pixel centres at integers) and a summary.

    At most ``max_frames`` frames (evenly subsampled) go to COLMAP, shrunk so that their larger side is at
    most ``max_size`` (``geometry.sfm.run_colmap`` with ``K=None``). Only the pinhole part is used
    downstream; a large radial term is reported. Raises ReconstructionError when COLMAP cannot register at
    least 3 frames.
    """
    n = len(seq)
    step = max(1, math.ceil(n / max_frames))
    indices = list(range(0, n, step))
    H, W = seq.size
    s = min(1.0, max_size / max(H, W))
    size = (max(8, round(W * s)), max(8, round(H * s)))  # (W, H) of the frames COLMAP sees

    def frames() -> Iterator[np.ndarray]:  # one frame in memory at a time
        for i in indices:
            im = seq.image(i)
            yield cv2.resize(im, size, interpolation=cv2.INTER_AREA) if s < 1.0 else im

    mask = None
    if seq.mask is not None:
        mask = cv2.resize(seq.mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)
    failure = (
        f"{seq.source or seq.name}: COLMAP self-calibration registered fewer than 3 of {len(indices)} frames "
        "(too little texture or camera motion); provide intrinsics.txt instead"
    )
    try:
        res = run_colmap(
            frames(),
            None,
            work_dir,
            image_names=[f"{i:06d}.png" for i in indices],
            mask=mask,
            num_threads=num_threads,
            max_num_features=4096,
            overlap=10,
            min_model_size=3,
            init_min_tri_angle=4.0,  # endoscopic motion is slow: small baselines
            seed=seed,
            camera_model=camera_model,
        )
    except SfmError as e:
        raise ReconstructionError(failure) from e
    if len(res.registered) < 3:
        raise ReconstructionError(failure)
    K = resize_intrinsics(res.K, (size[1], size[0]), (H, W))
    info = {
        "method": f"COLMAP self-calibration ({camera_model}, focal refined by bundle adjustment)",
        "camera_params": [float(v) for v in res.camera_params],
        "registered": len(res.registered),
        "frames_used": len(indices),
        "colmap_size": list(size),
    }
    if camera_model == "SIMPLE_RADIAL" and abs(float(res.extra_params[0])) > 0.05:
        info["warning"] = (
            f"radial distortion k1 = {float(res.extra_params[0]):.3f} is large; the network assumes undistorted "
            "frames, so undistort them first for accurate geometry"
        )
        logger.warning(info["warning"])
    logger.info(
        "estimated K by %s: fx %.1f fy %.1f cx %.1f cy %.1f (%d frames registered)",
        info["method"],
        K[0, 0],
        K[1, 1],
        K[0, 2],
        K[1, 2],
        info["registered"],
    )
    return K, info


# ----------------------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------------------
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


def render_report(recon_dir: str | os.PathLike, metrics: dict | None = None) -> Path:
    """(Re-)write ``report.html`` from the folder's ``reconstruction.json``, pictures and ``metrics.json``."""
    recon_dir = Path(recon_dir)
    info = json.loads((recon_dir / INFO_NAME).read_text())
    if metrics is None and (recon_dir / "metrics.json").is_file():
        metrics = json.loads((recon_dir / "metrics.json").read_text())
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
        ("source frames V", info["num_sources"]),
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
    rep.table(["part", "seconds (all frames)"], [(k, float(v)) for k, v in info["timings"].items()])
    if (recon_dir / "preview.png").is_file():
        rep.heading("Depth", 2)
        rep.image(
            (recon_dir / "preview.png").read_bytes(),
            "frames (top) and predicted depth (bottom; bright = near)",
        )
    if (recon_dir / "trajectory.png").is_file():
        rep.heading("Trajectory", 2)
        rep.image((recon_dir / "trajectory.png").read_bytes(), "camera centres")
    traj = info.get("trajectory_vs_gt")
    if traj:
        rep.text(f"Against the sequence's poses ({traj['units']}), after Sim(3) alignment:")
        rep.table(
            ["trajectory", "ATE RMSE", "ATE / path length", "frames"],
            [(k, v["rmse"], v["relative"], v["n_frames"]) for k, v in traj["ate"].items()],
        )
    if metrics:
        _report_metrics(rep, metrics, recon_dir)
    return rep.write(recon_dir / "report.html")


def _report_metrics(rep: HtmlReport, m: dict, recon_dir: Path) -> None:
    rep.heading("Evaluation", 2)
    s = m.get("settings", {})
    rep.text(
        f"Ground truth: {s.get('gt')} (units {s.get('gt_units')}); depth range ({s.get('min_depth')}, "
        f"{s.get('max_depth')}), per-frame median scaling."
    )
    for note in m.get("notes", []):
        rep.text(note)
    keys = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
    header = ["rows", "frames"] + [h for k in keys for h in (k, "95% CI")]
    depth_rows = []
    if "abs_rel" in m:
        depth_rows.append(
            ["dense depth, V = " + str(s.get("num_sources")), m.get("n_frames")]
            + [c for k in keys for c in _ci(m.get(k))]
        )
    for row in m.get("sweep", {}).get("results", []):
        depth_rows.append(
            [f"sweep V = {row['V']} ({row['kind']})", row.get("n_frames")]
            + [c for k in keys for c in _ci(row.get(k))]
        )
    if "sfm_depth" in m:
        d = m["sfm_depth"]
        depth_rows.append(["at SfM points", d.get("n_frames")] + [c for k in keys for c in _ci(d.get(k))])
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


def _preview(images: list[np.ndarray], depths: list[np.ndarray], tile_width: int = 240) -> np.ndarray:
    h, w = images[0].shape[:2]
    tw = min(tile_width, w)
    th = max(1, round(h * tw / w))
    top = [cv2.resize(im, (tw, th), interpolation=cv2.INTER_AREA) for im in images]
    bottom = [cv2.resize(d, (tw, th), interpolation=cv2.INTER_NEAREST) for d in depths]
    return image_grid(top + bottom, cols=len(images))


# ----------------------------------------------------------------------------------------------------------
# The whole run
# ----------------------------------------------------------------------------------------------------------
def default_out_dir(sequence_path: Path) -> Path:
    if sequence_path.is_file():
        return sequence_path.with_name(f"{sequence_path.stem}_reconstruction")
    return sequence_path / "reconstruction"


def _check_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ReconstructionError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ReconstructionError(f"{out}: folder exists and is not empty (pass --overwrite to replace it)")


def _missing_intrinsics_message(seq: Sequence, path: Path) -> str:
    where = path.with_name("intrinsics.txt") if path.is_file() else path / "intrinsics.txt"
    return (
        f"{path}: the camera intrinsics are unknown. Provide them as {where} (3 rows of 3 numbers: "
        "'fx 0 cx' / '0 fy cy' / '0 0 1', in pixels of the frames, pixel centres at integer coordinates), "
        "or pass --estimate-intrinsics to estimate them with COLMAP self-calibration"
    )


@dataclass
class ReconstructOptions:
    sequence: Path
    out: Path | None = None
    checkpoint: Path | None = None
    num_sources: int = 2
    refine: bool = True
    max_frames: int | None = None
    size: tuple[int, int] | None = None  # (width, height) network input override
    estimate_intrinsics: bool = False
    device: str | None = None
    overwrite: bool = False
    progress: bool = True
    default_weights: Path | None = None


def reconstruct(opts: ReconstructOptions) -> dict:
    """Run the whole reconstruction (see the module docstring); returns the ``reconstruction.json`` dict.

    Raises SequenceError, CheckpointError or ReconstructionError for bad input; nothing is left at the
    output path on failure.
    """
    wall0 = time.perf_counter()
    path = Path(opts.sequence)
    seq = read_sequence(path)
    out = Path(opts.out) if opts.out else default_out_dir(path)
    _check_out_dir(out, opts.overwrite)
    if opts.max_frames is not None:
        if opts.max_frames < 1:
            raise ReconstructionError(f"--max-frames must be >= 1, got {opts.max_frames}")
        seq = seq.subset(range(min(opts.max_frames, len(seq))))
    V = int(opts.num_sources)
    if V < 0:
        raise ReconstructionError(f"--frames must be >= 0, got {V}")
    if len(seq) < V + 1:
        raise ReconstructionError(
            f"{path}: {len(seq)} frame(s), but V = {V} source frames need at least {V + 1}; pass a smaller --frames"
        )
    if seq.K is None and not opts.estimate_intrinsics:
        raise ReconstructionError(_missing_intrinsics_message(seq, path))

    from hybrid.train import TrainingError, pick_device

    try:
        device = pick_device(opts.device, 0)
    except TrainingError as e:
        raise ReconstructionError(str(e)) from None
    loaded = load_model(opts.checkpoint, device, opts.default_weights)
    width, height = opts.size or (loaded.cfg.data.width, loaded.cfg.data.height)

    warnings: list[str] = []
    if loaded.untrained:
        warnings.append(UNTRAINED_WARNING)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        intrinsics = {"source": "intrinsics given with the sequence"}
        if seq.K is None:
            logger.info("estimating intrinsics with COLMAP self-calibration (--estimate-intrinsics)")
            K_est, est = estimate_intrinsics(seq, tmp / "_intrinsics")
            shutil.rmtree(tmp / "_intrinsics", ignore_errors=True)
            intrinsics = {"source": "ESTIMATED by " + est["method"], **est}
            warnings.append(
                f"intrinsics were estimated by COLMAP self-calibration ({est['registered']} frames registered): "
                f"fx {K_est[0, 0]:.1f}, fy {K_est[1, 1]:.1f}, cx {K_est[0, 2]:.1f}, cy {K_est[1, 2]:.1f} px"
                + (f"; {est['warning']}" if "warning" in est else "")
            )
            logger.warning(warnings[-1])
            seq = replace(seq, K=K_est)
        plan = plan_frames(seq, width, height)
        info = _run_and_write(seq, plan, loaded, V, opts, tmp, device, warnings, intrinsics, path, wall0)
        old = None
        if out.exists():
            old = out.with_name(f".{out.name}.{os.getpid()}.old")
            os.rename(out, old)
        os.rename(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info("wrote %s", out)
    info["out"] = str(out)
    return info


def _run_and_write(
    seq: Sequence,
    plan: FramePlan,
    loaded: LoadedModel,
    V: int,
    opts: ReconstructOptions,
    tmp: Path,
    device: torch.device,
    warnings: list[str],
    intrinsics: dict,
    path: Path,
    wall0: float,
) -> dict:
    """Inference, refinement, cloud, COLMAP model, pictures, reconstruction.json and report, all into ``tmp``."""
    n = len(seq)
    (tmp / "depth").mkdir()
    (tmp / "depth_vis").mkdir()
    skip = SKIP_DELTAS if opts.refine else ()
    preview_idx = sorted(set(np.linspace(0, n - 1, min(n, 6)).round().astype(int).tolist()))
    preview_images, preview_depths = [], []
    medians = []
    vis_range = None
    inference = None
    net_t0 = time.perf_counter()
    for i, res in run_inference(loaded.model, plan, V, device, skip, opts.progress):
        inference = res["inference"]
        depth = res["depth_full"]
        np.save(tmp / "depth" / f"{i:06d}.npy", depth)
        valid = depth > 0
        if vis_range is None and valid.any():  # one colour scale for the whole sequence (no flicker)
            vis_range = (float(np.percentile(depth[valid], 2)), float(np.percentile(depth[valid], 98)))
        vis = colorize_depth(depth, *(vis_range or (None, None)), mask=plan.mask)
        cv2.imwrite(str(tmp / "depth_vis" / f"{i:06d}.png"), cv2.cvtColor(vis, cv2.COLOR_RGB2BGR))
        medians.append(float(np.median(depth[valid])) if valid.any() else np.nan)
        if i in preview_idx:
            x0, y0, cw, ch = plan.crop  # the preview drops the black border around a round field of view
            preview_images.append(seq.image(i)[y0 : y0 + ch, x0 : x0 + cw])
            preview_depths.append(vis[y0 : y0 + ch, x0 : x0 + cw])
    stream_seconds = time.perf_counter() - net_t0
    unrefined = np.stack(inference.poses)
    times = dict(inference.times)

    t0 = time.perf_counter()
    poses = refine_trajectory(inference.edges, unrefined) if opts.refine else unrefined
    times["pose_graph"] = time.perf_counter() - t0
    write_tum(tmp / "poses.txt", poses)
    if opts.refine:
        write_tum(tmp / "poses_unrefined.txt", unrefined)

    t0 = time.perf_counter()
    median_depth = float(np.nanmedian(medians)) if np.isfinite(medians).any() else 1.0
    cs = cloud_settings(plan.full_hw, median_depth)
    points, colours = fuse_cloud(
        lambda i: np.load(tmp / "depth" / f"{i:06d}.npy"),
        seq.image,
        plan.K_full,
        poses,
        plan.mask,
        cs["stride"],
        cs["voxel_size"],
    )
    write_ply(tmp / "cloud.ply", points, colours)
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

    trajectories = {"network": unrefined[:, :3, 3]}
    if opts.refine:
        trajectories["refined"] = poses[:, :3, 3]
    traj_vs_gt = None
    if seq.has_poses and n >= 3:
        gt = seq.world_from_camera
        ate = {}
        variants = {"unrefined": unrefined, "refined": poses} if opts.refine else {"network": unrefined}
        length = path_length(gt)
        trajectories = {"ground truth": gt[:, :3, 3]}
        for name, T in variants.items():
            try:
                e = absolute_trajectory_error(T, gt, "sim3")
            except ValueError as err:  # e.g. a static camera: no alignment
                logger.warning("ATE of the %s trajectory not computed: %s", name, err)
                continue
            ate[name] = {
                "rmse": e["rmse"],
                "relative": e["rmse"] / length if length > 0 else None,
                "n_frames": e["n_frames"],
                "scale": e["scale"],
            }
            trajectories[f"{name} (Sim(3)-aligned)"] = align_trajectory(T, gt, "sim3")[0][:, :3, 3]
            logger.info(
                "ATE RMSE of the %s trajectory vs the sequence's poses: %.4g %s (%.2f%% of the path)",
                name,
                e["rmse"],
                seq.units,
                100 * e["rmse"] / max(length, 1e-12),
            )
        traj_vs_gt = {"units": seq.units, "path_length": length, "ate": ate}
    (tmp / "trajectory.png").write_bytes(trajectory_figure(trajectories))
    if preview_images:
        cv2.imwrite(
            str(tmp / "preview.png"),
            cv2.cvtColor(_preview(preview_images, preview_depths), cv2.COLOR_RGB2BGR),
        )

    wall = time.perf_counter() - wall0
    network_seconds = sum(v for k, v in times.items() if k in ("total", "skip_pose"))
    info = {
        "sequence": str(path.resolve()),
        "sequence_name": seq.name or path.name,
        "num_frames": n,
        "max_frames": opts.max_frames,
        "frame_names": names,
        "num_sources": V,
        "refine": bool(opts.refine),
        "skip_deltas": list(SKIP_DELTAS) if opts.refine else [],
        "input_size": [W, H],
        "network_size": [plan.net_hw[1], plan.net_hw[0]],
        "crop": list(plan.crop),
        "has_mask": plan.mask is not None,
        "K_full": plan.K_full,
        "K_network": plan.K_net,
        "intrinsics": intrinsics,
        "units": "model (self-supervised: unknown scale, nominally mm)",
        "model": {
            "source": loaded.source,
            "checkpoint": str(loaded.checkpoint) if loaded.checkpoint else None,
            "step": loaded.step,
            "preset": loaded.cfg.preset,
            "config": config_to_dict(loaded.cfg),
            "seed": UNTRAINED_SEED if loaded.untrained else None,
            "depth_range": [
                float(loaded.model.depth_net.cost_volume.depth_range.d_min),
                float(loaded.model.depth_net.cost_volume.depth_range.d_max),
            ],
        },
        "device": str(device),
        "fps": {
            "total": n / wall,
            "network": n / max(network_seconds, 1e-9),
            "streaming": n / stream_seconds,
        },
        "timings": {**times, "wall": wall},
        "cloud": {**cs, "num_points": int(len(points)), "median_depth": median_depth},
        "depth_vis_range": vis_range,
        "trajectory_vs_gt": traj_vs_gt,
        "warnings": warnings,
        "notes": list(seq.notes),
    }
    write_json(tmp / INFO_NAME, info)
    render_report(tmp)
    return info


# ----------------------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------------------
def _parse_size(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"size must look like WIDTHxHEIGHT (e.g. 320x256), got {text!r}")
    w, h = int(parts[0]), int(parts[1])
    if w <= 0 or h <= 0 or w % 32 or h % 32:
        raise argparse.ArgumentTypeError(f"width and height must be positive multiples of 32, got {w}x{h}")
    return w, h


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.reconstruct",
        description="Depth maps, camera poses, a point cloud and a COLMAP model of an endoscopic sequence.",
    )
    p.add_argument("sequence", type=Path, help="sequence folder, video file, or sinus SfM folder")
    p.add_argument(
        "--checkpoint", type=Path, help="student checkpoint (default: weights/default.pt, if present)"
    )
    p.add_argument(
        "--frames", type=int, default=2, metavar="V", help="source frames in the cost volume (default 2)"
    )
    p.add_argument("--out", type=Path, help="output folder (default SEQUENCE/reconstruction/)")
    p.add_argument(
        "--refine",
        dest="refine",
        action="store_true",
        default=True,
        help="gtsam pose-graph refinement with skip pairs (t, t+2), (t, t+4) (default)",
    )
    p.add_argument("--no-refine", dest="refine", action="store_false", help="keep the chained network poses")
    p.add_argument("--max-frames", type=int, help="use only the first N frames")
    p.add_argument("--size", type=_parse_size, help="network input WIDTHxHEIGHT (default: the checkpoint's)")
    p.add_argument(
        "--estimate-intrinsics",
        action="store_true",
        help="without intrinsics.txt: estimate K by COLMAP self-calibration (SIMPLE_RADIAL)",
    )
    p.add_argument("--device", choices=["cpu", "cuda", "mps"], help="default: cuda, then mps, then cpu")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING if args.quiet else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    opts = ReconstructOptions(
        sequence=args.sequence,
        out=args.out,
        checkpoint=args.checkpoint,
        num_sources=args.frames,
        refine=args.refine,
        max_frames=args.max_frames,
        size=args.size,
        estimate_intrinsics=args.estimate_intrinsics,
        device=args.device,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    try:
        info = reconstruct(opts)
    except (SequenceError, CheckpointError, ReconstructionError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    fps = info["fps"]
    print(f"wrote {info['out']}")
    print(
        f"{info['num_frames']} frames in {info['timings']['wall']:.1f} s: {fps['total']:.2f} frames/s overall, "
        f"{fps['network']:.2f} frames/s network only ({info['device']})"
    )
    traj = info.get("trajectory_vs_gt")
    if traj:
        for name, e in traj["ate"].items():
            print(
                f"ATE RMSE vs the sequence's poses, {name}: {e['rmse']:.4g} {traj['units']}"
                + (f" ({100 * e['relative']:.2f}% of the path)" if e["relative"] is not None else "")
            )
    for w in info["warnings"]:
        print(f"WARNING: {w}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
