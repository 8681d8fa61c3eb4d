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

import torch
from torch import nn

from geometry.camera import inverse_se3

__all__ = ["PartTimer", "predict_batch", "StreamingDepth"]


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


def _parts(model) -> dict[str, nn.Module]:
    dn = model.depth_net
    return {
        "features": dn.feature_extractor,
        "pose": model.pose_net,
        "cost_volume": dn.cost_volume,
        "decoder": dn.decoder,
    }


@contextmanager
def timed(model, device: torch.device):
    timer = PartTimer(_parts(model), sync_cuda=device.type == "cuda")
    try:
        yield timer
    finally:
        timer.remove()


def _finish_times(timer: PartTimer, total: float) -> dict[str, float]:
    t = dict(timer.times)
    t.setdefault("cost_volume", 0.0)
    # What the hooks did not see: reduce conv + layer2-4 (the encoder) and glue.
    t["encoder"] = max(0.0, total - sum(t.values()))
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


class StreamingDepth:
    """Depth and camera poses of a video, one frame at a time, with V cached source frames.

    Args: model (``MultiFrameDepthModel`` in eval mode); K ``1,3,3`` at the frames' size; num_sources V.
    ``push(frame)`` returns ``depth`` ``1,1,H,W``, ``world_from_camera`` ``4,4`` (the first frame is the
    world; later ones chain the pose network's consecutive relative poses), ``sources_used`` and ``times``.
    """

    def __init__(self, model, K: torch.Tensor, num_sources: int = 2):
        if num_sources < 0:
            raise ValueError(f"num_sources must be >= 0, got {num_sources}")
        self.model = model
        self.K = K
        self.num_sources = num_sources
        self.cache: collections.deque = collections.deque(maxlen=max(1, num_sources))
        self.prev_image: torch.Tensor | None = None
        self.world_from_prev: torch.Tensor | None = None
        self.count = 0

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
            sources_used = len(self.cache) if self.num_sources > 0 else 0
            if sources_used:
                feats = torch.stack([c[0] for c in self.cache], 1)  # 1,V,64,h,w (newest last)
                src_from_tgt = torch.stack([inverse_se3(c[1]) @ world_from_cam for c in self.cache], 1)
                out = self.model(frame, None, src_from_tgt, self.K, source_features=feats)
            else:
                out = self.model(frame, None, None, self.K)
            if device.type == "cuda":
                torch.cuda.synchronize()
            times = _finish_times(timer, time.perf_counter() - t0)
        # The target's matching features were computed by the forward pass itself: cache them.
        self.cache.append((out["features"][1], world_from_cam))
        self.prev_image, self.world_from_prev = frame, world_from_cam
        self.count += 1
        return {
            "depth": out["depth"],
            "world_from_camera": world_from_cam[0],
            "sources_used": sources_used,
            "times": times,
            "outputs": out,
        }
