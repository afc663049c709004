"""The report of a run: typed, built from the stages' results, written as OUTPUT/report.json (with the
per-pair diagnostics in OUTPUT/pairs.json and the focal lengths' chart OUTPUT/focals.png).

Consumers read the `Report`'s fields (enums for statuses); `Report.to_json()` gives the dictionary
written to report.json: first a ``summary`` (versions, command, options file, counts, statuses,
skipped files, where the outputs are), then per image ``focal_init``, ``focal_status`` (a code:
`statuses.status_code`) and ``focal_detail`` (the sentence), ``focal_sigma``, ``focal_final``; the
initial pair and why; models, registered images; options and stage timings. `Report.pairs_json()`
gives pairs.json: per pair inliers, conditioning, status code and detail, f1, f2. Pairs grow with the
square of the images (45 pairs are 27 KB for 10 images): in their own file, report.json stays readable.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import pycolmap

from colmap_hartley import __version__, files
from colmap_hartley.calibrate.camera_sharing import SharingDecision
from colmap_hartley.calibrate.distortion_pair import PairDistortion
from colmap_hartley.calibrate.focal_lengths import FocalStatus
from colmap_hartley.calibrate.pair_focals import PairEstimate, PairStatus
from colmap_hartley.calibrate.principal import PrincipalPointPrior
from colmap_hartley.calibrate.stage import ImageLens, LensCalibration, LensSharingDecision
from colmap_hartley.colmap.conventions import default_focal
from colmap_hartley.colmap.models import ModelSummary, RegisteredImage
from colmap_hartley.export.focals import FocalRow, draw_focals
from colmap_hartley.initial_pair import SeedChoice
from colmap_hartley.scenes import SceneSplit
from colmap_hartley.selection.decisions import DecisionKind
from colmap_hartley.selection.principal_points import CameraVerdict
from colmap_hartley.selection.stage import Selection
from colmap_hartley.selection.uncertainty import CameraSigma
from colmap_hartley.statuses import status_code

__all__ = ["FOCALS_NAME", "PAIRS_NAME", "REPORT_NAME", "TRUSTED", "CollectionReport", "Command", "ImageSummary",
           "PairSummary", "Report", "build_report", "write_json"]

REPORT_NAME = "report.json"
PAIRS_NAME = "pairs.json"
FOCALS_NAME = "focals.png"
# The focal lengths a user may take as they are: backed by pairs, by the image's camera group, or the user's own.
TRUSTED = (FocalStatus.OK, FocalStatus.SHARED, FocalStatus.PRIOR)


class Command(StrEnum):
    INIT = "init"  # calibration, then a model
    CALIBRATE = "calibrate"  # calibration into the database only: no model


def _counts(codes) -> dict[str, int]:
    """How often each code occurs, the most frequent first."""
    out: dict[str, int] = {}
    for c in codes:
        out[c] = out.get(c, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: (-kv[1], kv[0])))


def _fin(v, digits: int):
    """A finite float rounded for the report, else None."""
    return None if v is None or not math.isfinite(v) else round(float(v), digits)


NOT_ESTIMATED = "not_estimated"  # the lens and distortion codes when nothing was estimated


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
    final_sigma: CameraSigma | None = None  # its camera's sigmas in the largest model (`selection.uncertainty`)

    def to_json(self) -> dict:
        out = {"camera_id": self.camera_id, "width": self.width, "height": self.height,
               "focal_init": _fin(self.focal_init, 3), "focal_status": status_code(self.focal_status),
               "focal_detail": self.focal_detail,
               "focal_sigma": _fin(self.focal_sigma, 5), "focal_sigma_noise": _fin(self.focal_sigma_noise, 5),
               "focal_pairs": self.focal_pairs, "focal_final": _fin(self.focal_final, 3),
               "focal_final_sigma": None if self.final_sigma is None else _fin(self.final_sigma.focal, 5),
               "focal_final_status": None if self.final_sigma is None else ("ok" if self.final_sigma.trusted
                                                                           else "weak"),
               "focal_final_sigma_shared": None if self.final_sigma is None
               else _fin(self.final_sigma.focal_shared, 5),
               "pp_final_sigma": None if self.final_sigma is None or self.final_sigma.principal_point is None
               else [round(v, 3) for v in self.final_sigma.principal_point],
               "registered": self.registered}
        lens = self.lens
        out.update({"k1_init": None if lens is None else _fin(lens.k1, 5),
                    "k1_sigma": None if lens is None else _fin(lens.k1_sigma, 5),
                    "k1_status": NOT_ESTIMATED if lens is None else status_code(lens.status),
                    "k1_detail": "" if lens is None else lens.detail})
        pp = self.principal_point
        if pp is not None:
            out.update({"pp_init": [round(v, 3) for v in pp.centre], "pp_sigma": [round(v, 3) for v in pp.sigma_px],
                        "pp_source": status_code(pp.source), "pp_detail": pp.reason})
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
        return {"image1": e.name1, "image2": e.name2, "inliers": e.num_inliers, "status": status_code(e.status),
                "detail": e.detail,
                "conditioning": _fin(e.conditioning, 6), "f1": _fin(e.f1, 6), "f2": _fin(e.f2, 6),
                "sigma1": _fin(e.sigma1, 6), "sigma2": _fin(e.sigma2, 6),
                "resample_ok_fraction": round(e.ok_fraction, 3),
                "pp_sensitivity1": _fin(e.pp_sensitivity[0], 6), "pp_sensitivity2": _fin(e.pp_sensitivity[1], 6),
                "rms_sampson_px": _fin(self.rms_sampson_px, 6), "homography_ratio": _fin(self.homography_ratio, 6),
                **self._distortion_json()}

    def _distortion_json(self) -> dict:
        d = self.distortion
        if d is None:
            return {"kappa1": None, "kappa2": None, "distortion_status": NOT_ESTIMATED, "distortion_detail": ""}
        return {"kappa1": _fin(d.kappa[0], 5), "kappa2": _fin(d.kappa[1], 5),
                "distortion_status": status_code(d.status), "distortion_detail": d.detail}


_SEED_WHY = ("the best score (points x angle^2 x (1 - homography ratio), halved for each unknown focal) "
             "among the pairs with the most inliers")


def _versions(command: Command, options_file: str | None) -> dict:
    return {"colmap_hartley_version": __version__, "pycolmap_version": pycolmap.__version__,
            "command": command.value, "options_file": options_file}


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
    command: Command = Command.INIT
    model_index: int | None = None  # the largest model, OUTPUT/sparse/<i>; None: no model was made
    options_file: str | None = None  # the preset the options came from (None: the defaults)
    skipped: dict[str, str] = field(default_factory=dict)  # image files not used, and why
    export: dict | None = None  # files written by the export stage
    focals_png: str | None = None  # OUTPUT/focals.png once written
    timings_s: dict[str, float] = field(default_factory=dict)  # wall clock per stage
    cpu_s: dict[str, float] = field(default_factory=dict)  # process CPU time (all threads) per stage
    truth_focal: dict[str, float] | None = None  # the demo's true focal lengths
    selection: Selection | None = None  # the model selection after mapping (None: not run)
    matching: dict | None = None  # what the matching stage did (None: it did not run)
    split: SceneSplit | None = None  # the collection's scenes, when this is its only one
    scene: int | None = None  # this scene's index, in a collection of several

    @property
    def focal_recovered(self) -> bool:
        """Whether any image got a focal length from the images (not only COLMAP's guess)."""
        return any(im.focal_init is not None for im in self.images.values())

    @property
    def made_model(self) -> bool:
        return self.model_index is not None

    @property
    def model_path(self) -> str | None:
        return None if self.model_index is None else str(Path(self.output) / "sparse" / str(self.model_index))

    @property
    def trusted_focals(self) -> int:
        """Images whose focal length before mapping may be taken as it is (`TRUSTED`)."""
        return sum(im.focal_status in TRUSTED for im in self.images.values())

    @property
    def trusted_final_focals(self) -> int:
        """Registered images whose focal length after mapping is "ok" (sigma within the same bound)."""
        return sum(im.final_sigma is not None and im.final_sigma.trusted for im in self.images.values())

    def outputs(self) -> dict:
        """Where every output of the run is (None: not written)."""
        out, exp = Path(self.output), self.export or {}
        return {"folder": self.output, "database": self.database, "backup": self.backup,
                "report": str(out / REPORT_NAME), "pairs": str(out / PAIRS_NAME), "model": self.model_path,
                "points_ply": exp.get("ply"), "points_png": exp.get("png"), "focals_png": self.focals_png}

    def summary(self) -> dict:
        """report.json's first entry: what a user or a script reads first."""
        made = self.made_model
        return {**_versions(self.command, self.options_file),
                "images": self.num_images, "model": self.model_path,
                "registered": self.registered_images if made else None, "points": self.points3D if made else None,
                "mean_reprojection_error": _fin(self.mean_reprojection_error, 4) if made else None,
                "trusted_focal": self.trusted_focals,
                "trusted_focal_final": self.trusted_final_focals if made else None,
                "focal_status": _counts(status_code(im.focal_status) for im in self.images.values()),
                "pair_status": _counts(status_code(p.status) for p in self.pairs),
                "skipped": self.skipped, "left_out": {} if self.split is None else self.split.left_out,
                "outputs": self.outputs()}

    def to_json(self) -> dict:
        s = self.seed.seed
        out = {
            "summary": self.summary(),
            "images": {n: im.to_json() for n, im in self.images.items()},
            "database": self.database, "backup": self.backup, "output": self.output,
            "pairs_file": PAIRS_NAME,
            "camera_sharing": [{"images": d.label, "verdict": status_code(d.verdict), "detail": d.detail}
                               for d in self.camera_sharing],
            "lens_sharing": [{"images": d.num_images, "verdict": status_code(d.verdict), "detail": d.text}
                             for d in self.lens_sharing],
            "camera_groups": self.camera_groups,
            "initial_pair": None if s is None else {
                "image1": s.name1, "image2": s.name2, "points": len(s.points3D),
                "median_triangulation_angle_deg": round(s.median_angle_deg, 3),
                "homography_ratio": round(s.homography_ratio, 3), "why": _SEED_WHY},
            "initial_pair_candidates": [{"image1": c.name1, "image2": c.name2, "verdict": status_code(c.verdict),
                                         "detail": c.detail, "score": round(c.score, 3)}
                                        for c in self.seed.candidates[:10]],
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

    def pairs_json(self) -> dict:
        """pairs.json: every pair's diagnostics."""
        return {"database": self.database, "pairs": [p.to_json() for p in self.pairs]}

    def focal_rows(self) -> list[FocalRow]:
        """The rows of focals.png."""
        truth = self.truth_focal or {}
        return [FocalRow(n, status_code(im.focal_status), im.focal_init, _fin(im.focal_sigma, 6),
                         default_focal(im.width, im.height), im.focal_final, truth.get(n))
                for n, im in self.images.items()]

    def write(self, output: Path) -> Path:
        """OUTPUT/focals.png, OUTPUT/pairs.json and OUTPUT/report.json (last: it names the others), each
        replaced whole; the report's path."""
        output = Path(output)
        png = draw_focals(self.focal_rows(), output / FOCALS_NAME, title=_chart_title(self))
        self.focals_png = None if png is None else str(png)
        write_json(output / PAIRS_NAME, self.pairs_json())
        return write_json(output / REPORT_NAME, self.to_json())


def _chart_title(report: Report) -> str:
    where = f"scene {report.scene}: " if report.scene is not None else ""
    after = "and after mapping (the model's)" if report.made_model else "(no model: calibrate)"
    return f"{where}focal length of each image before mapping (from the pairs) {after}"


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
    command: Command = Command.INIT
    options_file: str | None = None
    skipped: dict[str, str] = field(default_factory=dict)  # image files not used, and why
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

    @property
    def made_model(self) -> bool:
        return any(r is not None and r.made_model for r in self.scenes)

    @property
    def trusted_focals(self) -> int:
        return sum(r.trusted_focals for r in self.scenes if r is not None)

    @property
    def trusted_final_focals(self) -> int:
        return sum(r.trusted_final_focals for r in self.scenes if r is not None)

    def summary(self) -> dict:
        made = [r for r in self.scenes if r is not None and r.made_model]
        return {**_versions(self.command, self.options_file),
                "images": self.num_images, "scenes": len(self.split.scenes),
                "models": [None if r is None else r.model_path for r in self.scenes],
                "registered": sum(r.registered_images for r in made) if made else None,
                "points": sum(r.points3D for r in made) if made else None,
                "trusted_focal": self.trusted_focals,
                "trusted_focal_final": self.trusted_final_focals if made else None,
                "focal_status": _counts(status_code(im.focal_status) for im in self.images.values()),
                "skipped": self.skipped, "left_out": self.split.left_out,
                "outputs": {"folder": self.output, "database": self.database, "backup": self.backup,
                            "report": str(Path(self.output) / REPORT_NAME),
                            "scenes": [str(Path(self.output) / f"scene{i}") for i in range(len(self.scenes))],
                            "overview_png": (self.export or {}).get("png")}}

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
        out = {"summary": self.summary(), "database": self.database, "backup": self.backup, "output": self.output,
               "matching": self.matching, **_split_json(self.split, per_scene), "images": images,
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
                 selection: Selection | None = None, final_sigmas: dict[int, CameraSigma] | None = None,
                 best_model=None, command: Command = Command.INIT,
                 options_file: str | Path | None = None) -> Report:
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
        if fin is not None and best_model is not None and any(
                im.name == name and im.has_pose for im in best_model.images.values()):
            per_image[name].final_sigma = (final_sigmas or {}).get(fin.camera_id)
    geometry = {(p.name1, p.name2): p for p in lens.geometries}
    distortion = {(d.name1, d.name2): d for d in lens.pairs}
    pair_summaries = []
    for e in calibration.pairs:
        g = geometry.get((e.name1, e.name2))
        pair_summaries.append(PairSummary(e, g.fit.rms_sampson_px if g else math.nan,
                                          g.homography_ratio if g else math.nan, distortion.get((e.name1, e.name2))))
    index = max(model_summaries, key=lambda i: model_summaries[i].num_reg_images, default=None)
    best = None if index is None else model_summaries[index]
    return Report(
        database=str(database), backup=None if backup is None else str(backup), output=str(output),
        images=per_image, pairs=pair_summaries, camera_sharing=list(calibration.sharing), lens_sharing=lens.notes,
        camera_groups=[g for g in calibration.groups if len(g) > 1], seed=seed,
        models={str(i): m.totals() for i, m in model_summaries.items()},
        registered_images=0 if best is None else best.num_reg_images, num_images=len(images),
        points3D=0 if best is None else best.num_points3D,
        mean_reprojection_error=None if best is None else best.mean_reprojection_error, options=options,
        selection=selection, command=command, model_index=index,
        options_file=None if options_file is None else str(options_file))


