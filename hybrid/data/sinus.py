"""Reader for the sinus SfM sequence folder of Liu et al. (EndoscopyDepthEstimation-Pytorch training data).

Layout (``data/sinus-liu-seg13/README.md``)::

    00004584.jpg ...            undistorted frames named by frame id (8 digits)
    camera_intrinsics_per_view  fx fy cx cy in pixels per view (this sequence: one number a line), or f cx cy
                                per view (other sequences of the source; one line of 3, or 3 lines of 1)
    motion.yaml                 ROS-style poses, one per frame in visible_view_indexes order: position = camera
                                centre, quaternion (x, y, z, w) = R_world_from_camera (camera-to-world)
    structure.ply               ASCII PLY, sparse SfM points in world coordinates
    view_indexes_per_point      for each point, "-1" then the ids of the frames that see it
    visible_view_indexes        frame ids in order (selected_indexes is the same list)
    undistorted_mask.bmp        field of view

World units are arbitrary SfM units, not millimetres (``Sequence.units == "sfm"``).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geometry.camera import quaternion_to_matrix
from hybrid.data.files import IMAGE_SUFFIXES, checked_mask, common_image_size
from hybrid.data.sequence import Sequence
from hybrid.errors import SequenceError

__all__ = ["SinusReconstruction", "SparseObservations", "is_sinus_folder", "read_sinus"]

_INTRINSICS = "camera_intrinsics_per_view"
_MOTION = "motion.yaml"


@dataclass(frozen=True, eq=False)
class SparseObservations:
    """SfM points seen in frames: observation m is point ``point[m]`` in frame ``frame[m]``.

    ``xy`` ``M,2`` are its pixel coordinates under the sequence's K and ``z`` ``M`` its depth in the camera.
    """

    frame: np.ndarray
    point: np.ndarray
    xy: np.ndarray
    z: np.ndarray


@dataclass(frozen=True, eq=False)
class SinusReconstruction:
    """A sinus sequence with its SfM points.

    Attributes:
        sequence: frames, K, world_from_camera (SfM units) and mask.
        points_world: ``P,3`` float64 sparse points in world coordinates.
        visibility: per point, int64 positions (0-based, into ``sequence``) of the frames that see it.
        frame_ids: ``N`` the dataset's frame ids (file names) of the sequence's frames.
    """

    sequence: Sequence
    points_world: np.ndarray
    visibility: list[np.ndarray]
    frame_ids: np.ndarray

    def observations(self, sequence: Sequence | None = None) -> SparseObservations:
        """Project every (point, seeing frame) pair with ``sequence``'s K and poses (default: ``self.sequence``).

        Pass a resized or cropped version of the sequence to get pixels in its frames.
        """
        seq = self.sequence if sequence is None else sequence
        if len(seq) != len(self.sequence):
            raise SequenceError(
                f"{seq.source}: observations need all {len(self.sequence)} frames, got {len(seq)}"
            )
        K = seq.require_K()
        frame = np.concatenate([v for v in self.visibility]).astype(np.int64)
        point = np.repeat(np.arange(len(self.visibility)), [len(v) for v in self.visibility])
        T = seq.world_from_camera[frame]
        # camera point = R^T (X - c) for camera-to-world (R, c)
        cam = np.einsum("mji,mj->mi", T[:, :3, :3], self.points_world[point] - T[:, :3, 3])
        z = cam[:, 2]
        uvw = cam @ K.T
        xy = uvw[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None]
        return SparseObservations(frame=frame, point=point, xy=xy, z=z)


def is_sinus_folder(path: str | os.PathLike) -> bool:
    """True for a folder holding ``camera_intrinsics_per_view`` and ``motion.yaml``."""
    path = Path(path)
    return (path / _INTRINSICS).is_file() and (path / _MOTION).is_file()


def read_sinus(path: str | os.PathLike) -> SinusReconstruction:
    """Read a sinus SfM folder; raises ``SequenceError`` naming the file for anything malformed."""
    root = Path(path)
    if not root.is_dir():
        raise SequenceError(f"{root}: no such folder")
    for name in (_INTRINSICS, _MOTION, "structure.ply", "view_indexes_per_point"):
        if not (root / name).is_file():
            raise SequenceError(f"{root / name}: missing (needed for a sinus SfM folder)")

    frame_ids = _read_frame_ids(root)
    images_by_id = {}
    for p in root.iterdir():
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and p.stem.isdigit():
            images_by_id[int(p.stem)] = p
    missing = [i for i in frame_ids if i not in images_by_id]
    if missing:
        raise SequenceError(
            f"{root}: no image file for frame ids {missing[:5]}{' ...' if len(missing) > 5 else ''}"
        )
    images = [images_by_id[i] for i in frame_ids]

    size = common_image_size(images)
    K = _read_intrinsics_per_view(root / _INTRINSICS, size)
    T = _read_motion_yaml(root / _MOTION)
    if len(T) != len(frame_ids):
        raise SequenceError(f"{root / _MOTION}: {len(T)} poses for {len(frame_ids)} frames")
    points = _read_ascii_ply_vertices(root / "structure.ply")
    visibility = _read_view_indexes_per_point(root / "view_indexes_per_point", frame_ids, len(points))

    mask = None
    for name in ("undistorted_mask.bmp", "undistorted_mask.png", "undistorted_mask.jpg"):
        if (root / name).is_file():
            mask = checked_mask(root / name, size)
            break
    seq = Sequence(
        images=images,
        K=K,
        world_from_camera=T,
        mask=mask,
        name=root.name,
        source=root,
        units="sfm",
        notes=("world units are arbitrary SfM units, not mm: compare depth after per-frame median scaling",),
    )
    if mask is None:
        seq = seq.with_mask_from_frames(root / "undistorted_mask.png")
    return SinusReconstruction(sequence=seq, points_world=points, visibility=visibility, frame_ids=frame_ids)


def _read_ints(path: Path) -> list[int]:
    try:
        return [int(v) for v in path.read_text().split()]
    except ValueError as e:
        raise SequenceError(f"{path}: expected one integer a line ({e})") from None


def _read_frame_ids(root: Path) -> np.ndarray:
    for name in ("visible_view_indexes", "selected_indexes"):
        if (root / name).is_file():
            ids = _read_ints(root / name)
            if not ids:
                raise SequenceError(f"{root / name}: no frame ids")
            return np.array(ids, dtype=np.int64)
    ids = sorted(
        int(p.stem) for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.isdigit()
    )
    if not ids:
        raise SequenceError(f"{root}: no frames named by frame id (e.g. 00004584.jpg)")
    return np.array(ids, dtype=np.int64)


def _read_intrinsics_per_view(path: Path, size_hw: tuple[int, int]) -> np.ndarray:
    """The one K of the views, from either layout of Liu et al.'s file.

    ``fx fy cx cy`` per view (this sequence: four numbers, one a line) or ``f cx cy`` per view (other sequences
    of the source: a line of three, or three lines of one). With one number a line the group size is what
    makes every view's group equal and puts the principal point inside the ``size_hw`` image; a file that
    fits neither, or both, is refused.
    """
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
        values = [float(v) for row in rows for v in row]
    except ValueError as e:
        raise SequenceError(f"{path}: expected numbers (fx fy cx cy, or f cx cy, per view) ({e})") from None
    widths = {len(row) for row in rows}
    if not values:
        raise SequenceError(f"{path}: empty; expected fx fy cx cy (or f cx cy) per view")
    if widths == {1}:
        group_sizes = [g for g in (4, 3) if len(values) % g == 0]
    elif widths in ({3}, {4}):
        group_sizes = list(widths)
    else:
        group_sizes = []
    H, W = size_hw
    readings: list[tuple[int, np.ndarray]] = []
    why: list[str] = []
    for g in group_sizes:
        groups = np.array(values).reshape(-1, g)
        name = "fx fy cx cy" if g == 4 else "f cx cy"
        if not np.allclose(groups, groups[0], rtol=0, atol=1e-9):
            why.append(f"as {name}: the {len(groups)} views differ (one K per sequence is supported)")
            continue
        fx, fy, cx, cy = groups[0] if g == 4 else (groups[0][0], *groups[0])
        if not (fx > 0 and fy > 0 and 0 < cx < W and 0 < cy < H):
            why.append(
                f"as {name}: f {fx:g}, {fy:g} or principal point ({cx:g}, {cy:g}) impossible for {W}x{H}"
            )
            continue
        readings.append((g, np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])))
    if len(readings) == 1:
        return readings[0][1]
    if len(readings) > 1:
        raise SequenceError(f"{path}: ambiguous: {len(values)} numbers read as fx fy cx cy and as f cx cy")
    got = f"{len(values)} numbers in lines of {sorted(widths)}"
    detail = "; ".join(why) if why else "the count fits neither groups of 4 nor of 3"
    raise SequenceError(f"{path}: fits neither layout (fx fy cx cy, or f cx cy, per view): {got}: {detail}")


_POSE_RE = re.compile(r"^\s*poses\[(\d+)\]:\s*$")
_SECTION_RE = re.compile(r"^\s*(position|orientation):\s*$")
_VALUE_RE = re.compile(r"^\s*([xyzw]):\s*(\S+)\s*$")


def _read_motion_yaml(path: Path) -> np.ndarray:
    """ROS ``poses[]`` YAML -> world_from_camera ``N,4,4`` (position = camera centre, quaternion x,y,z,w)."""
    poses: list[dict[str, dict[str, float]]] = []
    section = None
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if m := _POSE_RE.match(line):
            if int(m.group(1)) != len(poses):
                raise SequenceError(f"{path}:{lineno}: expected poses[{len(poses)}], got poses[{m.group(1)}]")
            poses.append({"position": {}, "orientation": {}})
            section = None
        elif m := _SECTION_RE.match(line):
            section = m.group(1)
        elif (m := _VALUE_RE.match(line)) and poses and section:
            try:
                poses[-1][section][m.group(1)] = float(m.group(2))
            except ValueError:
                raise SequenceError(f"{path}:{lineno}: not a number: {line.strip()!r}") from None
    if not poses:
        raise SequenceError(f"{path}: no poses[i] entries")
    rows = []
    for i, p in enumerate(poses):
        pos, ori = p["position"], p["orientation"]
        if set(pos) != set("xyz") or set(ori) != set("xyzw"):
            raise SequenceError(f"{path}: poses[{i}] needs position x,y,z and orientation x,y,z,w")
        rows.append([pos["x"], pos["y"], pos["z"], ori["x"], ori["y"], ori["z"], ori["w"]])
    arr = np.array(rows)
    if not np.isfinite(arr).all() or (np.linalg.norm(arr[:, 3:], axis=1) < 1e-6).any():
        raise SequenceError(f"{path}: non-finite position or zero quaternion")
    T = np.tile(np.eye(4), (len(arr), 1, 1))
    T[:, :3, :3] = quaternion_to_matrix(arr[:, 3:])
    T[:, :3, 3] = arr[:, :3]
    return T


def _read_ascii_ply_vertices(path: Path) -> np.ndarray:
    """x, y, z of the ``vertex`` element of an ASCII PLY -> ``N,3`` float64 (other elements are skipped)."""
    lines = path.read_text(errors="replace").splitlines()
    if not lines or lines[0].strip() != "ply":
        raise SequenceError(f"{path}: not a PLY file")
    elements: list[tuple[str, int, list[str]]] = []
    end = None
    for i, line in enumerate(lines[1:], 1):
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            if parts[1:2] != ["ascii"]:
                raise SequenceError(f"{path}: only ASCII PLY is supported, got format {' '.join(parts[1:])}")
        elif parts[0] == "element":
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property":
            if not elements:
                raise SequenceError(f"{path}:{i + 1}: property before any element")
            elements[-1][2].append(parts[-1])
        elif parts[0] == "end_header":
            end = i
            break
    if end is None:
        raise SequenceError(f"{path}: no end_header")
    row = end + 1
    for name, count, props in elements:
        if name != "vertex":
            row += count  # one line per item in ASCII PLY, whatever its properties
            continue
        if not {"x", "y", "z"} <= set(props):
            raise SequenceError(f"{path}: vertex element lacks x, y, z properties")
        body = lines[row : row + count]
        if len(body) != count:
            raise SequenceError(f"{path}: header says {count} vertices, file has {len(body)}")
        cols = [props.index(c) for c in "xyz"]
        try:
            table = np.array([[float(v) for v in ln.split()[: len(props)]] for ln in body], dtype=np.float64)
        except ValueError as e:
            raise SequenceError(f"{path}: bad vertex line ({e})") from None
        if table.shape != (count, len(props)):
            raise SequenceError(f"{path}: vertex lines must have {len(props)} values")
        return table[:, cols]
    raise SequenceError(f"{path}: no vertex element")


def _read_view_indexes_per_point(path: Path, frame_ids: np.ndarray, n_points: int) -> list[np.ndarray]:
    """Blocks "-1, id, id, ..." -> per point, positions of its frames in ``frame_ids``.

    Each -1 opens the next point's block (the file starts with -1; 570 markers for 570 points), as in Liu et
    al.'s ``read_view_indexes_per_point``. Read as terminators instead, the ids shift by one point and about 3%
    of the observations land outside the field of view, against none this way.
    """
    values = _read_ints(path)
    if not values or values[0] != -1:
        raise SequenceError(f"{path}: expected the first line to be -1 (each point's block starts with -1)")
    position = {int(f): i for i, f in enumerate(frame_ids)}
    blocks: list[list[int]] = []
    for v in values:
        if v < 0:
            blocks.append([])
        elif v in position:
            blocks[-1].append(position[v])
        else:
            raise SequenceError(
                f"{path}: frame id {v} (point {len(blocks) - 1}) is not one of the sequence's frames"
            )
    if len(blocks) != n_points:
        raise SequenceError(f"{path}: {len(blocks)} point blocks but structure.ply has {n_points} points")
    return [np.array(b, dtype=np.int64) for b in blocks]
