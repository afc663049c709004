"""`colmap-hartley init`: from a COLMAP database (or a folder of images) to a full reconstruction.

Stages, each a function, timed in the report:
  1. prepare   the database: checked, backed up, features and matches computed where missing;
  2. pairs     robust F of every verified pair (`fundamental`);
  3. calibrate Hartley's focal lengths per pair, one per image or shared camera (`calibration`);
  4. seed      the initial pair, its pose from E = K2^T F K1 and its points (`initial_pair`);
  5. write     the focal lengths into the database (one transaction) and the two-view model;
  6. map       COLMAP's incremental (or global) mapper continues from that model;
  7. export    points.ply, points.png and report.json.

pycolmap is reached only through `database`, `features` and `mapping`.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from colmap_hartley import calibration, database, features, fundamental, hartley, initial_pair, mapping
from colmap_hartley.options import InitOptions, as_dict

logger = logging.getLogger(__name__)

REPORT_NAME = "report.json"


class InitError(RuntimeError):
    """A problem with the user's input that stops the run: the message says what to do."""


@dataclass
class Timings:
    stages: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str):
        t0 = time.perf_counter()
        logger.info("stage %s", name)
        try:
            yield
        finally:
            self.stages[name] = round(time.perf_counter() - t0, 3)


@dataclass
class PairData:
    name1: str
    name2: str
    x1: np.ndarray  # [n, 2] inlier keypoints (pixels, COLMAP convention)
    x2: np.ndarray
    idx1: np.ndarray  # [n] keypoint indices
    idx2: np.ndarray
    F: np.ndarray
    stats: dict


# ------------------------------------------------------------------------------------- 1. prepare


MARKER_NAME = ".colmap-hartley"


def _prepare_output(output: Path, overwrite: bool) -> None:
    """Refuse to write into a folder with content that is not an earlier (or interrupted) run's."""
    if output.exists() and not output.is_dir():
        raise InitError(f"output {output} exists and is not a folder")
    if output.exists() and any(output.iterdir()):
        ours = (output / MARKER_NAME).exists() or (output / REPORT_NAME).exists()
        if not (ours or overwrite):
            raise InitError(f"output folder {output} is not empty and holds no earlier colmap-hartley run; "
                            "choose another --output or pass --overwrite")
        for child in output.iterdir():  # only what a run writes
            if child.is_dir() and (child.name in ("init", "sparse") or child.name.startswith("sparse-try")):
                shutil.rmtree(child)
    output.mkdir(parents=True, exist_ok=True)
    (output / MARKER_NAME).write_text("written by colmap-hartley init; its outputs here may be replaced\n")


def advance_bar(bar: tqdm, done: int, total: int) -> None:
    """Move a tqdm bar to `done` of `total` (callbacks report totals, not increments)."""
    bar.total = total
    bar.update(done - bar.n)


def resolve_features(image_path: Path, fo) -> tuple[int, int]:
    """SIFT's first octave and feature cap: as configured, or for "auto" by the images' size and
    number (see `FeatureOptions`)."""
    if fo.first_octave != "auto":
        return int(fo.first_octave), fo.max_num_features
    count = len(features.list_images(image_path))
    if count <= fo.few_images:
        n = max(fo.max_num_features, fo.few_images_max_num_features)
        logger.info("%d images: SIFT first octave -1 and up to %d features (every match counts)", count, n)
        return -1, n
    side = features.typical_max_side(image_path)
    octave = -1 if side is not None and side <= fo.upsample_max_side else 0
    logger.info("SIFT first octave %d (images of about %s px)", octave, side)
    return octave, fo.max_num_features


