"""The reconstruction boundary: a hand-built two-view model, bundle adjustment, and COLMAP's mappers.

Frames and conventions (COLMAP's): pixel coordinates with the centre of the top-left pixel at
(0.5, 0.5); ``cam_from_world`` maps world points into a camera, ``X_cam = R X_world + t``;
``cam2_from_cam1 = (R, t)`` means ``X2 = R X1 + t``. The two-view model's world frame is the
camera-1 frame.

Verified against pycolmap 4.2.1:

* A model that COLMAP can continue from must use the DATABASE's camera, rig, frame and image
  ids, and each image must carry ALL of its database keypoints as ``points2D`` (point2D index =
  keypoint index), because the mapper looks correspondences up by (image id, keypoint index).
* Rigs/frames exist in 4.2.1: every image needs a frame (``rec.add_frame``) of a rig
  (``rec.add_rig``); the pose lives on the frame (``frame.rig_from_world``) and an image only
  counts after ``rec.register_frame(frame_id)``.
* ``pycolmap.bundle_adjustment(rec, opts)`` fixes the gauge with the first two registered
  cameras it meets, so the result is not anchored at camera 1. :func:`build_two_view_reconstruction`
  builds the problem itself: frame 1 constant and ``BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD``,
  which then fixes the largest baseline coordinate of frame 2 (the scale).
* ``pycolmap.incremental_mapping(..., input_path=dir)`` continues from a model on disk; it then
  writes ONLY model 0, directly into ``output_path`` (without ``input_path`` it writes
  ``output_path/<i>``). Its ``next_image_callback`` takes no arguments and runs on the
  mapper thread (keep it short). Ctrl-C is checked about once a second inside that callback.
* ``Reconstruction.write`` ignores write errors: on a full disk it returns normally, leaving files
  cut off (reading them back raised IndexError or hung). Every model written here, by us or by
  COLMAP's mappers, is therefore checked against the sizes its binary format implies
  (:func:`model_file_sizes`); ours are written into a temporary folder renamed into place.
* Every pycolmap call that opens the database goes through :func:`database.call_colmap`: COLMAP has no
  busy timeout, so a lock of another program would fail it at once.
* ``pycolmap.global_mapping`` (GLOMAP inside COLMAP) starts from the intrinsics in the
  database and does NOT calibrate them itself; it logs a warning when fewer than 50 % of the
  cameras have ``has_prior_focal_length``, and it filters observations of prior-focal cameras
  with a 2x stricter angular threshold. Focal lengths are refined in its bundle adjustment
  unless ``refine_focal_length=False``.

Determinism: every entry point takes ``num_threads`` and ``seed``; the seed goes to
``pycolmap.set_random_seed`` and to every ``random_seed`` option COLMAP exposes (pipeline,
mapper, triangulator, global mapper, rotation averaging, positioner). Multi-threaded Ceres
solves (from ``BA_MIN_RESIDUALS_FOR_THREADS`` residuals on) are not bit-reproducible, so
``num_threads=1`` is the only fully deterministic setting.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from colmap_hartley import files
from colmap_hartley.colmap.bundle_adjustment import BA_MIN_RESIDUALS_FOR_THREADS, BundleSettings, bundle_adjuster
from colmap_hartley.colmap.database import DatabaseError, ImageRecord, call_colmap, read_images, read_keypoints
from colmap_hartley.validation import check_fields

logger = logging.getLogger(__name__)

__all__ = [
    "Mapper",
    "MappingError",
    "MappingOptions",
    "MappingResult",
    "build_two_view_reconstruction",
    "continue_incremental",
    "global_mapping",
    "incremental_options",
    "model_file_sizes",
    "run_mapping",
    "write_reconstruction",
]

class MappingError(RuntimeError):
    """A reconstruction step could not produce a usable model; ``str(err)`` says why."""


class Mapper(StrEnum):
    INCREMENTAL = "incremental"  # COLMAP's incremental mapper, continued from our two-view model
    GLOBAL = "global"  # COLMAP's global mapper (GLOMAP) from our calibration


@dataclass(kw_only=True)
class MappingOptions:
    mapper: Mapper = Mapper.INCREMENTAL
    # COLMAP's defaults are 30 and 10; forward-moving phone sequences need the lower values (field.md).
    abs_pose_min_num_inliers: int = 15
    min_model_size: int = 3
    refine_focal_length: bool = True
    multiple_models: bool = True
    # COLMAP's smallest triangulation angle (degrees). When the first mapping leaves more than
    # `retry_unregistered` of the images out, it is run again with `relaxed_tri_angle` (a camera
    # moving forward sees its points at fractions of a degree), then with COLMAP choosing its own
    # seed pair from our calibration; the most complete model wins.
    min_tri_angle: float = 1.5
    relaxed_tri_angle: float = 0.5
    retry_unregistered: float = 0.0

    def __post_init__(self):
        check_fields(self, positive=("abs_pose_min_num_inliers", "min_model_size", "min_tri_angle",
                                     "relaxed_tri_angle"), fractions=("retry_unregistered",))


def _rigid(R: np.ndarray, t: np.ndarray) -> pycolmap.Rigid3d:
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("R must be a proper rotation matrix (R R^T = I, det R = +1)")
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)


def _db_camera_rig_frame(db: pycolmap.Database,
                         image_id: int) -> tuple[pycolmap.Image, pycolmap.Camera, pycolmap.Rig, pycolmap.Frame]:
    """Database objects of one image; only trivial rigs (one camera, one image per frame)."""
    image = db.read_image(image_id)
    camera = db.read_camera(image.camera_id)
    frame = db.read_frame(image.frame_id)
    rig = db.read_rig(frame.rig_id)
    if rig.num_sensors() != 1 or frame.num_data_ids() != 1:
        raise MappingError(
            f"image {image.name!r} belongs to a multi-sensor rig/frame; the two-view start only "
            "supports one camera per frame (run without a rig configuration)"
        )
    return image, camera, rig, frame


def build_two_view_reconstruction(
    db_path: str | os.PathLike[str],
    name1: str,
    name2: str,
    focal1: float,
    focal2: float,
    R: np.ndarray,
    t: np.ndarray,
    points3D: np.ndarray,
    idx1: np.ndarray,
    idx2: np.ndarray,
    *,
    refine_focal: bool = True,
    refine_extra_params: bool = False,
    max_num_iterations: int = 100,
    num_threads: int = 1,
    max_point_error: float = 4.0,
    images: Mapping[str, ImageRecord] | None = None,
    keypoints: Mapping[str, np.ndarray] | None = None,
    lock_timeout: float = 30.0,
) -> pycolmap.Reconstruction:
    """A two-image COLMAP model in the camera-1 frame, bundle-adjusted.

    Cameras are the database cameras of ``name1``/``name2`` (model, principal point and
    distortion kept) with focal lengths ``focal1``/``focal2`` (pixels; fx = fy for PINHOLE-like
    models). If both images share one database camera, ``focal1`` is used and the focal is
    refined jointly. Camera 1: ``cam_from_world`` = identity. Camera 2: ``cam_from_world`` =
    ``cam2_from_cam1`` = (R [3, 3], t [3]). ``points3D`` [N, 3] are in the camera-1 frame;
    point i is observed by keypoint ``idx1[i]`` of image 1 and ``idx2[i]`` of image 2 (indices
    into :func:`colmap_hartley.colmap.database.read_keypoints`).

    Bundle adjustment refines poses, points and, when ``refine_focal``, the focal lengths;
    principal points stay fixed, as do extra (distortion) parameters unless
    ``refine_extra_params``. Camera 1 stays at the origin; the scale is fixed by one coordinate
    of camera 2's translation, so ``|t|`` is preserved up to the refinement of its direction.
    ``images`` and ``keypoints`` are the database's as read (a snapshot), read here if not given.
    Raises :class:`MappingError` if the solver reports an unusable solution.
    """
    if name1 == name2:
        raise ValueError("the two images must differ")
    points3D = np.asarray(points3D, dtype=np.float64).reshape(-1, 3)
    idx1 = np.asarray(idx1, dtype=np.int64).reshape(-1)
    idx2 = np.asarray(idx2, dtype=np.int64).reshape(-1)
    if not (len(points3D) == len(idx1) == len(idx2)):
        raise ValueError(f"points3D, idx1, idx2 lengths differ: {len(points3D)}, {len(idx1)}, {len(idx2)}")
    for f in (focal1, focal2):
        if not (np.isfinite(f) and f > 0):
            raise ValueError(f"focal lengths must be finite and positive, got {f!r}")
    cam2_from_cam1 = _rigid(R, t)

    records = read_images(db_path) if images is None else images
    for name in (name1, name2):
        if name not in records:
            raise DatabaseError(f"image {name!r} is not in database {db_path} (wrong image name?)")
    if keypoints is None:
        keypoints = read_keypoints(db_path, [name1, name2])
    for name, idx in ((name1, idx1), (name2, idx2)):
        if len(idx) and (idx.min() < 0 or idx.max() >= len(keypoints[name])):
            raise ValueError(f"keypoint index out of range for {name!r} ({len(keypoints[name])} keypoints)")

    def read_objects():
        with pycolmap.Database.open(str(db_path)) as db:
            return [_db_camera_rig_frame(db, records[n].image_id) for n in (name1, name2)]

    rec = pycolmap.Reconstruction()
    objs = call_colmap(read_objects, db_path, timeout=lock_timeout)
    poses = [pycolmap.Rigid3d(), cam2_from_cam1]
    for (db_image, camera, rig, frame), focal, pose, name in zip(objs, (focal1, focal2), poses, (name1, name2)):
        if not rec.exists_camera(camera.camera_id):
            # Every focal entry (f, or fx and fy) gets the given focal.
            params = np.array(camera.params, dtype=np.float64)
            params[list(camera.focal_length_idxs())] = float(focal)
            camera.params = params
            rec.add_camera(camera)
        if not rec.exists_rig(rig.rig_id):
            rec.add_rig(rig)
        frame.rig_from_world = pose  # trivial rig: rig frame == camera frame
        rec.add_frame(frame)
        image = pycolmap.Image(
            name=name, keypoints=keypoints[name], camera_id=camera.camera_id, image_id=db_image.image_id
        )
        image.frame_id = frame.frame_id
        rec.add_image(image)
        rec.register_frame(frame.frame_id)
    if objs[0][1].camera_id == objs[1][1].camera_id and focal1 != focal2:
        logger.info("%s and %s share camera %d: using focal1 = %.1f", name1, name2, objs[0][1].camera_id, focal1)

    image_id1, image_id2 = objs[0][0].image_id, objs[1][0].image_id
    for xyz, i1, i2 in zip(points3D, idx1, idx2):
        track = pycolmap.Track()
        track.add_element(image_id1, int(i1))
        track.add_element(image_id2, int(i2))
        rec.add_point3D(xyz, track)
    rec.update_point_3d_errors()  # a new point's error is 0 until computed
    logger.info("two-view model %s / %s: %d points, mean reprojection error %.3f px before BA",
                name1, name2, len(points3D), rec.compute_mean_reprojection_error())

    config = pycolmap.BundleAdjustmentConfig()
    config.add_image(image_id1)
    config.add_image(image_id2)
    # Camera 1 is the world frame: keep it, and fix the scale with one coordinate of camera 2.
    config.set_constant_rig_from_world_pose(objs[0][3].frame_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    settings = BundleSettings(refine_focal_length=refine_focal, refine_extra_params=refine_extra_params,
                              max_num_iterations=max_num_iterations)
    summary = bundle_adjuster(rec, config, settings, num_threads=num_threads).solve()
    if not summary.is_solution_usable():
        raise MappingError(f"two-view bundle adjustment failed for {name1} / {name2}: {summary.brief_report()}")
    rec.update_point_3d_errors()
    removed = filter_points(rec, max_error=max_point_error)
    logger.info(
        "two-view BA: focal %s -> %s, mean reprojection error %.3f px (%d points removed: behind a camera "
        "or reprojected beyond %.1f px)",
        (round(float(focal1), 2), round(float(focal2), 2)),
        tuple(round(rec.cameras[o[1].camera_id].mean_focal_length(), 2) for o in objs),
        rec.compute_mean_reprojection_error(), removed, max_point_error,
    )
    return rec


def filter_points(rec: pycolmap.Reconstruction, *, max_error: float) -> int:
    """Delete the 3D points that lie behind a camera observing them or whose reprojection error
    exceeds `max_error` pixels (COLMAP's mapper filters its own; a model we return as is must
    too: one point behind a camera makes COLMAP report an error of 1e154). Returns how many."""
    bad = []
    for pid, point in rec.points3D.items():
        if point.error > max_error:
            bad.append(pid)
            continue
        for el in point.track.elements:
            if (rec.images[el.image_id].cam_from_world() * point.xyz)[2] <= 0:
                bad.append(pid)
                break
    for pid in bad:
        rec.delete_point3D(pid)
    return len(bad)


def model_file_sizes(rec: pycolmap.Reconstruction) -> dict[str, int]:
    """The sizes in bytes of the five files ``Reconstruction.write`` writes for ``rec`` (COLMAP 4.2's
    binary format, reconstruction_io_binary.cc: counts uint64, ids uint32, poses 7 doubles, names
    NUL-terminated UTF-8; images.bin holds the registered images, frames.bin the frames with a pose)."""
    rigs = 8
    for rig in rec.rigs.values():
        rigs += 8 + (8 if rig.num_sensors() > 0 else 0)
        rigs += sum(9 + (56 if pose is not None else 0) for pose in rig.non_ref_sensors.values())
    cameras = 8 + sum(24 + 8 * len(c.params) for c in rec.cameras.values())
    frames = 8 + sum(68 + 16 * len(f.data_ids) for f in rec.frames.values() if f.has_pose())
    images = 8 + sum(73 + len(rec.images[i].name.encode("utf-8")) + 24 * rec.images[i].num_points2D()
                     for i in rec.reg_image_ids())
    points = 8 + sum(51 + 8 * p.track.length() for p in rec.points3D.values())
    return {"rigs.bin": rigs, "cameras.bin": cameras, "frames.bin": frames, "images.bin": images,
            "points3D.bin": points}


def _check_model_files(rec: pycolmap.Reconstruction, folder: Path, path: Path) -> None:
    """WriteFailed unless `folder` holds the whole of `rec`, to be found at `path`."""
    short = []
    for name, size in model_file_sizes(rec).items():
        f = folder / name
        actual = f.stat().st_size if f.exists() else 0
        if actual != size:
            short.append(f"{name} {actual} of {size} bytes")
    if short:
        limit = files.size_limit()
        why = "disk full or quota?" if limit is None else f"disk full, quota or the file size limit ({limit} bytes)?"
        raise files.WriteFailed(f"could not write the model {path}: COLMAP wrote incomplete files "
                                f"({', '.join(short)}): {why}", path)


def write_reconstruction(rec: pycolmap.Reconstruction, path: str | os.PathLike[str]) -> Path:
    """Write ``rec`` in COLMAP's binary format to the directory ``path``, replacing it; return it.

    Written into a temporary folder and checked (:func:`model_file_sizes`) before it is renamed into
    place: a failure leaves ``path`` as it was and raises :class:`files.WriteFailed`."""
    p = Path(path)
    sizes = model_file_sizes(rec)
    files.check_room(p, sum(sizes.values()), largest=max(sizes.values()), what="the model")
    with files.atomic_dir(p, what="the model") as tmp:
        rec.write(str(tmp))
        _check_model_files(rec, tmp, p)
    return p


def _check_written(models: Mapping[int, pycolmap.Reconstruction], folder_of: Callable[[int], Path]) -> None:
    """Models COLMAP's mappers wrote themselves: a cut-off one is removed and is a WriteFailed."""
    for idx, rec in models.items():
        try:
            _check_model_files(rec, folder_of(idx), folder_of(idx))
        except files.WriteFailed:
            shutil.rmtree(folder_of(idx), ignore_errors=True)
            raise


