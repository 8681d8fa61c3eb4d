"""Test-time multi-frame inference: any number V of source frames, in batch or streaming mode.

- :func:`predict_batch`: the target and its V sources are given together: V + 1 feature extractions, V pose
  estimates (each source against the target), one cost volume over the V sources, one decoder pass.
- :class:`StreamingDepth`: frames arrive one at a time (video). Each frame's matching features and its
  camera pose (chained from consecutive relative poses) are cached, so a new frame costs one feature
  extraction, one pose estimate (previous -> new) and the cost-volume slices against the cached sources.

Both report per-part times (``features``, ``pose``, ``cost_volume``, ``encoder``, ``decoder``) measured with
forward hooks, so the numbers come from the real forward pass and not from a re-implementation of it.
"""

from __future__ import annotations

import collections
import time
from contextlib import contextmanager

import numpy as np
import torch
from torch import nn

from geometry.camera import inverse_se3, sweep_span
from geometry.two_view import relative_pose, with_translation_length
from learning.depth_net import feature_intrinsics

__all__ = [
    "LOOKUP_PARALLAX",
    "PartTimer",
    "SingleFrameModel",
    "StreamingDepth",
    "parse_lookup",
    "predict_batch",
]


class PartTimer:
    """Accumulates wall time of sub-modules' forward passes (hooks), keyed by part name."""

    def __init__(self, parts: dict[str, nn.Module], sync_cuda: bool = False):
        self.times: dict[str, float] = collections.defaultdict(float)
        self._start: dict[str, float] = {}
        self._handles = []
        self._sync = sync_cuda
        for name, module in parts.items():
            self._handles.append(module.register_forward_pre_hook(self._pre(name)))
            self._handles.append(module.register_forward_hook(self._post(name)))

    def _now(self) -> float:
        if self._sync:
            torch.cuda.synchronize()
        return time.perf_counter()

    def _pre(self, name):
        def hook(module, inputs):
            self._start[name] = self._now()

        return hook

    def _post(self, name):
        def hook(module, inputs, output):
            self.times[name] += self._now() - self._start.pop(name)

        return hook

    def reset(self) -> None:
        self.times.clear()

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles.clear()


class SingleFrameModel(nn.Module):
    """A single-frame depth network and its pose network (the AF-SfMLearner-style teacher) behind the
    student's inference interface, so streaming, reconstruction and evaluation run it as V = 1: ``forward``
    takes no lookup frames, ``pose_net`` chains the camera poses as the student's does."""

    def __init__(self, teacher: nn.Module):
        super().__init__()
        self.teacher = teacher
        self.pose_net = teacher.pose_net

    def timed_parts(self) -> dict[str, nn.Module]:
        return {
            "encoder": self.teacher.depth_encoder,
            "pose": self.pose_net,
            "decoder": self.teacher.depth_decoder,
        }

    def forward(self, target, sources=None, src_from_tgt=None, K=None, source_features=None, **_) -> dict:
        if sources is not None or src_from_tgt is not None or source_features is not None:
            raise ValueError("a single-frame model takes no lookup frames (V = 1)")
        return {"depth": self.teacher.predict_depth(target), "matching_features": None}


@contextmanager
def timed(model, device: torch.device):
    timer = PartTimer(model.timed_parts(), sync_cuda=device.type == "cuda")
    try:
        yield timer
    finally:
        timer.remove()


def _finish_times(timer: PartTimer, total: float) -> dict[str, float]:
    t = dict(timer.times)
    t.setdefault("cost_volume", 0.0)
    # What the hooks did not see (the student's reduce conv and layer2-4, glue) counts as the encoder.
    t["encoder"] = t.get("encoder", 0.0) + max(0.0, total - sum(t.values()))
    t["total"] = total
    return t


@torch.no_grad()
def predict_batch(
    model,
    target: torch.Tensor,
    sources: torch.Tensor | None,
    K: torch.Tensor,
    source_offsets: list[int] | None = None,
) -> dict:
    """Depth of ``target`` ``B,3,H,W`` from V sources ``B,V,3,H,W`` (None: single-frame, zero cost volume).

    ``source_offsets``: the frame offset of each source (negative = earlier; default -1, -2, ...), which
    orders each pair for the pose network. Returns ``depth`` ``B,1,H,W``, ``src_from_tgt`` ``B,V,4,4`` and
    ``times`` (seconds per part).
    """
    device = target.device
    with timed(model, device) as timer:
        t0 = time.perf_counter()
        src_from_tgt = None
        if sources is not None and sources.shape[1] > 0:
            V = sources.shape[1]
            offsets = source_offsets or [-(i + 1) for i in range(V)]
            src_from_tgt = torch.stack(
                [
                    model.pose_net.src_from_tgt(target, sources[:, i], src_is_later=offsets[i] > 0)
                    for i in range(V)
                ],
                1,
            )
        else:
            sources = None
        out = model(target, sources, src_from_tgt, K)
        if device.type == "cuda":
            torch.cuda.synchronize()
        times = _finish_times(timer, time.perf_counter() - t0)
    return {"depth": out["depth"], "src_from_tgt": src_from_tgt, "times": times, "outputs": out}


