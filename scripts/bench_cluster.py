#!/usr/bin/env python
"""The per-pair maps on a local Dask cluster against this machine's own worker pool, in one run.

    .venv/bin/python scripts/bench_cluster.py --views 50 --workers 2 --cache bench/scaling

The demo scene with N views (the one `bench_scaling.py` renders and caches) is extracted and matched
once; then `calibrate_only` (robust F of every pair, the lens, Hartley's focal lengths, camera sharing)
runs on copies of that database: with the local pool (`PairMap`, `workers` processes) and with a Dask
`LocalCluster` of `workers` processes of one thread each (`client.get_executor()`), alternately,
`--repeat` times each. Prints the wall seconds of the two per-pair stages (pairs, calibrate) per
method, their ratio, and whether the focal lengths agree. Needs the `cluster` extra
(``pip install 'colmap-hartley[cluster]'``)."""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))


def _calibrate(db: Path, out: Path, workers: int, executor=None) -> tuple[dict, dict]:
    from colmap_hartley import pipeline
    from colmap_hartley.options import load_options

    options = load_options(None, {"num_threads": workers})
    t0 = time.perf_counter()
    rep = pipeline.calibrate_only(db, output=out, options=options, progress=False, executor=executor)
    wall = {k: v for k, v in rep.timings_s.items() if k in ("pairs", "calibrate")}
    wall["total"] = round(time.perf_counter() - t0, 2)
    return wall, {n: im.focal_init for n, im in rep.images.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--cache", default="bench/scaling", help="where the rendered scenes are kept")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    import distributed
    from bench_scaling import ensure_scene

    from colmap_hartley.colmap import features, matching
    from colmap_hartley.options import load_options

    scene, _ = ensure_scene(Path(args.cache), args.views, args.seed)
    work = Path(tempfile.mkdtemp(prefix="bench-cluster-"))
    try:
        opts = load_options(None, {"num_threads": args.workers})
        base = work / "features.db"
        features.extract(base, scene / "images", opts.features, num_threads=args.workers,
                         lock_timeout=opts.lock_timeout)
        matching.match(base, opts.matching, num_threads=args.workers, seed=args.seed, lock_timeout=opts.lock_timeout)
        cluster = distributed.LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                                           dashboard_address=None)
        runs: dict[str, list[dict]] = {"local pool": [], "dask cluster": []}
        focals = {}
        with cluster, distributed.Client(cluster) as client:
            for i in range(args.repeat):
                for method in runs:
                    db = work / f"{method.replace(' ', '_')}-{i}.db"
                    shutil.copy(base, db)
                    executor = client.get_executor() if method == "dask cluster" else None
                    wall, focals[method] = _calibrate(db, work / f"out-{i}", args.workers, executor)
                    runs[method].append(wall)
                    print(f"{method}, run {i + 1}: {wall}", flush=True)
        print(f"\n{args.views} views, {args.workers} workers, median of {args.repeat} runs (wall s):\n")
        print("| stage | local pool | dask cluster | dask / local |")
        print("| --- | ---: | ---: | ---: |")
        for stage in ("pairs", "calibrate", "total"):
            a = statistics.median(r[stage] for r in runs["local pool"])
            b = statistics.median(r[stage] for r in runs["dask cluster"])
            print(f"| {stage} | {a:.2f} | {b:.2f} | {b / a:.2f} |")
        same = focals["local pool"] == focals["dask cluster"]
        print(f"\nfocal lengths identical: {same}")
        return 0 if same else 1
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
