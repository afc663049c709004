#!/usr/bin/env python
"""Benchmark of the focal-length solvers: throughput (F/s on one core) and accuracy against pixel noise.

(a) Throughput: `hartley.focal_lengths` called in a Python loop, `hartley.focal_lengths_batch` on
    N = 1e5 .. 1e6 fundamental matrices, `bougnoux.bougnoux_batch`, and PoseLib's
    `focals_from_fundamental` (Bougnoux, C++, one call per F from Python), measured in the same run.
    PoseLib 2.0.5 takes the principal points itself (its formula uses p = (pp, 1)) and the same
    convention x2^T F x1 = 0, so F is passed as it is.
(b) Accuracy: random oblique pairs (synthetic.random_two_view, "general"), 200 correspondences, Gaussian
    noise 0 .. 2 px, F from the normalised 8-point algorithm (no outliers) and from the robust estimator
    (fundamental.estimate_fundamental, MAGSAC + refinement, 30 % outliers); focal lengths from Hartley's
    solver, Bougnoux's formula and PoseLib's iterative `focals_from_fundamental_iterative` (Kocur et al.
    2024) started from COLMAP's default prior 1.2 * max(width, height) in pixels. Median relative error
    and failure rate, as markdown tables and a PNG plot in --out.

One thread, pinned to one core. Usage: python scripts/bench_solver.py [--out out/bench] [--trials 200]
"""

from __future__ import annotations

import os

# One thread for every BLAS / OpenMP pool: set before numpy is imported.
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import ctypes  # noqa: E402
import glob  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from colmap_hartley.solver.bougnoux import bougnoux_batch  # noqa: E402
from colmap_hartley.solver.fundamental import FundamentalOptions, estimate_fundamental  # noqa: E402
from colmap_hartley.solver.hartley import focal_lengths, focal_lengths_batch  # noqa: E402
from colmap_hartley.solver.pose import fundamental_8point  # noqa: E402
from colmap_hartley.solver.synthetic import random_two_view  # noqa: E402

NOISE_LEVELS = (0.0, 0.1, 0.5, 1.0, 2.0)
METHODS = ("Hartley", "Bougnoux", "PoseLib iterative")


# ------------------------------------------------------------------------------------------ environment


def openblas_core() -> str:
    """The kernel the loaded OpenBLAS runs (numpy's bundled scipy-openblas), or '?'."""
    libs = glob.glob(os.path.join(os.path.dirname(np.__file__), "..", "numpy.libs", "*openblas*"))
    for lib in libs:
        try:
            so = ctypes.CDLL(lib)
        except OSError:
            continue
        for name in ("scipy_openblas_get_corename64_", "openblas_get_corename64_", "openblas_get_corename"):
            fn = getattr(so, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return fn().decode()
    return "?"


def environment_lines() -> list[str]:
    lines = []
    for v in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        lines.append(f"- {v}: {os.environ.get(v, '(not set)')}")
    lines.append(f"- OpenBLAS kernel in use: {openblas_core()}")
    lines.append(f"- numpy {np.__version__}, threads pinned to 1, CPU affinity {sorted(os.sched_getaffinity(0))}")
    return lines


# ------------------------------------------------------------------------------------------ throughput


def random_fundamentals(rng: np.random.Generator, n: int):
    """n random exact F (x2^T F x1 = 0, pixels) with their focal lengths and principal points."""
    w = rng.choice([640.0, 1024.0, 1920.0, 4000.0], size=(n, 2))
    f = np.exp(rng.uniform(np.log(0.4), np.log(4.0), size=(n, 2))) * w
    pp = np.stack([w / 2, 0.375 * w], axis=2) + rng.uniform(-0.05, 0.05, (n, 2, 2)) * w[:, :, None]
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    a, b, c, d = q.T
    R = np.stack([
        np.stack([a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)], 1),
        np.stack([2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)], 1),
        np.stack([2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d], 1),
    ], 1)
    t = rng.normal(size=(n, 3))
    tx = np.zeros((n, 3, 3))
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    tx -= np.swapaxes(tx, 1, 2)

    def kinv(fi, ppi):
        K = np.zeros((n, 3, 3))
        K[:, 0, 0] = K[:, 1, 1] = 1 / fi
        K[:, :2, 2] = -ppi / fi[:, None]
        K[:, 2, 2] = 1
        return K

    F = np.swapaxes(kinv(f[:, 1], pp[:, 1]), 1, 2) @ tx @ R @ kinv(f[:, 0], pp[:, 0])
    return F, f, pp[:, 0], pp[:, 1]


