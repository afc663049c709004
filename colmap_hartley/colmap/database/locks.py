"""Waiting for another program's lock, one colmap-hartley run at a time, and pycolmap's calls retried after a lock."""

from __future__ import annotations

import fcntl
import logging
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

from colmap_hartley.colmap.database.connection import connect, writable
from colmap_hartley.colmap.database.errors import (
    RESUME,
    UNCHANGED,
    DatabaseLocked,
    DatabaseWriteFailed,
    is_lock,
    locked,
    no_room,
    sqlite_reason,
)

logger = logging.getLogger(__name__)

__all__ = ["call_colmap", "exclusive_use", "wait_for_write_access"]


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
    if not writable(p):
        raise DatabaseWriteFailed(f"cannot write database {p}: read-only file or folder; {UNCHANGED}", p)
    conn = connect(p, "rw", timeout)
    try:
        conn.execute("BEGIN EXCLUSIVE")
        conn.execute("ROLLBACK")
    except sqlite3.OperationalError as exc:
        if is_lock(exc):
            raise locked(p, timeout) from exc
        raise DatabaseWriteFailed(f"cannot write database {p}: {sqlite_reason(exc)}; {UNCHANGED}", p) from exc
    finally:
        conn.close()
    return time.monotonic() - t0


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
                    f"{RESUME}") from None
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
                raise locked(p, timeout, RESUME) from None
            logger.info("COLMAP could not open %s (attempt %d); free again after %.2f s: retrying",
                        p, attempt + 1, waited)
            if time.monotonic() > deadline:
                break
    raise DatabaseWriteFailed(f"could not write database {p}: COLMAP could not open it for writing: "
                              f"{no_room(p.parent)}; {RESUME}", p)