def prepare_database(db_path: Path, image_path: Path | None, options: InitOptions,
                     progress: bool = False) -> Path | None:
    """Check (or create) the database, back it up, and compute what is missing. Returns the backup."""
    backup = None
    if db_path.exists():
        database.check_database(db_path)
        backup = database.backup_database(db_path)
        logger.info("backup of the database: %s", backup)
    else:
        if image_path is None:
            raise InitError(f"database {db_path} does not exist; pass --image_path to create it from images")
        if not db_path.parent.is_dir():
            raise InitError(f"the folder of {db_path} does not exist")
    if image_path is not None:
        if not image_path.is_dir():
            raise InitError(f"image folder {image_path} does not exist")
        if not features.list_images(image_path):
            raise InitError(f"no images in {image_path} (looked for JPEG, PNG, TIFF ... files)")
        fo = options.features
        first_octave, max_num_features = resolve_features(image_path, fo)
        bar = tqdm(desc="features", unit="image", disable=not progress)
        advance = lambda done, total: advance_bar(bar, done, total)  # noqa: E731
        try:
            skipped = features.ensure_features(
                db_path, image_path, camera_mode=fo.camera_mode, camera_model=fo.camera_model,
                max_num_features=max_num_features, first_octave=first_octave,
                max_image_size=fo.max_image_size, num_threads=options.num_threads,
                on_progress=advance if progress else None)
        finally:
            bar.close()
        for name in skipped:
            logger.warning("skipped unreadable image %s", name)
        mo = options.matching
        bar = tqdm(desc="matching", unit="pair", disable=not progress)
        try:
            features.ensure_matches(
                db_path, strategy=mo.strategy, exhaustive_max_images=mo.exhaustive_max_images,
                sequential_overlap=mo.sequential_overlap, vocab_tree_path=mo.vocab_tree_path or None,
                num_threads=options.num_threads, seed=options.seed,
                on_progress=(lambda done, total: advance_bar(bar, done, total)) if progress else None)
        finally:
            bar.close()
    return backup


# --------------------------------------------------------------------------------------- 2. pairs


def estimate_pairs(db_path: Path, images: dict[str, database.ImageRecord], options: InitOptions,
                   progress: bool) -> list[PairData]:
    """Robust F of every verified pair, from its verified matches."""
    verified = database.read_verified_pairs(db_path, min_inliers=options.fundamental.min_matches)
    if not verified:
        raise InitError("no verified image pairs in the database: the images do not overlap enough, "
                        "or matching has not been run (pass --image_path)")
    keypoints = database.read_keypoints(db_path, list(images))
    fo = options.fundamental
    out = []
    for pm in tqdm(verified, desc="pairs", unit="pair", disable=not progress):
        im1, im2 = images[pm.name1], images[pm.name2]
        x1 = keypoints[pm.name1][pm.matches[:, 0]]
        x2 = keypoints[pm.name2][pm.matches[:, 1]]
        est = fundamental.estimate_fundamental(
            x1, x2, max_error=fo.max_error, confidence=fo.confidence, max_iters=fo.max_iters,
            method=fo.method, seed=options.seed, pp1=database.principal_point(im1),
            pp2=database.principal_point(im2))
        if not est.ok:
            logger.debug("pair %s / %s: %s", pm.name1, pm.name2, est.status)
            continue
        m = est.inlier_mask
        stats = {**est.stats, "homography_ratio": initial_pair.homography_ratio(x1[m], x2[m], fo.max_error)}
        out.append(PairData(pm.name1, pm.name2, x1[m], x2[m], pm.matches[m, 0], pm.matches[m, 1], est.F,
                            stats))
    if not out:
        raise InitError("no pair has a usable fundamental matrix (too few consistent matches)")
    return out


# ----------------------------------------------------------------------------------- 3. calibrate


def _image_inputs(images: dict[str, database.ImageRecord], shared_db_cameras: bool) -> dict:
    counts: dict[int, int] = {}
    for rec in images.values():
        counts[rec.camera_id] = counts.get(rec.camera_id, 0) + 1
    return {
        name: calibration.ImageInput(
            name=name, width=rec.width, height=rec.height, pp=tuple(database.principal_point(rec)),
            camera_key=rec.camera_id if (shared_db_cameras and counts[rec.camera_id] > 1) else None,
            prior_focal=database.focal_length(rec) if rec.has_prior_focal_length else None)
        for name, rec in images.items()
    }


# ---------------------------------------------------------------------------------------- 4. seed


def default_focal(width: int, height: int) -> float:
    """COLMAP's starting focal length for a camera without EXIF."""
    return 1.2 * max(width, height)


def seed_focal(calib: calibration.Calibration, images_in: dict, name: str) -> float:
    f = calib.images[name].focal
    return f if f is not None else default_focal(images_in[name].width, images_in[name].height)


