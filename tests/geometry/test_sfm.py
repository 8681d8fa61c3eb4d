"""COLMAP through pycolmap: a rendered sequence is reconstructed; models round-trip; failures explain."""

import numpy as np
import pycolmap
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

from geometry.sfm import SfmError, read_colmap_model, run_colmap, saturation_mask, write_colmap_model
from geometry.synthetic import render_sequence
from geometry.trajectory import absolute_trajectory_error, path_length


@pytest.fixture(scope="module")
def strong_surface_sequence():
    return render_sequence(scene="surface", frames=20, size=(320, 256), seed=0, texture="strong")


@pytest.mark.slow
def test_colmap_reconstructs_a_rendered_sequence(strong_surface_sequence, tmp_path):
    seq = strong_surface_sequence
    images, depths, poses, K = seq.images, seq.depths, seq.world_from_camera, seq.K
    res = run_colmap(list(images), K, tmp_path, max_num_features=1024, overlap=5, init_min_tri_angle=8.0)
    assert res.registered_fraction >= 0.9, res.registered
    unregistered = np.setdiff1d(np.arange(len(images)), res.registered)
    assert np.isnan(res.world_from_camera[unregistered]).all()
    ate = absolute_trajectory_error(res.world_from_camera, poses)
    assert ate["rmse"] / path_length(poses[res.registered]) < 0.01, ate
    # the known intrinsics were kept fixed
    cam = next(iter(res.reconstruction.cameras.values()))
    assert cam.model_name == "PINHOLE"
    assert np.allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])

    # observations: our K and world_from_camera reproject the points onto their pixels (pixel centres at
    # integers); a half-pixel convention slip would show as a mean offset of 0.5 px
    residuals, ratios = [], []
    for i in res.registered:
        xy, z = res.observation_depths(i)
        T = res.world_from_camera[i]
        cam_pts = (res.points[res.observations[i][1]] - T[:3, 3]) @ T[:3, :3]
        proj = cam_pts @ K.T
        residuals.append(proj[:, :2] / proj[:, 2:] - xy)
        assert np.allclose(cam_pts[:, 2], z)
        # COLMAP's depth at its points is the true depth up to one scale (the Sim(3) scale)
        ratios.append(ndimage.map_coordinates(depths[i], [xy[:, 1], xy[:, 0]], order=1) / z)
    residuals = np.concatenate(residuals)
    assert np.abs(residuals.mean(0)).max() < 0.1
    assert np.median(np.linalg.norm(residuals, axis=1)) < 0.5
    ratios = np.concatenate(ratios)
    assert np.median(ratios) == pytest.approx(ate["scale"], rel=0.02)
    assert np.median(np.abs(ratios / np.median(ratios) - 1)) < 0.01


@pytest.mark.slow
def test_colmap_self_calibration_recovers_the_focal_length(strong_surface_sequence, tmp_path):
    seq = strong_surface_sequence
    K_true = seq.K
    h, w = seq.images[0].shape[:2]
    # a generator: frames are written one at a time
    res = run_colmap(
        (im for im in seq.images), None, tmp_path, max_num_features=1024, overlap=5, init_min_tri_angle=8.0
    )
    assert res.self_calibrated and res.camera_model == "SIMPLE_RADIAL"
    assert res.registered_fraction >= 0.9, res.registered
    # COLMAP starts at focal 1.2 * max(W, H) = 384 px, far from the truth: bundle adjustment moved it there
    assert res.K[0, 0] == pytest.approx(K_true[0, 0], rel=0.02) and res.K[1, 1] == res.K[0, 0]
    # principal point fixed at the image centre: (W - 1) / 2 with pixel centres at integers, exactly
    assert res.K[0, 2] == (w - 1) / 2 and res.K[1, 2] == (h - 1) / 2 and res.K[2].tolist() == [0, 0, 1]
    cam = next(iter(res.reconstruction.cameras.values()))
    assert np.array_equal(res.camera_params, cam.params) and res.camera_params[1:3].tolist() == [w / 2, h / 2]
    assert res.extra_params.shape == (1,) and res.extra_params[0] == res.camera_params[3]
    assert abs(res.extra_params[0]) < 0.02  # the renderer has no lens distortion
    ate = absolute_trajectory_error(res.world_from_camera, seq.world_from_camera)
    assert ate["rmse"] / path_length(seq.world_from_camera[res.registered]) < 0.02, ate
    # the estimated K (with k1) reprojects the points onto their observations, pixel centres at integers
    residuals = []
    for i in res.registered:
        xy, _ = res.observation_depths(i)
        T = res.world_from_camera[i]
        cam_pts = (res.points[res.observations[i][1]] - T[:3, 3]) @ T[:3, :3]
        uv = cam_pts[:, :2] / cam_pts[:, 2:]
        uv = uv * (1 + res.extra_params[0] * (uv**2).sum(1, keepdims=True))  # SIMPLE_RADIAL
        residuals.append(uv * res.K[0, 0] + res.K[:2, 2] - xy)
    residuals = np.concatenate(residuals)
    assert np.abs(residuals.mean(0)).max() < 0.1 and np.median(np.linalg.norm(residuals, axis=1)) < 0.5


