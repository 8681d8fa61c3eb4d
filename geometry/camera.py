"""Pinhole camera model, intrinsics bookkeeping and SE(3) helpers.

Conventions (DESIGN.md): K is ``B,3,3`` in pixels of the tensor it goes with; poses are ``B,4,4`` and the
name says the direction (``src_from_tgt`` maps points in the target camera to the source camera).
Pixel centres sit at integer coordinates (pixel (0, 0) is the centre of the top-left pixel), which is
what ``align_corners=True`` sampling assumes.
"""

from __future__ import annotations

import math
import os

import cv2
import kornia
import numpy as np
import torch

from geometry.files import write_text_atomic

__all__ = [
    "check_intrinsics",
    "check_poses",
    "scale_intrinsics",
    "scale_pixels",
    "resize_intrinsics",
    "crop_intrinsics",
    "resize_depth",
    "pixel_grid",
    "backproject",
    "project",
    "transform_points",
    "sweep_span",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "pose_from_axis_angle",
    "orthonormalize",
    "inverse_se3",
    "compose",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "read_tum",
    "write_tum",
]


def check_intrinsics(K: torch.Tensor) -> None:
    """Raise ValueError unless ``K`` is a ``B,3,3`` batch of intrinsics."""
    if K.ndim != 3 or K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be B,3,3, got {tuple(K.shape)}")


def check_poses(T: torch.Tensor) -> None:
    """Raise ValueError unless ``T`` is a ``B,4,4`` batch of poses."""
    if T.ndim != 3 or T.shape[-2:] != (4, 4):
        raise ValueError(f"pose must be B,4,4, got {tuple(T.shape)}")


