"""`colmap-hartley init`: from a COLMAP database (or a folder of images) to a full reconstruction.

`init` is a sequence of timed stages (docs/architecture.md), each one call of `stages`:
  prepare   the output folder and the database checked before anything is written (`prepare`);
  extract   SIFT for images that have none; match: pairs not matched yet;
  read      the database read once into a snapshot; split: the images grouped into scenes, each scene
            running the stages below on its own images (in OUTPUT/scene<i> when there are several);
  pairs     robust F of every verified pair; calibrate: a lens and a focal length per image or camera;
  seed      the initial pair; write: cameras into the database, the two-view model;
  map       COLMAP's mapper continues from that model; select: cameras and principal points tested;
  export    points.ply, points.png and report.json.
`calibrate_only` stops after the write, for other mappers to continue.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from colmap_hartley import files, stage_notes, stages
from colmap_hartley.colmap import database, mapping, models
from colmap_hartley.colmap.features import Extraction
from colmap_hartley.console import CONSOLE
from colmap_hartley.export.render import tile_pngs
from colmap_hartley.export.worker import RenderWorker
from colmap_hartley.options import InitOptions, as_dict
from colmap_hartley.parallel import PairMap, one_blas_thread
from colmap_hartley.prepare import InitError, check_output, prepare_database, prepare_output
from colmap_hartley.report import CollectionReport, Command, Report, build_report
from colmap_hartley.timing import PAUSE_AT_ENV, Timings

logger = logging.getLogger(__name__)
console = logging.getLogger(CONSOLE)

__all__ = ["PAUSE_AT_ENV", "InitError", "calibrate_only", "init"]


@dataclass
class Run:
    """What every stage of one run shares: where the data are, the options, the workers."""

    db_path: Path
    image_path: Path | None
    output: Path
    options: InitOptions
    progress: bool
    reconstruct: bool  # False for `calibrate_only`
    pool: PairMap
    worker: RenderWorker | None  # the renderer, started early
    timings: Timings
    backup: Path | None = None
    options_file: str | Path | None = None  # the preset the options came from, for the report
    extraction: Extraction | None = None  # what the extract stage did (None: it did not run)

    @property
    def image_dir(self) -> Path:
        return self.image_path if self.image_path is not None else self.db_path.parent


def _scene(run: Run, folder: Path, snap: database.Snapshot, timings: Timings, *, restrict: bool,
           caption: Callable[[pycolmap.Reconstruction], list[str]]) -> Report:
    """The stages of one scene (`snap` holds its images only), its outputs in `folder`; its report."""
    db_path, options = run.db_path, run.options
    with timings.stage("pairs") as line:
        observed = stages.fundamentals(snap, options, run.progress, run.pool)
        line.note = f"robust F of {len(observed)} pairs"
    with timings.stage("calibrate") as line:
        images_in = stages.image_inputs(snap.images)
        lens_result = stages.calibrate_cameras(snap, observed, images_in, options, run.progress, run.pool)
        calib = lens_result.calibration
        line.note = stage_notes.note_calibrate(calib)
    with timings.stage("seed") as line:
        seed = stages.choose_initial_pair(lens_result.geometries, calib, images_in, options)
        line.note = stage_notes.note_seed(seed)
    with timings.stage("write") as line:
        written, count = stages.write_cameras(db_path, lens_result, options, mark_priors=not run.reconstruct)
        images = {n: written[n] for n in snap.images}
        rec = stages.build_seed_model(db_path, snap, images, seed, calib, images_in, folder,
                                      options) if run.reconstruct else None
        line.note = stage_notes.note_write(db_path, count, None if rec is None else folder / "init")
    result, chosen, sigmas = mapping.MappingResult({}), None, {}
    if run.reconstruct:
        with timings.stage("map") as line:
            result = mapping.run_mapping(db_path, run.image_dir, folder, rec, images, options.mapping,
                                         num_threads=options.num_threads, seed=options.seed, progress=run.progress,
                                         lock_timeout=options.lock_timeout, restrict=restrict)
            line.note = stage_notes.note_map(result, len(images))
        with timings.stage("select") as line:
            chosen = stages.select_after_mapping(db_path, folder, result, options, sorted(images), restrict)
            if chosen is not None:
                written = database.read_images(db_path)
                images = {n: written[n] for n in snap.images}
            sigmas = stages.final_sigmas(result, chosen, options)
            line.note = stage_notes.note_select(chosen)
    with timings.stage("export") as line:
        summaries = {i: models.model_summary(m) for i, m in result.models.items()}
        report = build_report(database=db_path, backup=None, output=folder, images=images, lens=lens_result,
                              seed=seed, model_summaries=summaries, options=as_dict(options), selection=chosen,
                              final_sigmas=sigmas, best_model=result.best,
                              command=Command.INIT if run.reconstruct else Command.CALIBRATE,
                              options_file=run.options_file)
        if result.best is not None:
            report.export = stages.export_model(result.best, folder, options, caption(result.best), run.worker)
        line.note = stage_notes.note_export(report.export)
    return report


def _run(db_path, image_path, output, options: InitOptions | None, overwrite: bool, progress: bool, *,
         reconstruct: bool, options_file: str | Path | None = None,
         executor: Executor | None = None) -> Report | CollectionReport:
    options = options or InitOptions()
    db_path, output = Path(db_path), Path(output)
    image_path = Path(image_path) if image_path is not None else None
    timings = Timings()
    with timings.stage("prepare") as line:
        check_output(output, overwrite)  # everything that can refuse the run comes before any write
        backup = prepare_database(db_path, image_path, lock_timeout=options.lock_timeout)
        prepare_output(output, overwrite)
        line.note = stage_notes.note_prepare(db_path, backup)
    if reconstruct and options.write.mark_priors:
        logger.warning("write.mark_priors is for calibrate: init's mapper refines the focal lengths itself; "
                       "no camera is marked")
    # The renderer starts now and waits: its start overlaps with the stages before the export.
    worker = RenderWorker(options.export.width, options.export.height) \
        if reconstruct and options.export.render else None
    pool = PairMap(options.num_threads, executor=executor)
    run = Run(db_path, image_path, output, options, progress, reconstruct, pool, worker, timings, backup, options_file)
    try:
        with one_blas_thread():  # numpy's work here is small matrices (see parallel.one_blas_thread)
            return _stages(run)
    finally:
        run.pool.close()
        if worker is not None:
            worker.close()


def _stages(run: Run) -> Report | CollectionReport:
    db_path, options, timings = run.db_path, run.options, run.timings
    matched, skipped = None, {}
    if run.image_path is not None:
        with timings.stage("extract") as line:
            run.extraction = stages.extract_features(db_path, run.image_path, options, run.progress)
            line.note = stage_notes.note_extract(run.extraction)
            skipped = {n: s.text for n, s in run.extraction.skipped.items()}
        with timings.stage("match") as line:
            matched = stages.match_images(db_path, options, run.progress)
            line.note = stage_notes.note_match(matched)
    with timings.stage("read") as line:
        snap = stages.read_database(db_path, options)
        line.note = stage_notes.note_read(snap)
    with timings.stage("split") as line:
        groups = stages.group_into_scenes(db_path, snap, options)
        line.note = stage_notes.note_split(groups)
    num_scenes = len(groups.scenes)
    reports: list[Report | None] = []
    failures: dict[int, str] = {}
    for i, scene in enumerate(groups.scenes):
        folder = run.output if num_scenes == 1 else files.make_dirs(run.output / f"scene{i}",
                                                                     what="the scene's folder")
        if num_scenes > 1:
            console.info("scene %d of %d: %d images, outputs in %s", i, num_scenes, len(scene.images), folder)
        scene_timings = Timings(label=f"scene {i}: " if num_scenes > 1 else "")

        def caption(rec, i=i, scene=scene):
            return stages.caption(i, num_scenes, rec, scene.images, groups.left_out)

        try:
            report = _scene(run, folder, snap.subset(scene.images), scene_timings,
                            restrict=len(scene.images) < len(snap.images), caption=caption)
        except InitError as exc:
            if num_scenes == 1:
                raise
            logger.warning("scene %d gives no model: %s", i, exc)
            failures[i] = str(exc)
            reports.append(None)
            continue
        finally:
            timings.add(scene_timings)
        report.backup = None if run.backup is None else str(run.backup)
        report.matching = None if matched is None else matched.to_json()
        if num_scenes == 1:
            report.split, report.skipped = groups, skipped
            timings.set_on(report)
            report.write(run.output)
            return report
        report.scene = i
        scene_timings.set_on(report)
        report.write(folder)
        reports.append(report)
    return _collection(run, groups, reports, failures, matched, skipped)


def _collection(run: Run, groups, reports: list[Report | None], failures: dict[int, str],
                matched, skipped: dict[str, str]) -> CollectionReport:
    """The report of a collection of several scenes, and the overview of their pictures."""
    if not any(reports):
        raise InitError("no scene gives a model: " + "; ".join(f"scene {i}: {w}" for i, w in failures.items()))
    collection = CollectionReport(database=str(run.db_path), backup=None if run.backup is None else str(run.backup),
                                  output=str(run.output), split=groups, scenes=reports, failures=failures,
                                  matching=None if matched is None else matched.to_json(),
                                  options=as_dict(run.options), skipped=skipped,
                                  command=Command.INIT if run.reconstruct else Command.CALIBRATE,
                                  options_file=None if run.options_file is None else str(run.options_file))
    pngs = [Path(r.export["png"]) for r in reports if r is not None and (r.export or {}).get("png")]
    if pngs:
        overview = tile_pngs(pngs, run.output / "scenes.png")
        collection.export = {"png": None if overview is None else str(overview)}
    run.timings.set_on(collection)
    collection.write(run.output)
    return collection


def init(db_path: str | Path, *, image_path: str | Path | None = None, output: str | Path = "hartley",
         options: InitOptions | None = None, overwrite: bool = False, progress: bool = True,
         options_file: str | Path | None = None, executor: Executor | None = None) -> Report | CollectionReport:
    """Run the whole stage; returns the report (also written to OUTPUT/report.json): a `Report` when
    the images make one scene, else a `CollectionReport` over the scenes (each in OUTPUT/scene<i>).
    `options_file`: the preset `options` were read from, named in the report. `executor`: a
    `concurrent.futures.Executor` (a Dask client's `get_executor()`, a Ray or process pool) for the
    per-pair maps (robust F, lens, its Jacobians) instead of this machine's worker processes."""
    return _run(db_path, image_path, output, options, overwrite, progress, reconstruct=True,
                options_file=options_file, executor=executor)


def calibrate_only(db_path: str | Path, *, image_path: str | Path | None = None, output: str | Path = "hartley",
                   options: InitOptions | None = None, overwrite: bool = False, progress: bool = True,
                   options_file: str | Path | None = None,
                   executor: Executor | None = None) -> Report | CollectionReport:
    """The stages up to writing the focal lengths (and shared cameras) into the database, and the
    report: for COLMAP's or GLOMAP's own mapper, or hloc, to continue from the database. `executor`: as
    for `init`."""
    return _run(db_path, image_path, output, options, overwrite, progress, reconstruct=False,
                options_file=options_file, executor=executor)