def choose_seed(pairs: list[PairData], calib: calibration.Calibration, images_in: dict,
                options: InitOptions, max_candidates: int = 40) -> tuple[initial_pair.SeedCandidate | None, list]:
    """The best seed among the pairs with the most inliers. Unknown focal lengths take COLMAP's
    default guess, and halve the pair's score each: a known calibration is worth more than a few
    more points, but not more than a usable triangulation angle (sacre_coeur: the only pair of
    known focal lengths had a 1-degree angle and gave a worse model than a 2-degree pair of guesses)."""
    po = options.initial_pair
    min_inliers, min_angle = po.min_inliers, po.min_triangulation_angle
    if len(images_in) == 2:
        # The seed is the whole result: any sound pose beats no model (lund 01/02: 0.9 degrees).
        min_inliers, min_angle = min(min_inliers, 15), min(min_angle, 0.25)
    evaluated = []
    for p in sorted(pairs, key=lambda p: -len(p.x1))[:max_candidates]:
        K1 = hartley.intrinsics(seed_focal(calib, images_in, p.name1), images_in[p.name1].pp)
        K2 = hartley.intrinsics(seed_focal(calib, images_in, p.name2), images_in[p.name2].pp)
        cand = initial_pair.evaluate_pair(
            p.name1, p.name2, p.F, p.x1, p.x2, p.idx1, p.idx2, K1, K2, min_inliers=min_inliers,
            min_angle_deg=min_angle, max_homography_ratio=po.max_homography_ratio,
            max_error=options.fundamental.max_error, h_ratio=p.stats.get("homography_ratio"))
        cand.score *= 0.5 ** sum(calib.images[n].focal is None for n in (p.name1, p.name2))
        evaluated.append(cand)
    return initial_pair.choose(evaluated), evaluated


# ------------------------------------------------------------------------------------ entry point


def _pair_report(e: calibration.PairEstimate, stats: dict) -> dict:
    fin = lambda v: None if not np.isfinite(v) else round(float(v), 6)  # noqa: E731
    return {"image1": e.name1, "image2": e.name2, "inliers": e.num_inliers, "status": e.status,
            "conditioning": fin(e.conditioning), "f1": fin(e.f1), "f2": fin(e.f2),
            "sigma1": fin(e.sigma1), "sigma2": fin(e.sigma2), "resample_ok_fraction": round(e.ok_fraction, 3),
            "pp_sensitivity1": fin(e.pp_sensitivity[0]), "pp_sensitivity2": fin(e.pp_sensitivity[1]),
            "rms_sampson_px": fin(stats.get("rms_sampson_px", np.nan)),
            "homography_ratio": fin(stats.get("homography_ratio", np.nan))}


