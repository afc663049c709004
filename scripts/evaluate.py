#!/usr/bin/env python
"""Evaluate colmap-hartley against COLMAP 4.2.1 on image sets with (or without) ground truth.

    .venv/bin/python scripts/evaluate.py SET_DIR [SET_DIR ...] [--out out/eval] [--quick]
                                         [--subsets whole,pairs,triples] [--methods a,b,...]

A SET_DIR holds images/ and gt.json (see /work/shared/datasets/README.md: K, R, t per image,
x ~ K (R X + t); entries may be null). For each set, SIFT extraction and exhaustive matching run
ONCE (colmap_hartley.colmap.features with the pipeline's own options) into OUT/work/<set>/features.db;
every method then works on its own copy of that database (or of a subset database cut from it),
so all methods see exactly the same keypoints, matches and two-view geometries.

Methods (all with num_threads 2 and seed 0; the shared extraction runs on one thread so that image
ids, and with them the whole database, are the same in every run):
  hartley_inc     colmap_hartley.pipeline.init (Hartley focal lengths, own seed pair, COLMAP incremental)
  hartley_global  the same with options.mapping.mapper = "global"
  colmap_default  pycolmap.incremental_mapping with COLMAP's defaults (start focal 1.2 * max(w, h))
  vgc_inc         pycolmap.calibrate_view_graph, then the default incremental mapper
  vgc_global      pycolmap.calibrate_view_graph, then pycolmap.global_mapping
  oracle          the true focal lengths written as priors (has_prior_focal_length=1), then incremental

Subsets: "whole" (all images), "pairs" (every adjacent pair in sorted name order), "triples" (5
random triples, seed 0). A subset's database is the shared one with every other image deleted
(images, keypoints, descriptors, matches, two-view geometries, cameras, rigs, frames): the
verification of a pair does not depend on the other images, so this is exact and costs one file
copy and a few DELETEs instead of a new extraction.

Outputs under --out: results.md (tables per set and subset kind), results.json (every number,
per image and per pair), focal_<set>.png (focal error per image before/after mapping, per
method) and pose_cdf_<set>_<kind>.png (cumulative relative-pose error curves).
`--quick`: the first set only, whole + 2 adjacent pairs, methods hartley_inc, colmap_default and
oracle (about a minute; used by tests/test_evaluate.py).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import random
import shutil
import sqlite3
import sys
import time
import traceback
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import eval_metrics as M  # noqa: E402
import pycolmap  # noqa: E402

from colmap_hartley import pipeline  # noqa: E402
from colmap_hartley.calibrate.focal_lengths import FocalStatus  # noqa: E402
from colmap_hartley.colmap import database, features, mapping, matching  # noqa: E402
from colmap_hartley.colmap.conventions import default_focal  # noqa: E402
from colmap_hartley.colmap.models import read_model  # noqa: E402
from colmap_hartley.options import as_dict, load_options  # noqa: E402
from colmap_hartley.report import CollectionReport  # noqa: E402
from colmap_hartley.statuses import describe  # noqa: E402

logger = logging.getLogger("evaluate")

METHODS = ["hartley_inc", "hartley_global", "colmap_default", "vgc_inc", "vgc_global", "oracle"]
QUICK_METHODS = ["hartley_inc", "colmap_default", "oracle"]
LABELS = {
    "hartley_inc": "colmap-hartley (incremental)",
    "hartley_global": "colmap-hartley (global)",
    "colmap_default": "COLMAP default",
    "vgc_inc": "VGC + incremental",
    "vgc_global": "VGC + global",
    "oracle": "oracle (true f as prior)",
}
SUBSET_KINDS = ["whole", "pairs", "triples"]
NUM_THREADS = 2
EXTRACTION_THREADS = 1  # deterministic image ids (see build_shared_db)
SEED = 0
LOCK_TIMEOUT = load_options().lock_timeout
NUM_TRIPLES = 5
CAMERA_SENSOR = int(pycolmap.SensorType.CAMERA.value)


# ------------------------------------------------------------------------------------ data sets


class ImageSet:
    def __init__(self, path: Path):
        self.path = Path(path)
        self.name = self.path.name
        self.image_dir = self.path / "images"
        if not self.image_dir.is_dir():
            raise SystemExit(f"{self.path}: no images/ folder")
        self.names = features.list_images(self.image_dir)
        gt_file = self.path / "gt.json"
        gt = json.loads(gt_file.read_text()) if gt_file.is_file() else {"images": {}}
        self.focal: dict[str, float] = {}
        self.pp: dict[str, np.ndarray] = {}  # principal point (COLMAP's convention: pixel centres at 0.5)
        self.pose: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for n, e in (gt.get("images") or {}).items():
            if not e:
                continue
            if e.get("K") is not None:
                K = np.asarray(e["K"], float)
                self.focal[n] = float((K[0, 0] + K[1, 1]) / 2)
                self.pp[n] = K[:2, 2]
            if e.get("R") is not None and e.get("t") is not None:
                self.pose[n] = (np.asarray(e["R"], float), np.asarray(e["t"], float).reshape(3))

    @property
    def has_focal(self) -> bool:
        return bool(self.focal)

    @property
    def has_pose(self) -> bool:
        return len(self.pose) >= 2


def make_subsets(names: list[str], kinds: list[str], quick: bool) -> dict[str, list[list[str]]]:
    names = sorted(names)
    out: dict[str, list[list[str]]] = {}
    if "whole" in kinds:
        out["whole"] = [names]
    if "pairs" in kinds:
        pairs = [[names[i], names[i + 1]] for i in range(len(names) - 1)]
        out["pairs"] = pairs[:2] if quick else pairs
    if "triples" in kinds and len(names) >= 3:
        rng = random.Random(SEED)
        seen: set[tuple[str, ...]] = set()
        triples = []
        while len(triples) < min(NUM_TRIPLES, math.comb(len(names), 3)):
            t = tuple(sorted(rng.sample(names, 3)))
            if t not in seen:
                seen.add(t)
                triples.append(list(t))
        out["triples"] = triples[:2] if quick else triples
    return out


# ------------------------------------------------------------------------------------ databases


def copy_db(src: Path, dst: Path) -> None:
    """Consistent copy through sqlite's online backup (reads through COLMAP's WAL)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    for suffix in ("", "-wal", "-shm"):
        Path(str(dst) + suffix).unlink(missing_ok=True)
    s = sqlite3.connect(f"{src.resolve().as_uri()}?mode=ro", uri=True)
    d = sqlite3.connect(dst)
    try:
        s.backup(d)
    finally:
        d.close()
        s.close()


