"""The COLMAP database boundary: checks, locks, integrity, backup, readers and the one writer.

Everything here is keyed by IMAGE NAME: COLMAP's image ids depend on the order in which a
multi-threaded extractor finished, so they differ from run to run.

Why raw ``sqlite3`` and not ``pycolmap.Database`` (verified against pycolmap 4.2.1):

* ``pycolmap.Database.open(path)`` creates the file if it is missing, creates every missing table
  and migrates older schemas in place (it rewrites ``PRAGMA user_version``). Opening a file only
  to *look* at it would therefore modify it, so checks and reads use a read-only sqlite3 URI.
* ``pycolmap.DatabaseTransaction`` runs ``BEGIN TRANSACTION`` on enter and ``END TRANSACTION``
  (that is, COMMIT) on exit, *also when the block raised*: it has no rollback. A failure half-way
  through a write would be committed. :func:`write_focal_lengths` therefore uses its own sqlite3
  connection with ``BEGIN IMMEDIATE`` ... ``COMMIT`` and ``ROLLBACK`` on any exception.
* COLMAP opens databases with ``journal_mode=WAL`` and ``synchronous=OFF``. In WAL mode recent
  commits may live in ``<db>-wal`` only, so copying the ``.db`` file alone can lose data: backups
  use the sqlite3 online-backup API, which reads through the WAL.
* A ``pycolmap.Database`` that another part of the process keeps open is just another sqlite
  connection: our write waits up to ``timeout`` seconds for its locks and otherwise fails cleanly.

Faults of the user's file (issue 12; measured with pycolmap 4.2.1, see the README's "Reliability"):

* COLMAP sets no busy timeout and every ``pycolmap.Database.open`` writes (``PRAGMA user_version``),
  so a database another program holds makes every pycolmap call fail at once ("No registered
  database factory succeeded"). :func:`wait_for_write_access` waits a bounded time for the lock
  COLMAP will need, writing nothing; :func:`call_colmap` retries a pycolmap call whose open met a
  lock; :func:`exclusive_use` keeps a second colmap-hartley run out of COLMAP's writing threads (a
  lock met there aborts the process, uncatchably).
* :func:`require_intact` runs SQLite's ``quick_check`` and checks the blobs SQLite cannot (sizes
  against rows x cols, indices, runs of zeros): a damaged file is refused before anything touches it.
* Reading connections are ``mode=rw`` with ``PRAGMA query_only``, not ``mode=ro``: a read-only
  connection to a WAL database creates ``-wal``/``-shm`` files it cannot remove and leaves them behind.
* pycolmap links its own SQLite: its connections and this process's ``sqlite3`` cannot see each other's
  locks, so the two are only ever used one after the other on a database, never at the same time.

Blob layouts (COLMAP 4.2.1): ``cameras.params`` float64[num_params]; ``keypoints.data``
float32[rows, cols] with cols in {2, 4, 6} and x, y first (centre of the top-left pixel at
(0.5, 0.5)); ``matches.data`` and ``two_view_geometries.data`` uint32[rows, 2], column 0 indexing
the keypoints of the image with the smaller id; ``two_view_geometries.F`` float64[3, 3] row-major
with x2^T F x1 = 0 for (image_id1 < image_id2).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import itertools
import logging
import math
import os
import shutil
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np
import pycolmap

from colmap_hartley import files
from colmap_hartley.colmap.conventions import RADIAL_MODELS

logger = logging.getLogger(__name__)

__all__ = [
    "BACKUP_SUFFIX",
    "DatabaseDamaged",
    "DatabaseError",
    "DatabaseLocked",
    "DatabaseWriteFailed",
    "ImageRecord",
    "PairMatches",
    "Snapshot",
    "TwoViewConfig",
    "backup_database",
    "call_colmap",
    "check_database",
    "check_integrity",
    "create_database",
    "exclusive_use",
    "focal_length",
    "image_cameras",
    "image_pair_to_pair_id",
    "names_with_features",
    "pair_id_to_image_pair",
    "principal_point",
    "read_images",
    "read_keypoints",
    "read_snapshot",
    "read_verified_pairs",
    "require_intact",
    "share_camera",
    "split_camera",
    "upgrade_database",
    "wait_for_write_access",
    "write_calibration",
    "write_focal_lengths",
]

BACKUP_SUFFIX = ".hartley-backup"

#: COLMAP's pair-id base (``kMaxNumImages`` in COLMAP 4.2.1).
_MAX_NUM_IMAGES = 2147483647

#: Tables and columns that pycolmap 4.2.1 creates in an empty database (read from
#: ``Database.open`` on a new file). Extra tables or columns are tolerated.
REQUIRED_SCHEMA: dict[str, frozenset[str]] = {
    "cameras": frozenset({"camera_id", "model", "width", "height", "params", "prior_focal_length"}),
    "images": frozenset({"image_id", "name", "camera_id"}),
    "rigs": frozenset({"rig_id", "ref_sensor_id", "ref_sensor_type"}),
    "rig_sensors": frozenset({"rig_id", "sensor_id", "sensor_type", "sensor_from_rig"}),
    "frames": frozenset({"frame_id", "rig_id"}),
    "frame_data": frozenset({"frame_id", "data_id", "sensor_id", "sensor_type"}),
    "keypoints": frozenset({"image_id", "rows", "cols", "data"}),
    "descriptors": frozenset({"image_id", "type", "rows", "cols", "data"}),
    "matches": frozenset({"pair_id", "rows", "cols", "data"}),
    "two_view_geometries": frozenset({"pair_id", "rows", "cols", "data", "config", "F", "E", "H"}),
    "pose_priors": frozenset({"pose_prior_id", "corr_data_id", "corr_sensor_id", "corr_sensor_type"}),
}
#: Tables without which a file is not a COLMAP database at all (any version).
_COLMAP_CORE_TABLES = ("cameras", "images", "keypoints")
#: ``PRAGMA user_version`` written by pycolmap 4.2.1 (MakeDatabaseVersionNumber(4, 2, 1, 0)).
_PYCOLMAP_USER_VERSION = 4020100

_SQLITE_MAGIC = b"SQLite format 3\x00"


class DatabaseError(Exception):
    """A problem with the user's COLMAP database; ``str(err)`` is one line saying what to do."""


