"""Frame-by-frame depth and poses of a sequence (streaming, V cached source frames), the pose-graph edges
they give, and their refinement.

The camera poses chain the PoseNet's consecutive relative poses; the refinement (``refine_trajectory``) is a
gtsam Pose3 graph that adds skip edges (t, t+2) and (t, t+4), estimated by the PoseNet directly on those
frame pairs, under a Huber loss, optimised with Levenberg-Marquardt (``geometry.posegraph``).
"""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Iterator

import numpy as np
import torch

from geometry.camera import inverse_se3
from geometry.posegraph import refine_pose_graph
from hybrid.reconstruction.frames import FramePlan
from learning.inference import StreamingDepth

__all__ = ["SKIP_DELTAS", "SequenceInference", "run_inference", "refine_trajectory"]

SKIP_DELTAS = (2, 4)


def _to_tensor(image: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float().div(255.0).to(device)


class SequenceInference:
    """Frame-by-frame depth and poses with V cached sources, plus the pose-graph edges.

    ``push(image)`` takes an RGB uint8 frame at the network's input size and returns ``depth`` (float32
    ``h,w``), ``world_from_camera`` (4x4, chained; frame 0 is the world), ``sources_used``, ``source_ages``
    and ``sweep_px`` (which lookup frames, ``lookup`` as ``learning.inference.StreamingDepth``) and ``times``
    (seconds per part). ``edges`` collects ``{(i, j): i_from_j}``: the consecutive ones from the chain and,
    for each d in ``skip_deltas``, (t - d, t) from the PoseNet on that frame pair.
    """

    def __init__(
        self,
        model,
        K_net: np.ndarray,
        num_sources: int,
        device: torch.device | str = "cpu",
        skip_deltas: tuple[int, ...] = SKIP_DELTAS,
        lookup: int | str = 1,
        mask: np.ndarray | None = None,
    ):
        self.device = torch.device(device)
        self.model = model
        K = torch.as_tensor(np.asarray(K_net), dtype=torch.float32, device=self.device)[None]
        self.stream = StreamingDepth(model, K, num_sources=num_sources, lookup=lookup, mask=mask)
        self.skip_deltas = tuple(int(d) for d in skip_deltas)
        self.recent: deque = deque(maxlen=max(self.skip_deltas, default=0) or 1)
        self.poses: list[np.ndarray] = []
        self.edges: dict[tuple[int, int], np.ndarray] = {}
        self.times: dict[str, float] = {}
        self.source_ages: list[list[int]] = []  # per frame: how many frames back its lookup frames are
        self.sweep_px: list[list[float]] = []  # per frame: their sweep spans (feature pixels)

    @torch.no_grad()
    def push(self, image: np.ndarray) -> dict:
        frame = _to_tensor(image, self.device)
        out = self.stream.push(frame)
        t = len(self.poses)
        T = out["world_from_camera"].double().cpu().numpy()
        if t > 0:
            self.edges[(t - 1, t)] = np.linalg.inv(self.poses[-1]) @ T
        times = dict(out["times"])
        t0 = time.perf_counter()
        for d in self.skip_deltas:
            if t - d >= 0:
                # PoseNet(earlier, later) -> later_from_earlier; the edge (t - d, t) carries (t - d)_from_t.
                later_from_earlier = self.model.pose_net(self.recent[-d], frame)
                self.edges[(t - d, t)] = inverse_se3(later_from_earlier)[0].double().cpu().numpy()
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        times["skip_pose"] = time.perf_counter() - t0
        for k, v in times.items():
            self.times[k] = self.times.get(k, 0.0) + float(v)
        if self.skip_deltas:
            self.recent.append(frame)
        self.poses.append(T)
        self.source_ages.append(out["source_ages"])
        self.sweep_px.append(out["sweep_px"])
        return {
            "depth": out["depth"][0, 0].float().cpu().numpy(),
            "world_from_camera": T,
            "sources_used": out["sources_used"],
            "source_ages": out["source_ages"],
            "sweep_px": out["sweep_px"],
            "times": times,
        }


def run_inference(
    model,
    plan: FramePlan,
    num_sources: int,
    device: torch.device | str = "cpu",
    skip_deltas: tuple[int, ...] = SKIP_DELTAS,
    progress: bool = True,
    desc: str = "depth",
    lookup: int | str = 1,
) -> Iterator[tuple[int, dict]]:
    """Yield ``(i, result)`` per frame, where result is ``SequenceInference.push``'s dict plus ``depth_full``
    (float32 at the input resolution). The ``SequenceInference`` is the generator's ``inference`` attribute
    after the first frame; see ``reconstruct`` for the usage. Close the generator (``contextlib.closing``)
    when leaving early, so that its progress bar ends its line at once."""
    from tqdm import tqdm

    inference = SequenceInference(
        model, plan.K_net, num_sources, device, skip_deltas, lookup, plan.net_sequence.mask
    )
    n = len(plan.net_sequence)
    with tqdm(
        range(n), desc=desc, unit="frame", disable=not progress, file=sys.stderr, mininterval=0.5
    ) as bar:
        for i in bar:
            result = inference.push(plan.network_image(i))
            result["depth_full"] = plan.depth_to_full(result["depth"])
            result["inference"] = inference
            yield i, result


def refine_trajectory(edges: dict, initial: np.ndarray) -> np.ndarray:
    """Pose-graph refinement of ``initial`` ``N,4,4`` from relative-pose ``edges`` (gtsam, Huber, LM).

    An edge spanning d frames gets weight 1/d (sigmas x sqrt(d)): its translation is about d times longer
    and so is the network's error on it, as for a chain of d consecutive estimates. On noisy synthetic
    odometry this lowers the refined ATE by about a tenth more than equal weights.
    """
    if len(initial) < 3:
        return np.array(initial, copy=True)
    weights = {(i, j): 1.0 / abs(j - i) for i, j in edges}
    return refine_pose_graph(edges, initial, weights=weights)
