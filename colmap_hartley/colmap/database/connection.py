"""The database's files: sqlite3 connections that never create it, the name of its backup, their removal."""

from __future__ import annotations

import contextlib
import os
import sqlite3
from pathlib import Path

#: The backup of ``<db>`` is ``<db>.hartley-backup``.
BACKUP_SUFFIX = ".hartley-backup"
#: Seconds a reading connection (readers, backup, integrity check) waits for another program's write lock.
READ_TIMEOUT = 10.0


def connect(path: Path, mode: str, timeout: float) -> sqlite3.Connection:
    """A connection that never creates the file; ``isolation_level=None``: no implicit transactions."""
    return sqlite3.connect(f"{Path(path).resolve().as_uri()}?mode={mode}", uri=True, timeout=timeout,
                           isolation_level=None)


def writable(path: Path) -> bool:
    return os.access(path, os.W_OK) and os.access(path.parent, os.W_OK | os.X_OK)


def connect_ro(path: Path, timeout: float) -> sqlite3.Connection:
    """A reading connection: never creates the file, cannot write, leaves no file behind.

    ``mode=rw`` with ``query_only`` rather than ``mode=ro``: on a WAL database a read-only connection
    creates ``-wal``/``-shm`` and cannot delete them on close; a read-write one deletes them when it is
    the last to close. In a read-only folder no ``-shm`` can be made, and ``immutable`` is the only way
    to read a WAL database there (nobody can write it through this path either)."""
    path = Path(path)
    if not writable(path):
        return connect(path, "ro&immutable=1", timeout)
    conn = connect(path, "rw", timeout)
    conn.execute("PRAGMA query_only = ON")
    return conn


def backup_path(p: Path) -> Path:
    return p.with_name(p.name + BACKUP_SUFFIX)


def remove_database_files(p: Path) -> None:
    """The file `p` and its journals, where they exist."""
    for suffix in ("", "-journal", "-wal", "-shm"):
        with contextlib.suppress(OSError):
            Path(f"{p}{suffix}").unlink(missing_ok=True)
