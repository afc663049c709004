"""`colmap-hartley init`: from a COLMAP database (or a folder of images) to a full reconstruction.

`init` is a short sequence of timed stages, each a function of typed inputs (timings in the report):
  prepare   the output folder and the database checked (lock, integrity) before anything is
            written, then the database backed up and the output folder claimed;
  extract   SIFT for images that have none (`features`);
  match     matching and verification of pairs not matched yet (`matching`);
  read      the database read once into a snapshot (`database.Snapshot`);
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
import shutil
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pycolmap
from tqdm import tqdm

from colmap_hartley import (
    calibration,
    database,
    features,
    files,
    initial_pair,
    lens,
    mapping,
    matching,
    pairs,
    selection,
)
from colmap_hartley.options import InitOptions, as_dict
from colmap_hartley.report import REPORT_NAME, Report, build_report

logger = logging.getLogger(__name__)

MARKER_NAME = ".colmap-hartley"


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
        try:
            yield
        finally:
            self.stages[name] = round(time.perf_counter() - t0, 3)
            self.cpu[name] = round(time.process_time() - c0, 3)

    def set_on(self, report: Report) -> None:
        report.timings_s = {**self.stages, "total": round(time.perf_counter() - self.start[0], 3)}
        report.cpu_s = {**self.cpu, "total": round(time.process_time() - self.start[1], 3)}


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
            if child.is_dir() and (child.name in ("init", "sparse") or child.name.startswith("sparse-try")):
                shutil.rmtree(child)
        files.remove_stale_temporaries(output)
    files.make_dirs(output, what="the output folder")
    files.write_text(output / MARKER_NAME, "written by colmap-hartley init; its outputs here may be replaced\n",
                     what="the output marker")


def prepare_database(db_path: Path, image_path: Path | None, lock_timeout: float = 30.0) -> Path | None:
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


def match(db_path: Path, options: InitOptions, progress: bool) -> matching.Strategy:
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


def estimate_pairs(snap: database.Snapshot, options: InitOptions, progress: bool) -> list[pairs.PairGeometry]:
    out = pairs.estimate_pairs(snap, options.fundamental, seed=options.seed, progress=progress)
    if not out:
        raise InitError("no pair has a usable fundamental matrix (too few consistent matches)")
    return out


def image_inputs(images: dict[str, database.ImageRecord]) -> dict[str, calibration.ImageInput]:
    """What calibration needs of each image; images already sharing a database camera stay together."""
    counts: dict[int, int] = {}
    for rec in images.values():
        counts[rec.camera_id] = counts.get(rec.camera_id, 0) + 1
    return {
        name: calibration.ImageInput(
            name=name, width=rec.width, height=rec.height, pp=tuple(database.principal_point(rec)),
            camera_key=rec.camera_id if counts[rec.camera_id] > 1 else None,
            prior_focal=database.focal_length(rec) if rec.has_prior_focal_length else None)
        for name, rec in images.items()
    }


def calibrate(snap: database.Snapshot, observed: list[pairs.PairGeometry],
              images_in: dict[str, calibration.ImageInput], options: InitOptions,
              progress: bool) -> lens.LensCalibration:
    """Distortion per image (for radial camera models), then the focal lengths (`lens`)."""
    result = lens.calibrate(snap, observed, images_in, options.calibration, options.fundamental,
                            options.distortion, seed=options.seed, progress=progress)
    calib = result.calibration
    unknown = sorted(n for n, f in calib.images.items() if f.focal is None)
    if unknown:
        logger.warning("%d of %d images have no identifiable focal length (their pairs are degenerate or "
                       "ill-conditioned, see report.json); they keep COLMAP's default guess 1.2 x max(w, h) "
                       "and its bundle adjustment decides", len(unknown), len(images_in))
    return result


def default_focal(width: int, height: int) -> float:
    """COLMAP's starting focal length for a camera without EXIF."""
    return 1.2 * max(width, height)