def subset_db(src: Path, dst: Path, keep: list[str]) -> None:
    """Copy of ``src`` holding only the images ``keep`` (and everything of theirs); ids unchanged."""
    copy_db(src, dst)
    keep = set(keep)
    conn = sqlite3.connect(dst, isolation_level=None)
    try:
        conn.execute("BEGIN")
        rows = conn.execute("SELECT image_id, name FROM images").fetchall()
        keep_ids = {i for i, n in rows if n in keep}
        missing = keep - {n for _, n in rows}
        if missing:
            raise RuntimeError(f"images not in the shared database: {sorted(missing)}")
        for table in ("matches", "two_view_geometries"):
            doomed = [(pid,) for (pid,) in conn.execute(f"SELECT pair_id FROM {table}")
                      if not set(database.pair_id_to_image_pair(pid)) <= keep_ids]
            conn.executemany(f"DELETE FROM {table} WHERE pair_id = ?", doomed)
        for image_id, _name in rows:
            if image_id in keep_ids:
                continue
            for table in ("keypoints", "descriptors"):
                conn.execute(f"DELETE FROM {table} WHERE image_id = ?", (image_id,))
            frames = [f for (f,) in conn.execute(
                "SELECT frame_id FROM frame_data WHERE data_id = ? AND sensor_type = ?", (image_id, CAMERA_SENSOR))]
            for f in frames:
                conn.execute("DELETE FROM frame_data WHERE frame_id = ?", (f,))
                conn.execute("DELETE FROM frames WHERE frame_id = ?", (f,))
            conn.execute("DELETE FROM pose_priors WHERE corr_data_id = ?", (image_id,))
            conn.execute("DELETE FROM images WHERE image_id = ?", (image_id,))
        used = {c for (c,) in conn.execute("SELECT camera_id FROM images")}
        for (cam,) in conn.execute("SELECT camera_id FROM cameras").fetchall():
            if cam in used:
                continue
            for (rig,) in conn.execute("SELECT rig_id FROM rigs WHERE ref_sensor_id = ? AND ref_sensor_type = ?",
                                       (cam, CAMERA_SENSOR)).fetchall():
                conn.execute("DELETE FROM rig_sensors WHERE rig_id = ?", (rig,))
                conn.execute("DELETE FROM rigs WHERE rig_id = ?", (rig,))
            conn.execute("DELETE FROM rig_sensors WHERE sensor_id = ? AND sensor_type = ?", (cam, CAMERA_SENSOR))
            conn.execute("DELETE FROM cameras WHERE camera_id = ?", (cam,))
        conn.execute("COMMIT")
    finally:
        conn.close()


