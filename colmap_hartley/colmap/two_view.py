"""The hand-built two-view model of the seed pair, in the camera-1 frame, bundle-adjusted (pycolmap 4.2.1).

Frames and conventions (COLMAP's): pixel coordinates with the centre of the top-left pixel at
(0.5, 0.5); ``cam_from_world`` maps world points into a camera, ``X_cam = R X_world + t``;
``cam2_from_cam1 = (R, t)`` means ``X2 = R X1 + t``. The model's world frame is the camera-1 frame.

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
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from colmap_hartley.colmap.bundle_adjustment import BundleSettings, bundle_adjuster
from colmap_hartley.colmap.database import DatabaseError, ImageRecord, call_colmap, read_images, read_keypoints
from colmap_hartley.colmap.mapping import MappingError, MappingOptions

logger = logging.getLogger(__name__)

__all__ = ["TwoViewSeed", "build_two_view_reconstruction", "filter_points"]

#: What the model is built from for one image: its database image, camera, rig and frame.
_DbObjects = tuple[pycolmap.Image, pycolmap.Camera, pycolmap.Rig, pycolmap.Frame]


@dataclass(frozen=True, eq=False)
class TwoViewSeed:
    """The seed pair: relative pose ``cam2_from_cam1 = (R [3, 3], t [3])``, points3D [N, 3] in the camera-1
    frame, point i observed by keypoint ``idx1[i]`` of ``name1`` and ``idx2[i]`` of ``name2`` (indices into
    :func:`colmap_hartley.colmap.database.read_keypoints`), and the starting focal lengths (pixels)."""

    name1: str
    name2: str
    focal1: float
    focal2: float
    R: np.ndarray = field(repr=False)
    t: np.ndarray = field(repr=False)
    points3D: np.ndarray = field(repr=False)
    idx1: np.ndarray = field(repr=False)
    idx2: np.ndarray = field(repr=False)


def _rigid(R: np.ndarray, t: np.ndarray) -> pycolmap.Rigid3d:
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("R must be a proper rotation matrix (R R^T = I, det R = +1)")
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)


def _checked(seed: TwoViewSeed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points3D, idx1, idx2) of `seed` as float64 [N, 3] and int64 [N]; ValueError for an unusable seed."""
    if seed.name1 == seed.name2:
        raise ValueError("the two images must differ")
    points3D = np.asarray(seed.points3D, dtype=np.float64).reshape(-1, 3)
    idx1 = np.asarray(seed.idx1, dtype=np.int64).reshape(-1)
    idx2 = np.asarray(seed.idx2, dtype=np.int64).reshape(-1)
    if not (len(points3D) == len(idx1) == len(idx2)):
        raise ValueError(f"points3D, idx1, idx2 lengths differ: {len(points3D)}, {len(idx1)}, {len(idx2)}")
    for f in (seed.focal1, seed.focal2):
        if not (np.isfinite(f) and f > 0):
            raise ValueError(f"focal lengths must be finite and positive, got {f!r}")
    return points3D, idx1, idx2


def _db_camera_rig_frame(db: pycolmap.Database, image_id: int) -> _DbObjects:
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


def _read_objects(db_path: str | os.PathLike[str], records: Mapping[str, ImageRecord], names: tuple[str, str], *,
                  lock_timeout: float) -> list[_DbObjects]:
    """The database objects of the two images, through :func:`call_colmap` (another program's lock)."""

    def read():
        with pycolmap.Database.open(str(db_path)) as db:
            return [_db_camera_rig_frame(db, records[n].image_id) for n in names]

    return call_colmap(read, db_path, timeout=lock_timeout)


def _assemble(seed: TwoViewSeed, cam2_from_cam1: pycolmap.Rigid3d, objs: list[_DbObjects],
              keypoints: Mapping[str, np.ndarray], points3D: np.ndarray, idx1: np.ndarray,
              idx2: np.ndarray) -> pycolmap.Reconstruction:
    """The model before adjustment: the database's cameras with the seed's focals, camera 1 at the origin,
    camera 2 at ``cam2_from_cam1``, and the seed's points with their two observations."""
    rec = pycolmap.Reconstruction()
    poses = [pycolmap.Rigid3d(), cam2_from_cam1]
    for (db_image, camera, rig, frame), focal, pose, name in zip(objs, (seed.focal1, seed.focal2), poses,
                                                                  (seed.name1, seed.name2)):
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
    if objs[0][1].camera_id == objs[1][1].camera_id and seed.focal1 != seed.focal2:
        logger.info("%s and %s share camera %d: using focal1 = %.1f", seed.name1, seed.name2,
                    objs[0][1].camera_id, seed.focal1)
    image_id1, image_id2 = objs[0][0].image_id, objs[1][0].image_id
    for xyz, i1, i2 in zip(points3D, idx1, idx2):
        track = pycolmap.Track()
        track.add_element(image_id1, int(i1))
        track.add_element(image_id2, int(i2))
        rec.add_point3D(xyz, track)
    rec.update_point_3d_errors()  # a new point's error is 0 until computed
    return rec