def _seed_focal_of(calib: calibration.Calibration, images_in: dict) -> Callable[[str], float]:
    def focal(name: str) -> float:
        f = calib.images[name].focal
        return f if f is not None else default_focal(images_in[name].width, images_in[name].height)
    return focal


def choose_seed(geometries: list[pairs.PairGeometry], calib: calibration.Calibration, images_in: dict,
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


def write_calibration(db_path: Path, result: lens.LensCalibration,
                      options: InitOptions) -> dict[str, database.ImageRecord]:
    """Shared cameras, focal lengths and radial distortion (k1) into the database, one transaction;
    the images as they are now."""
    calib = result.calibration
    focals = {n: f.focal for n, f in calib.images.items()
              if f.focal is not None and f.status is not calibration.FocalStatus.PRIOR}
    k1 = {n: v.k1 for n, v in result.lenses.items() if calib.images[n].status is not calibration.FocalStatus.PRIOR}
    skipped, images = database.write_calibration(db_path, calib.groups, focals, k1, timeout=options.lock_timeout)
    if skipped:
        logger.info("cameras with a user prior were kept: %s", skipped)
    return images


def build_seed_model(db_path: Path, snap: database.Snapshot, images: dict[str, database.ImageRecord],
                     choice: initial_pair.SeedChoice, calib: calibration.Calibration, images_in: dict,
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
    rec = mapping.build_two_view_reconstruction(
        db_path, seed.name1, seed.name2, focal(seed.name1), focal(seed.name2), seed.R, seed.t, seed.points3D,
        seed.idx1, seed.idx2, refine_focal=len(images) == 2 and (well_conditioned or shared),
        num_threads=options.num_threads, images=images, keypoints=snap.keypoints, lock_timeout=options.lock_timeout)
    mapping.write_reconstruction(rec, output / "init")
    return rec


def _write_split(db_path: Path, model: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """The cameras the selection split, into the database (one transaction per shared camera); the
    model with the database's new camera ids, so that COLMAP's mapper can continue from it."""
    db = database.read_images(db_path)
    by_db_camera: dict[int, list] = {}
    for im in model.images.values():
        by_db_camera.setdefault(db[im.name].camera_id, []).append(im)
    cameras, camera_of = {}, {}
    for ims in by_db_camera.values():
        if len({im.camera_id for im in ims}) > 1:
            ids = database.split_camera(db_path, [im.name for im in ims])
            for im in ims:
                camera_of[im.image_id] = ids[im.name]
                cameras[ids[im.name]] = model.cameras[im.camera_id]
    return selection.reassign_cameras(model, cameras, camera_of)


def select(db_path: Path, output: Path, result: mapping.MappingResult, options: InitOptions,
           num_images: int) -> selection.Selection | None:
    """After mapping: split shared cameras and free principal points where the data ask for it, on the
    largest model (`selection`), which is rewritten in OUTPUT/sparse/<i>. None when not run."""
    best = result.best
    if not options.selection.enabled or best is None or num_images < 3:
        return None
    index = next(i for i, m in result.models.items() if m is best)
    sel = selection.select_model(best, options.selection, num_threads=options.num_threads, seed=options.seed,
                                 write_split=lambda m: _write_split(db_path, m), db_path=db_path)
    for d in sel.decisions:
        logger.info("model selection, %s: %s (%s)", d.what, d.choice, d.why)
    result.models[index] = sel.model
    mapping.write_reconstruction(sel.model, output / "sparse" / str(index))
    return sel


def export_model(rec: pycolmap.Reconstruction, output: Path, options: InitOptions) -> dict:
    from colmap_hartley import export

    out = {"ply": str(output / "points.ply"), "num_points": export.write_ply(rec, output / "points.ply")}
    if options.export.render:
        png = output / "points.png"
        export.render_png(rec, png, width=options.export.width, height=options.export.height)
        out["png"] = str(png) if png.exists() else None
    return out


# ------------------------------------------------------------------------------------- entry points


@dataclass
class _Calibrated:
    """What the stages up to the seed give."""

    backup: Path | None
    snap: database.Snapshot
    lens: lens.LensCalibration
    images_in: dict[str, calibration.ImageInput]
    seed: initial_pair.SeedChoice

    @property
    def calib(self) -> calibration.Calibration:
        return self.lens.calibration


def _up_to_seed(db_path: Path, image_path: Path | None, output: Path, options: InitOptions,
                overwrite: bool, progress: bool, timings: Timings) -> _Calibrated:
    with timings.stage("prepare"):
        check_output(output, overwrite)  # everything that can refuse the run comes before any write
        backup = prepare_database(db_path, image_path, options.lock_timeout)
        prepare_output(output, overwrite)
    if image_path is not None:
        with timings.stage("extract"):
            extract(db_path, image_path, options, progress)
        with timings.stage("match"):
            match(db_path, options, progress)
    with timings.stage("read"):
        snap = read(db_path, options)
    with timings.stage("pairs"):
        observed = estimate_pairs(snap, options, progress)
    with timings.stage("calibrate"):
        images_in = image_inputs(snap.images)
        result = calibrate(snap, observed, images_in, options, progress)
    with timings.stage("seed"):
        seed = choose_seed(result.geometries, result.calibration, images_in, options)
    return _Calibrated(backup, snap, result, images_in, seed)


def _report(db_path: Path, output: Path, c: _Calibrated, images: dict, model_summaries: dict,
            options: InitOptions, chosen: selection.Selection | None = None) -> Report:
    return build_report(database=db_path, backup=c.backup, output=output, images=images, lens=c.lens,
                        seed=c.seed, model_summaries=model_summaries, options=as_dict(options), selection=chosen)


def _run(db_path, image_path, output, options: InitOptions | None, overwrite: bool, progress: bool, *,
         reconstruct: bool) -> Report:
    options = options or InitOptions()
    db_path, output = Path(db_path), Path(output)
    image_path = Path(image_path) if image_path is not None else None
    timings = Timings()
    c = _up_to_seed(db_path, image_path, output, options, overwrite, progress, timings)
    with timings.stage("write"):
        images = write_calibration(db_path, c.lens, options)
        rec = build_seed_model(db_path, c.snap, images, c.seed, c.calib, c.images_in, output,
                               options) if reconstruct else None
    result, chosen = mapping.MappingResult({}), None
    if reconstruct:
        with timings.stage("map"):
            result = mapping.run_mapping(db_path, image_path if image_path is not None else db_path.parent,
                                         output, rec, images, options.mapping, num_threads=options.num_threads,
                                         seed=options.seed, progress=progress, lock_timeout=options.lock_timeout)
        with timings.stage("select"):
            chosen = select(db_path, output, result, options, len(images))
            if chosen is not None:
                images = database.read_images(db_path)
    with timings.stage("export"):
        report = _report(db_path, output, c, images,
                         {i: mapping.model_summary(m) for i, m in result.models.items()}, options, chosen)
        if result.best is not None:
            report.export = export_model(result.best, output, options)
    timings.set_on(report)
    report.write(output)
    return report


def init(db_path: str | Path, *, image_path: str | Path | None = None, output: str | Path = "hartley",
         options: InitOptions | None = None, overwrite: bool = False, progress: bool = True) -> Report:
    """Run the whole stage; returns the report (also written to OUTPUT/report.json)."""
    return _run(db_path, image_path, output, options, overwrite, progress, reconstruct=True)


def calibrate_only(db_path: str | Path, *, image_path: str | Path | None = None, output: str | Path = "hartley",
                   options: InitOptions | None = None, overwrite: bool = False, progress: bool = True) -> Report:
    """The stages up to writing the focal lengths (and shared cameras) into the database, and the
    report: for COLMAP's or GLOMAP's own mapper, or hloc, to continue from the database."""
    return _run(db_path, image_path, output, options, overwrite, progress, reconstruct=False)
