"""Sinus SfM folder reader: a tiny hand-made folder (always) and the real sequence in shared/ (when present)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from geometry.camera import matrix_to_quaternion, quaternion_to_matrix
from hybrid.data.readers import read_sequence
from hybrid.data.sinus import is_sinus_folder, read_sinus
from hybrid.errors import SequenceError


# ----------------------------------------------------------------------------------------------------------
# A tiny folder in the same format, with known answers
# ----------------------------------------------------------------------------------------------------------
def _motion_yaml(centres: np.ndarray, quats_xyzw: np.ndarray) -> str:
    out = ["header: ", "  seq: 0", "  stamp: 0.000000000", "  frame_id: ", "poses[]:"]
    for i, (c, q) in enumerate(zip(centres, quats_xyzw)):
        out += [f"  poses[{i}]: ", "    position: "]
        out += [f"      {k}: {v:.9g}" for k, v in zip("xyz", c)]
        out += ["    orientation: "]
        out += [f"      {k}: {v:.9g}" for k, v in zip("xyzw", q)]
    return "\n".join(out) + "\n"


def _write_ply(path: Path, points: np.ndarray) -> None:
    head = ["ply", "format ascii 1.0", "comment PCL generated", f"element vertex {len(points)}"]
    head += ["property float x", "property float y", "property float z", "element camera 1"]
    head += [f"property float p{i}" for i in range(3)] + ["end_header"]
    body = [" ".join(f"{v:.9g}" for v in p) for p in points] + ["0 0 0"]
    path.write_text("\n".join(head + body) + "\n")


@pytest.fixture
def tiny(tmp_path):
    """3 frames 40x30, 2 points; camera 1 sits 0.5 units right of camera 0, rotated 10 degrees about y."""
    root = tmp_path / "bag_1_seg"
    root.mkdir()
    ids = [120, 121, 122]
    for i in ids:
        cv2.imwrite(str(root / f"{i:08d}.jpg"), np.full((30, 40, 3), 100, np.uint8))
    (root / "camera_intrinsics_per_view").write_text("30.5\n31\n19.25\n14.5\n")
    a = np.deg2rad(10)
    R1 = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    Rs = np.stack([np.eye(3), R1, np.eye(3)])
    centres = np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.2, -0.1]])
    (root / "motion.yaml").write_text(_motion_yaml(centres, matrix_to_quaternion(Rs)))
    points = np.array([[0.1, 0.2, 2.0], [-0.3, 0.0, 3.0]])
    _write_ply(root / "structure.ply", points)
    (root / "view_indexes_per_point").write_text("-1\n120\n121\n-1\n121\n122\n")
    (root / "visible_view_indexes").write_text("\n".join(map(str, ids)) + "\n")
    mask = np.zeros((30, 40), np.uint8)
    mask[2:28, 5:35] = 255
    cv2.imwrite(str(root / "undistorted_mask.bmp"), mask)
    return root, Rs, centres, points


def test_tiny_folder(tiny):
    root, Rs, centres, points = tiny
    assert is_sinus_folder(root)
    rec = read_sinus(root)
    seq = rec.sequence
    assert len(seq) == 3 and seq.size == (30, 40) and seq.units == "sfm"
    np.testing.assert_array_equal(rec.frame_ids, [120, 121, 122])
    np.testing.assert_array_equal(seq.K, [[30.5, 0, 19.25], [0, 31, 14.5], [0, 0, 1]])
    np.testing.assert_allclose(seq.world_from_camera[:, :3, :3], Rs, atol=1e-8)
    np.testing.assert_allclose(seq.world_from_camera[:, :3, 3], centres, atol=1e-9)
    np.testing.assert_allclose(rec.points_world, points, atol=1e-8)
    assert [v.tolist() for v in rec.visibility] == [[0, 1], [1, 2]]
    assert seq.mask.sum() == 26 * 30

    obs = rec.observations()
    np.testing.assert_array_equal(obs.frame, [0, 1, 1, 2])
    np.testing.assert_array_equal(obs.point, [0, 0, 1, 1])
    # by hand: camera point = R^T (X - c); frame 1 sees point 0 at R1^T ([0.1, 0.2, 2] - [0.5, 0, 0])
    x = Rs[1].T @ (points[0] - centres[1])
    np.testing.assert_allclose(obs.z[1], x[2])
    np.testing.assert_allclose(obs.xy[1], [30.5 * x[0] / x[2] + 19.25, 31 * x[1] / x[2] + 14.5])
    np.testing.assert_allclose(obs.z[0], 2.0)
    assert read_sequence(root).units == "sfm"  # detected by read_sequence too


@pytest.mark.parametrize(
    "text, K",
    [
        ("30.5\n31\n19.25\n14.5\n" * 3, [30.5, 31, 19.25, 14.5]),  # fx fy cx cy, one number a line
        ("30.5 31 19.25 14.5\n" * 2, [30.5, 31, 19.25, 14.5]),  # fx fy cx cy a line
        ("30.5 19.25 14.5\n" * 3, [30.5, 30.5, 19.25, 14.5]),  # f cx cy a line, one per view
        ("30.5\n19.25\n14.5\n" * 3, [30.5, 30.5, 19.25, 14.5]),  # f cx cy, one number a line
        # 12 numbers fit groups of 3 and of 4; only groups of 3 make the views agree
        ("30.5\n19.25\n14.5\n" * 4, [30.5, 30.5, 19.25, 14.5]),
    ],
)
def test_both_intrinsics_layouts(tiny, text, K):
    root = tiny[0]
    (root / "camera_intrinsics_per_view").write_text(text)
    fx, fy, cx, cy = K
    np.testing.assert_array_equal(read_sinus(root).sequence.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


def _break(root: Path, case: str) -> str:
    if case == "intrinsics count":  # 5 numbers: neither groups of 4 nor of 3
        (root / "camera_intrinsics_per_view").write_text("30\n31\n19\n14\n2\n")
        return "camera_intrinsics_per_view"
    if case == "intrinsics ragged":
        (root / "camera_intrinsics_per_view").write_text("30 19 14\n30 31 19 14\n")
        return "camera_intrinsics_per_view"
    if case == "intrinsics off image":  # f cx cy with the principal point outside the 40x30 frames
        (root / "camera_intrinsics_per_view").write_text("30 90 14\n")
        return "camera_intrinsics_per_view"
    if case == "intrinsics differ":
        (root / "camera_intrinsics_per_view").write_text("30\n31\n19\n14\n30\n31\n20\n14\n")
        return "camera_intrinsics_per_view"
    if case == "pose count":
        text = (root / "motion.yaml").read_text()
        (root / "motion.yaml").write_text(text[: text.index("  poses[2]")])
        return "motion.yaml"
    if case == "pose incomplete":
        text = (root / "motion.yaml").read_text()
        (root / "motion.yaml").write_text(text.replace("      w:", "      v:", 1))
        return "motion.yaml"
    if case == "block count":
        (root / "view_indexes_per_point").write_text("-1\n120\n121\n")
        return "view_indexes_per_point"
    if case == "unknown frame":
        (root / "view_indexes_per_point").write_text("-1\n120\n999\n-1\n121\n")
        return "view_indexes_per_point"
    if case == "binary ply":
        text = (root / "structure.ply").read_text()
        (root / "structure.ply").write_text(
            text.replace("format ascii 1.0", "format binary_little_endian 1.0")
        )
        return "structure.ply"
    if case == "missing image":
        (root / "00000121.jpg").unlink()
        return "121"
    if case == "missing ply":
        (root / "structure.ply").unlink()
        return "structure.ply"
    raise AssertionError(case)


@pytest.mark.parametrize(
    "case",
    [
        "intrinsics count",
        "intrinsics ragged",
        "intrinsics off image",
        "intrinsics differ",
        "pose count",
        "pose incomplete",
        "block count",
        "unknown frame",
        "binary ply",
        "missing image",
        "missing ply",
    ],
)
def test_tiny_folder_errors(tiny, case):
    named = _break(tiny[0], case)
    with pytest.raises(SequenceError) as info:
        read_sinus(tiny[0])
    assert named in str(info.value), str(info.value)


# ----------------------------------------------------------------------------------------------------------
# The real sequence
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sinus(sinus_dir):
    return read_sinus(sinus_dir)


def _inside(seq, obs) -> np.ndarray:
    """Observation in front of the camera, inside the frame and inside the field-of-view mask."""
    H, W = seq.size
    xy = np.round(obs.xy).astype(int)
    ok = (obs.z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
    ok[ok] = seq.mask[xy[ok, 1], xy[ok, 0]]
    return ok


def test_sinus_frames_and_intrinsics(sinus, sinus_dir):
    seq = sinus.sequence
    assert len(seq) == 35 and seq.size == (1080, 1920) and seq.units == "sfm"
    np.testing.assert_array_equal(sinus.frame_ids, np.arange(4584, 4619))
    assert [p.name for p in seq.images[:2]] == ["00004584.jpg", "00004585.jpg"]
    image = seq.image(0)
    assert image.shape == (1080, 1920, 3) and image.dtype == np.uint8
    assert image[..., 0].mean() > image[..., 1].mean()  # pink-red tissue: RGB order is right
    fx, fy, cx, cy = (float(v) for v in (sinus_dir / "camera_intrinsics_per_view").read_text().split())
    np.testing.assert_array_equal(seq.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    assert 0.38 < seq.mask.mean() < 0.40  # README: about 39% of pixels
    assert not seq.mask[0, 0] and seq.mask[540, 960]

    small = seq.resized(320, 180)
    assert small.image(3).shape == (180, 320, 3) and small.mask.shape == (180, 320)
    s = 320 / 1920
    np.testing.assert_allclose(
        small.K, [[fx * s, 0, (cx + 0.5) * s - 0.5], [0, fy * s, (cy + 0.5) * s - 0.5], [0, 0, 1]]
    )
    assert read_sequence(sinus_dir).size == (1080, 1920)


def test_sinus_sfm_points_project_into_the_view(sinus):
    seq = sinus.sequence
    assert sinus.points_world.shape == (570, 3) and len(sinus.visibility) == 570
    obs = sinus.observations()
    assert (obs.z > 0).mean() > 0.99
    assert _inside(seq, obs).mean() > 0.99
    # README: 100-240 points per frame, depth 1.1-3.1, median 1.55
    per_frame = np.bincount(obs.frame, minlength=35)
    assert per_frame.min() >= 90 and per_frame.max() <= 250
    assert 1.45 < np.median(obs.z) < 1.65

    # The same holds in the cropped and resized frames a network sees.
    net = seq.cropped_to_mask().resized(320, 256)
    assert _inside(net, sinus.observations(net)).mean() > 0.99

    # Guards on the two readings that are easy to get wrong: poses taken as camera_from_world, and -1 read as
    # a block terminator (ids shifted by one point). Both put clearly more observations outside the view.
    flipped = seq.world_from_camera.copy()
    R, c = flipped[:, :3, :3].copy(), flipped[:, :3, 3].copy()
    flipped[:, :3, :3] = R.transpose(0, 2, 1)
    flipped[:, :3, 3] = -np.einsum("nji,nj->ni", R, c)
    assert _inside(seq, sinus.observations(replace(seq, world_from_camera=flipped))).mean() < 0.97
    shifted = replace(sinus, visibility=[np.zeros(0, np.int64)] + sinus.visibility[:-1])
    assert _inside(seq, shifted.observations()).mean() < 0.98


def test_sinus_quaternions_are_unit_rotations(sinus):
    R = sinus.sequence.world_from_camera[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    q = matrix_to_quaternion(R)
    np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-9)
    steps = np.linalg.norm(np.diff(sinus.sequence.world_from_camera[:, :3, 3], axis=0), axis=1)
    assert 0.005 < np.median(steps) < 0.05  # README: about 0.019 units a frame