def build_shared_db(s: ImageSet, work: Path, reuse: bool, feature_overrides: dict | None = None) -> dict:
    """Features + matches of the whole set, once, with the pipeline's own options (``feature_overrides``:
    e.g. {"first_octave": -1} for COLMAP's own default instead of the pipeline's "auto")."""
    opts = load_options(overrides={"features": feature_overrides} if feature_overrides else None)
    fo, mo = opts.features, opts.matching
    plain = as_dict(opts)
    key = {"names": s.names, "features": plain["features"], "matching": plain["matching"], "threads": NUM_THREADS,
           "extraction_threads": EXTRACTION_THREADS, "seed": SEED}
    db = work / "features.db"
    meta = work / "features.json"
    if reuse and db.exists() and meta.exists():
        m = json.loads(meta.read_text())
        if m.get("key") == key:
            logger.info("%s: reusing %s (built in %.1f s)", s.name, db, sum(m["timings_s"].values()))
            return {"db": db, "timings_s": m["timings_s"], "reused": True}
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    t0 = time.perf_counter()
    # One extraction thread: COLMAP numbers images in the order their features are written, so with
    # two threads the image ids (and, through RANSAC seeds per pair, a few verified inliers) change
    # from run to run, and lund's global mapping was seen to flip between 29/29 and 0/29 on that
    # alone. On this machine one thread was not slower (lund: 10 s either way).
    # The whole set's settings serve its subsets too (one extraction for all methods), so pairs and
    # triples here have fewer keypoints than `init` would extract for a folder of two or three.
    skipped = features.extract(db, s.image_dir, fo, num_threads=EXTRACTION_THREADS, lock_timeout=LOCK_TIMEOUT).skipped
    t1 = time.perf_counter()
    if skipped:
        logger.warning("%s: skipped images %s", s.name, skipped)
    matching.match(db, mo, num_threads=NUM_THREADS, seed=SEED, lock_timeout=LOCK_TIMEOUT)
    t2 = time.perf_counter()
    timings = {"features": round(t1 - t0, 2), "matching": round(t2 - t1, 2)}
    meta.write_text(json.dumps({"key": key, "timings_s": timings}))
    return {"db": db, "timings_s": timings, "reused": False}


def db_focals(db: Path) -> dict[str, float]:
    return {n: database.focal_length(r) for n, r in database.read_images(db).items()}


# -------------------------------------------------------------------------------------- methods


def _incremental(db: Path, image_dir: Path, out: Path) -> dict:
    """COLMAP's incremental mapper with its defaults (threads and seeds fixed)."""
    opts = mapping.incremental_options(None, num_threads=NUM_THREADS, seed=SEED)  # COLMAP defaults otherwise
    out.mkdir(parents=True, exist_ok=True)
    return dict(pycolmap.incremental_mapping(str(db), str(image_dir), str(out), opts))


def _global(db: Path, image_dir: Path, out: Path) -> dict:
    return mapping.global_mapping(db, image_dir, out, None, num_threads=NUM_THREADS, seed=SEED,
                                  lock_timeout=LOCK_TIMEOUT)


def _vgc(db: Path) -> bool:
    o = pycolmap.ViewGraphCalibrationOptions()
    o.random_seed = SEED
    return bool(pycolmap.calibrate_view_graph(str(db), o))