def test_write_colmap_model_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    K = np.array([[250.0, 0.0, 159.5], [0.0, 260.0, 127.0], [0.0, 0.0, 1.0]])
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, (5, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 20, (5, 3))
    poses[3] = np.nan  # an unregistered frame is left out
    points = rng.normal(0, 30, (50, 3))
    colours = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    names = [f"frame{i}.png" for i in range(5)]
    write_colmap_model(tmp_path / "model", K, (320, 256), poses, points, colours, names)
    assert {p.name for p in (tmp_path / "model").iterdir()} >= {"cameras.bin", "images.bin", "points3D.bin"}

    rec = pycolmap.Reconstruction(tmp_path / "model")
    assert rec.num_reg_images() == 4 and rec.num_points3D() == 50
    cam = rec.cameras[1]
    assert (cam.model_name, cam.width, cam.height) == ("PINHOLE", 320, 256)
    assert np.allclose(cam.params, [250.0, 260.0, 160.0, 127.5])  # COLMAP's centre-at-0.5 convention
    for image in rec.images.values():
        i = names.index(image.name)
        cam_from_world = np.eye(4)
        cam_from_world[:3] = image.cam_from_world().matrix()
        assert np.allclose(np.linalg.inv(cam_from_world), poses[i], atol=1e-9)
    back = read_colmap_model(tmp_path / "model", names)
    assert back.registered.tolist() == [0, 1, 2, 4]
    assert np.allclose(back.K, K) and back.size == (320, 256)
    assert np.allclose(back.world_from_camera[back.registered], poses[back.registered], atol=1e-9)
    order = np.argsort(back.point_ids)
    assert np.allclose(back.points[order], points) and (back.colours[order] == colours).all()

    write_colmap_model(tmp_path / "text", K, (320, 256), poses[:2], text=True)
    assert (tmp_path / "text" / "images.txt").exists()
    assert pycolmap.Reconstruction(tmp_path / "text").num_reg_images() == 2


def test_featureless_images_raise_sfm_error_with_a_reason(tmp_path):
    images = [np.full((64, 80, 3), 120, np.uint8) for _ in range(4)]
    K = np.array([[80.0, 0, 39.5], [0, 80.0, 31.5], [0, 0, 1]])
    with pytest.raises(SfmError, match="features per image"):
        run_colmap(images, K, tmp_path)


def test_saturation_mask_covers_highlights_and_their_halo():
    im = np.full((20, 30, 3), 100, np.uint8)
    im[8:11, 10:13] = 250  # a highlight
    im[2, 25] = (255, 255, 120)  # bright but not white: not a highlight
    keep = saturation_mask(im, grow=2)
    assert not keep[8:11, 8:15].any() and not keep[6:13, 10:13].any()  # the highlight, grown by 2 px
    assert keep[2, 25] and keep[6, 8] and keep.sum() > 20 * 30 - 7 * 7  # a disc, not a box


def test_no_features_on_highlights_or_outside_the_view(strong_surface_sequence, tmp_path):
    images = strong_surface_sequence.images[:4].copy()
    images[:, 100:140, 140:180] = 255  # a highlight in every frame
    view = np.ones(images.shape[1:3], bool)
    view[:, :40] = False
    try:
        run_colmap(list(images), strong_surface_sequence.K, tmp_path, mask=view, mask_saturated=True)
    except SfmError:
        pass  # only the features matter here
    db = pycolmap.Database.open(str(tmp_path / "database.db"))
    try:
        keypoints = [db.read_keypoints(image.image_id) for image in db.read_all_images()]
    finally:
        db.close()
    xy = np.concatenate(keypoints)[:, :2] - 0.5  # COLMAP: pixel centres at +0.5
    assert len(xy) > 200
    inside_highlight = (xy[:, 0] > 138) & (xy[:, 0] < 182) & (xy[:, 1] > 98) & (xy[:, 1] < 142)
    assert not inside_highlight.any() and (xy[:, 0] >= 39).all()
    with pytest.raises(ValueError, match="as arrays"):
        run_colmap(tmp_path, strong_surface_sequence.K, tmp_path / "w", mask_saturated=True)


def test_bad_inputs_are_reported(tmp_path):
    K = np.eye(3)
    with pytest.raises(ValueError, match="RGB uint8"):
        run_colmap([np.zeros((8, 8), np.uint8)], K, tmp_path)
    with pytest.raises(ValueError, match="camera_model must be"):
        run_colmap([np.zeros((8, 8, 3), np.uint8)], None, tmp_path, camera_model="OPENCV_FISHEYE")
    with pytest.raises(ValueError, match="fixed PINHOLE"):
        run_colmap([np.zeros((8, 8, 3), np.uint8)], K, tmp_path, camera_model="SIMPLE_RADIAL")
    with pytest.raises(ValueError, match="2 image names for 1 images"):
        run_colmap([np.zeros((8, 8, 3), np.uint8)], K, tmp_path, image_names=["a.png", "b.png"])
    with pytest.raises(ValueError, match="skew"):
        write_colmap_model(tmp_path, np.array([[1.0, 0.1, 0], [0, 1, 0], [0, 0, 1]]), (8, 8), np.eye(4)[None])