class DatabaseLocked(DatabaseError):
    """Another program (COLMAP's GUI, another tool or run) held the database beyond the lock timeout."""


class DatabaseDamaged(DatabaseError):
    """The file fails SQLite's own check or the blob checks; it was left as it was."""


class DatabaseWriteFailed(DatabaseError, files.WriteFailed):
    """The database, its backup or a new database could not be written (disk full, quota, file size
    limit, read-only folder); nothing partial was left and the database is as it was."""


#: What every refusal says about the user's file.
_UNCHANGED = "the database was not changed"


class TwoViewConfig:
    """``TwoViewGeometry.config`` values of COLMAP 4.2.1 (``pycolmap.TwoViewGeometryConfiguration``)."""

    UNDEFINED = 0
    DEGENERATE = 1
    CALIBRATED = 2
    UNCALIBRATED = 3
    PLANAR = 4
    PANORAMIC = 5
    PLANAR_OR_PANORAMIC = 6
    WATERMARK = 7
    MULTIPLE = 8
    CALIBRATED_RIG = 9


# The pybind enum is the source of truth; fail loudly at import if a new pycolmap renumbers it.
for _name, _value in vars(TwoViewConfig).items():
    if _name.isupper():
        assert int(getattr(pycolmap.TwoViewGeometryConfiguration, _name).value) == _value, _name


@dataclass(frozen=True)
class ImageRecord:
    """One image row joined with its camera row.

    ``model`` is COLMAP's model name (e.g. ``"SIMPLE_RADIAL"``); ``params`` is the camera's
    parameter vector in COLMAP's order for that model (see :func:`focal_length`,
    :func:`principal_point`). ``has_prior_focal_length`` is the camera's
    ``prior_focal_length`` flag: True means the focal came from EXIF or the user.
    """

    name: str
    image_id: int
    camera_id: int
    width: int
    height: int
    model: str
    params: tuple[float, ...]
    has_prior_focal_length: bool


@dataclass(frozen=True, eq=False)
class PairMatches:
    """Correspondences of one image pair, ordered so that ``name1 < name2``.

    ``matches`` is int64 [M, 2]: column 0 indexes the keypoints of ``name1``, column 1 those of
    ``name2`` (rows of :func:`read_keypoints`). ``verified_config`` is a :class:`TwoViewConfig`
    value (``UNDEFINED`` for raw, unverified matches); ``num_inliers`` is ``len(matches)``.
    ``F`` is COLMAP's fundamental matrix with ``x2^T F x1 = 0`` (x1 in ``name1``, x2 in ``name2``,
    homogeneous COLMAP pixel coordinates), or None when COLMAP stored none.
    """

    name1: str
    name2: str
    matches: np.ndarray = field(repr=False)
    verified_config: int
    num_inliers: int
    F: np.ndarray | None = field(default=None, repr=False)


# --------------------------------------------------------------------------------------------
# Connections and checks


def _connect(path: Path, mode: str, timeout: float) -> sqlite3.Connection:
    """A connection that never creates the file; ``isolation_level=None``: no implicit transactions."""
    return sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode={mode}", uri=True, timeout=timeout,
                           isolation_level=None)


def _writable(path: Path) -> bool:
    return os.access(path, os.W_OK) and os.access(path.parent, os.W_OK | os.X_OK)


def _connect_ro(path: Path, timeout: float = 10.0) -> sqlite3.Connection:
    """A reading connection: never creates the file, cannot write, leaves no file behind.

    ``mode=rw`` with ``query_only`` rather than ``mode=ro``: on a WAL database a read-only connection
    creates ``-wal``/``-shm`` and cannot delete them on close; a read-write one deletes them when it is
    the last to close. In a read-only folder no ``-shm`` can be made, and ``immutable`` is the only way
    to read a WAL database there (nobody can write it through this path either)."""
    path = Path(path)
    if not _writable(path):
        return _connect(path, "ro&immutable=1", timeout)
    conn = _connect(path, "rw", timeout)
    conn.execute("PRAGMA query_only = ON")
    return conn


def _is_lock(exc: sqlite3.Error) -> bool:
    name = getattr(exc, "sqlite_errorname", "") or ""
    return name.startswith(("SQLITE_BUSY", "SQLITE_LOCKED")) or "locked" in str(exc)


