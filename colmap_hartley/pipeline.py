"""`colmap-hartley init`: from a COLMAP database (or a folder of images) to a full reconstruction.

`init` is a short sequence of timed stages, each a function of typed inputs (timings in the report):
  prepare   the output folder and the database checked (lock, integrity) before anything is
            written, then the database backed up and the output folder claimed;
  extract   SIFT for images that have none (`features`);
  match     matching and verification of pairs not matched yet (`matching`);
  read      the database read once into a snapshot (`database.Snapshot`);
  split     the images grouped into scenes by their verified pairs (`scenes`); each scene runs the
            stages below on its own images (in OUTPUT/scene<i> when there are several);
  pairs     robust F of every verified pair (`pairs`, `fundamental`);
  calibrate Hartley's focal lengths per pair, one per image or shared camera (`calibration`);
  seed      the initial pair, its pose from E = K2^T F K1 and its points (`initial_pair`);
  write     shared cameras and focal lengths into the database (one transaction), the two-view model;
  map       COLMAP's incremental (or global) mapper continues from that model (`mapping`);
  export    points.ply, points.png and report.json (`export`, `report`).
`calibrate` stops after the write of the focal lengths, for other mappers to continue.

pycolmap is reached only through `database`, `features`, `matching` and `mapping`.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import signal
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pycolmap
from tqdm import tqdm

from colmap_hartley import files, initial_pair, scenes
from colmap_hartley.calibrate import focal_lengths, pair_focals, pairs
from colmap_hartley.calibrate import stage as calibrate_stage
from colmap_hartley.colmap import database, features, mapping, matching, models, two_view
from colmap_hartley.colmap.conventions import default_focal
from colmap_hartley.export.ply import write_ply
from colmap_hartley.export.render import tile_pngs
from colmap_hartley.export.worker import RenderWorker, render_png
from colmap_hartley.options import InitOptions, as_dict
from colmap_hartley.parallel import PairMap, one_blas_thread
from colmap_hartley.report import REPORT_NAME, CollectionReport, Report, build_report
from colmap_hartley.selection import stage as model_selection
from colmap_hartley.selection.cameras import reassign_cameras

logger = logging.getLogger(__name__)

MARKER_NAME = ".colmap-hartley"
# For the interrupt tests: a run stops at the start of this stage and waits there for a signal.
PAUSE_AT_ENV = "COLMAP_HARTLEY_TEST_PAUSE_AT"


class InitError(RuntimeError):
    """A problem with the user's input that stops the run: the message says what to do."""


@dataclass
class Timings:
    """Wall-clock and process CPU seconds (all threads) of each stage."""

    stages: dict[str, float] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)
    start: tuple[float, float] = field(default_factory=lambda: (time.perf_counter(), time.process_time()))

    @contextmanager
    def stage(self, name: str):
        t0, c0 = time.perf_counter(), time.process_time()
        logger.info("stage %s", name)
        if os.environ.get(PAUSE_AT_ENV) == name:
            _pause(name)
        try:
            yield
        finally:  # a stage run once per scene adds up
            self.stages[name] = round(self.stages.get(name, 0.0) + time.perf_counter() - t0, 3)
            self.cpu[name] = round(self.cpu.get(name, 0.0) + time.process_time() - c0, 3)

    def add(self, other: Timings) -> None:
        for mine, theirs in ((self.stages, other.stages), (self.cpu, other.cpu)):
            for name, seconds in theirs.items():
                mine[name] = round(mine.get(name, 0.0) + seconds, 3)

    def set_on(self, report: Report | CollectionReport) -> None:
        report.timings_s = {**self.stages, "total": round(time.perf_counter() - self.start[0], 3)}
        report.cpu_s = {**self.cpu, "total": round(time.process_time() - self.start[1], 3)}


