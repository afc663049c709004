"""The calibration stage on one simulated collection, scored against its truth (match level).

`score_collection(seed)` draws the collection, runs what `init` runs between matching and the seed pair
(robust F of every pair, the lens, Hartley's focal lengths, camera sharing) with the default options, and
returns one JSON row: the spec, per image the truth and the claim, per pair its status and error, and the
outcome of each decision.
"""

from __future__ import annotations

import math
import os
import pickle
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from collection import Collection, Spec, draw_spec, make_collection

from colmap_hartley.calibrate import pairs as pairs_stage
from colmap_hartley.calibrate import stage as calibrate_stage
from colmap_hartley.options import InitOptions, load_options
from colmap_hartley.stages import image_inputs


def calibrate(col: Collection, options: InitOptions, cache: Path | None = None):
    """The stages between matching and the seed; with `cache`, the last focal fit's inputs are pickled
    there (`refit.py` reruns the fit and the decisions on them in seconds)."""
    snap = col.snapshot
    observed = pairs_stage.estimate_pairs(snap, options.fundamental, seed=options.seed)
    images_in = image_inputs(snap.images)
    if not observed:
        return None
    calls = []
    fit = calibrate_stage.focal_lengths_from_pairs

    def recording(pairs, images, opts, **kw):
        calls.append((pairs, images, kw))
        return fit(pairs, images, opts, **kw)

    calibrate_stage.focal_lengths_from_pairs = recording
    try:
        result = calibrate_stage.calibrate(snap, observed, images_in, options.calibration, options.fundamental,
                                           options.distortion, seed=options.seed)
    finally:
        calibrate_stage.focal_lengths_from_pairs = fit
    if cache is not None and calls:
        cache.mkdir(parents=True, exist_ok=True)
        with open(cache / f"{col.spec.seed}.pkl", "wb") as fh:
            pickle.dump({"spec": col.spec, "truth": col.images, "call": calls[-1], "lenses": result.lenses}, fh)
    return result


def _fin(v):
    return None if v is None or not math.isfinite(v) else float(v)


def _same_camera_key(t) -> tuple:
    """Images are one camera in truth when their camera, size and crop are the same (the same K and lens)."""
    return (t.camera, t.width, t.height, t.cropped, t.resized, round(t.focal, 6), round(t.pp[0], 3))


def _image_rows(col: Collection, result) -> dict:
    rows = {}
    calib = result.calibration if result is not None else None
    group_of = {n: g for g, members in enumerate(calib.groups) for n in members} if calib else {}
    for name, t in col.images.items():
        row = {"true_focal": t.focal, "true_k1": t.k1, "cropped": t.cropped, "resized": t.resized,
               "width": t.width, "height": t.height, "camera": t.camera}
        if calib is not None and name in calib.images:
            f = calib.images[name]
            lens = result.lenses.get(name)
            row.update(focal=_fin(f.focal), sigma=_fin(f.sigma), sigma_noise=_fin(f.sigma_noise),
                       status=f.status.value, pairs=f.num_pairs, group=group_of.get(name),
                       k1=None if lens is None else _fin(lens.k1),
                       k1_sigma=None if lens is None else _fin(lens.k1_sigma),
                       k1_status=None if lens is None else lens.status.value,
                       log_error=None if f.focal is None else math.log(f.focal / t.focal))
        else:
            row.update(focal=None, sigma=None, status="no pair", pairs=0, group=None, log_error=None)
        rows[name] = row
    return rows


def _pair_rows(col: Collection, result) -> list[dict]:
    if result is None:
        return []
    out = []
    for e in result.calibration.pairs:
        a, b = col.images[e.name1], col.images[e.name2]
        out.append({"image1": e.name1, "image2": e.name2, "status": e.status.value, "inliers": e.num_inliers,
                    "conditioning": _fin(e.conditioning), "sigma1": _fin(e.sigma1), "sigma2": _fin(e.sigma2),
                    "err1": _fin(math.log(e.f1 / a.focal)) if e.f1 > 0 else None,
                    "err2": _fin(math.log(e.f2 / b.focal)) if e.f2 > 0 else None})
    return out


def _sharing(col: Collection, images: dict) -> dict:
    """Counts over pairs of images of one size: merged or not, against one camera in truth or not."""
    names = sorted(images)
    counts = {"same_merged": 0, "same_apart": 0, "diff_merged": 0, "diff_apart": 0}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ta, tb = col.images[a], col.images[b]
            if (ta.width, ta.height) != (tb.width, tb.height):
                continue
            ga, gb = images[a].get("group"), images[b].get("group")
            merged = ga is not None and ga == gb
            same = _same_camera_key(ta) == _same_camera_key(tb)
            counts[f"{'same' if same else 'diff'}_{'merged' if merged else 'apart'}"] += 1
    return counts


def score_collection(seed: int, stratum: str | None = None, options: InitOptions | None = None,
                     spec: Spec | None = None) -> dict:
    """One bench row for the collection of `seed` (see the module docstring); `spec` instead of the
    drawn one (the tests' small cases with known answers)."""
    spec = spec or draw_spec(seed, stratum)
    t0 = time.perf_counter()
    col = make_collection(spec)
    t1 = time.perf_counter()
    options = options or load_options(None, {"export": {"render": False}})
    try:
        cache = os.environ.get("BENCH_CACHE")
        result = calibrate(col, options, Path(cache) if cache else None)
        error = None
    except Exception as exc:  # a crash is a finding of the bench, recorded with its row
        result, error = None, f"{type(exc).__name__}: {exc}"
    images = _image_rows(col, result)
    return {"seed": seed, "level": "matches", "spec": asdict(spec), "num_pairs": col.num_pairs,
            "images": images, "pairs": _pair_rows(col, result), "sharing": _sharing(col, images),
            "error": error, "seconds": {"draw": round(t1 - t0, 3), "calibrate": round(time.perf_counter() - t1, 3)},
            "median_keypoints": float(np.median([len(k) for k in col.snapshot.keypoints.values()]))}
