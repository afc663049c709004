"""The backup of the user's database before the first write, and the upgrade of an older schema."""

from __future__ import annotations

import logging
import os
import sqlite3
from pathlib import Path

import pycolmap

from colmap_hartley import files
from colmap_hartley.colmap.database.connection import READ_TIMEOUT, backup_path, connect_ro, remove_database_files
from colmap_hartley.colmap.database.errors import (
    UNCHANGED,
    DatabaseError,
    DatabaseWriteFailed,
    is_lock,
    locked,
    sqlite_reason,
)
from colmap_hartley.colmap.database.schema import check_database

logger = logging.getLogger(__name__)

__all__ = ["backup_database", "upgrade_database"]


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
        check_database(p, timeout=READ_TIMEOUT)
    backup = backup_path(p)
    if backup.exists():
        logger.info("keeping existing backup %s (the first backup is never overwritten)", backup)
        return backup
    if not os.access(p.parent, os.W_OK | os.X_OK):
        raise DatabaseWriteFailed(f"could not write the backup {backup}: the database's folder is read-only; "
                                  f"{UNCHANGED}", backup)
    files.remove_stale_temporaries(p.parent)
    wal = Path(f"{p}-wal")
    need = p.stat().st_size + (wal.stat().st_size if wal.exists() else 0)
    try:
        files.check_room(backup, need, what="the backup", tail=f"; {UNCHANGED}")
    except files.WriteFailed as exc:
        raise DatabaseWriteFailed(str(exc), backup) from None
    tmp = files.temp_name(backup)
    try:
        src = connect_ro(p, READ_TIMEOUT)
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
                                      f"({result}); {UNCHANGED}", backup)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, backup)
    except (OSError, sqlite3.Error) as exc:
        remove_database_files(tmp)
        if isinstance(exc, sqlite3.Error) and is_lock(exc):
            raise locked(p, READ_TIMEOUT) from exc
        reason = sqlite_reason(exc) if isinstance(exc, sqlite3.Error) else files.reason(exc)
        raise DatabaseWriteFailed(f"could not write the backup {backup}: {reason}; {UNCHANGED}", backup) from exc
    except BaseException:
        remove_database_files(tmp)
        raise
    logger.info("backed up %s to %s", p, backup)
    return backup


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
    check_database(p, timeout=READ_TIMEOUT)
    return backup
