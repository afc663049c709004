"""Command line: `colmap-hartley init ...` (a thin layer over `colmap_hartley.pipeline.init`)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path

from colmap_hartley import __version__

logger = logging.getLogger("colmap_hartley")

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
  OUTPUT/report.json      per image focal_init, focal_status, focal_sigma, focal_final; per pair
                          inliers, conditioning, status, f1, f2; the initial pair; timings.

Examples:
  colmap-hartley init --demo                               built-in scene, no data needed
  colmap-hartley init --db project.db --image_path images  extract, match, calibrate, map
  colmap-hartley init --db project.db --config configs/few-images.toml
Exit status: 0 done; 1 bad input or nothing reconstructed; 2 done, but no focal length could be
recovered from the images (every pair degenerate: the model starts from COLMAP's guess and its
bundle adjustment); 130 interrupted (SIGINT or SIGTERM)."""


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="colmap-hartley", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("init", help="calibrate the cameras and reconstruct (the main job)",
                       description=DESCRIPTION, epilog=INIT_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group("input")
    src.add_argument("--db", type=Path, help="COLMAP database (created from --image_path if missing)")
    src.add_argument("--image_path", type=Path,
                     help="folder of the images; features and matches missing from the database are "
                          "computed with COLMAP's SIFT (CPU)")
    src.add_argument("--demo", action="store_true",
                     help="run on a built-in rendered scene (six cameras of different, known focal "
                          "lengths) and compare with the truth; needs no data")
    out = p.add_argument_group("output")
    out.add_argument("--output", type=Path, default=None,
                     help="output folder (default: hartley/ next to the database; demo: hartley-demo/)")
    out.add_argument("--overwrite", action="store_true",
                     help="allow an output folder that holds other files (an earlier run's is replaced)")
    opt = p.add_argument_group("options (override the preset)")
    opt.add_argument("--config", type=Path,
                     help="TOML preset (configs/default.toml, configs/large.toml, configs/few-images.toml)")
    opt.add_argument("--mapper", choices=["incremental", "global"],
                     help="continue with COLMAP's incremental mapper (default) or run its global mapper "
                          "from our calibration")
    opt.add_argument("--share", choices=["auto", "always", "never"],
                     help="one focal for images of one size: when the pairs agree (auto), or force it")
    opt.add_argument("--camera_mode", choices=["per_image", "single"],
                     help="cameras made when importing images: one per image (default) or one shared")
    opt.add_argument("--num_threads", type=int, help="threads for COLMAP (default 2)")
    opt.add_argument("--seed", type=int, help="random seed (default 0: runs are repeatable)")
    opt.add_argument("--no_render", action="store_true", help="skip the PNG rendering")
    log = p.add_argument_group("messages")
    log.add_argument("-v", "--verbose", action="store_true",
                     help="debug messages, COLMAP's own log and tracebacks on errors")
    log.add_argument("-q", "--quiet", action="store_true", help="warnings and the summary only; no progress bars")
    return parser


def _overrides(args) -> dict:
    o: dict = {}
    if args.mapper:
        o.setdefault("mapping", {})["mapper"] = args.mapper
    if args.share:
        o.setdefault("calibration", {})["share"] = args.share
    if args.camera_mode:
        o.setdefault("features", {})["camera_mode"] = args.camera_mode
    if args.num_threads is not None:
        o["num_threads"] = args.num_threads
    if args.seed is not None:
        o["seed"] = args.seed
        o.setdefault("calibration", {})["seed"] = args.seed
    if args.no_render:
        o.setdefault("export", {})["render"] = False
    return o


def _fmt(v, spec="{:.1f}"):
    return "-" if v is None else spec.format(v)


def summary(report: dict, truth: dict | None = None) -> str:
    """The readable account printed at the end of a run."""
    lines = []
    head = f"{'image':<24} {'focal_init':>10} {'sigma':>6} {'focal_final':>11}  status"
    if truth:
        head = f"{'image':<24} {'true':>8} {'focal_init':>10} {'err':>6} {'sigma':>6} {'focal_final':>11} {'err':>6}  status"
    lines.append(head)
    for name, im in sorted(report["images"].items()):
        sig = _fmt(None if im["focal_sigma"] is None else 100 * im["focal_sigma"], "{:.1f}%")
        status = im["focal_status"] + ("" if im["registered"] else "; not registered")
        if truth:
            f = truth.get(name)
            e1 = None if (f is None or im["focal_init"] is None) else 100 * (im["focal_init"] / f - 1)
            e2 = None if (f is None or im["focal_final"] is None) else 100 * (im["focal_final"] / f - 1)
            lines.append(f"{name[:24]:<24} {_fmt(f):>8} {_fmt(im['focal_init']):>10} {_fmt(e1, '{:+.1f}%'):>6} "
                         f"{sig:>6} {_fmt(im['focal_final']):>11} {_fmt(e2, '{:+.1f}%'):>6}  {status}")
        else:
            lines.append(f"{name[:24]:<24} {_fmt(im['focal_init']):>10} {sig:>6} {_fmt(im['focal_final']):>11}  {status}")
    counts: dict[str, int] = {}
    for p in report["pairs"]:
        key = p["status"].split(":")[0].split(" (")[0]
        counts[key] = counts.get(key, 0) + 1
    lines.append("pairs: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items(), key=lambda kv: -kv[1])))
    for note in report["camera_sharing"]:
        lines.append("cameras: " + note)
    ip = report["initial_pair"]
    if ip is None:
        lines.append("initial pair: none of ours fit (see report.json); COLMAP chose its own")
    else:
        lines.append(f"initial pair: {ip['image1']} + {ip['image2']} ({ip['points']} points, median "
                     f"triangulation angle {ip['median_triangulation_angle_deg']:.1f} deg)")
    err = report["mean_reprojection_error"]
    lines.append(f"registered {report['registered_images']}/{report['num_images']} images, "
                 f"{report['points3D']} points, mean reprojection error {_fmt(err, '{:.2f}')} px")
    lines.append("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in report["timings_s"].items()))
    exp = report.get("export", {})
    lines.append(f"wrote {report['output']}/sparse/, report.json" + (", points.ply" if exp.get("ply") else "")
                 + (", points.png" if exp.get("png") else ""))
    if report.get("backup"):
        lines.append(f"database backup: {report['backup']}")
    return "\n".join(lines)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _configure_logging(verbose: bool, quiet: bool) -> None:
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger().setLevel(logging.WARNING)
    logger.setLevel(level)
    from colmap_hartley import mapping

    mapping.set_colmap_verbosity(verbose)


def run_init(args) -> int:
    from colmap_hartley import pipeline
    from colmap_hartley.options import load_options

    options = load_options(args.config, _overrides(args))
    truth = None
    if args.demo:
        from colmap_hartley import demo

        output = args.output or Path("hartley-demo")
        scene_dir = output.parent / (output.name + "-scene")
        logger.info("rendering the demo scene into %s", scene_dir)
        scene = demo.make_demo_scene(scene_dir)
        db, image_path = scene_dir / "database.db", scene.image_dir
        truth = {n: c.focal for n, c in scene.cameras.items()}
        if db.exists():
            db.unlink()  # the demo is built anew each time
    else:
        if args.db is None:
            raise pipeline.InitError("--db is required (or --demo for the built-in scene)")
        db, image_path = args.db, args.image_path
        output = args.output or db.parent / "hartley"
    report = pipeline.init(db, image_path=image_path, output=output, options=options,
                           overwrite=args.overwrite or args.demo, progress=not args.quiet)
    if truth:
        report["truth_focal"] = truth
        (Path(report["output"]) / pipeline.REPORT_NAME).write_text(json.dumps(report, indent=2))
    print(summary(report, truth))
    if report["registered_images"] < 2:
        print("colmap-hartley: error: no model could be reconstructed", file=sys.stderr)
        return 1
    if all(im["focal_init"] is None for im in report["images"].values()):
        print("colmap-hartley: no focal length could be recovered from these images (every pair is "
              "degenerate or ill-conditioned, see report.json); the model starts from COLMAP's guess",
              file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    _configure_logging(args.verbose, args.quiet)
    signal.signal(signal.SIGTERM, _raise_interrupt)  # the same clean stop as Ctrl-C
    from colmap_hartley.database import DatabaseError
    from colmap_hartley.mapping import MappingError
    from colmap_hartley.options import ConfigError
    from colmap_hartley.pipeline import InitError

    try:
        if args.command == "init":
            return run_init(args)
        raise AssertionError(args.command)
    except KeyboardInterrupt:
        print("colmap-hartley: interrupted; the database is unchanged by the step that was running "
              "(writes are transactions; the backup is next to it)", file=sys.stderr)
        return 130
    except (InitError, DatabaseError, ConfigError, MappingError, FileNotFoundError, PermissionError) as exc:
        if args.verbose:
            raise
        print(f"colmap-hartley: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
