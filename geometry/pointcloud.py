"""Point clouds from depth maps, voxel downsampling, PLY files, and cloud-to-cloud errors (numpy).

Pixel centres sit at integer coordinates (DESIGN.md): pixel (u, v) with depth z back-projects to
``z * ((u - cx) / fx, (v - cy) / fy, 1)`` in the camera (with zero skew).

``write_ply`` writes binary little-endian PLY with float32 x, y, z and uchar red, green, blue, which MeshLab,
CloudCompare and Open3D open. ``read_ply`` reads binary (either byte order) and ASCII PLY and returns the
vertex element; other elements (faces, the sinus sequence's "camera") are parsed past and ignored.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from geometry.files import write_bytes_atomic

__all__ = [
    "backproject_depth",
    "fuse_depth_maps",
    "cloud_settings",
    "voxel_downsample",
    "write_ply",
    "read_ply",
    "cloud_distance",
]

logger = logging.getLogger(__name__)


def _check_k(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    return K


def backproject_depth(
    depth: np.ndarray,
    K: np.ndarray,
    world_from_camera: np.ndarray | None = None,
    image: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    stride: int = 1,
    min_depth: float = 0.0,
    max_depth: float = np.inf,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Back-project one depth map ``H,W`` to points ``M,3`` (world if a pose is given, else camera).

    image: optional RGB ``H,W,3`` (uint8, or float in [0, 1]) giving uint8 colours ``M,3``; mask: optional
    ``H,W`` (nonzero = use); stride: keep every stride-th pixel in x and y. Pixels with non-finite depth or
    depth outside ``(min_depth, max_depth)`` are dropped. Returns ``(points float64, colours or None)``.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be H,W, got {depth.shape}")
    K = _check_k(K)
    h, w = depth.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = depth[v, u]
    keep = np.isfinite(z) & (z > min_depth) & (z < max_depth)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape[:2] != (h, w):
            raise ValueError(f"mask must be {(h, w)}, got {mask.shape}")
        keep &= mask[v, u].astype(bool)
    u, v, z = u[keep].astype(np.float64), v[keep].astype(np.float64), z[keep]
    # Inverse of K applied to (u, v, 1): handles a skew term too.
    rays = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]))
    points = (rays * z).T
    if world_from_camera is not None:
        T = np.asarray(world_from_camera, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"world_from_camera must be 4x4, got {T.shape}")
        points = points @ T[:3, :3].T + T[:3, 3]
    colours = None
    if image is not None:
        image = np.asarray(image)
        if image.shape[:2] != (h, w) or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image must be {(h, w, 3)}, got {image.shape}")
        c = image[v.astype(int), u.astype(int)]
        colours = c if c.dtype == np.uint8 else np.clip(np.rint(c * 255.0), 0, 255).astype(np.uint8)
    return points, colours


def _frame_reader(frames, n: int, name: str):
    """``frames`` (an ``N,...`` array, or a callable ``i -> frame``) as a callable, or None."""
    if frames is None or callable(frames):
        return frames
    arr = np.asarray(frames)
    if len(arr) != n:
        raise ValueError(f"{name} must hold {n} frames, got {len(arr)}")
    return arr.__getitem__


def fuse_depth_maps(
    depths,
    K: np.ndarray,
    world_from_camera: np.ndarray,
    images=None,
    masks: np.ndarray | None = None,
    stride: int = 1,
    voxel_size: float | None = None,
    min_depth: float = 0.0,
    max_depth: float = np.inf,
    depth_scale: float = 1.0,
    max_points: int = 2_000_000,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Fuse per-frame depth maps into one world-frame cloud (concatenation, then optional voxel averaging),
    one frame in memory at a time.

    depths / images: ``N,H,W`` / ``N,H,W,3`` arrays, or callables ``i -> H,W`` / ``i -> H,W,3`` (frames are
    read once each, so a long sequence need not fit in memory); depths are multiplied by ``depth_scale``.
    K: ``3,3`` or ``N,3,3``; world_from_camera ``N,4,4`` (frames whose pose holds a NaN are skipped); masks:
    ``H,W`` for every frame, ``N,H,W``, or None. With ``voxel_size``, points are merged into voxels whenever
    more than ``max_points`` have gathered, which bounds the memory on long sequences.
    Returns ``(points M,3, colours M,3 uint8 or None)``.
    """
    poses = np.asarray(world_from_camera, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"world_from_camera must be N,4,4, got {poses.shape}")
    n = len(poses)
    depth_of = _frame_reader(depths, n, "depths")
    image_of = _frame_reader(images, n, "images")
    Ks = np.asarray(K, dtype=np.float64)
    Ks = np.broadcast_to(Ks, (n, 3, 3)) if Ks.shape == (3, 3) else Ks
    if Ks.shape != (n, 3, 3):
        raise ValueError(f"K must be 3,3 or {(n, 3, 3)}, got {np.shape(K)}")
    mask_of = None
    if masks is not None:
        masks = np.asarray(masks)
        mask_of = (lambda i: masks) if masks.ndim == 2 else _frame_reader(masks, n, "masks")
    points: list[np.ndarray] = []
    colours: list[np.ndarray] = []
    count = 0
    for i in range(n):
        if not np.isfinite(poses[i]).all():
            continue
        depth = depth_of(i)
        p, c = backproject_depth(
            depth * depth_scale if depth_scale != 1.0 else depth,
            Ks[i],
            poses[i],
            None if image_of is None else image_of(i),
            None if mask_of is None else mask_of(i),
            stride,
            min_depth,
            max_depth,
        )
        points.append(p)
        if c is not None:
            colours.append(c)
        count += len(p)
        if voxel_size is not None and count > max_points:
            merged = voxel_downsample(
                np.concatenate(points), np.concatenate(colours) if colours else None, voxel_size
            )
            points, colours = [merged[0]], [merged[1]] if merged[1] is not None else []
            count = len(merged[0])
    if not points:
        raise ValueError("no frame has a finite pose: cannot fuse a point cloud")
    all_points = np.concatenate(points)
    all_colours = np.concatenate(colours) if colours else None
    if voxel_size is not None:
        return voxel_downsample(all_points, all_colours, voxel_size)
    return all_points, all_colours


