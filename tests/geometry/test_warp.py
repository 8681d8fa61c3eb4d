import pytest
import torch

from geometry.camera import pose_from_axis_angle
from geometry.warp import (
    near_light_gain,
    plane_sweep_grid,
    plane_sweep_warp,
    project_to_source,
    warp_image,
    warp_mask,
    warp_sources,
)


def _K(B=1, f=80.0, cx=31.5, cy=23.5):
    return torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]]).expand(B, 3, 3).clone()


def _translation(tx=0.0, ty=0.0, tz=0.0, B=1):
    T = torch.eye(4).repeat(B, 1, 1)
    T[:, :3, 3] = torch.tensor([tx, ty, tz])
    return T


@pytest.mark.parametrize("B", [1, 2, 3])
def test_pure_translation_moves_pixels_by_known_amount(B):
    # Camera shifted by tx mm, plane at depth d: every pixel moves f * tx / d to the left in the source.
    H, W, f, d, tx = 48, 64, 80.0, 40.0, 2.0
    depth = torch.full((B, 1, H, W), d)
    pix, z = project_to_source(depth, _translation(tx, B=B), _K(B, f))
    shift = f * tx / d  # 4 pixels
    assert torch.allclose(pix[..., 0] - torch.arange(W).float(), torch.full((B, H, W), shift), atol=1e-4)
    assert torch.allclose(z, torch.full_like(z, d))
    # An integer shift makes the warp an exact copy of shifted columns.
    src = torch.rand(B, 3, H, W)
    warped, valid = warp_image(src, depth, _translation(tx, B=B), _K(B, f))
    s = int(shift)
    assert torch.allclose(warped[..., : W - s], src[..., s:], atol=1e-5)
    assert valid[..., : W - s].all() and not valid[..., W - s :].any()


def test_warp_matches_hand_projection_with_rotation():
    torch.manual_seed(0)
    H, W = 24, 32
    K = _K(1, 50.0, 15.5, 11.5)
    T = pose_from_axis_angle(torch.tensor([[0.05, -0.1, 0.02]]), torch.tensor([[1.0, -2.0, 3.0]]))
    depth = torch.rand(1, 1, H, W) * 50 + 20
    pix, _ = project_to_source(depth, T, K)
    v, u = 7, 19
    p = torch.tensor([u, v, 1.0])
    X = depth[0, 0, v, u] * torch.linalg.inv(K[0]) @ p
    Xs = T[0, :3, :3] @ X + T[0, :3, 3]
    q = K[0] @ Xs
    assert torch.allclose(pix[0, v, u], q[:2] / q[2], atol=1e-4)


def test_points_behind_camera_are_invalid():
    depth = torch.full((1, 1, 8, 8), 5.0)
    _, valid = warp_image(torch.rand(1, 1, 8, 8), depth, _translation(tz=-10.0), _K(1, 10.0, 3.5, 3.5))
    assert not valid.any()


