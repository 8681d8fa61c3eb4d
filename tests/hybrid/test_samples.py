"""Training samples against the batch contract of learning.batch, and a batch that mixes sequences with and
without ground-truth depth."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import default_collate

from geometry.synthetic import render_sequence
from hybrid.config import make_config
from hybrid.data.samples import TripletDataset
from hybrid.data.sequence import Sequence
from hybrid.models import build_student, loss_weights
from learning.batch import ALWAYS_PRESENT, KEYPOINT_KEYS, POSE_PRIOR_KEYS, check_batch


@pytest.fixture(scope="module")
def sequences():
    r = render_sequence(scene="lumen", frames=6, size=(64, 64), seed=3)
    with_depth = Sequence(
        images=r.images, K=r.K, depths=r.depths, world_from_camera=r.world_from_camera, name="with depth"
    )
    without = Sequence(images=r.images[::-1].copy(), K=r.K, name="a user's video, no depth")
    return with_depth, without


def test_samples_and_batches_keep_the_contract(sequences):
    ds = TripletDataset(list(sequences), 64, 64, num_keypoints=32, pose_prior=True, ground_truth_poses=True)
    sample = ds[0]
    every = ALWAYS_PRESENT + KEYPOINT_KEYS + POSE_PRIOR_KEYS + ("pose_gt", "pose_gt_valid")
    check_batch(sample, require=every, batched=False)
    check_batch(default_collate([ds[i] for i in range(3)]), require=every)


def test_a_batch_mixing_depth_and_no_depth_collates_and_trains_one_step(sequences):
    cfg = make_config("smoke", overrides=["loss.cross_teaching=0"])
    ds = TripletDataset(list(sequences), 64, 64, num_keypoints=cfg.model.num_keypoints, seed=1)
    first_of_each = [i for i, (s, _) in enumerate(ds.index) if s == 0][:1] + [
        i for i, (s, _) in enumerate(ds.index) if s == 1
    ][:1]
    batch = default_collate([ds[i] for i in first_of_each])
    assert batch["depth_gt"].shape == (2, 1, 64, 64)
    assert batch["depth_gt_valid"][0].any() and not batch["depth_gt_valid"][1].any()
    assert torch.equal(batch["depth_gt"][1], torch.zeros(1, 64, 64))
    torch.manual_seed(0)
    model = build_student(cfg).train()
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    optim = torch.optim.Adam(model.parameters(), lr=1e-3)
    total, log, _ = model.training_losses(batch, None, loss_weights(cfg))
    assert torch.isfinite(total) and "cross_teaching" not in log
    total.backward()
    optim.step()
    moved = [n for n, p in model.named_parameters() if not torch.equal(p, before[n])]
    assert any(n.startswith("depth_net.") for n in moved) and any(n.startswith("pose_net.") for n in moved)


def test_check_batch_names_what_breaks_the_contract(sequences):
    batch = default_collate([TripletDataset([sequences[0]], 64, 64, num_keypoints=16)[i] for i in (0, 1)])
    check_batch(batch)
    cases = [
        ({**batch, "imgs": batch["images"]}, "unknown keys"),
        ({k: v for k, v in batch.items() if k != "K"}, "lacks \\['K'\\]"),
        ({**batch, "K": batch["K"][:1]}, "B = 1"),
        ({**batch, "mask": batch["mask"][:, 0]}, "must be B,1,H,W"),
        ({**batch, "lookup_valid": batch["lookup_valid"].float()}, "bool"),
        ({**batch, "depth_gt": batch["depth_gt"][..., :32]}, "W = 32"),
    ]
    for broken, message in cases:
        with pytest.raises(ValueError, match=message):
            check_batch(broken)


def test_a_round_view_is_cropped_for_training_as_for_inference():
    """A wide frame with a round field of view: training samples see the pixels, K and mask inference sees."""
    import numpy as np

    from hybrid.reconstruction.frames import plan_frames

    r = render_sequence("surface", frames=5, size=(160, 96), seed=1, fov_mask=True)
    seq = Sequence(images=r.images, K=r.K, mask=r.mask, name="round")
    plan = plan_frames(seq, 64, 64)
    assert plan.crop[2] < 160  # the black sides are cut
    sample = TripletDataset([seq], 64, 64, num_keypoints=0, color_aug=False)[0]
    np.testing.assert_allclose(sample["K"].numpy(), plan.K_net, rtol=1e-6)
    np.testing.assert_array_equal(sample["mask"][0].numpy() > 0.5, plan.net_sequence.mask)
    expected = torch.from_numpy(plan.network_image(1)).permute(2, 0, 1).float() / 255
    assert torch.allclose(sample["images"][0], expected)


def test_keypoints_keep_off_specular_highlights():
    r = render_sequence(scene="lumen", frames=4, size=(64, 64), seed=3)
    images = r.images.copy()
    images[:, 30:34, 20:24] = 255  # a glint in every frame
    seq = Sequence(images=images, K=r.K, name="glinting")
    near = []
    for threshold in (0.0, 0.9):
        ds = TripletDataset([seq], 64, 64, num_keypoints=200, specular_threshold=threshold, color_aug=False)
        kp = ds[1]["keypoints_xy"][ds[1]["keypoints_valid"]]
        near.append(int(((kp - torch.tensor([21.5, 31.5])).abs().amax(-1) < 4).sum()))
    assert near[0] > 0 and near[1] == 0  # the glint's edges attract keypoints unless they are kept off


def test_min_parallax_picks_the_nearest_lookup_frame_with_enough_baseline():
    """A pause (t-1 repeats the target) makes the step by baseline skip to t-2; where the camera moves, t-1."""
    r = render_sequence(scene="lumen", frames=13, size=(128, 96), seed=1000)
    images = r.images[[0, 2, 4, 6, 6, 8, 10, 12]]  # frame 4 repeats frame 3: a pause before target 4
    seq = Sequence(images=images, K=r.K, name="a pause")
    ds = TripletDataset([seq], 128, 96, num_keypoints=0, frame_step_max=3, min_parallax=0.3)
    assert ds.parallax(0, 4, 3) < 0.05 < 0.3 < ds.parallax(0, 4, 2)
    step = {t: ds.frame_step(i, t, len(seq)) for i, (_, t) in enumerate(ds.index)}
    assert step[4] == 2 and ds[ds.index.index((0, 4))]["frame_step"] == 2
    assert ds.parallax(0, 5, 4) >= 0.3 and step[5] == 1
    assert step[1] == 1 and step[6] == 1  # no wider step fits at the ends
    ds.set_epoch(3)  # chosen by baseline, not drawn: the same every epoch
    assert {t: ds.frame_step(i, t, len(seq)) for i, (_, t) in enumerate(ds.index)} == step
    with pytest.raises(ValueError, match="min_parallax"):
        TripletDataset([seq], 128, 96, min_parallax=-1)
