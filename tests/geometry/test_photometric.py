import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from geometry.photometric import (
    edge_aware_smoothness,
    gradient_features,
    photometric_error,
    specular_mask,
    ssim,
)


def test_ssim_matches_scikit_image_away_from_border():
    rng = np.random.default_rng(0)
    a = rng.random((40, 50))
    b = np.clip(a + 0.1 * rng.standard_normal(a.shape), 0, 1)
    _, ref = structural_similarity(
        a, b, win_size=3, gaussian_weights=False, use_sample_covariance=False, data_range=1.0, full=True
    )
    ours = ssim(torch.tensor(a)[None, None], torch.tensor(b)[None, None])[0, 0].numpy()
    # Border pixels differ only by padding (reflect vs scikit-image's mirror); compare the interior.
    assert np.allclose(ours[1:-1, 1:-1], ref[1:-1, 1:-1], atol=1e-6)


def test_ssim_identical_is_one_and_shape_check():
    x = torch.rand(2, 3, 10, 12)
    assert torch.allclose(ssim(x, x), torch.ones_like(x), atol=1e-5)
    with pytest.raises(ValueError):
        ssim(x, x[:, :1])


def test_photometric_error_hand_computation():
    # Constant images: SSIM reduces to its luminance term; L1 is the offset.
    x = torch.full((1, 3, 6, 6), 0.5, dtype=torch.float64)
    y = torch.full((1, 3, 6, 6), 0.7, dtype=torch.float64)
    s = (2 * 0.5 * 0.7 + 0.01**2) / (0.5**2 + 0.7**2 + 0.01**2)
    expected = 0.85 * (1 - s) / 2 + 0.15 * 0.2
    err = photometric_error(x, y)
    assert err.shape == (1, 1, 6, 6)
    assert torch.allclose(err, torch.full_like(err, expected), atol=1e-6)
    assert photometric_error(x, x).abs().max() < 1e-6


def test_smoothness_scale_invariant_and_edge_aware():
    torch.manual_seed(0)
    disp = torch.rand(1, 1, 16, 16)
    flat = torch.zeros(1, 3, 16, 16)
    assert torch.allclose(edge_aware_smoothness(disp, flat), edge_aware_smoothness(disp * 5, flat), atol=1e-5)
    assert edge_aware_smoothness(torch.ones(1, 1, 16, 16), flat) == 0
    # Strong image edges lower the penalty of the same disparity gradients.
    edges = torch.rand(1, 3, 16, 16) * 5
    assert edge_aware_smoothness(disp, edges) < edge_aware_smoothness(disp, flat)


def test_gradient_features_ignore_a_gain_and_move_with_the_image():
    """The moving light scales brightness (a gain per pixel, smooth): the features must not change; a shift
    of the image shifts them; feature pixel j sits at input pixel stride * j."""
    torch.manual_seed(0)
    img = torch.nn.functional.interpolate(torch.rand(1, 3, 16, 20), scale_factor=4, mode="bilinear")
    img = 0.1 + 0.8 * img
    f = gradient_features(img, stride=2)
    assert f.shape == (1, 2, 32, 40)
    assert torch.allclose(gradient_features(0.5 * img, stride=2), f, atol=1e-5)
    shifted = gradient_features(torch.roll(img, 4, dims=-1), stride=2)
    assert torch.allclose(shifted[..., 8:-8, 10:-4], f[..., 8:-8, 8:-6], atol=1e-5)


def test_specular_mask_finds_white_glints_grown_by_the_radius_not_saturated_red():
    images = torch.full((2, 3, 32, 64), 0.4)
    images[0, :, 10, 20] = 0.97  # a white glint
    images[0, 0, 20, 40] = 1.0  # saturated red tissue
    images[1, :, 5:7, 50:52] = torch.tensor([1.0, 0.95, 0.92])[:, None, None]  # a warm-white glint
    mask = specular_mask(images, threshold=0.9, radius=2)
    assert mask.shape == (2, 1, 32, 64) and mask.dtype == torch.bool
    assert mask[0, 0, 8:13, 18:23].all() and int(mask[0].sum()) == 25  # 5x5 around the glint
    assert not mask[0, 0, 18:23, 38:43].any()
    assert mask[1, 0, 3:9, 48:54].all() and int(mask[1].sum()) == 36
    assert int(specular_mask(images, threshold=0.9)[0].sum()) == 9  # default radius at 64 px: 1
    assert not specular_mask(images, threshold=0.99).any()  # 0.92 < 0.99 in one channel
    with pytest.raises(ValueError, match="B,3,H,W"):
        specular_mask(images[:, :1])
    with pytest.raises(ValueError, match="threshold"):
        specular_mask(images, threshold=0.0)
