"""A map over image pairs, spread over processes.

The per-pair work (a pair's robust F, its lens, the focal's sensitivity to the lens) is numpy and
OpenCV on a few thousand matches, independent from pair to pair: a map. It runs on `workers` child
processes (``python -m colmap_hartley.parallel``, a `colmap_hartley.workers.Child`) that take pickled
chunks of tasks on stdin and answer on stdout. Own children rather than `multiprocessing`: "spawn"
re-runs the caller's main script in every worker (a user's script without a ``__main__`` guard would
start over), and "fork" would inherit pycolmap's and OpenCV's threads. Each child uses one OpenCV
and one BLAS thread, so `workers` children use `workers` cores. Every task carries its own inputs
and seed: the results are those of the serial map, in order.

A child's start (its imports) costs more than a small map takes: until a map of `min_tasks` tasks
has started them, maps run in this process, serially or, for tasks that spend their time in code
that releases the GIL (OpenCV's robust F), on `workers` threads with one OpenCV and one BLAS thread
each. Threads gain less than processes, so they win on small maps only; on tasks of many small numpy
calls (the lens) they were slower than one thread (docs/measurements.md, "The map over pairs").
Every map with one worker runs serially. A child that dies leaves its chunk to this process.
"""

from __future__ import annotations

import contextlib
import logging
import pickle
import queue
import sys
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Executor, ThreadPoolExecutor

from colmap_hartley import workers

logger = logging.getLogger(__name__)

__all__ = ["PairMap", "one_blas_thread"]

_ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# OpenBLAS's thread-count setters, by the names numpy's, scipy's and OpenCV's copies export.
_BLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads")
_BLAS_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads", "openblas_get_num_threads")


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """One OpenBLAS thread in this process while the block runs (the counts are restored after).

    The per-pair work is many small tall matrices (a least-squares Jacobian of 5000 x 8): threaded
    OpenBLAS is slower there, and much slower on a busy machine (docs/measurements.md, "The map over
    pairs"). Found through the libraries this process has loaded (Linux; elsewhere nothing changes)."""
    import ctypes

    restore = []
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({line.split()[-1] for line in fh if "openblas" in line.lower() and "/" in line})
    except OSError:
        paths = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        setter = next((getattr(lib, n) for n in _BLAS_SETTERS if hasattr(lib, n)), None)
        getter = next((getattr(lib, n) for n in _BLAS_GETTERS if hasattr(lib, n)), None)
        if setter is None or getter is None:
            continue
        setter.argtypes, getter.restype = [ctypes.c_int], ctypes.c_int
        restore.append((setter, getter()))
        setter(1)
    try:
        yield
    finally:
        for setter, count in restore:
            setter(count)


class _Worker(workers.Child):
    """A child of `_serve`, on one OpenCV and one BLAS thread."""

    def __init__(self):
        # This package (from a checkout too) and whatever the caller can import: the tasks' functions.
        super().__init__("colmap_hartley.parallel", env=workers.child_env(*sys.path, **dict.fromkeys(_ONE_THREAD, "1")))

    def run(self, fn: Callable, chunk: list) -> list:
        workers.send_message(self.proc.stdin, (fn, chunk))
        ok, value = workers.receive_message(self.proc.stdout)
        if not ok:
            raise RuntimeError(f"a per-pair task failed in a worker: {value}")
        return value