def _adjust(rec: pycolmap.Reconstruction, seed: TwoViewSeed, objs: list[_DbObjects], settings: BundleSettings, *,
            num_threads: int) -> None:
    """Bundle-adjust `rec` in place: camera 1 is the world frame, one coordinate of camera 2 fixes the scale."""
    config = pycolmap.BundleAdjustmentConfig()
    config.add_image(objs[0][0].image_id)
    config.add_image(objs[1][0].image_id)
    config.set_constant_rig_from_world_pose(objs[0][3].frame_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    summary = bundle_adjuster(rec, config, settings, num_threads=num_threads).solve()
    if not summary.is_solution_usable():
        raise MappingError(f"two-view bundle adjustment failed for {seed.name1} / {seed.name2}: "
                           f"{summary.brief_report()}")
    rec.update_point_3d_errors()


def build_two_view_reconstruction(
    db_path: str | os.PathLike[str],
    seed: TwoViewSeed,
    options: MappingOptions,
    *,
    refine_focal: bool,
    num_threads: int,
    lock_timeout: float,
    images: Mapping[str, ImageRecord] | None = None,
    keypoints: Mapping[str, np.ndarray] | None = None,
) -> pycolmap.Reconstruction:
    """A two-image COLMAP model of `seed` in the camera-1 frame, bundle-adjusted.

    Cameras are the database cameras of the two images (model, principal point and distortion kept)
    with the seed's focal lengths (fx = fy for PINHOLE-like models). If both images share one database
    camera, ``focal1`` is used and the focal is refined jointly. Camera 1: ``cam_from_world`` =
    identity; camera 2: ``cam2_from_cam1``.

    Bundle adjustment (``options.two_view_max_num_iterations``) refines poses, points and, when
    ``refine_focal``, the focal lengths; principal points and distortion stay fixed. Camera 1 stays at
    the origin; the scale is fixed by one coordinate of camera 2's translation, so ``|t|`` is preserved
    up to the refinement of its direction. Points then behind a camera or reprojected beyond
    ``options.two_view_max_point_error`` pixels are removed. ``images`` and ``keypoints`` are the
    database's as read (a snapshot), read here if not given.
    Raises :class:`MappingError` if the solver reports an unusable solution.
    """
    points3D, idx1, idx2 = _checked(seed)
    cam2_from_cam1 = _rigid(seed.R, seed.t)
    names = (seed.name1, seed.name2)
    records = read_images(db_path) if images is None else images
    for name in names:
        if name not in records:
            raise DatabaseError(f"image {name!r} is not in database {db_path} (wrong image name?)")
    if keypoints is None:
        keypoints = read_keypoints(db_path, list(names))
    for name, idx in zip(names, (idx1, idx2)):
        if len(idx) and (idx.min() < 0 or idx.max() >= len(keypoints[name])):
            raise ValueError(f"keypoint index out of range for {name!r} ({len(keypoints[name])} keypoints)")
    objs = _read_objects(db_path, records, names, lock_timeout=lock_timeout)
    rec = _assemble(seed, cam2_from_cam1, objs, keypoints, points3D, idx1, idx2)
    logger.info("two-view model %s / %s: %d points, mean reprojection error %.3f px before BA",
                seed.name1, seed.name2, len(points3D), rec.compute_mean_reprojection_error())
    settings = BundleSettings(refine_focal_length=refine_focal, max_num_iterations=options.two_view_max_num_iterations)
    _adjust(rec, seed, objs, settings, num_threads=num_threads)
    max_error = options.two_view_max_point_error
    removed = filter_points(rec, max_error=max_error)
    logger.info(
        "two-view BA: focal %s -> %s, mean reprojection error %.3f px (%d points removed: behind a camera "
        "or reprojected beyond %.1f px)",
        (round(float(seed.focal1), 2), round(float(seed.focal2), 2)),
        tuple(round(rec.cameras[o[1].camera_id].mean_focal_length(), 2) for o in objs),
        rec.compute_mean_reprojection_error(), removed, max_error,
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