def _sqlite_reason(exc: sqlite3.Error) -> str:
    """Why SQLite could not write, in a few words."""
    name = getattr(exc, "sqlite_errorname", "") or ""
    if name.startswith("SQLITE_FULL"):
        return "no space left on the device (SQLite: database or disk is full)"
    if name.startswith("SQLITE_IOERR"):  # also how SQLite reports a file size limit (EFBIG)
        limit = files.size_limit()
        return "disk I/O error" + (f" (the file size limit, ulimit -f, is {limit} bytes)" if limit is not None
                                   else ": disk full, quota or a failing disk?")
    if name.startswith("SQLITE_READONLY") or "readonly" in str(exc):
        return "read-only file or folder"
    if name.startswith("SQLITE_CANTOPEN"):
        return "cannot open or create the file (read-only or missing folder?)"
    return f"SQLite: {exc}"


def _locked(p: Path, waited: float, tail: str = _UNCHANGED) -> DatabaseLocked:
    return DatabaseLocked(
        f"database {p} is locked by another program (waited {waited:g} s): close COLMAP's GUI or the tool "
        f"writing to it and run again, or wait longer with --lock_timeout SECONDS; {tail}")


#: What a refusal in the middle of COLMAP's work says (its finished transactions stay).
_RESUME = "COLMAP's work so far is kept: run again to resume"


def _columns(conn: sqlite3.Connection, table: str) -> set[str]:
    return {row[1] for row in conn.execute(f"PRAGMA table_info({table})")}


def check_database(path: str | os.PathLike[str], *, timeout: float = 10.0) -> None:
    """Raise :class:`DatabaseError` unless ``path`` is a COLMAP 4.2.1-style database.

    Rejects a missing path, a directory, a file that is not SQLite, an SQLite file without
    COLMAP's tables, and a COLMAP database of an older schema (no ``rigs``/``frames``: pycolmap
    would migrate it in place on open, see :func:`upgrade_database`). Opens the file read-only:
    it never creates or modifies it. A file another program locks for reading (rollback-journal mode)
    is waited for up to ``timeout`` seconds, then :class:`DatabaseLocked`.
    """
    p = Path(path)
    if not p.exists():
        raise DatabaseError(f"database not found: {p} (run feature extraction first or fix the path)")
    if not p.is_file():
        raise DatabaseError(f"database path is not a file: {p} (pass the .db file, not its folder)")
    with open(p, "rb") as fh:
        magic = fh.read(len(_SQLITE_MAGIC))
    if magic != _SQLITE_MAGIC:
        if not magic:
            raise DatabaseError(f"database file is empty: {p} (delete it and run feature extraction)")
        raise DatabaseError(f"not an SQLite file: {p} (pass the COLMAP database, e.g. database.db)")
    try:
        conn = _connect_ro(p, timeout)
        try:
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            columns = {t: _columns(conn, t) for t in REQUIRED_SCHEMA if t in tables}
            (user_version,) = conn.execute("PRAGMA user_version").fetchone()
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:  # also "file is not a database", "malformed"
        if _is_lock(exc):
            raise _locked(p, timeout) from exc
        raise DatabaseDamaged(_damaged_message(p, [f"SQLite cannot read it: {exc}"])) from exc

    missing_core = [t for t in _COLMAP_CORE_TABLES if t not in tables]
    if missing_core:
        raise DatabaseError(
            f"not a COLMAP database: {p} lacks table(s) {', '.join(missing_core)} "
            "(pass the database written by COLMAP feature extraction)"
        )
    missing_tables = sorted(t for t in REQUIRED_SCHEMA if t not in tables)
    if missing_tables:
        raise DatabaseError(
            f"COLMAP database {p} has an older schema (no {', '.join(missing_tables)}); "
            "upgrade it with colmap_hartley.colmap.database.upgrade_database() or by opening it once "
            "with COLMAP >= 4.0, after keeping a copy"
        )
    for table, required in REQUIRED_SCHEMA.items():
        lacking = sorted(required - columns[table])
        if lacking:
            raise DatabaseError(
                f"unexpected COLMAP schema in {p}: table {table} lacks column(s) {', '.join(lacking)} "
                "(open it once with COLMAP/pycolmap 4.2 to migrate it, after keeping a copy)"
            )
    if user_version // 10000 > _PYCOLMAP_USER_VERSION // 10000:
        # A newer minor release may have changed the schema in ways the checks above do not see.
        major, minor = divmod(user_version // 10000, 100)
        raise DatabaseError(
            f"database {p} was written by a newer COLMAP ({major}.{minor}, user_version {user_version}); "
            "this tool uses pycolmap 4.2: work on a copy made with COLMAP 4.2, or update colmap-hartley"
        )
    if user_version > _PYCOLMAP_USER_VERSION:
        logger.warning(
            "database %s was written by a newer COLMAP patch release (user_version %d > %d); reading it",
            p, user_version, _PYCOLMAP_USER_VERSION,
        )


def upgrade_database(path: str | os.PathLike[str]) -> Path:
    """Back the database up (:func:`backup_database`), then let pycolmap 4.2.1 migrate it in place.

    Returns the backup path. Only for files that :func:`check_database` calls "older schema".
    """
    p = Path(path)
    if not p.is_file():
        raise DatabaseError(f"database not found: {p} (nothing to upgrade)")
    backup = backup_database(p, check=False)
    db = pycolmap.Database.open(str(p))  # migrates tables and user_version
    db.close()
    check_database(p)
    return backup


def backup_database(path: str | os.PathLike[str], *, check: bool = True) -> Path:
    """Make a consistent copy ``<path>.hartley-backup`` next to the database; return its path.

    Policy: the FIRST backup is kept forever. If ``<path>.hartley-backup`` already exists it is
    returned untouched, because by then the database may already hold this tool's writes and
    overwriting would destroy the user's original. Delete the backup by hand to take a new one.

    The copy goes through sqlite3's online-backup API (consistent even with a live WAL) into a
    temporary file without a journal (``journal_mode=OFF``: it is deleted on any failure, so no
    ``-journal`` can stay behind), is ``quick_check``-ed, then renamed into place. Room for it is
    checked first. Any failure removes every temporary and raises :class:`DatabaseWriteFailed`;
    the database itself is only read.
    """
    p = Path(path)
    if check:
        check_database(p)
    backup = p.with_name(p.name + BACKUP_SUFFIX)
    if backup.exists():
        logger.info("keeping existing backup %s (the first backup is never overwritten)", backup)
        return backup
    if not os.access(p.parent, os.W_OK | os.X_OK):
        raise DatabaseWriteFailed(f"could not write the backup {backup}: the database's folder is read-only; "
                                  f"{_UNCHANGED}", backup)
    files.remove_stale_temporaries(p.parent)
    wal = Path(f"{p}-wal")
    need = p.stat().st_size + (wal.stat().st_size if wal.exists() else 0)
    try:
        files.check_room(backup, need, what="the backup", tail=f"; {_UNCHANGED}")
    except files.WriteFailed as exc:
        raise DatabaseWriteFailed(str(exc), backup) from None
    tmp = files.temp_name(backup)
    try:
        src = _connect_ro(p)
        try:
            dst = sqlite3.connect(tmp, isolation_level=None)
            try:
                dst.execute("PRAGMA journal_mode = OFF")
                src.backup(dst)
                (result,) = dst.execute("PRAGMA quick_check(1)").fetchone()
            finally:
                dst.close()
        finally:
            src.close()
        if result != "ok":
            raise DatabaseWriteFailed(f"could not write the backup {backup}: the copy reads back damaged "
                                      f"({result}); {_UNCHANGED}", backup)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, backup)
    except (OSError, sqlite3.Error) as exc:
        _remove_database_files(tmp)
        if isinstance(exc, sqlite3.Error) and _is_lock(exc):
            raise _locked(p, 10.0) from exc
        reason = _sqlite_reason(exc) if isinstance(exc, sqlite3.Error) else files.describe(exc)
        raise DatabaseWriteFailed(f"could not write the backup {backup}: {reason}; {_UNCHANGED}", backup) from exc
    except BaseException:
        _remove_database_files(tmp)
        raise
    logger.info("backed up %s to %s", p, backup)
    return backup


