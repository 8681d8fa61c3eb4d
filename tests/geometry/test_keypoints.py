"""Tests of the DSO-style keypoint selector (geometry/keypoints.py).

The exactness tests compare against a loop-by-loop port of DSO's ``PixelSelector::makeHists`` and
``PixelSelector::select`` written here in plain numpy (with this project's conventions: partial blocks,
symmetric border, per-cell directions from the seeded pattern). The property tests check what the
selector is for: points on strong gradients, spread over the image, the requested count, weak regions
still covered through the coarser levels, masks, determinism and batch independence.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import skimage.data
import torch

from geometry import keypoints as kp
from geometry.keypoints import (
    KeypointSelector,
    block_gradient_thresholds,
    grayscale_255,
    pixel_selection_map,
    select_keypoints,
)

H, W = 256, 320


# ----------------------------------------------------------------------------------------------------------
# test images


def _blurred_noise(rng: np.random.Generator, h: int, w: int, sigma: float, std: float) -> np.ndarray:
    n = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), sigma)
    return n / n.std() * std


def _natural_texture(seed: int, h: int = H, w: int = W) -> np.ndarray:
    """Natural-ish gray texture in [0, 1]: smoothed noise at three scales, smooth shading and a few lines."""
    rng = np.random.default_rng(seed)
    img = 0.5 + _blurred_noise(rng, h, w, 1.0, 0.06) + _blurred_noise(rng, h, w, 3.0, 0.06)
    img += _blurred_noise(rng, h, w, 20.0, 0.1)
    for _ in range(12):
        p0 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        p1 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.line(img, p0, p1, float(rng.uniform(0.1, 0.9)), int(rng.integers(1, 3)), cv2.LINE_AA)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _uniform_texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = 0.5 + _blurred_noise(rng, H, W, 1.0, 0.12) + _blurred_noise(rng, H, W, 3.0, 0.08)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _half_textured(seed: int) -> np.ndarray:
    """Left half: strong fine texture. Right half: weak, smooth, endoscopy-like texture (gradients below
    the level-0 threshold, ~2.5 gray levels of noise on a soft sigma-6 pattern)."""
    rng = np.random.default_rng(seed)
    strong = _blurred_noise(rng, H, W, 1.0, 0.12) + _blurred_noise(rng, H, W, 3.0, 0.08)
    weak = _blurred_noise(rng, H, W, 6.0, 0.03) + rng.standard_normal((H, W)).astype(np.float32) * 0.01
    img = np.where(np.arange(W)[None, :] < W // 2, strong, weak) + 0.5
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _gray_tensor(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(img).float()[None, None]


@pytest.fixture(scope="module")
def astronaut() -> torch.Tensor:
    """skimage's astronaut resized to 320x256, ``1,3,H,W`` in [0, 1]."""
    img = cv2.resize(skimage.data.astronaut(), (W, H), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0


def _grad_magnitude(images: torch.Tensor) -> np.ndarray:
    g = grayscale_255(images)[0].numpy().astype(np.float64)
    gy, gx = np.gradient(g)
    return np.hypot(gx, gy)


def _xy(keypoints: torch.Tensor, valid: torch.Tensor, i: int = 0) -> np.ndarray:
    return keypoints[i, valid[i]].long().numpy()


# ----------------------------------------------------------------------------------------------------------
# reference: loop-by-loop port of DSO's makeHists / select


def _reference_thresholds(sq: np.ndarray, valid: np.ndarray, block: int = 32) -> np.ndarray:
    h, w = sq.shape
    nby, nbx = math.ceil(h / block), math.ceil(w / block)
    ths = np.zeros((nby, nbx), np.float32)
    nonempty = np.zeros((nby, nbx), bool)
    for by in range(nby):
        for bx in range(nbx):
            hist = np.zeros(50, np.int64)
            for y in range(by * block, min(h, (by + 1) * block)):
                for x in range(bx * block, min(w, (bx + 1) * block)):
                    if not valid[y, x]:
                        continue
                    g = min(int(np.sqrt(np.float32(sq[y, x]))), 48)
                    hist[g + 1] += 1
                    hist[0] += 1
            th = int(hist[0] * 0.5 + 0.5)
            quantile = 90
            for i in range(90):
                th -= hist[i + 1] if i + 1 < 50 else 0
                if th < 0:
                    quantile = i
                    break
            ths[by, bx] = quantile + 7
            nonempty[by, bx] = hist[0] > 0
    smoothed = np.full((nby, nbx), np.inf, np.float32)
    for by in range(nby):
        for bx in range(nbx):
            total, num = np.float32(0), np.float32(0)
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    y, x = by + dy, bx + dx
                    if 0 <= y < nby and 0 <= x < nbx and nonempty[y, x]:
                        total += ths[y, x]
                        num += 1
            if num > 0:
                smoothed[by, bx] = np.float32(total / num) ** 2
    return smoothed


def _np_gradients(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gx = np.zeros_like(img)
    gy = np.zeros_like(img)
    gx[1:-1, 1:-1] = np.float32(0.5) * (img[1:-1, 2:] - img[1:-1, :-2])
    gy[1:-1, 1:-1] = np.float32(0.5) * (img[2:, 1:-1] - img[:-2, 1:-1])
    return gx, gy


def _np_half(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[0] // 2, img.shape[1] // 2
    img = img[: 2 * h, : 2 * w]
    return (img[0::2, 0::2] + img[0::2, 1::2] + img[1::2, 0::2] + img[1::2, 1::2]) * np.float32(0.25)


def _reference_select(gray255: np.ndarray, pot: int, seed: int, border: int = 4) -> np.ndarray:
    """DSO's ``select`` (the three nested cell loops with the -2 flags), on a gray 0-255 float32 image."""
    h, w = gray255.shape
    gx, gy = _np_gradients(gray255)
    ag0 = gx * gx + gy * gy
    levels = [gray255, _np_half(gray255)]
    levels.append(_np_half(levels[1]))
    ag = [ag0]
    for lvl in levels[1:]:
        lx, ly = _np_gradients(lvl)
        ag.append(lx * lx + ly * ly)
    interior = np.zeros((h, w), bool)
    interior[1:-1, 1:-1] = True
    ths = _reference_thresholds(ag0, interior)
    pattern = kp._direction_pattern(h, w, seed, torch.device("cpu")).numpy()
    dirs = kp._directions(torch.device("cpu")).numpy()
    dw1 = np.float32(0.75)
    dw2 = dw1 * dw1
    out = np.zeros((h, w), np.uint8)

    def coarse(level: int, y: int, x: int) -> float:
        hl, wl = ag[level].shape
        yl, xl = y >> level, x >> level  # == DSO's (int)(x * 0.5 + 0.25) and (int)(x * 0.25 + 0.125)
        if not (1 <= yl <= hl - 2 and 1 <= xl <= wl - 2):
            return -1.0
        return float(ag[level][yl, xl])

    flag = (-2, -2)  # DSO's bestIdx = -2: "a finer level already has a point in this cell"

    def project(yf: int, xf: int, d: np.ndarray) -> np.float32:
        return abs(np.float32(gx[yf, xf] * d[0]) + np.float32(gy[yf, xf] * d[1]))

    for y4 in range(0, h, 4 * pot):
        for x4 in range(0, w, 4 * pot):
            best4, val4 = None, np.float32(0)
            d4 = dirs[pattern[2, y4, x4]]
            for y3 in range(y4, min(y4 + 4 * pot, h), 2 * pot):
                for x3 in range(x4, min(x4 + 4 * pot, w), 2 * pot):
                    best3, val3 = None, np.float32(0)
                    d3 = dirs[pattern[1, y3, x3]]
                    for y2 in range(y3, min(y3 + 2 * pot, h), pot):
                        for x2 in range(x3, min(x3 + 2 * pot, w), pot):
                            best2, val2 = None, np.float32(0)
                            d2 = dirs[pattern[0, y2, x2]]
                            for yf in range(y2, min(y2 + pot, h)):
                                for xf in range(x2, min(x2 + pot, w)):
                                    if (
                                        xf < border
                                        or xf > w - 1 - border
                                        or yf < border
                                        or yf > h - 1 - border
                                    ):
                                        continue
                                    th0 = ths[yf >> 5, xf >> 5]
                                    th1 = th0 * dw1
                                    th2 = th1 * dw2
                                    if ag0[yf, xf] > th0:
                                        dn = project(yf, xf, d2)
                                        if dn > val2:
                                            val2, best2, best3, best4 = dn, (yf, xf), flag, flag
                                    if best3 == flag:
                                        continue
                                    if coarse(1, yf, xf) > th1:
                                        dn = project(yf, xf, d3)
                                        if dn > val3:
                                            val3, best3, best4 = dn, (yf, xf), flag
                                    if best4 == flag:
                                        continue
                                    if coarse(2, yf, xf) > th2:
                                        dn = project(yf, xf, d4)
                                        if dn > val4:
                                            val4, best4 = dn, (yf, xf)
                            if best2 is not None:
                                out[best2] = 1
                                val3 = np.float32(1e10)
                    if best3 is not None and best3 != flag:
                        out[best3] = 2
                        val4 = np.float32(1e10)
            if best4 is not None and best4 != flag:
                out[best4] = 4
    return out


# ----------------------------------------------------------------------------------------------------------
# exactness against the reference


def test_thresholds_match_dso_make_hists_loops():
    rng = np.random.default_rng(3)
    sq = (rng.gamma(1.5, 60.0, size=(2, 80, 100))).astype(np.float32)  # partial blocks in both directions
    valid = rng.random((2, 80, 100)) > 0.2
    valid[1, :40, :40] = False  # an empty block: excluded from its neighbours' means
    got = block_gradient_thresholds(torch.from_numpy(sq), torch.from_numpy(valid)).numpy()
    assert got.shape == (2, 3, 4)
    for i in range(2):
        np.testing.assert_array_equal(got[i], _reference_thresholds(sq[i], valid[i]))


def test_threshold_on_a_ramp_is_floor_slope_plus_seven_squared():
    # intensity 3.5 gray levels per pixel: |grad| = 3.5 everywhere, the median bin is 3, threshold (3+7)^2
    ramp = (np.arange(64, dtype=np.float32) * 3.5 / 255.0)[None, :].repeat(64, 0)
    gray = grayscale_255(_gray_tensor(ramp))
    gx, gy, sq, valid = kp._central_gradients(gray, None)
    assert torch.allclose(gx[valid], torch.tensor(3.5), atol=1e-3) and (gy[valid].abs() < 1e-3).all()
    ths = block_gradient_thresholds(sq, valid)
    assert torch.equal(ths, torch.full((1, 2, 2), 100.0))


@pytest.mark.parametrize("pot", [1, 2, 3, 5])
def test_selection_map_matches_dso_select_loops(pot):
    h, w = 80, 100  # not a multiple of 32 or of 4*pot: partial blocks and clipped cells
    img = _natural_texture(seed=5, h=h, w=w)
    rng = np.random.default_rng(0)
    weak = 0.5 + _blurred_noise(rng, h, w, 4.0, 0.03) + rng.standard_normal((h, w)).astype(np.float32) * 0.01
    img[:, w // 2 :] = weak[:, w // 2 :]  # a weakly textured half, so levels 1 and 2 are exercised
    images = _gray_tensor(img)
    got = pixel_selection_map(images, pot, seed=7)[0].numpy()
    ref = _reference_select(grayscale_255(images)[0].numpy(), pot, seed=7)
    np.testing.assert_array_equal(got, ref)
    assert (got == 1).sum() > 0 and (got == 2).sum() > 0 and (got == 4).sum() > 0


def test_selection_counts_scale_like_dso_model(astronaut):
    # DSO's makeMaps assumes count ~ K / (pot + 1)^2; check the count falls with pot roughly that way
    counts = {p: int((pixel_selection_map(astronaut, p) > 0).sum()) for p in (2, 4, 8)}
    assert counts[2] > counts[4] > counts[8]
    k = [counts[p] * (p + 1) ** 2 for p in (2, 4, 8)]
    assert max(k) / min(k) < 2.0


def test_next_potential_follows_dso_rule():
    # too few: ideal = floor(sqrt(500 * 16 / 2000) - 1) = 1
    assert kp._next_potential(3, 500, 2000, 0.1) == 1
    # too few but the model says the same pot: still at least one smaller
    assert kp._next_potential(3, 1700, 2000, 0.1) == 2
    # within tolerance or up to 4x too many: keep
    assert kp._next_potential(3, 1850, 2000, 0.1) is None
    assert kp._next_potential(3, 7900, 2000, 0.1) is None
    # far too many: ideal = floor(sqrt(9000 * 9 / 2000) - 1) = 5
    assert kp._next_potential(2, 9000, 2000, 0.1) == 5
    # pot 1 cannot shrink
    assert kp._next_potential(1, 10, 2000, 0.1) is None


# ----------------------------------------------------------------------------------------------------------
# properties


@pytest.mark.parametrize("source", ["astronaut", "natural"])
def test_keypoints_sit_on_high_gradients(source, astronaut):
    images = astronaut if source == "astronaut" else _gray_tensor(_natural_texture(seed=1))
    keypoints, valid = select_keypoints(images, 2000)
    mag = _grad_magnitude(images)
    xy = _xy(keypoints, valid)
    assert mag[xy[:, 1], xy[:, 0]].mean() > 2.0 * mag.mean()


def test_uniform_texture_is_covered_evenly():
    keypoints, valid = select_keypoints(_gray_tensor(_uniform_texture(seed=2)), 2000)
    xy = _xy(keypoints, valid)
    fine = np.zeros((H // 16, W // 16), bool)
    fine[xy[:, 1] // 16, xy[:, 0] // 16] = True
    assert fine.mean() > 0.95  # 16x16-pixel cells: ~6 points expected in each
    coarse = np.zeros((8, 8), bool)
    coarse[xy[:, 1] * 8 // H, xy[:, 0] * 8 // W] = True
    assert coarse.all()
    per_coarse = np.bincount((xy[:, 1] * 8 // H) * 8 + xy[:, 0] * 8 // W, minlength=64)
    assert per_coarse.max() < 2.5 * per_coarse.mean()  # no cell hoards points


def test_weak_half_gets_points_through_coarse_levels():
    images = _gray_tensor(_half_textured(seed=0))
    keypoints, valid = select_keypoints(images, 2000)
    x = _xy(keypoints, valid)[:, 0]
    assert valid.sum() >= 1800
    assert (x < W // 2).mean() > 0.85  # points cluster on the strong texture
    weak_region = x >= W // 2 + 16  # away from the step between the halves
    assert weak_region.sum() >= 40  # ... but the weak half is not abandoned
    # the weak half's points come from the lower thresholds of levels 1 and 2, not from level 0
    level_map = pixel_selection_map(images, 4)[0, :, W // 2 + 16 :]
    assert (level_map == 4).sum() + (level_map == 2).sum() >= 40
    assert (level_map == 1).sum() <= 10
    # with the level-0 test alone it would be (nearly) empty: hardly any pixel there beats its threshold
    prep = kp._prepare(images, None, 4, 1.0)
    level0_candidates = prep.level_grads[0, 0, :, :, W // 2 + 16 :].abs().sum(0) > 0
    assert level0_candidates.sum() <= 10


@pytest.mark.parametrize("num_points", [800, 2000])
@pytest.mark.parametrize("source", ["astronaut", "natural", "uniform"])
def test_requested_count_is_hit_within_ten_percent(source, num_points, astronaut):
    images = {
        "astronaut": astronaut,
        "natural": _gray_tensor(_natural_texture(seed=4)),
        "uniform": _gray_tensor(_uniform_texture(seed=4)),
    }[source]
    keypoints, valid = select_keypoints(images, num_points)
    assert keypoints.shape == (1, num_points, 2)
    assert 0.9 * num_points <= int(valid.sum()) <= num_points


def test_keypoints_are_distinct_integer_pixels_inside_the_border(astronaut):
    border = 4
    keypoints, valid = select_keypoints(astronaut, 2000, border=border)
    xy = keypoints[0, valid[0]]
    assert torch.equal(xy, xy.round())
    assert (xy[:, 0] >= border).all() and (xy[:, 0] <= W - 1 - border).all()
    assert (xy[:, 1] >= border).all() and (xy[:, 1] <= H - 1 - border).all()
    assert len({tuple(p) for p in xy.long().tolist()}) == xy.shape[0]


def test_deterministic_per_seed(astronaut):
    a = select_keypoints(astronaut, 1500, seed=3)
    b = select_keypoints(astronaut, 1500, seed=3)
    c = select_keypoints(astronaut, 1500, seed=4)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0], c[0])
    # the seed also changes the cell directions, hence the selection itself, but not its size much
    m0, m1 = pixel_selection_map(astronaut, 3, seed=0), pixel_selection_map(astronaut, 3, seed=1)
    assert not torch.equal(m0, m1)
    n0, n1 = int((m0 > 0).sum()), int((m1 > 0).sum())
    assert abs(n0 - n1) < 0.05 * n0


def _fov_image_and_mask(seed: int) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """Textured image, black outside an elliptic field of view, as an endoscope frame."""
    yy, xx = np.mgrid[:H, :W]
    r = np.hypot((xx - W / 2) / (W / 2 - 2), (yy - H / 2) / (H / 2 - 2))
    mask = (r < 1).astype(np.float32)
    img = _natural_texture(seed) * mask
    return _gray_tensor(img), torch.from_numpy(mask)[None, None], mask


def test_mask_is_respected_with_margin():
    images, mask_t, mask = _fov_image_and_mask(seed=6)
    border = 4
    keypoints, valid = select_keypoints(images, 2000, mask=mask_t, border=border)
    assert valid.sum() >= 1800
    xy = _xy(keypoints, valid)
    # the whole (2 border + 1)^2 square around every point lies inside the field of view
    inside = cv2.erode(mask.astype(np.uint8), np.ones((2 * border + 1, 2 * border + 1), np.uint8))
    assert inside[xy[:, 1], xy[:, 0]].all()
    # the black rim's strong edge does not attract points into the band just inside it
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    rim_share = ((dist > 0) & (dist <= 8)).sum() / (dist > 0).sum()
    assert (dist[xy[:, 1], xy[:, 0]] <= 8).mean() < rim_share
    # without the mask the rim's edge takes points on and outside the field of view's edge
    kp_nomask, valid_nomask = select_keypoints(images, 2000)
    xy_nomask = _xy(kp_nomask, valid_nomask)
    assert (dist[xy_nomask[:, 1], xy_nomask[:, 0]] <= border).sum() > 100


def test_bool_and_float_masks_agree():
    images, mask_t, _ = _fov_image_and_mask(seed=7)
    a = select_keypoints(images, 1000, mask=mask_t)
    b = select_keypoints(images, 1000, mask=mask_t > 0.5)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_batch_matches_single_images(astronaut):
    gray_images = [_natural_texture(seed=8), _half_textured(seed=9)]
    rgb = [astronaut] + [_gray_tensor(g).expand(1, 3, H, W) for g in gray_images]
    batch = torch.cat(rgb)
    fov, mask_one, _ = _fov_image_and_mask(seed=10)
    masks = torch.cat([torch.ones(2, 1, H, W), mask_one])
    batch = torch.cat([batch[:2], fov.expand(1, 3, H, W)])
    kb, vb = select_keypoints(batch, 1200, seed=2, mask=masks)
    for i in range(3):
        ki, vi = select_keypoints(batch[i : i + 1], 1200, seed=2, mask=masks[i : i + 1])
        assert torch.equal(kb[i : i + 1], ki) and torch.equal(vb[i : i + 1], vi)


@pytest.mark.parametrize("batch_size", [1, 2, 3])
def test_shapes_and_padding(batch_size):
    images = torch.cat([_gray_tensor(_natural_texture(seed=s)) for s in range(batch_size)])
    images[-1] = 0.5  # a flat image: no point at all, every row is padding
    keypoints, valid = select_keypoints(images, 600)
    assert keypoints.shape == (batch_size, 600, 2) and keypoints.dtype == torch.float32
    assert valid.shape == (batch_size, 600) and valid.dtype == torch.bool
    assert not valid[-1].any()
    assert (keypoints[~valid] == 0).all()
    for i in range(batch_size - 1):
        n = int(valid[i].sum())
        assert valid[i, :n].all() and not valid[i, n:].any()  # valid rows first


def test_fewer_points_than_wanted_are_padded():
    img = np.full((H, W), 0.5, np.float32)
    cv2.circle(img, (160, 128), 40, 0.9, -1)  # a single disc: points only along its edge
    keypoints, valid = select_keypoints(_gray_tensor(img), 2000)
    n = int(valid.sum())
    assert 0 < n < 2000
    xy = _xy(keypoints, valid)
    radius = np.hypot(xy[:, 0] - 160, xy[:, 1] - 128)
    assert (np.abs(radius - 40) < 4).all()


def test_gray_and_rgb_inputs_agree(astronaut):
    gray = (astronaut * torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)).sum(1, keepdim=True)
    a = select_keypoints(astronaut, 1000)
    b = select_keypoints(gray, 1000)
    # the same selection up to float rounding of the luma sum (which may flip a borderline pixel)
    same = {tuple(p) for p in _xy(*a).tolist()} & {tuple(p) for p in _xy(*b).tolist()}
    assert len(same) >= 0.99 * int(a[1].sum()) and int(a[1].sum()) == int(b[1].sum())


def test_module_wrapper_matches_function(astronaut):
    selector = KeypointSelector(num_points=700, seed=5)
    a = selector(astronaut)
    b = select_keypoints(astronaut, 700, seed=5)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert "num_points=700" in repr(selector)


def test_shape_and_parameter_errors(astronaut):
    with pytest.raises(ValueError, match="B,3,H,W"):
        select_keypoints(astronaut[0])
    with pytest.raises(ValueError, match="B,3,H,W"):
        select_keypoints(torch.rand(1, 2, 32, 32))
    with pytest.raises(ValueError, match="float"):
        select_keypoints((astronaut * 255).to(torch.uint8))
    with pytest.raises(ValueError, match="mask"):
        select_keypoints(astronaut, mask=torch.ones(1, 1, 10, 10))
    with pytest.raises(ValueError, match="num_points"):
        select_keypoints(astronaut, num_points=0)
    with pytest.raises(ValueError, match="border"):
        select_keypoints(astronaut, border=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(astronaut):
    a = select_keypoints(astronaut, 2000)
    b = select_keypoints(astronaut.cuda(), 2000)
    assert b[0].is_cuda and b[1].is_cuda
    # the same selection up to float rounding / tie order of another device's kernels
    same = {tuple(p) for p in _xy(*a).tolist()} & {tuple(p) for p in _xy(b[0].cpu(), b[1].cpu()).tolist()}
    assert len(same) >= 0.98 * int(a[1].sum()) and int(a[1].sum()) == int(b[1].sum())
