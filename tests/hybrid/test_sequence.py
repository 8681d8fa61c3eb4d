"""Plain sequence folder and video I/O: round trips, error messages, atomic writes, crop/resize consistency."""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from geometry.camera import quaternion_to_matrix, scale_intrinsics
from hybrid.cli import run_command
from hybrid.data.readers import read_intrinsics, read_sequence
from hybrid.data.sequence import Sequence
from hybrid.data.writer import SequenceWriter, write_sequence
from hybrid.errors import OutputError, SequenceError
from hybrid.outputs import MARKER

H, W, N = 24, 32, 4
K = np.array([[40.25, 0.0, 15.3], [0.0, 41.5, 11.7], [0.0, 0.0, 1.0]])


def _poses(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = quaternion_to_matrix(q)
    T[:, :3, 3] = rng.uniform(-120, 120, size=(n, 3))  # mm
    return T


@pytest.fixture
def data():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(N, H, W, 3), dtype=np.uint8)
    depths = rng.uniform(1, 150, size=(N, H, W)).astype(np.float32)
    depths[:, 0, 0] = 0.0  # "no measurement" survives
    mask = np.zeros((H, W), bool)
    mask[3:20, 5:27] = True
    return images, depths, _poses(rng, N), mask


@pytest.fixture
def folder(tmp_path, data):
    images, depths, T, mask = data
    return write_sequence(tmp_path / "seq", images, K, depths=depths, world_from_camera=T, mask=mask)


# ----------------------------------------------------------------------------------------------------------
# Round trips
# ----------------------------------------------------------------------------------------------------------
def test_round_trip(folder, data):
    images, depths, T, mask = data
    assert sorted(p.name for p in folder.iterdir()) == [
        MARKER,  # written by this tool: --overwrite may replace it
        "depth",
        "images",
        "intrinsics.txt",
        "mask.png",
        "poses.txt",
    ]
    seq = read_sequence(folder)
    assert len(seq) == N and seq.size == (H, W) and seq.name == "seq" and seq.source == folder
    assert seq.units == "mm" and seq.notes == ()
    np.testing.assert_array_equal(seq.K, K)  # %.17g: exact
    for i in range(N):
        np.testing.assert_array_equal(seq.image(i), images[i])
        d = seq.depth(i)
        assert d.dtype == np.float32
        np.testing.assert_array_equal(d, depths[i])
    np.testing.assert_array_equal(seq.mask, mask)
    # write_tum keeps 9 significant digits: rotations to ~1e-9, translations of ~100 mm to ~1e-7 mm.
    np.testing.assert_allclose(seq.world_from_camera[:, :3, :3], T[:, :3, :3], rtol=0, atol=3e-9)
    np.testing.assert_allclose(seq.world_from_camera[:, :3, 3], T[:, :3, 3], rtol=1e-8, atol=1e-9)
    assert seq.image(-1).shape == (H, W, 3)
    with pytest.raises(IndexError):
        seq.image(N)


def test_streaming_writer_matches_array_writer(tmp_path, data):
    images, depths, T, _ = data
    with SequenceWriter(tmp_path / "stream", K) as w:
        for i in range(N):
            w.add(images[i], depth_mm=depths[i], world_from_camera=T[i])
    assert (tmp_path / "stream").is_dir() and len(w) == N
    seq = read_sequence(tmp_path / "stream")
    assert seq.mask is None
    np.testing.assert_array_equal(np.stack(list(seq.iter_images())), images)
    np.testing.assert_array_equal(seq.depth(2), depths[2])


def test_images_only_folder_without_intrinsics_natural_order(tmp_path):
    # Frames directly in the folder, no K, names that sort wrongly as plain strings.
    root = tmp_path / "raw"
    root.mkdir()
    for i in (1, 2, 10):
        cv2.imwrite(str(root / f"frame{i}.png"), np.full((H, W, 3), i * 10, np.uint8))
    seq = read_sequence(root)
    assert [p.name for p in seq.images] == ["frame1.png", "frame2.png", "frame10.png"]
    assert [int(seq.image(i)[0, 0, 0]) for i in range(3)] == [10, 20, 100]
    assert seq.K is None and "intrinsics.txt" in seq.notes[0]
    with pytest.raises(SequenceError, match="intrinsics.txt"):
        seq.require_K()


