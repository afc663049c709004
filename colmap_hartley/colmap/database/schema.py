"""Whether a file is a COLMAP 4.2.1 database (read-only), and the creation of a new one."""

from __future__ import annotations

import logging
import os
import sqlite3
from pathlib import Path

import pycolmap

from colmap_hartley import files
from colmap_hartley.colmap.database.connection import connect_ro, remove_database_files
from colmap_hartley.colmap.database.errors import (
    DatabaseDamaged,
    DatabaseError,
    DatabaseWriteFailed,
    is_lock,
    locked,
    no_room,
)
from colmap_hartley.colmap.database.integrity import damaged_message

logger = logging.getLogger(__name__)

__all__ = ["REQUIRED_SCHEMA", "check_database", "create_database"]


#: Tables and columns that pycolmap 4.2.1 creates in an empty database; extra ones are tolerated.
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


def _columns(conn: sqlite3.Connection, table: str) -> set[str]:
    return {row[1] for row in conn.execute(f"PRAGMA table_info({table})")}


def check_database(path: str | os.PathLike[str], *, timeout: float) -> None:
    """Raise :class:`DatabaseError` unless ``path`` is a COLMAP 4.2.1-style database.

    Rejects a missing path, a directory, a file that is not SQLite, an SQLite file without
    COLMAP's tables, and a COLMAP database of an older schema (no ``rigs``/``frames``: pycolmap
    would migrate it in place on open, see :func:`upgrade_database`). Opens the file read-only:
    it never creates or modifies it. A file another program locks for reading (rollback-journal mode)
    is waited for up to ``timeout`` seconds, then :class:`DatabaseLocked`.
    """
    p = Path(path)
    if not p.exists():
        raise DatabaseError(f"database not found: {p} (fix the path, or pass --image_path to create it)")
    if not p.is_file():
        raise DatabaseError(f"database path is not a file: {p} (pass the .db file, not its folder)")
    with open(p, "rb") as fh:
        magic = fh.read(len(_SQLITE_MAGIC))
    if magic != _SQLITE_MAGIC:
        if not magic:
            raise DatabaseError(f"database file is empty: {p} (delete it, and pass --image_path to create it from "
                                    "the images)")
        raise DatabaseError(f"not an SQLite file: {p} (pass the COLMAP database, e.g. database.db)")
    try:
        conn = connect_ro(p, timeout)
        try:
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            columns = {t: _columns(conn, t) for t in REQUIRED_SCHEMA if t in tables}
            (user_version,) = conn.execute("PRAGMA user_version").fetchone()
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:  # also "file is not a database", "malformed"
        if is_lock(exc):
            raise locked(p, timeout) from exc
        raise DatabaseDamaged(damaged_message(p, [f"SQLite cannot read it: {exc}"])) from exc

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
        raise DatabaseWriteFailed(f"could not create database {p}: COLMAP could not write it: {no_room(p.parent)}",
                                  p) from exc
    finally:
        remove_database_files(tmp)
