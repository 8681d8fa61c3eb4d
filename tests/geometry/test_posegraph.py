"""Pose-graph refinement: exact edges give the exact trajectory; skip edges cut odometry drift."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geometry.posegraph import initial_from_edges, refine_pose_graph, relative_poses
from geometry.trajectory import absolute_trajectory_error


def trajectory(n: int, rng: np.random.Generator) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.03, (n, 3)), 0)).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal([0, 0, 2.0], 0.3, (n, 3)), 0)
    return T


def perturb(edges: dict, rng: np.random.Generator, rot_sigma: float, trans_sigma: float) -> dict:
    out = {}
    for key, T in edges.items():
        noise = np.eye(4)
        noise[:3, :3] = Rotation.from_rotvec(rng.normal(0, rot_sigma, 3)).as_matrix()
        noise[:3, 3] = rng.normal(0, trans_sigma, 3)
        out[key] = T @ noise
    return out


def test_edge_direction_is_i_from_j():
    step = np.eye(4)
    step[:3, 3] = [1.0, 0.0, 0.0]  # camera 1 sits at x = +1 in camera 0
    poses = refine_pose_graph({(0, 1): step}, num_frames=2)
    assert np.allclose(poses[1, :3, 3], [1.0, 0.0, 0.0])
    assert np.allclose(relative_poses(poses, (1,))[(0, 1)], step)


def test_exact_edges_give_back_the_exact_trajectory():
    rng = np.random.default_rng(0)
    gt = trajectory(25, rng)
    edges = relative_poses(gt, (1, 2, 4))
    # from dead reckoning (exact already) and from a perturbed start
    assert np.allclose(refine_pose_graph(edges, initial_from_edges(edges, 25, gt[0])), gt, atol=1e-6)
    start = gt.copy()
    start[1:, :3, 3] += rng.normal(0, 0.5, (24, 3))
    refined = refine_pose_graph(edges, start)
    assert np.allclose(refined, gt, atol=1e-5)


def test_skip_edges_reduce_drift_against_ground_truth():
    before, after = [], []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        gt = trajectory(40, rng)
        edges = perturb(relative_poses(gt, (1, 2, 4)), rng, 0.01, 0.1)  # independent noise per edge
        odometry = {k: v for k, v in edges.items() if k[1] - k[0] == 1}
        dead_reckoning = initial_from_edges(odometry, 40, gt[0])
        refined = refine_pose_graph(edges, dead_reckoning, rot_sigma=0.01, trans_sigma=0.1)
        assert np.allclose(refined[0], gt[0], atol=1e-5)  # the prior holds the first pose
        before.append(absolute_trajectory_error(dead_reckoning, gt, align="none")["rmse"])
        after.append(absolute_trajectory_error(refined, gt, align="none")["rmse"])
    assert np.mean(after) < 0.5 * np.mean(before), (before, after)
    # the default noise (trans_sigma from the median step) also helps
    default = refine_pose_graph(edges, dead_reckoning)
    assert absolute_trajectory_error(default, gt, align="none")["rmse"] < before[-1]


def test_huber_loss_resists_gross_outlier_edges():
    rng = np.random.default_rng(0)
    gt = trajectory(20, rng)
    edges = perturb(relative_poses(gt, (1, 2, 4)), rng, 0.005, 0.05)
    for key in [(3, 7), (10, 12)]:  # two skip edges 10 mm off: 200 sigmas
        edges[key] = edges[key].copy()
        edges[key][:3, 3] += [10.0, 0.0, 0.0]
    start = initial_from_edges(edges, 20, gt[0])
    robust = refine_pose_graph(edges, start, rot_sigma=0.005, trans_sigma=0.05)
    plain = refine_pose_graph(edges, start, rot_sigma=0.005, trans_sigma=0.05, huber_k=1e9)  # least squares
    robust_ate = absolute_trajectory_error(robust, gt, align="none")["rmse"]
    plain_ate = absolute_trajectory_error(plain, gt, align="none")["rmse"]
    assert robust_ate < 0.3 < 1.0 < plain_ate


def test_weights_decide_between_conflicting_edges():
    rng = np.random.default_rng(1)
    gt = trajectory(3, rng)
    edges = relative_poses(gt, (1, 2))
    wrong = edges[(0, 2)].copy()
    wrong[:3, 3] += [5.0, 0.0, 0.0]  # a gross error on the skip edge
    edges[(0, 2)] = wrong

    def err(poses):  # position of frame 2 seen from frame 0 (chaining from the identity moves the world)
        return np.linalg.norm(
            (np.linalg.inv(poses[0]) @ poses[2])[:3, 3] - (np.linalg.inv(gt[0]) @ gt[2])[:3, 3]
        )

    assert err(initial_from_edges(edges, 3)) < 1e-9  # the start chains (0,1), (1,2), not the bad skip edge
    down = refine_pose_graph(edges, num_frames=3, weights={(0, 2): 1e-6}, trans_sigma=0.1)
    up = refine_pose_graph(edges, num_frames=3, weights={(0, 1): 1e-6, (1, 2): 1e-6}, trans_sigma=0.1)
    assert err(down) < 0.05  # the consecutive edges win
    assert err(up) > 4.0  # the skip edge wins
    with pytest.raises(ValueError, match="weight"):
        refine_pose_graph(edges, num_frames=3, weights={(0, 2): 0.0})


def test_disconnected_frames_are_reported():
    with pytest.raises(ValueError, match="not connected"):
        initial_from_edges({(0, 1): np.eye(4)}, 3)
    with pytest.raises(ValueError, match="does not join"):
        initial_from_edges({(0, 5): np.eye(4)}, 3)
