"""Multi-frame DepthNet: ResNet-18 matching features, a plane-sweep cost volume, Monodepth2 decoder.

The encoder follows ManyDepth's ``ResnetEncoderMatching``: the first ResNet-18 layers (conv1, bn1, relu at 1/2;
maxpool, layer1 at 1/4, 64 channels) are the matching features of the target and the lookup (source) frames;
the cost volume over ``num_bins`` depth planes at 1/4 resolution is concatenated with the target's 1/4 features,
reduced by conv3x3 (64 + D -> 64) + ReLU, and passed through layer2, layer3, layer4. The decoder is
Monodepth2's (skips from every encoder stage, multi-scale sigmoid disparity); its scale-0 feature map (16
channels at full resolution) is exposed as ``"penultimate"`` for the learnable-patchmatch offset generator.

Two depth ranges, on purpose (as in ManyDepth):
- the *learned* range ``cost_volume.depth_range`` (d_min, d_max; an EMA of the predicted depth) only places the
  cost-volume planes;
- the disparity -> depth conversion uses a *fixed* wide range ``min_depth .. max_depth`` (default 0.5 .. 300 mm).
  Converting inside the learned range instead would make the EMA collapse: the predicted minimum could never
  fall below d_min (nor the maximum rise above d_max), so the range could only shrink.
Neither ``forward`` in training nor in evaluation mode changes the learned range: the training loop calls
``update_depth_range(depth)`` explicitly (which itself does nothing in evaluation mode).
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from geometry.photometric import gradient_features
from learning import defaults
from learning.cost_volume import CostVolume
from learning.layers import SkipDecoder
from learning.resnet import ResNet, load_imagenet_weights, normalize_image, resnet18

__all__ = [
    "FeatureExtractor",
    "disp_to_depth",
    "feature_intrinsics",
    "DepthNet",
    "MATCHING_STRIDE",
    "init_disparity_bias",
]

log = logging.getLogger(__name__)

MATCHING_FEATURES = ("learned", "gradients")
COST_NORMALISATIONS = ("none", "standardise")
MATCHING_STRIDE = defaults.MATCHING_STRIDE  # the encoder joins the cost volume at 1/4 of the input resolution
_SIZE_MULTIPLE = 32  # five stride-2 stages; the decoder's x2 upsampling must land on the skip sizes


class FeatureExtractor(nn.Module):
    """The first ResNet-18 layers: ``images B,3,H,W`` in [0, 1] -> (``B,64,H/2,W/2``, ``B,64,H/4,W/4``).

    The 1/2-resolution output (conv1, bn1, relu) is the decoder's first skip; the 1/4 output (maxpool, layer1)
    holds the matching features. Module names are torchvision's, so the weights come from a ResNet-18.
    """

    num_ch = 64

    def __init__(self, resnet: ResNet | None = None):
        super().__init__()
        resnet = resnet18() if resnet is None else resnet
        self.conv1, self.bn1, self.relu = resnet.conv1, resnet.bn1, resnet.relu
        self.maxpool, self.layer1 = resnet.maxpool, resnet.layer1

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be B,3,H,W, got {tuple(images.shape)}")
        half = self.relu(self.bn1(self.conv1(normalize_image(images))))
        return half, self.layer1(self.maxpool(half))


def disp_to_depth(
    disp: torch.Tensor, min_depth: float, max_depth: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Monodepth2's conversion of a sigmoid output to (scaled inverse depth, depth) in [min_depth, max_depth].

    ``scaled_disp = 1/max_depth + (1/min_depth - 1/max_depth) * disp``; ``depth = 1 / scaled_disp``; so disp 0
    gives max_depth and disp 1 gives min_depth.
    """
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


