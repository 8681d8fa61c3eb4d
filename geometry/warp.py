"""Differentiable warping between views (Kornia / grid_sample, ``align_corners=True`` everywhere).

``src_from_tgt`` (``B,4,4``) maps points in the target camera to the source camera; K (``B,3,3``) is in
pixels of the tensors it goes with.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from geometry.camera import check_intrinsics, check_poses, pixel_grid

__all__ = [
    "pixels_to_grid",
    "project_to_source",
    "near_light_gain",
    "warp_image",
    "warp_mask",
    "warp_sources",
    "plane_sweep_grid",
    "plane_sweep_warp",
]

_EPS = 1e-6


def pixels_to_grid(pixels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates ``...,2`` (x, y) -> grid_sample coordinates in [-1, 1] for align_corners=True."""
    scale = pixels.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    return pixels * scale - 1.0


def _in_bounds(pixels: torch.Tensor, z: torch.Tensor, height: int, width: int) -> torch.Tensor:
    # A small tolerance keeps border pixels valid despite round-off in K^-1 (a pixel at x = -1e-6 is inside).
    x, y = pixels[..., 0], pixels[..., 1]
    tol = 1e-3
    return (z > _EPS) & (x >= -tol) & (x <= width - 1 + tol) & (y >= -tol) & (y <= height - 1 + tol)


