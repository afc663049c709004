"""Each stage of a run as one call: the stage module's function with the run's options, its progress
bar, its log lines and the checks that turn a stage's empty result into a clear `InitError`."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from colmap_hartley import initial_pair, scenes
from colmap_hartley.calibrate import focal_lengths, pair_focals, pairs
from colmap_hartley.calibrate import stage as calibrate_stage
from colmap_hartley.colmap import database, features, mapping, matching, models, two_view
from colmap_hartley.colmap.conventions import default_focal
from colmap_hartley.export.ply import write_ply
from colmap_hartley.export.worker import RenderWorker, render_png
from colmap_hartley.options import InitOptions
from colmap_hartley.parallel import PairMap
from colmap_hartley.prepare import InitError
from colmap_hartley.selection import stage as model_selection
from colmap_hartley.selection.cameras import reassign_cameras
from colmap_hartley.selection.uncertainty import CameraSigma, model_sigmas, pp_priors
from colmap_hartley.timing import progress_bar

logger = logging.getLogger("colmap_hartley.pipeline")


def extract_features(db_path: Path, image_path: Path, options: InitOptions, progress: bool) -> features.Extraction:
    """Features for the images that have none; each file that could not be used is one warning."""
    with progress_bar("features", "image", progress) as advance:
        result = features.extract(db_path, image_path, options.features, num_threads=options.num_threads,
                                  on_progress=advance, lock_timeout=options.lock_timeout)
    for name, skip in result.skipped.items():
        logger.warning("skipped %s: %s", name, skip.text)
    return result


def match_images(db_path: Path, options: InitOptions, progress: bool) -> matching.Matched:
    with progress_bar("matching", "pair", progress) as advance:
        return matching.match(db_path, options.matching, num_threads=options.num_threads, seed=options.seed,
                              on_progress=advance, lock_timeout=options.lock_timeout)


def read_database(db_path: Path, options: InitOptions) -> database.Snapshot:
    """The snapshot every later stage reads, and the checks that it is enough to work with."""
    snap = database.read_snapshot(db_path, min_matches=options.fundamental.min_matches)
    if not snap.images:
        raise InitError(f"database {db_path} holds no images; pass --image_path to import them")
    if len(snap.images) < 2:
        raise InitError(f"database {db_path} holds one image only; two or more are needed")
    if all(len(v) == 0 for v in snap.keypoints.values()):
        raise InitError("the database has no keypoints; pass --image_path so that features are extracted")
    if not snap.pairs:
        raise InitError("no verified image pairs in the database: the images do not overlap enough, "
                        "or matching has not been run (pass --image_path)")
    return snap


def group_into_scenes(db_path: Path, snap: database.Snapshot, options: InitOptions) -> scenes.SceneSplit:
    """The images grouped into scenes by their verified pairs (`scenes`); InitError when no group
    can make a model."""
    names = sorted(snap.images)
    links = [scenes.Link(*row) for row in database.read_pair_graph(db_path)]
    if not options.scenes.enabled or not links:
        # Without two-view geometries (matches imported unverified), COLMAP's mapper sees the database whole.
        return scenes.SceneSplit([scenes.Scene(names, len(snap.pairs), 0)], {})
    result = scenes.split_scenes(names, links, options.scenes,
                                 num_keypoints={n: len(k) for n, k in snap.keypoints.items()})
    for name, why in result.left_out.items():  # the summary names them; the split's line counts them
        logger.info("left out %s: %s", name, why)
    for link in result.rejected_links:
        logger.info("not followed: %s", link["why"])
    if not result.scenes:
        reasons = "; ".join(f"{n}: {w}" for n, w in list(result.left_out.items())[:3])
        raise InitError(f"no two images share enough verified matches to make a model ({reasons})")
    if len(result.scenes) > 1:
        logger.info("%d scenes: %s", len(result.scenes), ", ".join(f"{len(s.images)} images" for s in result.scenes))
    return result


def fundamentals(snap: database.Snapshot, options: InitOptions, progress: bool,
                   pool: PairMap | None = None) -> list[pairs.PairGeometry]:
    out = pairs.estimate_pairs(snap, options.fundamental, seed=options.seed, progress=progress, pool=pool)
    if not out:
        raise InitError("no pair has a usable fundamental matrix (too few consistent matches)")
    return out


def image_inputs(images: dict[str, database.ImageRecord]) -> dict[str, pair_focals.ImageInput]:
    """What calibration needs of each image; images already sharing a database camera stay together."""
    counts: dict[int, int] = {}
    for rec in images.values():
        counts[rec.camera_id] = counts.get(rec.camera_id, 0) + 1
    return {
        name: pair_focals.ImageInput(
            name=name, width=rec.width, height=rec.height, pp=tuple(database.principal_point(rec)),
            camera_key=rec.camera_id if counts[rec.camera_id] > 1 else None,
            prior_focal=database.focal_length(rec) if rec.has_prior_focal_length else None)
        for name, rec in images.items()
    }


def calibrate_cameras(snap: database.Snapshot, observed: list[pairs.PairGeometry],
              images_in: dict[str, pair_focals.ImageInput], options: InitOptions,
              progress: bool, pool: PairMap | None = None) -> calibrate_stage.LensCalibration:
    """Distortion per image (for radial camera models), then the focal lengths (`lens`)."""
    result = calibrate_stage.calibrate(snap, observed, images_in, options.calibration, options.fundamental,
                            options.distortion, seed=options.seed, progress=progress, pool=pool)
    calib = result.calibration
    unknown = sorted(n for n, f in calib.images.items() if f.focal is None)
    if unknown:
        logger.warning("%d of %d images have no identifiable focal length (degenerate or ill-conditioned pairs): "
                       "they start from COLMAP's guess, 1.2 x max(w, h)", len(unknown), len(images_in))
    return result


def _seed_focal_of(calib: focal_lengths.Calibration, images_in: dict) -> Callable[[str], float]:
    def focal(name: str) -> float:
        f = calib.images[name].focal
        return f if f is not None else default_focal(images_in[name].width, images_in[name].height)
    return focal


def choose_initial_pair(geometries: list[pairs.PairGeometry], calib: focal_lengths.Calibration, images_in: dict,
                options: InitOptions) -> initial_pair.SeedChoice:
    choice = initial_pair.choose_seed(
        geometries, focal_of=lambda n: calib.images[n].focal, pp_of=lambda n: images_in[n].pp,
        default_focal_of=lambda n: default_focal(images_in[n].width, images_in[n].height),
        num_images=len(images_in), options=options.initial_pair, max_error=options.fundamental.max_error)
    if choice.seed is None:
        why = "; ".join(f"{c.name1}/{c.name2}: {c.verdict_text}" for c in choice.candidates[:3]) or "no pair"
        if len(images_in) == 2:
            raise InitError(f"the two images give no usable relative pose ({why})")
        logger.warning("no pair is fit to seed the model (%s); COLMAP chooses its own initial pair", why)
    return choice


@dataclass
class Written:
    """What the write stage put into the database."""

    focals: int  # images whose focal length was written
    priors: int  # cameras marked has_prior_focal_length (write.mark_priors)
    kept: int  # cameras whose prior (the user's) was kept


def write_cameras(db_path: Path, result: calibrate_stage.LensCalibration, options: InitOptions, *,
                  mark_priors: bool) -> tuple[dict[str, database.ImageRecord], Written]:
    """Shared cameras, focal lengths and radial distortion (k1) into the database, one transaction;
    with `mark_priors` and write.mark_priors, the cameras whose focal is "ok" marked as priors.
    The images as they are now, and the counts."""
    calib = result.calibration
    prior = focal_lengths.FocalStatus.PRIOR
    focals = {n: f.focal for n, f in calib.images.items() if f.focal is not None and f.status is not prior}
    k1 = {n: v.k1 for n, v in result.lenses.items() if calib.images[n].status is not prior}
    trusted = [n for n, f in calib.images.items() if f.status is focal_lengths.FocalStatus.OK] \
        if mark_priors and options.write.mark_priors else []
    before = {rec.camera_id for rec in database.read_images(db_path).values() if rec.has_prior_focal_length}
    skipped, images = database.write_calibration(db_path, calib.groups, focals, k1, mark_priors=trusted,
                                                 timeout=options.lock_timeout)
    if skipped:
        logger.info("cameras with a user prior were kept: %s", skipped)
    marked = {rec.camera_id for rec in images.values() if rec.has_prior_focal_length} - before
    return images, Written(len(focals), len(marked), len(skipped))


def build_seed_model(db_path: Path, snap: database.Snapshot, images: dict[str, database.ImageRecord],
                     choice: initial_pair.SeedChoice, calib: focal_lengths.Calibration, images_in: dict,
                     output: Path, options: InitOptions) -> pycolmap.Reconstruction | None:
    """The two-view model of the seed, bundle-adjusted, written to OUTPUT/init."""
    seed = choice.seed
    if seed is None:
        return None
    well_conditioned = min(
        (e.conditioning for e in calib.pairs if {e.name1, e.name2} == {seed.name1, seed.name2}),
        default=0.0) >= options.initial_pair.refine_focal_min_conditioning
    # With two images the two-view model is the result: its bundle adjustment refines the focal
    # lengths where the pair determines them, two free ones when well conditioned, one shared one
    # (far better constrained) when the images are one camera and the pair gave none. A shared
    # focal the pair did give is kept (unless well conditioned): docs/measurements.md, "Seed and mapping".
    shared = (images[seed.name1].camera_id == images[seed.name2].camera_id
              and calib.images[seed.name1].focal is None)
    focal = _seed_focal_of(calib, images_in)
    pair = two_view.TwoViewSeed(seed.name1, seed.name2, focal(seed.name1), focal(seed.name2), seed.R, seed.t,
                                seed.points3D, seed.idx1, seed.idx2)
    rec = two_view.build_two_view_reconstruction(
        db_path, pair, options.mapping, refine_focal=len(images) == 2 and (well_conditioned or shared),
        num_threads=options.num_threads, images=images, keypoints=snap.keypoints, lock_timeout=options.lock_timeout)
    models.write_reconstruction(rec, output / "init")
    return rec


def write_split(db_path: Path, model: pycolmap.Reconstruction, *, timeout: float) -> pycolmap.Reconstruction:
    """The cameras the selection split, into the database (one transaction per shared camera); the
    model with the database's new camera ids, so that COLMAP's mapper can continue from it."""
    db = database.read_images(db_path)
    by_db_camera: dict[int, list] = {}
    for im in model.images.values():
        by_db_camera.setdefault(db[im.name].camera_id, []).append(im)
    cameras, camera_of = {}, {}
    for ims in by_db_camera.values():
        if len({im.camera_id for im in ims}) > 1:
            ids = database.split_camera(db_path, [im.name for im in ims], timeout=timeout)
            for im in ims:
                camera_of[im.image_id] = ids[im.name]
                cameras[ids[im.name]] = model.cameras[im.camera_id]
    return reassign_cameras(model, cameras, camera_of)


def select_after_mapping(db_path: Path, output: Path, result: mapping.MappingResult, options: InitOptions,
           names: list[str], restrict: bool = False) -> model_selection.Selection | None:
    """After mapping: split shared cameras and free principal points where the data ask for it, on the
    largest model (`selection`), which is rewritten in OUTPUT/sparse/<i>. None when not run. `names`:
    the scene's images (with `restrict`, the only ones the mapper may add)."""
    best = result.best
    if not options.selection.enabled or best is None or len(names) < 3:
        return None
    index = next(i for i, m in result.models.items() if m is best)
    sel = model_selection.select_model(best, options.selection, num_threads=options.num_threads, seed=options.seed,
                                 write_split=lambda m: write_split(db_path, m, timeout=options.lock_timeout),
                                 db_path=db_path, image_names=names if restrict else ())
    for d in sel.decisions:
        logger.info("model selection, %s: %s (%s)", d.what, d.choice, d.why)
    result.models[index] = sel.model
    models.write_reconstruction(sel.model, output / "sparse" / str(index))
    return sel