def _seed_everything(seed: int | None) -> int:
    s = -1 if seed is None else int(seed)
    if s >= 0:
        pycolmap.set_random_seed(s)
    return s


def incremental_options(
    options: MappingOptions | None,
    *,
    num_threads: int,
    seed: int | None,
    constant_camera_ids: Iterable[int] = (),
    min_tri_angle: float | None = None,
    image_names: Iterable[str] = (),
) -> pycolmap.IncrementalPipelineOptions:
    """``IncrementalPipelineOptions`` with the knobs that decide forward-motion sets like ``lund``.

    ``options`` None keeps COLMAP's own defaults (only threads and seeds are set). Otherwise:
    ``abs_pose_min_num_inliers``, ``min_model_size``, ``multiple_models``, and
    ``refine_focal_length`` (False keeps every focal fixed in bundle adjustment AND in
    absolute-pose estimation: no P4Pf); ``min_tri_angle`` (degrees, default the options') is the
    smallest angle at which points are triangulated and kept. ``constant_camera_ids`` keeps those
    cameras' intrinsics fixed; ``image_names`` restricts mapping to these images.
    """
    o = pycolmap.IncrementalPipelineOptions()
    o.num_threads = num_threads
    o.mapper.num_threads = num_threads
    o.ba_min_num_residuals_for_cpu_multi_threading = BA_MIN_RESIDUALS_FOR_THREADS
    s = _seed_everything(seed)
    o.random_seed = s
    o.mapper.random_seed = s
    o.triangulation.random_seed = s
    o.constant_cameras = set(int(c) for c in constant_camera_ids)
    o.image_names = list(image_names)
    if options is None:
        return o
    o.min_model_size = options.min_model_size
    o.multiple_models = options.multiple_models
    o.mapper.abs_pose_min_num_inliers = options.abs_pose_min_num_inliers
    o.ba_refine_focal_length = options.refine_focal_length
    o.mapper.abs_pose_refine_focal_length = options.refine_focal_length
    o.ba_refine_principal_point = False
    # Triangulating and keeping points seen at small angles: what forward motion offers.
    angle = options.min_tri_angle if min_tri_angle is None else min_tri_angle
    o.triangulation.min_angle = angle
    o.mapper.filter_min_tri_angle = angle
    return o


