"""COLMAP structure from motion through pycolmap (4.x API): run it on a sequence, export models for COLMAP.

``run_colmap`` runs SIFT extraction, sequential matching and incremental mapping and returns poses, sparse
points and per-image observations in this project's conventions. With a known K the camera is one fixed
PINHOLE camera that bundle adjustment does not refine; with ``K=None`` COLMAP self-calibrates one camera of
``camera_model`` (focal length and distortion refined by bundle adjustment, principal point fixed at the image
centre) and the result carries the estimated K.

Pixel convention: COLMAP puts the top-left corner of the image at (0, 0), so pixel centres sit at half
integers; this project puts pixel centres at integers (DESIGN.md). Principal points going to COLMAP get
+0.5, keypoints coming back get -0.5. Poses: COLMAP stores cam_from_world; everything returned here is
world_from_camera ``4,4``, in COLMAP's arbitrary world frame and scale.
"""

from __future__ import annotations

import logging
import os
import re
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap

__all__ = [
    "SELF_CALIBRATION_MODELS",
    "SfmError",
    "SfmResult",
    "run_colmap",
    "saturation_mask",
    "write_colmap_model",
    "read_colmap_model",
]

logger = logging.getLogger(__name__)

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
# Camera models that run_colmap self-calibrates (K=None): their K is calibration_matrix() of f, cx, cy.
SELF_CALIBRATION_MODELS = ("SIMPLE_RADIAL", "PINHOLE", "SIMPLE_PINHOLE")
SATURATION_LEVEL = 235  # 8-bit: a pixel with every channel at or above this is a specular highlight


class SfmError(RuntimeError):
    """COLMAP could not reconstruct the sequence; the message says what it found and why it stopped."""


@dataclass
class SfmResult:
    """A COLMAP reconstruction mapped back to the input frames.

    Attributes:
        image_names: name of each input frame (as in the model), ``N``.
        registered: sorted indices of the frames that COLMAP registered.
        world_from_camera: ``N,4,4`` poses; all-NaN matrices for unregistered frames.
        points: ``P,3`` sparse points (COLMAP world); colours ``P,3`` uint8; point_ids ``P`` COLMAP ids.
        observations: per frame (``N`` entries) an ``M_i,2`` float array of pixel positions (x, y; pixel
            centres at integers) and an ``M_i`` int array of row indices into ``points``; empty for
            unregistered frames.
        reconstruction: the pycolmap.Reconstruction (COLMAP's pixel convention, ids from 1).
        K: the 3x3 intrinsics used, the estimated ones when self-calibrated (this project's convention:
            pixel centres at integers); size: (width, height).
        camera_model: COLMAP's model name of the camera; camera_params: its parameters as COLMAP stores
            them (principal point with pixel centres at half integers); extra_params: the distortion terms
            among them (``k1`` for SIMPLE_RADIAL; empty for pinhole models).
        self_calibrated: whether COLMAP estimated the camera (``K=None``) rather than keeping a given K.
    """

    image_names: list[str]
    registered: np.ndarray
    world_from_camera: np.ndarray
    points: np.ndarray
    colours: np.ndarray
    point_ids: np.ndarray
    observations: list[tuple[np.ndarray, np.ndarray]]
    reconstruction: pycolmap.Reconstruction
    K: np.ndarray
    size: tuple[int, int]
    num_models: int = 1
    stats: dict = field(default_factory=dict)
    camera_model: str = "PINHOLE"
    camera_params: np.ndarray = field(default_factory=lambda: np.zeros(0))
    extra_params: np.ndarray = field(default_factory=lambda: np.zeros(0))
    self_calibrated: bool = False

    @property
    def num_frames(self) -> int:
        return len(self.image_names)

    @property
    def registered_fraction(self) -> float:
        return len(self.registered) / max(self.num_frames, 1)

    def observation_depths(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixel positions ``M,2`` (pixel centres at integers) and camera-z depths ``M`` of frame i's points.

        Depths are in COLMAP's scale; for ``hybrid.evaluation.depth.sparse_depth_agreement``.
        """
        xy, idx = self.observations[i]
        if len(idx) == 0:
            return np.zeros((0, 2)), np.zeros(0)
        T = self.world_from_camera[i]
        cam = (self.points[idx] - T[:3, 3]) @ T[:3, :3]  # R^T (X - c) as row vectors
        return xy, cam[:, 2]

    def inlier_observations(self, i: int, factor: float = 4.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame i's observations without gross depth outliers: pixel positions ``M,2``, depths ``M`` and
        point rows ``M``, dropping depths outside [median / factor, factor x median] of the frame.

        COLMAP keeps a few points triangulated far in front of or behind the surface with a small
        reprojection error; as depth references they would dominate any per-frame median-scaled score.
        """
        xy, z = self.observation_depths(i)
        idx = self.observations[i][1]
        if len(z) == 0:
            return xy, z, np.zeros(0, np.int64)
        med = np.median(z)
        keep = (z > med / factor) & (z < med * factor)
        return xy[keep], z[keep], np.asarray(idx)[keep]


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _colmap_params(K: np.ndarray) -> list[float]:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    if abs(K[0, 1]) > 1e-9:
        raise ValueError("COLMAP's PINHOLE camera has no skew; K[0, 1] must be 0")
    return [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]


def _K_of_camera(camera: pycolmap.Camera) -> np.ndarray:
    """3x3 K of a COLMAP camera with pixel centres at integers (COLMAP's sit at half integers)."""
    K = np.array(camera.calibration_matrix(), dtype=np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def saturation_mask(image: np.ndarray, level: int = SATURATION_LEVEL, grow: int = 3) -> np.ndarray:
    """``H,W`` bool, False on the saturated pixels of an RGB uint8 frame (every channel >= ``level``) and
    ``grow`` pixels around them (the highlight's bright halo), True elsewhere."""
    saturated = (np.asarray(image) >= level).all(axis=2).astype(np.uint8)
    if grow > 0:
        saturated = cv2.dilate(saturated, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1,) * 2))
    return saturated == 0


