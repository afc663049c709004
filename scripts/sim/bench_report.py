"""Tables and plots of bench results: claims, coverage and sharpness of the sigmas, decision error rates."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

BAD = math.log(1.1)  # an "ok" claim more than 10 % off


def _claims(rows: list[dict], key: str = "focal", sigma: str = "sigma", status: str | None = "status") -> list:
    """(stratum, |log error|, sigma) of every claim: status "ok" (or any finite sigma when status is None)."""
    out = []
    for r in rows:
        for im in r["images"].values():
            f, s = im.get(key), im.get(sigma)
            if f is None or s is None or not s > 0:
                continue
            if status is not None and im.get(status) != "ok":
                continue
            out.append((r["spec"]["stratum"], abs(math.log(f / im["true_focal"])), s))
    return out


def claim_table(rows: list[dict], key="focal", sigma="sigma", status="status") -> list[dict]:
    """Per stratum and overall: images, claims, coverage at 2 sigma, share more than 10 % off, median
    |error| / sigma, median |error|."""
    claims = _claims(rows, key, sigma, status)
    images = defaultdict(int)
    collections = defaultdict(int)
    for r in rows:
        images[r["spec"]["stratum"]] += len(r["images"])
        collections[r["spec"]["stratum"]] += 1
    table = []
    for stratum in sorted(images) + ["all"]:
        c = [x for x in claims if stratum == "all" or x[0] == stratum]
        n_img = sum(images.values()) if stratum == "all" else images[stratum]
        n_col = sum(collections.values()) if stratum == "all" else collections[stratum]
        e = np.array([x[1] for x in c])
        s = np.array([x[2] for x in c])
        table.append({"stratum": stratum, "collections": n_col, "images": n_img, "claims": len(c),
                      "claims_per_image": len(c) / max(n_img, 1),
                      "coverage_2sigma": float(np.mean(e <= 2 * s)) if len(c) else None,
                      "off_10pct": float(np.mean(e > BAD)) if len(c) else None,
                      "median_err_over_sigma": float(np.median(e / s)) if len(c) else None,
                      "median_err": float(np.median(e)) if len(c) else None,
                      "median_sigma": float(np.median(s)) if len(c) else None})
    return table


def _camera_key(im: dict) -> tuple:
    """One camera in truth: the same physical camera, size, crop, resize and focal (run_matches' key)."""
    return (im["camera"], im["width"], im["height"], im["cropped"], im["resized"], round(im["true_focal"], 6))


def sharing_table(rows: list[dict], spread: float = 0.02) -> list[dict]:
    """Camera sharing over pairs of images of one size. What sharing decides is one focal: a merge is
    false when the two true focal lengths are more than `spread` apart (the option share_max_spread);
    one camera in truth (the same body, size, crop and focal) kept apart is a missed merge. A merge on
    evidence joins images with a focal of their own ("ok" or "weak"); the fallback "one camera assumed"
    for images no pair identifies (a pooled focal, or bundle adjustment decides) is counted apart, and so
    are merges of one focal through different lenses (true k1 more than 0.02 apart: one k1 for both)."""
    acc = defaultdict(lambda: defaultdict(int))
    for r in rows:
        items = [im for _, im in sorted(r["images"].items())]
        for i, ia in enumerate(items):
            for ib in items[i + 1:]:
                if (ia["width"], ia["height"]) != (ib["width"], ib["height"]):
                    continue
                far = abs(math.log(ia["true_focal"] / ib["true_focal"])) > spread
                merged = ia.get("group") is not None and ia.get("group") == ib.get("group")
                evidence = all(str(im.get("status")).split(":")[0] in ("ok", "weak") for im in (ia, ib))
                for k in (r["spec"]["stratum"], "all"):
                    a = acc[k]
                    a["far"] += far
                    a["far_merged"] += far and merged and evidence
                    a["far_assumed"] += far and merged and not evidence
                    a["lens_merged"] += merged and not far and abs(ia["true_k1"] - ib["true_k1"]) > 0.02
                    if _camera_key(ia) == _camera_key(ib):
                        a["same"] += 1
                        a["same_apart"] += not merged
    out = []
    for stratum in sorted(k for k in acc if k != "all") + ["all"]:
        a = acc[stratum]
        out.append({"stratum": stratum, "pairs_focal_apart": a["far"],
                    "false_merge_rate": a["far_merged"] / a["far"] if a["far"] else None,
                    "assumed_one_camera_rate": a["far_assumed"] / a["far"] if a["far"] else None,
                    "merged_other_lens": a["lens_merged"],
                    "same_camera_pairs": a["same"],
                    "missed_merge_rate": a["same_apart"] / a["same"] if a["same"] else None})
    return out


def status_table(rows: list[dict]) -> list[dict]:
    """Per stratum the share of images of each status before mapping."""
    acc = defaultdict(lambda: defaultdict(int))
    for r in rows:
        for im in r["images"].values():
            st = str(im.get("status")).split(":")[0]
            for k in (r["spec"]["stratum"], "all"):
                acc[k][st] += 1
                acc[k]["images"] += 1
    names = ("ok", "shared", "weak", "unidentifiable", "no pair")
    return [{"stratum": k, "images": a["images"], **{n: a[n] / a["images"] for n in names}}
            for k, a in sorted(acc.items(), key=lambda kv: (kv[0] == "all", kv[0]))]


def lens_table(rows: list[dict], significant: float = 0.02) -> list[dict]:
    """The lens decision per image: a kappa kept (status ok) against |true k1| >= `significant`."""
    acc = defaultdict(lambda: defaultdict(int))
    for r in rows:
        for im in r["images"].values():
            st = im.get("k1_status")
            if st is None:
                continue
            truth = abs(im["true_k1"]) >= significant
            kept = st == "ok" and im.get("k1") not in (None, 0.0)
            for s in (r["spec"]["stratum"], "all"):
                acc[s][("lens" if truth else "nolens", "kept" if kept else "zero")] += 1
    out = []
    for stratum in sorted(k for k in acc if k != "all") + ["all"]:
        a = acc[stratum]
        lens, nolens = a[("lens", "kept")] + a[("lens", "zero")], a[("nolens", "kept")] + a[("nolens", "zero")]
        out.append({"stratum": stratum, "with_lens": lens, "missed_rate": a[("lens", "zero")] / lens if lens else None,
                    "without_lens": nolens, "false_rate": a[("nolens", "kept")] / nolens if nolens else None})
    return out


def pair_table(rows: list[dict]) -> list[dict]:
    """Pairs called usable ("ok"): the share with a focal more than 10 % off or outside 3 of its sigmas."""
    acc = defaultdict(lambda: [0, 0, 0, 0])
    for r in rows:
        for p in r.get("pairs", []):
            e = [x for x in (p.get("err1"), p.get("err2")) if x is not None]
            if not e:
                continue
            off = max(abs(x) for x in e) > BAD
            s = [x for x in (p.get("sigma1"), p.get("sigma2")) if x is not None]
            outside = bool(s) and any(abs(x) > 3 * y for x, y in zip(e, s))
            for k in (r["spec"]["stratum"], "all"):
                a = acc[k]
                if p["status"] == "ok":
                    a[0] += 1
                    a[1] += off
                    a[2] += outside
                else:
                    a[3] += 1
    return [{"stratum": k, "usable": a[0], "usable_off_10pct": a[1] / a[0] if a[0] else None,
             "usable_outside_3sigma": a[2] / a[0] if a[0] else None, "rejected": a[3]}
            for k, a in sorted(acc.items(), key=lambda kv: (kv[0] == "all", kv[0]))]


def _fmt(v, pct=False):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{100 * v:.1f} %" if pct else f"{v:.2f}"
    return str(v)


def markdown(table: list[dict], pct: tuple[str, ...] = ()) -> str:
    if not table:
        return "(no rows)\n"
    keys = list(table[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + " --- |" * len(keys)]
    for row in table:
        lines.append("| " + " | ".join(_fmt(row[k], k in pct) for k in keys) + " |")
    return "\n".join(lines) + "\n"


PCT = ("ok", "shared", "weak", "unidentifiable", "no pair", "assumed_one_camera_rate",
       "claims_per_image", "coverage_2sigma", "off_10pct", "median_err", "median_sigma", "false_merge_rate",
       "missed_merge_rate", "missed_rate", "false_rate", "usable_off_10pct", "usable_outside_3sigma")


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("focal", "sigma", "status", "before mapping (status ok)")]
    if any("focal_final_sigma" in im for r in rows for im in r["images"].values()):
        panels.append(("focal_final", "focal_final_sigma", None, "after mapping"))
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 5), squeeze=False)
    for ax, (key, sig, st, title) in zip(axes[0], panels):
        c = _claims(rows, key, sig, st)
        if c:
            e, s = np.array([x[1] for x in c]), np.array([x[2] for x in c])
            ax.loglog(s, np.maximum(e, 1e-5), ".", ms=3, alpha=0.4)
            lo, hi = max(min(s.min(), e[e > 0].min() if (e > 0).any() else 1e-4), 1e-5), max(s.max(), e.max())
            ax.plot([lo, hi], [lo, hi], "k-", lw=1, label="error = sigma")
            ax.plot([lo, hi], [2 * lo, 2 * hi], "k--", lw=1, label="2 sigma")
            ax.legend()
        ax.set_xlabel("reported sigma (relative)")
        ax.set_ylabel("|error| (relative, log f)")
        ax.set_title(f"{title}: {len(c)} claims")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(rows: list[dict], out: Path) -> dict:
    """bench.md (the tables), bench.json (the same numbers) and sigma.png under `out`."""
    out.mkdir(parents=True, exist_ok=True)
    tables = {"focal before mapping (ok)": claim_table(rows), "statuses": status_table(rows),
              "focal before mapping (every value, ok or weak)": claim_table(rows, status=None),
              "camera sharing": sharing_table(rows),
              "lens": lens_table(rows), "pairs": pair_table(rows)}
    if any("focal_final_sigma" in im for r in rows for im in r["images"].values()):
        if any("focal_final_status" in im for r in rows for im in r["images"].values()):
            tables["focal after mapping (ok)"] = claim_table(rows, "focal_final", "focal_final_sigma",
                                                             "focal_final_status")
        tables["focal after mapping (every value)"] = claim_table(rows, "focal_final", "focal_final_sigma", None)
    errors = [r for r in rows if r.get("error")]
    text = [f"# Bench: {len(rows)} collections ({len(errors)} with an error)\n"]
    for name, t in tables.items():
        text.append(f"## {name}\n\n{markdown(t, PCT)}")
    (out / "bench.md").write_text("\n".join(text))
    (out / "bench.json").write_text(json.dumps(tables, indent=1))
    _plot(rows, out / "sigma.png")
    return tables