def _remove_database_files(p: Path) -> None:
    for suffix in ("", "-journal", "-wal", "-shm"):
        with contextlib.suppress(OSError):
            Path(f"{p}{suffix}").unlink(missing_ok=True)


def create_database(path: str | os.PathLike[str]) -> bool:
    """Create an empty COLMAP database at ``path`` unless a file is there; True if this call made it.

    pycolmap creates it under a temporary name in the same folder, which is then hard-linked to
    ``path`` (a second run creating the same database at the same moment keeps the first one's file)
    and removed. A failure (disk full, read-only folder) removes the temporary files and raises
    :class:`DatabaseWriteFailed`: nothing is left at ``path``.
    """
    p = Path(path)
    if p.exists():
        return False
    if not os.access(p.parent, os.W_OK | os.X_OK):
        raise DatabaseWriteFailed(f"could not create database {p}: its folder is not writable", p)
    tmp = files.temp_name(p)
    try:
        pycolmap.Database.open(str(tmp)).close()
        try:
            os.link(tmp, p)
        except FileExistsError:
            return False
        except OSError:  # a file system without hard links: a rename (which would replace a racing file)
            if p.exists():
                return False
            os.rename(tmp, p)
        return True
    except (RuntimeError, OSError) as exc:
        raise DatabaseWriteFailed(f"could not create database {p}: COLMAP could not write it: {_no_room(p.parent)}",
                                  p) from exc
    finally:
        _remove_database_files(tmp)


def _no_room(folder: Path) -> str:
    """What may have stopped a write COLMAP gives no reason for."""
    facts = []
    with contextlib.suppress(OSError):
        facts.append(f"{shutil.disk_usage(folder).free / 1e6:.1f} MB free on its disk")
    limit = files.size_limit()
    if limit is not None:
        facts.append(f"ulimit -f {limit} bytes")
    return "disk full, quota, file size limit or a read-only file?" + (f" ({'; '.join(facts)})" if facts else "")


# --------------------------------------------------------------------------------------------
# Locks and integrity: before anything touches the database