def best_time(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def throughput(seed: int, sizes: list[int]) -> list[str]:
    import poselib

    rng = np.random.default_rng(seed)
    nmax = max(sizes)
    n_loop, n_pl = 3000, 30000  # calls timed in the Python loops
    F, f, pp1, pp2 = random_fundamentals(rng, max(nmax, n_pl))
    rows = []  # (name, N, seconds, F/s, max rel err, ok fraction)

    def check(f1, f2, n):
        ok = np.isfinite(f1) & np.isfinite(f2)
        err = np.maximum(np.abs(f1[ok] / f[:n, 0][ok] - 1), np.abs(f2[ok] / f[:n, 1][ok] - 1))
        return (float(err.max()) if ok.any() else np.nan), float(ok.mean())

    out = np.empty((n_loop, 2))

    def loop_hartley():
        for i in range(n_loop):
            r = focal_lengths(F[i], pp1[i], pp2[i])
            out[i] = r.f1, r.f2

    s = best_time(loop_hartley, 3)
    rows.append(("hartley.focal_lengths, Python loop", n_loop, s, *check(out[:, 0], out[:, 1], n_loop)))

    def loop_poselib():
        for i in range(n_pl):
            c1, c2 = poselib.focals_from_fundamental(F[i], pp1[i], pp2[i])
            out_pl[i] = c1.focal(), c2.focal()

    out_pl = np.empty((n_pl, 2))
    s = best_time(loop_poselib, 3)
    rows.append(("poselib.focals_from_fundamental, Python loop", n_pl, s, *check(out_pl[:, 0], out_pl[:, 1], n_pl)))

    for n in sizes:
        for refine in (True, False):
            res = {}

            def run_batch(res=res, n=n, refine=refine):
                res["r"] = focal_lengths_batch(F[:n], pp1[:n], pp2[:n], refine=refine)

            s = best_time(run_batch, 3 if n <= 300_000 else 2)
            f1, f2, status, _ = res["r"]
            label = "with the refinement pass on Q'" if refine else "one pass (refine=False)"
            rows.append((f"hartley.focal_lengths_batch {label}, N={n:.0e}", n, s, *check(f1, f2, n)))
    for n in sorted({sizes[0], nmax}):
        for rank2 in (False, True):
            res = {}

            def run_b(res=res, n=n, rank2=rank2):
                res["r"] = bougnoux_batch(F[:n], pp1[:n], pp2[:n], enforce_rank2=rank2)

            s = best_time(run_b, 2)
            label = "with rank-2 SVD" if rank2 else "no SVD"
            rows.append((f"bougnoux_batch ({label}), N={n:.0e}", n, s, *check(*res["r"], n)))

    ref = rows[1][1] / rows[1][2]  # PoseLib per-call F/s
    lines = [
        "| solver | N | time (s) | F/s | x PoseLib per call | max rel. focal error | finite |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, n, s, err, okf in rows:
        lines.append(f"| {name} | {n} | {s:.3f} | {n / s:,.0f} | {n / s / ref:.2f} | {err:.1e} | {100 * okf:.1f} % |")
    return lines


# ------------------------------------------------------------------------------------------ accuracy


def refinement_pass(seed: int, n: int = 20_000) -> list[str]:
    """What the refinement pass on Q' (end of section 3.2) buys: relative focal error of both passes
    on exact F, by conditioning, general pairs and pairs whose optical axes nearly meet (camera 2 of
    an "axes_intersect" pair turned by 1e-4 to 1e-1 rad). The paper: the revision "is necessary only
    because of numerical round-off error and is not strictly necessary"."""
    from colmap_hartley.solver import synthetic

    rng = np.random.default_rng(seed)
    rows = []
    for kind in ("general", "near-degenerate"):
        F, pp1, pp2, f1t, f2t = [], [], [], [], []
        for _ in range(n):
            sc = random_two_view(rng, kind="general" if kind == "general" else "axes_intersect", n_points=8)
            R = sc.R if kind == "general" else synthetic.rotation_about(rng.normal(size=3),
                                                                        10 ** rng.uniform(-4, -1)) @ sc.R
            F.append(synthetic.fundamental_from_pose(sc.K1, sc.K2, R, sc.t))
            pp1.append(sc.pp1), pp2.append(sc.pp2), f1t.append(sc.f1), f2t.append(sc.f2)
        F, pp1, pp2, f1t, f2t = map(np.array, (F, pp1, pp2, f1t, f2t))
        for refine in (False, True):
            f1, f2, status, cond = focal_lengths_batch(F, pp1, pp2, refine=refine)
            err = np.maximum(np.abs(f1 / f1t - 1), np.abs(f2 / f2t - 1))
            for lo, hi in ((0, 1e-4), (1e-4, 1e-2), (1e-2, 1.0)):
                m = (status == 0) & (cond >= lo) & (cond < hi)
                if m.any():
                    rows.append(f"| {kind} | {'with' if refine else 'without'} | [{lo:g}, {hi:g}) | {m.sum()} | "
                                f"{np.median(err[m]):.1e} | {np.percentile(err[m], 99):.1e} | {err[m].max():.1e} |")
    return ["", "Refinement pass on Q' (noise-free F, relative focal error):", "",
            "| pairs | refinement pass | conditioning | n | median | 99th pct | max |",
            "| --- | --- | --- | --- | --- | --- | --- |", *rows]


def _poselib_iterative(F, scene):
    import poselib

    cams = []
    for size, pp in ((scene.size1, scene.pp1), (scene.size2, scene.pp2)):
        cams.append({"model": "SIMPLE_PINHOLE", "width": int(size[0]), "height": int(size[1]),
                     "params": [1.2 * max(size), float(pp[0]), float(pp[1])]})
    c1, c2, _ = poselib.focals_from_fundamental_iterative(F, cams[0], cams[1])
    return c1.focal(), c2.focal()


def accuracy(seed: int, trials: int, n_points: int, outlier_ratio: float):
    """errors[source][method][noise] -> list of per-camera relative errors (NaN = failure)."""
    results = {src: {m: {s: [] for s in NOISE_LEVELS} for m in METHODS} for src in ("8-point", "robust")}
    for k, sigma in enumerate(NOISE_LEVELS):
        rng = np.random.default_rng([seed, k])
        for trial in range(trials):
            scene = random_two_view(rng, kind="general", n_points=n_points, noise_px=sigma)
            n_out = int(round(n_points * outlier_ratio / (1 - outlier_ratio)))
            x1 = np.r_[scene.x1, rng.uniform(0, 1, (n_out, 2)) * scene.size1]
            x2 = np.r_[scene.x2, rng.uniform(0, 1, (n_out, 2)) * scene.size2]
            Fs = {"8-point": fundamental_8point(scene.x1, scene.x2)}
            est = estimate_fundamental(x1, x2, FundamentalOptions(max_error=max(1.0, 2 * sigma)), seed=trial)
            Fs["robust"] = est.F if est.ok else None
            truth = np.array([scene.f1, scene.f2])
            for src, F in Fs.items():
                for m in METHODS:
                    if F is None:
                        got = np.array([np.nan, np.nan])
                    elif m == "Hartley":
                        r = focal_lengths(F, scene.pp1, scene.pp2)
                        got = np.array([r.f1, r.f2]) if r.ok else np.array([np.nan, np.nan])
                    elif m == "Bougnoux":
                        got = np.array(bougnoux_batch(F[None], scene.pp1, scene.pp2)).ravel()
                    else:
                        got = np.array(_poselib_iterative(F, scene))
                        got = np.where(got > 0, got, np.nan)
                    results[src][m][sigma].extend(np.abs(got / truth - 1))
    return results


def accuracy_tables(results, trials, n_points, outlier_ratio) -> list[str]:
    lines = []
    for src, title in (("8-point", f"F from the normalised 8-point algorithm, {n_points} correspondences, no outliers"),
                       ("robust", f"F from estimate_fundamental (MAGSAC + refinement), {n_points} inliers + "
                                  f"{100 * outlier_ratio:.0f} % outliers")):
        lines += [f"### {title} ({trials} pairs per noise level)", "",
                  "| noise (px) | " + " | ".join(f"{m}: median err | {m}: failures" for m in METHODS) + " |",
                  "| ---: |" + " ---: | ---: |" * len(METHODS)]
        for s in NOISE_LEVELS:
            cells = []
            for m in METHODS:
                e = np.array(results[src][m][s])
                fail = np.isnan(e)
                med = np.median(e[~fail]) if (~fail).any() else np.nan
                cells += [f"{100 * med:.2g} %" if med >= 1e-6 else f"{med:.1e}", f"{100 * fail.mean():.1f} %"]
            lines.append(f"| {s:g} | " + " | ".join(cells) + " |")
        lines.append("")
    lines.append("Errors are |f / f_true - 1| per camera, median over the cameras with a real focal length; a "
                 "failure is no real focal length (NaN, status not ok, or f <= 0).")
    return lines


def plot(results, path: Path, n_points: int, outlier_ratio: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True, constrained_layout=True)
    x = np.arange(len(NOISE_LEVELS))
    style = {"Hartley": ("o-", "C0"), "Bougnoux": ("x--", "C1"), "PoseLib iterative": ("s-", "C2")}
    labels = {"Hartley": "Hartley", "Bougnoux": "Bougnoux (coincides with Hartley)",
              "PoseLib iterative": "PoseLib iterative (prior 1.2 max(w, h))"}
    titles = {"8-point": f"8-point F, {n_points} matches, no outliers",
              "robust": f"robust F (MAGSAC + refine), {100 * outlier_ratio:.0f} % outliers"}
    for j, src in enumerate(("8-point", "robust")):
        for m in METHODS:
            med, fail = [], []
            for s in NOISE_LEVELS:
                e = np.array(results[src][m][s])
                ok = ~np.isnan(e)
                med.append(np.median(e[ok]) * 100 if ok.any() else np.nan)
                fail.append(100 * (~ok).mean())
            mk, col = style[m]
            axes[0, j].plot(x, np.maximum(med, 1e-12), mk, color=col, label=labels[m], ms=7, lw=2)
            axes[1, j].plot(x, fail, mk, color=col, label=labels[m], ms=7, lw=2)
        axes[0, j].set_yscale("log")
        axes[0, j].set_title(titles[src], fontsize=12)
        axes[0, j].set_ylabel("median focal error (%)", fontsize=11)
        axes[1, j].set_ylabel("failures (%)", fontsize=11)
        axes[1, j].set_xlabel("pixel noise sigma (px)", fontsize=11)
        axes[1, j].set_xticks(x, [f"{s:g}" for s in NOISE_LEVELS])
        for ax in axes[:, j]:
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=10)
    fig.suptitle("Focal length from F: Hartley 1992 vs Bougnoux vs PoseLib iterative (prior 1.2 max(w, h))",
                 fontsize=13)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/bench", help="output folder for the PNG and the markdown report")
    ap.add_argument("--trials", type=int, default=200, help="pairs per noise level (default 200)")
    ap.add_argument("--points", type=int, default=200, help="correspondences per pair (default 200)")
    ap.add_argument("--outliers", type=float, default=0.3, help="outlier fraction for the robust F (default 0.3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 300_000, 1_000_000],
                    help="batch sizes for the throughput (default 1e5 3e5 1e6)")
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--skip-throughput", action="store_true")
    args = ap.parse_args(argv)
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    except (AttributeError, OSError):
        pass
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# Focal solver benchmark", "", *environment_lines(), ""]
    print("\n".join(lines), flush=True)
    if not args.skip_throughput:
        t = ["## (a) Throughput, one core", "", *throughput(args.seed, sorted(args.sizes)),
             *refinement_pass(args.seed), ""]
        print("\n".join(t), flush=True)
        lines += t
    if not args.skip_accuracy:
        t0 = time.perf_counter()
        res = accuracy(args.seed, args.trials, args.points, args.outliers)
        png = out / "focal_accuracy.png"
        plot(res, png, args.points, args.outliers)
        t = ["## (b) Focal accuracy against pixel noise", "",
             *accuracy_tables(res, args.trials, args.points, args.outliers), "",
             f"Plot: {png} ({time.perf_counter() - t0:.0f} s)", ""]
        print("\n".join(t), flush=True)
        lines += t
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
