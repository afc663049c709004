"""What a run prints at its end (`format_summary`): a per-image table for a small collection (or with
`verbose`), then the verdict in plain words: how many images have a focal length to trust, why the
others have none and whether that is expected, what the model is and where everything went."""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

from colmap_hartley.calibrate.focal_lengths import POOLED_DETAIL, FocalStatus
from colmap_hartley.calibrate.pair_focals import PairStatus
from colmap_hartley.report import TRUSTED, CollectionReport, Command, ImageSummary, Report
from colmap_hartley.statuses import describe, status_code

__all__ = ["TABLE_MAX_IMAGES", "format_summary"]

TABLE_MAX_IMAGES = 20  # larger collections get the table with `verbose` only (report.json has it all)
_NAMES_SHOWN = 5

# Why a pair gives no focal, in what a user can recognise in their photos (`_CAUSES`); a pair whose
# optical axes (nearly) meet counts as "ring" whatever its status.
_PAIR_CAUSE = {PairStatus.DEGENERATE: "ring", PairStatus.PLANAR: "planar", PairStatus.NOT_SEPARABLE: "lens",
               PairStatus.TOO_FEW_INLIERS: "few", PairStatus.ILL_CONDITIONED: "noise", PairStatus.NO_REAL_ROOT: "noise",
               PairStatus.NEGATIVE_K2: "noise", PairStatus.INVALID: "noise", PairStatus.IMPLAUSIBLE: "noise"}
_CAUSES = {
    "cropped": "{n} cropped or resized: the principal point is unknown before mapping, so the focal is loose "
               "(expected)",
    "ring": "{n} with optical axes nearly in one plane (a ring, a turntable, level shots from the ground): no pair "
            "can tell (expected)",
    "planar": "{n} of a flat scene or taken from one spot (pure rotation): no pair can tell",
    "lens": "{n} with a lens distortion their pairs cannot tell apart from the focal length",
    "few": "{n} sharing too few matches with the other photos",
    "noise": "{n} whose pairs give no stable focal (noisy matches, or a principal point far off-centre)",
    "assumed": "{n} with no pair that gives a focal alone: one camera assumed for their size, its focal pooled "
               "over their pairs",
    "centre": "{n} whose focal moves with the principal point (taken within 1 % of the centre; no pair pins it "
              "down before mapping)",
}


def _fmt(v, spec="{:.1f}"):
    return "-" if v is None else spec.format(v)