@torch.no_grad()
def init_disparity_bias(decoder: SkipDecoder, depth: float, min_depth: float, max_depth: float) -> None:
    """Set a sigmoid-disparity decoder's head biases so that zero features decode to ``depth`` (mm)."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    s = (1.0 / depth - min_disp) / (max_disp - min_disp)
    bias = float(torch.logit(torch.tensor(s)))
    for head in decoder.heads().values():
        head.conv.bias.fill_(bias)


def feature_intrinsics(K: torch.Tensor, stride: int = MATCHING_STRIDE) -> torch.Tensor:
    """K ``B,3,3`` of the input image -> K of a strided feature map (``fx/s, fy/s, cx/s, cy/s``).

    The ResNet stem's strided convolution and max-pool (odd kernels, "same" padding) put feature pixel ``j``
    at input pixel ``s * j`` exactly, so the plain division is right here, not the half-pixel rule that
    ``geometry.camera.scale_intrinsics`` applies to resized images.
    """
    if K.ndim != 3 or K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be B,3,3, got {tuple(K.shape)}")
    scale = K.new_tensor([1.0 / stride, 1.0 / stride, 1.0]).view(1, 3, 1)
    return K * scale


def standardise_cost(cost: torch.Tensor, floor: float = 1e-3) -> torch.Tensor:
    """Each pixel's costs ``B,D,h,w`` minus their mean over the D planes, over their standard deviation
    (plus ``floor``); a pixel with no valid source (all zeros) stays zero."""
    return (cost - cost.mean(1, keepdim=True)) / (cost.std(1, keepdim=True) + floor)


class DepthNet(nn.Module):
    """ManyDepth-style multi-frame depth network (see the module docstring for the design).

    Args:
        num_bins, d_min, d_max, spacing, chunk: the cost volume (``learning.cost_volume.CostVolume``); d_min and
            d_max (mm) only initialise the learned plane range.
        pretrained_path: optional local torchvision ResNet-18 ``.pth`` (ImageNet); default random init.
        min_depth, max_depth: the fixed disparity -> depth conversion range in mm (default 0.5 .. 300: closer than an
            endoscope focuses, twice the 150 mm evaluation cap so plausible depths stay off the sigmoid's tails).
        use_cost_volume: False is the "no cost volume" ablation: zeros take the cost volume's place, so the
            encoder has the same input shape (and the same parameters) as the full model.
        scales: decoder output scales (subset of 0..3 that includes 0).
        range_momentum: EMA momentum of the learned range (``update_depth_range``).
        range_margin: each update widens the batch's depth extremes by this fraction (ManyDepth: 0.1).
        matching: the features the cost volume compares: "learned" (the ResNet's 1/4 map, ManyDepth) or
            "gradients" (``geometry.photometric.gradient_features``: light-insensitive, fixed; the encoder
            still gets the learned features beside the cost volume).
        matching_stride: 4 (ManyDepth: the cost volume at 1/4) or 2 (gradient features only): match at 1/2,
            twice the parallax in matching pixels, then average the costs down to the encoder's 1/4.
        cost_aggregation: each plane's cost averaged over this odd window of feature pixels before the encoder
            sees it (1 = none, ManyDepth); a per-pixel cost of few channels is mostly noise
            (``experiments/cost_volume_information.py``).
        cost_normalisation: "none" (ManyDepth) or "standardise": each pixel's costs minus their mean over the
            planes, over their spread (:func:`standardise_cost`), so the planes' differences, not the cost's
            level, reach the encoder (``experiments/cost_volume_upper_bound.py``).
    """

    def __init__(
        self,
        num_bins: int = defaults.NUM_BINS,
        d_min: float = defaults.D_MIN_INIT,
        d_max: float = defaults.D_MAX_INIT,
        spacing: str = defaults.BIN_SPACING,
        pretrained_path: str | Path | None = None,
        min_depth: float = defaults.MIN_DEPTH,
        max_depth: float = defaults.MAX_DEPTH,
        use_cost_volume: bool = True,
        chunk: int | None = None,
        scales: tuple[int, ...] = (0, 1, 2, 3),
        range_momentum: float = defaults.RANGE_MOMENTUM,
        range_margin: float = 0.0,
        matching: str = defaults.MATCHING,
        cost_aggregation: int = defaults.COST_AGGREGATION,
        cost_normalisation: str = defaults.COST_NORMALISATION,
        matching_stride: int = MATCHING_STRIDE,
    ):
        super().__init__()
        if matching_stride not in (2, MATCHING_STRIDE):
            raise ValueError(f"matching_stride must be 2 or {MATCHING_STRIDE}, got {matching_stride}")
        if matching_stride != MATCHING_STRIDE and matching != "gradients":
            raise ValueError("matching_stride 2 needs matching='gradients' (the learned features are at 1/4)")
        self.matching_stride = int(matching_stride)
        if cost_normalisation not in COST_NORMALISATIONS:
            raise ValueError(
                f"cost_normalisation must be one of {COST_NORMALISATIONS}, got {cost_normalisation!r}"
            )
        self.cost_normalisation = cost_normalisation
        if cost_aggregation < 1 or cost_aggregation % 2 == 0:
            raise ValueError(f"cost_aggregation must be an odd window >= 1, got {cost_aggregation}")
        self.cost_aggregation = int(cost_aggregation)
        if matching not in MATCHING_FEATURES:
            raise ValueError(f"matching must be one of {MATCHING_FEATURES}, got {matching!r}")
        self.matching = matching
        if 0 not in scales:
            raise ValueError(f"scales must include 0 (the full-resolution output), got {scales}")
        if not 0 < min_depth < max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.num_bins = num_bins
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)
        self.use_cost_volume = use_cost_volume
        self.scales = tuple(sorted(scales))

        resnet = resnet18()
        if pretrained_path is not None:
            load_imagenet_weights(resnet, pretrained_path)
        self.feature_extractor = FeatureExtractor(resnet)
        self.cost_volume = CostVolume(
            num_bins=num_bins,
            d_min=d_min,
            d_max=d_max,
            spacing=spacing,
            chunk=chunk,
            momentum=range_momentum,
            range_margin=range_margin,
        )
        ch = FeatureExtractor.num_ch
        self.reduce_conv = nn.Sequential(
            nn.Conv2d(ch + num_bins, ch, kernel_size=3, padding=1), nn.ReLU(True)
        )
        self.layer2, self.layer3, self.layer4 = resnet.layer2, resnet.layer3, resnet.layer4
        self.num_ch_enc = (64, 64, 128, 256, 512)
        self.decoder = SkipDecoder(
            self.num_ch_enc, scales=self.scales, activation="sigmoid", head_name="dispconv"
        )

    # ------------------------------------------------------------------------------------------------------
    @property
    def match_channels(self) -> int:
        """Channels of :meth:`match_features` (what a streaming cache keeps per frame)."""
        return 2 if self.matching == "gradients" else self.feature_extractor.num_ch

    def match_features(self, images: torch.Tensor) -> torch.Tensor:
        """Matching features ``B,C,H/s,W/s`` (s = ``matching_stride``) of images ``B,3,H,W`` in [0, 1] (what a
        streaming cache keeps): the learned 64-channel map, or the 2 gradient channels with
        ``matching="gradients"``."""
        if self.matching == "gradients":
            return gradient_features(images, self.matching_stride)
        return self.feature_extractor(images)[1]

    @torch.no_grad()
    def update_depth_range(self, depth: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """EMA update of the learned cost-volume range from predicted depth ``B,1,H,W`` (only in train mode).

        ``forward`` never does this; the training loop calls it once per step with the student's depth.
        mask: optional ``B,1,H,W`` pixels to use (e.g. the field of view).
        """
        self.cost_volume.depth_range.update(depth.detach(), mask)

    def _check_inputs(self, target, sources, source_features, src_from_tgt, K, src_valid, zero_cost_volume):
        if target.ndim != 4 or target.shape[1] != 3:
            raise ValueError(f"target must be B,3,H,W, got {tuple(target.shape)}")
        B, _, H, W = target.shape
        if H % _SIZE_MULTIPLE or W % _SIZE_MULTIPLE:
            raise ValueError(f"image height and width must be multiples of {_SIZE_MULTIPLE}, got {H}x{W}")
        if sources is not None and (
            sources.ndim != 5 or sources.shape[0] != B or sources.shape[2:] != (3, H, W)
        ):
            raise ValueError(f"sources must be B,V,3,H,W = {B},V,3,{H},{W}, got {tuple(sources.shape)}")
        h, w = H // self.matching_stride, W // self.matching_stride
        if source_features is not None and (
            source_features.ndim != 5
            or source_features.shape[0] != B
            or source_features.shape[2:] != (self.match_channels, h, w)
        ):
            c = self.match_channels
            raise ValueError(
                f"source_features must be B,V,{c},H/{self.matching_stride},W/{self.matching_stride} = "
                f"{B},V,{c},{h},{w}, got {tuple(source_features.shape)}"
            )
        lookup = sources if sources is not None else source_features
        if self.use_cost_volume and lookup is not None:
            V = lookup.shape[1]
            if src_from_tgt is None or src_from_tgt.shape != (B, V, 4, 4):
                got = None if src_from_tgt is None else tuple(src_from_tgt.shape)
                raise ValueError(f"src_from_tgt must be B,V,4,4 = {B},{V},4,4, got {got}")
            if K is None or K.shape != (B, 3, 3):
                raise ValueError(f"K must be B,3,3 = {B},3,3, got {None if K is None else tuple(K.shape)}")
            if src_valid is not None and src_valid.shape != (B, V):
                raise ValueError(f"src_valid must be B,V = {B},{V}, got {tuple(src_valid.shape)}")
        if zero_cost_volume is not None and zero_cost_volume.shape != (B,):
            raise ValueError(
                f"zero_cost_volume must be a B = {B} bool tensor, got {tuple(zero_cost_volume.shape)}"
            )

    def forward(
        self,
        target: torch.Tensor,
        sources: torch.Tensor | None = None,
        src_from_tgt: torch.Tensor | None = None,
        K: torch.Tensor | None = None,
        src_valid: torch.Tensor | None = None,
        zero_cost_volume: torch.Tensor | None = None,
        source_features: torch.Tensor | None = None,
    ) -> dict:
        """Predict multi-scale disparity and depth for ``target``, matching it against ``sources``.

        Args:
            target: ``B,3,H,W`` in [0, 1]; H and W multiples of 32.
            sources: lookup frames ``B,V,3,H,W`` or None (no lookup frame: the cost volume is zeros).
            src_from_tgt: ``B,V,4,4`` target camera -> source camera; K: ``B,3,3`` in pixels at H,W.
            src_valid: ``B,V`` bool, which lookup frames exist per sample (None: all).
            zero_cost_volume: ``B`` bool; True zeroes that sample's cost volume (ManyDepth's augmentation).
            source_features: precomputed ``match_features`` of the sources ``B,V,C,H/s,W/s`` (s =
                ``matching_stride``; a cache) instead of ``sources``.
        Returns: dict with ``("disp", s)`` ``B,1,H/2^s,W/2^s``, ``("depth", s)`` ``B,1,H,W`` (mm, upsampled),
            ``"depth"`` (= ``("depth", 0)``), ``"penultimate"`` ``B,16,H,W``, ``"cost_volume"`` ``B,D,H/4,W/4``
            (as fed to the encoder, after zeroing) and ``"features"`` (the 5 target encoder maps; the 1/4 one is
            the matching feature map before the cost volume).
        """
        self._check_inputs(target, sources, source_features, src_from_tgt, K, src_valid, zero_cost_volume)
        B, _, H, W = target.shape
        half, tgt_feat = self.feature_extractor(target)
        tgt_match = self.match_features(target) if self.matching == "gradients" else tgt_feat
        lookup_given = sources is not None or source_features is not None
        if self.use_cost_volume and lookup_given:
            if source_features is None:
                V = sources.shape[1]
                # The lookup branch carries no gradient (ManyDepth); no_grad also saves the activations.
                with torch.no_grad():
                    source_features = self.match_features(sources.flatten(0, 1)).unflatten(0, (B, V))
            cost = self.cost_volume(
                tgt_match,
                source_features,
                src_from_tgt,
                feature_intrinsics(K, self.matching_stride),
                src_valid,
            )
            # Aggregation (and, matching at 1/2, the step down to the encoder's 1/4) as one centred average:
            # output pixel i covers matching pixels r*i +- k//2, i.e. input pixel 4*i, as the 1/4 features.
            k, r = self.cost_aggregation, MATCHING_STRIDE // self.matching_stride
            if r > 1 and k < r + 1:
                k = r + 1
            if k > 1 or r > 1:
                cost = F.avg_pool2d(cost, k, stride=r, padding=k // 2, count_include_pad=False)
            if self.cost_normalisation == "standardise":
                cost = standardise_cost(cost)
        else:
            cost = tgt_feat.new_zeros(B, self.num_bins, *tgt_feat.shape[-2:])
        if zero_cost_volume is not None:
            cost = cost * (~zero_cost_volume.bool()).to(cost.dtype).view(B, 1, 1, 1)

        x = self.reduce_conv(torch.cat([tgt_feat, cost], dim=1))
        f2 = self.layer2(x)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        features = [half, tgt_feat, f2, f3, f4]
        disps, penultimate = self.decoder(features)
        outputs: dict = {"penultimate": penultimate}
        for s in self.scales:
            disp = outputs[("disp", s)] = disps[s]
            if s > 0:
                disp = F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False)
            outputs[("depth", s)] = disp_to_depth(disp, self.min_depth, self.max_depth)[1]
        outputs["depth"] = outputs[("depth", 0)]
        outputs["cost_volume"] = cost
        outputs["features"] = features
        outputs["matching_features"] = tgt_match
        return outputs
