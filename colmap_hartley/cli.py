"""Command line: `colmap-hartley init|calibrate ...`, a thin layer over `colmap_hartley.pipeline`."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from colmap_hartley import __version__
from colmap_hartley.console import CONSOLE

# The stage modules (pycolmap, OpenCV, scipy: a second or more) are imported inside main(), so that
# an interrupt during the start-up is the same clean stop as one later.

logger = logging.getLogger("colmap_hartley.cli")
console = logging.getLogger(CONSOLE)

DESCRIPTION = """\
Bootstrap a COLMAP reconstruction of photos of unknown origin (no EXIF, mixed cameras, unknown
zoom). The focal length of every camera is recovered from the images themselves with Hartley's
non-iterative algorithm (ECCV 1992), pooled over all image pairs with an honest uncertainty; a
two-view model is built from the best pair and COLMAP's mapper continues from it."""

INIT_EPILOG = """\
What it writes:
  DB                      focal lengths of the cameras (one transaction; user priors are kept);
                          images found to come from one camera are given one shared camera.
  DB.hartley-backup       a copy of the database made before the first write (kept, never
                          overwritten: restore with  cp DB.hartley-backup DB).
  OUTPUT/init/            the two-view model (COLMAP binary format).
  OUTPUT/sparse/0, 1 ...  the reconstruction(s): open with COLMAP's GUI, pycolmap.Reconstruction.
  OUTPUT/points.ply       coloured sparse points;  OUTPUT/points.png  a rendering of points and cameras.
  OUTPUT/report.json      per image focal_init, focal_status, focal_sigma before mapping and
                          focal_final, focal_final_sigma, focal_final_status after ("ok": sigma
                          <= 2 %); per pair inliers, conditioning, status, f1, f2; timings.

Examples:
  colmap-hartley init --demo                                          built-in scene, no data needed
  colmap-hartley init --database_path project.db --image_path images  extract, match, calibrate, map
  colmap-hartley init --database_path project.db --config few-images  an existing database, 2-3 photos
A database another program holds is waited for (--lock_timeout), a damaged one refused untouched;
a file that cannot be written (disk full, read-only folder) is one line of error, nothing partial.
Exit status: 0 a model was written (a focal length the images could not give is a warning and a
report field; --require_focal makes it exit status 2); 1 bad input, a locked, damaged or unwritable
database or output, or nothing reconstructed; 130 interrupted (SIGINT or SIGTERM)."""

CALIBRATE_DESCRIPTION = """\
Calibrate the cameras of a COLMAP database for your own mapper (COLMAP's, GLOMAP, hloc) and stop:
features and matches missing from the database are computed first (from --image_path), then each
image's focal length is recovered from the image pairs (Hartley's algorithm, ECCV 1992, with its
uncertainty), images of one camera are given one shared camera, and the focal lengths, shared
cameras and radial distortion are written into the database in one transaction. No model is made."""

CALIBRATE_EPILOG = """\
What it writes:
  DB                  the focal lengths, as the mapper's starting values (has_prior_focal_length stays 0
                      unless --mark_priors), shared cameras and radial distortion; cameras with a prior
                      of yours are kept.
  DB.hartley-backup   the database before the first write (restore with  cp DB.hartley-backup DB).
  OUTPUT/report.json  per image the focal length, its uncertainty (focal_sigma) and status.

Then map, e.g. with pycolmap:
  python -c "import pycolmap; pycolmap.incremental_mapping('project.db', 'images', 'sparse')"
(or: colmap mapper --database_path project.db --image_path images --output_path sparse)
Two images: COLMAP's incremental mapper makes no model of two images (its initial-pair checks reject
them, also with --mark_priors: measured on four pairs); the two-view model of two images is what
colmap-hartley init  makes, not calibrate.

--mark_priors: COLMAP then takes these focal lengths as known: its incremental mapper registers their
images without estimating a focal (P3P, not P4Pf), prefers them for its initial pair, and verifies new
matches between two of them as calibrated (E, not F); its global mapper filters their observations
with its strict threshold (twice as strict as for the other cameras). A wrong prior is then only
corrected if the bundle adjustment refines focal lengths (COLMAP's default; not when you fix them),
and a later init or calibrate keeps it as yours. "ok" means a sigma of at most 2 % (report.json's
focal_sigma): on the simulation bench, at most 1 in 200 such focal lengths is 10 % off. Mark them when
you trust that.

Examples:
  colmap-hartley calibrate --database_path project.db --image_path images
  colmap-hartley calibrate --database_path project.db --mark_priors
Exit status: 0 done (--require_focal: 2 when no focal length could be recovered); 1 bad input;
130 interrupted."""


