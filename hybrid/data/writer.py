"""Writing plain sequence folders (the format ``hybrid.data.readers`` reads), frame by frame and atomically."""

from __future__ import annotations

import logging
import os
import weakref
from collections.abc import Iterable
from collections.abc import Sequence as SequenceABC
from pathlib import Path

import cv2
import numpy as np

from geometry.camera import write_tum
from hybrid.data.files import MASK_NAME
from hybrid.errors import SequenceError
from hybrid.outputs import check_output, finish_output, remove_tree, temporary_output

__all__ = ["SequenceWriter", "write_sequence"]

logger = logging.getLogger(__name__)


class SequenceWriter:
    """Write a plain sequence folder frame by frame, atomically.

    Frames go into a hidden temporary folder beside ``path``; ``close()`` (or leaving the ``with`` block
    without an exception) renames it into place. Any exception inside ``add`` or the ``with`` block deletes
    the temporary folder, so a failure leaves neither a half-written ``path`` nor debris.

        with SequenceWriter(out_dir, K, mask=None) as w:
            w.add(image_uint8, depth_mm=None, world_from_camera=None)

    Args:
        path: target folder. It must not exist, or be empty, unless ``overwrite`` (which replaces only a folder
            this tool wrote; ``hybrid.outputs``), and it may not be or hold one of ``inputs``.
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
        written_by: str = "hybrid.data.writer",
        inputs: tuple = (),
    ):
        self.path = Path(path)
        self.written_by = written_by
        self.inputs = tuple(inputs)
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
        self._tmp = temporary_output(self.path)
        # Deletes the temporary folder if this writer is dropped without close() (e.g. an uncaught error).
        self._cleanup = weakref.finalize(self, remove_tree, self._tmp)
        (self._tmp / "images").mkdir()
        self._count = 0
        self._size: tuple[int, int] | None = None
        self._with_depth: bool | None = None
        self._with_poses: bool | None = None
        self._poses: list[np.ndarray] = []
        self._state = "open"

    def _check_target(self) -> None:
        check_output(self.path, self.written_by, self.inputs, self.overwrite)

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
                cv2.imwrite(str(self._tmp / MASK_NAME), self.mask.astype(np.uint8) * 255)
            self._check_target()  # the target may have appeared while frames were rendered
            finish_output(self._tmp, self.path, self.written_by)
        except BaseException:
            self.abort()
            raise
        self._state = "closed"
        self._cleanup.detach()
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
