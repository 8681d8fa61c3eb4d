"""SSIM, the SSIM + L1 photometric error, and edge-aware smoothness.

One SSIM for the whole project: a 3x3 box window with reflection padding, C1 = 0.01^2, C2 = 0.03^2 (as in
Monodepth2, ManyDepth and AF-SfMLearner, so numbers stay comparable with the anchors). Away from the
border it equals scikit-image's ``structural_similarity(win_size=3, gaussian_weights=False,
use_sample_covariance=False, data_range=1)``; a test checks that.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["ssim", "photometric_error", "edge_aware_smoothness", "gradient_features", "specular_mask", "SSIM"]

C1 = 0.01**2
C2 = 0.03**2


def ssim(x: torch.Tensor, y: torch.Tensor, window: int = 3) -> torch.Tensor:
    """Per-pixel SSIM ``B,C,H,W`` (in [-1, 1]) of two images ``B,C,H,W`` with values in [0, 1]."""
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(
            f"ssim needs two B,C,H,W tensors of one shape, got {tuple(x.shape)}, {tuple(y.shape)}"
        )
    pad = window // 2
    x = F.pad(x, (pad,) * 4, mode="reflect")
    y = F.pad(y, (pad,) * 4, mode="reflect")
    mu_x = F.avg_pool2d(x, window, 1)
    mu_y = F.avg_pool2d(y, window, 1)
    sigma_x = F.avg_pool2d(x * x, window, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, window, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, window, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + C1) * (2 * sigma_xy + C2)
    den = (mu_x**2 + mu_y**2 + C1) * (sigma_x + sigma_y + C2)
    return num / den


class SSIM(torch.nn.Module):
    """Module wrapper of :func:`ssim`."""

    def __init__(self, window: int = 3):
        super().__init__()
        self.window = window

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return ssim(x, y, self.window)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """alpha * (1 - SSIM) / 2 + (1 - alpha) * |pred - target|, averaged over channels: ``B,1,H,W``."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    dssim = ((1 - ssim(pred, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return alpha * dssim + (1 - alpha) * l1


def specular_mask(images: torch.Tensor, threshold: float = 0.9, radius: int | None = None) -> torch.Tensor:
    """Specular highlights of ``B,3,H,W`` images in [0, 1]: pixels whose every channel reaches ``threshold``
    (a white, near-saturated glint; a saturated red channel alone is tissue), grown by ``radius`` pixels
    (default ``max(1, round(W / 64))``: the glint's halo and the 3x3 SSIM window). A highlight sits where the
    surface mirrors the light guide, so it moves with the camera, not with the tissue, and no depth warps it
    onto itself. Returns ``B,1,H,W`` bool (True = highlight)."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be B,3,H,W, got {tuple(images.shape)}")
    if not 0 < threshold <= 1:
        raise ValueError(f"threshold must be in (0, 1], got {threshold}")
    radius = max(1, round(images.shape[-1] / 64)) if radius is None else int(radius)
    bright = (images.amin(1, keepdim=True) >= threshold).to(images.dtype)
    if radius > 0:
        bright = F.max_pool2d(bright, 2 * radius + 1, stride=1, padding=radius)
    return bright > 0.5


def edge_aware_smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness (paper Eq. 12) of a disparity ``B,1,H,W`` weighted by image ``B,C,H,W``.

    The disparity is divided by its per-image mean first (Monodepth2), so the loss cannot be lowered by
    shrinking the scale. Returns a scalar.
    """
    disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    grad_disp_x = (disp[:, :, :, :-1] - disp[:, :, :, 1:]).abs()
    grad_disp_y = (disp[:, :, :-1, :] - disp[:, :, 1:, :]).abs()
    grad_img_x = (image[:, :, :, :-1] - image[:, :, :, 1:]).abs().mean(1, keepdim=True)
    grad_img_y = (image[:, :, :-1, :] - image[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return (grad_disp_x * torch.exp(-grad_img_x)).mean() + (grad_disp_y * torch.exp(-grad_img_y)).mean()


def gradient_features(images: torch.Tensor, stride: int = 1, eps: float = 0.02) -> torch.Tensor:
    """Light-insensitive matching features: the x and y gradients of the log intensity, each pixel's pair
    divided by the local contrast (5x5 mean of |gx| + |gy|, plus ``eps``), sampled every ``stride`` pixels.

    ``images`` ``B,3,H,W`` in [0, 1] -> ``B,2,H/stride,W/stride``. The log removes a gain (the co-located
    light's inverse-square fall-off, exposure flicker), the gradient an offset; the normalisation makes
    low- and high-contrast texture weigh alike. Feature pixel j lies at input pixel ``stride * j`` (a
    centred window), as in the ResNet's strided feature maps, so the intrinsics divide plainly by ``stride``.
    """
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be B,3,H,W, got {tuple(images.shape)}")
    gray = images.mean(1, keepdim=True).clamp(min=1e-3).log()
    gx = F.pad(gray[..., :, 2:] - gray[..., :, :-2], (1, 1, 0, 0), mode="replicate") / 2
    gy = F.pad(gray[..., 2:, :] - gray[..., :-2, :], (0, 0, 1, 1), mode="replicate") / 2
    g = torch.cat([gx, gy], 1)
    if stride > 1:
        g = F.avg_pool2d(g, stride + 1, stride, stride // 2, count_include_pad=False)
    contrast = F.avg_pool2d(g.abs().sum(1, keepdim=True), 5, 1, 2, count_include_pad=False)
    return g / (contrast + eps)