def run_method(method: str, s: ImageSet, names: list[str], sub_db: Path, work: Path) -> dict:
    """Run one method on one subset; returns its raw result (models kept under 'models')."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    db = work / "database.db"
    copy_db(sub_db, db)
    # The pipeline reads images next to the database when image_path is None: link them there.
    for n in names:
        link = work / n
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to((s.image_dir / n).resolve())
    sizes = {n: (r.width, r.height) for n, r in database.read_images(db).items()}
    res: dict = {"method": method, "ok": True, "error": None, "timings_s": {}, "focal_before": {},
                 "focal_status": {}, "focal_sigma": {}, "focal_ok": {}, "focal_final_sigma": {},
                 "focal_final_ok": {}, "notes": [], "models": {}}
    pycolmap.set_random_seed(SEED)
    t0 = time.perf_counter()
    try:
        if method in ("hartley_inc", "hartley_global"):
            opts = load_options(overrides={
                "num_threads": NUM_THREADS, "seed": SEED, "export": {"render": False},
                "mapping": {"mapper": "global" if method == "hartley_global" else "incremental"}})
            try:
                report = pipeline.init(db, image_path=None, output=work / "out", options=opts, progress=False)
            except pipeline.InitError as exc:
                raise RuntimeError(f"InitError: {exc}") from None
            res["timings_s"] = dict(report.timings_s)
            for n, v in report.images.items():
                f0 = v.focal_init
                res["focal_before"][n] = f0 if f0 is not None else default_focal(*sizes[n])
                res["focal_status"][n] = describe(v.focal_status, v.focal_detail)
                res["focal_ok"][n] = v.focal_status is FocalStatus.OK
                res["focal_sigma"][n] = v.focal_sigma if v.focal_init is not None else None
                if v.final_sigma is not None:  # after mapping (`focal_final_sigma`, relative; inf: no bound)
                    res["focal_final_sigma"][n] = v.final_sigma.focal if math.isfinite(v.final_sigma.focal) else None
                    res["focal_final_ok"][n] = bool(v.final_sigma.trusted)
            # a collection the pipeline split into scenes: the largest scene's report, every scene's models
            scenes = [(r, work / "out" / f"scene{i}") for i, r in enumerate(report.scenes) if r is not None] \
                if isinstance(report, CollectionReport) else [(report, work / "out")]
            main = max((r for r, _ in scenes), key=lambda r: r.registered_images, default=None)
            seed = None if main is None else main.seed.seed  # None when COLMAP picked its own seed
            res["initial_pair"] = None if seed is None else [seed.name1, seed.name2]
            res["camera_groups"] = None if main is None else main.camera_groups
            if len(scenes) > 1:
                res["notes"].append(f"split into {len(scenes)} scenes")
            for _, folder in scenes:
                sparse = folder / "sparse"
                for d in sorted(sparse.iterdir()) if sparse.is_dir() else []:
                    if d.is_dir() and d.name.isdigit() and (d / "images.bin").exists():
                        res["models"][len(res["models"])] = read_model(d)
        elif method == "colmap_default":
            res["focal_before"] = db_focals(db)
            t = time.perf_counter()
            res["models"] = _incremental(db, work, work / "sparse")
            res["timings_s"]["map"] = round(time.perf_counter() - t, 3)
        elif method in ("vgc_inc", "vgc_global"):
            t = time.perf_counter()
            ok = _vgc(db)
            res["timings_s"]["vgc"] = round(time.perf_counter() - t, 3)
            res["vgc_ok"] = ok
            if not ok:
                res["notes"].append("calibrate_view_graph returned False")
            res["focal_before"] = db_focals(db)
            t = time.perf_counter()
            res["models"] = (_incremental if method == "vgc_inc" else _global)(db, work, work / "sparse")
            res["timings_s"]["map"] = round(time.perf_counter() - t, 3)
        elif method == "oracle":
            recs = database.read_images(db)
            database.write_focal_lengths(db, {recs[n].camera_id: s.focal[n] for n in names}, set_prior=True,
                                        timeout=LOCK_TIMEOUT)
            res["focal_before"] = db_focals(db)
            t = time.perf_counter()
            res["models"] = _incremental(db, work, work / "sparse")
            res["timings_s"]["map"] = round(time.perf_counter() - t, 3)
        else:
            raise ValueError(f"unknown method {method!r}")
    except Exception as exc:  # a failed method is a result, not a crash of the evaluation
        res["ok"] = False
        res["error"] = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        logger.debug("%s failed:\n%s", method, traceback.format_exc())
    res["timings_s"]["total"] = round(time.perf_counter() - t0, 3)
    res["sizes"] = sizes
    return res


# -------------------------------------------------------------------------------------- metrics


def _pose(image) -> tuple[np.ndarray, np.ndarray]:
    cfw = image.cam_from_world()
    return np.asarray(cfw.rotation.matrix(), float), np.asarray(cfw.translation, float).reshape(3)


def _pct(f, f_gt):
    return None if f is None or f_gt is None else 100.0 * (f - f_gt) / f_gt


def evaluate_run(res: dict, s: ImageSet, names: list[str]) -> dict:
    """Numbers of one method on one subset (JSON-ready)."""
    models = res.pop("models")
    best = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
    est_pose, est_focal, est_pp = {}, {}, {}
    if best is not None:
        for im in best.images.values():
            if im.has_pose:
                est_pose[im.name] = _pose(im)
                cam = best.cameras[im.camera_id]
                est_focal[im.name] = float(np.mean([cam.params[i] for i in cam.focal_length_idxs()]))
                est_pp[im.name] = np.array([cam.principal_point_x, cam.principal_point_y])
    per_image = {}
    for n in names:
        w, h = res["sizes"].get(n, (None, None))
        f0, f1, fg = res["focal_before"].get(n), est_focal.get(n), s.focal.get(n)
        per_image[n] = {"registered": n in est_pose, "focal_gt": fg, "focal_before": f0, "focal_after": f1,
                        "focal_before_err_pct": _pct(f0, fg), "focal_after_err_pct": _pct(f1, fg),
                        "focal_status": res["focal_status"].get(n), "focal_ok": res["focal_ok"].get(n, False),
                        "focal_sigma": res["focal_sigma"].get(n),
                        "focal_final_sigma": res["focal_final_sigma"].get(n),
                        "focal_final_ok": res["focal_final_ok"].get(n, False),
                        "pp_err_px": (float(np.hypot(*(est_pp[n] - s.pp[n])))
                                      if n in est_pp and n in s.pp else None),
                        "focal_after_over_max_side": None if f1 is None or not w else f1 / max(w, h)}
    # COLMAP gives a point behind a camera the error sqrt(DBL_MAX) ~ 1.3e154: count such points
    # apart instead of letting one of them make the mean meaningless.
    errs = np.array([p.error for p in best.points3D.values()]) if best is not None else np.zeros(0)
    valid = np.isfinite(errs) & (errs < 1e6)
    out = {
        "method": res["method"], "ok": res["ok"], "error": res["error"], "notes": res["notes"],
        "num_images": len(names), "registered": len(est_pose),
        "num_models": len(models),
        "num_points3D": int(len(errs)),
        "num_points3D_invalid": int((~valid).sum()),
        "mean_reprojection_error": float(errs[valid].mean()) if valid.any() else None,
        "timings_s": res["timings_s"], "images": per_image,
    }
    for k in ("initial_pair", "camera_groups", "vgc_ok"):
        if k in res:
            out[k] = res[k]
    if s.has_pose:
        gt = {n: s.pose[n] for n in names if n in s.pose}
        out["pairs"] = M.pair_errors(gt, est_pose, list(gt))
        out["auc"] = dict(zip((f"@{int(t)}" for t in M.AUC_THRESHOLDS),
                              M.pose_auc([p["error_deg"] for p in out["pairs"]])))
        al = M.aligned_pose_errors(gt, est_pose)
        if al is not None:
            out["aligned"] = al
            for n in al["rotation_deg"]:
                per_image[n]["rotation_err_deg"] = al["rotation_deg"][n]
                per_image[n]["centre_err"] = al["centre"][n]
                per_image[n]["centre_err_rel_pct"] = al["centre_rel_pct"].get(n)
        elif len([n for n in est_pose if n in gt]) == 2:
            a, b = sorted(n for n in est_pose if n in gt)
            r, t = M.relative_pose_error(gt[a], gt[b], est_pose[a], est_pose[b])
            out["relative"] = {"pair": [a, b], "rotation_deg": r, "translation_deg": t}
    return out


def aggregate(runs: list[dict], s: ImageSet) -> dict:
    """One method over all subsets of one kind."""
    imgs = [v for r in runs for v in r["images"].values()]
    n_img = sum(r["num_images"] for r in runs)
    reg = sum(r["registered"] for r in runs)
    agg = {
        "subsets": len(runs),
        "subsets_fully_registered": sum(r["registered"] == r["num_images"] for r in runs),
        "subsets_with_model": sum(r["registered"] > 0 for r in runs),
        "registered": reg, "num_images": n_img,
        "failed_runs": [r["error"] for r in runs if not r["ok"]],
        "focal_before_abs_err_pct": M.stats([abs(v["focal_before_err_pct"]) for v in imgs
                                             if v["focal_before_err_pct"] is not None]),
        "focal_after_abs_err_pct": M.stats([abs(v["focal_after_err_pct"]) for v in imgs
                                            if v["focal_after_err_pct"] is not None]),
        "pp_err_px": M.stats([v["pp_err_px"] for v in imgs if v.get("pp_err_px") is not None]),
        "mean_reprojection_error": M.stats([r["mean_reprojection_error"] for r in runs]),
        "num_points3D": M.stats([r["num_points3D"] for r in runs if r["registered"]]),
        "num_points3D_invalid": int(sum(r["num_points3D_invalid"] for r in runs)),
        "runs_with_invalid_points": [r["subset"] for r in runs if r["num_points3D_invalid"]],
        "focal_nonpositive": int(sum(1 for v in imgs if v["focal_after"] is not None and v["focal_after"] <= 0)),
        "time_s": M.stats([r["timings_s"].get("total") for r in runs]),
        "time_total_s": float(sum(r["timings_s"].get("total", 0.0) for r in runs)),
    }
    # What "ok" claims: its focal within 2 sigma of the truth (nine times in ten), never 10 % off.
    ok = [v for v in imgs if v["focal_ok"] and v["focal_before_err_pct"] is not None and v["focal_sigma"]]
    errs = [abs(math.log1p(v["focal_before_err_pct"] / 100)) for v in ok]
    agg["ok"] = {"count": len(ok), "within_2_sigma": sum(e <= 2 * v["focal_sigma"] for e, v in zip(errs, ok)),
                 "max_err_pct": max((abs(v["focal_before_err_pct"]) for v in ok), default=None)}
    if s.has_pose:
        errs = [p["error_deg"] for r in runs for p in r.get("pairs", [])]
        agg["num_pose_pairs"] = len(errs)
        agg["auc"] = dict(zip((f"@{int(t)}" for t in M.AUC_THRESHOLDS), M.pose_auc(errs)))
        agg["pair_errors_deg"] = errs
        agg["rotation_err_deg"] = M.stats([v for r in runs if "aligned" in r
                                           for v in r["aligned"]["rotation_deg"].values()])
        agg["centre_err"] = M.stats([v for r in runs if "aligned" in r for v in r["aligned"]["centre"].values()])
        agg["centre_err_rel_pct"] = M.stats([v for r in runs if "aligned" in r
                                             for v in r["aligned"]["centre_rel_pct"].values()])
        agg["relative_rotation_err_deg"] = M.stats([r["relative"]["rotation_deg"] for r in runs if "relative" in r])
        agg["relative_translation_err_deg"] = M.stats([r["relative"]["translation_deg"] for r in runs
                                                       if "relative" in r])
    if not s.has_focal:
        ratios = [v["focal_after_over_max_side"] for r in runs for v in r["images"].values()
                  if v["focal_after_over_max_side"] is not None and v["focal_after_over_max_side"] > 0]
        agg["focal_over_max_side"] = M.stats(ratios)
        # Within one run: how much the focal lengths of its registered images differ (one camera: ~1).
        spreads = []
        for r in runs:
            f = [v["focal_after_over_max_side"] for v in r["images"].values()
                 if v["focal_after_over_max_side"] is not None and v["focal_after_over_max_side"] > 0]
            if len(f) >= 2:
                spreads.append(max(f) / min(f))
        agg["focal_max_over_min_within_run"] = M.stats(spreads)
    return agg


def add_consensus(results: dict[str, list[dict]]) -> dict:
    """Sets without ground-truth focal lengths: the median over methods of each image's final focal
    (on the whole set; images registered by >= 3 methods) and every method's deviation from it, in %."""
    whole = {m: runs[0] for m, runs in results.items() if runs}
    names = sorted({n for r in whole.values() for n in r["images"]})
    consensus = {}
    for n in names:
        f = [r["images"][n]["focal_after"] for r in whole.values() if (r["images"][n]["focal_after"] or 0) > 0]
        if len(f) >= 3:  # a median of two is no consensus
            consensus[n] = float(np.median(f))
    dev = {}
    for m, r in whole.items():
        d = [100 * abs(r["images"][n]["focal_after"] - consensus[n]) / consensus[n]
             for n in consensus if r["images"][n]["focal_after"] is not None]
        dev[m] = M.stats(d)
    return {"focal_consensus": consensus, "deviation_from_consensus_pct": dev}


