import pytest
import torch

from learning.appearance import AppearanceSimulator


def _frames(B: int = 2, V: int = 2, H: int = 24, W: int = 32, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    target = 0.1 + 0.8 * torch.rand(B, 3, H, W, generator=g)
    sources = 0.1 + 0.8 * torch.rand(B, V, 3, H, W, generator=g)
    return target, sources


def _photometric_only(**kw) -> AppearanceSimulator:
    return AppearanceSimulator(p_gamma=1.0, p_jitter=1.0, num_masks=0, **kw)


@pytest.mark.parametrize("B,V", [(1, 1), (3, 2), (2, 0)])
def test_shapes_range_and_mask_dtype(B, V):
    target, sources = _frames(B, V)
    sim = AppearanceSimulator(p_gamma=1.0, p_jitter=1.0, p_mask=1.0)
    t_aug, s_aug, mask = sim(target, sources, seed=1)
    assert t_aug.shape == target.shape and s_aug.shape == sources.shape and mask.shape == (B, 1, 24, 32)
    for x in (t_aug, s_aug):
        assert torch.all((x >= 0.0) & (x <= 1.0))
    assert set(mask.unique().tolist()) <= {0.0, 1.0}


def test_mask_zeroes_target_only_and_marks_exactly_the_masked_pixels():
    torch.manual_seed(0)
    target, sources = _frames(4, 2)  # values in [0.1, 0.9]: a filled pixel (0) cannot be an original one
    sim = AppearanceSimulator(p_gamma=0.0, p_jitter=0.0, num_masks=2, p_mask=1.0, mask_scale=(0.1, 0.2))
    t_aug, s_aug, mask = sim(target, sources, seed=3)
    masked = mask == 0
    assert masked.any(dim=(1, 2, 3)).all()  # every target got at least one rectangle
    assert (mask.mean() > 0.5) and (mask.mean() < 0.95)
    # Masked pixels are filled with 0 in all channels; unmasked ones are untouched (no photometric step).
    assert torch.all(t_aug[masked.expand_as(t_aug)] == 0)
    assert torch.equal(t_aug[~masked.expand_as(t_aug)], target[~masked.expand_as(target)])
    assert torch.all((t_aug == 0).all(1, keepdim=True) == masked)
    assert torch.equal(s_aug, sources)  # sources are never masked


def test_masked_region_is_rectangular():
    target, sources = _frames(1, 1, 32, 32)
    sim = AppearanceSimulator(p_gamma=0.0, p_jitter=0.0, num_masks=1, p_mask=1.0)
    _, _, mask = sim(target, sources, seed=5)
    ys, xs = torch.nonzero(mask[0, 0] == 0, as_tuple=True)
    box = mask[0, 0, ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
    assert torch.all(box == 0)  # the bounding box of the masked pixels is entirely masked


def test_gamma_and_jitter_change_values_and_not_the_mask():
    target, sources = _frames(2, 2)
    t_aug, s_aug, mask = _photometric_only()(target, sources, seed=0)
    assert torch.all(mask == 1)
    assert (t_aug - target).abs().mean() > 1e-2
    assert (s_aug - sources).abs().mean() > 1e-2


def test_gamma_alone_is_a_monotone_pixelwise_curve():
    target, sources = _frames(1, 1)
    sim = AppearanceSimulator(gamma=(2.0, 2.0), gain=(1.0, 1.0), p_gamma=1.0, p_jitter=0.0, num_masks=0)
    t_aug, s_aug, _ = sim(target, sources)
    torch.testing.assert_close(t_aug, target**2.0)
    torch.testing.assert_close(s_aug, sources**2.0)


def test_independent_mode_draws_per_frame_shared_mode_per_sample():
    target, _ = _frames(3, 0)
    sources = target.unsqueeze(1).repeat(1, 2, 1, 1, 1)  # both sources equal the target
    t_ind, s_ind, _ = _photometric_only(frame_mode="independent")(target, sources, seed=0)
    assert (t_ind - s_ind[:, 0]).abs().mean() > 1e-3 and (s_ind[:, 0] - s_ind[:, 1]).abs().mean() > 1e-3
    t_sh, s_sh, _ = _photometric_only(frame_mode="shared")(target, sources, seed=0)
    torch.testing.assert_close(s_sh[:, 0], t_sh)
    torch.testing.assert_close(s_sh[:, 1], t_sh)
    assert (t_sh[0] - t_sh[1]).abs().mean() > 1e-3 or (t_sh[1] - t_sh[2]).abs().mean() > 1e-3
    # shared mode still differs across samples: same image in two samples gets two different changes
    same = target[:1].repeat(2, 1, 1, 1)
    t2, _, _ = _photometric_only(frame_mode="shared")(same, same.unsqueeze(1), seed=1)
    assert (t2[0] - t2[1]).abs().mean() > 1e-3


def test_seed_reproducible_and_leaves_global_rng_alone():
    target, sources = _frames(2, 2)
    sim = AppearanceSimulator(p_mask=1.0)
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a = sim(target, sources, seed=7)
    after = torch.rand(1)
    b = sim(target, sources, seed=7)
    assert torch.equal(before, after)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    c = sim(target, sources, seed=8)
    assert not torch.equal(a[0], c[0])
    torch.manual_seed(5)
    d = sim(target, sources)
    torch.manual_seed(5)
    e = sim(target, sources)
    assert torch.equal(d[0], e[0]) and torch.equal(d[2], e[2])


def test_bad_shapes_raise():
    sim = AppearanceSimulator()
    with pytest.raises(ValueError, match="target"):
        sim(torch.rand(2, 1, 8, 8), torch.rand(2, 1, 3, 8, 8))
    with pytest.raises(ValueError, match="sources"):
        sim(torch.rand(2, 3, 8, 8), torch.rand(2, 3, 8, 8))
    with pytest.raises(ValueError, match="frame_mode"):
        AppearanceSimulator(frame_mode="global")
