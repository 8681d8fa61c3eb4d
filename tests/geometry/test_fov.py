"""Field of view from the frames: round, clipped and rectangular borders, none, a dark lumen at the rim."""

import cv2
import numpy as np
import pytest

from geometry.fov import fov_mask_from_frames
from geometry.synthetic import render_sequence


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.mark.parametrize("family", ["lumen", "surface"])
def test_round_view_of_rendered_frames(family):
    seq = render_sequence(family, frames=8, size=(160, 128), seed=4, fov_mask=True)
    est = fov_mask_from_frames(seq.images)
    assert est is not None and est.shape == seq.mask.shape
    assert _iou(est, seq.mask) > 0.94
    assert (est & ~seq.mask).sum() <= 0.002 * seq.mask.sum()  # shrunk to stay inside the view


@pytest.mark.parametrize("family", ["lumen", "surface"])
@pytest.mark.parametrize("seed", [0, 7])
def test_no_border_no_mask(family, seed):
    seq = render_sequence(family, frames=8, size=(160, 128), seed=seed)
    assert fov_mask_from_frames(seq.images) is None


def _frames(mask: np.ndarray, n: int = 6, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        im = rng.integers(60, 220, size=(*mask.shape, 3), dtype=np.uint8)
        im[~mask] = rng.integers(0, 12, size=(int((~mask).sum()), 3), dtype=np.uint8)  # noisy black
        out.append(im)
    return out


def test_clipped_circle_on_wide_frame_and_dark_lumen_at_rim():
    H, W = 90, 160
    yy, xx = np.mgrid[:H, :W]
    view = ((xx - 80) ** 2 + (yy - 45) ** 2 < 52**2) & (yy > 2) & (yy < H - 3)  # clipped top and bottom
    frames = _frames(view)
    # A far lumen, black in every frame, reaching the rim: it must not become border.
    lumen = (xx - 120) ** 2 + (yy - 45) ** 2 < 14**2
    for im in frames:
        im[lumen & view] = 3
    est = fov_mask_from_frames(frames)
    assert est is not None and _iou(est, view) > 0.9
    assert est[lumen & view].mean() > 0.9


def test_rectangular_letterbox():
    view = np.zeros((72, 128), bool)
    view[10:62, 20:108] = True
    est = fov_mask_from_frames(_frames(view))
    assert est is not None and _iou(est, view) > 0.9


def test_large_frames_are_examined_small_and_answered_full_size():
    H, W = 540, 960
    yy, xx = np.mgrid[:H, :W]
    view = (xx - 480) ** 2 + (yy - 270) ** 2 < 260**2
    est = fov_mask_from_frames(_frames(view, n=3))
    assert est.shape == (H, W) and _iou(est, view) > 0.95 and (est & ~view).sum() < 0.002 * view.sum()


def test_bad_frames():
    with pytest.raises(ValueError, match="no frames"):
        fov_mask_from_frames([])
    with pytest.raises(ValueError, match="uint8"):
        fov_mask_from_frames([np.zeros((8, 8), np.uint8)])
    with pytest.raises(ValueError, match="differ in size"):
        fov_mask_from_frames([np.zeros((8, 8, 3), np.uint8), np.zeros((9, 8, 3), np.uint8)])


def test_real_sinus_frames(sinus_dir):
    files = sorted(sinus_dir.glob("0*.jpg"))[::4]
    official = cv2.imread(str(sinus_dir / "undistorted_mask.bmp"), cv2.IMREAD_GRAYSCALE) > 127
    est = fov_mask_from_frames(cv2.imread(str(f))[:, :, ::-1] for f in files)
    assert _iou(est, official) > 0.97
    assert (est & ~official).sum() < 0.005 * official.sum()