def _add_common(p: argparse.ArgumentParser, *, demo: bool) -> None:
    from colmap_hartley.calibrate.calibration_options import ShareMode
    from colmap_hartley.colmap.features import CameraMode
    from colmap_hartley.colmap.mapping import Mapper

    src = p.add_argument_group("input")
    src.add_argument("--database_path", "--db", type=Path, dest="database_path",
                     help="COLMAP database (created from --image_path if missing, with its folder)")
    src.add_argument("--image_path", type=Path,
                     help="folder of the images, as the database names them (COLMAP's image_path); features "
                          "and matches missing from the database are computed with COLMAP's SIFT (CPU)")
    if demo:
        src.add_argument("--demo", action="store_true",
                         help="run on a built-in rendered scene (six cameras of different, known focal "
                              "lengths) and compare with the truth; needs no data")
    out = p.add_argument_group("output")
    out.add_argument("--output_path", "--output", type=Path, default=None, dest="output_path",
                     help="output folder (default: hartley/ next to the database"
                          + ("; demo: hartley-demo/)" if demo else ")"))
    out.add_argument("--overwrite", action="store_true",
                     help="allow an output folder that holds other files (an earlier run's is replaced)")
    opt = p.add_argument_group("options (override the preset)")
    opt.add_argument("--config", metavar="PRESET",
                     help="a TOML file, or a preset shipped with colmap-hartley: default, few-images (2-3 photos), "
                          "large (hundreds)")
    if demo:
        opt.add_argument("--mapper", choices=[m.value for m in Mapper],
                         help="continue with COLMAP's incremental mapper, or run its global mapper from our "
                              "calibration; auto (default): global from 200 images of a scene on, where it was "
                              "faster at equal accuracy (mapping.global_min_images)")
    else:
        opt.add_argument("--mark_priors", action="store_true",
                         help='set has_prior_focal_length = 1 on the cameras whose focal status is "ok", for your '
                              "own mapper (its risk: below)")
    opt.add_argument("--share", choices=[m.value for m in ShareMode],
                     help="one focal for images of one size: when the pairs agree (auto), or force it")
    opt.add_argument("--camera_mode", choices=[m.value for m in CameraMode],
                     help="cameras made when importing images: one per image (default) or one shared")
    opt.add_argument("--num_threads", type=int, help="threads for COLMAP (default 2)")
    opt.add_argument("--seed", type=int, help="random seed, 0 to 2147483647 (default 0: runs are repeatable)")
    opt.add_argument("--lock_timeout", type=float, metavar="SECONDS",
                     help="how long to wait for a database another program holds (COLMAP's GUI, another run) "
                          "before giving up with nothing written (default 30)")
    if demo:
        opt.add_argument("--no_render", action="store_true", help="skip the PNG rendering")
    opt.add_argument("--require_focal", action="store_true",
                     help="exit with status 2 when no focal length could be recovered from the images")
    log = p.add_argument_group("messages")
    log.add_argument("-v", "--verbose", action="store_true",
                     help="every message with its level and module, debug messages, COLMAP's own log and "
                          "tracebacks on errors")
    log.add_argument("-q", "--quiet", action="store_true", help="warnings and the summary only; no progress bars")