def init(db_path: str | Path, *, image_path: str | Path | None = None, output: str | Path = "hartley",
         options: InitOptions | None = None, overwrite: bool = False, progress: bool = True) -> dict:
    """Run the whole stage; returns the report (also written to OUTPUT/report.json)."""
    options = options or InitOptions()
    db_path, output = Path(db_path), Path(output)
    image_path = Path(image_path) if image_path is not None else None
    timings = Timings()
    t_start = time.perf_counter()
    _prepare_output(output, overwrite)
    with timings.stage("prepare"):
        backup = prepare_database(db_path, image_path, options, progress)
        images = database.read_images(db_path)
        if not images:
            raise InitError(f"database {db_path} holds no images; pass --image_path to import them")
        if len(images) < 2:
            raise InitError(f"database {db_path} holds one image only; two or more are needed")
        kp = database.read_keypoints(db_path, list(images))
        if all(len(v) == 0 for v in kp.values()):
            raise InitError("the database has no keypoints; pass --image_path so that features are extracted")
    with timings.stage("pairs"):
        pairs = estimate_pairs(db_path, images, options, progress)
    with timings.stage("calibrate"):
        images_in = _image_inputs(images, shared_db_cameras=True)
        calib = calibration.calibrate(
            [calibration.PairInput(p.name1, p.name2, p.F, p.x1, p.x2, p.stats["homography_ratio"])
             for p in pairs], images_in,
            options.calibration)
    unknown = sorted(n for n, f in calib.images.items() if f.focal is None)
    if unknown:
        logger.warning("%d of %d images have no identifiable focal length (their pairs are degenerate or "
                       "ill-conditioned, see report.json); they keep COLMAP's default guess 1.2 x max(w, h) "
                       "and its bundle adjustment decides", len(unknown), len(images))
    with timings.stage("seed"):
        seed, evaluated = choose_seed(pairs, calib, images_in, options)
    if seed is None:
        why = "; ".join(f"{c.name1}/{c.name2}: {c.verdict}" for c in evaluated[:3]) or "no pair"
        if len(images) == 2:
            raise InitError(f"the two images give no usable relative pose ({why})")
        logger.warning("no pair is fit to seed the model (%s); COLMAP chooses its own initial pair", why)
    with timings.stage("write"):
        # Groups of several images share one database camera, so that mapping keeps one focal.
        for group in calib.groups:
            if len(group) > 1 and len({images[n].camera_id for n in group}) > 1:
                database.share_camera(db_path, group)
        images = database.read_images(db_path)
        focals = {images[n].camera_id: f.focal for n, f in calib.images.items()
                  if f.focal is not None and f.status != "prior"}
        skipped = database.write_focal_lengths(db_path, focals, set_prior=False)
        if skipped:
            logger.info("cameras with a user prior were kept: %s", skipped)
        rec = None
        if seed is not None:
            well_conditioned = min(
                (e.conditioning for e in calib.pairs if {e.name1, e.name2} == {seed.name1, seed.name2}),
                default=0.0) >= options.initial_pair.refine_focal_min_conditioning
            # With two images the two-view model is the result: its bundle adjustment refines the
            # focal lengths where the pair determines them, two free ones when well conditioned,
            # one shared one (far better constrained) when the images are one camera and the pair
            # gave none. A shared focal the pair did give is kept (unless well conditioned): on the
            # three good adjacent fountain pairs (conditioning 0.02-0.04) the fit of Hartley's two
            # estimates was 0.1-0.6 % off, the two-view BA with the principal point at the centre
            # 0.6-2.1 %.
            shared = (images[seed.name1].camera_id == images[seed.name2].camera_id
                      and calib.images[seed.name1].focal is None)
            rec = mapping.build_two_view_reconstruction(
                db_path, seed.name1, seed.name2, seed_focal(calib, images_in, seed.name1),
                seed_focal(calib, images_in, seed.name2),
                seed.R, seed.t, seed.points3D, seed.idx1, seed.idx2,
                refine_focal=len(images) == 2 and (well_conditioned or shared), num_threads=options.num_threads)
            mapping.write_reconstruction(rec, output / "init")
    with timings.stage("map"):
        models = run_mapping(db_path, image_path, output, rec, images, options, progress)
    with timings.stage("export"):
        report = build_report(db_path, backup, output, images, calib, pairs, seed, evaluated, models, options)
        best = max(models.items(), key=lambda kv: kv[1].num_reg_images(), default=None)
        if best is not None:
            report["export"] = export_model(best[1], output, options)
    report["timings_s"] = {**timings.stages, "total": round(time.perf_counter() - t_start, 3)}
    (output / REPORT_NAME).write_text(json.dumps(report, indent=2))
    return report


def run_mapping(db_path: Path, image_path: Path | None, output: Path, init_rec, images, options: InitOptions,
                progress: bool) -> dict:
    """Continue from the two-view model; every model is written to OUTPUT/sparse/<i>."""
    mo = options.mapping
    sparse = output / "sparse"
    if len(images) == 2:
        # Nothing to add: the two-view model is the reconstruction (COLMAP itself gives none here).
        mapping.write_reconstruction(init_rec, sparse / "0")
        return {0: init_rec}
    image_dir = image_path if image_path is not None else db_path.parent
    constant = sorted({r.camera_id for r in images.values() if r.has_prior_focal_length})
    if mo.mapper == "global":
        return mapping.global_mapping(db_path, image_dir, sparse, num_threads=options.num_threads,
                                      seed=options.seed, refine_focal_length=mo.refine_focal_length,
                                      min_model_size=mo.min_model_size)
    if mo.mapper != "incremental":
        raise ValueError(f"Unknown mapper: {mo.mapper!r}")
    kwargs = dict(num_threads=options.num_threads, seed=options.seed,
                  abs_pose_min_num_inliers=mo.abs_pose_min_num_inliers, min_model_size=mo.min_model_size,
                  refine_focal_length=mo.refine_focal_length, multiple_models=mo.multiple_models,
                  constant_camera_ids=constant)

    def attempt(name: str, out: Path, tri_angle: float, own_seed: bool) -> dict:
        bar = tqdm(total=len(images), initial=2 if own_seed else 0, desc=f"mapping ({name})", unit="image",
                   disable=not progress)
        try:
            if own_seed:
                return mapping.continue_incremental(
                    db_path, image_dir, output / "init", out, on_image_registered=lambda: bar.update(1),
                    overwrite=True, min_tri_angle=tri_angle, **kwargs)
            return mapping.incremental_from_scratch(
                db_path, image_dir, out, options=mapping.incremental_options(min_tri_angle=tri_angle, **kwargs),
                on_image_registered=lambda: bar.update(1))
        finally:
            bar.close()

    def quality(models: dict) -> tuple:
        best = max(models.values(), key=lambda m: m.num_reg_images(), default=None)
        if best is None:
            return (0, 0.0)
        return (best.num_reg_images(), -(best.compute_mean_reprojection_error() or 0.0))

    # Our seed first. When images are left out: the same with points triangulated from smaller
    # angles (forward motion: lund 15/29 -> 29/29), then COLMAP choosing its own seed from our
    # calibration (sacre_coeur: 9/10 -> 10/10). The most complete model wins.
    attempts = []
    if init_rec is not None:
        attempts.append(("seed", mo.min_tri_angle, True))
        if mo.relaxed_tri_angle < mo.min_tri_angle:
            attempts.append(("seed, small angles", mo.relaxed_tri_angle, True))
    attempts.append(("COLMAP's seed", mo.min_tri_angle, False))
    models, best_dir = {}, None
    for i, (name, tri, own) in enumerate(attempts):
        if i and quality(models)[0] > (1.0 - mo.retry_unregistered) * len(images) - 1e-9:
            break
        if i:
            logger.info("%d of %d images registered: mapping again (%s)", quality(models)[0], len(images), name)
        out = sparse if i == 0 else output / f"sparse-try{i}"
        result = attempt(name, out, tri, own)
        if quality(result) > quality(models):
            if best_dir is not None and best_dir != out:
                shutil.rmtree(best_dir, ignore_errors=True)
            models, best_dir = result, out
        else:
            shutil.rmtree(out, ignore_errors=True)
    if best_dir is not None and best_dir != sparse:
        shutil.rmtree(sparse, ignore_errors=True)
        best_dir.rename(sparse)
    return models


