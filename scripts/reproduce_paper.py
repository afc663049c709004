#!/usr/bin/env python
"""Hartley (ECCV 1992), section 4, the synthetic experiment: 25 matched points, two oblique cameras with
equal magnifications 1003, principal points known.

The paper reports magnifications of 1003.52 and 1003.71 and 3D points matching the truth "to within one
part in 10^4"; it does not say how much noise its synthetic points carried. Here:

(a) noise-free: the recovered focal lengths and the relative 3D error after fixing the scale (the
    algorithm is exact algebra: we expect round-off, ~1e-12);
(b) Gaussian pixel noise (0.1 px by default) over many seeded trials: median / mean / 90th percentile of
    the focal error and of the 3D error, as a markdown table.

Usage: python scripts/reproduce_paper.py [--trials 1000] [--seed 0] [--noise 0.1 ...]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from colmap_hartley.solver.pose import uncalibrated_relative_pose
from colmap_hartley.solver.synthetic import paper_scene

F_TRUE = 1003.0


def structure_error(X_est: np.ndarray, X_true: np.ndarray) -> tuple[float, float]:
    """Relative 3D error after fixing the (unobservable) scale by least squares.

    Returns (max over points of |s X_i - X_i*| / |X_i*|, RMS of |s X - X*| over RMS of |X*|).
    """
    s = float(np.sum(X_est * X_true) / np.sum(X_est * X_est))
    d = np.linalg.norm(s * X_est - X_true, axis=1)
    per_point = d / np.linalg.norm(X_true, axis=1)
    return float(per_point.max()), float(np.sqrt(np.mean(d**2) / np.mean(np.sum(X_true**2, axis=1))))


def one_trial(rng: np.random.Generator, noise_px: float):
    scene = paper_scene(rng, noise_px=noise_px)
    res = uncalibrated_relative_pose(scene.x1, scene.x2, scene.pp1, scene.pp2)
    if not res.ok:
        return scene, res, None
    return scene, res, structure_error(res.points3D, scene.points3D)


def noise_free(seed: int) -> list[str]:
    rng = np.random.default_rng(seed)
    scene, res, err = one_trial(rng, 0.0)
    lines = ["## (a) Noise-free (25 points, f1 = f2 = 1003, principal point known)", ""]
    if err is None:
        lines.append(f"FAILED: status {res.status!r}")
        return lines
    # Angles from chord lengths (arccos of a trace loses half the digits near 0).
    rot_err = np.degrees(2 * np.arcsin(min(1.0, np.linalg.norm(res.R - scene.R) / (2 * np.sqrt(2)))))
    t_err = np.degrees(2 * np.arcsin(min(1.0, np.linalg.norm(res.t - scene.t) / 2)))
    lines += [
        "| quantity | paper (1992) | here |",
        "| --- | --- | --- |",
        f"| f1 | 1003.52 | {res.f1:.9f} (rel. error {abs(res.f1 / F_TRUE - 1):.1e}) |",
        f"| f2 | 1003.71 | {res.f2:.9f} (rel. error {abs(res.f2 / F_TRUE - 1):.1e}) |",
        f"| 3D points, max relative error | < 1e-4 | {err[0]:.1e} |",
        f"| 3D points, RMS relative error | | {err[1]:.1e} |",
        f"| rotation error | | {rot_err:.1e} deg |",
        f"| translation direction error | | {t_err:.1e} deg |",
        f"| conditioning | | {res.conditioning:.3f} |",
    ]
    return lines


def noisy(seed: int, trials: int, noise_levels: list[float]) -> list[str]:
    lines = [
        f"## (b) Gaussian noise, {trials} trials per level (seed {seed})",
        "",
        "Focal error: |f / 1003 - 1| over both cameras; 3D error: per trial the max over the 25 points of",
        "|s X - X*| / |X*| after fixing the scale s. Failures (no real focal) are counted, not averaged.",
        "",
        "| noise (px) | failures | focal err median | mean | 90th pct | 3D err median | mean | 90th pct |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for k, sigma in enumerate(noise_levels):
        rng = np.random.default_rng([seed, k])
        ferr, xerr, fails = [], [], 0
        for _ in range(trials):
            _, res, err = one_trial(rng, sigma)
            if err is None:
                fails += 1
                continue
            ferr += [abs(res.f1 / F_TRUE - 1), abs(res.f2 / F_TRUE - 1)]
            xerr.append(err[0])
        ferr, xerr = np.array(ferr), np.array(xerr)
        if len(xerr) == 0:
            lines.append(f"| {sigma:g} | {fails}/{trials} | | | | | | |")
            continue

        def pct(a):
            return f"{100 * np.median(a):.3f} % | {100 * np.mean(a):.3f} % | {100 * np.percentile(a, 90):.3f} %"

        lines.append(f"| {sigma:g} | {fails}/{trials} | {pct(ferr)} | {pct(xerr)} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=1000, help="trials per noise level (default 1000)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the scenes and the noise (default 0)")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.1, 0.5, 1.0],
                    help="noise levels in pixels (default: 0.1, the required one, then 0.5 and 1)")
    args = ap.parse_args(argv)
    if args.trials < 1:
        ap.error("--trials must be at least 1")
    t0 = time.perf_counter()
    lines = ["# Hartley 1992, section 4: synthetic experiment", ""]
    lines += noise_free(args.seed) + [""] + noisy(args.seed, args.trials, args.noise)
    lines += ["", f"({time.perf_counter() - t0:.1f} s)"]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
