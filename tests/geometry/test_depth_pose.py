"""Relative pose from a depth map (PnP on optical flow) and the depth odometry built on it."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.synthetic import render_sequence
from geometry.trajectory import absolute_trajectory_error, path_length
from geometry.two_view import depth_relative_pose
from hybrid.data.sequence import Sequence
from hybrid.reconstruction.odometry import depth_odometry


@pytest.fixture(scope="module")
def rendered():
    return render_sequence(scene="surface", frames=10, size=(320, 256), seed=1, texture="strong")


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_pnp_on_the_true_depth_recovers_the_true_pose_and_its_scale_follows_the_depth(rendered):
    r = rendered
    a, b = 2, 4
    truth = np.linalg.inv(r.world_from_camera[b]) @ r.world_from_camera[a]
    step = depth_relative_pose(r.images[a], r.images[b], r.depths[a], r.K, depth_b=r.depths[b])
    assert step.ok and step.inliers > 500
    assert _angle_deg(step.b_from_a[:3, :3].T @ truth[:3, :3]) < 0.3
    t, t_true = step.b_from_a[:3, 3], truth[:3, 3]
    assert np.linalg.norm(t - t_true) < 0.05 * np.linalg.norm(t_true)
    assert step.scale_b == pytest.approx(1.0, abs=0.02)
    # twice the depth: twice the translation, the same rotation; b's depth at half scale reads as 2
    double = depth_relative_pose(r.images[a], r.images[b], 2 * r.depths[a], r.K, depth_b=r.depths[b] / 2)
    assert np.linalg.norm(double.b_from_a[:3, 3] - 2 * t) < 0.01 * np.linalg.norm(2 * t)
    assert double.scale_b == pytest.approx(4.0, rel=0.02)  # b's points at 2x, its map at 0.5x


def test_pnp_refuses_featureless_frames_and_unknown_depth(rendered):
    r = rendered
    flat = np.full_like(r.images[0], 128)
    assert not depth_relative_pose(flat, flat, r.depths[0], r.K).ok
    assert not depth_relative_pose(r.images[0], r.images[1], np.zeros_like(r.depths[0]), r.K).ok
    with pytest.raises(ValueError, match="depth_a"):
        depth_relative_pose(r.images[0], r.images[1], r.depths[0][:10], r.K)


def test_depth_odometry_keeps_one_scale_and_falls_back_to_the_network_where_pnp_fails(rendered):
    r = rendered
    n = len(r.images)
    rng = np.random.default_rng(0)
    wander = np.exp(rng.uniform(-0.3, 0.3, n))  # each depth map at its own scale, as a network's
    depths = [r.depths[i] * wander[i] for i in range(n)]
    seq = Sequence(images=r.images, K=r.K)
    network = r.world_from_camera.copy()  # a stand-in for the network's poses where PnP fails
    poses, stats = depth_odometry(seq, lambda i: depths[i], r.K, None, network, width=320)
    assert stats["network_steps"] == [] and stats["steps"] == n - 1
    ate = absolute_trajectory_error(poses, r.world_from_camera, "sim3")
    assert ate["rmse"] / path_length(r.world_from_camera) < 0.02, ate
    # the scale carried along the chain undoes each map's own factor: map i times its scale is one depth unit
    carried = np.log(np.asarray(stats["depth_scales"]) * wander)
    assert np.abs(carried - carried[0]).max() < 0.02, carried
    # with skip edges t -> t + 2 in a pose graph: every one found on these textured frames, still on the path
    graph, stats = depth_odometry(seq, lambda i: depths[i], r.K, None, network, width=320, skip_deltas=(2,))
    assert stats["skip_edges"] == n - 2
    assert (
        absolute_trajectory_error(graph, r.world_from_camera, "sim3")["rmse"]
        / path_length(r.world_from_camera)
        < 0.02
    )
    # a featureless frame: both of its steps keep the network's
    images = r.images.copy()
    images[5] = 128
    poses, stats = depth_odometry(
        Sequence(images=images, K=r.K), lambda i: depths[i], r.K, None, network, width=320
    )
    assert stats["network_steps"] == [4, 5]
    assert np.isfinite(poses).all()