def test_warp_gradients_reach_depth_and_pose():
    torch.manual_seed(0)
    H, W = 12, 16
    src = torch.rand(1, 3, H, W, dtype=torch.float64)
    depth = (torch.rand(1, 1, H, W, dtype=torch.float64) * 10 + 20).requires_grad_()
    aa = torch.tensor([[0.01, 0.02, 0.0]], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([[0.5, 0.2, 0.1]], dtype=torch.float64, requires_grad=True)
    warped, _ = warp_image(src, depth, pose_from_axis_angle(aa, t), _K(1, 20.0, 7.5, 5.5).double())
    warped.sum().backward()
    assert depth.grad.abs().sum() > 0 and aa.grad.abs().sum() > 0 and t.grad.abs().sum() > 0


def test_warp_gradcheck_small_double():
    torch.manual_seed(0)
    src = torch.rand(1, 1, 5, 6, dtype=torch.float64)
    K = _K(1, 6.0, 2.5, 2.0).double()
    T = pose_from_axis_angle(torch.tensor([[0.01, 0.0, 0.02]]), torch.tensor([[0.3, 0.1, 0.0]])).double()
    depth = (torch.rand(1, 1, 5, 6, dtype=torch.float64) + 9.3).requires_grad_()
    assert torch.autograd.gradcheck(lambda d: warp_image(src, d, T, K)[0], (depth,), atol=1e-6)


def test_plane_sweep_agrees_with_per_plane_warp():
    torch.manual_seed(0)
    B, C, H, W = 2, 4, 12, 16
    feat = torch.rand(B, C, H, W)
    K = _K(B, 20.0, 7.5, 5.5)
    T = pose_from_axis_angle(torch.randn(B, 3) * 0.05, torch.randn(B, 3))
    planes = torch.linspace(10, 60, 5)
    warped, valid = plane_sweep_warp(feat, planes, T, K)
    assert warped.shape == (B, 5, C, H, W) and valid.shape == (B, 5, 1, H, W)
    for i, d in enumerate(planes):
        w_i, v_i = warp_image(feat, torch.full((B, 1, H, W), float(d)), T, K, padding_mode="zeros")
        assert torch.allclose(warped[:, i], w_i, atol=1e-5)
        assert torch.equal(valid[:, i], v_i)


def test_plane_sweep_grid_per_batch_planes_and_shape_errors():
    K = _K(2)
    T = _translation(1.0, B=2)
    grid, valid = plane_sweep_grid(torch.tensor([[10.0, 20.0], [30.0, 40.0]]), T, K, 48, 64)
    assert grid.shape == (2, 2, 48, 64, 2) and valid.dtype == torch.bool
    with pytest.raises(ValueError, match="depth_planes"):
        plane_sweep_grid(torch.ones(3, 2), T, K, 48, 64)
    with pytest.raises(ValueError, match="B,3,3"):
        warp_image(torch.rand(1, 3, 4, 4), torch.ones(1, 1, 4, 4), _translation(), torch.eye(3))


def test_near_light_gain_hand_values_and_scale_invariance():
    # Camera moved 4 mm toward a plane at 40 mm: the centre pixel's distance goes 40 -> 36.
    H, W = 48, 64
    depth = torch.full((2, 1, H, W), 40.0)
    T = _translation(tz=-4.0, B=2)
    gain = near_light_gain(depth, T, _K(2), exponent=1.0)
    assert gain.shape == (2, 1, H, W)
    assert torch.allclose(gain[:, 0, 23:25, 31:33], torch.tensor(36.0 / 40.0), atol=1e-3)
    # Off-axis pixels: r_src / r_tgt by hand.
    v, u = 5, 60
    X = 40.0 * torch.linalg.inv(_K()[0]) @ torch.tensor([u, v, 1.0])
    expected = ((X + torch.tensor([0.0, 0.0, -4.0])).norm() / X.norm()) ** 0.9
    assert torch.allclose(near_light_gain(depth, T, _K(2), 0.9)[0, 0, v, u], expected, atol=1e-5)
    # Depth and translation scaled together (the monocular ambiguity) leave it unchanged.
    assert torch.allclose(
        near_light_gain(depth * 3, _translation(tz=-12.0, B=2), _K(2), 1.0), gain, atol=1e-5
    )
    assert torch.allclose(
        near_light_gain(depth, torch.eye(4).repeat(2, 1, 1), _K(2), 1.0), torch.ones_like(gain)
    )


def _render_lit_plane(camera_z: float, d: float, H: int, W: int, K: torch.Tensor) -> torch.Tensor:
    """A textured plane z = d lit by a point light at a camera at (0, 0, camera_z): radiance albedo / r^2,
    displayed with gamma 2. ``1,1,H,W``."""
    pix = torch.stack(torch.meshgrid(torch.arange(W).float(), torch.arange(H).float(), indexing="xy"), -1)
    rays = torch.cat([pix, torch.ones(H, W, 1)], -1) @ torch.linalg.inv(K[0]).T
    pts = rays * (d - camera_z)
    albedo = 0.6 + 0.3 * torch.sin(pts[..., 0] / 3.0) * torch.cos(pts[..., 1] / 4.0)
    return (400.0 * albedo / (pts**2).sum(-1)).sqrt()[None, None]


def test_near_light_gain_undoes_the_brightening_of_an_approached_surface():
    H, W, d, step = 48, 64, 30.0, 3.0
    K = _K()
    target = _render_lit_plane(0.0, d, H, W, K)
    source = _render_lit_plane(step, d, H, W, K)  # the camera moved 3 mm closer: everything is brighter
    depth = torch.full((1, 1, H, W), d)
    T = _translation(tz=-step)
    warped, valid = warp_image(source, depth, T, K)
    inner = valid.bool() & (torch.arange(W) > 4) & (torch.arange(W) < W - 5)
    before = (warped - target).abs()[inner].mean()
    after = (warped * near_light_gain(depth, T, K, exponent=1.0) - target).abs()[inner].mean()
    assert before > 0.03  # 10% brighter
    assert after < 0.1 * before


def test_near_light_gain_gradcheck_small_double():
    K = _K(1, 6.0, 2.5, 2.0).double()
    T = pose_from_axis_angle(torch.tensor([[0.01, 0.0, 0.02]]), torch.tensor([[0.3, 0.1, -0.5]])).double()
    depth = (torch.rand(1, 1, 4, 5, dtype=torch.float64) + 9.3).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: near_light_gain(x, T, K, 1.1), (depth,), atol=1e-6)


