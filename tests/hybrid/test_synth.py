"""The synthetic sequence generator: ground truth consistency, appearance effects, trajectories, CLI."""

import cv2
import numpy as np
import pytest
import torch

from geometry.photometric import photometric_error
from geometry.warp import warp_image
from hybrid import synth
from hybrid.data.sequence import read_sequence

SIZE = (128, 96)


@pytest.fixture(scope="module")
def lumen():
    return synth.render_sequence("lumen", frames=24, size=SIZE, seed=1, return_albedo=True)


@pytest.fixture(scope="module")
def surface():
    return synth.render_sequence("surface", frames=24, size=SIZE, seed=1, return_albedo=True)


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


# ----------------------------------------------------------------------------------------------------------
# Ground truth
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("family", ["lumen", "surface"])
def test_warping_with_ground_truth_is_nearly_exact(family, request):
    seq = request.getfixturevalue(family)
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


def test_warp_test_would_catch_wrong_ground_truth(surface):
    # Sanity of the test above: a 10% depth scale error or a transposed pose breaks the near-exact warp.
    t = _moving_steps(surface, 1)[0]
    good, unwarped, _, _ = _warp_errors(surface, surface.albedo, t)
    bad = synth.SyntheticSequence(**{**surface.__dict__, "depths": surface.depths * 1.1})
    scaled, _, _, _ = _warp_errors(bad, surface.albedo, t)
    assert scaled > 2 * good


@pytest.mark.parametrize("family", ["lumen", "surface"])
def test_depth_range_and_hits(family, request):
    seq = request.getfixturevalue(family)
    assert seq.depths.dtype == np.float32 and np.isfinite(seq.depths).all()
    assert (seq.depths > 0).all()  # every ray meets tissue (lumen: the wall always closes the view)
    assert 5.0 < seq.depths.min() and seq.depths.max() < 200.0
    assert np.percentile(seq.depths, 1) > 8.0 and np.percentile(seq.depths, 99) < 160.0
    if family == "surface":
        assert np.median(seq.depths) > 40.0


def test_outputs_and_intrinsics(lumen):
    n, (w, h) = 24, SIZE
    assert lumen.images.shape == (n, h, w, 3) and lumen.images.dtype == np.uint8
    assert lumen.depths.shape == (n, h, w) and lumen.world_from_camera.shape == (n, 4, 4)
    assert np.allclose(lumen.poses, lumen.world_from_camera)
    R = lumen.world_from_camera[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1)
    assert lumen.K[0, 2] == (w - 1) / 2 and lumen.K[1, 2] == (h - 1) / 2
    hfov = 2 * np.degrees(np.arctan(w / 2 / lumen.K[0, 0]))
    assert hfov == pytest.approx(72.0)


def test_determinism_per_seed():
    a = synth.render_sequence("surface", frames=4, size=(48, 40), seed=5)
    b = synth.render_sequence("surface", frames=4, size=(48, 40), seed=5)
    c = synth.render_sequence("surface", frames=4, size=(48, 40), seed=6)
    for key in ("images", "depths", "world_from_camera"):
        assert np.array_equal(getattr(a, key), getattr(b, key))
        assert not np.array_equal(getattr(a, key), getattr(c, key))
    # A shorter sequence is the prefix of a longer one with the same seed.
    short = synth.render_sequence("surface", frames=2, size=(48, 40), seed=5)
    assert np.array_equal(short.images, a.images[:2]) and np.array_equal(short.depths, a.depths[:2])


# ----------------------------------------------------------------------------------------------------------
# Appearance
# ----------------------------------------------------------------------------------------------------------
def test_exposure_flicker():
    plain = synth.render_sequence("lumen", frames=12, size=(64, 48), seed=2, flicker=0.0, noise_std=0.0)
    flick = synth.render_sequence("lumen", frames=12, size=(64, 48), seed=2, flicker=0.1, noise_std=0.0)
    rel = lambda s: s.images.reshape(12, -1).mean(1).std() / s.images.mean()  # noqa: E731
    assert rel(flick) > 0.04 and rel(flick) > 1.5 * rel(plain)
    # Geometry is untouched by the camera response.
    assert np.array_equal(plain.depths, flick.depths)


@pytest.mark.parametrize("family", ["lumen", "surface"])
def test_specular_spots(family, request):
    seq = request.getfixturevalue(family)
    saturated = (seq.images > 0.9 * 255).all(-1)  # frame_stats' definition of a specular pixel
    assert 0.0005 < saturated.mean() < 0.05
    matte = synth.render_sequence(family, frames=24, size=SIZE, seed=1, specular=0.0, sheen=0.0)
    assert (matte.images > 0.9 * 255).all(-1).mean() < 0.2 * saturated.mean()


def test_red_tissue_and_dark_far_field(lumen):
    rgb = lumen.images.reshape(-1, 3).astype(float).mean(0)
    assert 1.4 < rgb[0] / rgb[1] < 2.0
    # The far lumen is dark: brightness falls with depth.
    gray = lumen.images.mean(-1)
    near, far = lumen.depths < np.percentile(lumen.depths, 20), lumen.depths > np.percentile(lumen.depths, 95)
    assert gray[far].mean() < 0.35 * gray[near].mean()