def _prepare_images(
    images: Iterable[np.ndarray] | str | os.PathLike,
    work_dir: Path,
    image_names: Sequence[str] | None,
    mask_saturated: bool = False,
    mask: np.ndarray | None = None,
) -> tuple[Path, list[str], tuple[int, int]]:
    """The image folder COLMAP reads, the frame names in order, and the image size (W, H).

    Frames given as arrays are written one at a time as they come, so a generator keeps memory bounded; with
    ``mask_saturated`` each gets its :func:`saturation_mask`, within ``mask`` (the field of view) when given,
    as ``work_dir/masks/NAME.png``.
    """
    if isinstance(images, (str, os.PathLike)):
        folder = Path(images)
        if not folder.is_dir():
            raise ValueError(f"{folder}: not a folder of images")
        if image_names is None:
            files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _IMAGE_SUFFIXES]
            image_names = sorted((p.name for p in files), key=_natural_key)
        names = list(image_names)
        if not names:
            raise ValueError(f"{folder}: no images ({', '.join(_IMAGE_SUFFIXES)})")
        first = cv2.imread(str(folder / names[0]), cv2.IMREAD_UNCHANGED)
        if first is None:
            raise ValueError(f"{folder / names[0]}: cannot read this image")
        return folder, names, (first.shape[1], first.shape[0])
    given_names = list(image_names) if image_names is not None else None
    folder = work_dir / "images"
    folder.mkdir(parents=True, exist_ok=True)
    if mask_saturated:
        (work_dir / "masks").mkdir(exist_ok=True)
    names: list[str] = []
    h = w = 0
    count = 0
    for i, im in enumerate(images):
        im = np.asarray(im)
        if i == 0:
            h, w = im.shape[:2]
        if im.shape[:2] != (h, w) or im.dtype != np.uint8 or im.ndim != 3 or im.shape[2] != 3:
            raise ValueError(f"image {i} must be RGB uint8 {(h, w, 3)}, got {im.dtype} {im.shape}")
        count += 1
        if given_names is not None and i >= len(given_names):
            continue  # too few names: counted, reported below
        name = given_names[i] if given_names is not None else f"{i:06d}.png"
        cv2.imwrite(str(folder / name), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
        if mask_saturated:
            keep = saturation_mask(im)
            if mask is not None:
                if mask.shape[:2] != (h, w):
                    raise ValueError(f"mask must be {(h, w)}, got {mask.shape}")
                keep &= mask.astype(bool)
            cv2.imwrite(str(work_dir / "masks" / f"{name}.png"), keep.astype(np.uint8) * 255)
        names.append(name)
    if count == 0:
        raise ValueError("no images given")
    if given_names is not None and len(given_names) != count:
        raise ValueError(f"{len(given_names)} image names for {count} images")
    return folder, names, (w, h)


def _why_nothing_registered(
    database_path: Path, num_images: int, options: pycolmap.IncrementalPipelineOptions
) -> str:
    """A one-line diagnosis from the database: features, matches and verified pairs COLMAP found."""
    try:
        db = pycolmap.Database.open(str(database_path))
        try:
            keypoints = db.num_keypoints()
            verified = db.num_verified_image_pairs()
            inliers = db.num_inlier_matches()
        finally:
            db.close()
    except Exception as e:  # a diagnosis must not hide the real failure
        return f"(could not read the database for a diagnosis: {e})"
    per_image = keypoints / max(num_images, 1)
    per_pair = inliers / max(verified, 1)
    hint = (
        "too few features: the images lack texture"
        if per_image < 100
        else "too few geometrically verified pairs: texture is repetitive or views do not overlap"
        if verified < 2
        else f"no image pair has {options.mapper.init_min_num_inliers} inliers with enough triangulation "
        f"angle ({options.mapper.init_min_tri_angle} deg): too little camera motion (baseline) or texture"
    )
    return (
        f"{num_images} images, {per_image:.0f} SIFT features per image, {verified} verified image pairs "
        f"with {per_pair:.0f} inlier matches on average; {hint}"
    )


@contextmanager
def _quiet_colmap(quiet: bool) -> Iterator[None]:
    """Hide COLMAP's glog lines (hundreds per run) while inside, then restore the level."""
    previous = pycolmap.logging.minloglevel
    if quiet:
        # glog: 0 INFO, 1 WARNING, 2 ERROR, 3 FATAL. A failure is reported by SfmError with a diagnosis, so
        # COLMAP's own warning and error lines would only repeat it in the user's terminal.
        pycolmap.logging.minloglevel = 3
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _mapping_options(
    num_threads: int, seed: int, min_model_size: int, init_min_tri_angle: float | None, refine_camera: bool
) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = num_threads
    opts.random_seed = seed
    opts.min_model_size = min_model_size
    # Known intrinsics: nothing about the camera is refined. Self-calibration: focal length and distortion
    # are (in bundle adjustment and when the first image registers); the principal point never is, since
    # short sequences constrain it poorly.
    opts.ba_refine_focal_length = refine_camera
    opts.ba_refine_principal_point = False
    opts.ba_refine_extra_params = refine_camera
    opts.mapper.abs_pose_refine_focal_length = refine_camera
    opts.mapper.abs_pose_refine_extra_params = refine_camera
    opts.mapper.num_threads = num_threads
    opts.mapper.random_seed = seed
    opts.triangulation.random_seed = seed
    if init_min_tri_angle is not None:
        opts.mapper.init_min_tri_angle = init_min_tri_angle
    return opts


def run_colmap(
    images: Iterable[np.ndarray] | str | os.PathLike,
    K: np.ndarray | None,
    work_dir: str | os.PathLike,
    image_names: Sequence[str] | None = None,
    mask: np.ndarray | None = None,
    num_threads: int = 2,
    max_num_features: int = 4096,
    overlap: int = 10,
    min_model_size: int | None = None,
    init_min_tri_angle: float | None = None,
    seed: int = 0,
    verbose: bool = False,
    camera_model: str | None = None,
    mask_saturated: bool = False,
) -> SfmResult:
    """Reconstruct a sequence with COLMAP (SIFT, sequential matching, incremental mapping).

    images: RGB uint8 ``H,W,3`` frames in order (any iterable, written to ``work_dir/images`` one by one), or
    a folder of images (read in natural name order, or in the order of ``image_names``). K: 3x3 intrinsics in
    pixels of the images (pixel centres at integers), used as a fixed PINHOLE camera; or None to
    self-calibrate one camera of ``camera_model`` (one of SELF_CALIBRATION_MODELS, default SIMPLE_RADIAL):
    COLMAP starts from its prior (focal 1.2 x the larger image side, principal point at the image centre),
    and bundle adjustment refines the focal length and distortion but not the principal point; the result's
    K, camera_params and extra_params hold the estimate. camera_model must be None or PINHOLE when K is
    given. mask: optional ``H,W`` field of view
    (nonzero = use); features outside it are ignored. mask_saturated: also ignore features on and next to
    saturated pixels (specular highlights move with the light, not with the tissue; :func:`saturation_mask`),
    with one mask per frame (frames given as arrays only). overlap: each frame is matched with the next
    ``overlap`` frames. min_model_size: smallest accepted model (default min(10, N // 2, at least 3)).
    init_min_tri_angle: COLMAP's minimum triangulation angle of the initial pair (degrees, default 16).
    The database, and the model as ``work_dir/sparse/0``, are written in ``work_dir``. COLMAP's own (glog)
    messages are hidden unless ``verbose``.

    When COLMAP makes several models, the one with the most registered frames is returned. Raises SfmError
    with a diagnosis when no frame is registered.
    """
    self_calibrate = K is None
    if self_calibrate:
        camera_model = camera_model or "SIMPLE_RADIAL"
        if camera_model not in SELF_CALIBRATION_MODELS:
            raise ValueError(
                f"camera_model must be {', '.join(SELF_CALIBRATION_MODELS)}, got {camera_model!r}"
            )
        params = None
    else:
        if camera_model not in (None, "PINHOLE"):
            raise ValueError(
                f"a known K is used as a fixed PINHOLE camera, got camera_model {camera_model!r}; "
                "pass K=None to self-calibrate that model"
            )
        camera_model = "PINHOLE"
        params = _colmap_params(K)
    work_dir = Path(work_dir)
    with _quiet_colmap(not verbose):
        work_dir.mkdir(parents=True, exist_ok=True)
        if mask_saturated and isinstance(images, (str, os.PathLike)):
            raise ValueError("mask_saturated needs the frames as arrays, not a folder")
        if mask is not None:
            mask = np.asarray(mask)
        image_dir, names, (w, h) = _prepare_images(images, work_dir, image_names, mask_saturated, mask)
        n = len(names)
        database_path = work_dir / "database.db"
        for stale in (database_path, work_dir / "database.db-wal", work_dir / "database.db-shm"):
            stale.unlink(missing_ok=True)
        pycolmap.set_random_seed(seed)

        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera_model
        if params is not None:  # otherwise COLMAP's prior from the image size
            reader.camera_params = ",".join(f"{p:.10g}" for p in params)
        if mask_saturated:  # one mask per frame, the field of view within it (written with the frames)
            reader.mask_path = str(work_dir / "masks")  # COLMAP reads masks/NAME.png for image NAME
        elif mask is not None:
            if mask.shape[:2] != (h, w):
                raise ValueError(f"mask must be {(h, w)}, got {mask.shape}")
            mask_path = work_dir / "camera_mask.png"
            cv2.imwrite(str(mask_path), np.where(mask.astype(bool), 255, 0).astype(np.uint8))
            reader.camera_mask_path = str(mask_path)  # COLMAP: features on black mask pixels are dropped
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = num_threads
        extraction.sift.max_num_features = max_num_features
        pycolmap.extract_features(
            database_path,
            image_dir,
            image_names=names,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.auto,
        )

        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = num_threads
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = overlap
        pairing.num_threads = num_threads
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = seed
        pycolmap.match_sequential(
            database_path,
            matching_options=matching,
            pairing_options=pairing,
            verification_options=verification,
            device=pycolmap.Device.auto,
        )

        if min_model_size is None:
            min_model_size = max(3, min(10, n // 2))
        options = _mapping_options(num_threads, seed, min_model_size, init_min_tri_angle, self_calibrate)
        # a fresh folder each call (several camera models may be tried in one work folder), deleted with it
        work_dir.mkdir(parents=True, exist_ok=True)
        sparse_dir = Path(tempfile.mkdtemp(prefix="sparse-", dir=work_dir))
        models = pycolmap.incremental_mapping(database_path, image_dir, sparse_dir, options=options)
        models = {k: m for k, m in models.items() if m.num_reg_images() > 0}
        if not models:
            raise SfmError(
                "COLMAP registered no frame: " + _why_nothing_registered(database_path, n, options)
            )
        best_key = max(models, key=lambda k: models[k].num_reg_images())
        rec = models[best_key]
        if len(models) > 1:
            sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
            logger.warning(
                "COLMAP split the sequence into %d models of %s frames; using the largest", len(models), sizes
            )
        result = _result_from_reconstruction(
            rec, names, K, (w, h), num_models=len(models), self_calibrated=self_calibrate
        )
        if self_calibrate:
            logger.info(
                "COLMAP self-calibrated %s: fx %.1f fy %.1f (principal point fixed), extra params %s",
                camera_model,
                result.K[0, 0],
                result.K[1, 1],
                np.round(result.extra_params, 4).tolist(),
            )
        logger.info(
            "COLMAP registered %d/%d frames, %d points, mean reprojection error %.2f px",
            len(result.registered),
            n,
            len(result.points),
            rec.compute_mean_reprojection_error(),
        )
        return result


def _result_from_reconstruction(
    rec: pycolmap.Reconstruction,
    names: list[str],
    K: np.ndarray | None,
    size: tuple[int, int],
    num_models: int = 1,
    self_calibrated: bool = False,
) -> SfmResult:
    """The SfmResult of ``rec``; K None takes K from the model's (first) camera."""
    camera = next(iter(rec.cameras.values()))
    K = _K_of_camera(camera) if K is None else np.asarray(K, dtype=np.float64)
    camera_params = np.array(camera.params, dtype=np.float64)
    index_of = {name: i for i, name in enumerate(names)}
    n = len(names)
    point_ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    row_of = {int(pid): r for r, pid in enumerate(point_ids)}
    points = np.array([rec.points3D[int(p)].xyz for p in point_ids], dtype=np.float64).reshape(-1, 3)
    colours = np.array([rec.points3D[int(p)].color for p in point_ids], dtype=np.uint8).reshape(-1, 3)
    poses = np.full((n, 4, 4), np.nan)
    observations = [(np.zeros((0, 2)), np.zeros(0, dtype=np.int64)) for _ in range(n)]
    registered = []
    for image in rec.images.values():
        i = index_of.get(image.name)
        if i is None or not image.has_pose:
            continue
        cam_from_world = np.eye(4)
        cam_from_world[:3] = image.cam_from_world().matrix()
        poses[i] = np.linalg.inv(cam_from_world)
        obs = image.get_observation_points2D()
        xy = np.array([p.xy for p in obs], dtype=np.float64).reshape(-1, 2) - 0.5
        rows = np.array([row_of[p.point3D_id] for p in obs], dtype=np.int64)
        observations[i] = (xy, rows)
        registered.append(i)
    return SfmResult(
        image_names=list(names),
        registered=np.array(sorted(registered), dtype=np.int64),
        world_from_camera=poses,
        points=points,
        colours=colours,
        point_ids=point_ids,
        observations=observations,
        reconstruction=rec,
        K=K,
        size=size,
        num_models=num_models,
        stats={
            "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
            "mean_track_length": float(rec.compute_mean_track_length()) if len(points) else 0.0,
        },
        camera_model=camera.model_name,
        camera_params=camera_params,
        extra_params=camera_params[list(camera.extra_params_idxs())],
        self_calibrated=self_calibrated,
    )


def read_colmap_model(model_dir: str | os.PathLike, image_names: Sequence[str] | None = None) -> SfmResult:
    """Read a COLMAP model folder (binary or text) into an SfmResult.

    image_names: the frames in order (default: the model's image names in natural order). The model's
    first camera gives K and size (converted to pixel centres at integers); it must be PINHOLE or
    SIMPLE_PINHOLE-like (K is ``camera.calibration_matrix()``).
    """
    rec = pycolmap.Reconstruction(str(model_dir))
    if rec.num_cameras() == 0:
        raise SfmError(f"{model_dir}: the model has no camera")
    cam = next(iter(rec.cameras.values()))
    names = (
        list(image_names)
        if image_names is not None
        else sorted((im.name for im in rec.images.values()), key=_natural_key)
    )
    return _result_from_reconstruction(rec, names, None, (cam.width, cam.height))


def write_colmap_model(
    out_dir: str | os.PathLike,
    K: np.ndarray,
    size: tuple[int, int],
    world_from_camera: np.ndarray,
    points: np.ndarray | None = None,
    colours: np.ndarray | None = None,
    image_names: Sequence[str] | None = None,
    text: bool = False,
) -> pycolmap.Reconstruction:
    """Write poses (and optionally points) as a COLMAP model that COLMAP's GUI and pycolmap read.

    K: 3x3 in pixels (pixel centres at integers; written as a PINHOLE camera); size: (width, height);
    world_from_camera: ``N,4,4`` (frames whose pose holds a NaN are left out); points ``P,3`` with optional
    uint8 colours ``P,3`` (written without tracks: the network's cloud is dense, not triangulated);
    image_names default to ``000000.png ...``. Binary format (``cameras.bin images.bin points3D.bin``), or
    text with ``text=True``. Returns the pycolmap.Reconstruction written.
    """
    poses = np.asarray(world_from_camera, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"world_from_camera must be N,4,4, got {poses.shape}")
    n = len(poses)
    names = list(image_names) if image_names is not None else [f"{i:06d}.png" for i in range(n)]
    if len(names) != n:
        raise ValueError(f"{len(names)} image names for {n} poses")
    width, height = int(size[0]), int(size[1])
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(
        model="PINHOLE", width=width, height=height, params=_colmap_params(K), camera_id=1
    )
    rec.add_camera_with_trivial_rig(camera)
    for i, (name, T) in enumerate(zip(names, poses)):
        if not np.isfinite(T).all():
            continue
        cam_from_world = np.linalg.inv(T)
        U, _, Vt = np.linalg.svd(cam_from_world[:3, :3])  # exact rotation for the quaternion
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R), cam_from_world[:3, 3])
        image = pycolmap.Image(name=name, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pose)
    if points is not None:
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be P,3, got {points.shape}")
        if colours is None:
            colours = np.full(points.shape, 128, np.uint8)
        colours = np.asarray(colours)
        if colours.shape != points.shape or colours.dtype != np.uint8:
            raise ValueError(f"colours must be uint8 {points.shape}, got {colours.dtype} {colours.shape}")
        for xyz, rgb in zip(points, colours):
            rec.add_point3D(xyz, pycolmap.Track(), rgb)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if text:
        rec.write_text(str(out_dir))
    else:
        rec.write(str(out_dir))
    return rec
