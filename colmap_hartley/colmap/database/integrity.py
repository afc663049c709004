"""SQLite's own check and the blob checks it cannot do: a damaged file is refused before anything touches it."""

from __future__ import annotations

import functools
import itertools
import logging
import math
import os
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pycolmap

from colmap_hartley.colmap.database.connection import READ_TIMEOUT, backup_path, connect_ro
from colmap_hartley.colmap.database.errors import UNCHANGED, DatabaseDamaged, DatabaseError, is_lock, locked
from colmap_hartley.colmap.database.records import model_name, pair_id_to_image_pair

logger = logging.getLogger(__name__)

__all__ = ["check_integrity", "require_intact"]


@functools.cache
def _num_params(model_id: int) -> int | None:
    try:
        return len(pycolmap.Camera.create_from_model_name(1, model_name(model_id), 1.0, 2, 2).params)
    except (DatabaseError, ValueError, TypeError):
        return None


def _pair_keys(m: np.ndarray) -> np.ndarray:
    return (m[:, 0].astype(np.uint64) << np.uint64(32)) | m[:, 1].astype(np.uint64)


def _blob_problems(conn: sqlite3.Connection) -> Iterator[str]:
    """What SQLite's check cannot see, because it checks structure, not content: each blob's size
    against its rows x cols (COLMAP asserts it when reading, in worker threads, where a failure aborts
    the process), indices inside the keypoint lists, and the traces of a zeroed or random block inside
    blobs (quick_check misses a zeroed LAST page of an overflow chain): non-finite or far-off keypoints,
    keypoints of zero size, all-zero descriptors, repeated matches. Lenient about positions: imported
    or synthetic keypoints may lie a little outside their image."""
    image_size: dict[int, tuple[float, float]] = {}
    num_keypoints: dict[int, int] = {}
    yield from _camera_problems(conn, image_size)
    yield from _keypoint_problems(conn, image_size, num_keypoints)
    yield from _descriptor_problems(conn, num_keypoints)
    for table in ("matches", "two_view_geometries"):
        yield from _match_problems(conn, table, image_size, num_keypoints)


def _camera_problems(conn: sqlite3.Connection, image_size: dict[int, tuple[float, float]]) -> Iterator[str]:
    """The cameras' and images' rows; fills `image_size` (image id -> its camera's width, height)."""
    size = {}
    for cid, model, w, h, params in conn.execute("SELECT camera_id, model, width, height, params FROM cameras"):
        n, blob = _num_params(model), params or b""
        if n is None:
            yield f"camera {cid}: unknown camera model {model!r}"
        elif len(blob) != 8 * n:
            yield f"camera {cid}: {len(blob)} bytes of parameters where its model has {n} numbers"
        elif not np.all(np.isfinite(np.frombuffer(blob, "<f8"))):
            yield f"camera {cid}: parameters that are not finite"
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            yield f"camera {cid}: size {w!r} x {h!r}"
        size[cid] = (w, h) if isinstance(w, int) and isinstance(h, int) else (math.inf, math.inf)
    for iid, name, cid in conn.execute("SELECT image_id, name, camera_id FROM images"):
        if cid not in size:
            yield f"image {iid} ({name!r}): its camera {cid!r} does not exist"
        image_size[iid] = size.get(cid, (math.inf, math.inf))


def _keypoint_problems(conn: sqlite3.Connection, image_size: dict[int, tuple[float, float]],
                       num_keypoints: dict[int, int]) -> Iterator[str]:
    """The keypoint blobs; fills `num_keypoints` (image id -> rows) for the sound ones."""
    for iid, rows, cols, data in conn.execute("SELECT image_id, rows, cols, data FROM keypoints"):
        nbytes = len(data or b"")
        if iid not in image_size:
            yield f"keypoints of image id {iid!r}, which does not exist"
            continue
        if not (isinstance(rows, int) and rows >= 0 and cols in (2, 4, 6) and nbytes == 4 * rows * cols):
            yield f"keypoints of image {iid}: {nbytes} bytes for {rows!r} x {cols!r} float32"
            continue
        num_keypoints[iid] = rows
        if not rows:
            continue
        kp = np.frombuffer(data, "<f4").reshape(rows, cols)
        w, h = image_size[iid]
        if not np.all(np.isfinite(kp)):
            yield f"keypoints of image {iid}: values that are not finite"
        elif not (np.all((kp[:, 0] >= -w) & (kp[:, 0] <= 2 * w)) and np.all((kp[:, 1] >= -h) & (kp[:, 1] <= 2 * h))):
            yield f"keypoints of image {iid}: far outside its {w} x {h} image"
        elif (cols == 6 and np.any(kp[:, 2] * kp[:, 5] - kp[:, 3] * kp[:, 4] == 0)) or \
                (cols == 4 and np.any(kp[:, 2] <= 0)):
            yield f"keypoints of image {iid}: keypoints of zero size (a block of zeros)"