def test_rgb_order_is_kept(tmp_path):
    image = np.zeros((H, W, 3), np.uint8)
    image[..., 0] = 200  # red
    write_sequence(tmp_path / "s", image[None], K)
    bgr = cv2.imread(str(tmp_path / "s" / "images" / "000000.png"))
    assert bgr[0, 0].tolist() == [0, 0, 200]  # stored as a normal RGB PNG
    assert read_sequence(tmp_path / "s").image(0)[0, 0].tolist() == [200, 0, 0]


def test_16bit_png_depth(tmp_path, data):
    images = data[0]
    root = write_sequence(tmp_path / "s", images, K)
    (root / "depth").mkdir()
    rng = np.random.default_rng(1)
    mm = rng.integers(0, 65535, size=(N, H, W), dtype=np.uint16)
    for i in range(N):
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), mm[i])
    seq = read_sequence(root)
    for i in range(N):
        d = seq.depth(i)
        assert d.dtype == np.float32
        np.testing.assert_array_equal(d, mm[i].astype(np.float32))


def test_in_memory_sequence_and_subset(data):
    images, depths, T, mask = data
    seq = Sequence(images=images, K=K, depths=depths, world_from_camera=T, mask=mask, name="mem")
    sub = seq.subset([3, 1])
    assert len(sub) == 2
    np.testing.assert_array_equal(sub.image(0), images[3])
    np.testing.assert_array_equal(sub.depth(1), depths[1])
    np.testing.assert_array_equal(sub.world_from_camera, T[[3, 1]])
    assert len(seq.subset(slice(0, None, 2))) == 2
    with pytest.raises(SequenceError, match="uint8"):
        Sequence(images=images.astype(np.float32), K=K)
    with pytest.raises(SequenceError, match="world_from_camera"):
        Sequence(images=images, K=K, world_from_camera=T[:2])


# ----------------------------------------------------------------------------------------------------------
# Bad input: SequenceError naming the file
# ----------------------------------------------------------------------------------------------------------
def _corrupt(root: Path, case: str) -> str:
    """Break one thing in a valid folder; returns the file name the message must contain."""
    img = root / "images"
    if case == "missing path":
        return str(root / "nope")
    if case == "no images":
        for p in img.iterdir():
            p.unlink()
        return "images"
    if case == "unreadable image":
        (img / "000002.png").write_bytes(b"not a png at all")
        return "000002.png"
    if case == "mixed sizes":
        cv2.imwrite(str(img / "000003.png"), np.zeros((H + 2, W, 3), np.uint8))
        return "000003.png"
    if case == "intrinsics shape":
        (root / "intrinsics.txt").write_text("1 0 2\n0 1 2\n")
        return "intrinsics.txt"
    if case == "intrinsics not numbers":
        (root / "intrinsics.txt").write_text("fx 0 2\n0 1 2\n0 0 1\n")
        return "intrinsics.txt"
    if case == "intrinsics not pinhole":
        (root / "intrinsics.txt").write_text("40 0 15\n0 40 11\n0 1 1\n")
        return "intrinsics.txt"
    if case == "poses count":
        lines = (root / "poses.txt").read_text().splitlines()
        (root / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
        return "poses.txt"
    if case == "poses malformed":
        (root / "poses.txt").write_text("0 1 2 3\n")
        return "poses.txt"
    if case == "depth count":
        (root / "depth" / "000001.npy").unlink()
        return "depth"
    if case == "depth size":
        np.save(root / "depth" / "000001.npy", np.zeros((H, W + 1), np.float32))
        return "000001.npy"
    if case == "depth dtype":
        np.save(root / "depth" / "000001.npy", np.zeros((H, W), np.int32))
        return "000001.npy"
    if case == "depth 8-bit png":
        for p in (root / "depth").iterdir():
            p.unlink()
        for i in range(N):
            cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), np.zeros((H, W), np.uint8))
        return "000000.png"
    if case == "mask size":
        cv2.imwrite(str(root / "mask.png"), np.zeros((H, W - 1), np.uint8))
        return "mask.png"
    if case == "not a sequence file":
        (root / "notes.txt").write_text("hello")
        return str(root / "notes.txt")
    raise AssertionError(case)


