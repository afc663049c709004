#!/usr/bin/env python
"""Pair selection and matching of a collection: retrieval from its own vocabulary against exhaustive.

One run, one features database (the pipeline's own extraction of IMAGE_DIR), two copies of it:

* exhaustive   `matching.match` with strategy "exhaustive" (every pair);
* retrieval    `matching.match` with strategy "retrieval" (vocabulary built, then top-k matching),
               the vocabulary's build counted in its time (a first run; a rerun reuses it).

Printed: wall and CPU seconds, pairs matched and verified, and the ratio retrieval / exhaustive. With
--init, `pipeline.init` then runs on both matched databases (scenes split, calibrated and mapped)
and the registrations per scene are printed; with a gt.json next to IMAGE_DIR that gives each
image's `scene` (mixed66), each model's images are checked against it.

Usage:
  python scripts/bench_retrieval.py /work/shared/datasets/mixed66/images [--init] [--out out/bench_retrieval]
         [--threads 2] [--k 15]
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from colmap_hartley import pipeline  # noqa: E402
from colmap_hartley.colmap import database, features, mapping, matching
from colmap_hartley.options import load_options  # noqa: E402


def timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", type=Path)
    ap.add_argument("--out", type=Path, default=Path("out/bench_retrieval"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--k", type=int, default=None, help="retrieval's num_neighbors (default: the option's)")
    ap.add_argument("--init", action="store_true", help="also run init on both databases")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    mapping.set_colmap_verbosity(False)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    feats = out / "features.db"
    if not feats.exists():
        _, wall, cpu = timed(lambda: features.extract(feats, args.images, load_options().features,
                                                      num_threads=args.threads,
                                                      lock_timeout=load_options().lock_timeout))
        print(f"features: {wall:.1f} s wall, {cpu:.1f} s CPU")
    retrieval_over = {"strategy": "retrieval"}
    if args.k is not None:
        retrieval_over["retrieval"] = {"num_neighbors": args.k}
    rows = {}
    for label, over in (("exhaustive", {"strategy": "exhaustive"}), ("retrieval", retrieval_over)):
        db = out / f"{label}.db"
        for p in out.glob(f"{label}.db*"):
            p.unlink()
        shutil.copy(feats, db)
        loaded = load_options(overrides={"matching": over})
        done, wall, cpu = timed(lambda db=db, o=loaded: matching.match(db, o.matching, num_threads=args.threads,
                                                                       seed=0, lock_timeout=o.lock_timeout))
        graph = database.read_pair_graph(db)
        rows[label] = {"wall": wall, "cpu": cpu, "matched": len(graph), "verified": sum(n >= 15 for *_, n, _ in graph),
                       "vocabulary_s": None if done.vocabulary is None else done.vocabulary.seconds}
    print("| matching | wall s | CPU s | pairs matched | verified (>= 15 inliers) | vocabulary s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for label, r in rows.items():
        vocab = "-" if r["vocabulary_s"] is None else f"{r['vocabulary_s']:.1f}"
        print(f"| {label} | {r['wall']:.1f} | {r['cpu']:.1f} | {r['matched']} | {r['verified']} | {vocab} |")
    ratio_wall = rows["retrieval"]["wall"] / rows["exhaustive"]["wall"]
    ratio_cpu = rows["retrieval"]["cpu"] / rows["exhaustive"]["cpu"]
    print(f"retrieval / exhaustive: {ratio_wall:.2f} (wall), {ratio_cpu:.2f} (CPU)")
    result = {"rows": rows, "ratio_wall": ratio_wall, "ratio_cpu": ratio_cpu}
    if args.init:
        gt_path = args.images.parent / "gt.json"
        truth = json.loads(gt_path.read_text())["images"] if gt_path.exists() else {}
        result["init"] = {}
        for label in rows:
            report = pipeline.init(out / f"{label}.db", output=out / f"{label}-out", options=load_options(),
                                   overwrite=True, progress=False)
            data = report.to_json()
            scenes = []
            for s in data["scenes"]:
                places = sorted({truth.get(n, {}).get("scene", "?") for n in s["images"]})
                scenes.append({"images": len(s["images"]), "registered": s.get("registered_images",
                               data.get("registered_images")), "places": places})
            result["init"][label] = {"scenes": scenes, "left_out": data["left_out"]}
            print(f"init on the {label} database: " + "; ".join(
                f"{s['registered']}/{s['images']} ({', '.join(s['places'])})" for s in scenes)
                + (f"; left out {len(data['left_out'])}" if data["left_out"] else ""))
    (out / "results.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