def _descriptor_problems(conn: sqlite3.Connection, num_keypoints: dict[int, int]) -> Iterator[str]:
    for iid, rows, cols, data in conn.execute("SELECT image_id, rows, cols, data FROM descriptors"):
        nbytes = len(data or b"")
        if not (isinstance(rows, int) and isinstance(cols, int) and rows >= 0 and cols > 0
                and nbytes in (rows * cols, 4 * rows * cols)):
            yield f"descriptors of image {iid}: {nbytes} bytes for {rows!r} x {cols!r}"
        elif iid in num_keypoints and rows != num_keypoints[iid]:
            yield f"descriptors of image {iid}: {rows} for {num_keypoints[iid]} keypoints"
        elif rows and nbytes == rows * cols and not np.all(np.frombuffer(data, np.uint8).reshape(rows, cols).any(1)):
            yield f"descriptors of image {iid}: all-zero descriptors (a block of zeros)"  # SIFT's are normalised


def _match_problems(conn: sqlite3.Connection, table: str, image_size: dict[int, tuple[float, float]],
                    num_keypoints: dict[int, int]) -> Iterator[str]:
    """The rows of `table` (matches or two_view_geometries)."""
    extra = ", config, F, E, H" if table == "two_view_geometries" else ""
    for row in conn.execute(f"SELECT pair_id, rows, cols, data{extra} FROM {table}"):
        pid, rows, cols, data = row[:4]
        nbytes = len(data or b"")
        id1, id2 = pair_id_to_image_pair(pid) if isinstance(pid, int) else (None, None)
        if id1 not in image_size or id2 not in image_size:
            yield f"{table} of pair id {pid!r}: image id(s) {id1}, {id2} do not exist"
            continue
        if not (isinstance(rows, int) and rows >= 0 and cols == 2 and nbytes == 8 * rows):
            yield f"{table} of images {id1}/{id2}: {nbytes} bytes for {rows!r} x {cols!r} uint32"
            continue
        if rows:
            m = np.frombuffer(data, "<u4").reshape(rows, 2)
            if int(m[:, 0].max()) >= num_keypoints.get(id1, 0) or int(m[:, 1].max()) >= num_keypoints.get(id2, 0):
                yield f"{table} of images {id1}/{id2}: keypoint indices beyond the images' keypoints"
            elif len(np.unique(_pair_keys(m))) != rows:  # the same correspondence twice: zeroed rows
                yield f"{table} of images {id1}/{id2}: repeated matches (a block of zeros)"
        if extra:
            config = row[4]
            if not (isinstance(config, int) and 0 <= config < 64):
                yield f"two_view_geometries of images {id1}/{id2}: configuration {config!r}"
            for name, blob in zip("FEH", row[5:8]):
                if blob and (len(blob) != 72 or not np.all(np.isfinite(np.frombuffer(blob, "<f8")))):
                    yield f"two_view_geometries of images {id1}/{id2}: {name} is not a finite 3 x 3 matrix"


def check_integrity(path: str | os.PathLike[str], *, max_problems: int = 10) -> list[str]:
    """SQLite's ``quick_check`` and, if it passes, :func:`_blob_problems`: up to ``max_problems``
    problems, none for a sound database. Only reads. Not ``integrity_check``: it found nothing more, at
    twice the cost (docs/measurements.md, "Matching")."""
    p = Path(path)
    conn = connect_ro(p, READ_TIMEOUT)
    try:
        # One read transaction: the tables are compared with each other, and another run may be writing.
        conn.execute("BEGIN")
        rows = [r[0] for r in conn.execute(f"PRAGMA quick_check({int(max_problems)})")]
        # A row may hold several lines, headed "*** in database main ***".
        problems = [] if rows == ["ok"] else [
            ln for r in rows for ln in str(r).splitlines() if not ln.startswith("***")]
        if not problems:
            problems = list(itertools.islice(_blob_problems(conn), max_problems))
    except sqlite3.DatabaseError as exc:
        if is_lock(exc):
            raise locked(p, READ_TIMEOUT) from exc
        problems = [f"SQLite cannot read it: {exc}"]
    finally:
        conn.close()
    return problems


def damaged_message(p: Path, problems: list[str]) -> str:
    backup = backup_path(p)
    restore = (f"restore the backup colmap-hartley made before its first write (cp '{backup}' '{p}')"
               if backup.exists() else "restore it from a backup of yours")
    more = f" and {len(problems) - 1} more" if len(problems) > 1 else ""
    return (f"database {p} is damaged ({problems[0]}{more}); {UNCHANGED}. To recover: {restore}, or let COLMAP "
            f"make a new one from the images (colmap-hartley init --db NEW.db --image_path IMAGES, or colmap "
            f"feature_extractor and exhaustive_matcher --database_path NEW.db); sqlite3 '{p}' .recover "
            "salvages what is still readable")


def require_intact(path: str | os.PathLike[str]) -> None:
    """:func:`check_integrity`, or :class:`DatabaseDamaged` saying how to recover; the file is only read."""
    p = Path(path)
    t0 = time.perf_counter()
    problems = check_integrity(p)
    if problems:
        raise DatabaseDamaged(damaged_message(p, problems))
    logger.info("database %s: quick_check and blob checks passed (%.2f s)", p, time.perf_counter() - t0)