BAD_CASES = [
    "missing path",
    "no images",
    "unreadable image",
    "mixed sizes",
    "intrinsics shape",
    "intrinsics not numbers",
    "intrinsics not pinhole",
    "poses count",
    "poses malformed",
    "depth count",
    "depth size",
    "depth dtype",
    "depth 8-bit png",
    "mask size",
    "not a sequence file",
]


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_names_the_file(folder, case):
    named = _corrupt(folder, case)
    target = folder
    if case in ("missing path", "not a sequence file"):
        target = Path(named)
    with pytest.raises(SequenceError) as info:
        read_sequence(target)
    assert named in str(info.value), str(info.value)
    assert isinstance(info.value, ValueError)


def test_image_changed_after_reading_is_reported(folder):
    seq = read_sequence(folder)
    cv2.imwrite(str(folder / "images" / "000001.png"), np.zeros((H, W + 4, 3), np.uint8))
    with pytest.raises(SequenceError, match="000001.png"):
        seq.image(1)


def test_read_intrinsics_accepts_comments(tmp_path):
    p = tmp_path / "K.txt"
    p.write_text("# K\n40 0 15  # fx\n0, 41, 11\n0 0 1\n")
    np.testing.assert_array_equal(read_intrinsics(p), [[40, 0, 15], [0, 41, 11], [0, 0, 1]])


def test_a_sequence_error_in_a_command_is_one_line_and_exit_2(capsys, tmp_path):
    assert run_command(lambda: read_sequence(tmp_path / "missing")) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "missing" in err and err.count("\n") == 1


# ----------------------------------------------------------------------------------------------------------
# Atomic writes
# ----------------------------------------------------------------------------------------------------------
def test_failure_mid_stream_leaves_nothing(tmp_path, data):
    images, depths, _, _ = data
    target = tmp_path / "out"
    with pytest.raises(SequenceError, match="frame 2: depth"):
        with SequenceWriter(target, K) as w:
            w.add(images[0], depth_mm=depths[0])
            w.add(images[1], depth_mm=depths[1])
            w.add(images[2], depth_mm=depths[2][:, :-1])  # wrong shape
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary folder left either


def test_error_in_caller_code_leaves_nothing(tmp_path, data):
    target = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with SequenceWriter(target, K) as w:
            w.add(data[0][0])
            raise RuntimeError("renderer crashed")
    assert list(tmp_path.iterdir()) == []


def test_bad_add_without_context_manager_cleans_up(tmp_path, data):
    w = SequenceWriter(tmp_path / "out", K)
    w.add(data[0][0])
    with pytest.raises(SequenceError, match="uint8"):
        w.add(data[0][1].astype(np.float32))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(SequenceError, match="aborted"):
        w.add(data[0][1])


@pytest.mark.parametrize(
    "bad",
    [
        dict(depth_mm=np.full((H, W), np.nan, np.float32)),
        dict(depth_mm=-np.ones((H, W), np.float32)),
        dict(world_from_camera=np.diag([2.0, 1, 1, 1])),  # not rigid
        dict(world_from_camera=np.diag([-1.0, 1, 1, 1])),  # reflection
    ],
)
def test_writer_rejects_bad_frames(tmp_path, data, bad):
    with pytest.raises(SequenceError, match="frame 0"):
        with SequenceWriter(tmp_path / "out", K) as w:
            w.add(data[0][0], **bad)
    assert list(tmp_path.iterdir()) == []


def test_writer_requires_depth_and_poses_for_all_or_none(tmp_path, data):
    images, depths, T, _ = data
    with pytest.raises(SequenceError, match="frame 1: depth"):
        with SequenceWriter(tmp_path / "a", K) as w:
            w.add(images[0], depth_mm=depths[0])
            w.add(images[1])
    with pytest.raises(SequenceError, match="frame 1: world_from_camera"):
        with SequenceWriter(tmp_path / "b", K) as w:
            w.add(images[0])
            w.add(images[1], world_from_camera=T[1])
    with pytest.raises(SequenceError, match="no frames"):
        with SequenceWriter(tmp_path / "c", K):
            pass
    assert list(tmp_path.iterdir()) == []


def test_write_sequence_count_mismatch_leaves_nothing(tmp_path, data):
    images, depths, _, _ = data
    with pytest.raises(SequenceError, match="depth"):
        write_sequence(tmp_path / "out", images, K, depths=depths[:2])
    assert list(tmp_path.iterdir()) == []