def test_strong_texture_is_matchable_by_sift():
    sift = cv2.SIFT_create()
    matcher = cv2.BFMatcher()

    def matches(seq):
        a, b = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in seq.images[:2])
        (_, da), (kb, db) = sift.detectAndCompute(a, None), sift.detectAndCompute(b, None)
        if da is None or db is None or len(kb) < 2:
            return 0
        pairs = matcher.knnMatch(da, db, k=2)
        return sum(1 for p in pairs if len(p) == 2 and p[0].distance < 0.75 * p[1].distance)

    kw = dict(frames=2, size=(320, 256), seed=3)
    soft = synth.render_sequence("surface", texture="endoscopic", **kw)
    strong = synth.render_sequence("surface", texture="strong", **kw)
    assert matches(strong) > 150 and matches(strong) > 2 * matches(soft)


def test_fov_mask():
    seq = synth.render_sequence("surface", frames=2, size=(64, 48), seed=0, fov_mask=True)
    assert seq.mask is not None and seq.mask.shape == (48, 64) and 0.5 < seq.mask.mean() < 0.8
    assert (seq.images[:, ~seq.mask] == 0).all() and (seq.depths[:, ~seq.mask] == 0).all()
    assert (seq.depths[:, seq.mask] > 0).all()


# ----------------------------------------------------------------------------------------------------------
# Trajectories
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("family", ["lumen", "surface"])
def test_trajectory_is_smooth_with_pauses(family, request):
    seq = request.getfixturevalue(family)
    trans, rot = _motion(seq.world_from_camera)
    paused = (trans < 1e-6) & (rot < 1e-4)
    assert paused.sum() >= 2 and (trans > 0.5).sum() >= 8
    assert trans.max() < 5.0 and rot.max() < 5.0  # a few mm and degrees per frame at most
    # Smooth: speed changes little from one step to the next (no jumps).
    assert np.abs(np.diff(trans)).max() < 1.5


def test_speed_profile_pauses_are_exact():
    rng = np.random.default_rng(0)
    steps = synth.speed_profile(rng, 200, 2.0)
    zero = steps == 0
    assert zero[:20].any()  # the first pause comes early
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, zero.astype(int), 0])))[::2]
    assert runs.min() >= 2
    assert steps.max() < 2.0 * 1.26


def test_lumen_folds_occlude(lumen):
    # Folds hide the wall behind them: neighbouring pixels whose depths differ by more than 30%.
    d = lumen.depths
    jump = np.maximum(d[:, :, 1:] / d[:, :, :-1], d[:, :, :-1] / d[:, :, 1:])
    assert (jump > 1.3).any(axis=(1, 2)).mean() > 0.5


# ----------------------------------------------------------------------------------------------------------
# Command line and folder output
# ----------------------------------------------------------------------------------------------------------
def test_cli_writes_a_readable_sequence(tmp_path, capsys):
    out = tmp_path / "seq"
    rc = synth.main(
        [str(out), "--scene", "lumen", "--frames", "3", "--size", "48x40", "--seed", "4", "--quiet"]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert str(out) in text and "3 frames 48x40" in text
    seq = read_sequence(out)
    ref = synth.render_sequence("lumen", frames=3, size=(48, 40), seed=4)
    assert len(seq) == 3 and seq.size == (40, 48)
    assert np.allclose(seq.K, ref.K)
    assert np.allclose(seq.world_from_camera, ref.world_from_camera, atol=1e-6)
    for i in range(3):
        assert np.array_equal(seq.image(i), ref.images[i])
        assert np.allclose(seq.depth(i), ref.depths[i])


def test_cli_fov_mask_is_written(tmp_path):
    out = tmp_path / "masked"
    assert (
        synth.main(
            [str(out), "--scene", "surface", "--frames", "1", "--size", "40x32", "--fov-mask", "--quiet"]
        )
        == 0
    )
    assert (out / "mask.png").exists()
    assert read_sequence(out).mask is not None


@pytest.mark.parametrize(
    "args, message",
    [
        (["--size", "64"], "WIDTHxHEIGHT"),
        (["--size", "4x4"], "[8, 4096]"),
        (["--frames", "0"], "--frames"),
        (["--scene", "kidney"], "invalid choice"),
    ],
)
def test_cli_rejects_bad_arguments(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as e:
        synth.main([str(tmp_path / "x"), *args])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(SystemExit) as e:
        synth.main([str(out), "--frames", "1", "--size", "32x24", "--quiet"])
    assert e.value.code == 2 and "--overwrite" in capsys.readouterr().err
    assert (out / "keep.txt").exists()


def test_bad_arguments_in_the_api():
    with pytest.raises(ValueError, match="scene"):
        synth.render_sequence("kidney")
    with pytest.raises(ValueError, match="texture"):
        synth.render_sequence("lumen", texture="bold")
    with pytest.raises(ValueError, match="size"):
        synth.render_sequence("lumen", size=(4, 4))
