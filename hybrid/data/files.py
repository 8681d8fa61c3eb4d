"""Frame files and frame sources: image, depth and mask readers, videos, and the crop/resize ops on read.

Every reader raises :class:`hybrid.errors.SequenceError` naming the file and what is wrong.
"""

from __future__ import annotations

import copy
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from hybrid.errors import SequenceError

__all__ = [
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
    "MASK_NAME",
    "Crop",
    "Resize",
    "apply_ops",
    "size_after",
    "VideoFrames",
    "natural_key",
    "sorted_files",
    "image_file_size",
    "common_image_size",
    "read_image_file",
    "read_depth_file",
    "depth_file_size",
    "read_mask_file",
    "checked_mask",
    "frame_signature",
    "read_text_file",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v")
MASK_NAME = "mask.png"


def read_text_file(path: str | os.PathLike, what: str) -> str:
    """The text of ``path``; SequenceError "<path>: <what> does not exist" or "cannot read <what> (...)"."""
    path = Path(path)
    try:
        return path.read_text()
    except FileNotFoundError:
        raise SequenceError(f"{path}: {what} does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SequenceError(f"{path}: cannot read the {what} ({e})") from None


def natural_key(name: str) -> list:
    # re.split with a capture group alternates text, digits, text, ... so ints only meet ints.
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def sorted_files(folder: Path, suffixes: tuple[str, ...], exclude: tuple[str, ...] = ()) -> list[Path]:
    files = [
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes and p.name not in exclude
    ]
    return sorted(files, key=lambda p: natural_key(p.name))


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


def apply_ops(array: np.ndarray, ops: tuple[Crop | Resize, ...], nearest: bool) -> np.ndarray:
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


def size_after(size_hw: tuple[int, int], ops: tuple[Crop | Resize, ...]) -> tuple[int, int]:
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


_PNG_END = b"IEND\xaeB`\x82"  # the IEND chunk's type and CRC close every complete PNG
_JPEG_END = b"\xff\xd9"  # the end-of-image marker


def check_complete_image(path: Path) -> None:
    """SequenceError for a PNG or JPEG whose end is missing (a truncated copy or download), before any
    decoder sees it: they would decode half a frame as grey (JPEG) or print libpng noise and fail."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            size = f.seek(0, os.SEEK_END)
            f.seek(max(0, size - 1024))
            tail = f.read().rstrip(b"\x00")  # some writers pad the end
    except OSError:
        return  # the caller reports the unreadable file
    if head.startswith(b"\x89PNG") and not tail.endswith(_PNG_END):
        raise SequenceError(f"{path}: a truncated PNG (its IEND end chunk is missing): copy the file again")
    if head.startswith(b"\xff\xd8") and _JPEG_END not in tail[-64:]:
        raise SequenceError(
            f"{path}: a truncated JPEG (its end-of-image marker is missing): copy the file again"
        )


def image_file_size(path: Path) -> tuple[int, int]:
    """(H, W) from the file header (no decoding); a truncated PNG or JPEG is refused."""
    check_complete_image(path)
    try:
        with Image.open(path) as im:
            w, h = im.size
    except FileNotFoundError:
        raise SequenceError(f"{path}: image file does not exist") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise SequenceError(f"{path}: not a readable image ({e})") from None
    return int(h), int(w)


def common_image_size(files: list[Path]) -> tuple[int, int]:
    """(H, W) shared by all image files (headers only); SequenceError naming the first that differs."""
    size = image_file_size(files[0])
    for f in files[1:]:
        s = image_file_size(f)
        if s != size:
            raise SequenceError(
                f"{f}: image is {s[1]}x{s[0]} but {files[0].name} is {size[1]}x{size[0]}; all frames must have one size"
            )
    return size


def read_image_file(path: Path) -> np.ndarray:
    check_complete_image(path)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SequenceError(f"{path}: not a readable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_depth_file(path: Path) -> np.ndarray:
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


def depth_file_size(path: Path) -> tuple[int, int]:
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


def read_mask_file(path: Path) -> np.ndarray:
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        raise SequenceError(f"{path}: not a readable mask image")
    return gray > 127


def checked_mask(path: Path, size_hw: tuple[int, int]) -> np.ndarray:
    """The mask file at ``path``, which must be ``size_hw`` (H, W)."""
    mask = read_mask_file(path)
    if mask.shape != size_hw:
        raise SequenceError(
            f"{path}: mask is {mask.shape[1]}x{mask.shape[0]} but the images are {size_hw[1]}x{size_hw[0]}"
        )
    return mask


def frame_signature(image: np.ndarray, grid: int = 4) -> list[float]:
    """A tiny fingerprint of a frame: the mean grey level (0-255) of each cell of a ``grid`` x ``grid`` split.
    It tells two sequences apart, and survives re-encoding (JPEG, PNG) of the same frames."""
    gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY).astype(np.float32)
    small = cv2.resize(gray, (grid, grid), interpolation=cv2.INTER_AREA)
    return [round(float(v), 2) for v in small.ravel()]
