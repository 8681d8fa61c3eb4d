"""Learnable patchmatch: adaptive support domains and the patch-based photometric loss (paper Sec. 3.3).

Pieces (DESIGN.md point 3):

- ``self_correlation``: paper Eq. 9, ``c(p; r) = F(p) . F(p + r) / l`` for every offset r of a 9x9 window
  (the paper's 8x8 has no centre pixel), zero padding, on the DepthNet's penultimate feature map.
- ``OffsetGenerator``: conv3x3 - ELU - conv3x3 (paper Fig. 7) decoding 8 residual offsets (dx, dy) per pixel
  from the self-correlation volume. The last conv is zero-initialised, so training starts exactly at the
  fixed pattern.
- ``support_pixels``: paper Eq. 10, ``Omega_p = {p + o_i + delta_o_i(p)}_{i=1..8} U {p}`` with ``o_i`` the
  8 neighbours of a 3x3 grid of stride 2 (P2Net) and ``delta_o_i(p)`` sampled bilinearly at the keypoint.
- ``patch_photometric_loss``: paper Eq. 6-8 with the per-keypoint minimum over the source frames.

How Eq. 6-8 are read here (``projection="centre"``, the default). The paper: "we use every depth of pixels
in the patch to project the center pixel" (Sec. 1), "we project the keypoint p_k using each depth in the set
D(Omega_p_k)" (Eq. 6: ``Omega^{t->s} = K M D(Omega) K^-1 p_k``), "our patch-based view synthesis differs from
[P2Net] that utilizes the depth of keypoint p_k to project the support domain", and under Eq. 8 "each element
in I^{s->t}(Omega) calculates the photometric error with I^t(p_k)". So for keypoint p with support pixels
q_0 = p, q_1..q_8:

    x_k = K M D(q_k) K^-1 p        (the centre, back-projected with the k-th support depth)
    e_k = alpha * (1 - SSIM(W^t(p), W^s(x_k))) / 2 + (1 - alpha) * |I^t(p) - I^s<x_k>|
    error(p) = mean_k e_k

where ``W(x)`` is the 3x3 pixel window around x: each element's "photometric error" is the one of Eq. 3, whose
SSIM is the usual windowed one. Each support depth is thus pulled toward the depth that makes the centre
photo-consistent, which is what lets the loss "supervise the depths of non-keypoint pixels".

An earlier reading took one SSIM over the 9 source samples against the constant vector I^t(p). Its
contrast-structure factor is then ``C2 / (sigma_s^2 + C2)``: it penalises the spread of the 9 projections,
which is smallest with no translation or flat depth. Measured on synthetic frames with ground-truth depth, that
loss was lower at zero translation than at the true pose (0.026 vs 0.068 on lumen frames at frame step 3), and
the students trained with it predicted near-constant depth while their PoseNets drifted away from the
teacher's; the windowed reading has its minimum at the true pose.

``projection="support"`` is P2Net's formulation, kept for the fixed-patchmatch ablation (paper Table 5, PM):
each support pixel q_k is projected with the keypoint's depth, ``x_k = K M D(p) K^-1 q_k``, and compared with
``I^t(q_k)`` (P2Net also tilts the patch with a plane normal; here the patch is fronto-parallel).

SSIM (over a 3x3 window for "centre", over the 9 patch samples for "support") uses per-channel means,
population variances and covariance, C1 = 0.01^2 and C2 = 0.03^2 (the constants of ``geometry.photometric``),
and the error is ``alpha * clamp((1 - SSIM) / 2, 0, 1) + (1 - alpha) * L1``, both averaged over channels and
over the 9 elements, alpha = 0.85.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from geometry.camera import check_intrinsics
from geometry.photometric import C1, C2
from geometry.warp import pixels_to_grid

__all__ = [
    "FIXED_PATTERN",
    "UNIT_PATTERN",
    "self_correlation",
    "OffsetGenerator",
    "support_pixels",
    "patch_photometric_loss",
    "LearnablePatchmatch",
]

_EPS = 1e-6

# Centre first, then the 8 neighbours of a 3x3 grid in raster order (x, y), in units of the grid stride.
UNIT_PATTERN = torch.tensor(
    [[0, 0], [-1, -1], [0, -1], [1, -1], [-1, 0], [1, 0], [-1, 1], [0, 1], [1, 1]], dtype=torch.float32
)
# The fixed P2Net pattern in pixels (stride 2): 9,2.
FIXED_PATTERN = 2.0 * UNIT_PATTERN
# The 3x3 pixel window of a per-element SSIM ("centre" projection).
_WINDOW = UNIT_PATTERN.clone()


# ----------------------------------------------------------------------------------------------------------
# Self-correlation and offsets
# ----------------------------------------------------------------------------------------------------------
def self_correlation(feat: torch.Tensor, window: int = 9, normalize: str = "channels") -> torch.Tensor:
    """Self-correlation volume (paper Eq. 9) of a feature map ``B,C,H,W`` -> ``B,window^2,H,W``.

    Channel ``(dy + r) * window + (dx + r)`` (r = window // 2) holds ``F(x, y) . F(x + dx, y + dy)`` divided by
    C (``normalize="channels"``, the paper's ``/ l``) or between unit-normalised features
    (``normalize="cosine"``); neighbours outside the image are zeros.
    """
    if feat.ndim != 4:
        raise ValueError(f"feat must be B,C,H,W, got {tuple(feat.shape)}")
    if window < 1 or window % 2 != 1:
        raise ValueError(f"window must be a positive odd number (a centred window), got {window}")
    if normalize == "cosine":
        feat = F.normalize(feat, dim=1, eps=1e-8)
        scale = 1.0
    elif normalize == "channels":
        scale = 1.0 / feat.shape[1]
    else:
        raise ValueError(f"normalize must be 'channels' or 'cosine', got {normalize!r}")
    _, _, H, W = feat.shape
    r = window // 2
    padded = F.pad(feat, (r, r, r, r))
    # One product per offset: 81 small ops instead of unfolding B,C*81,H,W (hundreds of MB at full resolution).
    volume = [
        (feat * padded[:, :, dy : dy + H, dx : dx + W]).sum(1) for dy in range(window) for dx in range(window)
    ]
    return torch.stack(volume, 1) * scale


class OffsetGenerator(nn.Module):
    """conv3x3 - ELU - conv3x3 (paper Fig. 7): ``B,in_channels,H,W`` -> residual offsets ``B,16,H,W``.

    Output channels ``2i`` and ``2i + 1`` are (dx, dy) in pixels for neighbour ``i`` of ``UNIT_PATTERN[1:]``.
    The last conv starts at zero so the support domain starts at the fixed pattern.
    """

    def __init__(self, in_channels: int = 81, hidden_channels: int = 32, num_neighbours: int = 8):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, hidden_channels, 3, padding=1)
        self.elu = nn.ELU(inplace=False)
        self.conv2 = nn.Conv2d(hidden_channels, 2 * num_neighbours, 3, padding=1)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(self.elu(self.conv1(x)))


def _sample_points(
    image: torch.Tensor, points_xy: torch.Tensor, padding_mode: str = "border"
) -> torch.Tensor:
    """Bilinear samples of ``image`` ``B,C,H,W`` at pixels ``B,N,K,2`` -> ``B,C,N,K`` (align_corners=True)."""
    H, W = image.shape[-2:]
    grid = pixels_to_grid(points_xy, H, W).to(image.dtype)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)


def support_pixels(keypoints_xy: torch.Tensor, offsets: torch.Tensor | None, stride: int = 2) -> torch.Tensor:
    """Support domain (paper Eq. 10) of each keypoint: ``B,N,9,2`` pixels, centre first.

    Args: keypoints_xy ``B,N,2`` (x, y) pixels; offsets ``B,16,H,W`` residual offsets from
    :class:`OffsetGenerator` (sampled bilinearly at the keypoints) or None for the fixed pattern; stride of
    the 3x3 grid in pixels. The centre never moves.
    """
    if keypoints_xy.ndim != 3 or keypoints_xy.shape[-1] != 2:
        raise ValueError(f"keypoints_xy must be B,N,2, got {tuple(keypoints_xy.shape)}")
    pattern = (UNIT_PATTERN * stride).to(keypoints_xy)  # 9,2
    support = keypoints_xy.unsqueeze(2) + pattern  # B,N,9,2
    if offsets is None:
        return support
    B, N = keypoints_xy.shape[:2]
    if offsets.ndim != 4 or offsets.shape[0] != B or offsets.shape[1] != 2 * (len(pattern) - 1):
        raise ValueError(f"offsets must be {B},{2 * (len(pattern) - 1)},H,W, got {tuple(offsets.shape)}")
    residual = _sample_points(offsets, keypoints_xy.unsqueeze(2))[..., 0]  # B,16,N
    residual = residual.transpose(1, 2).reshape(B, N, len(pattern) - 1, 2).to(support.dtype)
    return torch.cat([support[:, :, :1], support[:, :, 1:] + residual], 2)


# ----------------------------------------------------------------------------------------------------------
# Patch photometric loss
# ----------------------------------------------------------------------------------------------------------
def _patch_ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM over the last axis (the patch samples) of broadcastable ``...,K`` tensors -> ``...``."""
    mu_x = x.mean(-1, keepdim=True)
    mu_y = y.mean(-1, keepdim=True)
    dx, dy = x - mu_x, y - mu_y
    var_x = (dx * dx).mean(-1)
    var_y = (dy * dy).mean(-1)
    cov = (dx * dy).mean(-1)
    mu_x, mu_y = mu_x[..., 0], mu_y[..., 0]
    num = (2 * mu_x * mu_y + C1) * (2 * cov + C2)
    den = (mu_x**2 + mu_y**2 + C1) * (var_x + var_y + C2)
    return num / den


def patch_photometric_loss(
    target: torch.Tensor,
    sources: torch.Tensor,
    depth: torch.Tensor,
    src_from_tgt: torch.Tensor,
    K: torch.Tensor,
    keypoints_xy: torch.Tensor,
    keypoints_valid: torch.Tensor,
    support_xy: torch.Tensor,
    alpha: float = 0.85,
    image_mask: torch.Tensor | None = None,
    projection: str = "centre",
    return_counted: bool = False,
    light_falloff: float = 0.0,
    target_mask: torch.Tensor | None = None,
    source_masks: torch.Tensor | None = None,
):
    """Learnable patch-based photometric loss (paper Eq. 6-8), minimum over the sources per keypoint.

    Args:
        target ``B,3,H,W``; sources ``B,S,3,H,W`` (t-1 and t+1); depth ``B,1,H,W`` (target, mm);
        src_from_tgt ``B,S,4,4``; K ``B,3,3`` in pixels at H,W; keypoints_xy ``B,N,2``; keypoints_valid
        ``B,N`` bool (padding entries False); support_xy ``B,N,9,2`` from :func:`support_pixels` (centre
        first); image_mask ``B,1,H,W`` (1 inside a circular field of view; the same optics for all frames).
        projection: "centre" (the paper, see the module docstring) or "support" (P2Net).
        light_falloff: > 0 multiplies each source sample by the near-light gain ``(r_src / r_tgt)^light_falloff``
        of its 3-D point (:func:`geometry.warp.near_light_gain`; the element's gain for its whole SSIM window).
        target_mask ``B,1,H,W``, source_masks ``B,S,1,H,W``: usable pixels of each frame besides
        ``image_mask`` (e.g. outside specular highlights, :func:`geometry.photometric.specular_mask`), tested
        as ``image_mask`` is: a keypoint needs its support inside the target's, a source all 9 projections
        inside its own.
    A source counts for a keypoint only if all 9 projections lie in front of it and inside its image (and
    mask: bilinear mask value > 0.999, so no sample mixes in border pixels); a keypoint counts if it is valid,
    its 9 support pixels lie inside the mask, and at least one source counts. Support pixels beyond the
    image edge read the border (grid_sample "border").
    Returns: (loss: mean of the per-keypoint minima over the keypoints that count, 0 when none count;
    per_keypoint ``B,N``, 0 where a keypoint does not count) and, with ``return_counted``, which keypoints
    count ``B,N`` (a caller that masks the keypoints further must leave the others out too).
    """
    if target.ndim != 4 or target.shape[1] != 3:
        raise ValueError(f"target must be B,3,H,W, got {tuple(target.shape)}")
    B, _, H, W = target.shape
    if sources.ndim != 5 or sources.shape[0] != B or sources.shape[2:] != target.shape[1:]:
        raise ValueError(f"sources must be {B},S,3,{H},{W}, got {tuple(sources.shape)}")
    S = sources.shape[1]
    if depth.shape != (B, 1, H, W):
        raise ValueError(f"depth must be {B},1,{H},{W}, got {tuple(depth.shape)}")
    if src_from_tgt.shape != (B, S, 4, 4):
        raise ValueError(f"src_from_tgt must be {B},{S},4,4, got {tuple(src_from_tgt.shape)}")
    check_intrinsics(K)
    if K.shape[0] != B:
        raise ValueError(f"K must be {B},3,3, got {tuple(K.shape)}")
    if keypoints_xy.ndim != 3 or keypoints_xy.shape[0] != B or keypoints_xy.shape[-1] != 2:
        raise ValueError(f"keypoints_xy must be {B},N,2, got {tuple(keypoints_xy.shape)}")
    N = keypoints_xy.shape[1]
    if keypoints_valid.shape != (B, N):
        raise ValueError(f"keypoints_valid must be {B},{N}, got {tuple(keypoints_valid.shape)}")
    if support_xy.shape != (B, N, 9, 2):
        raise ValueError(f"support_xy must be {B},{N},9,2, got {tuple(support_xy.shape)}")
    if image_mask is not None and image_mask.shape != (B, 1, H, W):
        raise ValueError(f"image_mask must be {B},1,{H},{W}, got {tuple(image_mask.shape)}")
    if projection not in ("centre", "support"):
        raise ValueError(f"projection must be 'centre' or 'support', got {projection!r}")

    dtype = depth.dtype
    keypoints_valid = keypoints_valid.to(torch.bool)
    # Padding keypoints may hold any coordinates; park them at (0, 0) so nothing downstream turns NaN.
    kp_ok = keypoints_valid.unsqueeze(-1)
    keypoints_xy = torch.where(kp_ok, keypoints_xy, torch.zeros_like(keypoints_xy)).to(dtype)
    support_xy = torch.where(kp_ok.unsqueeze(-1), support_xy, keypoints_xy.unsqueeze(2)).to(dtype)

    support_depth = _sample_points(depth, support_xy)[:, 0]  # B,N,9: D<q_k>
    if projection == "centre":
        pix = keypoints_xy.unsqueeze(2).expand(B, N, 9, 2)  # project p with every D(q_k)
        pix_depth = support_depth
        target_samples = _sample_points(target, keypoints_xy.unsqueeze(2))  # B,3,N,1: I^t(p_k)
    else:
        pix = support_xy  # project every q_k with D(p_k)
        pix_depth = support_depth[..., :1].expand(B, N, 9)
        target_samples = _sample_points(target, support_xy)  # B,3,N,9: I^t(q_k)

    # Back-project, move into each source camera, project (Eq. 6).
    K = K.to(dtype)
    pix_h = torch.cat([pix, torch.ones_like(pix[..., :1])], -1).reshape(B, N * 9, 3).transpose(1, 2)
    points = torch.linalg.solve(K, pix_h) * pix_depth.reshape(B, 1, N * 9)  # B,3,M
    T = src_from_tgt.to(dtype)
    cam = K.unsqueeze(1) @ (T[:, :, :3, :3] @ points.unsqueeze(1) + T[:, :, :3, 3:])  # B,S,3,M
    z = cam[:, :, 2]
    xy = (cam[:, :, :2] / z.clamp(min=_EPS).unsqueeze(2)).transpose(2, 3)  # B,S,M,2
    gain = None
    if light_falloff > 0:  # the source camera's light on the point, against the target's: B,S,1,N,9
        src_pts = T[:, :, :3, :3] @ points.unsqueeze(1) + T[:, :, :3, 3:]
        ratio = src_pts.norm(dim=2).clamp(min=_EPS) / points.norm(dim=1).clamp(min=_EPS).unsqueeze(1)
        gain = (ratio**light_falloff).reshape(B, S, 1, N, 9)
    in_view = (
        (z > _EPS) & (xy[..., 0] >= 0) & (xy[..., 0] <= W - 1) & (xy[..., 1] >= 0) & (xy[..., 1] <= H - 1)
    )

    # Eq. 7: source samples at the projections.
    xy = xy.reshape(B * S, N, 9, 2)
    source_samples = _sample_points(sources.reshape(B * S, 3, H, W).to(dtype), xy)  # B*S,3,N,9
    source_samples = source_samples.reshape(B, S, 3, N, 9)
    if gain is not None:
        source_samples = source_samples * gain
    in_view = in_view.reshape(B, S, N, 9)
    target_ok = keypoints_valid
    if image_mask is not None:
        mask = image_mask.to(dtype)
        src_mask = _sample_points(mask.repeat_interleave(S, 0), xy).reshape(B, S, N, 9)
        in_view = in_view & (src_mask > 0.999)
        target_ok = target_ok & (_sample_points(mask, support_xy)[:, 0] > 0.999).all(-1)
    if target_mask is not None:
        if target_mask.shape != (B, 1, H, W):
            raise ValueError(f"target_mask must be {B},1,{H},{W}, got {tuple(target_mask.shape)}")
        target_ok = target_ok & (_sample_points(target_mask.to(dtype), support_xy)[:, 0] > 0.999).all(-1)
    if source_masks is not None:
        if source_masks.shape != (B, S, 1, H, W):
            raise ValueError(f"source_masks must be {B},{S},1,{H},{W}, got {tuple(source_masks.shape)}")
        own = _sample_points(source_masks.reshape(B * S, 1, H, W).to(dtype), xy).reshape(B, S, N, 9)
        in_view = in_view & (own > 0.999)
    source_ok = in_view.all(-1)  # B,S,N

    # Eq. 8 per keypoint and source.
    target_samples = target_samples.to(dtype).unsqueeze(1)  # B,1,3,N,K
    l1 = (target_samples - source_samples).abs().mean((2, 4))  # B,S,N
    if projection == "centre":
        # Each element's SSIM over 3x3 pixel windows around p (target) and x_k (source).
        window = _WINDOW.to(dtype=dtype, device=depth.device)  # 9,2
        target_win = _sample_points(target.to(dtype), keypoints_xy.unsqueeze(2) + window)  # B,3,N,9
        source_win = _sample_points(
            sources.reshape(B * S, 3, H, W).to(dtype), (xy.unsqueeze(3) + window).reshape(B * S, N, 81, 2)
        ).reshape(B, S, 3, N, 9, 9)
        if gain is not None:
            source_win = source_win * gain.unsqueeze(-1)
        ssim = _patch_ssim(target_win.reshape(B, 1, 3, N, 1, 9), source_win)  # B,S,3,N,9
        dssim = ((1 - ssim) / 2).clamp(0, 1).mean((2, 4))  # B,S,N
    else:
        dssim = ((1 - _patch_ssim(target_samples, source_samples)) / 2).clamp(0, 1).mean(2)  # B,S,N
    error = alpha * dssim + (1 - alpha) * l1

    # Minimum over the sources that see the whole patch (occlusion handling, Monodepth2).
    error = torch.where(source_ok, error, torch.full_like(error, float("inf")))
    per_keypoint = error.amin(1)  # B,N
    counted = target_ok & source_ok.any(1)
    per_keypoint = torch.where(counted, per_keypoint, torch.zeros_like(per_keypoint))
    # No host sync here (no branching on the count): 0 / 1 when nothing counts, still on the graph.
    loss = per_keypoint.sum() / counted.sum().clamp(min=1).to(dtype)
    return (loss, per_keypoint, counted) if return_counted else (loss, per_keypoint)


# ----------------------------------------------------------------------------------------------------------
# Module
# ----------------------------------------------------------------------------------------------------------
class LearnablePatchmatch(nn.Module):
    """Support domains of the keypoints from the DepthNet's penultimate features (paper Sec. 3.3.2).

    Args: feat_channels of the penultimate map; window of the self-correlation (odd); stride of the fixed
    pattern; learnable=False gives the fixed pattern (P2Net, no parameters); hidden_channels of the offset
    generator; normalize of :func:`self_correlation`; concat_features feeds the features beside the
    correlation volume into the generator (off by default: the paper decodes from the volume alone).
    """

    def __init__(
        self,
        feat_channels: int = 16,
        window: int = 9,
        stride: int = 2,
        learnable: bool = True,
        hidden_channels: int = 32,
        normalize: str = "channels",
        concat_features: bool = False,
    ):
        super().__init__()
        if window < 1 or window % 2 != 1:
            raise ValueError(f"window must be a positive odd number, got {window}")
        self.feat_channels = feat_channels
        self.window = window
        self.stride = stride
        self.learnable = learnable
        self.normalize = normalize
        self.concat_features = concat_features
        in_channels = window * window + (feat_channels if concat_features else 0)
        self.offset_generator = OffsetGenerator(in_channels, hidden_channels) if learnable else None

    def predict_offsets(self, penultimate: torch.Tensor) -> torch.Tensor:
        """Residual offsets ``B,16,H,W`` (pixels) from penultimate features ``B,C,H,W``."""
        if self.offset_generator is None:
            raise RuntimeError("predict_offsets needs learnable=True")
        if penultimate.ndim != 4 or penultimate.shape[1] != self.feat_channels:
            raise ValueError(
                f"penultimate must be B,{self.feat_channels},H,W, got {tuple(penultimate.shape)}"
            )
        volume = self_correlation(penultimate, self.window, self.normalize)
        if self.concat_features:
            volume = torch.cat([volume, penultimate], 1)
        return self.offset_generator(volume)

    def forward(self, penultimate: torch.Tensor, keypoints_xy: torch.Tensor) -> torch.Tensor:
        """Support pixels ``B,N,9,2`` (centre first) of keypoints ``B,N,2`` in pixels of ``penultimate``."""
        offsets = self.predict_offsets(penultimate) if self.learnable else None
        return support_pixels(keypoints_xy, offsets, self.stride)
