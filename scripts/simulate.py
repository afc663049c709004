#!/usr/bin/env python
"""The simulation bench: collections with exact truth, every decision and sigma scored against it.

    .venv/bin/python scripts/simulate.py run --level matches --count 2000 --out bench/matches.jsonl
    .venv/bin/python scripts/simulate.py run --level images --count 100 --out bench/images.jsonl
    .venv/bin/python scripts/simulate.py report bench/matches.jsonl [bench/images.jsonl ...] --out docs/bench

Levels:
  matches  projected 3D points with pixel noise, outliers and clustered (SIFT-like) density, through the
           calibration stage alone (robust F, lens, Hartley's focal lengths, camera sharing): seconds each.
  images   rendered scenes through the whole `init` (extraction to model selection): about a minute each.

Every collection is drawn from its seed alone (`--first` is the first seed); a collection's stratum (scene
shape, or one of the special strata: identical photos, pure rotation, a plane) and every other parameter
are drawn and recorded with its row. `run` appends one JSON line per collection and skips seeds already in
the file: an interrupted run resumes. `report` writes the tables per stratum (markdown) and the plots.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "sim"))
sys.path.insert(0, str(HERE.parent))


def _score(level: str, seed: int, stratum: str | None, max_views: int | None = None) -> dict:
    import dataclasses
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if level == "matches":
        from collection import draw_spec
        from run_matches import score_collection
    else:
        from run_images import image_spec as draw_spec
        from run_images import score_collection
    if max_views is None:
        return score_collection(seed, stratum)
    spec = draw_spec(seed, stratum)
    return score_collection(seed, stratum, spec=dataclasses.replace(spec, num_views=min(spec.num_views, max_views)))


def _score_apart(level: str, seed: int, stratum: str | None, max_views: int | None) -> dict:
    """`_score` in a process of its own: a collection that kills its process (a native crash, a COLMAP
    check that aborts) becomes a row with the error instead of ending the run."""
    cmd = [sys.executable, __file__, "one", "--level", level, "--seed", str(seed)]
    cmd += ["--stratum", stratum] if stratum else []
    cmd += ["--max_views", str(max_views)] if max_views is not None else []
    proc = subprocess.run(cmd, capture_output=True, text=True)
    lines = proc.stdout.strip().splitlines()
    if proc.returncode == 0 and lines:
        try:
            return json.loads(lines[-1])
        except ValueError:
            pass
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1][:300]
    return {"seed": seed, "level": level, "spec": {"stratum": stratum}, "images": {},
            "error": f"crashed (exit {proc.returncode}): {tail}", "registered": None, "seconds": None}


def _done(path: Path) -> set[int]:
    if not path.exists():
        return set()
    seen = set()
    for line in path.read_text().splitlines():
        try:
            seen.add(int(json.loads(line)["seed"]))
        except (ValueError, KeyError):
            continue  # a line cut off by an interrupt: its seed runs again
    return seen


def run(args) -> int:
    from tqdm import tqdm

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _done(out)  # (once: a thousand-row file takes a second to parse)
    seeds = [s for s in range(args.first, args.first + args.count) if s not in done]
    bar = tqdm(total=len(seeds), desc=f"bench ({args.level})", unit="collection", disable=args.quiet)
    # rendered collections each in a process of their own (a crash is a row); match-level ones on a pool
    apart = args.level == "images"
    with out.open("a") as fh, (ThreadPoolExecutor if apart else ProcessPoolExecutor)(args.workers) as pool:
        futures = {pool.submit(_score_apart if apart else _score, args.level, s, args.stratum, args.max_views): s
                   for s in seeds}
        for fut in as_completed(futures):
            row = fut.result()
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            bar.update(1)
    bar.close()
    return 0


def one(args) -> int:
    print(json.dumps(_score(args.level, args.seed, args.stratum, args.max_views)))
    return 0


def report(args) -> int:
    from bench_report import write_report

    rows = [json.loads(line) for p in args.results for line in Path(p).read_text().splitlines() if line.strip()]
    write_report(rows, Path(args.out))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="score collections (resumable)")
    r.add_argument("--level", choices=["matches", "images"], default="matches")
    r.add_argument("--count", type=int, default=100)
    r.add_argument("--first", type=int, default=0, help="first seed")
    r.add_argument("--stratum", default=None, help="only this stratum (default: drawn per collection)")
    r.add_argument("--max_views", type=int, default=None, help="at most this many views per collection (quick runs)")
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--out", default="bench/matches.jsonl")
    r.add_argument("-q", "--quiet", action="store_true")
    o = sub.add_parser("one", help="score one collection, its row on stdout (what `run` runs per seed)")
    o.add_argument("--level", choices=["matches", "images"], default="matches")
    o.add_argument("--seed", type=int, required=True)
    o.add_argument("--stratum", default=None)
    o.add_argument("--max_views", type=int, default=None)
    s = sub.add_parser("report", help="tables and plots of result files")
    s.add_argument("results", nargs="+")
    s.add_argument("--out", default="bench/report")
    args = p.parse_args(argv)
    return {"run": run, "one": one, "report": report}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
