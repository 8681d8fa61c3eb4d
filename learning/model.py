"""The paper's multi-frame model and its training step, written as a pipeline.

predict poses -> build the cost volume -> predict depth -> synthesise views (patch / pixel photometric
loss) -> smoothness -> gauge term on the depth scale -> pose prior -> sparse SfM depth (adaptation only) -> cross-teaching against the frozen
single-frame teacher -> self-teaching against the depth from appearance-simulated frames -> weighted total.

The batch is the contract of :mod:`learning.batch`. Networks see the colour-augmented frames; losses compare
the original ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from geometry.photometric import specular_mask
from geometry.two_view import fitted_priors, with_translation_length
from geometry.warp import warp_sources
from learning import defaults
from learning.appearance import AppearanceSimulator
from learning.batch import KEYPOINT_KEYS, MODEL_KEYS, POSE_PRIOR_KEYS, SPARSE_KEYS, check_batch
from learning.cost_volume import lowest_cost_depth
from learning.depth_net import DepthNet, init_disparity_bias
from learning.losses import (
    LossWeights,
    cost_volume_trust,
    cross_teaching_loss,
    illumination_decline_loss,
    masked_cross_teaching_loss,
    median_align,
    min_reprojection_loss,
    pose_fit_loss,
    pose_prior_loss,
    scale_band_loss,
    self_teaching_loss,
    smoothness_loss,
    sparse_depth_loss,
    total_loss,
)
from learning.patchmatch import LearnablePatchmatch, patch_photometric_loss
from learning.pose_net import PoseNet

__all__ = [
    "COST_VOLUME_POSES",
    "PATCH_MODES",
    "ModelSettings",
    "MultiFrameDepthModel",
    "lookup_poses_from_prior",
]


PATCH_MODES = ("pixel", "fixed", "learnable")
RANGE_SOURCES = ("student", "teacher")
COST_VOLUME_POSES = ("posenet", "two_view")


@dataclass(frozen=True)
class ModelSettings:
    """The student's architecture (the ``model`` part of a run config) and the two switches of paper Table 3
    that change it: ``cost_volume`` (CV) and the form of the photometric term ``patch`` ("learnable": LPM,
    "fixed": the 3x3 stride-2 pattern of P2Net, "pixel": per-pixel Monodepth2 loss). The loss terms are
    switched by their weights (:class:`learning.losses.LossWeights`)."""

    num_bins: int = defaults.NUM_BINS
    bin_spacing: str = defaults.BIN_SPACING
    d_min_init: float = defaults.D_MIN_INIT
    d_max_init: float = defaults.D_MAX_INIT
    min_depth: float = defaults.MIN_DEPTH
    max_depth: float = defaults.MAX_DEPTH
    range_momentum: float = defaults.RANGE_MOMENTUM
    range_margin: float = 0.0  # the learned range widened by this fraction per update (ManyDepth: 0.1)
    # whose depth the range follows: "student" (the paper) or "teacher" (ManyDepth: the single-frame network's,
    # median-aligned per image to the student's scale)
    range_source: str = "student"
    pretrained_path: str = ""
    patch_stride: int = defaults.PATCH_STRIDE
    correlation_window: int = defaults.CORRELATION_WINDOW
    cost_volume_chunk: int | None = None  # None: sized automatically
    translation_scale: float = defaults.TRANSLATION_SCALE
    cost_volume: bool = True
    matching: str = defaults.MATCHING
    cost_aggregation: int = defaults.COST_AGGREGATION
    cost_normalisation: str = defaults.COST_NORMALISATION
    matching_stride: int = defaults.MATCHING_STRIDE
    patch: str = "learnable"
    scale_band_mm: tuple[float, float] = (20.0, 80.0)  # where the gauge term lets the depth scale roam
    # The photometric term warps with the classical two-view pose where the batch's prior is trusted: its
    # rotation and direction, and the translation length that makes the current depth reproduce the prior's
    # flow correspondences (geometry.two_view.fitted_priors); the pose-prior term then pulls the PoseNet
    # toward that pose, length included.
    prior_pose_in_photometric: bool = False
    # ManyDepth's consistency mask: cross-teaching only where the cost volume is not trusted (its lowest-cost
    # depth disagrees with the teacher's, or the sample is augmented), the photometric term only where it is.
    consistency_mask: bool = False
    # The cost volume's lookup poses: the PoseNet's ("posenet", the paper and ManyDepth), or "two_view": where
    # the batch's classical two-view pose of a lookup frame is trusted, its rotation and direction with the
    # PoseNet's translation length (the length the pose-prior term trains), so that the cost volume warps as
    # the photometric term does; the PoseNet's pose elsewhere. Inference does the same
    # (learning.inference.StreamingDepth).
    cost_volume_poses: str = "posenet"
    # Not in the paper: each warped source times the near-light gain (r_src / r_tgt)^light_falloff
    # (geometry.warp.near_light_gain), for a camera that carries its light; 0 = brightness constancy.
    light_falloff: float = 0.0
    # Not in the paper: specular highlights of every frame (geometry.photometric.specular_mask at this
    # threshold) are left out of the photometric term, as the field of view's outside is; 0 = off.
    specular_threshold: float = 0.0
    # Not in the paper: display gamma of the illumination-decline term (learning.losses); > 0 min: the gamma
    # is free in [illumination_gamma_min, illumination_gamma], fitted to each image.
    illumination_gamma: float = 2.2
    illumination_gamma_min: float = 0.0
    illumination_normals: bool = True  # False: the term leaves out the cos (distance fall-off only)

    def __post_init__(self) -> None:
        if self.cost_volume_poses not in COST_VOLUME_POSES:
            raise ValueError(
                f"cost_volume_poses must be one of {COST_VOLUME_POSES}, got {self.cost_volume_poses!r}"
            )
        if self.patch not in PATCH_MODES:
            raise ValueError(f"patch must be one of {PATCH_MODES}, got {self.patch!r}")
        if self.range_source not in RANGE_SOURCES:
            raise ValueError(f"range_source must be one of {RANGE_SOURCES}, got {self.range_source!r}")


def _at_keypoints(region: torch.Tensor, keypoints_xy: torch.Tensor) -> torch.Tensor:
    """``region`` ``B,1,H,W`` (bool) at the nearest pixel of each keypoint ``B,N,2`` (x, y) -> ``B,N`` bool."""
    B, _, H, W = region.shape
    x = keypoints_xy[..., 0].round().long().clamp(0, W - 1)
    y = keypoints_xy[..., 1].round().long().clamp(0, H - 1)
    return region[:, 0].flatten(1).gather(1, y * W + x)


def lookup_poses_from_prior(
    src_from_tgt: torch.Tensor,
    lookup: torch.Tensor,
    loss_sources: torch.Tensor,
    prior: torch.Tensor,
    prior_valid: torch.Tensor,
) -> torch.Tensor:
    """The lookup poses ``B,V,4,4`` (the PoseNet's) with the classical two-view rotation and direction put in
    where a lookup frame is also a loss source whose prior is trusted, keeping the PoseNet's translation
    length. lookup ``V`` and loss_sources ``S``: frame indices; prior ``B,S,4,4`` (unit translation); prior_valid
    ``B,S`` bool."""
    out = src_from_tgt.clone()
    sources = [int(i) for i in loss_sources]
    for v, i in enumerate(int(i) for i in lookup):
        if i not in sources:  # lookups beyond t-k have no prior
            continue
        j = sources.index(i)
        length = src_from_tgt[:, v, :3, 3].norm(dim=-1)
        classical = with_translation_length(prior[:, j].to(src_from_tgt), length)
        out[:, v] = torch.where(prior_valid[:, j].bool()[:, None, None], classical, src_from_tgt[:, v])
    return out


class MultiFrameDepthModel(nn.Module):
    """DepthNet + PoseNet + (learnable) patchmatch + appearance simulator, and the paper's losses."""

    def __init__(self, settings: ModelSettings | None = None):
        super().__init__()
        s = settings or ModelSettings()
        self.settings = s
        pretrained = s.pretrained_path or None
        self.depth_net = DepthNet(
            num_bins=s.num_bins,
            d_min=s.d_min_init,
            d_max=s.d_max_init,
            spacing=s.bin_spacing,
            pretrained_path=pretrained,
            min_depth=s.min_depth,
            max_depth=s.max_depth,
            use_cost_volume=s.cost_volume,
            chunk=s.cost_volume_chunk,
            range_momentum=s.range_momentum,
            range_margin=s.range_margin,
            matching=s.matching,
            cost_aggregation=s.cost_aggregation,
            cost_normalisation=s.cost_normalisation,
            matching_stride=s.matching_stride,
        )
        self.pose_net = PoseNet(pretrained_path=pretrained, translation_scale=s.translation_scale)
        self.patchmatch = (
            LearnablePatchmatch(
                window=s.correlation_window, stride=s.patch_stride, learnable=s.patch == "learnable"
            )
            if s.patch != "pixel"
            else None
        )
        self.appearance = AppearanceSimulator()
        self.range_frozen = False  # freeze_pose_and_range(): the plane range stops following the depth
        # Start the decoder at a plausible depth (geometric mean of the initial cost-volume range) instead of
        # sigmoid(0), which is about 2 * min_depth: otherwise the first EMA updates drag the learned range
        # far below the scene before the network has learned anything.
        init_disparity_bias(
            self.depth_net.decoder, (s.d_min_init * s.d_max_init) ** 0.5, s.min_depth, s.max_depth
        )

    def freeze_pose_and_range(self) -> None:
        """ManyDepth's late-training freeze: the PoseNet stops learning (its parameters leave autograd, so the
        optimiser skips them) and the learned plane range stops moving; the cost volume's geometry is then
        fixed while the depth network finishes learning to read it."""
        for p in self.pose_net.parameters():
            p.requires_grad_(False)
        self.range_frozen = True
        self.pose_net.eval()  # its batch-norm statistics stay too

    def train(self, mode: bool = True) -> MultiFrameDepthModel:
        super().train(mode)
        if self.range_frozen:
            self.pose_net.eval()
        return self

    def timed_parts(self) -> dict[str, nn.Module]:
        """The parts whose forward time inference reports (``learning.inference``); the rest of the forward
        pass (reduce conv, layer2-4) is reported as the encoder."""
        dn = self.depth_net
        return {
            "features": dn.feature_extractor,
            "pose": self.pose_net,
            "cost_volume": dn.cost_volume,
            "decoder": dn.decoder,
        }

    # ------------------------------------------------------------------------------------------------------
    # Poses
    # ------------------------------------------------------------------------------------------------------
    def predict_poses(self, images: torch.Tensor, offsets: torch.Tensor) -> dict[int, torch.Tensor]:
        """``src_from_tgt`` ``B,4,4`` for every non-target frame of ``images`` ``B,F,3,H,W`` (target first),
        keyed by the frame's offset (pairs fed in temporal order, see ``PoseNet.src_from_tgt``)."""
        poses = {}
        target = images[:, 0]
        for f in range(1, images.shape[1]):
            off = int(offsets[0, f])
            poses[off] = self.pose_net.src_from_tgt(target, images[:, f], src_is_later=off > 0)
        return poses

    # ------------------------------------------------------------------------------------------------------
    # Inference
    # ------------------------------------------------------------------------------------------------------
    def forward(
        self,
        target: torch.Tensor,
        sources: torch.Tensor | None,
        src_from_tgt: torch.Tensor | None,
        K: torch.Tensor,
        src_valid: torch.Tensor | None = None,
        zero_cost_volume: torch.Tensor | None = None,
        source_features: torch.Tensor | None = None,
    ) -> dict:
        """Depth of ``target`` from any number V of lookup frames (see ``DepthNet.forward``)."""
        return self.depth_net(target, sources, src_from_tgt, K, src_valid, zero_cost_volume, source_features)

    # ------------------------------------------------------------------------------------------------------
    # Training
    # ------------------------------------------------------------------------------------------------------
    def cost_volume_inputs(self, batch: dict, images_aug: torch.Tensor, poses: dict[int, torch.Tensor]):
        """What the DepthNet's cost volume gets for ``batch``: (sources ``B,V,3,H,W``, src_from_tgt ``B,V,4,4``
        without gradient, lookup_valid ``B,V``, zero_cv ``B``), with ManyDepth's static-camera augmentation
        applied."""
        B = images_aug.shape[0]
        lookup = batch["lookup"][0]
        offsets = batch["offsets"][0]
        sources = images_aug[:, lookup]  # B,V,3,H,W
        # The cost volume's poses carry no gradient (ManyDepth): the pose is learned from the losses.
        src_from_tgt = torch.stack([poses[int(offsets[i])] for i in lookup], 1).detach()
        if self.settings.cost_volume_poses == "two_view" and "pose_prior" in batch:
            src_from_tgt = lookup_poses_from_prior(
                src_from_tgt, lookup, batch["loss_sources"][0], batch["pose_prior"], batch["pose_prior_valid"]
            )
        static = batch["static"].bool()
        if static.any():
            # ManyDepth's static-camera augmentation: the lookup frames become the target, the predicted pose
            # stays, so the cost volume misleads and the network must learn when not to trust it.
            sources = torch.where(static.view(B, 1, 1, 1, 1), images_aug[:, :1].expand_as(sources), sources)
        return sources, src_from_tgt, batch["lookup_valid"].bool(), batch["zero_cv"].bool()

    @staticmethod
    def loss_source_poses(batch: dict, poses: dict[int, torch.Tensor]) -> torch.Tensor:
        """``src_from_tgt`` ``B,S,4,4`` of the loss sources (t-1, t+1), from the poses keyed by offset."""
        offsets = batch["offsets"][0]
        return torch.stack([poses[int(offsets[i])] for i in batch["loss_sources"][0]], 1)

    def photometric_poses(
        self, batch: dict, outputs: dict, poses: dict[int, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """``src_from_tgt`` ``B,S,4,4`` that the photometric term warps the loss sources with, and (with
        ``prior_pose_in_photometric``) the fitted classical poses ``B,S,4,4`` and where they are trusted ``B,S``."""
        predicted = self.loss_source_poses(batch, poses)
        if not (self.settings.prior_pose_in_photometric and "pose_prior" in batch):
            return predicted, None, None
        fitted, trusted = fitted_priors(
            outputs[("depth", self.depth_net.scales[0])],
            batch["pose_prior"],
            batch["pose_prior_valid"],
            batch["pose_prior_points"],
            batch["pose_prior_weights"],
            batch["K"],
        )
        return torch.where(trusted[..., None, None], fitted, predicted), fitted, trusted

    def off_highlights(self, images: torch.Tensor) -> torch.Tensor | None:
        """``B,F,1,H,W`` bool: each frame of ``images`` ``B,F,3,H,W`` off its specular highlights
        (``settings.specular_threshold``); None when the threshold is 0."""
        if self.settings.specular_threshold <= 0:
            return None
        usable = ~specular_mask(images.flatten(0, 1), self.settings.specular_threshold)
        return usable.view(*images.shape[:2], *usable.shape[1:])

    def photometric_term(
        self,
        batch: dict,
        outputs: dict,
        poses: dict[int, torch.Tensor],
        src_from_tgt: torch.Tensor | None = None,
        region: torch.Tensor | None = None,
        usable: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Patch (learnable or fixed) or per-pixel photometric loss, averaged over the decoder scales, warping
        with ``src_from_tgt`` ``B,S,4,4`` (default: :meth:`photometric_poses`), counted only inside
        ``region`` ``B,1,H,W`` (bool; None = everywhere) and off the highlights ``usable`` ``B,F,1,H,W``
        (default: :meth:`off_highlights` of the batch's frames)."""
        images, K, mask = batch["images"], batch["K"], batch["mask"]
        in_region = loss_mask = None
        if region is not None:  # gates the target's pixels (keypoints) only, not where sources are sampled
            loss_mask = mask * region.to(mask.dtype)
            if self.settings.patch != "pixel":
                in_region = _at_keypoints(region, batch["keypoints_xy"])
        target = images[:, 0]
        sources = images[:, batch["loss_sources"][0]]  # B,S,3,H,W
        frame_masks = {}
        if usable is None:
            usable = self.off_highlights(images)
        if usable is not None:
            frame_masks = dict(target_mask=usable[:, 0], source_masks=usable[:, batch["loss_sources"][0]])
            loss_mask = (mask if loss_mask is None else loss_mask) * usable[:, 0].to(mask.dtype)
        if src_from_tgt is None:
            src_from_tgt = self.photometric_poses(batch, outputs, poses)[0]
        scales = self.depth_net.scales
        mode = self.settings.patch
        support = None
        if mode != "pixel":
            support = self.patchmatch(outputs["penultimate"], batch["keypoints_xy"])
        losses = []
        identity_kp = None  # the unwarped sources' patch error does not depend on depth: once for all scales
        light = self.settings.light_falloff
        for s in scales:
            depth = outputs[("depth", s)]
            if mode == "pixel":
                # samples that read a source's highlight do not count
                warped, valid = warp_sources(
                    sources, depth, src_from_tgt, K, light, frame_masks.get("source_masks")
                )
                losses.append(
                    min_reprojection_loss(
                        target,
                        warped,
                        valid,
                        mask if loss_mask is None else loss_mask,
                        identity=sources,
                    )
                )
                continue
            # The fixed pattern is P2Net's PM (support pixels projected with the centre's depth); the
            # learnable one projects the centre with every support pixel's depth (paper Eq. 6-8).
            projection = "centre" if mode == "learnable" else "support"
            kp = (batch["keypoints_xy"], batch["keypoints_valid"], support)
            _, per_kp, counted = patch_photometric_loss(
                target,
                sources,
                depth,
                src_from_tgt,
                K,
                *kp,
                image_mask=mask,
                projection=projection,
                return_counted=True,
                light_falloff=light,
                **frame_masks,
            )
            if identity_kp is None:
                # Monodepth2's auto-mask, per keypoint: keypoints that the unwarped sources (identity pose)
                # already match better are dropped, or depth collapses to infinity on paused frames.
                eye = torch.eye(4, dtype=src_from_tgt.dtype, device=src_from_tgt.device).expand_as(
                    src_from_tgt
                )
                with torch.no_grad():
                    _, identity_kp = patch_photometric_loss(
                        target,
                        sources,
                        depth,
                        eye,
                        K,
                        *kp,
                        image_mask=mask,
                        projection=projection,
                        **frame_masks,
                    )
            # keypoints that no source sees count nowhere (not as zero errors)
            keep = counted & (per_kp < identity_kp)
            keep = (keep & in_region if in_region is not None else keep).to(per_kp.dtype)
            losses.append((per_kp * keep).sum() / keep.sum().clamp(min=1.0))
        return torch.stack(losses).mean()

    def cost_volume_trust(self, batch: dict, outputs: dict, teacher_depth: torch.Tensor) -> torch.Tensor:
        """Where the cost volume of this batch is trusted, ``B,1,H,W`` bool (:func:`cost_volume_trust`)."""
        cost = outputs["cost_volume"]
        H, W = outputs["depth"].shape[-2:]
        matching = lowest_cost_depth(cost, self.depth_net.cost_volume.depth_planes())
        matching = F.interpolate(matching, size=(H, W), mode="nearest")
        seen = F.interpolate((cost.abs().amax(1, keepdim=True) > 0).float(), size=(H, W), mode="nearest")
        sample_trusted = (
            ~batch["static"].bool() & ~batch["zero_cv"].bool() & batch["lookup_valid"].bool().any(1)
        )
        return cost_volume_trust(
            matching, teacher_depth, outputs["depth"], seen > 0.5, sample_trusted, batch["mask"]
        )

    def training_losses(
        self,
        batch: dict,
        teacher: nn.Module | None = None,
        weights: LossWeights | None = None,
        update_range: bool = True,
    ) -> tuple[torch.Tensor, dict[str, float], dict]:
        """One training step's losses on a ``learning.batch`` batch; a term of weight 0 is not computed.
        Returns (total, log dict of floats, depth outputs)."""
        weights = weights or LossWeights()
        require = MODEL_KEYS + (KEYPOINT_KEYS if self.settings.patch != "pixel" else ())
        require += POSE_PRIOR_KEYS if weights.pose_prior > 0 else ()
        check_batch(batch, require + (SPARSE_KEYS if weights.sparse_depth > 0 else ()))
        images_aug = batch["images_aug"]
        target_aug = images_aug[:, 0]
        K, mask = batch["K"], batch["mask"]

        poses = self.predict_poses(images_aug, batch["offsets"])
        sources, src_from_tgt, src_valid, zero_cv = self.cost_volume_inputs(batch, images_aug, poses)
        outputs = self.depth_net(target_aug, sources, src_from_tgt, K, src_valid, zero_cv)
        photometric_poses, fitted, trusted = self.photometric_poses(batch, outputs, poses)
        terms = {}
        usable = None  # off the highlights, once: the photometric and shading terms share it
        if weights.patch > 0 or weights.illumination > 0:
            usable = self.off_highlights(batch["images"])
        teacher_depth = cv_trusted = None
        if weights.cross_teaching > 0:
            if teacher is None:
                raise ValueError(
                    "cross-teaching is on but no teacher was given (train the teacher stage first)"
                )
            with torch.no_grad():  # the frames the teacher was trained on: not colour-jittered
                teacher_depth = teacher.predict_depth(batch["images"][:, 0])
            if self.settings.consistency_mask:
                cv_trusted = self.cost_volume_trust(batch, outputs, teacher_depth)
        # after the trust, which compares with this step's planes
        if update_range and self.training and not self.range_frozen:
            range_depth = outputs["depth"]
            if self.settings.range_source == "teacher":
                if teacher_depth is None:
                    raise ValueError("range_source 'teacher' needs the teacher (cross-teaching on)")
                range_depth = median_align(teacher_depth, outputs["depth"].detach(), mask)
            self.depth_net.update_depth_range(range_depth, mask)
        if weights.patch > 0:
            terms["patch"] = self.photometric_term(
                batch, outputs, poses, photometric_poses, cv_trusted, usable
            )
        if weights.smoothness > 0:
            target = batch["images"][:, 0]
            scales = self.depth_net.scales  # averaged over the scales, as the photometric term (Monodepth2)
            terms["smoothness"] = sum(
                smoothness_loss(outputs[("disp", s)], target) / (2**s) for s in scales
            ) / len(scales)
        if weights.scale_band > 0:
            terms["scale_band"] = scale_band_loss(outputs["depth"], self.settings.scale_band_mm, mask)
        if weights.illumination > 0:
            lit = mask if usable is None else mask * usable[:, 0]
            terms["illumination"] = illumination_decline_loss(
                batch["images"][:, 0],
                outputs["depth"],
                batch["K"],
                self.settings.illumination_gamma,
                lit,
                gamma_min=self.settings.illumination_gamma_min,
                use_normals=self.settings.illumination_normals,
            )
        if weights.pose_prior > 0:
            if fitted is not None:
                terms["pose_prior"] = pose_fit_loss(self.loss_source_poses(batch, poses), fitted, trusted)
            else:
                terms["pose_prior"] = pose_prior_loss(
                    self.loss_source_poses(batch, poses), batch["pose_prior"], batch["pose_prior_valid"]
                )
        if weights.sparse_depth > 0:
            terms["sparse_depth"] = sparse_depth_loss(
                outputs["depth"], batch["sparse_xy"], batch["sparse_depth"], batch["sparse_valid"]
            )
        if weights.cross_teaching > 0:
            if cv_trusted is None:
                terms["cross_teaching"] = cross_teaching_loss(outputs["depth"], teacher_depth, mask)
            else:
                terms["cross_teaching"] = masked_cross_teaching_loss(
                    outputs["depth"], teacher_depth, ~cv_trusted, mask
                )
        if weights.self_teaching > 0:
            target_sim, sources_sim, unoccluded = self.appearance(target_aug, sources)
            outputs_sim = self.depth_net(target_sim, sources_sim, src_from_tgt, K, src_valid, zero_cv)
            terms["self_teaching"] = self_teaching_loss(
                outputs["depth"], outputs_sim["depth"], unoccluded * mask
            )
        total, log = total_loss(terms, weights)
        if cv_trusted is not None:
            log["cv_trusted"] = float(cv_trusted.float().mean())
        log["d_min"] = float(self.depth_net.cost_volume.depth_range.d_min)
        log["d_max"] = float(self.depth_net.cost_volume.depth_range.d_max)
        outputs["poses"] = poses
        return total, log, outputs