def test_existing_target_needs_overwrite(tmp_path, data):
    images = data[0]
    target = write_sequence(tmp_path / "out", images[:2], K)
    with pytest.raises(OutputError, match="overwrite"):
        write_sequence(target, images, K)
    assert len(read_sequence(target)) == 2  # untouched
    write_sequence(target, images, K, overwrite=True)
    assert len(read_sequence(target)) == N
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # old copy removed
    empty = tmp_path / "empty"
    empty.mkdir()
    write_sequence(empty, images[:1], K)  # an existing empty folder is fine
    assert len(read_sequence(empty)) == 1


# ----------------------------------------------------------------------------------------------------------
# Video
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix,fourcc", [(".avi", "MJPG"), (".mp4", "mp4v")])
def test_video_read(tmp_path, suffix, fourcc):
    vw, vh, n = 64, 48, 6
    path = tmp_path / f"clip{suffix}"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, (vw, vh))
    assert writer.isOpened()
    levels = [20 + 40 * i for i in range(n)]
    for lv in levels:
        frame = np.zeros((vh, vw, 3), np.uint8)
        frame[..., 2] = lv  # BGR: red channel carries the frame number
        frame[..., 1] = 60
        writer.write(frame)
    writer.release()

    seq = read_sequence(path)
    assert len(seq) == n and seq.size == (vh, vw) and seq.name == "clip"
    assert seq.K is None and "intrinsics.txt" in seq.notes[0]
    frames = list(seq.iter_images())
    for lv, f in zip(levels, frames):
        assert f.shape == (vh, vw, 3) and f.dtype == np.uint8
        assert abs(float(f[..., 0].mean()) - lv) < 6  # red, so RGB order is right
        assert abs(float(f[..., 1].mean()) - 60) < 6
    # random access after a seek returns the same decoded frame
    np.testing.assert_array_equal(seq.image(4), frames[4])
    np.testing.assert_array_equal(seq.image(1), frames[1])
    # survives pickling (DataLoader workers) and subsets
    clone = pickle.loads(pickle.dumps(seq.subset([5, 2])))
    np.testing.assert_array_equal(clone.image(0), frames[5])
    np.testing.assert_array_equal(clone.image(1), frames[2])

    np.savetxt(tmp_path / "intrinsics.txt", K)
    seq = read_sequence(path)
    np.testing.assert_array_equal(seq.K, K)
    assert seq.notes == ()


def test_unreadable_video(tmp_path):
    path = tmp_path / "broken.mp4"
    path.write_bytes(b"\x00" * 100)
    with pytest.raises(SequenceError, match="broken.mp4"):
        read_sequence(path)