def export_model(rec, output: Path, options: InitOptions) -> dict:
    from colmap_hartley import export

    out = {"ply": str(output / "points.ply"), "num_points": export.write_ply(rec, output / "points.ply")}
    if options.export.render:
        png = output / "points.png"
        export.render_png(rec, png, width=options.export.width, height=options.export.height)
        out["png"] = str(png) if png.exists() else None
    return out


def build_report(db_path, backup, output, images, calib, pairs, seed, evaluated, models, options) -> dict:
    summaries = {i: mapping.model_summary(rec) for i, rec in models.items()}
    final = {}
    for i in sorted(summaries, key=lambda k: -summaries[k]["num_reg_images"]):
        for name, v in summaries[i]["images"].items():
            final.setdefault(name, v["focal"])
    per_image = {}
    for name, rec in images.items():
        f = calib.images[name]
        per_image[name] = {
            "camera_id": rec.camera_id, "width": rec.width, "height": rec.height,
            "focal_init": None if f.focal is None else round(f.focal, 3),
            "focal_status": f.status,
            "focal_sigma": None if not np.isfinite(f.sigma) else round(f.sigma, 5),
            "focal_sigma_noise": None if not np.isfinite(f.sigma_noise) else round(f.sigma_noise, 5),
            "focal_pairs": f.num_pairs,
            "focal_final": None if name not in final else round(final[name], 3),
            "registered": name in final,
        }
    stats = {(p.name1, p.name2): p.stats for p in pairs}
    best = max(summaries.values(), key=lambda s: s["num_reg_images"], default=None)
    return {
        "database": str(db_path), "backup": None if backup is None else str(backup), "output": str(output),
        "images": per_image,
        "pairs": [_pair_report(e, stats.get((e.name1, e.name2), {})) for e in calib.pairs],
        "camera_sharing": calib.sharing, "camera_groups": [g for g in calib.groups if len(g) > 1],
        "initial_pair": None if seed is None else {
            "image1": seed.name1, "image2": seed.name2, "points": len(seed.points3D),
            "median_triangulation_angle_deg": round(seed.median_angle_deg, 3),
            "homography_ratio": round(seed.homography_ratio, 3),
            "why": "the best score (points x angle^2 x (1 - homography ratio), halved for each unknown "
                   "focal) among the pairs with the most inliers"},
        "initial_pair_candidates": [{"image1": c.name1, "image2": c.name2, "verdict": c.verdict,
                                     "score": round(c.score, 3)} for c in evaluated[:10]],
        "models": {str(i): {k: v for k, v in s.items() if k != "images"} for i, s in summaries.items()},
        "registered_images": 0 if best is None else best["num_reg_images"],
        "num_images": len(images),
        "points3D": 0 if best is None else best["num_points3D"],
        "mean_reprojection_error": None if best is None else best["mean_reprojection_error"],
        "options": as_dict(options),
    }