LOOKUP_PARALLAX = "parallax"
MIN_SWEEP_PX = 2.0  # the sweep span (feature pixels) a lookup frame should give; see docs/multi_frame.md
LOOKUP_BUFFER = 8  # recent frames that the parallax selection chooses from


def parse_lookup(text: str | int) -> int | str:
    """``"parallax"`` or a frame step ``k >= 1`` (given as an int or its text)."""
    if text == LOOKUP_PARALLAX:
        return LOOKUP_PARALLAX
    try:
        step = int(text)
    except (TypeError, ValueError):
        step = 0
    if step < 1:
        raise ValueError(f"lookup must be {LOOKUP_PARALLAX!r} or a frame step >= 1, got {text!r}")
    return step


class StreamingDepth:
    """Depth and camera poses of a video, one frame at a time, with cached lookup frames.

    Args: model (``MultiFrameDepthModel`` in eval mode, or a single-frame model with ``num_sources=0``); K
    ``1,3,3`` at the frames' size; num_sources: V - 1 lookup frames; lookup: which earlier frames they are:

    - a frame step k: frames t - k, t - 2k, ... (1: the previous frames, as the paper); before they exist,
      those that do, else the earliest cached frame;
    - ``"parallax"``: of the last ``buffer`` frames (default: 8, or V - 1 if more), the newest whose plane sweep moves a pixel's match by at
      least ``min_sweep_px`` feature pixels between the near and far planes of the learned depth range
      (:func:`geometry.camera.sweep_span` with the chained poses), as keyframe-based SLAM picks frames by
      baseline; where fewer reach it, those with the widest sweep. Pauses then do not starve the cost volume.

    A student trained with ``cost_volume_poses = "two_view"`` (its settings say so) gets, for each chosen
    lookup frame, the classical two-view rotation and direction (:func:`geometry.two_view.relative_pose` on the
    two frames, inside ``mask`` ``H,W`` when given) with the chained pose's translation length, where that
    estimate passes its checks, as in its training; the chained pose elsewhere.

    ``push(frame)`` returns ``depth`` ``1,1,H,W``, ``world_from_camera`` ``4,4`` (the first frame is the
    world; later ones chain the pose network's consecutive relative poses), ``sources_used``,
    ``source_ages`` (frames back, newest first), ``sweep_px`` (their sweep spans), ``two_view_sources`` (how
    many of them took the classical pose) and ``times``.
    """

    def __init__(
        self,
        model,
        K: torch.Tensor,
        num_sources: int = 2,
        lookup: int | str = 1,
        min_sweep_px: float = MIN_SWEEP_PX,
        buffer: int | None = None,
        mask: np.ndarray | torch.Tensor | None = None,
    ):
        if num_sources < 0:
            raise ValueError(f"num_sources must be >= 0, got {num_sources}")
        self.lookup = parse_lookup(lookup)
        buffer = max(LOOKUP_BUFFER, num_sources) if buffer is None else buffer
        if self.lookup == LOOKUP_PARALLAX and buffer < num_sources:
            raise ValueError(f"buffer ({buffer}) must hold at least num_sources ({num_sources}) frames")
        self.model = model
        self.K = K
        self.num_sources = num_sources
        self.min_sweep_px = float(min_sweep_px)
        settings = getattr(model, "settings", None)
        self.two_view = num_sources > 0 and getattr(settings, "cost_volume_poses", "posenet") == "two_view"
        self.mask = None if mask is None else np.asarray(torch.as_tensor(mask).cpu()) > 0.5
        self.K_np = K[0].detach().cpu().double().numpy()
        size = buffer if self.lookup == LOOKUP_PARALLAX else num_sources * self.lookup
        self.cache: collections.deque = collections.deque(maxlen=max(1, size))
        self.images: collections.deque = collections.deque(maxlen=max(1, size))  # frames, for two_view
        self.prev_image: torch.Tensor | None = None
        self.world_from_prev: torch.Tensor | None = None
        self.count = 0

    def _spans(self, src_from_tgt: torch.Tensor) -> list[float]:
        """Sweep spans (matching-feature pixels) of cached frames at poses ``N,1,4,4`` from the current one."""
        r = self.model.depth_net.cost_volume.depth_range
        K_feat = feature_intrinsics(self.K, self.model.depth_net.matching_stride)[0]
        hw = self.cache[0][0].shape[-2:]
        return sweep_span(K_feat, src_from_tgt, float(r.d_min), float(r.d_max), hw, 2).tolist()

    def _two_view(self, poses: list[torch.Tensor], images: list[np.ndarray], image: np.ndarray) -> int:
        """Put the classical rotation and direction (``image`` -> each cached image) into ``poses``
        (``1,4,4`` src_from_tgt, in place) where the estimate is trusted; returns how many."""
        count = 0
        for k, (pose, source) in enumerate(zip(poses, images, strict=True)):
            est = relative_pose(image, source, self.K_np, mask=self.mask)
            if est.ok:
                classical = torch.as_tensor(est.b_from_a, dtype=pose.dtype, device=pose.device)[None]
                poses[k] = with_translation_length(classical, pose[:, :3, 3].norm(dim=-1))
                count += 1
        return count

    def _sources(self, world_from_cam: torch.Tensor) -> tuple[list, list, list[int], list[float]]:
        """The chosen cached features and their ``1,4,4`` src_from_tgt poses, newest first, their ages and
        sweep spans (computed for every cached frame only when the choice needs them)."""
        n = len(self.cache)
        if n == 0 or self.num_sources == 0:
            return [], [], [], []
        if self.lookup == LOOKUP_PARALLAX:
            poses = [inverse_se3(c[1]) @ world_from_cam for c in self.cache]
            spans = self._spans(torch.stack(poses))
            newest_first = list(range(n - 1, -1, -1))
            picked = [i for i in newest_first if spans[i] >= self.min_sweep_px][: self.num_sources]
            rest = sorted((i for i in newest_first if i not in picked), key=lambda i: -spans[i])
            picked = sorted(picked + rest[: self.num_sources - len(picked)], reverse=True)
            poses, spans = [poses[i] for i in picked], [spans[i] for i in picked]
        else:
            step = self.lookup
            picked = [n - i * step for i in range(1, self.num_sources + 1) if i * step <= n] or [0]
            poses = [inverse_se3(self.cache[i][1]) @ world_from_cam for i in picked]
            spans = self._spans(torch.stack(poses))
        feats = [self.cache[i][0] for i in picked]
        return feats, poses, [n - i for i in picked], spans

    @torch.no_grad()
    def push(self, frame: torch.Tensor) -> dict:
        """frame ``1,3,H,W`` in [0, 1] -> dict (see the class docstring)."""
        device = frame.device
        with timed(self.model, device) as timer:
            t0 = time.perf_counter()
            if self.prev_image is None:
                world_from_cam = torch.eye(4, dtype=frame.dtype, device=device)[None]
            else:
                # One pose estimate per frame: earlier (previous frame) -> later (this frame).
                cur_from_prev = self.model.pose_net(self.prev_image, frame)
                world_from_cam = self.world_from_prev @ inverse_se3(cur_from_prev)
            sources, poses, ages, spans = self._sources(world_from_cam)
            image = frame[0].permute(1, 2, 0).cpu().numpy() if self.two_view else None
            two_view = 0
            if sources and self.two_view:
                cached = [self.images[len(self.cache) - a] for a in ages]
                two_view = self._two_view(poses, cached, image)
            if sources:
                feats = torch.stack(sources, 1)  # 1,V,C,h,w
                src_from_tgt = torch.stack(poses, 1)  # 1,V,4,4
                out = self.model(frame, None, src_from_tgt, self.K, source_features=feats)
            else:
                out = self.model(frame, None, None, self.K)
            if device.type == "cuda":
                torch.cuda.synchronize()
            times = _finish_times(timer, time.perf_counter() - t0)
        if self.num_sources > 0:
            # The target's matching features were computed by the forward pass itself: cache them.
            self.cache.append((out["matching_features"], world_from_cam))
            if self.two_view:
                self.images.append(image)
        self.prev_image, self.world_from_prev = frame, world_from_cam
        self.count += 1
        return {
            "depth": out["depth"],
            "world_from_camera": world_from_cam[0],
            "sources_used": len(sources),
            "source_ages": ages,
            "sweep_px": spans,
            "two_view_sources": two_view,
            "times": times,
            "outputs": out,
        }