def wait_for_write_access(path: str | os.PathLike[str], timeout: float) -> float:
    """Wait up to ``timeout`` seconds until the database can be written (the lock COLMAP needs to open
    it); return the seconds waited. Writes nothing and leaves no file.

    ``BEGIN EXCLUSIVE`` + ``ROLLBACK`` with SQLite's busy handler: in WAL mode it waits for another
    writer only (readers do not stop COLMAP), in rollback-journal mode for readers too (COLMAP's open
    switches the file to WAL, which needs it alone): exactly when pycolmap can open the file.
    Raises :class:`DatabaseLocked` after the timeout, :class:`DatabaseWriteFailed` when the file or
    its folder is read-only.
    """
    p = Path(path)
    t0 = time.monotonic()
    if not _writable(p):
        raise DatabaseWriteFailed(f"cannot write database {p}: read-only file or folder; {_UNCHANGED}", p)
    conn = _connect(p, "rw", timeout)
    try:
        conn.execute("BEGIN EXCLUSIVE")
        conn.execute("ROLLBACK")
    except sqlite3.OperationalError as exc:
        if _is_lock(exc):
            raise _locked(p, timeout) from exc
        raise DatabaseWriteFailed(f"cannot write database {p}: {_sqlite_reason(exc)}; {_UNCHANGED}", p) from exc
    finally:
        conn.close()
    return time.monotonic() - t0


@functools.cache
def _num_params(model_id: int) -> int | None:
    try:
        return len(pycolmap.Camera.create_from_model_name(1, _model_name(model_id), 1.0, 2, 2).params)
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
    image_size = {}
    for iid, name, cid in conn.execute("SELECT image_id, name, camera_id FROM images"):
        if cid not in size:
            yield f"image {iid} ({name!r}): its camera {cid!r} does not exist"
        image_size[iid] = size.get(cid, (math.inf, math.inf))
    num_keypoints: dict[int, int] = {}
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
    for iid, rows, cols, data in conn.execute("SELECT image_id, rows, cols, data FROM descriptors"):
        nbytes = len(data or b"")
        if not (isinstance(rows, int) and isinstance(cols, int) and rows >= 0 and cols > 0
                and nbytes in (rows * cols, 4 * rows * cols)):
            yield f"descriptors of image {iid}: {nbytes} bytes for {rows!r} x {cols!r}"
        elif iid in num_keypoints and rows != num_keypoints[iid]:
            yield f"descriptors of image {iid}: {rows} for {num_keypoints[iid]} keypoints"
        elif rows and nbytes == rows * cols and not np.all(np.frombuffer(data, np.uint8).reshape(rows, cols).any(1)):
            yield f"descriptors of image {iid}: all-zero descriptors (a block of zeros)"  # SIFT's are normalised
    for table in ("matches", "two_view_geometries"):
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
    problems, none for a sound database. Only reads. (``integrity_check`` found nothing more on 1800
    damaged copies; it adds index checks that cost as much again.)"""
    p = Path(path)
    conn = _connect_ro(p)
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
        if _is_lock(exc):
            raise _locked(p, 10.0) from exc
        problems = [f"SQLite cannot read it: {exc}"]
    finally:
        conn.close()
    return problems


def _damaged_message(p: Path, problems: list[str]) -> str:
    backup = p.with_name(p.name + BACKUP_SUFFIX)
    restore = (f"restore the backup colmap-hartley made before its first write (cp '{backup}' '{p}')"
               if backup.exists() else "restore it from a backup of yours")
    more = f" and {len(problems) - 1} more" if len(problems) > 1 else ""
    return (f"database {p} is damaged ({problems[0]}{more}); {_UNCHANGED}. To recover: {restore}, or let COLMAP "
            f"make a new one from the images (colmap-hartley init --db NEW.db --image_path IMAGES, or colmap "
            f"feature_extractor and exhaustive_matcher --database_path NEW.db); sqlite3 '{p}' .recover "
            "salvages what is still readable")


def require_intact(path: str | os.PathLike[str]) -> None:
    """:func:`check_integrity`, or :class:`DatabaseDamaged` saying how to recover; the file is only read."""
    p = Path(path)
    t0 = time.perf_counter()
    problems = check_integrity(p)
    if problems:
        raise DatabaseDamaged(_damaged_message(p, problems))
    logger.info("database %s: quick_check and blob checks passed (%.2f s)", p, time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
# COLMAP's own calls on the database

_FLOCKS: dict[tuple[int, int], int] = {}
_FLOCKS_GUARD = threading.Lock()


@contextmanager
def exclusive_use(path: str | os.PathLike[str], timeout: float, poll: float = 0.2) -> Iterator[float]:
    """One colmap-hartley process at a time on a database (``flock`` on its file), yielding the seconds
    waited; :class:`DatabaseLocked` after ``timeout``.

    For the stages in which COLMAP's own threads write (import, extraction, matching): a lock they
    meet there aborts the process, and two runs creating one database aborted the second (SIGABRT).
    ``flock`` and SQLite's ``fcntl`` locks are independent on Linux and macOS. The descriptor stays
    open for the life of the process: closing any descriptor of a file drops every ``fcntl`` lock the
    process holds on it, SQLite's included.
    """
    p = Path(path)
    st = p.stat()
    with _FLOCKS_GUARD:
        for key, old in list(_FLOCKS.items()):  # files deleted since: nobody can lock them any more
            if os.fstat(old).st_nlink == 0:
                os.close(old)
                del _FLOCKS[key]
        fd = _FLOCKS.get((st.st_dev, st.st_ino))
        if fd is None:
            fd = _FLOCKS[(st.st_dev, st.st_ino)] = os.open(p, os.O_RDONLY)
    t0 = time.monotonic()
    told = False
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            waited = time.monotonic() - t0
            if waited >= timeout:
                raise DatabaseLocked(
                    f"database {p} is in use by another colmap-hartley run (extracting or matching; waited "
                    f"{timeout:g} s): run again when it has finished, or wait longer with --lock_timeout SECONDS; "
                    f"{_RESUME}") from None
            if not told and waited > 1.0:
                logger.warning("waiting for another colmap-hartley run on %s (up to %g s)", p, timeout)
                told = True
            time.sleep(poll)
    try:
        yield time.monotonic() - t0
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)


_OPEN_FAILED = "No registered database factory succeeded"
T = TypeVar("T")


def call_colmap(fn: Callable[[], T], path: str | os.PathLike[str], *, timeout: float, attempts: int = 5) -> T:
    """``fn()``, a pycolmap call on the database ``path``; when COLMAP could not open the database
    (it has no busy timeout: another program's lock makes it fail at once), wait for the lock
    (:func:`wait_for_write_access`, within ``timeout`` in all) and call again.

    For pycolmap's calls that are safe to repeat after a failed open (import, extraction and matching
    skip what is done; readers and mappers start over). A lasting lock is :class:`DatabaseLocked`; a
    failure to open without a lock (disk full, read-only) :class:`DatabaseWriteFailed`.
    """
    p = Path(path)
    deadline = time.monotonic() + timeout
    for attempt in range(attempts):
        try:
            return fn()
        except RuntimeError as exc:
            if _OPEN_FAILED not in str(exc):
                raise
            try:
                waited = wait_for_write_access(p, max(0.0, deadline - time.monotonic()))
            except DatabaseLocked:
                raise _locked(p, timeout, _RESUME) from None
            logger.info("COLMAP could not open %s (attempt %d); free again after %.2f s: retrying",
                        p, attempt + 1, waited)
            if time.monotonic() > deadline:
                break
    raise DatabaseWriteFailed(f"could not write database {p}: COLMAP could not open it for writing: "
                              f"{_no_room(p.parent)}; {_RESUME}", p)


# --------------------------------------------------------------------------------------------
# Camera models


def _model_name(model_id: int) -> str:
    try:
        return pycolmap.CameraModelId(int(model_id)).name
    except (ValueError, TypeError) as exc:
        raise DatabaseError(f"unknown COLMAP camera model id {model_id} (database from a newer COLMAP?)") from exc


def _camera_for(model: str, width: int, height: int, params: Iterable[float]) -> pycolmap.Camera:
    return pycolmap.Camera(model=model, width=int(width), height=int(height), params=list(params))


def _param_idxs(model: str) -> tuple[list[int], list[int]]:
    """(focal indices, principal-point indices) of ``model``'s params, from pycolmap itself."""
    cam = pycolmap.Camera(model=model, width=2, height=2)
    return list(cam.focal_length_idxs()), list(cam.principal_point_idxs())