# ----------------------------------------------------------------------------------------------------------
# Crop and resize keep K consistent with the pixels
# ----------------------------------------------------------------------------------------------------------
def _project(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    uvw = K @ X
    return uvw[:2] / uvw[2]


def _blob_image(h: int, w: int, xy: np.ndarray, sigma: float = 3.0) -> np.ndarray:
    ys, xs = np.mgrid[0:h, 0:w]
    g = np.exp(-((xs - xy[0]) ** 2 + (ys - xy[1]) ** 2) / (2 * sigma**2))
    return np.repeat(np.round(255 * g).astype(np.uint8)[..., None], 3, axis=2)


def _centroid(image: np.ndarray) -> np.ndarray:
    wgt = image[..., 0].astype(np.float64)
    ys, xs = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    return np.array([(wgt * xs).sum(), (wgt * ys).sum()]) / wgt.sum()


def test_resized_K_projects_to_the_same_relative_spot():
    seq = Sequence(
        images=np.zeros((1, 120, 160, 3), np.uint8), K=[[150.0, 0, 79.2], [0, 140.0, 61.1], [0, 0, 1]]
    )
    X = np.array([0.13, -0.07, 1.9]) * 50
    u0 = _project(seq.K, X)
    for w, h in [(40, 30), (100, 75), (320, 240), (64, 100)]:
        small = seq.resized(w, h)
        assert small.size == (h, w) and small.image(0).shape == (h, w, 3)
        sx, sy = w / 160, h / 120
        expected = (u0 + 0.5) * [sx, sy] - 0.5  # pixel centres at integer coordinates
        np.testing.assert_allclose(_project(small.K, X), expected, atol=1e-9)


@pytest.mark.parametrize("w,h", [(40, 30), (100, 75), (200, 150)])
def test_resized_pixels_agree_with_resized_K(w, h):
    K0 = np.array([[150.0, 0, 79.2], [0, 140.0, 61.1], [0, 0, 1]])
    X = np.array([0.21, -0.11, 1.0]) * 50
    image = _blob_image(120, 160, _project(K0, X), sigma=6.0)
    small = Sequence(images=image[None], K=K0).resized(w, h)
    np.testing.assert_allclose(_centroid(small.image(0)), _project(small.K, X), atol=0.06)


def test_cropped_then_resized_pixels_agree_with_K():
    K0 = np.array([[150.0, 0, 79.2], [0, 140.0, 61.1], [0, 0, 1]])
    X = np.array([-0.12, 0.08, 1.0]) * 50
    image = _blob_image(120, 160, _project(K0, X), sigma=5.0)
    mask = np.zeros((120, 160), bool)
    mask[10:100, 30:150] = True
    seq = Sequence(images=image[None], K=K0, mask=mask).cropped_to_mask()
    assert seq.size == (90, 120)
    np.testing.assert_array_equal(seq.K[:2, 2], K0[:2, 2] - [30, 10])
    np.testing.assert_array_equal(seq.image(0), image[10:100, 30:150])
    assert seq.mask.all()
    np.testing.assert_allclose(_centroid(seq.image(0)), _project(seq.K, X), atol=0.03)
    small = seq.resized(60, 45)
    np.testing.assert_allclose(small.K, scale_intrinsics(seq.K, 0.5, 0.5))
    np.testing.assert_allclose(_centroid(small.image(0)), _project(small.K, X), atol=0.06)


def test_resized_depth_and_mask_use_nearest_values(data):
    images, depths, _, mask = data
    seq = Sequence(images=images, K=K, depths=depths, mask=mask).resized(16, 12)
    d = seq.depth(0)
    assert d.shape == (12, 16) and d.dtype == np.float32
    # every value is one of the source values (no blending across depth edges) at the centre-aligned pixel
    np.testing.assert_array_equal(d, depths[0][1::2, 1::2])
    np.testing.assert_array_equal(seq.mask, mask[1::2, 1::2])


def test_crop_errors(data):
    seq = Sequence(images=data[0], K=K)
    with pytest.raises(SequenceError, match="outside"):
        seq.cropped(20, 0, 20, 10)
    with pytest.raises(SequenceError, match="no mask"):
        seq.cropped_to_mask()
    assert Sequence(images=data[0], K=None).resized(16, 12).K is None


# ----------------------------------------------------------------------------------------------------------
# Field of view from the frames when no mask file is given
# ----------------------------------------------------------------------------------------------------------
def _round_view_frames(n: int, w: int = 96, h: int = 64) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[:h, :w]
    view = (xx - w / 2) ** 2 + (yy - h / 2) ** 2 < (0.45 * h) ** 2
    rng = np.random.default_rng(0)
    frames = rng.integers(50, 200, size=(n, h, w, 3), dtype=np.uint8)
    frames[:, ~view] = 0
    return frames, view


@pytest.mark.parametrize("kind", ["folder", "video"])
def test_mask_from_frames_without_mask_file(tmp_path, kind):
    frames, view = _round_view_frames(6)
    if kind == "folder":
        path = tmp_path / "seq"
        write_sequence(path, frames, K)
    else:
        path = tmp_path / "clip.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, frames.shape[2:0:-1])
        for f in frames:
            writer.write(f[:, :, ::-1])
        writer.release()
    seq = read_sequence(path)
    assert seq.mask is not None
    assert (seq.mask & view).sum() / (seq.mask | view).sum() > 0.85 and (seq.mask & ~view).sum() < 10
    assert any("field of view estimated" in n and "mask.png" in n for n in seq.notes)
    # a mask file wins over the estimate
    cv2.imwrite(
        str(path.parent / "mask.png" if kind == "video" else path / "mask.png"),
        np.full((64, 96), 255, np.uint8),
    )
    assert read_sequence(path).mask.all()


def test_no_mask_for_frames_filled_to_the_corners(tmp_path):
    frames, _ = _round_view_frames(4)
    frames[:] = np.maximum(frames, 40)  # no black border
    write_sequence(tmp_path / "seq", frames, K)
    seq = read_sequence(tmp_path / "seq")
    assert seq.mask is None and not any("field of view" in n for n in seq.notes)
