"""Trajectory alignment and errors: exact recovery, gtsam as a reference, hand-computed snippet ATE."""

import math

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geometry.trajectory import (
    Sim3,
    absolute_trajectory_error,
    align_trajectory,
    path_length,
    relative_pose_error,
    rotation_angle,
    snippet_ate,
    umeyama,
)


def random_trajectory(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, (n, 3)), 0)).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal([0, 0, 1.0], 0.3, (n, 3)), 0)
    return T


def translations(xyz) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, 3] = xyz
    return T


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    R = Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix()
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 3.0])
    sim = umeyama(src, dst)
    assert sim.scale == pytest.approx(2.5)
    assert np.allclose(sim.rotation, R) and np.allclose(sim.translation, [1.0, -2.0, 3.0])
    rigid = umeyama(src, dst / 2.5, with_scale=False)
    assert rigid.scale == 1.0 and np.allclose(rigid.rotation, R)


def test_umeyama_matches_gtsam_similarity3_on_noisy_points():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(30, 3)) * 10
    R = Rotation.from_rotvec([-0.4, 0.2, 2.0]).as_matrix()
    dst = 0.7 * src @ R.T + np.array([5.0, 0.0, -1.0]) + rng.normal(0, 0.5, (30, 3))
    ours = umeyama(src, dst)
    ref = gtsam.Similarity3.Align([(d, s) for s, d in zip(src, dst)])  # aSb with a = dst, b = src
    assert ours.scale == pytest.approx(ref.scale(), rel=1e-9)
    assert np.allclose(ours.rotation, ref.rotation().matrix(), atol=1e-9)
    # gtsam's Similarity3 maps x -> s (R x + t), ours x -> s R x + t
    assert np.allclose(ours.translation, ref.scale() * ref.translation(), atol=1e-8)
    assert np.allclose(ours.apply_points(src), [ref.transformFrom(x) for x in src], atol=1e-8)


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(10, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a mirror image: the best proper rotation is not a reflection
    sim = umeyama(src, dst)
    assert np.linalg.det(sim.rotation) == pytest.approx(1.0)


def test_ate_zero_after_sim3_and_nonzero_after_se3():
    gt = random_trajectory(30)
    sim = Sim3(0.01, Rotation.from_rotvec([0.5, 0.1, -0.3]).as_matrix(), np.array([3.0, 4.0, 5.0]))
    pred = sim.apply_poses(gt)  # a prediction in another world frame and scale (a monocular one)
    assert absolute_trajectory_error(pred, gt)["rmse"] == pytest.approx(0.0, abs=1e-9)
    assert absolute_trajectory_error(pred, gt)["scale"] == pytest.approx(100.0)
    assert absolute_trajectory_error(pred, gt, align="se3")["rmse"] > 1.0
    aligned, fitted = align_trajectory(pred, gt)
    assert np.allclose(aligned, gt, atol=1e-9)  # orientations are aligned too
    assert fitted.scale == pytest.approx(100.0)


def test_ate_ignores_missing_frames_and_measures_a_known_offset():
    gt = translations([[float(i), 0.0, 0.0] for i in range(10)])
    pred = gt.copy()
    pred[:, 1, 3] = [0.1 if i % 2 else -0.1 for i in range(10)]  # +-0.1 off the line: not alignable away
    pred[3] = np.nan
    out = absolute_trajectory_error(pred, gt, align="none")
    assert out["n_frames"] == 9 and np.isnan(out["errors"][3])
    assert out["rmse"] == pytest.approx(0.1)


def test_rpe_by_hand():
    gt = translations([[float(i), 0.0, 0.0] for i in range(6)])
    pred = gt.copy()
    pred[5, :3, 3] = [5.0, 0.5, 0.0]  # only the last step is wrong, by 0.5
    r = relative_pose_error(pred, gt, delta=1, scale=1.0)
    assert r["n_pairs"] == 5
    assert r["trans_rmse"] == pytest.approx(math.sqrt(0.25 / 5))
    assert r["trans_mean"] == pytest.approx(0.5 / 5)
    assert r["rot_mean_deg"] == pytest.approx(0.0)
    rot = gt.copy()
    rot[3:, :3, :3] = Rotation.from_rotvec([0, 0, np.radians(2.0)]).as_matrix()
    r = relative_pose_error(rot, gt, delta=2, scale=1.0)
    # pairs (1,3) and (2,4) see the 2 degree turn; (0,2) and (3,5) do not; (3,5) also moves differently
    assert r["rot_mean_deg"] == pytest.approx(1.0)
    # a scaled copy is exact once its Sim(3) scale is applied
    assert relative_pose_error(Sim3(3.0, np.eye(3), np.zeros(3)).apply_poses(gt), gt)["trans_rmse"] < 1e-9


def test_snippet_ate_hand_example_and_the_sqrt_n_quirk():
    gt = translations([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]])
    pred = translations([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [5, 0, 0]])
    out = snippet_ate(pred, gt, include_tail=False)
    assert out["n_snippets"] == 1
    g = np.array([0, 1, 2, 3, 4.0])
    p = np.array([0, 1, 2, 3, 5.0])
    s = (g @ p) / (p @ p)  # 34 / 39
    sq = float(np.sum((s * p - g) ** 2))
    assert out["per_snippet"]["scale"][0] == pytest.approx(34 / 39)
    assert out["ate"]["mean"] == pytest.approx(math.sqrt(sq) / 5)  # theirs: sqrt(sum) / N
    assert out["ate_rmse"]["mean"] == pytest.approx(math.sqrt(sq / 5))  # the RMSE
    assert out["ate_rmse"]["mean"] == pytest.approx(out["ate"]["mean"] * math.sqrt(5))
    assert out["ate"]["mean"] < out["ate_rmse"]["mean"]


