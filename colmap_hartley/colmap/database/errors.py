"""The database's errors, and the one-line messages that say what happened to the user's file."""

from __future__ import annotations

import contextlib
import shutil
import sqlite3
from pathlib import Path

from colmap_hartley import files

__all__ = ["DatabaseDamaged", "DatabaseError", "DatabaseLocked", "DatabaseWriteFailed"]

#: What every refusal says about the user's file.
UNCHANGED = "the database was not changed"
#: What a refusal in the middle of COLMAP's work says (its finished transactions stay).
RESUME = "COLMAP's work so far is kept: run again to resume"


class DatabaseError(Exception):
    """A problem with the user's COLMAP database; ``str(err)`` is one line saying what to do."""


class DatabaseLocked(DatabaseError):
    """Another program (COLMAP's GUI, another tool or run) held the database beyond the lock timeout."""


class DatabaseDamaged(DatabaseError):
    """The file fails SQLite's own check or the blob checks; it was left as it was."""


class DatabaseWriteFailed(DatabaseError, files.WriteFailed):
    """The database, its backup or a new database could not be written (disk full, quota, file size
    limit, read-only folder); nothing partial was left and the database is as it was."""


def is_lock(exc: sqlite3.Error) -> bool:
    name = getattr(exc, "sqlite_errorname", "") or ""
    return name.startswith(("SQLITE_BUSY", "SQLITE_LOCKED")) or "locked" in str(exc)


def sqlite_reason(exc: sqlite3.Error) -> str:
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


def locked(p: Path, waited: float, tail: str = UNCHANGED) -> DatabaseLocked:
    return DatabaseLocked(
        f"database {p} is locked by another program (waited {waited:g} s): close COLMAP's GUI or the tool "
        f"writing to it and run again, or wait longer with --lock_timeout SECONDS; {tail}")


def no_room(folder: Path) -> str:
    """What may have stopped a write COLMAP gives no reason for."""
    facts = []
    with contextlib.suppress(OSError):
        facts.append(f"{shutil.disk_usage(folder).free / 1e6:.1f} MB free on its disk")
    limit = files.size_limit()
    if limit is not None:
        facts.append(f"ulimit -f {limit} bytes")
    return "disk full, quota, file size limit or a read-only file?" + (f" ({'; '.join(facts)})" if facts else "")
