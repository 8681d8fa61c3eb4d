"""Camera poses from the network's depth maps instead of its PoseNet (``hybrid.reconstruct --poses depth``).

Each step t -> t+1 is ``geometry.two_view.depth_relative_pose``: PnP on DIS flow, frame t's depth map giving
the 3-D points, at a working size of ``ODOMETRY_WIDTH`` pixels across (the full frames resized, the
field-of-view mask eroded so the flow at its rim is left out). The steps chain into a trajectory in frame 0's depth
unit: each next depth map is brought to the chain's scale by the median ratio at the step's inliers. Where PnP fails (too few inliers: a pause, a blur, a featureless frame) the PoseNet's step is kept
and counted.
Skip edges (t -> t + 2, t + 4 by the same PnP) then join the steps in a gtsam pose graph, each edge weighted
by its inliers (docs/trajectory.md).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import cv2
import numpy as np

from geometry.camera import resize_intrinsics
from geometry.posegraph import refine_pose_graph
from geometry.two_view import depth_relative_pose
from hybrid.data.sequence import Sequence
from hybrid.reconstruction.streaming import SKIP_DELTAS

__all__ = ["ODOMETRY_WIDTH", "POSE_SOURCES", "depth_odometry"]

ODOMETRY_WIDTH = 640
POSE_SOURCES = ("network", "depth")


def depth_odometry(
    seq: Sequence,
    depth_of: Callable[[int], np.ndarray],
    K_full: np.ndarray,
    mask: np.ndarray | None,
    network_world_from_camera: np.ndarray,
    width: int = ODOMETRY_WIDTH,
    skip_deltas: tuple[int, ...] = SKIP_DELTAS,
) -> tuple[np.ndarray, dict]:
    """World-from-camera ``N,4,4`` poses of ``seq`` (full frames, intrinsics ``K_full``, field of view ``mask``
    or None) chained from PnP steps on the depth maps ``depth_of(i)`` (``H,W`` of the full frames, 0 = none);
    ``network_world_from_camera`` ``N,4,4`` supplies the steps where PnP fails. With ``skip_deltas`` (default
    2 and 4, as ``--refine``), PnP also joins each frame t to t + d (frame t's depth at the chain's scale),
    and the gtsam pose graph refines the chain over all the edges, each weighted by 1/d times its inliers
    over the steps' median. ``skip_deltas=()`` gives the plain chain. Returns (poses, stats)."""
    n = len(seq)
    H, W = seq.size
    w = min(width, W)
    h = max(8, round(H * w / W))
    K = resize_intrinsics(np.asarray(K_full, float), (H, W), (h, w))
    small_mask = None
    if mask is not None:
        small_mask = cv2.resize(np.asarray(mask, np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
        small_mask = cv2.erode(small_mask, np.ones((9, 9), np.uint8)) > 0

    def frame(i: int) -> np.ndarray:
        return cv2.resize(seq.image(i), (w, h), interpolation=cv2.INTER_AREA)

    def depth(i: int) -> np.ndarray:
        return cv2.resize(np.asarray(depth_of(i), np.float32), (w, h), interpolation=cv2.INTER_NEAREST)

    poses = [np.asarray(network_world_from_camera[0], float)]
    fallbacks, inliers, scales = [], [], [1.0]
    edges: dict = {}
    edge_inliers: dict = {}
    # the last few frames at the working size, with their depth at the chain's scale, for the skip edges
    recent: deque = deque(maxlen=max(skip_deltas, default=1) + 1)
    recent.append((frame(0), depth(0)))
    for i in range(n - 1):
        image_b, depth_b = frame(i + 1), depth(i + 1)
        image_a, depth_a = recent[-1]
        # frame a's depth at the chain's scale, so each step's translation is in one unit (a depth network's
        # scale wanders from frame to frame)
        step = depth_relative_pose(image_a, image_b, depth_a, K, small_mask, depth_b=depth_b)
        b_from_a = step.b_from_a
        if not step.ok:  # the network's own step, at the chain's scale
            b_from_a = np.linalg.inv(network_world_from_camera[i + 1]) @ network_world_from_camera[i]
            b_from_a[:3, 3] *= scales[-1]
            fallbacks.append(i)
        scales.append(step.scale_b if step.ok else scales[-1])  # b's map to the chain's unit
        inliers.append(step.inliers)
        poses.append(poses[-1] @ np.linalg.inv(b_from_a))
        edges[(i, i + 1)] = np.linalg.inv(b_from_a)
        edge_inliers[(i, i + 1)] = step.inliers if step.ok else 0
        for d in skip_deltas:  # t + 1 - d -> t + 1, from the older frame's depth
            if d <= len(recent):
                image_s, depth_s = recent[-d]
                skip = depth_relative_pose(image_s, image_b, depth_s, K, small_mask)
                if skip.ok:
                    edges[(i + 1 - d, i + 1)] = np.linalg.inv(skip.b_from_a)
                    edge_inliers[(i + 1 - d, i + 1)] = skip.inliers
        recent.append((image_b, depth_b * scales[-1]))
    chained = np.stack(poses)
    skips = len(edges) - (n - 1)
    world_from_camera = chained
    if skips:
        # an edge spanning d frames weighs 1/d (as --refine), times its PnP inliers over the steps' median: a
        # long edge across a blur or a turn, with few inliers, pulls less than a well-supported step
        ok_counts = [c for (a, b), c in edge_inliers.items() if b - a == 1 and c > 0]
        med = float(np.median(ok_counts)) if ok_counts else 1.0
        weights = {k: max(c, 0.1 * med) / med / (k[1] - k[0]) for k, c in edge_inliers.items()}
        world_from_camera = refine_pose_graph(edges, chained, weights=weights)
    stats = {
        "source": "depth",
        "width": w,
        "steps": n - 1,
        "network_steps": fallbacks,
        "median_inliers": float(np.median(inliers)) if inliers else 0.0,
        "depth_scales": [float(x) for x in scales],  # each depth map's factor to the chain's unit
        "skip_deltas": list(skip_deltas),
        "skip_edges": skips,
    }
    return world_from_camera, stats
