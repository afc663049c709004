"""The report of a run: typed, built from the stages' results, written as OUTPUT/report.json.

Consumers read the `Report`'s fields (enums for statuses); `Report.to_json()` gives the dictionary
written to report.json, whose keys and values are stable for scripts: per image ``focal_init``,
``focal_status`` (the status as a sentence), ``focal_sigma``, ``focal_final``; per pair inliers,
conditioning, status, f1, f2; the initial pair and why; models, registered images; options and
stage timings.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from colmap_hartley import files
from colmap_hartley.calibrate.camera_sharing import SharingDecision
from colmap_hartley.calibrate.distortion_pair import PairDistortion
from colmap_hartley.calibrate.focal_lengths import FocalStatus
from colmap_hartley.calibrate.pair_focals import PairEstimate, PairStatus
from colmap_hartley.calibrate.principal import PrincipalPointPrior
from colmap_hartley.calibrate.stage import ImageLens, LensCalibration, LensSharingDecision
from colmap_hartley.colmap.models import ModelSummary, RegisteredImage
from colmap_hartley.initial_pair import SeedChoice
from colmap_hartley.scenes import SceneSplit
from colmap_hartley.selection.decisions import DecisionKind
from colmap_hartley.selection.principal_points import CameraVerdict
from colmap_hartley.selection.stage import Selection
from colmap_hartley.statuses import describe

__all__ = ["CollectionReport", "ImageSummary", "PairSummary", "Report", "build_report", "format_summary",
           "write_json"]

REPORT_NAME = "report.json"


def _fin(v, digits: int):
    """A finite float rounded for the report, else None."""
    return None if v is None or not math.isfinite(v) else round(float(v), digits)


@dataclass
class ImageSummary:
    camera_id: int
    width: int
    height: int
    focal_init: float | None  # pixels, before mapping (None: not identifiable)
    focal_status: FocalStatus
    focal_detail: str
    focal_sigma: float | None  # relative, one standard deviation
    focal_sigma_noise: float | None  # its match-noise part
    focal_pairs: int  # usable pairs behind focal_init
    focal_final: float | None  # after mapping, in the largest model holding the image
    registered: bool
    lens: ImageLens | None = None  # radial distortion before mapping (None: not estimated)
    principal_point: PrincipalPointPrior | None = None  # where focal_init assumes it
    final: RegisteredImage | None = None  # after mapping (largest model holding it)
    pp_decision: CameraVerdict | None = None  # the selection's verdict on its camera's principal point

    def to_json(self) -> dict:
        out = {"camera_id": self.camera_id, "width": self.width, "height": self.height,
               "focal_init": _fin(self.focal_init, 3), "focal_status": describe(self.focal_status, self.focal_detail),
               "focal_sigma": _fin(self.focal_sigma, 5), "focal_sigma_noise": _fin(self.focal_sigma_noise, 5),
               "focal_pairs": self.focal_pairs, "focal_final": _fin(self.focal_final, 3),
               "registered": self.registered}
        lens = self.lens
        out.update({"k1_init": None if lens is None else _fin(lens.k1, 5),
                    "k1_sigma": None if lens is None else _fin(lens.k1_sigma, 5),
                    "k1_status": "not estimated" if lens is None else lens.status_text})
        pp = self.principal_point
        if pp is not None:
            out.update({"pp_init": [round(v, 3) for v in pp.centre], "pp_sigma": [round(v, 3) for v in pp.sigma_px],
                        "pp_source": pp.source.value, "pp_status": pp.reason})
        fin = self.final
        out.update({"pp_final": None if fin is None else [round(v, 3) for v in fin.pp],
                    "k1_final": None if fin is None else _fin(fin.k1, 5),
                    "pp_freed": None if self.pp_decision is None else self.pp_decision.free,
                    "pp_why": None if self.pp_decision is None else self.pp_decision.why})
        return out


@dataclass
class PairSummary:
    estimate: PairEstimate
    rms_sampson_px: float
    homography_ratio: float
    distortion: PairDistortion | None = None

    @property
    def status(self) -> PairStatus:
        return self.estimate.status

    def to_json(self) -> dict:
        e = self.estimate
        return {"image1": e.name1, "image2": e.name2, "inliers": e.num_inliers, "status": e.status_text,
                "conditioning": _fin(e.conditioning, 6), "f1": _fin(e.f1, 6), "f2": _fin(e.f2, 6),
                "sigma1": _fin(e.sigma1, 6), "sigma2": _fin(e.sigma2, 6),
                "resample_ok_fraction": round(e.ok_fraction, 3),
                "pp_sensitivity1": _fin(e.pp_sensitivity[0], 6), "pp_sensitivity2": _fin(e.pp_sensitivity[1], 6),
                "rms_sampson_px": _fin(self.rms_sampson_px, 6), "homography_ratio": _fin(self.homography_ratio, 6),
                **self._distortion_json()}

    def _distortion_json(self) -> dict:
        d = self.distortion
        if d is None:
            return {"kappa1": None, "kappa2": None, "distortion_status": "not estimated"}
        return {"kappa1": _fin(d.kappa[0], 5), "kappa2": _fin(d.kappa[1], 5), "distortion_status": d.status_text}


_SEED_WHY = ("the best score (points x angle^2 x (1 - homography ratio), halved for each unknown focal) "
             "among the pairs with the most inliers")


@dataclass
class Report:
    database: str
    backup: str | None
    output: str
    images: dict[str, ImageSummary]
    pairs: list[PairSummary]
    camera_sharing: list[SharingDecision]
    lens_sharing: list[LensSharingDecision]
    camera_groups: list[list[str]]
    seed: SeedChoice
    models: dict[str, dict]  # per model: num_reg_images, num_points3D, mean_reprojection_error
    registered_images: int  # in the largest model
    num_images: int
    points3D: int
    mean_reprojection_error: float | None
    options: dict
    export: dict | None = None  # files written by the export stage
    timings_s: dict[str, float] = field(default_factory=dict)  # wall clock per stage
    cpu_s: dict[str, float] = field(default_factory=dict)  # process CPU time (all threads) per stage
    truth_focal: dict[str, float] | None = None  # the demo's true focal lengths
    selection: Selection | None = None  # the model selection after mapping (None: not run)
    matching: dict | None = None  # what the matching stage did (None: it did not run)
    split: SceneSplit | None = None  # the collection's scenes, when this is its only one
    scene: int | None = None  # this scene's index, in a collection of several
    mapped: bool = True  # False: calibrate, which makes no model (registered_images, focal_final mean nothing)

    @property
    def focal_recovered(self) -> bool:
        """Whether any image got a focal length from the images (not only COLMAP's guess)."""
        return any(im.focal_init is not None for im in self.images.values())

    def to_json(self) -> dict:
        s = self.seed.seed
        out = {
            "database": self.database, "backup": self.backup, "output": self.output,
            "images": {n: im.to_json() for n, im in self.images.items()},
            "pairs": [p.to_json() for p in self.pairs],
            "camera_sharing": [d.text for d in self.camera_sharing],
            "lens_sharing": [d.text for d in self.lens_sharing],
            "camera_groups": self.camera_groups,
            "initial_pair": None if s is None else {
                "image1": s.name1, "image2": s.name2, "points": len(s.points3D),
                "median_triangulation_angle_deg": round(s.median_angle_deg, 3),
                "homography_ratio": round(s.homography_ratio, 3), "why": _SEED_WHY},
            "initial_pair_candidates": [{"image1": c.name1, "image2": c.name2, "verdict": c.verdict_text,
                                         "score": round(c.score, 3)} for c in self.seed.candidates[:10]],
            "models": self.models,
            "registered_images": self.registered_images, "num_images": self.num_images, "points3D": self.points3D,
            "mean_reprojection_error": self.mean_reprojection_error,
            "options": self.options,
        }
        if self.scene is not None:
            out["scene"] = self.scene
        out["matching"] = self.matching
        if self.split is not None:
            out.update(_split_json(self.split, [{"folder": "."}]))
        out["model_selection"] = None if self.selection is None else self.selection.to_json()
        if self.export is not None:
            out["export"] = self.export
        out["timings_s"] = self.timings_s
        out["cpu_s"] = self.cpu_s
        if self.truth_focal is not None:
            out["truth_focal"] = self.truth_focal
        return out

    def write(self, output: Path) -> Path:
        """OUTPUT/report.json, replaced atomically."""
        return write_json(Path(output) / REPORT_NAME, self.to_json())


def _split_json(split: SceneSplit, per_scene: list[dict]) -> dict:
    return {"scenes": [{"scene": i, **extra, **scene.to_json()} for i, (scene, extra) in
                       enumerate(zip(split.scenes, per_scene))],
            "left_out": split.left_out, "rejected_links": split.rejected_links}


@dataclass
class CollectionReport:
    """The report of a collection of several scenes: each scene's own `Report` (written to
    OUTPUT/scene<i>/report.json), which images went where and which were left out, and why."""

    database: str
    backup: str | None
    output: str
    split: SceneSplit
    scenes: list[Report | None]  # per scene of `split`; None where the scene gave no model
    failures: dict[int, str]  # scene index -> why it gave no model
    matching: dict | None
    options: dict
    export: dict | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    cpu_s: dict[str, float] = field(default_factory=dict)
    truth_focal: dict[str, float] | None = None

    @property
    def images(self) -> dict[str, ImageSummary]:
        """Every image of every scene."""
        return {n: im for r in self.scenes if r is not None for n, im in r.images.items()}

    @property
    def registered_images(self) -> int:
        """Registered images, summed over the scenes' largest models."""
        return sum(r.registered_images for r in self.scenes if r is not None)

    @property
    def num_images(self) -> int:
        return sum(len(s.images) for s in self.split.scenes) + len(self.split.left_out)

    @property
    def focal_recovered(self) -> bool:
        return any(r.focal_recovered for r in self.scenes if r is not None)

    def to_json(self) -> dict:
        per_scene = []
        for i, r in enumerate(self.scenes):
            folder = f"scene{i}"
            if r is None:
                per_scene.append({"folder": folder, "report": None, "failure": self.failures.get(i)})
                continue
            j = r.to_json()
            per_scene.append({"folder": folder, "report": f"{folder}/{REPORT_NAME}", "failure": None,
                              **{k: j[k] for k in ("registered_images", "num_images", "points3D",
                                                   "mean_reprojection_error", "initial_pair")}})
        images = {n: {"scene": i, **im.to_json()} for i, r in enumerate(self.scenes) if r is not None
                  for n, im in r.images.items()}
        out = {"database": self.database, "backup": self.backup, "output": self.output, "matching": self.matching,
               **_split_json(self.split, per_scene), "images": images,
               "registered_images": self.registered_images, "num_images": self.num_images,
               "points3D": sum(r.points3D for r in self.scenes if r is not None), "options": self.options}
        if self.export is not None:
            out["export"] = self.export
        out["timings_s"] = self.timings_s
        out["cpu_s"] = self.cpu_s
        if self.truth_focal is not None:
            out["truth_focal"] = self.truth_focal
        return out

    def write(self, output: Path) -> Path:
        return write_json(Path(output) / REPORT_NAME, self.to_json())


def write_json(path: Path, data) -> Path:
    """`data` as indented JSON at `path` in UTF-8 (image names as they are, not escaped), through a
    temporary file renamed into place (never half a file; :class:`files.WriteFailed` if it cannot be)."""
    return files.write_text(path, json.dumps(data, indent=2, ensure_ascii=False), what="the report")


def build_report(*, database: Path, backup: Path | None, output: Path, images: dict, lens: LensCalibration,
                 seed: SeedChoice, model_summaries: dict[int, ModelSummary], options: dict,
                 selection: Selection | None = None) -> Report:
    """The report from the stages' results: `images` the database records by name, `lens` the
    calibration stage's, `model_summaries` `models.model_summary` of every model, `selection` the
    model selection after mapping."""
    calibration = lens.calibration
    pp_verdicts = {c.camera_id: c for d in (selection.decisions if selection else [])
                   if d.what is DecisionKind.PRINCIPAL_POINTS for c in d.stats.per_camera}
    final: dict[str, RegisteredImage] = {}
    for i in sorted(model_summaries, key=lambda k: -model_summaries[k].num_reg_images):
        for name, v in model_summaries[i].images.items():
            final.setdefault(name, v)
    per_image = {}
    for name, rec in images.items():
        f = calibration.images[name]
        fin = final.get(name)
        per_image[name] = ImageSummary(rec.camera_id, rec.width, rec.height, f.focal, f.status, f.detail, f.sigma,
                                       f.sigma_noise, f.num_pairs, None if fin is None else fin.focal, fin is not None,
                                       lens.lenses.get(name), f.principal_point, fin,
                                       pp_verdicts.get(None if fin is None else fin.camera_id))
    geometry = {(p.name1, p.name2): p for p in lens.geometries}
    distortion = {(d.name1, d.name2): d for d in lens.pairs}
    pair_summaries = []
    for e in calibration.pairs:
        g = geometry.get((e.name1, e.name2))
        pair_summaries.append(PairSummary(e, g.fit.rms_sampson_px if g else math.nan,
                                          g.homography_ratio if g else math.nan, distortion.get((e.name1, e.name2))))
    best = max(model_summaries.values(), key=lambda m: m.num_reg_images, default=None)
    return Report(
        database=str(database), backup=None if backup is None else str(backup), output=str(output),
        images=per_image, pairs=pair_summaries, camera_sharing=list(calibration.sharing), lens_sharing=lens.notes,
        camera_groups=[g for g in calibration.groups if len(g) > 1], seed=seed,
        models={str(i): m.totals() for i, m in model_summaries.items()},
        registered_images=0 if best is None else best.num_reg_images, num_images=len(images),
        points3D=0 if best is None else best.num_points3D,
        mean_reprojection_error=None if best is None else best.mean_reprojection_error, options=options,
        selection=selection)


def _fmt(v, spec="{:.1f}"):
    return "-" if v is None else spec.format(v)


def format_summary(report: Report | CollectionReport) -> str:
    """The readable account printed at the end of a run (with the demo's truth when it has one)."""
    if isinstance(report, Report):
        lines = _scene_lines(report)
        split = report.split
    else:
        lines, split = [], report.split
        for i, r in enumerate(report.scenes):
            n = len(split.scenes[i].images)
            if r is None:
                lines.append(f"scene {i} ({n} images): no model: {report.failures.get(i)}")
                continue
            lines += [f"scene {i} ({n} images, {Path(r.output).name}/):",
                      *("  " + ln for ln in _scene_lines(r, truth=report.truth_focal))]
    if split is not None:
        for name, why in sorted(split.left_out.items()):
            lines.append(f"left out {name}: {why}")
        for link in split.rejected_links:
            lines.append(f"not followed: {link['why']}")
    lines.append("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in report.timings_s.items()))
    if isinstance(report, Report):
        exp = report.export or {}
        lines.append(f"wrote {report.output}/sparse/, report.json" + (", points.ply" if exp.get("ply") else "")
                     + (", points.png" if exp.get("png") else ""))
    else:
        lines.append(f"wrote {report.output}/scene<i>/ (sparse/, report.json, points.ply, points.png) and "
                     f"{report.output}/report.json")
    if report.backup:
        lines.append(f"database backup: {report.backup}")
    return "\n".join(lines)


def _scene_lines(report: Report, truth: dict[str, float] | None = None) -> list[str]:
    truth = truth or report.truth_focal
    lines = []
    head = f"{'image':<24} {'focal_init':>10} {'sigma':>6} {'focal_final':>11}  status"
    if truth:
        head = (f"{'image':<24} {'true':>8} {'focal_init':>10} {'err':>6} {'sigma':>6} {'focal_final':>11} "
                f"{'err':>6}  status")
    lines.append(head)
    for name, im in sorted(report.images.items()):
        sig = _fmt(None if _fin(im.focal_sigma, 5) is None else 100 * im.focal_sigma, "{:.1f}%")
        status = describe(im.focal_status, im.focal_detail) + ("" if im.registered else "; not registered")
        if truth:
            f = truth.get(name)
            e1 = None if (f is None or im.focal_init is None) else 100 * (im.focal_init / f - 1)
            e2 = None if (f is None or im.focal_final is None) else 100 * (im.focal_final / f - 1)
            lines.append(f"{name[:24]:<24} {_fmt(f):>8} {_fmt(im.focal_init):>10} {_fmt(e1, '{:+.1f}%'):>6} "
                         f"{sig:>6} {_fmt(im.focal_final):>11} {_fmt(e2, '{:+.1f}%'):>6}  {status}")
        else:
            lines.append(f"{name[:24]:<24} {_fmt(im.focal_init):>10} {sig:>6} {_fmt(im.focal_final):>11}  {status}")
    counts: dict[str, int] = {}
    for p in report.pairs:
        counts[p.status.value] = counts.get(p.status.value, 0) + 1
    lines.append("pairs: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items(), key=lambda kv: -kv[1])))
    for decision in report.camera_sharing:
        lines.append("cameras: " + decision.text)
    s = report.seed.seed
    if s is None:
        lines.append("initial pair: none of ours fit (see report.json); COLMAP chose its own")
    else:
        lines.append(f"initial pair: {s.name1} + {s.name2} ({len(s.points3D)} points, median "
                     f"triangulation angle {s.median_angle_deg:.1f} deg)")
    lines.append(f"registered {report.registered_images}/{report.num_images} images, {report.points3D} points, "
                 f"mean reprojection error {_fmt(report.mean_reprojection_error, '{:.2f}')} px")
    return lines
