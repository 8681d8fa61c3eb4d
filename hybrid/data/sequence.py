"""Image sequences: the plain sequence folder, video files, and (through ``hybrid.data.sinus``) SfM folders.

The plain sequence folder is the project's own format (the synthetic generator writes it)::

    images/000000.png ...  RGB frames, PNG or JPEG, in natural name order (frame2 before frame10);
                           frames directly in the folder are accepted too
    intrinsics.txt         3x3 K in pixels of the images, pixel centres at integer coordinates (optional)
    depth/000000.npy ...   float32 H,W depth in mm, or 16-bit PNG in mm; 0 means no measurement (optional)
    poses.txt              TUM "t tx ty tz qx qy qz qw", world_from_camera, one line per image (optional)
    mask.png               field of view, nonzero = valid (optional)

A ``Sequence`` reads its frames lazily. ``resized`` / ``cropped`` / ``cropped_to_mask`` return new sequences
whose frames, depth, mask and K all describe the same transformed pixels. Every problem with the input raises
``SequenceError`` (a ``ValueError``) whose message names the file and says what is wrong.
"""

from __future__ import annotations

import copy
import logging
import os
import re
import shutil
import sys
import tempfile
import weakref
from collections.abc import Iterable, Iterator
from collections.abc import Sequence as SequenceABC
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from geometry.camera import crop_intrinsics, read_tum, resize_intrinsics, write_tum

__all__ = [
    "SequenceError",
    "Sequence",
    "Crop",
    "Resize",
    "VideoFrames",
    "read_sequence",
    "read_intrinsics",
    "write_sequence",
    "SequenceWriter",
    "exit_on_sequence_error",
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
]

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v")
_MASK_NAME = "mask.png"


class SequenceError(ValueError):
    """Bad or missing sequence input; the message names the file and what is wrong."""


@contextmanager
def exit_on_sequence_error() -> Iterator[None]:
    """For command lines: print a ``SequenceError`` as ``error: ...`` on stderr and exit with status 2.

    Usable as ``with exit_on_sequence_error(): ...`` or as a decorator on ``main``.
    """
    try:
        yield
    except SequenceError as e:
        sys.stderr.write(f"error: {e}\n")
        raise SystemExit(2) from None


def _natural_key(name: str) -> list:
    # re.split with a capture group alternates text, digits, text, ... so ints only meet ints.
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _sorted_files(folder: Path, suffixes: tuple[str, ...], exclude: tuple[str, ...] = ()) -> list[Path]:
    files = [
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes and p.name not in exclude
    ]
    return sorted(files, key=lambda p: _natural_key(p.name))


# ----------------------------------------------------------------------------------------------------------
# Crop and resize, applied on read
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Crop:
    """Keep ``width`` x ``height`` pixels whose top-left pixel is (x0, y0)."""

    x0: int
    y0: int
    width: int
    height: int


@dataclass(frozen=True)
class Resize:
    """Resize to ``width`` x ``height`` (pixel-centre convention, as ``scale_intrinsics`` assumes)."""

    width: int
    height: int


def _apply_ops(array: np.ndarray, ops: tuple[Crop | Resize, ...], nearest: bool) -> np.ndarray:
    """Apply crops and resizes to an image ``H,W[,C]``; ``nearest`` for depth and masks (no value mixing)."""
    for op in ops:
        if isinstance(op, Crop):
            array = array[op.y0 : op.y0 + op.height, op.x0 : op.x0 + op.width]
        else:
            h, w = array.shape[:2]
            if nearest:
                # INTER_NEAREST_EXACT samples at (x + 0.5) / s - 0.5 like the intrinsics; INTER_NEAREST does not.
                interp = cv2.INTER_NEAREST_EXACT
            elif op.width <= w and op.height <= h:
                interp = cv2.INTER_AREA  # box filter: no aliasing when shrinking
            else:
                interp = cv2.INTER_LINEAR
            is_bool = array.dtype.kind == "b"  # cv2.resize has no bool images
            src = array.astype(np.uint8) if is_bool else array
            array = cv2.resize(np.ascontiguousarray(src), (op.width, op.height), interpolation=interp)
            array = array.astype(bool) if is_bool else array
    return np.ascontiguousarray(array)


def _size_after(size_hw: tuple[int, int], ops: tuple[Crop | Resize, ...]) -> tuple[int, int]:
    for op in ops:
        size_hw = (op.height, op.width)
    return size_hw