def focal_length(record: ImageRecord) -> float:
    """The camera's focal length in pixels; for fx/fy models (PINHOLE, OPENCV, ...) their mean.

    Index layout comes from pycolmap (SIMPLE_PINHOLE/SIMPLE_RADIAL/RADIAL: params[0]; PINHOLE/
    OPENCV/FULL_OPENCV/...: params[0], params[1]).
    """
    fidx, _ = _param_idxs(record.model)
    return float(np.mean([record.params[i] for i in fidx]))


def principal_point(record: ImageRecord) -> tuple[float, float]:
    """(cx, cy) in COLMAP pixel coordinates (image centre = (width/2, height/2))."""
    _, pidx = _param_idxs(record.model)
    return float(record.params[pidx[0]]), float(record.params[pidx[1]])


# --------------------------------------------------------------------------------------------
# Readers


def pair_id_to_image_pair(pair_id: int) -> tuple[int, int]:
    """COLMAP's pair id -> (image_id1, image_id2) with image_id1 < image_id2."""
    image_id2 = pair_id % _MAX_NUM_IMAGES
    return (pair_id - image_id2) // _MAX_NUM_IMAGES, image_id2


def image_pair_to_pair_id(image_id1: int, image_id2: int) -> int:
    """COLMAP's pair id of an unordered image pair."""
    a, b = sorted((int(image_id1), int(image_id2)))
    return a * _MAX_NUM_IMAGES + b


def read_images(db_path: str | os.PathLike[str]) -> dict[str, ImageRecord]:
    """All images of the database with their cameras, keyed by image name."""
    conn = _connect_ro(Path(db_path))
    try:
        rows = conn.execute(
            "SELECT images.name, images.image_id, images.camera_id, cameras.width, cameras.height, "
            "cameras.model, cameras.params, cameras.prior_focal_length "
            "FROM images JOIN cameras ON images.camera_id = cameras.camera_id ORDER BY images.name"
        ).fetchall()
    finally:
        conn.close()
    out: dict[str, ImageRecord] = {}
    for name, image_id, camera_id, width, height, model, params, prior in rows:
        out[name] = ImageRecord(
            name=name,
            image_id=int(image_id),
            camera_id=int(camera_id),
            width=int(width),
            height=int(height),
            model=_model_name(model),
            params=tuple(float(x) for x in np.frombuffer(params or b"", dtype="<f8")),
            has_prior_focal_length=bool(prior),
        )
    return out


