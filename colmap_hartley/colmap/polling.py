"""One long COLMAP call in a worker thread, its progress counted in the database while it runs.

pycolmap's extractor and matchers report no progress, and splitting the work into several calls
costs: each call waits for its slowest image (docs/measurements.md, "Matching"), and text pair lists
(``match_image_pairs``) are split on spaces by COLMAP, so that a name like "Bild Nr 3.jpg" never
matched. So ONE call runs in a worker thread (pycolmap releases the GIL) while this thread counts
what is done every quarter second through a ``pycolmap.Database`` opened before the worker starts:
pycolmap links its own SQLite, and a reader through Python's
``sqlite3`` in the same process made COLMAP's writer fail ("database is locked") and abort.
Ctrl-C cancels the call through ``pycolmap.CancellationToken`` (COLMAP checks it between images,
or between blocks of 50 images when matching); after ``stop_grace`` seconds the worker is left to
the process's exit (each COLMAP write is its own transaction: the database stays sound, as under
SIGKILL).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import pycolmap

__all__ = ["run_polled"]


def run_polled(call: Callable[[pycolmap.CancellationToken], None], db_path: Path, *,
               count: Callable[[pycolmap.Database], int], total: int | None,
               on_progress: Callable[[int, int | None], None] | None, interval: float = 0.25,
               stop_grace: float = 3.0) -> None:
    """``call(token)``, a pycolmap call writing to `db_path`, in a worker thread; this thread reports
    ``on_progress(count(database), total)`` whenever the count changes, and cancels the call on
    Ctrl-C (see the module)."""
    token = pycolmap.CancellationToken()
    poller = pycolmap.Database.open(str(db_path)) if on_progress is not None else None
    done = threading.Event()
    failure: list[BaseException] = []

    def work():
        try:
            call(token)
        except BaseException as exc:  # handed to the calling thread
            failure.append(exc)
        finally:
            done.set()

    last = None

    def report():
        nonlocal last
        try:
            n = count(poller)
        except RuntimeError:  # a busy moment: the next tick
            return
        if n != last:
            on_progress(n, total)
            last = n

    worker = threading.Thread(target=work, name="colmap-call", daemon=True)
    try:
        worker.start()
        while not done.wait(interval):
            if poller is not None:
                report()
    except KeyboardInterrupt:
        token.cancel()
        if not done.wait(stop_grace):
            poller = None  # COLMAP still works: keep the connection (closing it would drop the process's locks)
        raise
    finally:
        if poller is not None and done.is_set():
            report()
            poller.close()
    if failure:
        raise failure[0]