def continue_incremental(
    db_path: str | os.PathLike[str],
    image_path: str | os.PathLike[str],
    init_dir: str | os.PathLike[str],
    output_dir: str | os.PathLike[str],
    options: pycolmap.IncrementalPipelineOptions,
    *,
    on_image_registered: Callable[[], None] | None = None,
    overwrite: bool = False,
    lock_timeout: float = 30.0,
) -> dict[int, pycolmap.Reconstruction]:
    """Continue COLMAP's incremental mapper from the model in ``init_dir``; models go to ``output_dir/<i>``.

    ``options``: see :func:`incremental_options`. ``on_image_registered()`` is called (no arguments,
    on COLMAP's thread) after each newly registered image, e.g. to advance a tqdm bar. Model 0 is
    the one grown from ``init_dir``; with ``multiple_models`` COLMAP may add further models from
    seeds it picks itself.
    ``output_dir`` must not contain models already unless ``overwrite``. Returns {} if COLMAP
    produced nothing.
    """
    init = Path(init_dir)
    if not (init / "images.bin").exists() and not (init / "images.txt").exists():
        raise MappingError(f"no COLMAP model in {init} (write the two-view model there first)")
    out = Path(output_dir)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise MappingError(f"output directory {out} is not empty (choose another or pass overwrite=True)")
        for child in out.iterdir():
            if child.is_dir() and child.name.isdigit():
                shutil.rmtree(child)
    out.mkdir(parents=True, exist_ok=True)
    _seed_everything(options.random_seed)
    # Continuing from input_path, COLMAP writes only model 0, straight into its output path
    # (no sub-folders); the other models are written here.
    models = call_colmap(lambda: pycolmap.incremental_mapping(
        str(db_path),
        str(image_path),
        str(out / "0"),
        options,
        input_path=str(init),
        next_image_callback=on_image_registered,
    ), db_path, timeout=lock_timeout)
    _check_written({i: m for i, m in models.items() if i == 0}, lambda i: out / "0")
    for idx, rec in models.items():
        if idx != 0:
            write_reconstruction(rec, out / str(idx))
        logger.info("incremental model %d: %d/%d images registered, %d points",
                    idx, rec.num_reg_images(), rec.num_images(), rec.num_points3D())
    return dict(models)