# ----------------------------------------------------------------------------------------------------------
# Intrinsics
# ----------------------------------------------------------------------------------------------------------
def scale_intrinsics(K, sx: float, sy: float):
    """Scale K (``...,3,3``, torch or numpy) for an image resized by factors ``sx`` (width) and ``sy``.

    With pixel centres at integer coordinates a resize by s maps x to (x + 0.5) * s - 0.5, so the principal
    point moves by the half-pixel shift as well as by the factor.
    """
    K2 = K.clone() if isinstance(K, torch.Tensor) else np.array(K, dtype=np.float64, copy=True)
    K2[..., 0, 0] = K[..., 0, 0] * sx
    K2[..., 0, 1] = K[..., 0, 1] * sx
    K2[..., 1, 1] = K[..., 1, 1] * sy
    K2[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K2[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K2


def scale_pixels(xy: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Pixel positions ``...,2`` (x, y; centres at integers) in an image resized by ``sx`` (width) and ``sy``:
    x -> (x + 0.5) * sx - 0.5, as :func:`scale_intrinsics` moves the principal point."""
    xy = np.asarray(xy, dtype=np.float64)
    return (xy + 0.5) * np.array([sx, sy]) - 0.5


def resize_intrinsics(K, src_hw: tuple[int, int], dst_hw: tuple[int, int]):
    """K for an image resized from ``src_hw`` = (H, W) to ``dst_hw`` (torch or numpy, ``...,3,3``)."""
    return scale_intrinsics(K, dst_hw[1] / src_hw[1], dst_hw[0] / src_hw[0])


def crop_intrinsics(K, x0: float, y0: float):
    """K for a crop whose top-left pixel is (x0, y0) of the original image."""
    K2 = K.clone() if isinstance(K, torch.Tensor) else np.array(K, dtype=np.float64, copy=True)
    K2[..., 0, 2] = K[..., 0, 2] - x0
    K2[..., 1, 2] = K[..., 1, 2] - y0
    return K2


# ----------------------------------------------------------------------------------------------------------
# Projection
# ----------------------------------------------------------------------------------------------------------
def resize_depth(depth: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Resize a depth map ``H,W`` to ``size_hw`` as Monodepth2 does: the inverse depth bilinearly, then
    inverted (resizing depth directly would blur foreground edges toward the background differently).
    The pixel-centre convention is the one :func:`resize_intrinsics` follows, so a pixel keeps its ray."""
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must be H,W, got {depth.shape}")
    if depth.shape == tuple(size_hw):
        return depth
    disp = 1.0 / np.maximum(depth, 1e-12)
    disp = cv2.resize(disp, (int(size_hw[1]), int(size_hw[0])), interpolation=cv2.INTER_LINEAR)
    return 1.0 / disp


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Pixel coordinates ``H,W,2`` (x, y) of pixel centres."""
    return kornia.geometry.create_meshgrid(
        height, width, normalized_coordinates=False, device=device, dtype=dtype
    )[0]


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Back-project a depth map ``B,1,H,W`` with K ``B,3,3`` to camera points ``B,3,H,W`` (z = depth)."""
    if depth.ndim != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be B,1,H,W, got {tuple(depth.shape)}")
    check_intrinsics(K)
    return kornia.geometry.depth.depth_to_3d_v2(depth[:, 0], K.to(depth.dtype)).permute(0, 3, 1, 2)


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera points ``B,3,N`` with K ``B,3,3``; returns pixels ``B,N,2`` and z ``B,N``.

    Points at or behind the camera are divided by ``eps`` instead of z, so callers must use z to mask them.
    """
    check_intrinsics(K)
    if points.ndim != 3 or points.shape[1] != 3:
        raise ValueError(f"points must be B,3,N, got {tuple(points.shape)}")
    cam = K.to(points.dtype) @ points
    z = cam[:, 2]
    xy = cam[:, :2] / z.clamp(min=eps).unsqueeze(1)
    return xy.transpose(1, 2), z


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply ``B,4,4`` transforms to points ``B,3,N``."""
    check_poses(T)
    return T[:, :3, :3] @ points + T[:, :3, 3:]


def sweep_span(
    K: torch.Tensor,
    src_from_tgt: torch.Tensor,
    d_near: float,
    d_far: float,
    hw: tuple[int, int],
    grid_step: int = 1,
) -> torch.Tensor:
    """How far (px) a target pixel's match in each source moves between depths ``d_near`` and ``d_far``:
    the median over the pixels of an ``hw`` image (every ``grid_step``-th row and column) for each of the
    ``N,4,4`` poses ``src_from_tgt``, with K ``3,3`` -> ``N``. A plane sweep whose planes all land within a
    pixel of each other cannot tell them apart; only the translation contributes."""
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3,3, got {tuple(K.shape)}")
    T = src_from_tgt.double().reshape(-1, 4, 4)
    h, w = hw
    ys, xs = torch.meshgrid(
        torch.arange(0, h, grid_step, dtype=torch.float64),
        torch.arange(0, w, grid_step, dtype=torch.float64),
        indexing="ij",
    )
    pix = torch.stack([xs.ravel(), ys.ravel(), torch.ones(xs.numel(), dtype=torch.float64)])
    Kd = K.double().to(T.device)
    rays = torch.linalg.solve(Kd, pix.to(T.device))  # 3,P
    ends = []
    for d in (d_near, d_far):
        cam = Kd @ (T[:, :3, :3] @ (rays * float(d)) + T[:, :3, 3:])  # N,3,P
        ends.append(cam[:, :2] / cam[:, 2:].clamp(min=1e-6))
    return (ends[0] - ends[1]).norm(dim=1).median(dim=1).values


# ----------------------------------------------------------------------------------------------------------
# SE(3)
# ----------------------------------------------------------------------------------------------------------
def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle ``B,3`` -> rotation ``B,3,3`` (exact and differentiable near zero)."""
    return kornia.geometry.conversions.axis_angle_to_rotation_matrix(axis_angle)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation ``B,3,3`` -> axis-angle ``B,3`` (the matrix is re-orthonormalised first)."""
    return kornia.geometry.conversions.rotation_matrix_to_axis_angle(orthonormalize(R))


def pose_from_axis_angle(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """``B,3`` rotation vector and ``B,3`` translation -> ``B,4,4`` rigid transform."""
    B = axis_angle.shape[0]
    T = torch.eye(4, dtype=axis_angle.dtype, device=axis_angle.device).repeat(B, 1, 1)
    T[:, :3, :3] = axis_angle_to_matrix(axis_angle)
    T[:, :3, 3] = translation
    return T


def orthonormalize(R: torch.Tensor) -> torch.Tensor:
    """Nearest rotation (SVD, det +1) to each ``...,3,3`` matrix; removes drift from chained products."""
    U, _, Vh = torch.linalg.svd(R)
    d = torch.sign(torch.linalg.det(U @ Vh))
    D = torch.ones(R.shape[:-1], dtype=R.dtype, device=R.device)
    D[..., -1] = d
    return U @ torch.diag_embed(D) @ Vh


def inverse_se3(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``...,4,4`` using R^T (exact, unlike a general inverse)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1
    return out


def compose(a_from_b: torch.Tensor, b_from_c: torch.Tensor) -> torch.Tensor:
    """``a_from_c = a_from_b @ b_from_c`` for ``...,4,4`` transforms."""
    return a_from_b @ b_from_c


def quaternion_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternions ``N,4`` in (x, y, z, w) order (TUM, ROS) -> rotations ``N,3,3``."""
    q = torch.as_tensor(np.asarray(q_xyzw, dtype=np.float64)).reshape(-1, 4)
    q = q / q.norm(dim=1, keepdim=True)
    wxyz = kornia.geometry.quaternion.Quaternion(q[:, [3, 0, 1, 2]])
    return wxyz.matrix().numpy()


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotations ``N,3,3`` -> unit quaternions ``N,4`` (x, y, z, w) with w >= 0."""
    Rt = orthonormalize(torch.as_tensor(np.asarray(R, dtype=np.float64)).reshape(-1, 3, 3))
    wxyz = kornia.geometry.conversions.rotation_matrix_to_quaternion(Rt).numpy()
    wxyz = wxyz * np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    return wxyz[:, [1, 2, 3, 0]]


# ----------------------------------------------------------------------------------------------------------
# TUM trajectory files: "t tx ty tz qx qy qz qw", world_from_camera
# ----------------------------------------------------------------------------------------------------------
def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory; returns timestamps ``N`` and world_from_camera ``N,4,4`` (float64).

    Raises ValueError naming the file and line when a line does not have 8 finite numbers or its quaternion
    is not of unit norm (within 1%; a rounded one is normalised by quaternion_to_matrix).
    """
    stamps, rows = [], []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.replace(",", " ").split()
            try:
                vals = [float(p) for p in parts]
            except ValueError:
                raise ValueError(f"{path}:{lineno}: not numbers: {line!r}") from None
            if len(vals) != 8:
                raise ValueError(
                    f"{path}:{lineno}: expected 8 values 't tx ty tz qx qy qz qw', got {len(vals)}"
                )
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{path}:{lineno}: not finite: {line!r}")
            norm = math.sqrt(sum(v * v for v in vals[4:]))
            if abs(norm - 1) > 0.01:
                raise ValueError(
                    f"{path}:{lineno}: the quaternion qx qy qz qw has norm {norm:.4g}, not 1: not a rotation"
                )
            stamps.append(vals[0])
            rows.append(vals[1:])  # quaternion_to_matrix normalises
    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    arr = np.array(rows)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :3] = quaternion_to_matrix(arr[:, 3:])
    T[:, :3, 3] = arr[:, :3]
    return np.array(stamps), T


def write_tum(path: str | os.PathLike, world_from_camera: np.ndarray, stamps=None) -> None:
    """Write ``N,4,4`` world_from_camera poses as a TUM trajectory (atomically)."""
    T = np.asarray(world_from_camera, dtype=np.float64).reshape(-1, 4, 4)
    stamps = np.arange(len(T), dtype=np.float64) if stamps is None else np.asarray(stamps, dtype=np.float64)
    q = matrix_to_quaternion(T[:, :3, :3]) if len(T) else np.zeros((0, 4))
    lines = ["# timestamp tx ty tz qx qy qz qw (world_from_camera)"]
    for s, Ti, qi in zip(stamps, T, q):
        t = Ti[:3, 3]
        lines.append(
            f"{s:.6f} {t[0]:.17g} {t[1]:.17g} {t[2]:.17g} {qi[0]:.17g} {qi[1]:.17g} {qi[2]:.17g} {qi[3]:.17g}"
        )
    write_text_atomic(path, "\n".join(lines) + "\n")
