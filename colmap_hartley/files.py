"""Every file a run writes is complete or absent.

A file is written under a temporary name in its destination's folder and renamed over the destination
only when complete (a rename within one folder is atomic): a full disk, a quota, a file size limit
(``ulimit -f``), a read-only folder or an interrupt leave the destination as it was and no partial
file, and the failure is one line (:class:`WriteFailed`) saying what could not be written, where and
why. Used for report.json, points.ply, points.png, the output marker, and (in `mapping`) COLMAP models.

No pycolmap here: the rendering child process imports `export`, which imports this.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import resource
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import IO

__all__ = ["WriteFailed", "atomic_dir", "atomic_file", "check_room", "check_writable", "make_dirs", "printable_name",
           "reason", "remove_stale_temporaries", "replace_dir", "size_limit", "temp_name", "write_bytes", "write_text"]


class WriteFailed(Exception):
    """A file or folder could not be written; ``str(err)`` is one line saying what, where and why, and
    nothing partial was left behind. The CLI prints it and exits 1."""

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        super().__init__(message)
        self.path = None if path is None else Path(path)


_REASONS = {
    errno.ENOSPC: "no space left on the device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EIO: "input/output error (a failing disk?)",
}


def size_limit() -> int | None:
    """The process's file size limit (``ulimit -f``) in bytes, None when unlimited."""
    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    return None if soft == resource.RLIM_INFINITY else int(soft)


def reason(exc: BaseException) -> str:
    """Why a write failed, in a few words (an OSError by its errno)."""
    if isinstance(exc, OSError):
        if exc.errno == errno.EFBIG:
            limit = size_limit()
            return "file size limit reached" + (f" (ulimit -f: {limit} bytes)" if limit is not None else "")
        if exc.errno in _REASONS:
            return _REASONS[exc.errno]
        return exc.strerror or str(exc)
    return str(exc)


def printable_name(name: str) -> str:
    """A file name as it can be shown and written to JSON: bytes that are not UTF-8 (which os.listdir
    decodes with surrogate escapes, as unzipping a Windows ZIP leaves them) as \\xNN."""
    return name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def temp_name(path: str | os.PathLike, tag: str = "tmp") -> Path:
    """A hidden name next to ``path`` that says whose it is: ``.NAME.tmp-PID-XXXXXX``."""
    path = Path(path)
    return path.with_name(f".{path.name}.{tag}-{os.getpid()}-{secrets.token_hex(3)}")


def _unlink(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.unlink(missing_ok=True)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _failed(what: str, path: Path, exc: BaseException) -> WriteFailed:
    return WriteFailed(f"could not write {what} {path}: {reason(exc)}", path)


def make_dirs(path: str | os.PathLike, *, what: str = "the folder") -> Path:
    """``mkdir -p``, failing as :class:`WriteFailed`."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _failed(what, path, exc) from exc
    return path


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, *, what: str = "the file") -> Iterator[IO[bytes]]:
    """A binary file handle on a temporary name; on success the file is synced and renamed to ``path``.
    On any exception the temporary is removed and ``path`` is as it was (absent, or its old content)."""
    path = Path(path)
    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())  # the data on disk before the name points at it
        os.replace(tmp, path)
    except OSError as exc:
        _unlink(tmp)
        raise _failed(what, path, exc) from exc
    except BaseException:
        _unlink(tmp)
        raise
    _fsync_dir(path.parent)


def write_bytes(path: str | os.PathLike, data: bytes, *, what: str = "the file") -> Path:
    with atomic_file(path, what=what) as fh:
        fh.write(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str, *, what: str = "the file") -> Path:
    """UTF-8 whatever the locale (image names may hold any letter)."""
    return write_bytes(path, text.encode("utf-8"), what=what)


def replace_dir(src: str | os.PathLike, path: str | os.PathLike, *, what: str = "the folder") -> Path:
    """Move the complete folder ``src`` (next to ``path``) to ``path``, replacing an existing one: the
    old folder is renamed aside first and deleted once the new one is in place, so a crash in between
    leaves one or the other (and a ``.NAME.old-*`` that :func:`remove_stale_temporaries` deletes)."""
    src, path = Path(src), Path(path)
    old = None
    try:
        if path.exists():
            old = temp_name(path, "old")
            os.rename(path, old)
        os.rename(src, path)
    except OSError as exc:
        if old is not None and not path.exists():
            with contextlib.suppress(OSError):
                os.rename(old, path)
        raise _failed(what, path, exc) from exc
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    _fsync_dir(path.parent)
    return path


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, what: str = "the folder") -> Iterator[Path]:
    """An empty temporary folder next to ``path`` to fill; on success it replaces ``path``
    (:func:`replace_dir`), on any exception it is removed and ``path`` is as it was."""
    path = Path(path)
    make_dirs(path.parent, what=what)
    tmp = temp_name(path)
    try:
        tmp.mkdir()
    except OSError as exc:
        raise _failed(what, path, exc) from exc
    try:
        yield tmp
        replace_dir(tmp, path, what=what)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _failed(what, path, exc) from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _existing(path: Path) -> Path:
    return next(p for p in (path, *path.parents) if p.exists())


def check_writable(folder: str | os.PathLike, *, what: str) -> None:
    """Refuse before any work when ``folder`` (or, if it does not exist yet, the folder it would be
    made in) cannot be written."""
    folder = Path(folder)
    existing = _existing(folder.absolute())
    if not os.access(existing, os.W_OK | os.X_OK):
        try:
            read_only = bool(os.statvfs(existing).f_flag & os.ST_RDONLY)
        except OSError:
            read_only = False
        why = "read-only file system" if read_only else "permission denied"
        raise WriteFailed(f"cannot write {what} {folder}: {why} ({existing} is not writable)", folder)


def check_room(path: str | os.PathLike, need: int, *, what: str, largest: int | None = None,
               tail: str = "") -> None:
    """Refuse before writing ``need`` bytes at ``path`` when they cannot fit on its disk, or its
    ``largest`` file (default ``need``) is beyond the file size limit. A courtesy that turns a doomed
    write into a clear message; quotas and other writers are not seen, so the temporary name and the
    clean-up stay the guarantee."""
    path = Path(path)
    largest = need if largest is None else largest
    with contextlib.suppress(OSError):
        free = shutil.disk_usage(_existing(path.absolute())).free
        if need > free:
            raise WriteFailed(f"could not write {what} {path}: it needs {need / 1e6:.1f} MB, "
                              f"{free / 1e6:.1f} MB are free on its disk{tail}", path)
    limit = size_limit()
    if limit is not None and largest > limit:
        raise WriteFailed(f"could not write {what} {path}: a file of {largest / 1e6:.1f} MB, beyond the file size "
                          f"limit of {limit / 1e6:.3f} MB (ulimit -f){tail}", path)


_TEMP = re.compile(r"^\.(?P<name>.+)\.(?:tmp|old)-(?P<pid>\d+)-[0-9a-f]{6}(?:-journal|-wal|-shm)?$")


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(folder: str | os.PathLike) -> list[str]:
    """Delete the temporaries (:func:`temp_name`) that processes no longer running (SIGKILL, power
    loss) left in ``folder``; returns their names. Names of running processes are left alone."""
    folder = Path(folder)
    removed: list[str] = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        m = _TEMP.match(p.name)
        if m is None or int(m["pid"]) == os.getpid() or _running(int(m["pid"])):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            _unlink(p)
        removed.append(p.name)
    return removed
