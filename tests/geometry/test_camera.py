import numpy as np
import pytest
import torch

from geometry.camera import (
    axis_angle_to_matrix,
    backproject,
    compose,
    crop_intrinsics,
    inverse_se3,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    orthonormalize,
    pose_from_axis_angle,
    project,
    quaternion_to_matrix,
    read_tum,
    resize_intrinsics,
    scale_intrinsics,
    scale_pixels,
    sweep_span,
    transform_points,
    write_tum,
)


def _K(fx=200.0, fy=210.0, cx=159.5, cy=127.5):
    return torch.tensor([[[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]])


def test_backproject_project_round_trip():
    K = _K()
    depth = torch.rand(2, 1, 8, 10) * 100 + 10
    pts = backproject(depth, K.expand(2, 3, 3))
    assert pts.shape == (2, 3, 8, 10)
    assert torch.allclose(pts[:, 2:], depth)
    pix, z = project(pts.reshape(2, 3, -1), K.expand(2, 3, 3))
    ys, xs = torch.meshgrid(torch.arange(8.0), torch.arange(10.0), indexing="ij")
    expected = torch.stack([xs, ys], -1).reshape(1, -1, 2)
    assert torch.allclose(pix, expected.expand(2, -1, -1), atol=1e-3)
    assert torch.allclose(z, depth.reshape(2, -1))


def test_project_by_hand():
    K = _K(100.0, 100.0, 50.0, 40.0)
    pix, z = project(torch.tensor([[[10.0], [-20.0], [50.0]]]), K)
    assert torch.allclose(pix[0, 0], torch.tensor([50 + 100 * 10 / 50, 40 - 100 * 20 / 50]))
    assert z.item() == 50.0


def test_resize_keeps_relative_projection():
    # A 3D point projects to the same spot (relative to the image) after resizing; pixel-centre convention.
    K = _K()
    src_hw, dst_hw = (256, 320), (128, 200)
    K2 = resize_intrinsics(K, src_hw, dst_hw)
    X = torch.tensor([[[13.0], [-7.0], [60.0]]])
    p1, _ = project(X, K)
    p2, _ = project(X, K2)
    sx, sy = dst_hw[1] / src_hw[1], dst_hw[0] / src_hw[0]
    expected = torch.stack([(p1[..., 0] + 0.5) * sx - 0.5, (p1[..., 1] + 0.5) * sy - 0.5], -1)
    assert torch.allclose(p2, expected, atol=1e-4)
    # numpy input works the same
    assert np.allclose(scale_intrinsics(K[0].numpy(), sx, sy), K2[0].numpy())


def test_crop_shifts_principal_point():
    K = _K()
    Kc = crop_intrinsics(K, 30, 12)
    X = torch.tensor([[[5.0], [3.0], [40.0]]])
    assert torch.allclose(project(X, Kc)[0], project(X, K)[0] - torch.tensor([30.0, 12.0]))


def test_axis_angle_round_trip_and_orthonormal():
    torch.manual_seed(0)
    aa = torch.randn(16, 3) * 0.8
    R = axis_angle_to_matrix(aa)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(16, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(16), atol=1e-5)
    assert torch.allclose(matrix_to_axis_angle(R), aa, atol=1e-4)
    # a drifted matrix (chained products, noise) comes back to the nearest rotation
    noisy = R + 1e-3 * torch.randn_like(R)
    Rn = orthonormalize(noisy)
    assert torch.allclose(Rn @ Rn.transpose(1, 2), torch.eye(3).expand(16, 3, 3), atol=1e-5)
    assert (Rn - R).abs().max() < 5e-3


def test_rodrigues_by_hand():
    R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, np.pi / 2]]))
    assert torch.allclose(R[0] @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)


def test_inverse_and_compose():
    torch.manual_seed(1)
    T = pose_from_axis_angle(torch.randn(4, 3), torch.randn(4, 3) * 10)
    assert torch.allclose(compose(inverse_se3(T), T), torch.eye(4).expand(4, 4, 4), atol=1e-5)
    X = torch.randn(4, 3, 5)
    assert torch.allclose(transform_points(inverse_se3(T), transform_points(T, X)), X, atol=1e-4)
    with pytest.raises(ValueError, match="B,4,4"):
        transform_points(T[:, :3], X)


def test_quaternion_conventions():
    # 90 degrees about z: q = (0, 0, sin45, cos45) in x, y, z, w order
    q = np.array([[0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]])
    R = quaternion_to_matrix(q)[0]
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-9)
    assert np.allclose(matrix_to_quaternion(R[None]), q)


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    T = pose_from_axis_angle(
        torch.tensor(rng.normal(size=(5, 3))), torch.tensor(rng.normal(size=(5, 3)) * 30)
    )
    path = tmp_path / "poses.txt"
    write_tum(path, T.numpy())
    stamps, T2 = read_tum(path)
    assert np.allclose(stamps, np.arange(5))
    assert np.allclose(T2, T.numpy(), atol=1e-7)


def test_tum_bad_line_names_file(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text("0 1 2 3 0 0 0\n")
    with pytest.raises(ValueError, match=r"poses.txt:1"):
        read_tum(path)


def test_sweep_span_by_hand():
    """A sideways move of t mm shifts every pixel by f t / d: between planes at 10 and 20 mm, f t (1/10 - 1/20)."""
    K = torch.tensor([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    sideways = torch.eye(4).repeat(3, 1, 1)
    sideways[0, 0, 3] = 2.0  # 50 * 2 * 0.05 = 5 px at every pixel
    sideways[1, 1, 3] = -0.4  # 1 px
    sideways[2, :3, :3] = axis_angle_to_matrix(torch.tensor([[0.0, 0.05, 0.0]]))[0]  # a turn: no parallax
    span = sweep_span(K, sideways, 10.0, 20.0, (24, 32), grid_step=2)
    assert torch.allclose(span, torch.tensor([5.0, 1.0, 0.0], dtype=span.dtype), atol=1e-6)
    # moving forward: no parallax at the principal point, growing with the distance from it
    forward = torch.eye(4)[None].clone()
    forward[0, 2, 3] = -2.0
    assert 0 < sweep_span(K, forward, 10.0, 20.0, (24, 32))[0] < 5.0
    with pytest.raises(ValueError, match="3,3"):
        sweep_span(K[None], sideways, 10.0, 20.0, (24, 32))


def test_scale_pixels_moves_points_as_the_intrinsics_move_the_principal_point():
    K = np.array([[100.0, 0, 47.5], [0, 90.0, 31.5], [0, 0, 1]])
    sx, sy = 0.5, 0.25
    K2 = scale_intrinsics(K, sx, sy)
    X = np.array([[3.0, -2.0, 20.0], [0.0, 0.0, 5.0]])
    before = (X @ K.T)[:, :2] / X[:, 2:]
    after = (X @ K2.T)[:, :2] / X[:, 2:]
    np.testing.assert_allclose(scale_pixels(before, sx, sy), after)
    np.testing.assert_allclose(scale_pixels(scale_pixels(before, sx, sy), 1 / sx, 1 / sy), before)
    np.testing.assert_allclose(scale_pixels([0.0, 0.0], 2.0, 2.0), [0.5, 0.5])  # pixel 0 spans -0.5..0.5