def image_cameras(db_path: str | os.PathLike[str]) -> dict[str, int]:
    """name -> camera id of the images in the database; none when there is no file yet."""
    p = Path(db_path)
    if not p.exists():
        return {}
    conn = _connect_ro(p)
    try:
        return dict(conn.execute("SELECT name, camera_id FROM images"))
    finally:
        conn.close()


def names_with_features(db_path: str | os.PathLike[str]) -> set[str]:
    """Names of the images that have keypoints (rows > 0) and descriptors."""
    conn = _connect_ro(Path(db_path))
    try:
        rows = conn.execute("SELECT images.name FROM images JOIN keypoints USING (image_id) "
                            "JOIN descriptors USING (image_id) WHERE keypoints.rows > 0").fetchall()
    finally:
        conn.close()
    return {r[0] for r in rows}


def read_keypoints(db_path: str | os.PathLike[str], names: Iterable[str]) -> dict[str, np.ndarray]:
    """Keypoint positions of the named images: float64 [N, 2] in COLMAP pixel coordinates.

    COLMAP's convention is kept: the centre of the top-left pixel is (0.5, 0.5). Row i is
    keypoint index i, the index used by matches and by ``Image.points2D``. An image without
    keypoints maps to an empty [0, 2] array; an unknown name raises :class:`DatabaseError`.
    """
    names = list(names)
    conn = _connect_ro(Path(db_path))
    try:
        out: dict[str, np.ndarray] = {}
        for name in names:
            row = conn.execute("SELECT image_id FROM images WHERE name = ?", (name,)).fetchone()
            if row is None:
                raise DatabaseError(f"image {name!r} is not in database {db_path} (re-run feature extraction)")
            kp = conn.execute("SELECT rows, cols, data FROM keypoints WHERE image_id = ?", row).fetchone()
            if kp is None or not kp[0]:
                out[name] = np.zeros((0, 2), dtype=np.float64)
                continue
            nrows, ncols, data = kp
            arr = np.frombuffer(data, dtype="<f4").reshape(nrows, ncols)
            out[name] = arr[:, :2].astype(np.float64)
    finally:
        conn.close()
    return out


def _matches_blob(rows: int, cols: int, data: bytes | None) -> np.ndarray:
    if not rows or data is None:
        return np.zeros((0, 2), dtype=np.int64)
    return np.frombuffer(data, dtype="<u4").reshape(rows, cols)[:, :2].astype(np.int64)


def read_pair_graph(db_path: str | os.PathLike[str]) -> list[tuple[str, str, int, str]]:
    """Every verified pair as (name1, name2, inliers, configuration name), without the matches
    themselves: what the split into scenes needs. Empty when nothing was verified."""
    names = {v: k for k, v in TwoViewConfig.__dict__.items() if not k.startswith("_")}
    conn = _connect_ro(Path(db_path))
    try:
        id_to_name = dict(conn.execute("SELECT image_id, name FROM images"))
        rows = conn.execute("SELECT pair_id, rows, config FROM two_view_geometries").fetchall()
    finally:
        conn.close()
    out = []
    for pair_id, n, config in rows:
        id1, id2 = pair_id_to_image_pair(int(pair_id))
        if id1 in id_to_name and id2 in id_to_name:
            a, b = sorted((id_to_name[id1], id_to_name[id2]))
            out.append((a, b, int(n or 0), names.get(config, "UNDEFINED")))
    return sorted(out)


def read_verified_pairs(
    db_path: str | os.PathLike[str],
    min_inliers: int,
    *,
    include_watermarks: bool = False,
) -> list[PairMatches]:
    """Matched image pairs with at least ``min_inliers`` correspondences, sorted by (name1, name2).

    For a pair that has a two-view geometry row, its INLIER matches and config are used (a pair
    that failed verification, with 0 inliers, is therefore dropped). For a pair with raw matches
    but no two-view geometry (e.g. matching with verification skipped), the raw matches are
    returned with ``verified_config = TwoViewConfig.UNDEFINED``. WATERMARK pairs (matches on a
    logo or timestamp, not on the scene) are left out unless ``include_watermarks``.
    """
    conn = _connect_ro(Path(db_path))
    try:
        id_to_name = dict(conn.execute("SELECT image_id, name FROM images"))
        geoms = conn.execute("SELECT pair_id, rows, cols, data, config, F FROM two_view_geometries").fetchall()
        verified_ids = {g[0] for g in geoms}
        raw = [
            (pid, rows, cols, data, TwoViewConfig.UNDEFINED, None)
            for pid, rows, cols, data in conn.execute("SELECT pair_id, rows, cols, data FROM matches")
            if pid not in verified_ids
        ]
    finally:
        conn.close()
    out: list[PairMatches] = []
    for pair_id, rows, cols, data, config, f_blob in [*geoms, *raw]:
        if (rows or 0) < min_inliers:
            continue
        if config == TwoViewConfig.WATERMARK and not include_watermarks:
            continue
        id1, id2 = pair_id_to_image_pair(int(pair_id))
        if id1 not in id_to_name or id2 not in id_to_name:
            logger.warning("skipping pair %d: image id(s) not in the images table", pair_id)
            continue
        m = _matches_blob(rows, cols, data)
        F = None
        if f_blob is not None and len(f_blob) == 72:
            F = np.frombuffer(f_blob, dtype="<f8").reshape(3, 3).copy()
            if not np.any(F):
                F = None
        name1, name2 = id_to_name[id1], id_to_name[id2]
        if name2 < name1:  # order by name, not by the run-dependent id
            name1, name2, m = name2, name1, m[:, ::-1]
            F = None if F is None else F.T
        # Rows sorted too: RANSAC samples by position, so the same matches in another order would
        # give another F (COLMAP stores them in id order, which multi-threaded extraction varies).
        m = m[np.lexsort((m[:, 1], m[:, 0]))]
        out.append(
            PairMatches(name1, name2, np.ascontiguousarray(m), int(config), int(len(m)), F)
        )
    out.sort(key=lambda pm: (pm.name1, pm.name2))
    return out