# ----------------------------------------------------------------------------------------------------------
# Frame sources
# ----------------------------------------------------------------------------------------------------------
class VideoFrames:
    """Frames of a video file, decoded on demand: ``len(v)``, ``v.read(i)`` -> RGB uint8 ``H,W,3``.

    Opening counts the frames by grabbing them all once (container frame counts are estimates for some
    formats). Sequential reads reuse the open decoder; other reads seek. Not thread-safe; pickling drops the
    decoder, so each DataLoader worker opens its own.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise SequenceError(f"{self.path}: OpenCV cannot open this video")
        count, first = 0, None
        try:
            while cap.grab():
                if first is None:
                    ok, first = cap.retrieve()
                    if not ok:
                        first = None
                        break
                count += 1
        finally:
            cap.release()
        if first is None or count == 0:
            raise SequenceError(f"{self.path}: no frame of this video could be decoded")
        self.size: tuple[int, int] = (int(first.shape[0]), int(first.shape[1]))
        self.indices = np.arange(count)
        self._cap: cv2.VideoCapture | None = None
        self._next = -1

    def __len__(self) -> int:
        return len(self.indices)

    def read(self, i: int) -> np.ndarray:
        """RGB uint8 ``H,W,3`` of the i-th frame of this (possibly subset) view of the video."""
        frame = int(self.indices[i])
        if self._cap is None:
            self._cap = cv2.VideoCapture(str(self.path))
            self._next = 0
        if frame != self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, frame)
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            self._next = -1
            raise SequenceError(f"{self.path}: could not decode frame {frame}")
        self._next = frame + 1
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def subset(self, indices: np.ndarray) -> VideoFrames:
        """A view of the frames at ``indices`` (positions in this view)."""
        out = copy.copy(self)
        out.indices = self.indices[np.asarray(indices, dtype=np.int64)]
        out._cap, out._next = None, -1
        return out

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_cap"], state["_next"] = None, -1
        return state

    def __repr__(self) -> str:
        return f"VideoFrames({str(self.path)!r}, frames={len(self)}, size={self.size})"


def _image_file_size(path: Path) -> tuple[int, int]:
    """(H, W) from the file header (no decoding)."""
    try:
        with Image.open(path) as im:
            w, h = im.size
    except FileNotFoundError:
        raise SequenceError(f"{path}: image file does not exist") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise SequenceError(f"{path}: not a readable image ({e})") from None
    return int(h), int(w)


def _common_image_size(files: list[Path]) -> tuple[int, int]:
    """(H, W) shared by all image files (headers only); SequenceError naming the first that differs."""
    size = _image_file_size(files[0])
    for f in files[1:]:
        s = _image_file_size(f)
        if s != size:
            raise SequenceError(
                f"{f}: image is {s[1]}x{s[0]} but {files[0].name} is {size[1]}x{size[0]}; all frames must have one size"
            )
    return size


def _read_image_file(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SequenceError(f"{path}: not a readable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _read_depth_file(path: Path) -> np.ndarray:
    """Depth in mm, float32 ``H,W``, from a .npy (float) or a 16-bit PNG (integer mm)."""
    if path.suffix.lower() == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise SequenceError(f"{path}: not a readable .npy depth map ({e})") from None
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise SequenceError(f"{path}: depth must be a float H,W array, got {depth.dtype} {depth.shape}")
        return depth.astype(np.float32, copy=False)
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise SequenceError(f"{path}: not a readable depth PNG")
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise SequenceError(
            f"{path}: depth PNG must be single-channel 16-bit (mm), got {depth.dtype} {depth.shape}"
        )
    return depth.astype(np.float32)


def _depth_file_size(path: Path) -> tuple[int, int]:
    """(H, W) of a depth file from its header, checking its type (float .npy or 16-bit PNG)."""
    if path.suffix.lower() == ".npy":
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as e:
            raise SequenceError(f"{path}: not a readable .npy depth map ({e})") from None
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.floating):
            raise SequenceError(f"{path}: depth must be a float H,W array, got {arr.dtype} {arr.shape}")
        return int(arr.shape[0]), int(arr.shape[1])
    try:
        with Image.open(path) as im:
            mode, (w, h) = im.mode, im.size
    except (OSError, SyntaxError, ValueError) as e:
        raise SequenceError(f"{path}: not a readable depth PNG ({e})") from None
    if not mode.startswith("I;16"):
        raise SequenceError(f"{path}: depth PNG must be single-channel 16-bit (mm), got PIL mode {mode!r}")
    return int(h), int(w)


def _read_mask_file(path: Path) -> np.ndarray:
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        raise SequenceError(f"{path}: not a readable mask image")
    return gray > 127


# ----------------------------------------------------------------------------------------------------------
# Sequence
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Sequence:
    """An image sequence with optional intrinsics, depth, poses and field-of-view mask.

    ``images`` and ``depths`` are the stored sources (file paths, in-memory arrays, or a ``VideoFrames``);
    ``ops`` are the crops and resizes applied when a frame is read. ``K``, ``mask`` and ``size`` describe
    the frames that ``image(i)`` returns, so they already include ``ops``.

    Attributes:
        images: list of image paths, uint8 array ``N,H,W,3`` (RGB), or ``VideoFrames``.
        K: ``3,3`` float64 intrinsics in pixels of ``image(i)``, or None when unknown.
        depths: list of depth paths or float32 array ``N,H,W`` in ``units``; None without depth.
        world_from_camera: ``N,4,4`` float64 camera-to-world poses, translation in ``units``; or None.
        mask: ``H,W`` bool field of view of ``image(i)`` (True = valid), or None.
        name: short name for messages and outputs.
        source: where the sequence was read from.
        units: length unit of depth and pose translation: "mm", or "sfm" for arbitrary SfM units.
        notes: things a caller should know (e.g. that K is unknown).
        ops: crops and resizes from the sources to ``image(i)``.
    """

    images: list[Path] | np.ndarray | VideoFrames
    K: np.ndarray | None
    depths: list[Path] | np.ndarray | None = None
    world_from_camera: np.ndarray | None = None
    mask: np.ndarray | None = None
    name: str = ""
    source: Path | None = None
    units: str = "mm"
    notes: tuple[str, ...] = ()
    ops: tuple[Crop | Resize, ...] = field(default=())

    def __post_init__(self) -> None:
        label = self.name or str(self.source or "sequence")
        images = self.images
        if isinstance(images, np.ndarray):
            if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
                raise SequenceError(
                    f"{label}: images must be uint8 N,H,W,3, got {images.dtype} {images.shape}"
                )
        elif not isinstance(images, VideoFrames):
            images = [Path(p) for p in images]
            object.__setattr__(self, "images", images)
        n = len(images)
        if n == 0:
            raise SequenceError(f"{label}: no images")
        if self.K is not None:
            K = np.asarray(self.K, dtype=np.float64)
            if K.shape != (3, 3) or not np.isfinite(K).all():
                raise SequenceError(f"{label}: K must be a finite 3x3 matrix, got shape {K.shape}")
            object.__setattr__(self, "K", K)
        src_hw = self.source_size
        if self.depths is not None:
            if isinstance(self.depths, np.ndarray):
                if self.depths.ndim != 3 or self.depths.shape[1:] != src_hw:
                    raise SequenceError(
                        f"{label}: depths must be N,{src_hw[0]},{src_hw[1]}, got {self.depths.shape}"
                    )
            else:
                object.__setattr__(self, "depths", [Path(p) for p in self.depths])
            if len(self.depths) != n:
                raise SequenceError(f"{label}: {len(self.depths)} depth maps for {n} images")
        if self.world_from_camera is not None:
            T = np.asarray(self.world_from_camera, dtype=np.float64)
            if T.shape != (n, 4, 4):
                raise SequenceError(
                    f"{label}: world_from_camera must be {n},4,4 (one per image), got {T.shape}"
                )
            object.__setattr__(self, "world_from_camera", T)
        if self.mask is not None:
            mask = np.asarray(self.mask).astype(bool)
            if mask.shape != self.size:
                raise SequenceError(f"{label}: mask is {mask.shape} but the frames are {self.size}")
            object.__setattr__(self, "mask", mask)
        object.__setattr__(self, "notes", tuple(self.notes))
        object.__setattr__(self, "ops", tuple(self.ops))

    # -- sizes -------------------------------------------------------------------------------------------
    @cached_property
    def source_size(self) -> tuple[int, int]:
        """(H, W) of the stored frames, before ``ops``."""
        if isinstance(self.images, np.ndarray):
            return int(self.images.shape[1]), int(self.images.shape[2])
        if isinstance(self.images, VideoFrames):
            return self.images.size
        return _image_file_size(self.images[0])

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the frames ``image(i)`` returns."""
        return _size_after(self.source_size, self.ops)

    @property
    def height(self) -> int:
        return self.size[0]

    @property
    def width(self) -> int:
        return self.size[1]

    def __len__(self) -> int:
        return len(self.images)

    @property
    def has_depth(self) -> bool:
        return self.depths is not None

    @property
    def has_poses(self) -> bool:
        return self.world_from_camera is not None

    def __repr__(self) -> str:
        h, w = self.size
        parts = [
            f"{self.name!r}",
            f"{len(self)} frames {w}x{h}",
            f"K={'yes' if self.K is not None else 'no'}",
        ]
        parts += [f"depth={'yes' if self.has_depth else 'no'}", f"poses={'yes' if self.has_poses else 'no'}"]
        parts += [f"mask={'yes' if self.mask is not None else 'no'}", f"units={self.units}"]
        return f"Sequence({', '.join(parts)})"

    # -- reading -----------------------------------------------------------------------------------------
    def _index(self, i: int) -> int:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for {n} frames")
        return int(i) % n

    def image(self, i: int) -> np.ndarray:
        """Frame i as RGB uint8 ``H,W,3`` (after ``ops``)."""
        i = self._index(i)
        if isinstance(self.images, np.ndarray):
            raw = self.images[i]
        elif isinstance(self.images, VideoFrames):
            raw = self.images.read(i)
        else:
            raw = _read_image_file(self.images[i])
            if raw.shape[:2] != self.source_size:
                raise SequenceError(
                    f"{self.images[i]}: {raw.shape[1]}x{raw.shape[0]} but the sequence's frames are "
                    f"{self.source_size[1]}x{self.source_size[0]}"
                )
        return _apply_ops(raw, self.ops, nearest=False)

    def iter_images(self) -> Iterator[np.ndarray]:
        """All frames in order, RGB uint8 ``H,W,3``."""
        for i in range(len(self)):
            yield self.image(i)

    def depth(self, i: int) -> np.ndarray:
        """Depth of frame i as float32 ``H,W`` in ``units`` (0 = no measurement), after ``ops``."""
        i = self._index(i)
        if self.depths is None:
            raise SequenceError(f"{self.name or self.source}: this sequence has no depth")
        if isinstance(self.depths, np.ndarray):
            raw = self.depths[i].astype(np.float32, copy=False)
        else:
            raw = _read_depth_file(self.depths[i])
            if raw.shape != self.source_size:
                raise SequenceError(
                    f"{self.depths[i]}: depth is {raw.shape} but the frames are {self.source_size}"
                )
        return _apply_ops(raw, self.ops, nearest=True)

    def require_K(self) -> np.ndarray:
        """K, or a ``SequenceError`` saying why it is missing (for callers that cannot estimate it)."""
        if self.K is None:
            why = " ".join(self.notes) or "no intrinsics were given"
            raise SequenceError(f"{self.source or self.name}: intrinsics are unknown: {why}")
        return self.K

    # -- derived sequences -------------------------------------------------------------------------------
    def resized(self, width: int, height: int) -> Sequence:
        """The same sequence with frames resized to ``width`` x ``height``; K and mask follow."""
        width, height = int(width), int(height)
        if width <= 0 or height <= 0:
            raise SequenceError(f"{self.name}: cannot resize to {width}x{height}")
        op = Resize(width, height)
        K = None if self.K is None else resize_intrinsics(self.K, self.size, (height, width))
        mask = None if self.mask is None else _apply_ops(self.mask, (op,), nearest=True)
        return replace(self, K=K, mask=mask, ops=self.ops + (op,))

    def cropped(self, x0: int, y0: int, width: int, height: int) -> Sequence:
        """The ``width`` x ``height`` window whose top-left pixel is (x0, y0); K and mask follow."""
        x0, y0, width, height = int(x0), int(y0), int(width), int(height)
        H, W = self.size
        if x0 < 0 or y0 < 0 or width <= 0 or height <= 0 or x0 + width > W or y0 + height > H:
            raise SequenceError(
                f"{self.name}: crop {width}x{height} at ({x0}, {y0}) is outside the {W}x{H} frames"
            )
        op = Crop(x0, y0, width, height)
        K = None if self.K is None else crop_intrinsics(self.K, x0, y0)
        mask = None if self.mask is None else _apply_ops(self.mask, (op,), nearest=True)
        return replace(self, K=K, mask=mask, ops=self.ops + (op,))

    def cropped_to_mask(self) -> Sequence:
        """Crop to the bounding box of the field-of-view mask (drops the black border of round views)."""
        if self.mask is None:
            raise SequenceError(
                f"{self.source or self.name}: cannot crop to the mask: the sequence has no mask"
            )
        ys, xs = np.nonzero(self.mask)
        if len(xs) == 0:
            raise SequenceError(f"{self.source or self.name}: cannot crop to the mask: the mask is empty")
        return self.cropped(xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)

    def subset(self, indices: Iterable[int] | slice) -> Sequence:
        """The frames at ``indices`` (in that order), with their depth and poses."""
        idx = (
            np.arange(len(self))[indices]
            if isinstance(indices, slice)
            else np.asarray(list(indices), np.int64)
        )
        if idx.size == 0:
            raise SequenceError(f"{self.name}: empty frame selection")
        idx = np.array([self._index(i) for i in idx], dtype=np.int64)
        if isinstance(self.images, np.ndarray):
            images = self.images[idx]
        elif isinstance(self.images, VideoFrames):
            images = self.images.subset(idx)
        else:
            images = [self.images[i] for i in idx]
        depths = self.depths
        if depths is not None:
            depths = depths[idx] if isinstance(depths, np.ndarray) else [depths[i] for i in idx]
        T = None if self.world_from_camera is None else self.world_from_camera[idx]
        return replace(self, images=images, depths=depths, world_from_camera=T)