def cloud_settings(full_hw: tuple[int, int], median_depth: float, points_per_frame: int = 20000) -> dict:
    """Pixel stride (about ``points_per_frame`` points a frame) and voxel size (0.5% of the median depth)."""
    stride = max(1, math.ceil(math.sqrt(full_hw[0] * full_hw[1] / points_per_frame)))
    voxel = max(0.005 * float(median_depth), 1e-9)
    return {"stride": int(stride), "voxel_size": voxel}


def voxel_downsample(
    points: np.ndarray, colours: np.ndarray | None, voxel_size: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """Average the points (and colours) falling in each cube of side ``voxel_size`` (grid at the origin).

    Returns one point per occupied voxel, in the order of the voxels' integer coordinates
    (lexicographic x, y, z); colours are rounded means, uint8.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be M,3, got {points.shape}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    if len(points) == 0:
        return points.copy(), None if colours is None else np.zeros((0, 3), np.uint8)
    cells = np.floor(points / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    n = len(counts)

    def mean(values: np.ndarray) -> np.ndarray:
        return (
            np.stack([np.bincount(inverse, values[:, k], minlength=n) for k in range(3)], 1) / counts[:, None]
        )

    out_points = mean(points)
    out_colours = None
    if colours is not None:
        colours = np.asarray(colours)
        if colours.shape != points.shape:
            raise ValueError(f"colours must be {points.shape}, got {colours.shape}")
        out_colours = np.clip(np.rint(mean(colours.astype(np.float64))), 0, 255).astype(np.uint8)
    return out_points, out_colours


def write_ply(path: str | os.PathLike, points: np.ndarray, colours: np.ndarray | None = None) -> Path:
    """Write a binary little-endian PLY (float32 x, y, z; uchar red, green, blue when colours are given).

    Atomic: written to a temporary file beside the target and renamed. Returns the path.
    """
    path = Path(path)
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be M,3, got {points.shape}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colours is not None:
        colours = np.asarray(colours)
        if colours.shape != points.shape:
            raise ValueError(f"colours must be {points.shape}, got {colours.shape}")
        if colours.dtype != np.uint8:
            raise ValueError(f"colours must be uint8, got {colours.dtype}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(points), dtype=np.dtype(fields))
    data["x"], data["y"], data["z"] = points[:, 0], points[:, 1], points[:, 2]
    if colours is not None:
        data["red"], data["green"], data["blue"] = colours[:, 0], colours[:, 1], colours[:, 2]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property float {n}" for n in "xyz"]
    if colours is not None:
        header += [f"property uchar {n}" for n in ("red", "green", "blue")]
    header.append("end_header")
    write_bytes_atomic(path, ("\n".join(header) + "\n").encode("ascii") + data.tobytes())
    return path


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


class _PlyElement:
    def __init__(self, name: str, count: int):
        self.name, self.count = name, count
        self.props: list[tuple[str, str, str | None]] = []  # (name, value type, list count type or None)


def _parse_header(f, path: Path) -> tuple[str, list[_PlyElement]]:
    if f.readline().strip() != b"ply":
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic line)")
    fmt, elements = None, []
    while True:
        line = f.readline()
        if not line:
            raise ValueError(f"{path}: PLY header has no end_header")
        words = line.decode("ascii", "replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append(_PlyElement(words[1], int(words[2])))
        elif words[0] == "property":
            if not elements:
                raise ValueError(f"{path}: PLY property before any element")
            if words[1] == "list":
                elements[-1].props.append((words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]]))
            else:
                elements[-1].props.append((words[2], _PLY_TYPES[words[1]], None))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
    return fmt, elements


def _read_binary_element(f, el: _PlyElement, endian: str) -> dict[str, np.ndarray] | None:
    if all(p[2] is None for p in el.props):
        dtype = np.dtype([(name, endian + t) for name, t, _ in el.props])
        data = np.frombuffer(f.read(dtype.itemsize * el.count), dtype=dtype, count=el.count)
        return {name: data[name] for name, _, _ in el.props}
    # Elements with list properties (faces): walk them to reach what follows; their content is not needed.
    for _ in range(el.count):
        for _, t, count_t in el.props:
            size = np.dtype(t).itemsize
            if count_t is None:
                f.read(size)
            else:
                cdt = np.dtype(endian + count_t)
                n = int(np.frombuffer(f.read(cdt.itemsize), dtype=cdt)[0])
                f.read(n * size)
    return None


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read the vertex element of a PLY file: points ``M,3`` float64 and colours ``M,3`` uint8 (or None).

    Colours are read from red/green/blue (or r/g/b, or diffuse_*) properties; non-uint8 colour values in
    [0, 1] are scaled to 0-255.
    """
    path = Path(path)
    with open(path, "rb") as f:
        fmt, elements = _parse_header(f, path)
        vertex: dict[str, np.ndarray] | None = None
        if fmt == "ascii":
            lines = iter(f.read().decode("ascii", "replace").splitlines())
            for el in elements:
                if el.name == "vertex":
                    if any(p[2] is not None for p in el.props):
                        raise ValueError(f"{path}: list properties on vertices are not supported")
                    rows = [next(lines).split() for _ in range(el.count)]
                    table = np.asarray(rows, dtype=np.float64).reshape(el.count, len(el.props))
                    vertex = {name: table[:, k] for k, (name, _, _) in enumerate(el.props)}
                    break
                for _ in range(el.count):
                    next(lines)
        else:
            endian = "<" if fmt == "binary_little_endian" else ">"
            for el in elements:
                data = _read_binary_element(f, el, endian)
                if el.name == "vertex":
                    vertex = data
                    break
    if vertex is None:
        raise ValueError(f"{path}: no vertex element")
    if not all(k in vertex for k in "xyz"):
        raise ValueError(f"{path}: vertex element has no x, y, z properties")
    points = np.stack([vertex[k].astype(np.float64) for k in "xyz"], 1)
    colours = None
    for names in (
        ("red", "green", "blue"),
        ("r", "g", "b"),
        ("diffuse_red", "diffuse_green", "diffuse_blue"),
    ):
        if all(n in vertex for n in names):
            c = np.stack([vertex[n] for n in names], 1)
            if c.dtype != np.uint8:
                c = c.astype(np.float64)
                c = c * 255.0 if c.size and c.max() <= 1.0 else c
                c = np.clip(np.rint(c), 0, 255)
            colours = c.astype(np.uint8)
            break
    return points, colours


def cloud_distance(
    pred: np.ndarray,
    ref: np.ndarray,
    transform: np.ndarray | None = None,
    threshold: float | None = None,
) -> dict:
    """Nearest-neighbour distances between a predicted cloud ``M,3`` and a reference cloud ``K,3``.

    transform: optional 4x4 (a similarity, e.g. ``Sim3.matrix()`` from aligning the trajectories) applied to
    ``pred`` first. Returns accuracy (pred -> ref: "acc_mean", "acc_median", "acc_rmse"), completeness
    (ref -> pred: "comp_mean", "comp_median"), "chamfer" (mean of the two means) and, with ``threshold``,
    "precision", "recall" and "fscore" at that distance (Tanks and Temples style). In the reference's unit.
    """
    pred = np.asarray(pred, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    for name, c in (("pred", pred), ("ref", ref)):
        if c.ndim != 2 or c.shape[1] != 3 or len(c) == 0:
            raise ValueError(f"{name} must be a non-empty M,3 cloud, got {c.shape}")
    if transform is not None:
        M = np.asarray(transform, dtype=np.float64)
        if M.shape != (4, 4):
            raise ValueError(f"transform must be 4x4, got {M.shape}")
        pred = pred @ M[:3, :3].T + M[:3, 3]
    d_acc = cKDTree(ref).query(pred, workers=1)[0]
    d_comp = cKDTree(pred).query(ref, workers=1)[0]
    out = {
        "acc_mean": float(d_acc.mean()),
        "acc_median": float(np.median(d_acc)),
        "acc_rmse": float(np.sqrt(np.mean(d_acc**2))),
        "comp_mean": float(d_comp.mean()),
        "comp_median": float(np.median(d_comp)),
        "chamfer": float(0.5 * (d_acc.mean() + d_comp.mean())),
        "n_pred": len(pred),
        "n_ref": len(ref),
    }
    if threshold is not None:
        precision = float(np.mean(d_acc < threshold))
        recall = float(np.mean(d_comp < threshold))
        out["precision"], out["recall"] = precision, recall
        out["fscore"] = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return out