def final_sigmas(result: mapping.MappingResult, chosen: model_selection.Selection | None,
                 options: InitOptions) -> dict[int, CameraSigma]:
    """Each camera's focal (and freed principal point's) sigma in the largest model: what to trust after
    mapping (`selection.uncertainty`)."""
    best = result.best
    if best is None or best.num_reg_images() < 2:
        return {}
    freed = set(chosen.freed) if chosen is not None else set()
    sigmas = model_sigmas(best, options.selection, num_threads=options.num_threads, free_principal_points=freed,
                          pp_prior=pp_priors(best, options.calibration),
                          model_spread=chosen.focal_spread() if chosen is not None else None, seed=options.seed)
    bound = options.calibration.max_claim_sigma  # the same promise as "ok" before mapping
    # Two views hold the principal points fixed (they cannot separate them from the pose), so the sigma
    # leaves them out: on the rendered bench 3 of 10 two-view values under 2 % were within 2 sigma
    views = best.num_reg_images() >= options.selection.pp_min_images
    return {c: dataclasses.replace(s, trusted=views and s.focal <= bound) for c, s in sigmas.items()}


def export_model(rec: pycolmap.Reconstruction, output: Path, options: InitOptions, caption: list[str] = (),
                 worker: RenderWorker | None = None) -> dict:
    """points.ply and points.png (with `caption` lines written on it) of the model."""
    out = {"ply": str(output / "points.ply"), "num_points": write_ply(rec, output / "points.ply")}
    if options.export.render:
        png = output / "points.png"
        render_png(rec, png, width=options.export.width, height=options.export.height, caption=caption,
                   worker=worker)
        out["png"] = str(png) if png.exists() else None
    return out


def caption(scene: int, num_scenes: int, rec: pycolmap.Reconstruction, names: list[str],
             left_out: dict[str, str]) -> list[str]:
    """What points.png says: the scene, its photos and what was registered; the photos left out."""
    head = f"scene {scene} of {num_scenes}: " if num_scenes > 1 else ""
    registered = sorted(im.name for im in rec.images.values() if im.has_pose)
    lines = [f"{head}{len(registered)} of {len(names)} photos registered, {rec.num_points3D()} points",
             "photos: " + _name_list(registered)]
    missing = sorted(set(names) - set(registered))
    if missing:
        lines.append("not registered: " + _name_list(missing))
    if left_out:
        lines.append(f"in no scene ({len(left_out)}, see report.json): " + _name_list(sorted(left_out)))
    return lines


def _name_list(names: list[str], limit: int = 8) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")
