"""What an evaluation reads: the folder ``hybrid.reconstruct`` wrote, and the ground truth (a sequence
with depth and/or poses, or the sinus SfM folder with its sparse points)."""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from geometry.camera import read_tum
from hybrid.data.files import frame_signature
from hybrid.data.readers import read_sequence
from hybrid.data.sequence import Sequence
from hybrid.data.sinus import SinusReconstruction, is_sinus_folder, read_sinus
from hybrid.errors import EvaluationError, SequenceError
from hybrid.reconstruction.report import INFO_NAME

__all__ = [
    "Reconstruction",
    "read_reconstruction",
    "GroundTruth",
    "read_ground_truth",
    "check_same_frames",
    "check_depth_values",
    "sfm_points",
    "source_frames",
]

logger = logging.getLogger(__name__)


@dataclass
class Reconstruction:
    """What ``hybrid.reconstruct`` wrote: ``info`` (reconstruction.json), depth files, poses."""

    path: Path
    info: dict
    depth_files: list[Path]
    poses: np.ndarray
    poses_unrefined: np.ndarray | None

    def depth(self, i: int) -> np.ndarray:
        return np.load(self.depth_files[i], allow_pickle=False)

    def trajectories(self) -> dict[str, np.ndarray]:
        """``{"refined": .., "unrefined": ..}`` with refinement, else ``{"depth_odometry": ..}`` for poses from
        the depth maps (``--poses depth``) or ``{"network": ..}`` for the chained PoseNet."""
        if self.poses_unrefined is not None:
            return {"refined": self.poses, "unrefined": self.poses_unrefined}
        source = (self.info.get("poses") or {}).get("source", "network")
        return {"depth_odometry" if source == "depth" else "network": self.poses}


def read_reconstruction(path: str | os.PathLike) -> Reconstruction:
    """Read a reconstruction folder; EvaluationError naming what is missing or inconsistent."""
    path = Path(path)
    info_path = path / INFO_NAME
    if not info_path.is_file():
        raise EvaluationError(f"{path}: no {INFO_NAME}: not a folder written by python -m hybrid.reconstruct")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as e:
        raise EvaluationError(f"{info_path}: not valid JSON ({e})") from None
    n = int(info["num_frames"])
    depth_files = sorted((path / "depth").glob("*.npy"))
    if len(depth_files) != n:
        raise EvaluationError(f"{path / 'depth'}: {len(depth_files)} depth maps, {INFO_NAME} says {n} frames")

    def poses(name: str) -> np.ndarray | None:
        if not (path / name).is_file():
            return None
        try:
            _, T = read_tum(path / name)
        except ValueError as e:
            raise EvaluationError(str(e)) from None
        if len(T) != n:
            raise EvaluationError(f"{path / name}: {len(T)} poses for {n} frames")
        return T

    T = poses("poses.txt")
    if T is None:
        raise EvaluationError(f"{path / 'poses.txt'}: missing")
    return Reconstruction(
        path, info, depth_files, T, poses("poses_unrefined.txt") if info["refine"] else None
    )


@dataclass
class GroundTruth:
    """The reference: the first ``n`` frames of a sequence, and the SfM points of a sinus folder."""

    path: Path
    sequence: Sequence
    sinus: SinusReconstruction | None

    @property
    def units(self) -> str:
        return self.sequence.units


def read_ground_truth(path: str | os.PathLike, num_frames: int, input_size: tuple[int, int]) -> GroundTruth:
    """The ground-truth sequence cut to ``num_frames``; its frames must be ``input_size`` (W, H)."""
    path = Path(path)
    sinus = read_sinus(path) if path.is_dir() and is_sinus_folder(path) else None
    seq = sinus.sequence if sinus is not None else read_sequence(path)
    if len(seq) < num_frames:
        raise EvaluationError(f"{path}: {len(seq)} frames, but the reconstruction has {num_frames}")
    if seq.size != (input_size[1], input_size[0]):
        raise EvaluationError(
            f"{path}: frames are {seq.width}x{seq.height} but the reconstruction's depth maps are "
            f"{input_size[0]}x{input_size[1]}: not the ground truth of this reconstruction"
        )
    return GroundTruth(path, seq.subset(range(num_frames)), sinus)


def check_same_frames(
    rec: Reconstruction, gt: GroundTruth, samples: int = 12, tolerance: float = 8.0
) -> None:
    """Raise EvaluationError when the ground truth's frames are not the reconstruction's input: up to
    ``samples`` evenly spaced frames are compared by :func:`hybrid.data.files.frame_signature` (mean grey
    level of 4x4 cells; a re-encoded copy of the same frames stays within a few levels)."""
    signatures = rec.info.get("frame_signatures")
    if not signatures:
        logger.warning(
            "%s: no frame signatures (an older reconstruction): cannot check the ground truth", rec.path
        )
        return
    n = len(gt.sequence)
    picked = sorted(set(np.linspace(0, n - 1, min(n, samples)).round().astype(int).tolist()))
    off = []
    for i in picked:
        diff = float(np.abs(np.subtract(frame_signature(gt.sequence.image(i)), signatures[i])).mean())
        if diff > tolerance:
            off.append((i, diff))
    if off:
        shown = ", ".join(f"{i} ({d:.0f} grey levels)" for i, d in off[:5])
        raise EvaluationError(
            f"{gt.path}: its frames are not the reconstruction's input ({rec.info['sequence']}): "
            f"{len(off)} of {len(picked)} compared frames differ, e.g. frames {shown}; "
            "pass the ground truth of the sequence that was reconstructed"
        )


def check_depth_values(gt: GroundTruth) -> None:
    """Raise EvaluationError naming the frames whose ground-truth depth holds NaN, infinite or negative
    values (0 is the convention for "no measurement"), with how many pixels."""
    bad = []
    for i in range(len(gt.sequence)):
        d = gt.sequence.depth(i)
        count = int((~np.isfinite(d)).sum() + (d < 0).sum())
        if count:
            bad.append((i, count))
    if bad:
        shown = ", ".join(f"{i} ({c} pixels)" for i, c in bad[:5])
        raise EvaluationError(
            f"{gt.path}: ground-truth depth holds NaN, infinite or negative values in {len(bad)} frame(s): "
            f"{shown}{' ...' if len(bad) > 5 else ''}; write 0 for pixels without a measurement"
        )


def sfm_points(gt: GroundTruth) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    obs = gt.sinus.observations()  # pixels of the full (uncut) sinus frames = the reconstruction's frames
    n = len(gt.sequence)
    out = {}
    for i in range(n):
        sel = obs.frame == i
        if sel.any():
            out[i] = (obs.xy[sel], obs.z[sel])
    return out


def source_frames(rec: Reconstruction, gt: GroundTruth) -> tuple[Sequence, str]:
    """The reconstruction's input frames (for re-running inference and COLMAP), with its K."""
    n = rec.info["num_frames"]
    src = Path(rec.info["sequence"])
    where = str(src)
    try:
        seq = read_sequence(src)
        if len(seq) < n or seq.size != gt.sequence.size:
            raise SequenceError(f"{src}: no longer holds the reconstruction's {n} frames")
        seq = seq.subset(range(n))
    except SequenceError as e:
        logger.warning("%s; using the ground truth's frames instead", e)
        seq, where = gt.sequence, str(gt.path)
    return replace(seq, K=np.asarray(rec.info["K_full"], float)), where