# ----------------------------------------------------------------------------------------- output


def _f(v, fmt="{:.1f}", none="–"):
    return none if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _mm(st: dict, fmt="{:.1f}") -> str:
    if not st or st.get("median") is None:
        return "–"
    return f"{fmt.format(st['median'])} / {fmt.format(st['max'])}"


def _vs_colmap(a: dict, colmap: dict | None) -> str:
    """Median final focal error minus COLMAP's (points; negative: better), and registered images."""
    if colmap is None or a is colmap:
        return "–"
    ours, theirs = ((x["focal_after_abs_err_pct"] or {}).get("median") for x in (a, colmap))
    d = "–" if ours is None or theirs is None else f"{ours - theirs:+.2f}"
    return f"{d}; reg {a['registered'] - colmap['registered']:+d}"


def _ok_cell(a: dict) -> str:
    ok = a.get("ok") or {}
    if not ok.get("count"):
        return "0"
    return f"{ok['count']}, {ok['within_2_sigma']}/{ok['count']}, {_f(ok['max_err_pct'], '{:.1f}')}"


def markdown_set(setname: str, sres: dict) -> str:
    lines = [f"## {setname}", ""]
    sh = sres["shared"]
    lines.append(f"{sres['num_images']} images; ground truth: "
                 f"{'focal lengths' if sres['has_focal'] else 'no focal lengths'}, "
                 f"{'poses' if sres['has_pose'] else 'no poses'}. Shared SIFT {sh['features']:.1f} s, "
                 f"matching {sh['matching']:.1f} s{' (reused)' if sres.get('shared_reused') else ''}.")
    lines.append("")
    for kind, kres in sres["kinds"].items():
        aggs = kres["aggregate"]
        any_agg = next(iter(aggs.values()))
        lines.append(f"### {setname}: {kind} ({any_agg['subsets']} subset{'s' if any_agg['subsets'] > 1 else ''})")
        lines.append("")
        cols = ["method", "registered"]
        if sres["has_focal"]:
            cols += ["focal err before, med / max %", "after, med / max %", "after vs COLMAP, points",
                     "'ok': n, within 2 sigma, max err %", "principal point err, med / max px"]
        else:
            cols += ["f / max side, med / max", "f spread in run (max/min)"]
            if kind == "whole" and "consensus" in kres:
                cols += ["dev. from method consensus, med / max %"]
        if sres["has_pose"]:
            if kind == "pairs":
                cols += ["rel. rot. err med / max °", "rel. transl. err med / max °"]
            else:
                cols += ["rot. err med / max °", "centre err med / max % of spread"]
            cols += ["AUC @5 / @10 / @20"]
        cols += ["reproj px", "points", "time s"]
        lines.append("| " + " | ".join(cols) + " |")
        lines.append("|" + "---|" * len(cols))
        for m, a in aggs.items():
            if kind == "whole":
                reg = f"{a['registered']}/{a['num_images']}"
            else:
                reg = f"{a['subsets_fully_registered']}/{a['subsets']} full ({a['registered']}/{a['num_images']} img)"
            if a["failed_runs"]:
                reg += f" [{len(a['failed_runs'])} failed]"
            row = [LABELS[m], reg]
            if sres["has_focal"]:
                row += [_mm(a["focal_before_abs_err_pct"]), _mm(a["focal_after_abs_err_pct"]),
                        _vs_colmap(a, aggs.get("colmap_default")), _ok_cell(a), _mm(a.get("pp_err_px", {}))]
            else:
                row += [_mm(a["focal_over_max_side"], "{:.3f}"), _mm(a["focal_max_over_min_within_run"], "{:.2f}")]
                if kind == "whole" and "consensus" in kres:
                    row += [_mm(kres["consensus"]["deviation_from_consensus_pct"].get(m, {}))]
            if sres["has_pose"]:
                if kind == "pairs":
                    row += [_mm(a["relative_rotation_err_deg"], "{:.2f}"),
                            _mm(a["relative_translation_err_deg"], "{:.2f}")]
                else:
                    row += [_mm(a["rotation_err_deg"], "{:.2f}"), _mm(a["centre_err_rel_pct"], "{:.1f}")]
                row += [" / ".join(_f(100 * a["auc"][k], "{:.1f}") for k in ("@5", "@10", "@20"))]
            rp = a["mean_reprojection_error"]
            pts = a["num_points3D"]
            if a["focal_nonpositive"]:
                row[2] += f" ({a['focal_nonpositive']} f<0)"
            row += [_f(rp.get("mean"), "{:.2f}"),
                    _f(pts.get("mean"), "{:.0f}") + (f" ({a['num_points3D_invalid']} behind cam.)"
                                                     if a["num_points3D_invalid"] else ""),
                    _f(a["time_s"]["mean"], "{:.1f}") + ("" if kind == "whole" else " mean")]
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
        for m, a in aggs.items():
            if a["num_points3D_invalid"]:
                lines.append(f"- {LABELS[m]}: {a['num_points3D_invalid']} point(s) behind a camera (COLMAP error "
                             f"sqrt(DBL_MAX)) in the model(s) of {a['runs_with_invalid_points']}; left out of the "
                             "reprojection error")
            if a["focal_nonpositive"]:
                lines.append(f"- {LABELS[m]}: {a['focal_nonpositive']} registered image(s) with a focal length <= 0")
        fails = {m: a["failed_runs"] for m, a in aggs.items() if a["failed_runs"]}
        for m, errs in fails.items():
            uniq = sorted(set(errs))
            lines.append(f"- {LABELS[m]} failed on {len(errs)} subset(s): " + "; ".join(f"`{e}`" for e in uniq[:3]))
        if fails:
            lines.append("")
    return "\n".join(lines)