class PairMap:
    """``map(fn, tasks)``: ``[fn(t) for t in tasks]``, over `workers` processes when worth it. Use as a
    context manager (or call `close`) to end the children."""

    def __init__(self, workers: int = 1, *, min_tasks: int = 200, executor: Executor | None = None):
        self.workers = max(1, int(workers))
        self.min_tasks = min_tasks
        self.executor = executor  # a user's (e.g. a Dask or Ray cluster's): every map goes there
        self._children: list[_Worker] = []

    def __enter__(self) -> PairMap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def map(self, fn: Callable, tasks: Iterable, *, progress: Callable[[], None] | None = None,
            releases_gil: bool = False) -> list:
        """`fn` (a module-level function) over `tasks`, in order; `progress()` after each result.
        `releases_gil`: the tasks spend most of their time outside Python's lock (threads pay)."""
        tasks = tasks if isinstance(tasks, Sequence) else list(tasks)
        if self.executor is not None:
            return self._on_executor(fn, tasks, progress)
        if self.workers == 1 or len(tasks) < 2:
            return self._serial(fn, tasks, progress)
        if len(tasks) < self.min_tasks and not self._children:
            return (self._threaded if releases_gil else self._serial)(fn, tasks, progress)
        if not self._children:
            self._children = [_Worker() for _ in range(self.workers)]
        size = max(1, min(8, len(tasks) // (4 * self.workers)))
        chunks: queue.Queue = queue.Queue()
        for start in range(0, len(tasks), size):
            chunks.put(start)
        results: list = [None] * len(tasks)
        done = queue.Queue()  # (start, results or None) per chunk; None: do it here

        def feed(worker: _Worker):
            alive = True
            while True:
                try:
                    start = chunks.get_nowait()
                except queue.Empty:
                    return
                if not alive:  # every chunk gets an answer: this one is done by the calling thread
                    done.put((start, None))
                    continue
                try:
                    done.put((start, worker.run(fn, list(tasks[start:start + size]))))
                except (OSError, ValueError, EOFError, pickle.PickleError) as exc:  # ValueError: closed
                    logger.warning("a per-pair worker stopped (%s): its pairs run here", exc)
                    alive = False
                    done.put((start, None))
                except RuntimeError as exc:
                    done.put((start, exc))

        threads = [threading.Thread(target=feed, args=(w,), daemon=True) for w in self._children]
        for t in threads:
            t.start()
        try:
            for _ in range(-(-len(tasks) // size)):
                start, value = done.get()
                if isinstance(value, RuntimeError):
                    raise value
                if value is None:
                    value = self._serial(fn, tasks[start:start + size], None)
                results[start:start + len(value)] = value
                for _ in value:
                    if progress is not None:
                        progress()
        except BaseException:
            self.close()  # Ctrl-C or a failed task: the children stop with the run
            raise
        if not all(w.alive() for w in self._children):
            self.close()  # a dead child: the next map starts new ones
        return results

    def _threaded(self, fn: Callable, tasks: Sequence, progress: Callable[[], None] | None) -> list:
        """The map on threads of this process: no start-up cost; each task on one OpenCV and one
        BLAS thread; results in order."""
        import cv2

        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        pool = ThreadPoolExecutor(self.workers, thread_name_prefix="pairmap")
        try:
            with one_blas_thread():
                out = []
                for value in pool.map(fn, tasks):
                    out.append(value)
                    if progress is not None:
                        progress()
                return out
        finally:  # on Ctrl-C or a failed task the queued tasks are dropped, not waited for
            pool.shutdown(wait=True, cancel_futures=True)
            cv2.setNumThreads(threads)

    def _on_executor(self, fn: Callable, tasks: Sequence, progress: Callable[[], None] | None) -> list:
        """The map on the given `concurrent.futures.Executor`, in chunks (one round trip per chunk), in order."""
        size = max(1, min(8, len(tasks) // 16))
        futures = [self.executor.submit(_run_chunk, fn, list(tasks[i:i + size])) for i in range(0, len(tasks), size)]
        out: list = []
        try:
            for fut in futures:
                for value in fut.result():
                    out.append(value)
                    if progress is not None:
                        progress()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
        return out

    @staticmethod
    def _serial(fn: Callable, tasks: Sequence, progress: Callable[[], None] | None) -> list:
        out = []
        for t in tasks:
            out.append(fn(t))
            if progress is not None:
                progress()
        return out

    def close(self) -> None:
        for w in self._children:
            w.close()
        self._children = []


def _run_chunk(fn: Callable, chunk: list) -> list:
    """A chunk of tasks on an executor's worker, on one OpenCV and one BLAS thread (as our own children)."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with one_blas_thread():
            return [fn(t) for t in chunk]
    finally:  # the executor's worker is the user's: its settings are restored
        cv2.setNumThreads(threads)


def _serve() -> None:
    """A worker's body: chunks of (function, tasks) on stdin, (ok, results or error) on stdout."""
    import traceback

    import cv2

    cv2.setNumThreads(1)
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # a task's print must not corrupt the replies
    while True:
        try:
            data = workers.read_message(stdin)
        except EOFError:
            return
        try:
            fn, chunk = pickle.loads(data)
            reply = (True, [fn(t) for t in chunk])
        except Exception:
            reply = (False, traceback.format_exc(limit=3).strip().splitlines()[-1])
        workers.send_message(stdout, reply)


if __name__ == "__main__":
    try:
        _serve()
    except KeyboardInterrupt:  # Ctrl-C reaches the whole process group; the parent reports it
        pass
