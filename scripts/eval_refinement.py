#!/usr/bin/env python
"""How the robust F is refined, measured by the focal lengths Hartley's solver gets from it.

For every verified pair of each SET_DIR (images/ and gt.json with K, see
/work/shared/datasets/README.md) and for seeded synthetic pairs, F is estimated by OpenCV's
USAC_MAGSAC and then refined in several ways; the figure is the larger of the two relative focal
errors of Hartley's solver (principal points at the image centres, as the pipeline assumes), over
the pairs whose conditioning is at least --min-conditioning. Variants:

  magsac         MAGSAC's F, no refinement
  huber-0.5      Sampson least squares over the matches within 3 px, Huber loss at 0.5 px
                 (the refinement before Cauchy replaced it)
  cauchy-0.5     the same with a Cauchy loss at 0.5 px
  inliers-only   plain least squares on MAGSAC's inliers (within 1 px)
  default        `fundamental.estimate_fundamental` as the pipeline calls it (Cauchy at 2.385 sigma,
                 sigma from the MAD of the inliers' residuals)

Features: the pipeline's defaults for a whole set (`--features whole`) or for a folder of two or
three images (`--features few`: first octave -1, 16384 features), which is what a two-image run
uses. Prints, per set and variant, the median / 90th percentile of the error and how many pairs
are above 2 %.

Usage:
  python scripts/eval_refinement.py /work/shared/datasets/fountain_p11-s0.5{,-zoom} [--features few]
         [--synthetic 200] [--min-conditioning 0.02]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from colmap_hartley.colmap import database, features, matching  # noqa: E402
from colmap_hartley.options import load_options  # noqa: E402
from colmap_hartley.solver import fundamental, hartley, synthetic  # noqa: E402
from colmap_hartley.solver.fundamental import FundamentalOptions  # noqa: E402

VARIANTS = ("magsac", "huber-0.5", "cauchy-0.5", "inliers-only", "default")


def refined(x1: np.ndarray, x2: np.ndarray, seed: int = 0) -> dict[str, np.ndarray] | None:
    """F of every variant for one pair of matched pixel coordinates, or None if MAGSAC fails."""
    cv2.setRNGSeed(seed)
    est = fundamental.estimate_fundamental(x1, x2, FundamentalOptions(max_error=1.0), refine=False, seed=seed)
    if not est.ok:
        return None
    F0 = est.F
    r0 = np.abs(fundamental.sampson_distances(F0, x1, x2))

    def ls(band: float, loss: str, scale: float) -> np.ndarray:
        keep = r0 < band
        return fundamental.refine_fundamental(F0, x1[keep], x2[keep], loss=loss, f_scale=scale)[0]

    out = {"magsac": F0, "huber-0.5": ls(3.0, "huber", 0.5), "cauchy-0.5": ls(3.0, "cauchy", 0.5),
           "inliers-only": ls(1.0, "linear", 1.0)}
    default = fundamental.estimate_fundamental(x1, x2, FundamentalOptions(max_error=1.0), seed=seed)
    out["default"] = default.F if default.ok else F0
    return out


def focal_error(F, pp1, pp2, f1_true, f2_true, min_conditioning: float) -> float | None:
    """max relative focal error, inf when the solver fails, None when the pair is ill-conditioned."""
    r = hartley.focal_lengths(F, pp1, pp2)
    if r.conditioning < min_conditioning:
        return None
    if not r.ok:
        return np.inf
    return max(abs(r.f1 / f1_true - 1), abs(r.f2 / f2_true - 1))


def real_pairs(set_dir: Path, few: bool, work: Path):
    """(x1, x2, pp1, pp2, f1_true, f2_true) of every verified pair of a set."""
    gt = json.loads((set_dir / "gt.json").read_text())["images"]
    db = work / f"{set_dir.name}.db"
    # few: the settings of a two-image folder, for every image
    opts = load_options(overrides={"features": {"few_images": 10**6}} if few else None)
    features.extract(db, set_dir / "images", opts.features, num_threads=opts.num_threads,
                     lock_timeout=opts.lock_timeout)
    matching.match(db, opts.matching, num_threads=opts.num_threads, seed=opts.seed, lock_timeout=opts.lock_timeout)
    images = database.read_images(db)
    keypoints = database.read_keypoints(db, list(images))
    for pm in database.read_verified_pairs(db, min_inliers=30):
        if gt.get(pm.name1) is None or gt.get(pm.name2) is None:
            continue
        im1, im2 = images[pm.name1], images[pm.name2]
        yield (keypoints[pm.name1][pm.matches[:, 0]], keypoints[pm.name2][pm.matches[:, 1]],
               np.array([im1.width / 2, im1.height / 2]), np.array([im2.width / 2, im2.height / 2]),
               gt[pm.name1]["K"][0][0], gt[pm.name2]["K"][0][0])


def synthetic_pairs(n: int, near_line_fraction: float = 0.05):
    """Seeded pairs: 300 points, 0.5 px noise, 30 % uniform outliers and a few matches displaced
    1.5-6 px off their epipolar line (what real mismatches on repeated texture look like)."""
    for seed in range(n):
        rng = np.random.default_rng(seed)
        sc = synthetic.random_two_view(rng, n_points=300, noise_px=0.5, focal_range=(0.6, 3.0), pp_offset=0.0)
        x1, x2 = sc.x1.copy(), sc.x2.copy()
        w, h = sc.size2
        out = rng.choice(len(x1), int(0.3 * len(x1)), replace=False)
        x2[out] = rng.uniform([0, 0], [w, h], (len(out), 2))
        rest = np.setdiff1d(np.arange(len(x1)), out)
        near = rng.choice(rest, int(near_line_fraction * len(x1)), replace=False)
        lines = np.c_[x1[near], np.ones(len(near))] @ sc.F.T
        normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
        x2[near] += normal * rng.uniform(1.5, 6.0, (len(near), 1)) * rng.choice([-1, 1], (len(near), 1))
        yield x1, x2, sc.pp1, sc.pp2, sc.f1, sc.f2


def summarise(name: str, pairs, min_conditioning: float) -> None:
    errors = {v: [] for v in VARIANTS}
    for x1, x2, pp1, pp2, f1, f2 in pairs:
        Fs = refined(x1, x2)
        if Fs is None:
            continue
        e = {v: focal_error(Fs[v], pp1, pp2, f1, f2, min_conditioning) for v in VARIANTS}
        if e["magsac"] is None:  # ill-conditioned: judged on MAGSAC's F, the same pairs for all
            continue
        for v in VARIANTS:
            errors[v].append(np.inf if e[v] is None else e[v])
    n = len(errors["magsac"])
    print(f"\n{name}: {n} pairs with conditioning >= {min_conditioning}")
    print("| variant | median % | 90th pct % | pairs > 2 % |\n|---|---|---|---|")
    for v in VARIANTS:
        a = np.array(errors[v])
        if n:
            print(f"| {v} | {100 * np.median(a):.2f} | {100 * np.percentile(a, 90):.1f} | {(a > 0.02).sum()} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sets", nargs="*", type=Path)
    ap.add_argument("--features", choices=("whole", "few"), default="few")
    ap.add_argument("--synthetic", type=int, default=200, help="number of synthetic pairs (0: none)")
    ap.add_argument("--min-conditioning", type=float, default=0.02)
    args = ap.parse_args()
    from colmap_hartley.colmap.mapping import set_colmap_verbosity

    set_colmap_verbosity(False)
    if args.synthetic:
        summarise("synthetic", synthetic_pairs(args.synthetic), args.min_conditioning)
    with tempfile.TemporaryDirectory(prefix="eval_refinement_") as tmp:
        for s in args.sets:
            summarise(f"{s.name} ({args.features} features)", real_pairs(s, args.features == "few", Path(tmp)),
                      args.min_conditioning)


if __name__ == "__main__":
    main()
