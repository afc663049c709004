#!/usr/bin/env python
"""Wall-clock benchmark of `colmap_hartley.pipeline.init` against plain pycolmap, stage by stage.

For every SET_DIR (a folder with images/ and gt.json, see /work/shared/datasets/README.md) and every
repeat, both methods run on the same images in the same invocation, interleaved (ours, plain; then
plain, ours; ...), each in a fresh child process with a fresh database under /tmp:

* ours   `pipeline.init(db, image_path=..., output=..., options=...)` with the variant's feature
         options; the stage timings (wall and CPU) are the report's own. The PNG render of the export
         stage is off unless --render (plain COLMAP has no counterpart; the PLY is still written).
* plain  pycolmap with its defaults: `extract_features` (CameraMode.AUTO, first_octave -1, 8192
         features), `match_exhaustive`, `incremental_mapping`. Only num_threads and the random seeds
         are set (the same values for both methods).

Accuracy: focal error |f - f_gt| / f_gt (f_gt = mean of K's fx, fy) over the registered images of the
largest model (`focal_final`), and for ours also of Hartley's initial focal (`focal_init`) over the
images that got one. Printed as markdown tables (median and min-max over repeats); everything is also
written to OUT/results.jsonl and OUT/summary.md.

Variants (--variants): "ours" (the pipeline's defaults), "plain", and feature sweeps written as
"ours:fo=-1,n=4096,size=1024" (fo = first_octave, n = max_num_features, size = max_image_size).
--sweep adds the built-in feature sweep.

Usage:
  python scripts/bench_pipeline.py /work/shared/datasets/fountain_p11-s0.5 [...] [--repeat 3]
         [--out out/bench_pipeline] [--variants ours plain] [--sweep] [--threads 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SWEEP = [
    "ours:fo=0,n=1024",
    "ours:fo=0,n=2048", "ours:fo=0,n=4096", "ours:fo=0,n=8192",
    "ours:fo=-1,n=2048", "ours:fo=-1,n=4096", "ours:fo=-1,n=8192",
    "ours:fo=0,n=8192,size=1024", "ours:fo=-1,n=8192,size=1024",
]
KEYS = {"fo": "first_octave", "n": "max_num_features", "size": "max_image_size"}


def parse_variant(v: str) -> tuple[str, dict]:
    method, _, rest = v.partition(":")
    if method not in ("ours", "plain"):
        raise SystemExit(f"unknown method in variant {v!r} (ours or plain)")
    feats = {}
    for kv in filter(None, rest.split(",")):
        k, _, val = kv.partition("=")
        if k not in KEYS:
            raise SystemExit(f"unknown key {k!r} in variant {v!r}; keys: {', '.join(KEYS)}")
        feats[KEYS[k]] = int(val)
    return method, feats


# ------------------------------------------------------------------------------------------- child side


def _gt_focals(set_dir: Path) -> dict[str, float]:
    gt = json.loads((set_dir / "gt.json").read_text())
    return {n: (v["K"][0][0] + v["K"][1][1]) / 2 for n, v in gt["images"].items() if v and v.get("K")}


def _db_stats(db: Path) -> dict:
    import sqlite3

    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        kp = [r[0] for r in conn.execute("SELECT rows FROM keypoints")]
        tvg = [r[0] for r in conn.execute("SELECT rows FROM two_view_geometries WHERE rows > 0")]
        ncam = conn.execute("SELECT COUNT(*) FROM cameras").fetchone()[0]
    finally:
        conn.close()
    return {"keypoints_mean": round(statistics.mean(kp)) if kp else 0,
            "verified_pairs": len(tvg), "verified_inliers_median": statistics.median(tvg) if tvg else 0,
            "num_cameras": ncam}


def run_plain(set_dir: Path, work: Path, threads: int, seed: int, feats: dict) -> dict:
    import pycolmap

    pycolmap.logging.minloglevel = 2
    image_dir, db, out = set_dir / "images", work / "database.db", work / "sparse"
    out.mkdir(parents=True)
    st, cpu = {}, {}
    t_all, c_all = time.perf_counter(), time.process_time()
    t0, c0 = time.perf_counter(), time.process_time()
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = threads
    ext.use_gpu = False
    for k, v in feats.items():  # normally empty: COLMAP's defaults
        if k == "max_image_size":
            ext.max_image_size = v
        else:
            setattr(ext.sift, k, v)
    pycolmap.extract_features(str(db), str(image_dir), extraction_options=ext, device=pycolmap.Device.cpu)
    st["extract"], cpu["extract"] = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    pycolmap.set_random_seed(seed)
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = threads
    mo.use_gpu = False
    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.random_seed = seed
    pycolmap.match_exhaustive(str(db), matching_options=mo, verification_options=vo, device=pycolmap.Device.cpu)
    st["match"], cpu["match"] = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    io = pycolmap.IncrementalPipelineOptions()
    io.num_threads = threads
    io.mapper.num_threads = threads
    io.random_seed = io.mapper.random_seed = io.triangulation.random_seed = seed
    pycolmap.set_random_seed(seed)
    models = pycolmap.incremental_mapping(str(db), str(image_dir), str(out), io)
    st["map"], cpu["map"] = time.perf_counter() - t0, time.process_time() - c0
    st["total"], cpu["total"] = time.perf_counter() - t_all, time.process_time() - c_all
    final, reg, nmodels = {}, 0, len(models)
    if models:
        best = max(models.values(), key=lambda r: r.num_reg_images())
        reg = best.num_reg_images()
        for im in best.images.values():
            if im.has_pose:
                cam = best.cameras[im.camera_id]
                final[im.name] = float(sum(cam.params[i] for i in cam.focal_length_idxs())
                                       / len(cam.focal_length_idxs()))
    return {"timings": st, "cpu": cpu, "registered": reg, "num_models": nmodels, "focal_final": final, "focal_init": {},
            "db": _db_stats(db)}


def run_ours(set_dir: Path, work: Path, threads: int, seed: int, feats: dict, render: bool) -> dict:
    import logging

    import pycolmap

    from colmap_hartley import pipeline
    from colmap_hartley.options import load_options

    logging.basicConfig(level=logging.WARNING)
    pycolmap.logging.minloglevel = 2
    opts = load_options(overrides={"num_threads": threads, "seed": seed, "export": {"render": render},
                                   "features": feats})
    db = work / "database.db"
    t0 = time.perf_counter()
    rep = pipeline.init(db, image_path=set_dir / "images", output=work / "out", options=opts, progress=False)
    wall = time.perf_counter() - t0
    stages = ("extract", "match", "prepare", "read", "pairs", "calibrate", "seed", "write", "map", "export")
    st = {k: rep.timings_s.get(k, 0.0) for k in stages}
    st["total"], st["wall"] = rep.timings_s["total"], wall
    cpu = {k: rep.cpu_s.get(k, 0.0) for k in (*stages, "total")}
    imgs = rep.images
    return {"timings": st, "cpu": cpu, "registered": rep.registered_images, "num_models": len(rep.models),
            "focal_init": {n: v.focal_init for n, v in imgs.items() if v.focal_init is not None},
            "focal_final": {n: v.focal_final for n, v in imgs.items() if v.focal_final is not None},
            "focal_status": {n: str(v.focal_status) for n, v in imgs.items()},
            "db": _db_stats(db)}


def child(args) -> None:
    set_dir = Path(args.set_dir)
    method, feats = parse_variant(args.variant)
    work = Path(tempfile.mkdtemp(prefix=f"bench_pipeline_{set_dir.name}_{method}_", dir="/tmp"))
    try:
        if method == "plain":
            res = run_plain(set_dir, work, args.threads, args.seed, feats)
        else:
            res = run_ours(set_dir, work, args.threads, args.seed, feats, args.render)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    gt = _gt_focals(set_dir)
    for key in ("focal_init", "focal_final"):
        errs = [abs(f - gt[n]) / gt[n] for n, f in res[key].items() if n in gt]
        res[key + "_err"] = {"median": statistics.median(errs) if errs else None,
                             "max": max(errs) if errs else None, "n": len(errs)}
    res["num_images"] = len(list((set_dir / "images").iterdir()))
    res["work"] = str(work)
    Path(args.result).write_text(json.dumps(res))


# ------------------------------------------------------------------------------------------ parent side


def _loadavg() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def run_one(set_dir: Path, variant: str, args) -> dict:
    fd, res_path = tempfile.mkstemp(suffix=".json", prefix="bench_pipeline_", dir="/tmp")
    os.close(fd)
    cmd = [sys.executable, __file__, "--child", "--set-dir", str(set_dir), "--variant", variant,
           "--result", res_path, "--threads", str(args.threads), "--seed", str(args.seed)]
    if args.render:
        cmd.append("--render")
    if args.keep:
        cmd.append("--keep")
    env = dict(os.environ)
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[v] = str(args.threads)
    load_before = _loadavg()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    rec = {"set": set_dir.name, "variant": variant, "load_before": load_before, "load_after": _loadavg(),
           "process_wall_s": round(wall, 3)}
    if proc.returncode != 0:
        rec["error"] = (proc.stderr or proc.stdout)[-2000:]
    else:
        rec.update(json.loads(Path(res_path).read_text()))
    os.unlink(res_path)
    return rec


def _fmt_spread(vals: list[float], nd: int = 1) -> str:
    vals = [v for v in vals if v is not None]
    if not vals:
        return "-"
    m = statistics.median(vals)
    if len(vals) == 1:
        return f"{m:.{nd}f}"
    return f"{m:.{nd}f} [{min(vals):.{nd}f}-{max(vals):.{nd}f}]"


def _pct(vals: list) -> str:
    vals = [100 * v for v in vals if v is not None]
    if not vals:
        return "-"
    m = statistics.median(vals)
    if len(vals) == 1 or max(vals) - min(vals) < 0.05:
        return f"{m:.1f}"
    return f"{m:.1f} [{min(vals):.1f}-{max(vals):.1f}]"


def summarize(records: list[dict]) -> str:
    lines = []
    for set_name in dict.fromkeys(r["set"] for r in records):
        recs = [r for r in records if r["set"] == set_name]
        variants = list(dict.fromkeys(r["variant"] for r in recs))
        ok = {v: [r for r in recs if r["variant"] == v and "error" not in r] for v in variants}
        errors = [r for r in recs if "error" in r]
        stages = list(dict.fromkeys(s for v in variants for r in ok[v] for s in r["timings"]
                                    if s not in ("total", "wall")))
        nrep = max(len(ok[v]) for v in variants)
        lines.append(f"\n### {set_name}  ({nrep} repeat(s); seconds: median [min-max]; "
                     f"load avg {min(r['load_before'] for r in recs)} .. {max(r['load_after'] for r in recs)})\n")
        for key, label in (("timings", "wall-clock s"), ("cpu", "CPU s (all threads of the process)")):
            lines.append(f"{label}:\n")
            hdr = ["variant"] + stages + ["total", "ratio vs plain (paired; of medians)"]
            lines.append("| " + " | ".join(hdr) + " |")
            lines.append("|" + "---|" * len(hdr))
            plain = {r["repeat"]: r[key]["total"] for r in ok.get("plain", []) if key in r}
            for v in variants:
                rs = [r for r in ok[v] if key in r]
                row = [v]
                for s in stages:
                    row.append(_fmt_spread([r[key].get(s) for r in rs if s in r[key]], 2))
                tot = [r[key]["total"] for r in rs]
                row.append(_fmt_spread(tot, 1))
                if plain and v != "plain" and tot:
                    # paired ratios: same repeat index, the runs were interleaved
                    ratios = [r[key]["total"] / plain[r["repeat"]] for r in rs if r["repeat"] in plain]
                    row.append(_fmt_spread(ratios, 2)
                               + f"; {statistics.median(tot) / statistics.median(plain.values()):.2f}")
                else:
                    row.append("-")
                lines.append("| " + " | ".join(row) + " |")
            lines.append("")
        hdr = ["variant", "registered", "models", "cameras at end", "keypoints/img", "verified pairs",
               "focal_init err % med", "max", "n", "focal_final err % med", "max"]
        lines.append("| " + " | ".join(hdr) + " |")
        lines.append("|" + "---|" * len(hdr))
        for v in variants:
            rs = ok[v]
            if not rs:
                lines.append(f"| {v} | failed | | | | | | | | | |")
                continue
            n_img = rs[0]["num_images"]
            regs = sorted({r["registered"] for r in rs})
            row = [v, "/".join(map(str, regs)) + f" of {n_img}",
                   "/".join(map(str, sorted({r["num_models"] for r in rs}))),
                   "/".join(map(str, sorted({r["db"]["num_cameras"] for r in rs}))),
                   _fmt_spread([r["db"]["keypoints_mean"] for r in rs], 0),
                   "/".join(map(str, sorted({r["db"]["verified_pairs"] for r in rs}))),
                   _pct([r["focal_init_err"]["median"] for r in rs]), _pct([r["focal_init_err"]["max"] for r in rs]),
                   "/".join(map(str, sorted({r["focal_init_err"]["n"] for r in rs}))),
                   _pct([r["focal_final_err"]["median"] for r in rs]), _pct([r["focal_final_err"]["max"] for r in rs])]
            lines.append("| " + " | ".join(row) + " |")
        for r in errors:
            last = r["error"].strip().splitlines()[-1] if r["error"].strip() else "?"
            lines.append(f"\nFAILED {r['variant']}: {last}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sets", nargs="*", type=Path, help="dataset folders (images/ + gt.json)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "out" / "bench_pipeline")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--variants", nargs="+", default=["ours", "plain"])
    ap.add_argument("--sweep", action="store_true", help="add the feature sweep variants: " + " ".join(SWEEP))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--render", action="store_true", help="keep the PNG render in ours' export stage")
    ap.add_argument("--keep", action="store_true", help="keep the /tmp work folders (databases, models)")
    ap.add_argument("--summarize", type=Path, help="only print the tables of an earlier results.jsonl")
    # child mode (internal)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--set-dir", help=argparse.SUPPRESS)
    ap.add_argument("--variant", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    if args.summarize:
        print(summarize([json.loads(line) for line in args.summarize.read_text().splitlines() if line.strip()]))
        return
    if not args.sets:
        ap.error("give at least one dataset folder")
    variants = list(dict.fromkeys(args.variants + (SWEEP if args.sweep else [])))
    for v in variants:
        parse_variant(v)
    for s in args.sets:
        if not (s / "images").is_dir() or not (s / "gt.json").is_file():
            ap.error(f"{s} has no images/ or gt.json")
    args.out.mkdir(parents=True, exist_ok=True)
    results = args.out / "results.jsonl"
    records = []
    print(f"uptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}", flush=True)
    with results.open("a") as fh:
        for rep in range(args.repeat):
            for s in args.sets:
                order = variants if rep % 2 == 0 else variants[::-1]  # interleaved, order alternating
                for v in order:
                    rec = run_one(s.resolve(), v, args)
                    rec["repeat"] = rep
                    records.append(rec)
                    fh.write(json.dumps(rec) + "\n")
                    fh.flush()
                    if "error" in rec:
                        print(f"[{rep}] {s.name} {v}: FAILED {rec['error'][-300:]}", flush=True)
                    else:
                        print(f"[{rep}] {s.name} {v}: total {rec['timings']['total']:.1f} s, registered "
                              f"{rec['registered']}/{rec['num_images']}, focal_final err median "
                              f"{rec['focal_final_err']['median']}, load {rec['load_before']}", flush=True)
    text = summarize(records)
    text = f"uptime at end: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}\n" + text
    print(text)
    (args.out / "summary.md").write_text(text + "\n")


if __name__ == "__main__":
    main()
