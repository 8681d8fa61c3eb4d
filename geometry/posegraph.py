"""Pose-graph refinement of a camera trajectory with gtsam (Pose3, robust between factors, LM).

Edges are relative poses between frames: consecutive pairs (t, t+1) from the pose network, and skip pairs
such as (t, t+2) and (t, t+4) that close small loops and so reduce the drift of chained odometry.

Direction: the edge ``(i, j)`` carries ``i_from_j``, the transform that maps points in camera j into camera
i; with world_from_camera poses T it is ``inv(T_i) @ T_j`` (the pose of camera j seen from camera i). That
is gtsam's ``BetweenFactorPose3(i, j, measured)`` convention. A network that predicts ``src_from_tgt`` with
target t and source t+1 gives edge ``(t+1, t)``; pass it as such or invert it to ``(t, t+1)``.
"""

from __future__ import annotations

import heapq
import logging
from collections.abc import Mapping

import gtsam
import numpy as np

__all__ = ["relative_poses", "initial_from_edges", "build_pose_graph", "refine_pose_graph"]

logger = logging.getLogger(__name__)

Edge = tuple[int, int]


def _nearest_rigid(T: np.ndarray) -> np.ndarray:
    """The closest rigid transform (SVD-orthonormalised rotation): gtsam expects exact rotations."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"a pose must be a finite 4x4 matrix, got shape {T.shape}")
    U, _, Vt = np.linalg.svd(T[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    out = np.eye(4)
    out[:3, :3] = U @ D @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def relative_poses(
    world_from_camera: np.ndarray, deltas: tuple[int, ...] = (1, 2, 4)
) -> dict[Edge, np.ndarray]:
    """Edges ``{(t, t + d): t_from_(t+d)}`` of a trajectory ``N,4,4`` for each d in ``deltas``."""
    T = np.asarray(world_from_camera, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"world_from_camera must be N,4,4, got {T.shape}")
    edges = {}
    for d in deltas:
        for t in range(len(T) - d):
            edges[(t, t + d)] = np.linalg.inv(T[t]) @ T[t + d]
    return edges


def _check_edges(edges: Mapping[Edge, np.ndarray], num_frames: int) -> None:
    for i, j in edges:
        if not (0 <= i < num_frames and 0 <= j < num_frames) or i == j:
            raise ValueError(f"edge ({i}, {j}) does not join two different frames of 0..{num_frames - 1}")


def initial_from_edges(
    edges: Mapping[Edge, np.ndarray],
    num_frames: int,
    first_pose: np.ndarray | None = None,
    weights: Mapping[Edge, float] | None = None,
) -> np.ndarray:
    """Initial world_from_camera ``N,4,4`` by chaining edges outward from frame 0 (``first_pose`` or I).

    Each frame is reached along the cheapest path (Dijkstra), an edge costing ``gap^2 / weight``: short
    edges are preferred, so a chain of (t, t+1) gives plain dead reckoning and one bad skip edge cannot
    place a frame by itself. Raises ValueError when some frame is not connected to frame 0.
    """
    _check_edges(edges, num_frames)
    weights = weights or {}
    adjacency: dict[int, list[tuple[int, float, np.ndarray]]] = {k: [] for k in range(num_frames)}
    for (i, j), i_from_j in edges.items():
        i_from_j = np.asarray(i_from_j, dtype=np.float64)
        cost = (j - i) ** 2 / max(float(weights.get((i, j), 1.0)), 1e-12)
        adjacency[i].append((j, cost, i_from_j))
        adjacency[j].append((i, cost, np.linalg.inv(i_from_j)))
    poses = np.full((num_frames, 4, 4), np.nan)
    start = np.eye(4) if first_pose is None else _nearest_rigid(first_pose)
    best = {0: 0.0}
    heap: list[tuple[float, int, int, int]] = [(0.0, 0, -1, -1)]  # (cost, frame, parent, edge index)
    done = set()
    while heap:
        cost, k, parent, e = heapq.heappop(heap)
        if k in done:
            continue
        done.add(k)
        poses[k] = start if parent < 0 else poses[parent] @ adjacency[parent][e][2]
        for e_next, (j, c, _) in enumerate(adjacency[k]):
            if j not in done and cost + c < best.get(j, np.inf):
                best[j] = cost + c
                heapq.heappush(heap, (cost + c, j, k, e_next))
    missing = np.flatnonzero(np.isnan(poses[:, 0, 0]))
    if len(missing):
        raise ValueError(f"frames {missing.tolist()[:10]} are not connected to frame 0 by any edge")
    return poses


def build_pose_graph(
    edges: Mapping[Edge, np.ndarray],
    initial: np.ndarray,
    weights: Mapping[Edge, float] | None = None,
    rot_sigma: float = 0.01,
    trans_sigma: float | None = None,
    huber_k: float = 1.345,
    prior_sigma: float = 1e-6,
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The factor graph and initial values for ``refine_pose_graph`` (see there for the arguments)."""
    initial = np.asarray(initial, dtype=np.float64)
    if initial.ndim != 3 or initial.shape[1:] != (4, 4):
        raise ValueError(f"initial must be N,4,4 world_from_camera, got {initial.shape}")
    n = len(initial)
    _check_edges(edges, n)
    if trans_sigma is None:
        # Monocular translations have an arbitrary scale: tie the noise to the typical measured step.
        steps = [np.linalg.norm(np.asarray(T)[:3, 3]) for (i, j), T in edges.items() if abs(j - i) == 1]
        steps = steps or [np.linalg.norm(np.asarray(T)[:3, 3]) / abs(j - i) for (i, j), T in edges.items()]
        # Camera pauses give exactly-zero steps; they must not shrink the noise to nothing.
        moving = [x for x in steps if x > 1e-12]
        trans_sigma = 0.1 * float(np.median(moving)) if moving else 1.0
    weights = weights or {}
    huber = gtsam.noiseModel.mEstimator.Huber.Create(huber_k)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(n):
        values.insert(k, gtsam.Pose3(_nearest_rigid(initial[k])))
    # gtsam's Pose3 tangent is (rotation, translation).
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, prior_sigma))
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(_nearest_rigid(initial[0])), prior))
    for (i, j), i_from_j in edges.items():
        w = float(weights.get((i, j), 1.0))
        if not w > 0:
            raise ValueError(f"edge ({i}, {j}) has weight {w}; weights must be positive")
        sigmas = np.array([rot_sigma] * 3 + [trans_sigma] * 3) / np.sqrt(w)
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Diagonal.Sigmas(sigmas))
        graph.add(gtsam.BetweenFactorPose3(i, j, gtsam.Pose3(_nearest_rigid(i_from_j)), noise))
    return graph, values