def test_warp_mask_marks_the_samples_that_read_an_unusable_source_pixel():
    # Pixels move 4 px (tx = 2 mm at 40 mm, f = 80): target column x reads source column x + 4.
    H, W = 48, 64
    depth = torch.full((1, 1, H, W), 40.0)
    usable = torch.ones(1, 1, H, W, dtype=torch.bool)
    usable[..., 30] = False  # a highlight column in the source
    seen = warp_mask(usable, depth, _translation(2.0), _K())
    assert seen.shape == (1, 1, H, W) and seen.dtype == torch.bool
    assert not seen[..., 26].any() and seen[..., 25].all() and seen[..., 27].all()
    assert not seen[..., W - 4 :].any()  # outside the source
    # half a pixel: both bilinear taps must be usable
    seen = warp_mask(usable, torch.full((1, 1, H, W), 40.0 / 4.5 * 4), _translation(2.0), _K())
    assert not seen[..., 26].any() and not seen[..., 25].any() and seen[..., 24].all()


def test_warp_sources_stacks_the_single_warps_with_their_gain_and_masks():
    torch.manual_seed(0)
    B, S, H, W = 2, 2, 24, 32
    sources = torch.rand(B, S, 3, H, W)
    depth = torch.rand(B, 1, H, W) * 10 + 30
    poses = torch.stack([_translation(1.0, tz=-2.0, B=B), _translation(-1.0, tz=1.0, B=B)], 1)
    K = _K(B, 30.0, 15.5, 11.5)
    usable = torch.rand(B, S, 1, H, W) > 0.1
    warped, valid = warp_sources(sources, depth, poses, K, 1.0, usable)
    assert warped.shape == (B, S, 3, H, W) and valid.shape == (B, S, 1, H, W)
    for j in range(S):
        w, v = warp_image(sources[:, j], depth, poses[:, j], K)
        assert torch.allclose(warped[:, j], w * near_light_gain(depth, poses[:, j], K, 1.0))
        assert torch.equal(valid[:, j].bool(), v.bool() & warp_mask(usable[:, j], depth, poses[:, j], K))
    plain, all_valid = warp_sources(sources, depth, poses, K)
    assert torch.allclose(plain[:, 1], warp_image(sources[:, 1], depth, poses[:, 1], K)[0])
    assert valid.sum() < all_valid.sum()
    with pytest.raises(ValueError, match="B,S,C,H,W"):
        warp_sources(sources[:, 0], depth, poses, K)
