"""The one writer: focal lengths, shared and split cameras, radial distortion, each call one transaction.

Not ``pycolmap.DatabaseTransaction``: it commits on exit also when the block raised (it has no
rollback), so a failure half-way through would be committed. Here: our own sqlite3 connection,
``BEGIN IMMEDIATE`` ... ``COMMIT``, ``ROLLBACK`` on any exception.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sqlite3
from collections.abc import Iterable, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from colmap_hartley.colmap.conventions import RADIAL_MODELS
from colmap_hartley.colmap.database.connection import connect, writable
from colmap_hartley.colmap.database.errors import (
    UNCHANGED,
    DatabaseError,
    DatabaseWriteFailed,
    is_lock,
    locked,
    sqlite_reason,
)
from colmap_hartley.colmap.database.read import read_images
from colmap_hartley.colmap.database.records import ImageRecord, model_name, param_idxs
from colmap_hartley.colmap.database.schema import check_database
from colmap_hartley.validation import check_fields

logger = logging.getLogger(__name__)

__all__ = ["WriteOptions", "share_camera", "split_camera", "write_calibration", "write_focal_lengths"]


@dataclass(kw_only=True)
class WriteOptions:
    """What the write stage puts into the database besides the focal lengths and shared cameras."""

    # calibrate: has_prior_focal_length = 1 on the cameras whose focal status is "ok" (its risk: `calibrate --help`)
    mark_priors: bool = False

    def __post_init__(self):
        check_fields(self)


def _encode_params(model: str, params: np.ndarray, focal: float) -> bytes:
    """``params`` with every focal entry set to ``focal`` (PINHOLE & co.: fx = fy = f)."""
    fidx, _ = param_idxs(model)
    new = np.array(params, dtype="<f8")
    new[fidx] = focal
    return new.tobytes()


@contextmanager
def _write_transaction(p: Path, timeout: float):
    """One write transaction: ``BEGIN IMMEDIATE`` (the write lock now, not at the first UPDATE),
    ``COMMIT`` at the end, ``ROLLBACK`` on any exception including KeyboardInterrupt. A lock held
    beyond ``timeout`` is :class:`DatabaseLocked`, a full disk or a read-only file
    :class:`DatabaseWriteFailed`; either way the database is as it was."""
    if not writable(p):
        raise DatabaseWriteFailed(f"could not write database {p}: read-only file or folder; {UNCHANGED}", p)
    conn = connect(p, "rw", timeout)
    try:
        try:
            conn.execute("BEGIN IMMEDIATE")
            yield conn
            conn.execute("COMMIT")  # in rollback-journal mode a reader makes this, not BEGIN, wait and fail
        except BaseException as exc:
            if conn.in_transaction:
                with contextlib.suppress(sqlite3.Error):
                    conn.execute("ROLLBACK")
            if isinstance(exc, sqlite3.OperationalError):
                if is_lock(exc):
                    raise locked(p, timeout) from exc
                raise DatabaseWriteFailed(f"could not write database {p}: {sqlite_reason(exc)}; {UNCHANGED}",
                                          p) from exc
            raise
    finally:
        conn.close()


def _check_focals(focals: Mapping[object, float]) -> None:
    for key, f in focals.items():
        if not (isinstance(f, (int, float, np.floating, np.integer)) and math.isfinite(f) and f > 0):
            raise ValueError(f"focal length for camera {key} must be a finite positive number, got {f!r}")


def _write_focals(conn: sqlite3.Connection, p: Path, focals: Mapping[int, float], *, set_prior: bool,
                  overwrite_priors: bool) -> list[int]:
    """The UPDATEs of :func:`write_focal_lengths` inside an open transaction; returns the skipped ids."""
    skipped: list[int] = []
    for cam_id in sorted(int(c) for c in focals):
        f = float(focals[cam_id])
        row = conn.execute(
            "SELECT model, params, prior_focal_length FROM cameras WHERE camera_id = ?", (cam_id,)
        ).fetchone()
        if row is None:
            raise DatabaseError(f"camera id {cam_id} is not in database {p} (stale camera ids?)")
        model_id, params_blob, prior = row
        if prior and not overwrite_priors:
            skipped.append(cam_id)
            continue
        blob = _encode_params(model_name(model_id), np.frombuffer(params_blob or b"", dtype="<f8"), f)
        conn.execute(
            "UPDATE cameras SET params = ?, prior_focal_length = ? WHERE camera_id = ?",
            (blob, 1 if (set_prior or prior) else 0, cam_id),
        )
    return skipped


def write_focal_lengths(
    db_path: str | os.PathLike[str],
    focals: Mapping[int, float],
    *,
    set_prior: bool,
    overwrite_priors: bool = False,
    timeout: float,
) -> list[int]:
    """Write focal lengths (pixels) into ``cameras.params`` in ONE transaction.

    ``focals`` maps camera_id -> f. Cameras whose ``prior_focal_length`` flag is already set
    (EXIF or the user's calibration) are skipped, logged, and their ids returned, unless
    ``overwrite_priors``. Note that a camera written earlier with ``set_prior=True`` counts as a
    prior on the next call. Models with fx and fy get fx = fy = f; principal point and distortion
    are kept. ``set_prior=True`` sets the flag on the written cameras, which makes COLMAP trust
    the focal (P3P instead of P4Pf at registration, CALIBRATED verification of new matches,
    the global mapper's strict filtering); False leaves the flag as it was (unset).

    The transaction is ``BEGIN IMMEDIATE`` ... ``COMMIT``; any exception (including
    KeyboardInterrupt) rolls it back and leaves the database unchanged. An unknown camera id,
    or a non-finite or non-positive focal, raises before anything is committed.
    Returns the sorted list of skipped camera ids.
    """
    p = Path(db_path)
    check_database(p, timeout=timeout)
    _check_focals(focals)
    with _write_transaction(p, timeout) as conn:
        skipped = _write_focals(conn, p, focals, set_prior=set_prior, overwrite_priors=overwrite_priors)
    if skipped:
        logger.info("kept the user's prior focal length of camera(s) %s", skipped)
    logger.info("wrote %d focal length(s) to %s", len(focals) - len(skipped), p)
    return skipped


def _share_camera(conn: sqlite3.Connection, p: Path, names: list[str]) -> tuple[int, int]:
    """The statements of :func:`share_camera` inside an open transaction: (camera id, cameras removed)."""
    camera_sensor = int(pycolmap.SensorType.CAMERA.value)
    rows = []
    for name in names:
        row = conn.execute(
            "SELECT images.image_id, images.camera_id, cameras.model, cameras.width, cameras.height, "
            "cameras.prior_focal_length FROM images JOIN cameras USING (camera_id) WHERE images.name = ?",
            (name,),
        ).fetchone()
        if row is None:
            raise DatabaseError(f"image {name!r} is not in database {p} (re-run feature extraction)")
        rows.append(row)
    target = rows[0][1]
    if len({r[2:5] for r in rows}) != 1:
        raise DatabaseError(
            f"images to share one camera differ in camera model or size in {p} "
            "(only images from one physical camera can share it)"
        )
    rig = conn.execute(
        "SELECT rig_id FROM rigs WHERE ref_sensor_id = ? AND ref_sensor_type = ?", (target, camera_sensor)
    ).fetchone()
    if rig is None:
        raise DatabaseError(f"camera {target} has no rig in {p} (open it once with COLMAP 4.x)")
    (target_rig,) = rig
    old_cameras = set()
    for image_id, camera_id, *_ in rows:
        if camera_id == target:
            continue
        frame = conn.execute(
            "SELECT frame_id FROM frame_data WHERE data_id = ? AND sensor_type = ?", (image_id, camera_sensor)
        ).fetchone()
        if frame is None:
            raise DatabaseError(f"image id {image_id} has no frame in {p} (open it once with COLMAP 4.x)")
        (n_data,) = conn.execute("SELECT COUNT(*) FROM frame_data WHERE frame_id = ?", frame).fetchone()
        if n_data != 1:
            raise DatabaseError(f"image id {image_id} is part of a multi-sensor frame (rig) in {p}; not shared")
        conn.execute("UPDATE images SET camera_id = ? WHERE image_id = ?", (target, image_id))
        conn.execute(
            "UPDATE frame_data SET sensor_id = ? WHERE data_id = ? AND sensor_type = ?",
            (target, image_id, camera_sensor),
        )
        conn.execute("UPDATE frames SET rig_id = ? WHERE frame_id = ?", (target_rig, frame[0]))
        old_cameras.add(camera_id)
    for camera_id in sorted(old_cameras):
        (still_used,) = conn.execute("SELECT COUNT(*) FROM images WHERE camera_id = ?", (camera_id,)).fetchone()
        if still_used:
            continue
        for (rig_id,) in conn.execute(
            "SELECT rig_id FROM rigs WHERE ref_sensor_id = ? AND ref_sensor_type = ?", (camera_id, camera_sensor)
        ).fetchall():
            (frames_left,) = conn.execute("SELECT COUNT(*) FROM frames WHERE rig_id = ?", (rig_id,)).fetchone()
            (sensors,) = conn.execute("SELECT COUNT(*) FROM rig_sensors WHERE rig_id = ?", (rig_id,)).fetchone()
            if frames_left == 0 and sensors == 0:
                conn.execute("DELETE FROM rigs WHERE rig_id = ?", (rig_id,))
        conn.execute("DELETE FROM cameras WHERE camera_id = ?", (camera_id,))
    logger.info("%d image(s) now share camera %d (%d camera(s) removed)", len(names), target, len(old_cameras))
    return int(target), len(old_cameras)


def split_camera(db_path: str | os.PathLike[str], names: Iterable[str], *, timeout: float) -> dict[str, int]:
    """The inverse of :func:`share_camera`: of the named images, which share one camera, the first
    (sorted by name) keeps it and every other gets its own copy (model, size, parameters and prior
    flag) with its own trivial rig, its frame moved there. One transaction. Returns name -> camera id."""
    p = Path(db_path)
    check_database(p, timeout=timeout)
    names = sorted(set(names))
    camera_sensor = int(pycolmap.SensorType.CAMERA.value)
    out: dict[str, int] = {}
    with _write_transaction(p, timeout) as conn:
        rows = []
        for name in names:
            row = conn.execute("SELECT image_id, camera_id FROM images WHERE name = ?", (name,)).fetchone()
            if row is None:
                raise DatabaseError(f"image {name!r} is not in database {p} (re-run feature extraction)")
            rows.append(row)
        if len({r[1] for r in rows}) != 1:
            raise DatabaseError(f"images to split do not share one camera in {p}")
        source = rows[0][1]
        model, width, height, params, prior = conn.execute(
            "SELECT model, width, height, params, prior_focal_length FROM cameras WHERE camera_id = ?",
            (source,)).fetchone()
        out[names[0]] = int(source)
        for name, (image_id, _) in zip(names[1:], rows[1:]):
            cam = conn.execute("INSERT INTO cameras (model, width, height, params, prior_focal_length) "
                               "VALUES (?, ?, ?, ?, ?)", (model, width, height, params, prior)).lastrowid
            rig = conn.execute("INSERT INTO rigs (ref_sensor_id, ref_sensor_type) VALUES (?, ?)",
                               (cam, camera_sensor)).lastrowid
            (frame_id,) = conn.execute("SELECT frame_id FROM frame_data WHERE data_id = ? AND sensor_type = ?",
                                       (image_id, camera_sensor)).fetchone()
            conn.execute("UPDATE images SET camera_id = ? WHERE image_id = ?", (cam, image_id))
            conn.execute("UPDATE frame_data SET sensor_id = ? WHERE data_id = ? AND sensor_type = ?",
                         (cam, image_id, camera_sensor))
            conn.execute("UPDATE frames SET rig_id = ? WHERE frame_id = ?", (rig, frame_id))
            out[name] = int(cam)
    logger.info("%d image(s) of camera %d now have a camera each", len(names), source)
    return out


def share_camera(
    db_path: str | os.PathLike[str],
    names: Iterable[str],
    focal: float | None = None,
    *,
    set_prior: bool = False,
    timeout: float,
) -> int:
    """Make the named images use ONE camera (the camera of the first name in sorted order).

    For a set like ``lund`` (one phone, one camera per image after extraction) this lets COLMAP
    refine one focal instead of letting each image drift. COLMAP 4.2.1 ties cameras to rigs (a
    rig's reference sensor is a camera, unique per rig), so besides ``images.camera_id`` this
    moves each image's frame into the shared camera's rig (``frames.rig_id``,
    ``frame_data.sensor_id``), then deletes the cameras and trivial rigs left without images.
    All cameras must have the same model and size, and every frame must hold a single image.
    ``focal`` (pixels), if given, is written to the shared camera (``set_prior`` as in
    :func:`write_focal_lengths`); if that camera has a user prior, its focal is kept and
    ``focal`` ignored with a warning. Cameras of the other images are dropped whatever their
    flags: choose ``names`` accordingly. One transaction: on any exception nothing changes.
    Returns the shared camera id.
    Existing two-view geometries are kept (COLMAP's shared-focal verification only runs at
    matching time).
    """
    p = Path(db_path)
    check_database(p, timeout=timeout)
    names = sorted(set(names))
    if not names:
        raise ValueError("share_camera needs at least one image name")
    if focal is not None:
        _check_focals({"shared": focal})
    with _write_transaction(p, timeout) as conn:
        target, _ = _share_camera(conn, p, names)
        if focal is not None and _write_focals(conn, p, {target: focal}, set_prior=set_prior,
                                               overwrite_priors=False):
            logger.warning("camera %d has a user prior focal length: keeping it, not %.1f", target, focal)
    return target


def _write_k1(conn: sqlite3.Connection, p: Path, k1: Mapping[int, float]) -> None:
    """The first radial parameter of each camera (SIMPLE_RADIAL, RADIAL: params[3]), inside an open
    transaction; cameras with a user prior focal length, and other models, are left as they are."""
    for cam_id in sorted(k1):
        model_id, params_blob, prior = conn.execute(
            "SELECT model, params, prior_focal_length FROM cameras WHERE camera_id = ?", (cam_id,)).fetchone()
        model = model_name(model_id)
        if prior or model not in RADIAL_MODELS:
            continue
        params = np.frombuffer(params_blob, dtype="<f8").copy()
        params[3] = float(k1[cam_id])
        conn.execute("UPDATE cameras SET params = ? WHERE camera_id = ?", (params.astype("<f8").tobytes(), cam_id))


def _mark_priors(conn: sqlite3.Connection, camera_of: Mapping[str, int], written: Iterable[int],
                 names: Iterable[str]) -> None:
    """``prior_focal_length = 1`` on each written camera all of whose images are in `names`."""
    names = set(names)
    images_of: dict[int, list[str]] = {}
    for name, cam_id in camera_of.items():
        images_of.setdefault(cam_id, []).append(name)
    for cam_id in sorted(written):
        if all(n in names for n in images_of.get(cam_id, [None])):
            conn.execute("UPDATE cameras SET prior_focal_length = 1 WHERE camera_id = ?", (cam_id,))


def write_calibration(
    db_path: str | os.PathLike[str],
    groups: Iterable[Iterable[str]],
    focals: Mapping[str, float],
    k1: Mapping[str, float] | None = None,
    *,
    mark_priors: Iterable[str] = (),
    timeout: float,
) -> tuple[list[int], dict[str, ImageRecord]]:
    """The calibration stage's writes, in ONE transaction: each group of image names is moved onto
    one camera (:func:`share_camera`), then the focal length of each named image (pixels) is written
    into its camera (:func:`write_focal_lengths`, ``set_prior=False``; user priors are kept), and its
    radial distortion ``k1`` (COLMAP's SIMPLE_RADIAL / RADIAL first radial parameter). The cameras
    written whose images are all in ``mark_priors`` get ``prior_focal_length = 1``, for another mapper.

    Returns (the camera ids whose user prior was kept, the images as they are now).
    """
    p = Path(db_path)
    check_database(p, timeout=timeout)
    _check_focals(focals)
    if k1 and not all(math.isfinite(v) for v in k1.values()):
        raise ValueError(f"radial distortion must be finite, got {dict(k1)}")
    with _write_transaction(p, timeout) as conn:
        for group in groups:
            names = sorted(set(group))
            if len(names) > 1:
                _share_camera(conn, p, names)
        camera_of = dict(conn.execute("SELECT name, camera_id FROM images"))
        missing = sorted(set(focals) - set(camera_of))
        if missing:
            raise DatabaseError(f"image {missing[0]!r} is not in database {p} (re-run feature extraction)")
        by_camera = {camera_of[n]: f for n, f in focals.items()}
        skipped = _write_focals(conn, p, by_camera, set_prior=False, overwrite_priors=False)
        _write_k1(conn, p, {camera_of[n]: v for n, v in (k1 or {}).items() if n in camera_of})
        _mark_priors(conn, camera_of, set(by_camera) - set(skipped), mark_priors)
    if skipped:
        logger.info("kept the user's prior focal length of camera(s) %s", skipped)
    logger.info("wrote %d focal length(s) to %s", len(by_camera) - len(skipped), p)
    return skipped, read_images(p)