def refine_pose_graph(
    edges: Mapping[Edge, np.ndarray],
    initial: np.ndarray | None = None,
    num_frames: int | None = None,
    weights: Mapping[Edge, float] | None = None,
    rot_sigma: float = 0.01,
    trans_sigma: float | None = None,
    huber_k: float = 1.345,
    prior_sigma: float = 1e-6,
    max_iterations: int = 100,
) -> np.ndarray:
    """Refine a trajectory from relative-pose edges; returns world_from_camera ``N,4,4``.

    edges: ``{(i, j): i_from_j}`` 4x4 (see the module docstring for the direction); weights: optional
    ``{(i, j): w}``, w > 0 (sigmas are divided by sqrt(w); default 1). initial: ``N,4,4`` starting poses;
    None chains the edges from the identity (``initial_from_edges``, needs ``num_frames``). The first pose is
    held at its initial value by a tight prior (``prior_sigma``). Noise per edge: ``rot_sigma`` radians and
    ``trans_sigma`` in the edges' unit (None: 0.1 x the median consecutive step), under a Huber loss with
    threshold ``huber_k`` whitened units so that wrong edges lose influence. Levenberg-Marquardt.
    """
    if initial is None:
        if num_frames is None:
            num_frames = 1 + max(max(i, j) for i, j in edges)
        initial = initial_from_edges(edges, num_frames, weights=weights)
    graph, values = build_pose_graph(edges, initial, weights, rot_sigma, trans_sigma, huber_k, prior_sigma)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    logger.info(
        "pose graph: %d poses, %d factors, error %.4g -> %.4g in %d iterations",
        len(initial),
        graph.size(),
        graph.error(values),
        graph.error(result),
        optimizer.iterations(),
    )
    return np.stack([result.atPose3(k).matrix() for k in range(len(initial))])