@dataclass(frozen=True, eq=False)
class Snapshot:
    """What the stages after matching read of the database, read once: images (with their cameras),
    keypoint positions and the verified pairs (see the readers for the conventions)."""

    path: Path
    images: dict[str, ImageRecord]
    keypoints: dict[str, np.ndarray] = field(repr=False)
    pairs: list[PairMatches] = field(repr=False)

    def subset(self, names: Iterable[str]) -> Snapshot:
        """The part of the snapshot about the images `names` (one scene): their records, keypoints and
        the pairs between them."""
        keep = set(names)
        return Snapshot(self.path, {n: r for n, r in self.images.items() if n in keep},
                        {n: k for n, k in self.keypoints.items() if n in keep},
                        [p for p in self.pairs if p.name1 in keep and p.name2 in keep])


def read_snapshot(db_path: str | os.PathLike[str], *, min_matches: int) -> Snapshot:
    """The database's images, keypoints and the pairs with at least `min_matches` verified matches."""
    images = read_images(db_path)
    return Snapshot(Path(db_path), images, read_keypoints(db_path, images),
                    read_verified_pairs(db_path, min_inliers=min_matches))


# --------------------------------------------------------------------------------------------
# Writer


def _encode_params(model: str, params: np.ndarray, focal: float) -> bytes:
    """``params`` with every focal entry set to ``focal`` (PINHOLE & co.: fx = fy = f)."""
    fidx, _ = _param_idxs(model)
    new = np.array(params, dtype="<f8")
    new[fidx] = focal
    return new.tobytes()


@contextmanager
def _write_transaction(p: Path, timeout: float):
    """One write transaction: ``BEGIN IMMEDIATE`` (the write lock now, not at the first UPDATE),
    ``COMMIT`` at the end, ``ROLLBACK`` on any exception including KeyboardInterrupt. A lock held
    beyond ``timeout`` is :class:`DatabaseLocked`, a full disk or a read-only file
    :class:`DatabaseWriteFailed`; either way the database is as it was."""
    if not _writable(p):
        raise DatabaseWriteFailed(f"could not write database {p}: read-only file or folder; {_UNCHANGED}", p)
    conn = _connect(p, "rw", timeout)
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
                if _is_lock(exc):
                    raise _locked(p, timeout) from exc
                raise DatabaseWriteFailed(f"could not write database {p}: {_sqlite_reason(exc)}; {_UNCHANGED}",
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
        blob = _encode_params(_model_name(model_id), np.frombuffer(params_blob or b"", dtype="<f8"), f)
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
    timeout: float = 10.0,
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
    check_database(p)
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


def split_camera(db_path: str | os.PathLike[str], names: Iterable[str], *, timeout: float = 10.0) -> dict[str, int]:
    """The inverse of :func:`share_camera`: of the named images, which share one camera, the first
    (sorted by name) keeps it and every other gets its own copy (model, size, parameters and prior
    flag) with its own trivial rig, its frame moved there. One transaction. Returns name -> camera id."""
    p = Path(db_path)
    check_database(p)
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
    timeout: float = 10.0,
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
    check_database(p)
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
        model = _model_name(model_id)
        if prior or model not in RADIAL_MODELS:
            continue
        params = np.frombuffer(params_blob, dtype="<f8").copy()
        params[3] = float(k1[cam_id])
        conn.execute("UPDATE cameras SET params = ? WHERE camera_id = ?", (params.astype("<f8").tobytes(), cam_id))


def write_calibration(
    db_path: str | os.PathLike[str],
    groups: Iterable[Iterable[str]],
    focals: Mapping[str, float],
    k1: Mapping[str, float] | None = None,
    *,
    timeout: float = 10.0,
) -> tuple[list[int], dict[str, ImageRecord]]:
    """The calibration stage's writes, in ONE transaction: each group of image names is moved onto
    one camera (:func:`share_camera`), then the focal length of each named image (pixels) is written
    into its camera (:func:`write_focal_lengths`, ``set_prior=False``; user priors are kept), and its
    radial distortion ``k1`` (COLMAP's SIMPLE_RADIAL / RADIAL first radial parameter).

    Returns (the camera ids whose user prior was kept, the images as they are now).
    """
    p = Path(db_path)
    check_database(p)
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
    if skipped:
        logger.info("kept the user's prior focal length of camera(s) %s", skipped)
    logger.info("wrote %d focal length(s) to %s", len(by_camera) - len(skipped), p)
    return skipped, read_images(p)