# ----------------------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------------------
def read_intrinsics(path: str | os.PathLike) -> np.ndarray:
    """Read a 3x3 K (pixels) from a text file: three rows of three numbers; '#' starts a comment."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SequenceError(f"{path}: intrinsics file does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SequenceError(f"{path}: cannot read intrinsics ({e})") from None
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
    from hybrid.data.sinus import is_sinus_folder, read_sinus  # sinus imports this module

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
    mask_path = path.with_name(_MASK_NAME)
    mask = _checked_mask(mask_path, frames.size) if mask_path.is_file() else None
    return Sequence(images=frames, K=K, mask=mask, name=path.stem, source=path, notes=tuple(notes))


def _checked_mask(path: Path, size_hw: tuple[int, int]) -> np.ndarray:
    mask = _read_mask_file(path)
    if mask.shape != size_hw:
        raise SequenceError(
            f"{path}: mask is {mask.shape[1]}x{mask.shape[0]} but the images are {size_hw[1]}x{size_hw[0]}"
        )
    return mask


def _read_folder(root: Path) -> Sequence:
    image_dir = root / "images" if (root / "images").is_dir() else root
    files = _sorted_files(image_dir, IMAGE_SUFFIXES, exclude=(_MASK_NAME,) if image_dir == root else ())
    if not files:
        raise SequenceError(f"{image_dir}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    size = _common_image_size(files)
    n = len(files)

    notes: list[str] = []
    k_path = root / "intrinsics.txt"
    K = read_intrinsics(k_path) if k_path.is_file() else None
    if K is None:
        notes.append(_missing_k_note(k_path))
        logger.info("%s: %s", root, notes[-1])

    depths = None
    depth_dir = root / "depth"
    if depth_dir.is_dir():
        depths = _sorted_files(depth_dir, (".npy", ".png"))
        kinds = {p.suffix.lower() for p in depths}
        if len(kinds) > 1:
            raise SequenceError(f"{depth_dir}: mixes .npy and .png depth maps; use one kind")
        if len(depths) != n:
            raise SequenceError(f"{depth_dir}: {len(depths)} depth maps for {n} images in {image_dir}")
        for p in depths:
            s = _depth_file_size(p)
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

    mask_path = root / _MASK_NAME
    mask = _checked_mask(mask_path, size) if mask_path.is_file() else None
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
    logger.debug("read %r from %s", seq, root)
    return seq


# ----------------------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------------------
class SequenceWriter:
    """Write a plain sequence folder frame by frame, atomically.

    Frames go into a hidden temporary folder beside ``path``; ``close()`` (or leaving the ``with`` block
    without an exception) renames it into place. Any exception inside ``add`` or the ``with`` block deletes
    the temporary folder, so a failure leaves neither a half-written ``path`` nor debris.

        with SequenceWriter(out_dir, K, mask=None) as w:
            w.add(image_uint8, depth_mm=None, world_from_camera=None)

    Args:
        path: target folder. It must not exist, or be empty, unless ``overwrite``.
        K: ``3,3`` intrinsics in pixels of the frames, or None (no intrinsics.txt).
        mask: ``H,W`` bool field of view, or None.
        overwrite: replace an existing non-empty ``path`` (only once the new folder is complete).
        image_format: "png" (lossless, default) or "jpg" (quality 95, for large real frames).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        K: np.ndarray | None,
        mask: np.ndarray | None = None,
        *,
        overwrite: bool = False,
        image_format: str = "png",
    ):
        self.path = Path(path)
        if image_format not in ("png", "jpg"):
            raise SequenceError(f"{self.path}: image_format must be 'png' or 'jpg', got {image_format!r}")
        self.image_format = image_format
        self.overwrite = overwrite
        self._check_target()
        self.K = None
        if K is not None:
            self.K = np.asarray(K, dtype=np.float64)
            if self.K.shape != (3, 3) or not np.isfinite(self.K).all():
                raise SequenceError(f"{self.path}: K must be a finite 3x3 matrix, got shape {self.K.shape}")
        self.mask = None if mask is None else np.asarray(mask)
        if self.mask is not None and self.mask.ndim != 2:
            raise SequenceError(f"{self.path}: mask must be H,W, got {self.mask.shape}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = Path(
            tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".partial", dir=self.path.parent)
        )
        # Deletes the temporary folder if this writer is dropped without close() (e.g. an uncaught error).
        self._cleanup = weakref.finalize(self, shutil.rmtree, str(self._tmp), ignore_errors=True)
        (self._tmp / "images").mkdir()
        self._count = 0
        self._size: tuple[int, int] | None = None
        self._with_depth: bool | None = None
        self._with_poses: bool | None = None
        self._poses: list[np.ndarray] = []
        self._state = "open"

    def _check_target(self) -> None:
        p = self.path
        if p.exists() and not p.is_dir():
            raise SequenceError(f"{p}: exists and is not a folder")
        if p.is_dir() and any(p.iterdir()) and not self.overwrite:
            raise SequenceError(f"{p}: folder exists and is not empty (pass overwrite=True to replace it)")

    def __len__(self) -> int:
        return self._count

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def abort(self) -> None:
        """Delete everything written so far; the target is left as it was."""
        if self._state == "open":
            self._state = "aborted"
            self._cleanup()

    def add(
        self,
        image: np.ndarray,
        depth_mm: np.ndarray | None = None,
        world_from_camera: np.ndarray | None = None,
    ) -> None:
        """Append a frame: RGB uint8 ``H,W,3``, optional float ``H,W`` depth (mm, finite, >= 0, 0 = none),
        optional ``4,4`` world_from_camera. Depth and poses must be given for all frames or for none."""
        if self._state != "open":
            raise SequenceError(f"{self.path}: writer is {self._state}; cannot add frames")
        try:
            self._add(image, depth_mm, world_from_camera)
        except BaseException:
            self.abort()
            raise

    def _add(self, image, depth_mm, world_from_camera) -> None:
        i = self._count
        where = f"{self.path}: frame {i}"
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise SequenceError(f"{where}: image must be RGB uint8 H,W,3, got {image.dtype} {image.shape}")
        if self._size is None:
            self._size = image.shape[:2]
            if self.mask is not None and self.mask.shape != self._size:
                raise SequenceError(f"{where}: mask is {self.mask.shape} but the frames are {self._size}")
        elif image.shape[:2] != self._size:
            raise SequenceError(f"{where}: image is {image.shape[:2]} but frame 0 is {self._size}")

        with_depth = depth_mm is not None
        if self._with_depth is None:
            self._with_depth = with_depth
        elif with_depth != self._with_depth:
            raise SequenceError(f"{where}: depth must be given for all frames or none (frame 0 differs)")
        if with_depth:
            depth = np.asarray(depth_mm)
            if depth.shape != self._size or not np.issubdtype(depth.dtype, np.floating):
                raise SequenceError(
                    f"{where}: depth must be float H,W = {self._size}, got {depth.dtype} {depth.shape}"
                )
            depth = depth.astype(np.float32)
            if not np.isfinite(depth).all() or (depth < 0).any():
                raise SequenceError(f"{where}: depth must be finite and >= 0 (0 = no depth)")

        with_pose = world_from_camera is not None
        if self._with_poses is None:
            self._with_poses = with_pose
        elif with_pose != self._with_poses:
            raise SequenceError(
                f"{where}: world_from_camera must be given for all frames or none (frame 0 differs)"
            )
        if world_from_camera is not None:
            T = np.asarray(world_from_camera, dtype=np.float64)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise SequenceError(f"{where}: world_from_camera must be a finite 4x4 matrix, got {T.shape}")
            R = T[:3, :3]
            if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
                raise SequenceError(f"{where}: world_from_camera is not a rigid transform")
            if np.linalg.det(R) < 0:
                raise SequenceError(f"{where}: world_from_camera has a reflection (det R < 0)")

        name = f"{i:06d}.{self.image_format}"
        bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if self.image_format == "jpg" else []
        if not cv2.imwrite(str(self._tmp / "images" / name), bgr, params):
            raise SequenceError(f"{where}: could not write {self._tmp / 'images' / name}")
        if with_depth:
            (self._tmp / "depth").mkdir(exist_ok=True)
            np.save(self._tmp / "depth" / f"{i:06d}.npy", depth)
        if world_from_camera is not None:
            self._poses.append(T)
        self._count += 1

    def close(self) -> Path:
        """Write intrinsics, poses and mask, and move the folder into place; returns the target path."""
        if self._state == "closed":
            return self.path
        if self._state != "open":
            raise SequenceError(f"{self.path}: writer was aborted; nothing was written")
        try:
            if self._count == 0:
                raise SequenceError(f"{self.path}: no frames were added")
            if self.K is not None:
                np.savetxt(
                    self._tmp / "intrinsics.txt",
                    self.K,
                    fmt="%.17g",  # round-trips float64 exactly
                    header="3x3 intrinsics in pixels of images/ (pixel centres at integer coordinates)",
                )
            if self._poses:
                write_tum(self._tmp / "poses.txt", np.stack(self._poses))
            if self.mask is not None:
                cv2.imwrite(str(self._tmp / _MASK_NAME), self.mask.astype(np.uint8) * 255)
            self._check_target()  # the target may have appeared while frames were rendered
            old = None
            if self.path.exists():
                old = self.path.with_name(f".{self.path.name}.{os.getpid()}.old")
                os.rename(self.path, old)
            os.rename(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise
        self._state = "closed"
        self._cleanup.detach()
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        logger.info("wrote %d frames to %s", self._count, self.path)
        return self.path


def write_sequence(
    path: str | os.PathLike,
    images: np.ndarray | Iterable[np.ndarray],
    K: np.ndarray | None,
    depths: np.ndarray | SequenceABC[np.ndarray] | None = None,
    world_from_camera: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    *,
    overwrite: bool = False,
    image_format: str = "png",
) -> Path:
    """Write a plain sequence folder atomically (see ``SequenceWriter``); returns ``path``.

    Args:
        images: uint8 ``N,H,W,3`` RGB, or an iterable of ``H,W,3`` frames.
        K: ``3,3`` intrinsics in pixels, or None.
        depths: float ``N,H,W`` depth in mm (or a sequence of ``H,W``), one per image; or None.
        world_from_camera: ``N,4,4`` poses, one per image; or None.
        mask: ``H,W`` bool field of view; or None.
    """
    with SequenceWriter(path, K, mask=mask, overwrite=overwrite, image_format=image_format) as writer:
        n_depth = None if depths is None else len(depths)
        n_pose = None if world_from_camera is None else len(world_from_camera)
        for i, image in enumerate(images):
            if (n_depth is not None and i >= n_depth) or (n_pose is not None and i >= n_pose):
                raise SequenceError(f"{path}: more images than depth maps ({n_depth}) or poses ({n_pose})")
            writer.add(
                image,
                depth_mm=None if depths is None else depths[i],
                world_from_camera=None if world_from_camera is None else world_from_camera[i],
            )
        n = len(writer)
        if (n_depth is not None and n_depth != n) or (n_pose is not None and n_pose != n):
            raise SequenceError(f"{path}: {n} images but {n_depth} depth maps and {n_pose} poses")
    return Path(path)
