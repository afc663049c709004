"""Figures of scripts/evaluate.py (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLORS = {
    "hartley_inc": "#d62728", "hartley_global": "#ff7f0e", "colmap_default": "#1f77b4",
    "vgc_inc": "#2ca02c", "vgc_global": "#17becf", "oracle": "#7f7f7f",
}


def focal_plot(setname: str, sres: dict, labels: dict, path: Path) -> bool:
    """Signed focal error per image, before mapping (left) and after (right), per method."""
    runs = sres["kinds"].get("whole", {}).get("runs")
    if not runs or not sres["has_focal"]:
        return False
    methods = [m for m in runs if m != "oracle"] + (["oracle"] if "oracle" in runs else [])
    names = sorted(next(iter(runs.values()))[0]["images"])
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), sharex=True)
    width = 0.8 / max(1, len(methods))
    for k, m in enumerate(methods):
        im = runs[m][0]["images"]
        for ax, key in zip(axes, ("focal_before_err_pct", "focal_after_err_pct")):
            y = np.array([np.nan if im[n][key] is None else im[n][key] for n in names], float)
            ax.bar(x - 0.4 + width * (k + 0.5), np.nan_to_num(y), width, color=COLORS.get(m),
                   label=labels.get(m, m))
            missing = np.isnan(y)
            ax.plot(x[missing] - 0.4 + width * (k + 0.5), np.zeros(missing.sum()), "x", color=COLORS.get(m), ms=5)
    for ax, title in zip(axes, ("before mapping (the start)", "after mapping (x: not registered)")):
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"{setname}: focal error {title}", fontsize=10)
        ax.set_xticks(x, [n.rsplit(".", 1)[0][-6:] for n in names], rotation=60, fontsize=7)
        ax.set_ylabel("(f - f_true) / f_true  [%]")
        ax.grid(axis="y", alpha=0.3)
    lim = np.nanmax([abs(v["focal_after_err_pct"] or 0) for m in methods for v in runs[m][0]["images"].values()] + [1])
    axes[1].set_ylim(-max(1.0, 1.3 * lim), max(1.0, 1.3 * lim))
    handles, labs = axes[0].get_legend_handles_labels()
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.legend(handles, labs, fontsize=8, ncol=len(methods), loc="lower center", frameon=False)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def pose_cdf_plot(setname: str, kind: str, kres: dict, labels: dict, path: Path, max_deg: float = 90.0) -> bool:
    """Cumulative fraction of image pairs whose relative-pose error is below x (failed pairs never)."""
    aggs = kres["aggregate"]
    if not any("pair_errors_deg" in a for a in aggs.values()):
        return False
    fig, ax = plt.subplots(figsize=(6.4, 5.4))
    xs = np.logspace(-2, np.log10(max_deg), 400)  # log axis: errors span 0.05 deg to failures
    for m, a in aggs.items():
        e = np.array([np.inf if v is None else v for v in a.get("pair_errors_deg", [])], float)
        if e.size == 0:
            continue
        y = [(e <= x).mean() for x in xs]
        auc = a["auc"]
        ax.plot(xs, y, color=COLORS.get(m), lw=2 if m.startswith("hartley") else 1.3,
                ls="--" if m == "oracle" else "-",
                label=f"{labels.get(m, m)} (AUC@10 {100 * (auc['@10'] or 0):.0f})")
    n = len(next(iter(aggs.values())).get("pair_errors_deg", []))
    ax.set_xlabel("relative pose error: max(rotation, translation angle) [deg]")
    ax.set_ylabel("fraction of image pairs")
    ax.set_title(f"{setname}, {kind}: {n} pairs", fontsize=10)
    ax.set_xscale("log")
    ax.set_xlim(xs[0], max_deg)
    for t in (5, 10, 20):
        ax.axvline(t, color="k", lw=0.5, ls=":")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def sigma_plot(results: dict, path: Path, method: str = "hartley_inc") -> bool:
    """Reported focal sigma against the actual error before mapping, every image of every set with a
    focal_init ("ok" filled, others open); the line err = 2 sigma."""
    pts = []
    for setname, sres in results["sets"].items():
        for run in sres["kinds"].get("whole", {}).get("runs", {}).get(method, []):
            for v in run["images"].values():
                if v.get("focal_sigma") and v["focal_before_err_pct"] is not None and v["focal_gt"]:
                    pts.append((setname, v["focal_sigma"], abs(np.log1p(v["focal_before_err_pct"] / 100)),
                                v.get("focal_ok", False)))
    if not pts:
        return False
    fig, ax = plt.subplots(figsize=(6.8, 5.6))
    sets = sorted({p[0] for p in pts})
    cmap = plt.get_cmap("tab20")
    for k, name in enumerate(sets):
        for ok in (True, False):
            sel = [p for p in pts if p[0] == name and p[3] == ok]
            if sel:
                ax.scatter([100 * p[1] for p in sel], [100 * max(p[2], 1e-4) for p in sel], s=22,
                           facecolors=cmap(k) if ok else "none", edgecolors=cmap(k),
                           label=name if ok or not any(p[3] for p in pts if p[0] == name) else None)
    lim = np.array([0.1, 1e5])
    ax.plot(lim, 2 * lim, "k--", lw=0.8, label="error = 2 sigma")
    ax.axvline(10, color="0.6", lw=0.6)
    ax.axhline(10, color="0.6", lw=0.6)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(0.1, max(1000, 2 * max(100 * p[1] for p in pts)))
    ax.set_ylim(0.01, 200)
    ax.set_xlabel("reported focal_sigma [%]  (filled: status ok; open: weak / shared)")
    ax.set_ylabel("actual |log(focal_init / f_true)| [%]")
    ax.set_title("Does the sigma mean what it says? (below the dashed line: within 2 sigma)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=6, loc="upper left", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def make_plots(results: dict, out: Path) -> list[str]:
    paths = []
    labels = results["labels"]
    if sigma_plot(results, out / "sigma_coverage.png"):
        paths.append(str(out / "sigma_coverage.png"))
    for setname, sres in results["sets"].items():
        p = out / f"focal_{setname}.png"
        if focal_plot(setname, sres, labels, p):
            paths.append(str(p))
        for kind, kres in sres["kinds"].items():
            p = out / f"pose_cdf_{setname}_{kind}.png"
            if pose_cdf_plot(setname, kind, kres, labels, p):
                paths.append(str(p))
    return paths