class _Parser(argparse.ArgumentParser):
    """Bad flags are bad input like any other: one line, exit status 1."""

    def error(self, message):
        self.exit(1, f"colmap-hartley: error: {message} (see {self.prog} --help)\n")


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="colmap-hartley", description=DESCRIPTION,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    p = sub.add_parser("init", help="calibrate the cameras and reconstruct (the main job)",
                       description=DESCRIPTION, epilog=INIT_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_common(p, demo=True)
    c = sub.add_parser("calibrate", help="calibrate the cameras into the database and stop (for other mappers)",
                       description=CALIBRATE_DESCRIPTION, epilog=CALIBRATE_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_common(c, demo=False)
    return parser


def _overrides(args) -> dict:
    o: dict = {}
    if getattr(args, "mapper", None):
        o.setdefault("mapping", {})["mapper"] = args.mapper
    if args.share:
        o.setdefault("calibration", {})["share"] = args.share
    if args.camera_mode:
        o.setdefault("features", {})["camera_mode"] = args.camera_mode
    if args.num_threads is not None:
        o["num_threads"] = args.num_threads
    if args.seed is not None:
        o["seed"] = args.seed
    if args.lock_timeout is not None:
        o["lock_timeout"] = args.lock_timeout
    if getattr(args, "no_render", False):
        o.setdefault("export", {})["render"] = False
    if getattr(args, "mark_priors", False):
        o.setdefault("write", {})["mark_priors"] = True
    return o


NO_FOCAL = ("no focal length could be recovered from these images (every pair is degenerate or "
            "ill-conditioned, see report.json)")


def _finish(report, args, *, then: str) -> int:
    """The exit status of a finished run (the summary is printed); `then` ends the no-focal line."""
    if not report.focal_recovered:
        print(f"colmap-hartley: {'error' if args.require_focal else 'warning'}: {NO_FOCAL}; {then}", file=sys.stderr)
        return 2 if args.require_focal else 0
    return 0


def _input(args) -> tuple[Path, Path | None, Path]:
    if args.database_path is None:
        from colmap_hartley.pipeline import InitError

        raise InitError("--database_path is required" + (" (or --demo for the built-in scene)"
                                                          if args.command == "init" else ""))
    db = args.database_path
    return db, args.image_path, args.output_path or db.parent / "hartley"


def _demo_input(args) -> tuple[Path, Path, Path, dict[str, float]]:
    """The demo scene rendered anew: its database, images, output folder and true focal lengths."""
    import time

    from colmap_hartley import demo

    output = args.output_path or Path("hartley-demo")
    scene_dir = output.parent / (output.name + "-scene")
    t0 = time.perf_counter()
    scene = demo.make_demo_scene(scene_dir)
    db = scene_dir / "database.db"
    if db.exists():
        db.unlink()  # the demo is built anew each time
    console.info("%-9s %d images rendered into %s, %.1f s", "demo", len(scene.cameras), scene.image_dir,
                 time.perf_counter() - t0)
    return db, scene.image_dir, output, {n: c.focal for n, c in scene.cameras.items()}


def run_init(args) -> int:
    from colmap_hartley import pipeline
    from colmap_hartley.options import load_options
    from colmap_hartley.summary import format_summary

    options = load_options(args.config, _overrides(args))
    truth = None
    if args.demo:
        db, image_path, output, truth = _demo_input(args)
    else:
        db, image_path, output = _input(args)
    report = pipeline.init(db, image_path=image_path, output=output, options=options,
                           overwrite=args.overwrite or args.demo, progress=args.bars, options_file=args.config)
    if truth:
        report.truth_focal = truth
        report.write(Path(report.output))
    print(format_summary(report, verbose=args.verbose), flush=True)
    if report.registered_images < 2:
        print("colmap-hartley: error: no model could be reconstructed", file=sys.stderr)
        return 1
    return _finish(report, args, then="the model starts from COLMAP's guess")


def run_calibrate(args) -> int:
    from colmap_hartley import pipeline
    from colmap_hartley.options import load_options
    from colmap_hartley.summary import format_summary

    options = load_options(args.config, _overrides(args))
    db, image_path, output = _input(args)
    report = pipeline.calibrate_only(db, image_path=image_path, output=output, options=options,
                                     overwrite=args.overwrite, progress=args.bars, options_file=args.config)
    print(format_summary(report, verbose=args.verbose), flush=True)
    console.info("next: your own mapper on the database, e.g. pycolmap.incremental_mapping(%r, %s, 'sparse')",
                 str(db), repr(str(image_path)) if image_path is not None else "IMAGE_PATH")
    return _finish(report, args, then="the database keeps COLMAP's guess")


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGTERM, _raise_interrupt)  # the same clean stop as Ctrl-C
    for stream in (sys.stdout, sys.stderr):  # image names a terminal's encoding cannot show
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    verbose = False
    try:
        args = _build_parser().parse_args(argv)
        verbose = args.verbose
        from colmap_hartley import console as output

        verbosity = output.Verbosity.VERBOSE if args.verbose else output.Verbosity.QUIET if args.quiet \
            else output.Verbosity.NORMAL
        output.configure(verbosity)
        args.bars = output.bars_enabled(verbosity)
        # Again: importing pycolmap installs glog's handler, which would abort the process instead.
        signal.signal(signal.SIGTERM, _raise_interrupt)
        from colmap_hartley.colmap.database import DatabaseError
        from colmap_hartley.colmap.mapping import MappingError
        from colmap_hartley.files import WriteFailed
        from colmap_hartley.options import ConfigError
        from colmap_hartley.pipeline import InitError

        try:
            return {"init": run_init, "calibrate": run_calibrate}[args.command](args)
        # OSError: a file the code does not write through `files` (or reads), still one line.
        except (InitError, DatabaseError, WriteFailed, ConfigError, MappingError, OSError) as exc:
            if verbose:
                raise
            print(f"colmap-hartley: error: {exc}", file=sys.stderr)
            return 1
    except KeyboardInterrupt:
        print("colmap-hartley: interrupted; the database is unchanged by the step that was running "
              "(writes are transactions; the backup is next to it)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
