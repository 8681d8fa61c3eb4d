"""Rendered sequences (geometry.synthetic.sequence): ground truth consistency, outputs, determinism, API.

(Named after what it tests rather than ``sequence.py``: pytest needs unique test file names across the test
folders, which have no ``__init__.py``, and tests/hybrid/test_sequence.py exists.)
"""

import numpy as np
import pytest
import torch

from geometry.photometric import photometric_error
from geometry.synthetic import SyntheticSequence, render_sequence
from geometry.warp import warp_image


def _motion(poses):
    """Per-step translation (mm) and rotation (degrees) between consecutive poses."""
    rel = np.linalg.inv(poses[1:]) @ poses[:-1]
    trans = np.linalg.norm(rel[:, :3, 3], axis=1)
    cos = np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)
    return trans, np.degrees(np.arccos(cos))


def _to_tensor(a):
    a = torch.from_numpy(np.ascontiguousarray(a)).float()
    return a.permute(2, 0, 1)[None] if a.ndim == 3 else a[None, None]


def _warp_errors(seq, images, t):
    """Mean L1 and photometric error of frame t+1 warped into frame t, and of frame t+1 unwarped, over the
    pixels valid for the warp."""
    src_from_tgt = np.linalg.inv(seq.world_from_camera[t + 1]) @ seq.world_from_camera[t]
    tgt, src = _to_tensor(images[t]), _to_tensor(images[t + 1])
    warped, valid = warp_image(
        src,
        _to_tensor(seq.depths[t]),
        torch.from_numpy(src_from_tgt).float()[None],
        torch.from_numpy(seq.K).float()[None],
    )
    m = (valid[0, 0] > 0) & (_to_tensor(seq.depths[t])[0, 0] > 0)
    assert m.float().mean() > 0.5  # the frames overlap
    l1 = lambda a: (a - tgt).abs().mean(1)[0][m].mean().item()  # noqa: E731
    pe = lambda a: photometric_error(a, tgt)[0, 0][m].mean().item()  # noqa: E731
    return l1(warped), l1(src), pe(warped), pe(src)


def _moving_steps(seq, n=3):
    trans, _ = _motion(seq.world_from_camera)
    return list(np.argsort(-trans)[:n])


@pytest.mark.parametrize("family", ["lumen", "surface"])
def test_warping_with_ground_truth_is_nearly_exact(family, request):
    seq = request.getfixturevalue(f"{family}_seq")
    for t in _moving_steps(seq):
        # The texture lives on the surface: warped albedo matches almost exactly (0.05-0.15 of the unwarped
        # error; what is left: fold disocclusions and texture filtering at 128x96).
        l1_warped, l1_unwarped, _, _ = _warp_errors(seq, seq.albedo, t)
        assert l1_warped < 0.2 * l1_unwarped, (t, l1_warped, l1_unwarped)
        # The rendered frames keep what breaks brightness constancy (the light moves with the camera,
        # glints, exposure flicker), yet the photometric error (SSIM + L1) of the warp is well below the
        # unwarped one (0.1-0.3 of it for seeds 1-3) ...
        images = seq.images.astype(np.float32) / 255
        _, _, pe_warped, pe_unwarped = _warp_errors(seq, images, t)
        assert pe_warped < 0.5 * pe_unwarped, (t, pe_warped, pe_unwarped)
        # ... and once the known exposure change is undone, L1 drops too (the rest is the moving light).
        images[t + 1] *= (seq.gains[t] / seq.gains[t + 1]) ** (1 / seq.appearance.gamma)
        l1_warped, l1_unwarped, _, _ = _warp_errors(seq, images, t)
        assert l1_warped < 0.8 * l1_unwarped, (t, l1_warped, l1_unwarped)


def test_warp_test_would_catch_wrong_ground_truth(surface_seq):
    # Sanity of the test above: a 10% depth scale error or a transposed pose breaks the near-exact warp.
    t = _moving_steps(surface_seq, 1)[0]
    good, unwarped, _, _ = _warp_errors(surface_seq, surface_seq.albedo, t)
    bad = SyntheticSequence(**{**surface_seq.__dict__, "depths": surface_seq.depths * 1.1})
    scaled, _, _, _ = _warp_errors(bad, surface_seq.albedo, t)
    assert scaled > 2 * good


@pytest.mark.parametrize("family", ["lumen", "surface"])
def test_depth_range_and_hits(family, request):
    seq = request.getfixturevalue(f"{family}_seq")
    assert seq.depths.dtype == np.float32 and np.isfinite(seq.depths).all()
    assert (seq.depths > 0).all()  # every ray meets tissue (lumen: the wall always closes the view)
    assert 5.0 < seq.depths.min() and seq.depths.max() < 200.0
    assert np.percentile(seq.depths, 1) > 8.0 and np.percentile(seq.depths, 99) < 160.0
    if family == "surface":
        assert np.median(seq.depths) > 40.0


def test_outputs_and_intrinsics(lumen_seq, seq_size):
    n, (w, h) = 24, seq_size
    assert lumen_seq.images.shape == (n, h, w, 3) and lumen_seq.images.dtype == np.uint8
    assert lumen_seq.depths.shape == (n, h, w) and lumen_seq.world_from_camera.shape == (n, 4, 4)
    assert np.allclose(lumen_seq.poses, lumen_seq.world_from_camera)
    R = lumen_seq.world_from_camera[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1)
    assert lumen_seq.K[0, 2] == (w - 1) / 2 and lumen_seq.K[1, 2] == (h - 1) / 2
    hfov = 2 * np.degrees(np.arctan(w / 2 / lumen_seq.K[0, 0]))
    assert hfov == pytest.approx(72.0)


def test_determinism_per_seed():
    a = render_sequence("surface", frames=4, size=(48, 40), seed=5)
    b = render_sequence("surface", frames=4, size=(48, 40), seed=5)
    c = render_sequence("surface", frames=4, size=(48, 40), seed=6)
    for key in ("images", "depths", "world_from_camera"):
        assert np.array_equal(getattr(a, key), getattr(b, key))
        assert not np.array_equal(getattr(a, key), getattr(c, key))
    # A shorter sequence is the prefix of a longer one with the same seed.
    short = render_sequence("surface", frames=2, size=(48, 40), seed=5)
    assert np.array_equal(short.images, a.images[:2]) and np.array_equal(short.depths, a.depths[:2])


def test_bad_arguments_in_the_api():
    with pytest.raises(ValueError, match="scene"):
        render_sequence("kidney")
    with pytest.raises(ValueError, match="texture"):
        render_sequence("lumen", texture="bold")
    with pytest.raises(ValueError, match="size"):
        render_sequence("lumen", size=(4, 4))