def _target_and_source_points(
    tgt_depth: torch.Tensor, src_from_tgt: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each target pixel's 3-D point in the target camera and in the source camera, ``B,3,HW`` each."""
    if tgt_depth.ndim != 4 or tgt_depth.shape[1] != 1:
        raise ValueError(f"tgt_depth must be B,1,H,W, got {tuple(tgt_depth.shape)}")
    check_intrinsics(K)
    check_poses(src_from_tgt)
    B, _, H, W = tgt_depth.shape
    K = K.to(tgt_depth.dtype)
    T = src_from_tgt.to(tgt_depth.dtype)
    pix = pixel_grid(H, W, device=tgt_depth.device, dtype=tgt_depth.dtype).reshape(1, H * W, 2)
    pix_h = torch.cat([pix, torch.ones_like(pix[..., :1])], -1).transpose(1, 2)  # 1,3,HW
    rays = torch.linalg.solve(K, pix_h.expand(B, 3, H * W))  # B,3,HW
    pts = rays * tgt_depth.reshape(B, 1, H * W)
    return pts, T[:, :3, :3] @ pts + T[:, :3, 3:]


def project_to_source(
    tgt_depth: torch.Tensor, src_from_tgt: torch.Tensor, K: torch.Tensor, K_src: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each target pixel lands in the source image (paper Eq. 1).

    Args: tgt_depth ``B,1,H,W``; src_from_tgt ``B,4,4``; K ``B,3,3`` (target; also source unless K_src).
    Returns: source pixels ``B,H,W,2`` (x, y) and source-camera depth ``B,H,W``.
    """
    _, src_pts = _target_and_source_points(tgt_depth, src_from_tgt, K)
    B, _, H, W = tgt_depth.shape
    K_src = K if K_src is None else K_src
    cam = K_src.to(tgt_depth.dtype) @ src_pts
    z = cam[:, 2]
    xy = cam[:, :2] / z.clamp(min=_EPS).unsqueeze(1)
    return xy.transpose(1, 2).reshape(B, H, W, 2), z.reshape(B, H, W)


def near_light_gain(
    tgt_depth: torch.Tensor, src_from_tgt: torch.Tensor, K: torch.Tensor, exponent: float
) -> torch.Tensor:
    """How much brighter each target pixel's surface point looks from the target than from the source under
    a point light at each camera centre (an endoscope's light guide): ``(r_src / r_tgt)^exponent``, with r
    the point's distance to each camera centre.

    Image values fall as ``r^-2`` in linear radiance, so after a display gamma g the exponent is ``2 / g``
    (1 for g = 2). Multiplying a source image warped to the target by this gain undoes the brightening of a
    surface the camera moved toward. The ratio is unchanged when depth and translation scale together, so it
    holds under the monocular scale ambiguity.
    Args: tgt_depth ``B,1,H,W``; src_from_tgt ``B,4,4``; K ``B,3,3``. Returns ``B,1,H,W``.
    """
    tgt_pts, src_pts = _target_and_source_points(tgt_depth, src_from_tgt, K)
    ratio = src_pts.norm(dim=1).clamp(min=_EPS) / tgt_pts.norm(dim=1).clamp(min=_EPS)
    return (ratio**exponent).reshape(tgt_depth.shape)


def warp_image(
    src_image: torch.Tensor,
    tgt_depth: torch.Tensor,
    src_from_tgt: torch.Tensor,
    K: torch.Tensor,
    padding_mode: str = "border",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the target view from a source image (paper Eq. 2).

    Args: src_image ``B,C,Hs,Ws``; tgt_depth ``B,1,H,W``; src_from_tgt ``B,4,4``; K ``B,3,3`` in pixels of
    the target tensor (the source image must have the same size).
    Returns: warped ``B,C,H,W`` and validity mask ``B,1,H,W`` (float 0/1: in front of the source camera and
    inside its image).
    """
    if src_image.shape[-2:] != tgt_depth.shape[-2:]:
        raise ValueError(
            f"src_image {tuple(src_image.shape)} and tgt_depth {tuple(tgt_depth.shape)} differ in size"
        )
    H, W = tgt_depth.shape[-2:]
    pix, z = project_to_source(tgt_depth, src_from_tgt, K)
    grid = pixels_to_grid(pix, H, W).to(src_image.dtype)
    warped = F.grid_sample(src_image, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)
    valid = _in_bounds(pix, z, H, W).unsqueeze(1).to(src_image.dtype)
    return warped, valid


def warp_mask(
    src_mask: torch.Tensor, tgt_depth: torch.Tensor, src_from_tgt: torch.Tensor, K: torch.Tensor
) -> torch.Tensor:
    """Which target pixels a warp reads from usable source pixels only (e.g. outside its specular
    highlights): ``src_mask`` ``B,1,H,W`` (bool or 0/1) warped as :func:`warp_image` warps the image, True
    where every bilinear tap is usable and the sample lies inside the source. Returns ``B,1,H,W`` bool."""
    if src_mask.ndim != 4 or src_mask.shape[1] != 1:
        raise ValueError(f"src_mask must be B,1,H,W, got {tuple(src_mask.shape)}")
    warped, valid = warp_image(src_mask.to(tgt_depth.dtype), tgt_depth, src_from_tgt, K, padding_mode="zeros")
    return (warped > 0.999) & (valid > 0.5)


def warp_sources(
    sources: torch.Tensor,
    tgt_depth: torch.Tensor,
    src_from_tgt: torch.Tensor,
    K: torch.Tensor,
    light_falloff: float = 0.0,
    usable: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every source warped to the target (:func:`warp_image`), as the dense photometric losses compare them.

    Args: sources ``B,S,C,H,W``; tgt_depth ``B,1,H,W``; src_from_tgt ``B,S,4,4``; K ``B,3,3``; light_falloff
    > 0: each warped source times :func:`near_light_gain` with this exponent; usable ``B,S,1,H,W``: the
    sources' usable pixels (e.g. off specular highlights), a sample that reads another is invalid
    (:func:`warp_mask`). Returns warped ``B,S,C,H,W`` and valid ``B,S,1,H,W`` (float 0/1).
    """
    if sources.ndim != 5 or src_from_tgt.shape[:2] != sources.shape[:2]:
        raise ValueError(
            f"sources must be B,S,C,H,W with src_from_tgt B,S,4,4, got {tuple(sources.shape)}, "
            f"{tuple(src_from_tgt.shape)}"
        )
    warped, valid = [], []
    for j in range(sources.shape[1]):
        w, v = warp_image(sources[:, j], tgt_depth, src_from_tgt[:, j], K)
        if light_falloff > 0:
            w = w * near_light_gain(tgt_depth, src_from_tgt[:, j], K, light_falloff)
        if usable is not None:
            v = v * warp_mask(usable[:, j], tgt_depth, src_from_tgt[:, j], K).to(v.dtype)
        warped.append(w)
        valid.append(v)
    return torch.stack(warped, 1), torch.stack(valid, 1)


def plane_sweep_grid(
    depth_planes: torch.Tensor, src_from_tgt: torch.Tensor, K: torch.Tensor, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sampling grids of fronto-parallel target planes in the source view.

    A target pixel p on the plane z = d lands at K (R d K^-1 p + t) = d A p + K t in the source, so one
    product per pixel serves every plane.
    Args: depth_planes ``D`` or ``B,D``; src_from_tgt ``B,4,4``; K ``B,3,3`` at (height, width).
    Returns: grid ``B,D,H,W,2`` in grid_sample coordinates and validity ``B,D,H,W`` (bool).
    """
    check_intrinsics(K)
    check_poses(src_from_tgt)
    B = src_from_tgt.shape[0]
    dtype = src_from_tgt.dtype if src_from_tgt.is_floating_point() else torch.float32
    planes = depth_planes.to(dtype)
    if planes.ndim == 1:
        planes = planes.unsqueeze(0).expand(B, -1)
    if planes.ndim != 2 or planes.shape[0] != B:
        raise ValueError(f"depth_planes must be D or B,D with B={B}, got {tuple(depth_planes.shape)}")
    D = planes.shape[1]
    K = K.to(dtype)
    R = src_from_tgt[:, :3, :3].to(dtype)
    t = src_from_tgt[:, :3, 3:].to(dtype)
    pix = pixel_grid(height, width, device=K.device, dtype=dtype).reshape(1, -1, 2)
    pix_h = torch.cat([pix, torch.ones_like(pix[..., :1])], -1).transpose(1, 2)  # 1,3,HW
    A = K @ R @ torch.linalg.inv(K)  # B,3,3
    Ap = (A @ pix_h).unsqueeze(1)  # B,1,3,HW
    Kt = (K @ t).unsqueeze(1)  # B,1,3,1
    cam = planes.reshape(B, D, 1, 1) * Ap + Kt  # B,D,3,HW
    z = cam[:, :, 2]
    xy = cam[:, :, :2] / z.clamp(min=_EPS).unsqueeze(2)
    pix_src = xy.transpose(2, 3).reshape(B, D, height, width, 2)
    valid = _in_bounds(pix_src, z.reshape(B, D, height, width), height, width)
    return pixels_to_grid(pix_src, height, width), valid


def plane_sweep_warp(
    src_feat: torch.Tensor, depth_planes: torch.Tensor, src_from_tgt: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp a source feature map onto every depth plane of the target in one batched grid_sample.

    Args: src_feat ``B,C,H,W``; depth_planes ``D`` or ``B,D``; src_from_tgt ``B,4,4``; K ``B,3,3`` at H,W.
    Returns: warped ``B,D,C,H,W`` and validity ``B,D,1,H,W`` (float 0/1).
    """
    B, C, H, W = src_feat.shape
    grid, valid = plane_sweep_grid(depth_planes, src_from_tgt, K, H, W)
    D = grid.shape[1]
    sampled = F.grid_sample(
        src_feat,
        grid.reshape(B, D * H, W, 2).to(src_feat.dtype),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )  # B,C,D*H,W
    warped = sampled.reshape(B, C, D, H, W).permute(0, 2, 1, 3, 4)
    return warped, valid.unsqueeze(2).to(src_feat.dtype)