def incremental_from_scratch(
    db_path: str | os.PathLike[str],
    image_path: str | os.PathLike[str],
    output_dir: str | os.PathLike[str],
    *,
    options: pycolmap.IncrementalPipelineOptions,
    on_image_registered: Callable[[], None] | None = None,
    lock_timeout: float = 30.0,
) -> dict[int, pycolmap.Reconstruction]:
    """COLMAP's incremental mapper choosing its own seed pair, from the intrinsics in the database;
    models go to ``output_dir/<i>``."""
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    _seed_everything(options.random_seed)
    models = call_colmap(lambda: pycolmap.incremental_mapping(str(db_path), str(image_path), str(out), options,
                                                              next_image_callback=on_image_registered),
                         db_path, timeout=lock_timeout)
    _check_written(models, lambda i: out / str(i))
    for idx, rec in models.items():
        logger.info("incremental model %d (COLMAP's own seed): %d images registered, %d points",
                    idx, rec.num_reg_images(), rec.num_points3D())
    return dict(models)


def global_mapping(
    db_path: str | os.PathLike[str],
    image_path: str | os.PathLike[str],
    output_dir: str | os.PathLike[str],
    options: MappingOptions | None,
    *,
    num_threads: int,
    seed: int | None,
    image_names: Iterable[str] = (),
    lock_timeout: float = 30.0,
) -> dict[int, pycolmap.Reconstruction]:
    """COLMAP 4.2.1's global mapper (GLOMAP) from the intrinsics currently in the database.

    It does not estimate focal lengths itself: write them into the database first. Focal lengths
    are refined in its bundle adjustment unless ``options.refine_focal_length`` is False;
    ``options`` None keeps COLMAP's defaults (only threads and seeds are set). Models go to
    ``output_dir/<i>``; returns {} when it failed.
    """
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    o = pycolmap.GlobalPipelineOptions()
    o.num_threads = num_threads
    o.mapper.num_threads = num_threads
    s = _seed_everything(seed)
    o.random_seed = s
    o.mapper.random_seed = s
    o.mapper.rotation_averaging.random_seed = s
    o.mapper.global_positioning.random_seed = s
    o.mapper.retriangulation.random_seed = s
    o.mapper.global_positioning.use_gpu = False
    o.mapper.bundle_adjustment.ceres.use_gpu = False
    o.mapper.bundle_adjustment.ceres.min_num_residuals_for_cpu_multi_threading = BA_MIN_RESIDUALS_FOR_THREADS
    o.image_names = list(image_names)
    if options is not None:
        o.mapper.bundle_adjustment.refine_focal_length = options.refine_focal_length
        o.min_model_size = options.min_model_size
    models = call_colmap(lambda: pycolmap.global_mapping(str(db_path), str(image_path), str(out), o), db_path,
                         timeout=lock_timeout)
    _check_written(models, lambda i: out / str(i))
    for idx, rec in models.items():
        logger.info("global model %d: %d/%d images registered, %d points",
                    idx, rec.num_reg_images(), rec.num_images(), rec.num_points3D())
    return dict(models)


