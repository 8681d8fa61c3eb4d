"""Reading sequences from disk: the plain sequence folder, video files, and sinus SfM folders (detected).

The plain sequence folder is the project's own format (the synthetic generator writes it)::

    images/000000.png ...  RGB frames, PNG or JPEG, in natural name order (frame2 before frame10);
                           frames directly in the folder are accepted too
    intrinsics.txt         3x3 K in pixels of the images, pixel centres at integer coordinates (optional)
    depth/000000.npy ...   float32 H,W depth in mm, or 16-bit PNG in mm; 0 means no measurement (optional)
    poses.txt              TUM "t tx ty tz qx qy qz qw", world_from_camera, one line per image (optional)
    mask.png               field of view, nonzero = valid (optional)

Without ``mask.png`` a video or folder gets its field of view from the frames themselves
(``Sequence.with_mask_from_frames``: the pixels dark in every sampled frame that reach the frame's
edge), and ``notes`` says so; a frame filled to its corners gets no mask.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from geometry.camera import read_tum
from hybrid.data.files import (
    IMAGE_SUFFIXES,
    MASK_NAME,
    VIDEO_SUFFIXES,
    VideoFrames,
    checked_mask,
    common_image_size,
    depth_file_size,
    read_text_file,
    sorted_files,
)
from hybrid.data.sequence import Sequence
from hybrid.data.sinus import is_sinus_folder, read_sinus
from hybrid.errors import SequenceError

__all__ = ["read_sequence", "read_intrinsics"]

logger = logging.getLogger(__name__)


def read_intrinsics(path: str | os.PathLike) -> np.ndarray:
    """Read a 3x3 K (pixels) from a text file: three rows of three numbers; '#' starts a comment."""
    path = Path(path)
    text = read_text_file(path, "intrinsics file")
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        try:
            rows.append([float(v) for v in line.split()])
        except ValueError:
            raise SequenceError(f"{path}:{lineno}: intrinsics must be numbers, got {line!r}") from None
    if len(rows) != 3 or any(len(r) != 3 for r in rows):
        got = f"{len(rows)} rows of {', '.join(str(len(r)) for r in rows)} numbers" if rows else "nothing"
        raise SequenceError(f"{path}: intrinsics must be 3 rows of 3 numbers (3x3 K in pixels), got {got}")
    K = np.array(rows, dtype=np.float64)
    if not np.isfinite(K).all():
        raise SequenceError(f"{path}: intrinsics contain non-finite values")
    if not np.allclose(K[2], [0, 0, 1]) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0:
        raise SequenceError(
            f"{path}: not a pinhole K (need fx, fy > 0, K[1,0] = 0, last row 0 0 1): {K.tolist()}"
        )
    return K


def check_intrinsics_fit(K: np.ndarray, size_hw: tuple[int, int], path: Path) -> None:
    """SequenceError unless the principal point of ``K`` lies inside frames of ``size_hw`` (H, W): a K of
    another resolution, or a transposed one, would otherwise run and give wrong geometry."""
    H, W = size_hw
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (0 <= cx <= W and 0 <= cy <= H):
        raise SequenceError(
            f"{path}: the principal point ({cx:g}, {cy:g}) lies outside the {W}x{H} frames; K must be in "
            "pixels of these frames (scaled with them if they were resized)"
        )


def read_sequence(path: str | os.PathLike) -> Sequence:
    """Read a plain sequence folder, a video file (mp4/avi/...), or a sinus SfM folder (detected).

    A video takes ``intrinsics.txt`` and ``mask.png`` from beside it when present; without intrinsics (video or
    folder) K is None and ``notes`` says so, so the caller decides whether to estimate K or stop.
    """
    path = Path(path)
    if not path.exists():
        raise SequenceError(f"{path}: no such file or folder")
    if path.is_file():
        if path.suffix.lower() in VIDEO_SUFFIXES:
            return _read_video(path)
        raise SequenceError(
            f"{path}: not a sequence: expected a folder or a video ({', '.join(VIDEO_SUFFIXES)})"
        )
    if is_sinus_folder(path):
        return read_sinus(path).sequence
    return _read_folder(path)


def _missing_k_note(where: Path) -> str:
    return (
        f"no {where.name} found ({where}): K is unknown; estimate it (e.g. with COLMAP) or provide that file"
    )


def _read_video(path: Path) -> Sequence:
    frames = VideoFrames(path)
    k_path = path.with_name("intrinsics.txt")
    notes: list[str] = []
    K = read_intrinsics(k_path) if k_path.is_file() else None
    if K is None:
        notes.append(_missing_k_note(k_path))
        logger.info("%s: %s", path, notes[-1])
    else:
        check_intrinsics_fit(K, frames.size, k_path)
    mask_path = path.with_name(MASK_NAME)
    mask = checked_mask(mask_path, frames.size) if mask_path.is_file() else None
    seq = Sequence(images=frames, K=K, mask=mask, name=path.stem, source=path, notes=tuple(notes))
    return seq if mask is not None else seq.with_mask_from_frames(mask_path)


def _read_folder(root: Path) -> Sequence:
    image_dir = root / "images" if (root / "images").is_dir() else root
    files = sorted_files(image_dir, IMAGE_SUFFIXES, exclude=(MASK_NAME,) if image_dir == root else ())
    if not files:
        raise SequenceError(f"{image_dir}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    size = common_image_size(files)
    n = len(files)

    notes: list[str] = []
    k_path = root / "intrinsics.txt"
    K = read_intrinsics(k_path) if k_path.is_file() else None
    if K is None:
        notes.append(_missing_k_note(k_path))
        logger.info("%s: %s", root, notes[-1])
    else:
        check_intrinsics_fit(K, size, k_path)

    depths = None
    depth_dir = root / "depth"
    if depth_dir.is_dir():
        depths = sorted_files(depth_dir, (".npy", ".png"))
        kinds = {p.suffix.lower() for p in depths}
        if len(kinds) > 1:
            raise SequenceError(f"{depth_dir}: mixes .npy and .png depth maps; use one kind")
        if len(depths) != n:
            raise SequenceError(f"{depth_dir}: {len(depths)} depth maps for {n} images in {image_dir}")
        for p in depths:
            s = depth_file_size(p)
            if s != size:
                raise SequenceError(f"{p}: depth is {s[1]}x{s[0]} but the images are {size[1]}x{size[0]}")

    T = None
    pose_path = root / "poses.txt"
    if pose_path.is_file():
        try:
            _, T = read_tum(pose_path)
        except ValueError as e:
            raise SequenceError(str(e)) from None
        except OSError as e:
            raise SequenceError(f"{pose_path}: cannot read ({e})") from None
        if len(T) != n:
            raise SequenceError(
                f"{pose_path}: {len(T)} poses for {n} images in {image_dir} (need one per image)"
            )

    mask_path = root / MASK_NAME
    mask = checked_mask(mask_path, size) if mask_path.is_file() else None
    seq = Sequence(
        images=files,
        K=K,
        depths=depths,
        world_from_camera=T,
        mask=mask,
        name=root.name,
        source=root,
        notes=notes,
    )
    if mask is None:
        seq = seq.with_mask_from_frames(mask_path)
    logger.debug("read %r from %s", seq, root)
    return seq
