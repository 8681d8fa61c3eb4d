"""Point clouds: back-projection onto a known plane, voxel averaging by hand, PLY files, cloud errors."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geometry.pointcloud import (
    backproject_depth,
    cloud_distance,
    fuse_depth_maps,
    read_ply,
    voxel_downsample,
    write_ply,
)

K = np.array([[100.0, 0.0, 15.5], [0.0, 110.0, 11.5], [0.0, 0.0, 1.0]])


def test_backprojection_by_hand_and_stride_mask():
    depth = np.full((24, 32), 50.0)
    depth[0, 0] = np.nan
    pts, _ = backproject_depth(depth, K)
    assert len(pts) == 24 * 32 - 1
    # pixel (u, v) = (31, 23): x = 50 (31 - 15.5) / 100, y = 50 (23 - 11.5) / 110
    assert pts[-1] == pytest.approx([50 * 15.5 / 100, 50 * 11.5 / 110, 50.0])
    mask = np.zeros((24, 32), bool)
    mask[10:14, 8:16] = True
    pts, _ = backproject_depth(depth, K, mask=mask, stride=2)
    assert len(pts) == 2 * 4  # rows 10, 12 and columns 8, 10, 12, 14
    pts, _ = backproject_depth(depth, K, max_depth=40.0)
    assert len(pts) == 0


def test_fused_plane_lies_on_the_plane_with_colours():
    h, w = 24, 32
    R = Rotation.from_rotvec([0.2, -0.3, 0.1]).as_matrix()
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, :3, :3] = R
    poses[1, :3, 3] = [3.0, -2.0, 5.0]
    # frame 0 sees the plane z = 60 fronto-parallel; frame 1 sees the same plane from its own pose
    n_world, d_world = np.array([0.0, 0.0, 1.0]), 60.0
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(h * w)]))  # camera rays with z = 1
    n_cam = R.T @ n_world
    depth1 = ((d_world - n_world @ poses[1, :3, 3]) / (n_cam @ rays)).reshape(h, w)
    depths = np.stack([np.full((h, w), 60.0), depth1])
    images = np.zeros((2, h, w, 3), np.uint8)
    images[0, ..., 0] = 200
    images[1] = [0, 255, 128]
    pts, cols = fuse_depth_maps(depths, K, poses, images=images)
    assert pts.shape == (2 * h * w, 3) and cols.dtype == np.uint8
    assert np.allclose(pts[:, 2], 60.0)
    assert (cols[: h * w] == [200, 0, 0]).all() and (cols[h * w :] == [0, 255, 128]).all()
    # a NaN pose drops its frame; voxel averaging keeps points on the plane
    poses_nan = poses.copy()
    poses_nan[1] = np.nan
    pts0, _ = fuse_depth_maps(depths, K, poses_nan)
    assert len(pts0) == h * w
    pts_v, _ = fuse_depth_maps(depths, K, poses, voxel_size=2.0)
    assert len(pts_v) < len(pts) and np.allclose(pts_v[:, 2], 60.0)


def test_float_image_colours():
    depth = np.full((2, 2), 10.0)
    image = np.full((2, 2, 3), 0.5, np.float32)
    _, cols = backproject_depth(depth, K, image=image)
    assert (cols == 128).all()


def test_voxel_downsample_by_hand():
    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.5, 0.9], [1.5, 0.2, 0.2], [-0.5, 0.0, 0.0]])
    cols = np.array([[10, 20, 30], [20, 40, 61], [255, 0, 0], [0, 0, 9]], np.uint8)
    out, c = voxel_downsample(pts, cols, 1.0)
    # voxels (-1,0,0), (0,0,0), (1,0,0) in lexicographic order
    assert out == pytest.approx(np.array([[-0.5, 0, 0], [0.2, 0.3, 0.5], [1.5, 0.2, 0.2]]))
    assert c.tolist() == [[0, 0, 9], [15, 30, 46], [255, 0, 0]]  # means 15, 30, 45.5 (rounds to 46)
    out2, c2 = voxel_downsample(pts + 1.0, None, 10.0)  # all in voxel (0, 0, 0)
    assert out2.shape == (1, 3) and out2[0] == pytest.approx(pts.mean(0) + 1.0) and c2 is None


def test_ply_round_trip_binary(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3)) * 50
    cols = rng.integers(0, 256, (100, 3), dtype=np.uint8)
    path = write_ply(tmp_path / "cloud.ply", pts, cols)
    raw = path.read_bytes()
    header_end = raw.index(b"end_header\n") + len(b"end_header\n")
    assert b"format binary_little_endian 1.0" in raw[:header_end]
    assert len(raw) - header_end == 100 * (3 * 4 + 3)
    back, back_cols = read_ply(path)
    assert np.allclose(back, pts.astype(np.float32)) and (back_cols == cols).all()
    assert not list(tmp_path.glob("*.tmp"))  # atomic write left nothing behind
    write_ply(tmp_path / "plain.ply", pts)
    back, back_cols = read_ply(tmp_path / "plain.ply")
    assert back_cols is None and np.allclose(back, pts.astype(np.float32))


def test_read_ascii_ply_with_other_elements(tmp_path):
    text = "\n".join(
        [
            "ply",
            "format ascii 1.0",
            "comment made by hand",
            "element camera 1",
            "property float view_px",
            "property int viewportx",
            "element vertex 2",
            "property float x",
            "property float y",
            "property float z",
            "property uchar red",
            "property uchar green",
            "property uchar blue",
            "element face 1",
            "property list uchar int vertex_indices",
            "end_header",
            "0.5 640",
            "1 2 3 255 0 10",
            "-1.5 0 2.25 1 2 3",
            "3 0 1 1",
        ]
    )
    (tmp_path / "a.ply").write_text(text + "\n")
    pts, cols = read_ply(tmp_path / "a.ply")
    assert pts.tolist() == [[1, 2, 3], [-1.5, 0, 2.25]] and cols.tolist() == [[255, 0, 10], [1, 2, 3]]


def test_read_binary_ply_skips_elements_before_the_vertices(tmp_path):
    header = (
        "ply\nformat binary_big_endian 1.0\nelement face 2\nproperty list uchar int vertex_indices\n"
        "element vertex 2\nproperty double x\nproperty double y\nproperty double z\nend_header\n"
    )
    faces = np.array([3], ">u1").tobytes() + np.array([0, 1, 2], ">i4").tobytes()
    faces += np.array([4], ">u1").tobytes() + np.array([0, 1, 2, 3], ">i4").tobytes()
    verts = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], ">f8").tobytes()
    (tmp_path / "b.ply").write_bytes(header.encode() + faces + verts)
    pts, cols = read_ply(tmp_path / "b.ply")
    assert pts.tolist() == [[1, 2, 3], [4, 5, 6]] and cols is None


def test_read_ply_rejects_non_ply(tmp_path):
    (tmp_path / "x.ply").write_text("hello\n")
    with pytest.raises(ValueError, match="not a PLY"):
        read_ply(tmp_path / "x.ply")


def test_read_sinus_structure_ply(sinus_dir):
    pts, cols = read_ply(sinus_dir / "structure.ply")
    assert pts.shape == (570, 3) and cols is None
    assert pts[0] == pytest.approx([-0.51611453, 0.59833932, 1.7286849])


def test_cloud_distance_known_offset_and_transform():
    g = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3)
    shifted = g + [0.0, 0.0, 0.3]
    d = cloud_distance(shifted, g, threshold=0.5)
    assert d["acc_mean"] == pytest.approx(0.3) and d["comp_median"] == pytest.approx(0.3)
    assert d["fscore"] == 1.0
    assert cloud_distance(shifted, g, threshold=0.2)["precision"] == 0.0
    M = np.eye(4)
    M[2, 3] = -0.3
    assert cloud_distance(shifted, g, transform=M)["chamfer"] == pytest.approx(0.0, abs=1e-12)
    half = cloud_distance(g[:50], g)  # half the reference is missing from the prediction
    assert half["acc_mean"] == 0.0 and half["comp_mean"] > 0.0