def test_snippet_ate_is_relative_to_each_snippets_first_frame():
    gt = random_trajectory(12, seed=3)
    pred = gt.copy()
    pred[:, :3, 3] += np.random.default_rng(4).normal(0, 0.05, (12, 3))
    base = snippet_ate(pred, gt)
    # another world frame and scale for the prediction change nothing: poses are taken relative to the
    # snippet's first frame and the scale is fitted per snippet
    moved = Sim3(7.0, Rotation.from_rotvec([1.0, 2.0, 0.5]).as_matrix(), np.array([9.0, 9.0, 9.0]))
    other = snippet_ate(moved.apply_poses(pred), gt)
    assert np.allclose(other["per_snippet"]["ate"], base["per_snippet"]["ate"])
    assert np.allclose(other["per_snippet"]["re"], base["per_snippet"]["re"])
    assert snippet_ate(gt, gt)["ate"]["mean"] == pytest.approx(0.0, abs=1e-12)


def test_snippet_ate_matches_sfmlearners_chained_relative_poses():
    """Their code chains relative poses k_from_(k+1) from the identity; ours takes inv(T_i) T_(i+m)."""
    gt = random_trajectory(9, seed=5)
    pred = random_trajectory(9, seed=6)
    out = snippet_ate(pred, gt)  # include_tail: starts 0..N-3, the last snippets shorter
    assert out["per_snippet"]["start"].tolist() == list(range(7))
    assert out["per_snippet"]["length"].tolist() == [5, 5, 5, 5, 5, 4, 3]

    def chained_xyz(T, i, m):
        rel = [np.linalg.inv(T[k]) @ T[k + 1] for k in range(i, i + m - 1)]
        acc, xyz = np.eye(4), [np.zeros(3)]
        for r in rel:
            acc = acc @ r
            xyz.append(acc[:3, 3])
        return np.array(xyz)

    ates = []
    for i, m in zip(out["per_snippet"]["start"], out["per_snippet"]["length"]):
        g, p = chained_xyz(gt, i, m), chained_xyz(pred, i, m)
        p = p + (g[0] - p[0])
        s = np.sum(g * p) / np.sum(p**2)
        ates.append(np.sqrt(np.sum((p * s - g) ** 2)) / len(g))
    assert np.allclose(out["per_snippet"]["ate"], ates)
    mean, lo, hi = out["ate"]["mean"], *out["ate"]["ci95"]
    assert mean == pytest.approx(np.mean(ates)) and lo < mean < hi


def test_snippet_rotation_error_by_hand():
    gt = translations([[float(i), 0, 0] for i in range(5)])
    pred = gt.copy()
    pred[4, :3, :3] = Rotation.from_rotvec([0.0, 0.03, 0.0]).as_matrix()
    out = snippet_ate(pred, gt, include_tail=False)
    assert out["re"]["mean"] == pytest.approx(0.03 / 5)  # mean over the 5 frames of the angle


def test_rotation_angle_and_path_length():
    R = Rotation.from_rotvec([[0, 0, 0.0], [0, 0.5, 0], [np.pi - 1e-6, 0, 0]]).as_matrix()
    assert rotation_angle(R) == pytest.approx([0.0, 0.5, np.pi - 1e-6], abs=1e-6)
    T = translations([[0, 0, 0], [3, 4, 0], [3, 4, 1]])
    assert path_length(T) == pytest.approx(6.0)
    T[1] = np.nan
    assert path_length(T) == pytest.approx(math.sqrt(9 + 16 + 1))


def test_shape_errors():
    with pytest.raises(ValueError, match="N,4,4"):
        absolute_trajectory_error(np.zeros((3, 3, 3)), np.zeros((3, 4, 4)))
    with pytest.raises(ValueError, match="one pose per frame"):
        absolute_trajectory_error(np.zeros((3, 4, 4)), np.zeros((4, 4, 4)))