@dataclass
class MappingResult:
    """The models of the mapping stage (written to OUTPUT/sparse/<i>) and how they were obtained."""

    models: dict[int, pycolmap.Reconstruction]
    attempts: list[tuple[str, int]] = field(default_factory=list)  # (what was tried, images registered)

    @property
    def best(self) -> pycolmap.Reconstruction | None:
        """The model with the most registered images."""
        return max(self.models.values(), key=lambda m: m.num_reg_images(), default=None)


def _quality(models: Mapping[int, pycolmap.Reconstruction]) -> tuple:
    best = max(models.values(), key=lambda m: m.num_reg_images(), default=None)
    if best is None:
        return (0, 0.0)
    return (best.num_reg_images(), -(best.compute_mean_reprojection_error() or 0.0))


def run_mapping(db_path: Path, image_dir: Path, output: Path, init_rec: pycolmap.Reconstruction | None,
                images: Mapping[str, ImageRecord], options: MappingOptions, *, num_threads: int, seed: int,
                progress: bool = False, lock_timeout: float = 30.0, restrict: bool = False) -> MappingResult:
    """The mapping stage: continue from the two-view model (OUTPUT/init) into OUTPUT/sparse/<i>.

    ``images`` are the images to map (one scene); with ``restrict`` COLMAP is told to map only these
    (``image_names``), for a database that holds other scenes too.
    With two images the two-view model is the reconstruction (COLMAP itself gives none there).
    Incremental: our seed first; when images are left out, the same with points triangulated from
    smaller angles (forward motion), then COLMAP choosing its own seed from our calibration; the
    most complete model wins. Cameras with a user prior keep their intrinsics fixed.
    """
    sparse = output / "sparse"
    names = sorted(images) if restrict else ()
    if len(images) == 2:
        write_reconstruction(init_rec, sparse / "0")
        return MappingResult({0: init_rec}, [("two-view model", init_rec.num_reg_images())])
    if options.mapper is Mapper.GLOBAL:
        models = global_mapping(db_path, image_dir, sparse, options, num_threads=num_threads, seed=seed,
                                image_names=names, lock_timeout=lock_timeout)
        return MappingResult(models, [("global mapper", _quality(models)[0])])
    constant = sorted({r.camera_id for r in images.values() if r.has_prior_focal_length})

    def attempt(name: str, out: Path, tri_angle: float, own_seed: bool) -> dict:
        inc = incremental_options(options, num_threads=num_threads, seed=seed, constant_camera_ids=constant,
                                  min_tri_angle=tri_angle, image_names=names)
        bar = tqdm(total=len(images), initial=2 if own_seed else 0, desc=f"mapping ({name})", unit="image",
                   disable=not progress)
        try:
            if own_seed:
                return continue_incremental(db_path, image_dir, output / "init", out, inc,
                                            on_image_registered=lambda: bar.update(1), overwrite=True,
                                            lock_timeout=lock_timeout)
            return incremental_from_scratch(db_path, image_dir, out, options=inc,
                                            on_image_registered=lambda: bar.update(1), lock_timeout=lock_timeout)
        finally:
            bar.close()

    attempts = []
    if init_rec is not None:
        attempts.append(("seed", options.min_tri_angle, True))
        if options.relaxed_tri_angle < options.min_tri_angle:
            attempts.append(("seed, small angles", options.relaxed_tri_angle, True))
    attempts.append(("COLMAP's seed", options.min_tri_angle, False))
    result, best_dir = MappingResult({}), None
    for i, (name, tri, own) in enumerate(attempts):
        if i and _quality(result.models)[0] > (1.0 - options.retry_unregistered) * len(images) - 1e-9:
            break
        if i:
            logger.info("%d of %d images registered: mapping again (%s)", _quality(result.models)[0],
                        len(images), name)
        out = sparse if i == 0 else output / f"sparse-try{i}"
        models = attempt(name, out, tri, own)
        result.attempts.append((name, _quality(models)[0]))
        if _quality(models) > _quality(result.models):
            if best_dir is not None and best_dir != out:
                shutil.rmtree(best_dir, ignore_errors=True)
            result.models, best_dir = models, out
        else:
            shutil.rmtree(out, ignore_errors=True)
    if best_dir is not None and best_dir != sparse:
        shutil.rmtree(sparse, ignore_errors=True)
        best_dir.rename(sparse)
    return result


def model_summary(rec: pycolmap.Reconstruction) -> dict:
    """What the report needs of a model: counts, reprojection error, per registered image its focal
    length (pixels; mean of fx, fy), principal point, first distortion parameter (None without one)
    and camera id, keyed by image name."""
    images = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        extra = list(cam.extra_params_idxs())
        images[image.name] = {"focal": float(np.mean([cam.params[i] for i in cam.focal_length_idxs()])),
                              "pp": [float(cam.principal_point_x), float(cam.principal_point_y)],
                              "k1": float(cam.params[extra[0]]) if extra else None,
                              "camera_id": int(image.camera_id)}
    return {
        "num_reg_images": int(rec.num_reg_images()),
        "num_points3D": int(rec.num_points3D()),
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else None,
        "images": images,
    }


def set_colmap_verbosity(verbose: bool) -> None:
    """COLMAP logs every step through glog on stderr; keep warnings only unless verbose."""
    pycolmap.logging.minloglevel = 0 if verbose else 1


def read_model(path: str | os.PathLike[str]) -> pycolmap.Reconstruction:
    """A COLMAP model folder (binary or text) as a Reconstruction."""
    return pycolmap.Reconstruction(str(path))