def _pause(stage: str) -> None:
    """Wait for a signal at the start of `stage` (its handler raises KeyboardInterrupt, or it kills)."""
    print(f"colmap-hartley: paused at stage {stage}", file=sys.stderr, flush=True)
    while True:
        signal.pause()


@contextmanager
def _progress(desc: str, unit: str, enabled: bool):
    """A tqdm bar driven by (done, total) callbacks, or no callback when progress is off."""
    if not enabled:
        yield None
        return
    bar = tqdm(desc=desc, unit=unit)

    def advance(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        yield advance
    finally:
        bar.close()


# ------------------------------------------------------------------------------------------ stages


def check_output(output: Path, overwrite: bool) -> None:
    """Refuse a folder with content that is not an earlier (or interrupted) run's, or that cannot be
    written; writes nothing."""
    if output.exists() and not output.is_dir():
        raise InitError(f"output {output} exists and is not a folder")
    if output.exists() and any(output.iterdir()):
        ours = (output / MARKER_NAME).exists() or (output / REPORT_NAME).exists()
        if not (ours or overwrite):
            raise InitError(f"output folder {output} is not empty and holds no earlier colmap-hartley run; "
                            "choose another --output or pass --overwrite")
    files.check_writable(output, what="the output folder")


def prepare_output(output: Path, overwrite: bool) -> None:
    """Claim the output folder (:func:`check_output`): an earlier run's models and dead runs'
    temporaries are removed, the folder made and marked."""
    check_output(output, overwrite)
    if output.is_dir():
        for child in output.iterdir():  # only what a run writes
            if child.is_dir() and (child.name in ("init", "sparse") or child.name.startswith("sparse-try")
                                   or re.fullmatch(r"scene\d+", child.name)):
                shutil.rmtree(child)
            elif child.is_file() and child.name in ("points.ply", "points.png", "scenes.png"):
                child.unlink()
        files.remove_stale_temporaries(output)
    files.make_dirs(output, what="the output folder")
    files.write_text(output / MARKER_NAME, "written by colmap-hartley init; its outputs here may be replaced\n",
                     what="the output marker")


def prepare_database(db_path: Path, image_path: Path | None, *, lock_timeout: float) -> Path | None:
    """Check the database (or that it can be created from `image_path`) and back it up. Returns the
    backup, None for a database that does not exist yet.

    Before the first write and before COLMAP is handed the file: another program's lock is waited for
    (up to `lock_timeout` seconds, writing nothing) and a damaged file is refused untouched."""
    if image_path is not None:
        if not image_path.is_dir():
            raise InitError(f"image folder {image_path} does not exist")
        if not features.list_images(image_path):
            raise InitError(f"no images in {image_path} (looked for JPEG, PNG, TIFF ... files)")
    backup = None
    if db_path.exists():
        database.check_database(db_path, timeout=lock_timeout)
        waited = database.wait_for_write_access(db_path, lock_timeout)
        if waited > 0.5:
            logger.info("waited %.1f s for another program's lock on %s", waited, db_path)
        database.require_intact(db_path)
        backup = database.backup_database(db_path, check=False)
        logger.info("backup of the database: %s", backup)
    elif image_path is None:
        raise InitError(f"database {db_path} does not exist; pass --image_path to create it from images")
    elif not db_path.parent.is_dir():
        raise InitError(f"the folder of {db_path} does not exist")
    else:
        files.check_writable(db_path.parent, what="the database's folder")
    return backup


def extract(db_path: Path, image_path: Path, options: InitOptions, progress: bool) -> features.Extraction:
    with _progress("features", "image", progress) as advance:
        result = features.extract(db_path, image_path, options.features, num_threads=options.num_threads,
                                  on_progress=advance, lock_timeout=options.lock_timeout)
    for name in result.skipped:
        logger.warning("skipped unreadable image %s", name)
    return result


def match(db_path: Path, options: InitOptions, progress: bool) -> matching.Matched:
    with _progress("matching", "pair", progress) as advance:
        return matching.match(db_path, options.matching, num_threads=options.num_threads, seed=options.seed,
                              on_progress=advance, lock_timeout=options.lock_timeout)


def read(db_path: Path, options: InitOptions) -> database.Snapshot:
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


def estimate_pairs(snap: database.Snapshot, options: InitOptions, progress: bool,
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


def calibrate(snap: database.Snapshot, observed: list[pairs.PairGeometry],
              images_in: dict[str, pair_focals.ImageInput], options: InitOptions,
              progress: bool, pool: PairMap | None = None) -> calibrate_stage.LensCalibration:
    """Distortion per image (for radial camera models), then the focal lengths (`lens`)."""
    result = calibrate_stage.calibrate(snap, observed, images_in, options.calibration, options.fundamental,
                            options.distortion, seed=options.seed, progress=progress, pool=pool)
    calib = result.calibration
    unknown = sorted(n for n, f in calib.images.items() if f.focal is None)
    if unknown:
        logger.warning("%d of %d images have no identifiable focal length (their pairs are degenerate or "
                       "ill-conditioned, see report.json); they keep COLMAP's default guess 1.2 x max(w, h) "
                       "and its bundle adjustment decides", len(unknown), len(images_in))
    return result


def _seed_focal_of(calib: focal_lengths.Calibration, images_in: dict) -> Callable[[str], float]:
    def focal(name: str) -> float:
        f = calib.images[name].focal
        return f if f is not None else default_focal(images_in[name].width, images_in[name].height)
    return focal


def choose_seed(geometries: list[pairs.PairGeometry], calib: focal_lengths.Calibration, images_in: dict,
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


def write_calibration(db_path: Path, result: calibrate_stage.LensCalibration,
                      options: InitOptions) -> dict[str, database.ImageRecord]:
    """Shared cameras, focal lengths and radial distortion (k1) into the database, one transaction;
    the images as they are now."""
    calib = result.calibration
    focals = {n: f.focal for n, f in calib.images.items()
              if f.focal is not None and f.status is not focal_lengths.FocalStatus.PRIOR}
    k1 = {n: v.k1 for n, v in result.lenses.items() if calib.images[n].status is not focal_lengths.FocalStatus.PRIOR}
    skipped, images = database.write_calibration(db_path, calib.groups, focals, k1, timeout=options.lock_timeout)
    if skipped:
        logger.info("cameras with a user prior were kept: %s", skipped)
    return images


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


def _write_split(db_path: Path, model: pycolmap.Reconstruction, *, timeout: float) -> pycolmap.Reconstruction:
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


def select(db_path: Path, output: Path, result: mapping.MappingResult, options: InitOptions,
           names: list[str], restrict: bool = False) -> model_selection.Selection | None:
    """After mapping: split shared cameras and free principal points where the data ask for it, on the
    largest model (`selection`), which is rewritten in OUTPUT/sparse/<i>. None when not run. `names`:
    the scene's images (with `restrict`, the only ones the mapper may add)."""
    best = result.best
    if not options.selection.enabled or best is None or len(names) < 3:
        return None
    index = next(i for i, m in result.models.items() if m is best)
    sel = model_selection.select_model(best, options.selection, num_threads=options.num_threads, seed=options.seed,
                                 write_split=lambda m: _write_split(db_path, m, timeout=options.lock_timeout),
                                 db_path=db_path, image_names=names if restrict else ())
    for d in sel.decisions:
        logger.info("model selection, %s: %s (%s)", d.what, d.choice, d.why)
    result.models[index] = sel.model
    models.write_reconstruction(sel.model, output / "sparse" / str(index))
    return sel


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


def split(db_path: Path, snap: database.Snapshot, options: InitOptions) -> scenes.SceneSplit:
    """The images grouped into scenes by their verified pairs (`scenes`); InitError when no group
    can make a model."""
    names = sorted(snap.images)
    links = [scenes.Link(*row) for row in database.read_pair_graph(db_path)]
    if not options.scenes.enabled or not links:
        # Without two-view geometries (matches imported unverified), COLMAP's mapper sees the database whole.
        return scenes.SceneSplit([scenes.Scene(names, len(snap.pairs), 0)], {})
    result = scenes.split_scenes(names, links, options.scenes,
                                 num_keypoints={n: len(k) for n, k in snap.keypoints.items()})
    for name, why in result.left_out.items():
        logger.warning("left out %s: %s", name, why)
    for link in result.rejected_links:
        logger.warning("not followed: %s", link["why"])
    if not result.scenes:
        reasons = "; ".join(f"{n}: {w}" for n, w in list(result.left_out.items())[:3])
        raise InitError(f"no two images share enough verified matches to make a model ({reasons})")
    if len(result.scenes) > 1:
        logger.info("%d scenes: %s", len(result.scenes), ", ".join(f"{len(s.images)} images" for s in result.scenes))
    return result


def _caption(scene: int, num_scenes: int, rec: pycolmap.Reconstruction, names: list[str],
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


def _scene(db_path: Path, image_path: Path | None, folder: Path, snap: database.Snapshot, options: InitOptions,
           progress: bool, timings: Timings, *, reconstruct: bool, restrict: bool,
           caption: Callable[[pycolmap.Reconstruction], list[str]], worker: RenderWorker | None,
           pool: PairMap) -> Report:
    """The stages of one scene (`snap` holds its images only), its outputs in `folder`; its report."""
    with timings.stage("pairs"):
        observed = estimate_pairs(snap, options, progress, pool)
    with timings.stage("calibrate"):
        images_in = image_inputs(snap.images)
        lens_result = calibrate(snap, observed, images_in, options, progress, pool)
        calib = lens_result.calibration
    with timings.stage("seed"):
        seed = choose_seed(lens_result.geometries, calib, images_in, options)
    with timings.stage("write"):
        written = write_calibration(db_path, lens_result, options)
        images = {n: written[n] for n in snap.images}
        rec = build_seed_model(db_path, snap, images, seed, calib, images_in, folder,
                               options) if reconstruct else None
    result, chosen = mapping.MappingResult({}), None
    if reconstruct:
        with timings.stage("map"):
            result = mapping.run_mapping(db_path, image_path if image_path is not None else db_path.parent,
                                         folder, rec, images, options.mapping, num_threads=options.num_threads,
                                         seed=options.seed, progress=progress, lock_timeout=options.lock_timeout,
                                         restrict=restrict)
        with timings.stage("select"):
            chosen = select(db_path, folder, result, options, sorted(images), restrict)
            if chosen is not None:
                written = database.read_images(db_path)
                images = {n: written[n] for n in snap.images}
    with timings.stage("export"):
        summaries = {i: models.model_summary(m) for i, m in result.models.items()}
        report = build_report(database=db_path, backup=None, output=folder, images=images, lens=lens_result,
                              seed=seed, model_summaries=summaries, options=as_dict(options), selection=chosen)
        if result.best is not None:
            report.export = export_model(result.best, folder, options, caption(result.best), worker)
    return report


def _run(db_path, image_path, output, options: InitOptions | None, overwrite: bool, progress: bool, *,
         reconstruct: bool) -> Report | CollectionReport:
    options = options or InitOptions()
    db_path, output = Path(db_path), Path(output)
    image_path = Path(image_path) if image_path is not None else None
    timings = Timings()
    with timings.stage("prepare"):
        check_output(output, overwrite)  # everything that can refuse the run comes before any write
        backup = prepare_database(db_path, image_path, lock_timeout=options.lock_timeout)
        prepare_output(output, overwrite)
    # The renderer starts now and waits: its start overlaps with the stages before the export.
    worker = RenderWorker(options.export.width, options.export.height) \
        if reconstruct and options.export.render else None
    pool = PairMap(options.num_threads)
    try:
        with one_blas_thread():  # numpy's work here is small matrices (see parallel.one_blas_thread)
            return _stages(db_path, image_path, output, options, progress, timings, backup, worker, pool,
                           reconstruct=reconstruct)
    finally:
        pool.close()
        if worker is not None:
            worker.close()


def _stages(db_path: Path, image_path: Path | None, output: Path, options: InitOptions, progress: bool,
            timings: Timings, backup: Path | None, worker: RenderWorker | None, pool: PairMap, *,
            reconstruct: bool) -> Report | CollectionReport:
    matched = None
    if image_path is not None:
        with timings.stage("extract"):
            extract(db_path, image_path, options, progress)
        with timings.stage("match"):
            matched = match(db_path, options, progress)
    with timings.stage("read"):
        snap = read(db_path, options)
    with timings.stage("split"):
        groups = split(db_path, snap, options)
    num_scenes = len(groups.scenes)
    reports: list[Report | None] = []
    failures: dict[int, str] = {}
    for i, scene in enumerate(groups.scenes):
        folder = output if num_scenes == 1 else files.make_dirs(output / f"scene{i}", what="the scene's folder")
        if num_scenes > 1:
            logger.info("scene %d of %d: %d images, outputs in %s", i, num_scenes, len(scene.images), folder)
        scene_timings = Timings()

        def caption(rec, i=i, scene=scene):
            return _caption(i, num_scenes, rec, scene.images, groups.left_out)

        try:
            report = _scene(db_path, image_path, folder, snap.subset(scene.images), options, progress, scene_timings,
                            reconstruct=reconstruct, restrict=len(scene.images) < len(snap.images), caption=caption,
                            worker=worker, pool=pool)
        except InitError as exc:
            if num_scenes == 1:
                raise
            logger.warning("scene %d gives no model: %s", i, exc)
            failures[i] = str(exc)
            reports.append(None)
            continue
        finally:
            timings.add(scene_timings)
        report.backup = None if backup is None else str(backup)
        report.matching = None if matched is None else matched.to_json()
        if num_scenes == 1:
            report.split = groups
            timings.set_on(report)
            report.write(output)
            return report
        report.scene = i
        scene_timings.set_on(report)
        report.write(folder)
        reports.append(report)
    if not any(reports):
        raise InitError("no scene gives a model: " + "; ".join(f"scene {i}: {w}" for i, w in failures.items()))
    collection = CollectionReport(database=str(db_path), backup=None if backup is None else str(backup),
                                  output=str(output), split=groups, scenes=reports, failures=failures,
                                  matching=None if matched is None else matched.to_json(), options=as_dict(options))
    pngs = [Path(r.export["png"]) for r in reports if r is not None and (r.export or {}).get("png")]
    if pngs:
        overview = tile_pngs(pngs, output / "scenes.png")
        collection.export = {"png": None if overview is None else str(overview)}
    timings.set_on(collection)
    collection.write(output)
    return collection


def init(db_path: str | Path, *, image_path: str | Path | None = None, output: str | Path = "hartley",
         options: InitOptions | None = None, overwrite: bool = False, progress: bool = True
         ) -> Report | CollectionReport:
    """Run the whole stage; returns the report (also written to OUTPUT/report.json): a `Report` when
    the images make one scene, else a `CollectionReport` over the scenes (each in OUTPUT/scene<i>)."""
    return _run(db_path, image_path, output, options, overwrite, progress, reconstruct=True)


def calibrate_only(db_path: str | Path, *, image_path: str | Path | None = None, output: str | Path = "hartley",
                   options: InitOptions | None = None, overwrite: bool = False, progress: bool = True
                   ) -> Report | CollectionReport:
    """The stages up to writing the focal lengths (and shared cameras) into the database, and the
    report: for COLMAP's or GLOMAP's own mapper, or hloc, to continue from the database."""
    return _run(db_path, image_path, output, options, overwrite, progress, reconstruct=False)