def _clean(o):
    """JSON without NaN/inf (-> null), numpy -> python."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    return o


# ------------------------------------------------------------------------------------------- main


def evaluate_set(s: ImageSet, out: Path, kinds: list[str], methods: list[str], quick: bool, reuse: bool,
                 feature_overrides: dict | None = None) -> dict:
    work = out / "work" / s.name
    t0 = time.perf_counter()
    shared = build_shared_db(s, work / "shared", reuse, feature_overrides)
    methods = [m for m in methods if m != "oracle" or s.has_focal]
    sres = {"num_images": len(s.names), "has_focal": s.has_focal, "has_pose": s.has_pose,
            "shared": shared["timings_s"], "shared_reused": shared["reused"], "methods": methods, "kinds": {}}
    for kind, subsets in make_subsets(s.names, kinds, quick).items():
        runs: dict[str, list[dict]] = {m: [] for m in methods}
        for i, names in enumerate(subsets):
            sub = work / kind / f"{i:02d}"
            sub_db = sub / "subset.db"
            if kind == "whole":
                sub.mkdir(parents=True, exist_ok=True)
                sub_db = shared["db"]
            else:
                subset_db(shared["db"], sub_db, names)
            for m in methods:
                res = run_method(m, s, names, sub_db, sub / m)
                ev = evaluate_run(res, s, names)
                ev["subset"] = names
                runs[m].append(ev)
                logger.info("%s %s %s %s: %d/%d registered%s, %.1f s", s.name, kind, i, m, ev["registered"],
                            ev["num_images"], "" if ev["ok"] else f" ({ev['error']})", ev["timings_s"]["total"])
        kres = {"subsets": subsets, "runs": runs, "aggregate": {m: aggregate(runs[m], s) for m in methods}}
        if kind == "whole" and not s.has_focal:
            kres["consensus"] = add_consensus(runs)
        sres["kinds"][kind] = kres
    sres["wall_time_s"] = round(time.perf_counter() - t0, 1)
    return sres


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sets", nargs="+", type=Path, help="set folders (images/ and gt.json)")
    ap.add_argument("--out", type=Path, default=Path("out/eval"))
    ap.add_argument("--quick", action="store_true",
                    help="first set only, whole + 2 adjacent pairs, methods " + ", ".join(QUICK_METHODS))
    ap.add_argument("--subsets", default=",".join(SUBSET_KINDS), help="comma list of whole,pairs,triples")
    ap.add_argument("--methods", default=None, help="comma list of " + ",".join(METHODS))
    ap.add_argument("--first-octave", type=int, default=None,
                    help="SIFT first octave of the shared extraction (default: the pipeline's option, 0; "
                         "COLMAP's own default is -1: upsampled, ~5x slower, ~3x the keypoints)")
    ap.add_argument("--max-image-size", type=int, default=None,
                    help="SIFT's max_image_size of the shared extraction (default: the pipeline's option)")
    ap.add_argument("--no-reuse", action="store_true",
                    help="rebuild the shared feature databases even if OUT/work holds matching ones")
    ap.add_argument("--keep-work", action="store_true", help="keep OUT/work (databases, models)")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("colmap_hartley").setLevel(logging.INFO if args.verbose else logging.WARNING)
    if args.verbose:
        logger.setLevel(logging.DEBUG)
    pycolmap.logging.minloglevel = 0 if args.verbose else 2

    kinds = [k.strip() for k in args.subsets.split(",") if k.strip()]
    bad = [k for k in kinds if k not in SUBSET_KINDS]
    if bad:
        ap.error(f"unknown subset kind(s) {bad}; choose from {SUBSET_KINDS}")
    if args.quick:
        kinds = [k for k in kinds if k in ("whole", "pairs")]
    methods = QUICK_METHODS if args.quick else METHODS
    if args.methods:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        bad = [m for m in methods if m not in METHODS]
        if bad:
            ap.error(f"unknown method(s) {bad}; choose from {METHODS}")
    sets = args.sets[:1] if args.quick else args.sets
    out = args.out
    out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    results = {"code": code_version(), "methods": methods, "labels": LABELS, "subset_kinds": kinds, "quick": args.quick,
               "num_threads": NUM_THREADS, "seed": SEED, "pycolmap": pycolmap.__version__,
               "first_octave": load_options().features.first_octave if args.first_octave is None else args.first_octave,
               "max_image_size": load_options().features.max_image_size if args.max_image_size is None
               else args.max_image_size,
               "sets": {}}
    overrides = {k: v for k, v in (("first_octave", args.first_octave), ("max_image_size", args.max_image_size))
                 if v is not None}
    for path in sets:
        s = ImageSet(path)
        logger.info("set %s: %d images", s.name, len(s.names))
        results["sets"][s.name] = evaluate_set(s, out, kinds, methods, args.quick, reuse=not args.no_reuse,
                                               feature_overrides=overrides)
        results["wall_time_s"] = round(time.perf_counter() - t0, 1)
        write_outputs(results, out, plots=False)  # partial results survive an interruption
    results["wall_time_s"] = round(time.perf_counter() - t0, 1)
    write_outputs(results, out, plots=not args.no_plots)
    if not args.keep_work:
        for name in results["sets"]:
            # keep the shared feature database (reused by the next run), drop the per-method copies
            for child in (out / "work" / name).iterdir():
                if child.name != "shared":
                    shutil.rmtree(child, ignore_errors=True)
    logger.info("done in %.1f s: %s", results["wall_time_s"], out / "results.md")
    return 0


def code_version() -> dict:
    """The commit evaluated and the pipeline files that differ from it (read-only git calls)."""
    import subprocess

    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=HERE.parent, capture_output=True, text=True,
                                  timeout=10).stdout.rstrip("\n")
        except (OSError, subprocess.SubprocessError):
            return ""
    return {"commit": git("rev-parse", "--short", "HEAD").strip(),
            "modified": [ln[3:] for ln in git("status", "--porcelain", "--", "colmap_hartley", "configs").splitlines()]}


def write_outputs(results: dict, out: Path, plots: bool) -> None:
    md = ["# colmap-hartley evaluation", "",
          f"pycolmap {results['pycolmap']}, {results['num_threads']} threads, seed {results['seed']}, "
          f"SIFT first_octave {results.get('first_octave')}, max_image_size {results.get('max_image_size')}; "
          f"code {results['code']['commit']}"
          + (f" + uncommitted changes in {', '.join(results['code']['modified'])}" if results['code']['modified']
             else "")
          + f"{', QUICK mode' if results['quick'] else ''}; total wall time {results.get('wall_time_s', 0):.0f} s.",
          "Focal errors are |f - f_gt| / f_gt; 'before' is what the method starts mapping from "
          "(COLMAP default: 1.2 max(w, h); VGC: the database after calibrate_view_graph; colmap-hartley: "
          "its focal_init, or 1.2 max(w, h) where it has none). Rotation / centre errors after a similarity "
          "alignment of the estimated to the true camera centres (>= 3 registered images). AUC: relative pose "
          "of every image pair, error = max(rotation, translation-direction angle), unregistered = failed. "
          "Registered / reprojection / points: the largest model. Subset rows pool all subsets of the kind.", ""]
    for name, sres in results["sets"].items():
        md.append(markdown_set(name, sres))
    (out / "results.md").write_text("\n".join(md) + "\n")
    (out / "results.json").write_text(json.dumps(_clean(results), indent=1))
    if plots:
        import eval_plots

        results["plots"] = eval_plots.make_plots(results, out)
        (out / "results.json").write_text(json.dumps(_clean(results), indent=1))


if __name__ == "__main__":
    sys.exit(main())