def _names(names: Iterable[str], limit: int = _NAMES_SHOWN) -> str:
    names = list(names)
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def format_summary(report: Report | CollectionReport, *, verbose: bool = False) -> str:
    """The account printed at the end of a run: the per-image table (with the demo's truth when it has
    one) for at most `TABLE_MAX_IMAGES` images or when `verbose`, with the diagnostics; then the verdict."""
    table = verbose or len(report.images) <= TABLE_MAX_IMAGES
    if isinstance(report, Report):
        lines = _table(report, report.truth_focal, verbose) if table else []
        lines += _focal_verdict(report) + _model_verdict(report)
    else:
        lines = _collection_lines(report, table, verbose)
    lines += _skipped_lines(report)
    lines += _output_lines(report)
    if verbose:
        lines.append("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in report.timings_s.items()))
    elif "total" in report.timings_s:
        lines.append(f"done in {report.timings_s['total']:.0f} s")
    return "\n".join(lines)


def _collection_lines(report: CollectionReport, table: bool, verbose: bool) -> list[str]:
    lines = []
    for i, r in enumerate(report.scenes):
        n = len(report.split.scenes[i].images)
        if r is None:
            lines.append(f"scene {i} ({n} images): no model: {report.failures.get(i)}")
            continue
        lines.append(f"scene {i} ({n} images, {Path(r.output).name}/):")
        body = (_table(r, report.truth_focal, verbose) if table else []) + _focal_verdict(r) + _model_verdict(r)
        lines += ["  " + ln for ln in body]
    return lines


def _table(report: Report, truth: dict[str, float] | None, verbose: bool) -> list[str]:
    """One line per image: the focal before and after mapping, its sigma and its status code (the
    detail under `verbose`); the diagnostics of pairs, cameras and the initial pair under `verbose`."""
    after = report.made_model
    head = f"{'image':<24} {'focal_init':>10} {'sigma':>6}" + (f" {'focal_final':>11} {'sigma':>6}" if after else "") \
        + "  status"
    if truth:
        head = (f"{'image':<24} {'true':>8} {'focal_init':>10} {'err':>6} {'sigma':>6}"
                + (f" {'focal_final':>11} {'err':>6} {'sigma':>6}" if after else "") + "  status")
    lines = [head]
    for name, im in sorted(report.images.items()):
        known = im.focal_sigma is not None and math.isfinite(im.focal_sigma)
        sig = _fmt(100 * im.focal_sigma if known else None, "{:.1f}%")
        status = describe(im.focal_status, im.focal_detail) if verbose else status_code(im.focal_status)
        if after and not im.registered:
            status += ", not registered"
        final = f" {_fmt(im.focal_final):>11}" if after else ""
        # after mapping: the model's own sigma for the camera's focal (`selection.uncertainty`)
        bounded = im.final_sigma is not None and math.isfinite(im.final_sigma.focal)
        sig2 = f" {_fmt(100 * im.final_sigma.focal if bounded else None, '{:.2f}%'):>6}"
        if truth:
            f = truth.get(name)
            e1 = None if (f is None or im.focal_init is None) else 100 * (im.focal_init / f - 1)
            e2 = None if (f is None or im.focal_final is None) else 100 * (im.focal_final / f - 1)
            final = (f"{final} {_fmt(e2, '{:+.1f}%'):>6}" + sig2) if after else ""
            lines.append(f"{name[:24]:<24} {_fmt(f):>8} {_fmt(im.focal_init):>10} {_fmt(e1, '{:+.1f}%'):>6} "
                         f"{sig:>6}{final}  {status}")
        else:
            final += sig2 if after else ""
            lines.append(f"{name[:24]:<24} {_fmt(im.focal_init):>10} {sig:>6}{final}  {status}")
    if verbose:
        lines += _diagnostics(report)
    return lines


def _diagnostics(report: Report) -> list[str]:
    counts: dict[str, int] = {}
    for p in report.pairs:
        counts[p.status.value] = counts.get(p.status.value, 0) + 1
    lines = ["pairs: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items(), key=lambda kv: -kv[1]))]
    lines += ["cameras: " + d.text for d in report.camera_sharing]
    s = report.seed.seed
    if s is None:
        lines.append("initial pair: none of ours fit (see report.json); COLMAP chose its own")
    else:
        lines.append(f"initial pair: {s.name1} + {s.name2} ({len(s.points3D)} points, median "
                     f"triangulation angle {s.median_angle_deg:.1f} deg)")
    return lines


def _cause(name: str, im: ImageSummary, report: Report) -> str:
    """Why `name` has no focal to trust: a weak one's principal point unknown, else what most of its pairs say."""
    pp = im.principal_point
    if im.focal_status is FocalStatus.WEAK and pp is not None and not pp.source.known:
        return "cropped"
    if im.focal_status is FocalStatus.WEAK and im.focal_detail == POOLED_DETAIL:
        return "assumed"
    if im.focal_status is FocalStatus.WEAK and im.focal_sigma and im.focal_sigma_noise is not None:
        # a value the pairs agree on: loose because of the principal point's share, or of the noise's
        return "centre" if im.focal_sigma_noise ** 2 < 0.5 * im.focal_sigma ** 2 else "noise"
    min_conditioning = report.options.get("calibration", {}).get("min_conditioning", 0.0)
    votes: dict[str, int] = {}
    for p in report.pairs:
        e = p.estimate
        if name not in (e.name1, e.name2) or p.status not in _PAIR_CAUSE:
            continue
        cause = _PAIR_CAUSE[p.status]
        if cause not in ("few", "planar") and e.conditioning < min_conditioning:
            cause = "ring"
        votes[cause] = votes.get(cause, 0) + 1
    return max(votes, key=lambda k: (votes[k], k == "ring"), default="few")


def _focal_verdict(report: Report) -> list[str]:
    """How many focal lengths to trust; for the others why, whether it is expected, and what decides them."""
    n = len(report.images)
    trusted = {s: sum(im.focal_status is s for im in report.images.values()) for s in TRUSTED}
    kinds = ", ".join(f"{k} {s.value}" for s, k in trusted.items() if k)
    head = f"focal lengths: {sum(trusted.values())} of {n} images trusted" + (f" ({kinds})" if kinds else "")
    rest = {n_: im for n_, im in sorted(report.images.items()) if im.focal_status not in TRUSTED}
    if not rest:
        return [head]
    counts: dict[str, int] = {}
    for im in rest.values():
        counts[im.focal_status.value] = counts.get(im.focal_status.value, 0) + 1
    lines = [head + "; " + ", ".join(f"{k} {s}" for s, k in counts.items()) + ", because the photos are:"]
    causes: dict[str, int] = {}
    for name, im in rest.items():
        c = _cause(name, im, report)
        causes[c] = causes.get(c, 0) + 1
    lines += ["  " + _CAUSES[c].format(n=k) for c, k in sorted(causes.items(), key=lambda kv: -kv[1])]
    return lines + ["  " + _what_decides(report, rest)]


def _what_decides(report: Report, rest: dict[str, ImageSummary]) -> str:
    if report.command is Command.CALIBRATE:
        return ("the database holds the loose values or COLMAP's guess 1.2 x max(w, h) for them; the mapper's "
                "bundle adjustment decides their focal lengths")
    if not report.made_model:
        return "no model was made to settle them"
    missing = [n for n, im in rest.items() if not im.registered]
    held = [im for im in rest.values() if im.final_sigma is not None]
    ok = sum(im.final_sigma.trusted for im in held)
    cal = report.options.get("calibration", {})
    bound = cal.get("claim_max_error", 0.1) / cal.get("claim_tail_z", 5.0)
    settled = (f"bundle adjustment settled their focal lengths (focal_final; {ok} of {len(held)} now \"ok\": "
               f"sigma within {bound:.0%})")
    if not missing:
        return "the model holds all of them: " + settled
    return f"{settled}; {_plural(len(missing), 'image')} not registered: {_names(missing)}"


def _model_verdict(report: Report) -> list[str]:
    if report.command is Command.CALIBRATE:
        written = sum(im.focal_init is not None and im.focal_status is not FocalStatus.PRIOR
                      for im in report.images.values())
        lines = [f"no model (calibrate stops before mapping): {_plural(written, 'focal length')} written into the "
                 "database as the mapper's start"]
        if report.num_images == 2:
            lines.append("  two images: COLMAP's mapper makes no model of two; `colmap-hartley init` does")
        return lines
    if not report.made_model:
        return [f"no model: COLMAP's mapper registered none of the {report.num_images} images"]
    return [f"model: {report.registered_images} of {report.num_images} images registered, {report.points3D} points, "
            f"mean reprojection error {_fmt(report.mean_reprojection_error, '{:.2f}')} px, in {report.model_path}"]


def _skipped_lines(report: Report | CollectionReport) -> list[str]:
    lines = []
    if report.skipped:
        shown = [f"{n} ({why})" for n, why in list(report.skipped.items())[:_NAMES_SHOWN]]
        more = len(report.skipped) - len(shown)
        lines.append(f"skipped {_plural(len(report.skipped), 'file')}: " + "; ".join(shown)
                     + (f"; and {more} more (report.json)" if more > 0 else ""))
    split = report.split
    if split is not None and split.left_out:
        lines.append(f"in no scene ({len(split.left_out)}, why in report.json): {_names(sorted(split.left_out))}")
    if split is not None and split.rejected_links:
        lines.append(f"{_plural(len(split.rejected_links), 'link')} between scenes not followed (report.json)")
    return lines


def _output_lines(report: Report | CollectionReport) -> list[str]:
    out = Path(report.output)
    if isinstance(report, CollectionReport):
        written = ["report.json"] + (["scenes.png"] if (report.export or {}).get("png") else [])
        lines = [f"outputs in {out}/: {', '.join(written)}, and per scene scene<i>/ (its model, report.json, "
                 "pairs.json, focals.png, points.ply, points.png)"]
    else:
        exp = report.export or {}
        written = ["report.json", "pairs.json"] + (["focals.png"] if report.focals_png else [])
        written += [Path(exp[k]).name for k in ("ply", "png") if exp.get(k)]
        lines = [f"outputs in {out}/: {', '.join(written)}"]
    lines.append(f"database: {report.database}" + (f" (backup: {report.backup})" if report.backup else ""))
    return lines
