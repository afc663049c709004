"""The map over pairs on worker processes: the serial map's results, in order, and its failures."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from colmap_hartley.parallel import PairMap
from colmap_hartley.solver import fundamental, synthetic


def _square(x):
    return x * x


def _pid(_):
    import time

    time.sleep(0.01)  # long enough for both workers to take chunks on a loaded machine
    return os.getpid()


def _fails_on_seven(x):
    if x == 7:
        raise ValueError("seven")
    return x


def _exits_on_three(x):
    if x == 3:
        os._exit(1)  # a worker that dies (a crash in native code)
    return -x


def _thread(_):
    import time

    time.sleep(0.01)  # long enough for the other thread to take a task
    return threading.get_ident()


def _fit(task):
    x1, x2, seed = task
    return fundamental.estimate_fundamental(x1, x2, seed=seed).F


def _fit_tasks(n: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    pairs = [synthetic.random_two_view(rng, n_points=200, noise_px=0.5) for _ in range(n)]
    return [(p.x1, p.x2, s) for s, p in enumerate(pairs)]


def test_results_are_the_serial_maps_in_order_and_use_other_processes():
    with PairMap(2, min_tasks=4) as pool:
        assert pool.map(_square, range(100)) == [x * x for x in range(100)]
        pids = set(pool.map(_pid, range(40)))
        assert os.getpid() not in pids and len(pids) == 2
        seen = []
        assert pool.map(_square, list(range(10)), progress=lambda: seen.append(1)) == [x * x for x in range(10)]
        assert len(seen) == 10
    # few tasks, or one worker: in this process
    assert set(PairMap(2, min_tasks=50).map(_pid, range(10))) == {os.getpid()}
    assert set(PairMap(1, min_tasks=1).map(_pid, range(10))) == {os.getpid()}


def test_numerical_results_are_bit_identical_to_the_serial_ones():
    tasks = _fit_tasks(12, seed=0)
    serial = [_fit(t) for t in tasks]
    with PairMap(2, min_tasks=2) as pool:
        parallel = pool.map(_fit, tasks)
    assert all(np.array_equal(a, b) for a, b in zip(serial, parallel))


def test_small_maps_run_on_threads_here_with_the_serial_results():
    import cv2

    tasks = _fit_tasks(10, seed=1)
    before = cv2.getNumThreads()
    pool = PairMap(2, min_tasks=50)
    seen = []
    threaded = pool.map(_fit, tasks, progress=lambda: seen.append(1), releases_gil=True)
    assert all(np.array_equal(a, _fit(t)) for a, t in zip(threaded, tasks)) and len(seen) == len(tasks)
    assert not pool._children and cv2.getNumThreads() == before
    assert len(set(pool.map(_thread, range(8), releases_gil=True))) == 2
    assert set(pool.map(_thread, range(8))) == {threading.get_ident()}  # not said: serially, here
    assert pool.map(_square, range(20), releases_gil=True) == [x * x for x in range(20)]
    with pytest.raises(ValueError, match="seven"):
        pool.map(_fails_on_seven, range(20), releases_gil=True)
    assert cv2.getNumThreads() == before


@pytest.mark.slow
def test_a_failing_task_raises_and_a_dead_worker_leaves_its_work_here():
    with PairMap(2, min_tasks=2) as pool:
        with pytest.raises(RuntimeError, match="seven"):
            pool.map(_fails_on_seven, range(20))
        # a new map after a failure starts new workers
        assert pool.map(_square, range(10)) == [x * x for x in range(10)]
    # task 3 ends its worker; its chunk and the rest are done by the other worker or here (where
    # task 3 would end this process too: so it comes last, after the workers died on it)
    tasks = [0, 1, 2, 4, 5, 6, 8, 9] * 4
    with PairMap(2, min_tasks=2) as pool:
        assert pool.map(_exits_on_three, tasks) == [-x for x in tasks]
        pool._children[0].proc.kill()
        pool._children[0].proc.wait()
        assert pool.map(_square, range(40)) == [x * x for x in range(40)]
        assert not pool._children  # the dead one was noticed; the next map starts anew


def test_a_caller_script_without_a_main_guard_is_not_run_again(tmp_path):
    """Unlike multiprocessing's "spawn", the workers never import the caller's main script."""
    script = tmp_path / "no_guard.py"
    marker = tmp_path / "runs.txt"
    script.write_text(textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
        with open({str(marker)!r}, "a") as fh:
            fh.write("run\\n")
        from colmap_hartley.parallel import PairMap
        print(sum(PairMap(2, min_tasks=1).map(abs, range(-50, 50))))
    """))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(sum(abs(x) for x in range(-50, 50)))
    assert marker.read_text() == "run\n"


def _calibration(report) -> dict:
    return {n: (im["focal_init"], im["focal_sigma"], im["focal_status"], im["k1_init"])
            for n, im in report.to_json()["images"].items()}


@pytest.fixture(scope="module")
def local_calibration(demo_scene, tmp_path_factory):
    """The demo's features and matches (a database to copy) and its calibration on this machine's pool."""
    import shutil

    from colmap_hartley import pipeline
    from colmap_hartley.colmap import features, matching
    from colmap_hartley.options import load_options

    root = tmp_path_factory.mktemp("local")
    opts = load_options(None, {"num_threads": 2})
    features.extract(root / "features.db", demo_scene.image_dir, opts.features, num_threads=2,
                     lock_timeout=opts.lock_timeout)
    matching.match(root / "features.db", opts.matching, num_threads=2, seed=0, lock_timeout=opts.lock_timeout)
    shutil.copy(root / "features.db", root / "db.db")
    report = pipeline.calibrate_only(root / "db.db", output=root / "out", options=opts, progress=False)
    return root / "features.db", _calibration(report)


def _on(executor, local, tmp_path):
    import shutil

    from colmap_hartley import pipeline
    from colmap_hartley.options import load_options

    db = tmp_path / "db.db"
    shutil.copy(local[0], db)
    report = pipeline.calibrate_only(db, output=tmp_path / "out", options=load_options(None, {"num_threads": 2}),
                                     progress=False, executor=executor)
    return _calibration(report)


@pytest.mark.slow
def test_the_per_pair_maps_on_a_process_pool_executor_give_the_local_result(local_calibration, tmp_path):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    class Counting(ProcessPoolExecutor):
        submitted = 0

        def submit(self, *args, **kwargs):
            Counting.submitted += 1
            return super().submit(*args, **kwargs)

    with Counting(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        assert _on(pool, local_calibration, tmp_path) == local_calibration[1]
    assert Counting.submitted >= 3  # robust F, the lens and its Jacobians went there


@pytest.mark.slow
def test_the_per_pair_maps_on_a_local_dask_cluster_give_the_local_result(local_calibration, tmp_path):
    distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed (pip install "
                                                             "'dask[distributed]')")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    with cluster, distributed.Client(cluster) as client:
        assert _on(client.get_executor(), local_calibration, tmp_path) == local_calibration[1]
