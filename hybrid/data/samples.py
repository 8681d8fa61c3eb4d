"""Training samples: frames t-1, t, t+1 for the losses and lookup frames for the cost volume.

Each sample is a dict of tensors with the keys and shapes of :mod:`learning.batch` (without the leading
``B``), collated by the default ``torch.utils.data`` collate.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from geometry.keypoints import select_keypoints
from geometry.photometric import specular_mask
from geometry.two_view import prior_tensors, relative_pose, translation_parallax
from hybrid.data.sequence import Sequence
from hybrid.data.sfm_anchor import SPARSE_POINTS, SfmAnchor
from hybrid.errors import SequenceError

__all__ = ["TripletDataset", "color_jitter", "PRIOR_POINTS"]

PRIOR_POINTS = 256  # correspondences kept per pose prior (geometry.two_view.fit_translation_length)


def color_jitter(images: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """Monodepth2's colour augmentation (brightness, contrast, saturation 0.2, hue 0.1), one draw for all
    frames ``F,3,H,W`` of a sample so that they stay photometrically consistent with each other."""
    import kornia

    b, c, s = rng.uniform(0.8, 1.2, size=3)
    h = rng.uniform(-0.1, 0.1)
    out = images * b
    mean = out.mean(dim=(1, 2, 3), keepdim=True)
    out = (out - mean) * c + mean
    gray = kornia.color.rgb_to_grayscale(out.clamp(0, 1))
    out = (out - gray) * s + gray
    hsv = kornia.color.rgb_to_hsv(out.clamp(0, 1))
    hsv[:, 0] = torch.remainder(hsv[:, 0] + h * 2 * np.pi, 2 * np.pi)
    return kornia.color.hsv_to_rgb(hsv).clamp(0, 1)


class TripletDataset(Dataset):
    """Samples (t-1, t, t+1 and lookup frames) from one or more sequences at a training resolution.

    Args:
        sequences: sequences with intrinsics and at least 3 frames each.
        width, height: network input size; frames (and K, mask, depth) are cropped to the field-of-view mask's
            bounding box, as at inference, and resized to it.
        num_lookup: cost-volume frames t-1 ... t-num_lookup.
        static_prob, zero_cv_prob: ManyDepth's augmentation probabilities (DESIGN.md point 8).
        color_aug: apply :func:`color_jitter` to the network inputs.
        num_keypoints: DSO keypoints per target (0 disables).
        seed: the base of the per-sample random draws; ``set_epoch`` changes them between epochs.
        frame_step_max: each sample uses frames t-k, t, t+k (and lookups t-2k, ...) with k drawn uniformly
            from 1..frame_step_max, shrunk where the sequence ends. Forward motion in a lumen gives little
            parallax per frame near the far centre; wider steps multiply the depth signal there (the model
            only sees the offsets' signs, so the step needs no other change).
        pose_prior: add ``pose_prior`` ``S,4,4`` (classical two-view ``src_from_tgt`` of the loss sources, unit
            translation; :func:`geometry.two_view.relative_pose`), ``pose_prior_valid`` ``S``, and the pose's
            correspondences ``pose_prior_points`` ``S,2,N,2`` (target pixels, source pixels) with
            ``pose_prior_weights`` ``S,N`` (0 = padding; N = ``PRIOR_POINTS``). Cached.
        ground_truth_poses: add ``pose_gt`` ``S,4,4`` (the true ``src_from_tgt`` of the loss sources, from the
            sequence's poses; identity and ``pose_gt_valid`` False for a sequence without poses). For oracle
            experiments only; nothing in training reads it.
        specular_threshold: > 0 keeps keypoints off specular highlights
            (:func:`geometry.photometric.specular_mask` at this threshold, and ``select_keypoints``' border).
        frame_step_fixed: every sample uses the largest step that fits, ``frame_step_max`` inside the
            sequence (for probes that want one known step), instead of a random one.
        min_parallax: > 0 chooses each sample's step by baseline instead of at random, as keyframe-based SLAM
            picks frames: the smallest k in 1..frame_step_max whose lookup frame t-k is moved by the
            translation at least this many pixels (at the network's input size; the median over the classical
            two-view correspondences, :func:`geometry.two_view.translation_parallax`), else the largest that
            fits. A pause then does not leave the cost volume without parallax. Cached per pair.
    """

    def __init__(
        self,
        sequences: list[Sequence],
        width: int,
        height: int,
        num_lookup: int = 1,
        static_prob: float = 0.25,
        zero_cv_prob: float = 0.25,
        color_aug: bool = True,
        num_keypoints: int = 1024,
        seed: int = 0,
        cache: bool = True,
        frame_step_max: int = 1,
        pose_prior: bool = False,
        frame_step_fixed: bool = False,
        ground_truth_poses: bool = False,
        specular_threshold: float = 0.0,
        min_parallax: float = 0.0,
    ):
        if frame_step_max < 1:
            raise ValueError(f"frame_step_max must be >= 1, got {frame_step_max}")
        if min_parallax < 0:
            raise ValueError(f"min_parallax must be >= 0 pixels (0 = a random step), got {min_parallax}")
        if not sequences:
            raise SequenceError("no training sequences given")
        self.sequences = []
        for seq in sequences:
            if len(seq) < 3:
                raise SequenceError(
                    f"{seq.source or seq.name}: {len(seq)} frames; training needs at least 3 (t-1, t, t+1)"
                )
            seq.require_K()
            if seq.mask is not None and not seq.mask.all():
                seq = seq.cropped_to_mask()  # as at inference (hybrid.reconstruction.frames.plan_frames)
            self.sequences.append(seq.resized(width, height) if seq.size != (height, width) else seq)
        self.width, self.height = width, height
        self.specular_threshold = specular_threshold
        self.num_lookup = num_lookup
        self.static_prob, self.zero_cv_prob = static_prob, zero_cv_prob
        self.color_aug = color_aug
        self.num_keypoints = num_keypoints
        self.seed = seed
        self.frame_step_max = frame_step_max
        self.frame_step_fixed = frame_step_fixed
        self.min_parallax = float(min_parallax)
        self._two_view_cache: dict = {}
        self.ground_truth_poses = ground_truth_poses
        self.pose_prior = pose_prior
        self._prior_cache: dict = {}
        self.sparse_anchors: list[SfmAnchor | None] | None = None
        self.epoch = 0
        self.index = [(s, t) for s, seq in enumerate(self.sequences) for t in range(1, len(seq) - 1)]
        self.offsets = [0, -1, 1] + [-k for k in range(2, num_lookup + 1)]
        self._cache: dict | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.index)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def attach_sparse_anchors(self, anchors: list[SfmAnchor | None]) -> None:
        """Use each sequence's own SfM reconstruction (one entry per sequence, in the network frames'
        pixels; None for none): samples then carry its sparse depths (``sparse_*``), and its relative
        poses replace the two-view pose prior of that sequence's samples."""
        if len(anchors) != len(self.sequences):
            raise ValueError(f"{len(anchors)} anchors for {len(self.sequences)} sequences")
        for seq, anchor in zip(self.sequences, anchors):
            if anchor is not None and len(anchor) != len(seq):
                raise ValueError(
                    f"{seq.source or seq.name}: the anchor has {len(anchor)} frames, the sequence {len(seq)}"
                )
        self.sparse_anchors = list(anchors)
        self._prior_cache.clear()

    def _frame(self, s: int, t: int) -> torch.Tensor:
        key = (s, t)
        if self._cache is not None and key in self._cache:
            return self._cache[key]
        im = torch.from_numpy(np.ascontiguousarray(self.sequences[s].image(t))).permute(2, 0, 1).float() / 255
        if self._cache is not None:
            self._cache[key] = im
        return im

    def _prior(self, s: int, t: int, j: int) -> tuple:
        """(src_from_tgt ``4,4``, valid, points ``2,N,2``, weights ``N``) of the pair, cached."""
        key = (s, t, j)
        anchor = self.sparse_anchors[s] if self.sparse_anchors is not None else None
        if key not in self._prior_cache and anchor is not None:
            self._prior_cache[key] = anchor.pose_entries(t, j, PRIOR_POINTS)
        if key not in self._prior_cache:
            self._prior_cache[key] = prior_tensors(self._two_view(s, t, j), PRIOR_POINTS, trusted=j != t)
        return self._prior_cache[key]

    def _two_view(self, s: int, t: int, j: int):
        """The classical two-view pose ``j_from_t`` of sequence ``s``'s frames (un-augmented), cached."""
        key = (s, t, j)
        if key not in self._two_view_cache:
            seq = self.sequences[s]
            self._two_view_cache[key] = relative_pose(
                self._frame(s, t).permute(1, 2, 0).numpy(),
                self._frame(s, j).permute(1, 2, 0).numpy(),
                seq.K.astype(np.float32),  # as the sample carries it
                mask=seq.mask,
                max_points=PRIOR_POINTS,
            )
        return self._two_view_cache[key]

    def parallax(self, s: int, t: int, j: int) -> float:
        """Pixels that the translation moves target ``t``'s correspondences in frame ``j`` (the median;
        :func:`geometry.two_view.translation_parallax`) of sequence ``s``."""
        return translation_parallax(self._two_view(s, t, j), self.sequences[s].K)

    def frame_step(self, i: int, t: int, length: int) -> int:
        """The frame step of sample ``i`` (target ``t`` of a ``length``-frame sequence) this epoch."""
        if self.frame_step_max == 1:
            return 1
        widest = max(1, min(self.frame_step_max, t, length - 1 - t))
        if self.frame_step_fixed:
            return widest
        if self.min_parallax > 0:  # the nearest lookup frame with enough baseline, else the widest
            s = self.index[i][0]
            return next(
                (k for k in range(1, widest) if self.parallax(s, t, t - k) >= self.min_parallax), widest
            )
        # Its own stream, so the other per-sample draws stay those of a step-1 dataset.
        k = int(np.random.default_rng([self.seed, self.epoch, i, 1]).integers(1, self.frame_step_max + 1))
        return max(1, min(k, t, length - 1 - t))

    def __getitem__(self, i: int) -> dict:
        s, t = self.index[i]
        seq = self.sequences[s]
        rng = np.random.default_rng([self.seed, self.epoch, i])
        step = self.frame_step(i, t, len(seq))
        frames, valid = [], []
        for off in self.offsets:
            j = t + off * step
            ok = 0 <= j < len(seq)
            frames.append(self._frame(s, j if ok else t))
            valid.append(ok)
        images = torch.stack(frames)
        images_aug = color_jitter(images, rng) if self.color_aug else images
        draw = rng.random()
        mask = torch.ones(1, self.height, self.width)
        if seq.mask is not None:
            mask = torch.from_numpy(seq.mask.astype(np.float32))[None]
        sample = {
            "images": images,
            "images_aug": images_aug,
            "offsets": torch.tensor(self.offsets),
            "loss_sources": torch.tensor([1, 2]),
            "lookup": torch.tensor([1] + list(range(3, 3 + self.num_lookup - 1))),
            "lookup_valid": torch.tensor([valid[1]] + valid[3:]),
            # ManyDepth: one draw decides, static camera below static_prob, zeroed cost volume in the next
            # zero_cv_prob (so each has its own probability; they never meet).
            "static": torch.tensor(bool(draw < self.static_prob)),
            "zero_cv": torch.tensor(bool(self.static_prob <= draw < self.static_prob + self.zero_cv_prob)),
            "K": torch.from_numpy(seq.K.astype(np.float32)),
            "mask": mask,
            "index": torch.tensor(i),
            "frame_step": torch.tensor(step),
        }
        if self.pose_prior:
            priors = [self._prior(s, t, t + self.offsets[f] * step) for f in (1, 2)]
            sample["pose_prior"] = torch.stack([p[0] for p in priors])
            sample["pose_prior_valid"] = torch.tensor([p[1] for p in priors])
            sample["pose_prior_points"] = torch.stack([p[2] for p in priors])
            sample["pose_prior_weights"] = torch.stack([p[3] for p in priors])
        if self.sparse_anchors is not None:
            anchor = self.sparse_anchors[s]
            if anchor is not None:
                xy, z, ok = anchor.depth_entries(t)
            else:  # present for every sample, so that batches mixing sequences collate
                xy, z, ok = (
                    torch.zeros(SPARSE_POINTS, 2),
                    torch.zeros(SPARSE_POINTS),
                    torch.zeros(SPARSE_POINTS, dtype=torch.bool),
                )
            sample["sparse_xy"], sample["sparse_depth"], sample["sparse_valid"] = xy, z, ok
        if self.ground_truth_poses:
            T = seq.world_from_camera
            rows = [
                torch.from_numpy(np.linalg.inv(T[t + self.offsets[f] * step]) @ T[t]).float()
                if T is not None
                else torch.eye(4)
                for f in (1, 2)
            ]
            sample["pose_gt"] = torch.stack(rows)
            sample["pose_gt_valid"] = torch.tensor([T is not None] * 2)
        # Always present, so that samples of sequences with and without depth collate into one batch.
        depth = np.zeros((self.height, self.width), np.float32)
        if seq.has_depth:
            depth = np.nan_to_num(seq.depth(t), nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
        sample["depth_gt"] = torch.from_numpy(depth)[None]
        sample["depth_gt_valid"] = sample["depth_gt"] > 0
        if self.num_keypoints:
            usable = mask[None]
            if self.specular_threshold > 0:  # no keypoint on or next to a highlight
                usable = usable * ~specular_mask(images[:1], self.specular_threshold)
            kp, kv = select_keypoints(images[:1], self.num_keypoints, seed=i, mask=usable)
            sample["keypoints_xy"], sample["keypoints_valid"] = kp[0], kv[0]
        return sample
