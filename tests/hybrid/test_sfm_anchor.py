"""The sequence's own COLMAP reconstruction as adaptation targets: the batch entries it gives, its mapping into
the network's frames, and the samples that carry it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from geometry.synthetic import render_sequence
from hybrid.config import make_config
from hybrid.data.samples import PRIOR_POINTS, TripletDataset
from hybrid.data.sequence import Sequence
from hybrid.data.sfm_anchor import SPARSE_POINTS, SfmAnchor, sfm_anchor
from hybrid.models import build_student, loss_weights
from learning.batch import ALWAYS_PRESENT, POSE_PRIOR_KEYS, SPARSE_KEYS, check_batch


def _pose(angle: float, centre) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = centre
    return T


def _toy_anchor() -> SfmAnchor:
    """Three frames, the middle one unregistered; frames 0 and 2 share points 1..9."""
    poses = np.stack([_pose(0.0, [0, 0, 0]), np.full((4, 4), np.nan), _pose(0.1, [2.0, 0, 0.5])])
    rng = np.random.default_rng(0)
    xy = [rng.uniform(0, 60, (10, 2)), np.zeros((0, 2)), rng.uniform(0, 60, (12, 2))]
    z = [rng.uniform(1, 3, 10), np.zeros(0), rng.uniform(1, 3, 12)]
    point = [np.arange(10), np.zeros(0, np.int64), np.concatenate([np.arange(1, 10), [20, 21, 22]])[::-1]]
    return SfmAnchor(poses, xy, z, point)


def test_pose_entries_are_the_unit_relative_pose_and_the_shared_tracks():
    a = _toy_anchor()
    T, ok, points, weights = a.pose_entries(0, 2, 16)
    expected = np.linalg.inv(a.world_from_camera[2]) @ a.world_from_camera[0]
    assert ok
    assert np.allclose(T[:3, :3].numpy(), expected[:3, :3], atol=1e-6)
    assert np.allclose(T[:3, 3].numpy(), expected[:3, 3] / np.linalg.norm(expected[:3, 3]), atol=1e-6)
    assert weights.sum() == 9 and (weights[9:] == 0).all()
    # each pair is the same point id seen in both frames
    for k in range(9):
        in_t = np.flatnonzero(np.all(np.isclose(a.xy[0], points[0, k].numpy(), atol=1e-4), 1))
        in_j = np.flatnonzero(np.all(np.isclose(a.xy[2], points[1, k].numpy(), atol=1e-4), 1))
        assert a.point[0][in_t[0]] == a.point[2][in_j[0]]
    # an unregistered frame, the frame itself, or too few shared tracks: not usable
    assert not a.pose_entries(0, 1, 16)[1]
    assert not a.pose_entries(2, 2, 16)[1]
    few = SfmAnchor(a.world_from_camera, a.xy, a.z, [a.point[0], a.point[1], a.point[2] + 5])
    assert not few.pose_entries(0, 2, 16)[1]  # 4 shared points < MIN_SHARED_POINTS


def test_depth_entries_pad_and_thin():
    a = _toy_anchor()
    xy, z, ok = a.depth_entries(0, count=16)
    assert xy.shape == (16, 2) and ok.sum() == 10 and not ok[10:].any()
    assert np.allclose(z[:10].numpy(), a.z[0]) and (z[10:] == 0).all()
    xy, z, ok = a.depth_entries(2, count=5)
    assert ok.all() and set(np.round(z.numpy(), 5)) <= set(np.round(a.z[2].astype(np.float32), 5))
    assert not a.depth_entries(1)[2].any()


@pytest.fixture(scope="module")
def textured_surface():
    r = render_sequence(scene="surface", frames=12, size=(320, 256), seed=0, texture="strong")
    return r, Sequence(images=r.images, K=r.K, depths=r.depths, world_from_camera=r.world_from_camera)


@pytest.mark.slow
def test_the_anchor_holds_the_true_depth_and_a_consistent_geometry_in_network_pixels(
    textured_surface, tmp_path
):
    r, seq = textured_surface
    ds = TripletDataset([seq], 128, 96, num_keypoints=0)  # what the adaptation builds: frames resized
    net = ds.sequences[0]
    anchor = sfm_anchor(seq, net.K, (128, 96), tmp_path / "sfm")
    assert anchor.stats["registered"] >= 10
    K_inv = np.linalg.inv(net.K)
    ratios, spread = [], []
    for i in range(len(seq)):
        if not anchor.registered(i):
            continue
        xy, z = anchor.xy[i], anchor.z[i]
        assert len(z) > 20
        assert (xy[:, 0] >= 0).all() and (xy[:, 0] <= 127).all() and (xy[:, 1] <= 95).all()
        # the true depth at the mapped pixels is COLMAP's depth times one scale
        true = net.depth(i)[np.round(xy[:, 1]).astype(int), np.round(xy[:, 0]).astype(int)]
        ratios.append(true / z)
        # back-projected with the network's K and the anchor's pose, a point lands where frame 0 puts it
        world = (anchor.world_from_camera[i][:3, :3] @ (z * (K_inv @ np.c_[xy, np.ones(len(z))].T))).T
        world += anchor.world_from_camera[i][:3, 3]
        ids0 = {p: k for k, p in enumerate(anchor.point[0])}
        shared = [k for k, p in enumerate(anchor.point[i]) if p in ids0]
        if i > 0 and shared:
            xy0, z0 = anchor.xy[0], anchor.z[0]
            rows = [ids0[anchor.point[i][k]] for k in shared]
            w0 = (
                anchor.world_from_camera[0][:3, :3]
                @ (z0[rows] * (K_inv @ np.c_[xy0[rows], np.ones(len(rows))].T))
            ).T
            w0 += anchor.world_from_camera[0][:3, 3]
            spread.append(np.median(np.linalg.norm(world[shared] - w0, axis=1)) / np.median(z0))
    ratios = np.concatenate(ratios)
    assert np.median(np.abs(ratios / np.median(ratios) - 1)) < 0.03
    # a point's two back-projections agree to a small fraction of the depth (a mapping off by a pixel at
    # 128 px, or a K for the wrong size, shows as several percent)
    assert np.median(spread) < 0.01, spread


def test_samples_carry_the_anchor_and_train_one_step(textured_surface):
    _, seq = textured_surface
    ds = TripletDataset([seq], 64, 64, num_keypoints=32, pose_prior=True)
    n = len(ds.sequences[0])
    rng = np.random.default_rng(1)
    poses = np.stack([_pose(0.02 * i, [0.1 * i, 0, 0.3 * i]) for i in range(n)])
    pid = np.arange(30)
    anchor = SfmAnchor(
        poses,
        [rng.uniform(0, 63, (30, 2)) for _ in range(n)],
        [rng.uniform(1, 2, 30) for _ in range(n)],
        [pid for _ in range(n)],
    )
    with pytest.raises(ValueError, match="anchors for"):
        ds.attach_sparse_anchors([anchor, None])
    ds.attach_sparse_anchors([anchor])
    sample = ds[2]
    check_batch(sample, ALWAYS_PRESENT + POSE_PRIOR_KEYS + SPARSE_KEYS, batched=False)
    assert sample["sparse_xy"].shape == (SPARSE_POINTS, 2) and sample["sparse_valid"].sum() == 30
    assert sample["pose_prior_points"].shape == (2, 2, PRIOR_POINTS, 2)
    t = ds.index[2][1]
    expected = np.linalg.inv(poses[t - 1]) @ poses[t]
    assert sample["pose_prior_valid"].all()
    assert np.allclose(sample["pose_prior"][0, :3, :3].numpy(), expected[:3, :3], atol=1e-5)
    cfg = make_config(
        "smoke",
        overrides=[
            "loss.cross_teaching=0",
            "loss.pose_prior=1",
            "loss.pose_prior_in_photometric=true",
            "loss.sparse_depth=1",
        ],
    )
    torch.manual_seed(0)
    model = build_student(cfg)
    model.train()
    batch = default_collate([ds[i] for i in range(3)])
    total, log, _ = model.training_losses(batch, None, loss_weights(cfg))
    assert np.isfinite(log["sparse_depth"]) and log["sparse_depth"] > 0 and np.isfinite(log["pose_prior"])
    total.backward()
