"""COLMAP's mappers, continued from our two-view model (`two_view`) or from our calibration alone.

Verified against pycolmap 4.2.1:

* ``pycolmap.incremental_mapping(..., input_path=dir)`` continues from a model on disk; it then
  writes ONLY model 0, directly into ``output_path`` (without ``input_path`` it writes
  ``output_path/<i>``). Its ``next_image_callback`` takes no arguments and runs on the
  mapper thread (keep it short). Ctrl-C is checked about once a second inside that callback.
* Models the mappers write are checked like ours (`models`): ``Reconstruction.write`` ignores write errors.
* Every pycolmap call that opens the database goes through :func:`database.call_colmap`: COLMAP has no
  busy timeout, so a lock of another program would fail it at once.
* ``pycolmap.global_mapping`` (GLOMAP inside COLMAP) starts from the intrinsics in the
  database and does NOT calibrate them itself; it logs a warning when fewer than 50 % of the
  cameras have ``has_prior_focal_length``, and it filters observations of prior-focal cameras
  with a 2x stricter angular threshold. Focal lengths are refined in its bundle adjustment
  unless ``refine_focal_length=False``.

Determinism: every entry point takes ``num_threads`` and ``seed``; the seed goes to
``pycolmap.set_random_seed`` and to every ``random_seed`` option COLMAP exposes (pipeline,
mapper, triangulator, global mapper, rotation averaging, positioner). Multi-threaded Ceres
solves (from ``BA_MIN_RESIDUALS_FOR_THREADS`` residuals on) are not bit-reproducible, so
``num_threads=1`` is the only fully deterministic setting.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import pycolmap
from tqdm import tqdm

from colmap_hartley.colmap.bundle_adjustment import BA_MIN_RESIDUALS_FOR_THREADS
from colmap_hartley.colmap.database import ImageRecord, call_colmap
from colmap_hartley.colmap.models import check_written, write_reconstruction
from colmap_hartley.validation import check_fields

logger = logging.getLogger(__name__)

__all__ = [
    "Mapper",
    "MappingError",
    "MappingOptions",
    "MappingResult",
    "chosen_mapper",
    "continue_incremental",
    "global_mapping",
    "incremental_from_scratch",
    "incremental_options",
    "run_mapping",
    "set_colmap_verbosity",
]


class MappingError(RuntimeError):
    """A reconstruction step could not produce a usable model; ``str(err)`` says why."""


class Mapper(StrEnum):
    INCREMENTAL = "incremental"  # COLMAP's incremental mapper, continued from our two-view model
    GLOBAL = "global"  # COLMAP's global mapper (GLOMAP) from our calibration
    AUTO = "auto"  # global from `global_min_images` images on, incremental below (docs/scaling.md)


@dataclass(kw_only=True)
class MappingOptions:
    mapper: Mapper = Mapper.AUTO
    # "auto": the global mapper from this many images of a scene on. On the rendered demo scene it mapped
    # 200 views in 0.66x the incremental mapper's time at equal accuracy, and was slower at 25-100 views
    # (1.78x, 1.51x, 1.17x): docs/scaling.md, "Which mapper".
    global_min_images: int = 200
    # COLMAP's defaults are 30 and 10; forward-moving phone sequences need the lower values (field.md).
    abs_pose_min_num_inliers: int = 15
    min_model_size: int = 3
    refine_focal_length: bool = True
    multiple_models: bool = True
    # Degrees; over `retry_unregistered` left out: again at `relaxed_tri_angle` (forward motion), then COLMAP's seed.
    min_tri_angle: float = 1.5
    relaxed_tri_angle: float = 0.5
    retry_unregistered: float = 0.0
    # The two-view model's bundle adjustment: its iterations, and the error (px) beyond which its points go.
    two_view_max_num_iterations: int = 100
    two_view_max_point_error: float = 4.0

    def __post_init__(self):
        check_fields(self, positive=("abs_pose_min_num_inliers", "min_model_size", "min_tri_angle", "global_min_images",
                                     "relaxed_tri_angle", "two_view_max_num_iterations",
                                     "two_view_max_point_error"), fractions=("retry_unregistered",))


def _seed_everything(seed: int | None) -> int:
    s = -1 if seed is None else int(seed)
    if s >= 0:
        pycolmap.set_random_seed(s)
    return s


def incremental_options(
    options: MappingOptions | None,
    *,
    num_threads: int,
    seed: int | None,
    constant_camera_ids: Iterable[int] = (),
    min_tri_angle: float | None = None,
    image_names: Iterable[str] = (),
) -> pycolmap.IncrementalPipelineOptions:
    """``IncrementalPipelineOptions`` with the knobs that decide forward-motion sets like ``lund``.

    ``options`` None keeps COLMAP's own defaults (only threads and seeds are set). Otherwise:
    ``abs_pose_min_num_inliers``, ``min_model_size``, ``multiple_models``, and
    ``refine_focal_length`` (False keeps every focal fixed in bundle adjustment AND in
    absolute-pose estimation: no P4Pf); ``min_tri_angle`` (degrees, default the options') is the
    smallest angle at which points are triangulated and kept. ``constant_camera_ids`` keeps those
    cameras' intrinsics fixed; ``image_names`` restricts mapping to these images.
    """
    o = pycolmap.IncrementalPipelineOptions()
    o.num_threads = num_threads
    o.mapper.num_threads = num_threads
    o.ba_min_num_residuals_for_cpu_multi_threading = BA_MIN_RESIDUALS_FOR_THREADS
    s = _seed_everything(seed)
    o.random_seed = s
    o.mapper.random_seed = s
    o.triangulation.random_seed = s
    o.constant_cameras = set(int(c) for c in constant_camera_ids)
    o.image_names = list(image_names)
    if options is None:
        return o
    o.min_model_size = options.min_model_size
    o.multiple_models = options.multiple_models
    o.mapper.abs_pose_min_num_inliers = options.abs_pose_min_num_inliers
    o.ba_refine_focal_length = options.refine_focal_length
    o.mapper.abs_pose_refine_focal_length = options.refine_focal_length
    o.ba_refine_principal_point = False
    # Triangulating and keeping points seen at small angles: what forward motion offers.
    angle = options.min_tri_angle if min_tri_angle is None else min_tri_angle
    o.triangulation.min_angle = angle
    o.mapper.filter_min_tri_angle = angle
    return o


def continue_incremental(
    db_path: str | os.PathLike[str],
    image_path: str | os.PathLike[str],
    init_dir: str | os.PathLike[str],
    output_dir: str | os.PathLike[str],
    options: pycolmap.IncrementalPipelineOptions,
    *,
    on_image_registered: Callable[[], None] | None = None,
    overwrite: bool = False,
    lock_timeout: float,
) -> dict[int, pycolmap.Reconstruction]:
    """Continue COLMAP's incremental mapper from the model in ``init_dir``; models go to ``output_dir/<i>``.

    ``options``: see :func:`incremental_options`. ``on_image_registered()`` is called (no arguments,
    on COLMAP's thread) after each newly registered image, e.g. to advance a tqdm bar. Model 0 is
    the one grown from ``init_dir``; with ``multiple_models`` COLMAP may add further models from
    seeds it picks itself.
    ``output_dir`` must not contain models already unless ``overwrite``. Returns {} if COLMAP
    produced nothing.
    """
    init = Path(init_dir)
    if not (init / "images.bin").exists() and not (init / "images.txt").exists():
        raise MappingError(f"no COLMAP model in {init} (write the two-view model there first)")
    out = Path(output_dir)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise MappingError(f"output directory {out} is not empty (choose another or pass overwrite=True)")
        for child in out.iterdir():
            if child.is_dir() and child.name.isdigit():
                shutil.rmtree(child)
    out.mkdir(parents=True, exist_ok=True)
    _seed_everything(options.random_seed)
    # Continuing from input_path, COLMAP writes only model 0, into output_path itself: the others are written here.
    models = call_colmap(lambda: pycolmap.incremental_mapping(
        str(db_path),
        str(image_path),
        str(out / "0"),
        options,
        input_path=str(init),
        next_image_callback=on_image_registered,
    ), db_path, timeout=lock_timeout)
    check_written({i: m for i, m in models.items() if i == 0}, lambda i: out / "0")
    for idx, rec in models.items():
        if idx != 0:
            write_reconstruction(rec, out / str(idx))
        logger.info("incremental model %d: %d/%d images registered, %d points",
                    idx, rec.num_reg_images(), rec.num_images(), rec.num_points3D())
    return dict(models)


def incremental_from_scratch(
    db_path: str | os.PathLike[str],
    image_path: str | os.PathLike[str],
    output_dir: str | os.PathLike[str],
    *,
    options: pycolmap.IncrementalPipelineOptions,
    on_image_registered: Callable[[], None] | None = None,
    lock_timeout: float,
) -> dict[int, pycolmap.Reconstruction]:
    """COLMAP's incremental mapper choosing its own seed pair, from the intrinsics in the database;
    models go to ``output_dir/<i>``."""
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    _seed_everything(options.random_seed)
    models = call_colmap(lambda: pycolmap.incremental_mapping(str(db_path), str(image_path), str(out), options,
                                                              next_image_callback=on_image_registered),
                         db_path, timeout=lock_timeout)
    check_written(models, lambda i: out / str(i))
    for idx, rec in models.items():
        logger.info("incremental model %d (COLMAP's own seed): %d images registered, %d points",
                    idx, rec.num_reg_images(), rec.num_points3D())
    return dict(models)


def global_mapping(
    db_path: str | os.PathLike[str],
    image_path: str | os.PathLike[str],
    output_dir: str | os.PathLike[str],
    options: MappingOptions | None,
    *,
    num_threads: int,
    seed: int | None,
    image_names: Iterable[str] = (),
    lock_timeout: float,
) -> dict[int, pycolmap.Reconstruction]:
    """COLMAP 4.2.1's global mapper (GLOMAP) from the intrinsics currently in the database.

    It does not estimate focal lengths itself: write them into the database first. Focal lengths
    are refined in its bundle adjustment unless ``options.refine_focal_length`` is False;
    ``options`` None keeps COLMAP's defaults (only threads and seeds are set). Models go to
    ``output_dir/<i>``; returns {} when it failed.
    """
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    o = pycolmap.GlobalPipelineOptions()
    o.num_threads = num_threads
    o.mapper.num_threads = num_threads
    s = _seed_everything(seed)
    o.random_seed = s
    o.mapper.random_seed = s
    o.mapper.rotation_averaging.random_seed = s
    o.mapper.global_positioning.random_seed = s
    o.mapper.retriangulation.random_seed = s
    o.mapper.global_positioning.use_gpu = False
    o.mapper.bundle_adjustment.ceres.use_gpu = False
    o.mapper.bundle_adjustment.ceres.min_num_residuals_for_cpu_multi_threading = BA_MIN_RESIDUALS_FOR_THREADS
    o.image_names = list(image_names)
    if options is not None:
        o.mapper.bundle_adjustment.refine_focal_length = options.refine_focal_length
        o.min_model_size = options.min_model_size
    models = call_colmap(lambda: pycolmap.global_mapping(str(db_path), str(image_path), str(out), o), db_path,
                         timeout=lock_timeout)
    check_written(models, lambda i: out / str(i))
    for idx, rec in models.items():
        logger.info("global model %d: %d/%d images registered, %d points",
                    idx, rec.num_reg_images(), rec.num_images(), rec.num_points3D())
    return dict(models)


@dataclass
class MappingResult:
    """The models of the mapping stage (written to OUTPUT/sparse/<i>) and how they were obtained."""

    models: dict[int, pycolmap.Reconstruction]
    attempts: list[tuple[str, int]] = field(default_factory=list)  # (what was tried, images registered)

    @property
    def best(self) -> pycolmap.Reconstruction | None:
        """The model with the most registered images."""
        return max(self.models.values(), key=lambda m: m.num_reg_images(), default=None)


def _quality(models: Mapping[int, pycolmap.Reconstruction]) -> tuple:
    best = max(models.values(), key=lambda m: m.num_reg_images(), default=None)
    if best is None:
        return (0, 0.0)
    return (best.num_reg_images(), -(best.compute_mean_reprojection_error() or 0.0))


def drop_bogus_cameras(models: dict[int, pycolmap.Reconstruction], folder: Path) -> list[str]:
    """De-register, in each model, the images whose camera COLMAP's own rule calls bogus (focal length
    outside 0.1-10x the image size, or an extra parameter beyond 1: its mapper's defaults); the models
    that change are written again in ``folder/<i>``, those left with fewer than two images removed.
    COLMAP filters such images while it maps but not after its last bundle adjustment, which on a
    fresh draw of cropped photos ended one camera at 49 million px. Returns the images taken out."""
    o = pycolmap.IncrementalMapperOptions()
    dropped = []
    for idx in list(models):
        rec = models[idx]
        bogus = {c for c, cam in rec.cameras.items()
                 if cam.has_bogus_params(o.min_focal_length_ratio, o.max_focal_length_ratio, o.max_extra_param)}
        if not bogus:
            continue
        frames = {rec.images[i].frame_id for i in rec.reg_image_ids() if rec.images[i].camera_id in bogus}
        if not frames:
            continue
        dropped += sorted(rec.images[i].name for i in rec.reg_image_ids() if rec.images[i].frame_id in frames)
        for f in frames:
            rec.deregister_frame(f)
        if rec.num_reg_images() < 2:
            del models[idx]
            shutil.rmtree(folder / str(idx), ignore_errors=True)
        else:
            write_reconstruction(rec, folder / str(idx))
    if dropped:
        names = sorted(set(dropped))  # an image can be in two of the models
        logger.warning("%d image(s) left out of the model: COLMAP's bundle adjustment left their camera "
                       "parameters bogus (%s)", len(names), ", ".join(names[:5]))
    return dropped


def chosen_mapper(options: MappingOptions, num_images: int) -> Mapper:
    """The mapper for a scene of `num_images` images: "auto" picks the global one from
    `options.global_min_images` on."""
    if options.mapper is Mapper.AUTO:
        return Mapper.GLOBAL if num_images >= options.global_min_images else Mapper.INCREMENTAL
    return options.mapper


def run_mapping(db_path: Path, image_dir: Path, output: Path, init_rec: pycolmap.Reconstruction | None,
                images: Mapping[str, ImageRecord], options: MappingOptions, *, num_threads: int, seed: int,
                progress: bool = False, lock_timeout: float, restrict: bool = False) -> MappingResult:
    """The mapping stage: continue from the two-view model (OUTPUT/init) into OUTPUT/sparse/<i>.

    ``images`` are the images to map (one scene); with ``restrict`` COLMAP is told to map only these
    (``image_names``), for a database that holds other scenes too.
    With two images the two-view model is the reconstruction (COLMAP itself gives none there).
    Incremental: our seed first; when images are left out, the same with points triangulated from
    smaller angles (forward motion), then COLMAP choosing its own seed from our calibration; the
    most complete model wins. Cameras with a user prior keep their intrinsics fixed.
    """
    sparse = output / "sparse"
    names = sorted(images) if restrict else ()
    if len(images) == 2:
        write_reconstruction(init_rec, sparse / "0")
        return MappingResult({0: init_rec}, [("two-view model", init_rec.num_reg_images())])
    if chosen_mapper(options, len(images)) is Mapper.GLOBAL:
        models = global_mapping(db_path, image_dir, sparse, options, num_threads=num_threads, seed=seed,
                                image_names=names, lock_timeout=lock_timeout)
        drop_bogus_cameras(models, sparse)
        if models or options.mapper is Mapper.GLOBAL:
            return MappingResult(models, [("global mapper", _quality(models)[0])])
        logger.warning("COLMAP's global mapper gave no model of the %d images: mapping incrementally", len(images))
    constant = sorted({r.camera_id for r in images.values() if r.has_prior_focal_length})

    def attempt(name: str, out: Path, tri_angle: float, own_seed: bool) -> dict:
        inc = incremental_options(options, num_threads=num_threads, seed=seed, constant_camera_ids=constant,
                                  min_tri_angle=tri_angle, image_names=names)
        bar = tqdm(total=len(images), initial=2 if own_seed else 0, desc=f"mapping ({name})", unit="image",
                   disable=not progress, leave=False)
        try:
            if own_seed:
                return continue_incremental(db_path, image_dir, output / "init", out, inc,
                                            on_image_registered=lambda: bar.update(1), overwrite=True,
                                            lock_timeout=lock_timeout)
            return incremental_from_scratch(db_path, image_dir, out, options=inc,
                                            on_image_registered=lambda: bar.update(1), lock_timeout=lock_timeout)
        finally:
            bar.close()

    attempts = []
    if init_rec is not None:
        attempts.append(("seed", options.min_tri_angle, True))
        if options.relaxed_tri_angle < options.min_tri_angle:
            attempts.append(("seed, small angles", options.relaxed_tri_angle, True))
    attempts.append(("COLMAP's seed", options.min_tri_angle, False))
    result, best_dir = MappingResult({}), None
    for i, (name, tri, own) in enumerate(attempts):
        if i and _quality(result.models)[0] > (1.0 - options.retry_unregistered) * len(images) - 1e-9:
            break
        if i:
            logger.info("%d of %d images registered: mapping again (%s)", _quality(result.models)[0],
                        len(images), name)
        out = sparse if i == 0 else output / f"sparse-try{i}"
        models = attempt(name, out, tri, own)
        drop_bogus_cameras(models, out)
        result.attempts.append((name, _quality(models)[0]))
        if _quality(models) > _quality(result.models):
            if best_dir is not None and best_dir != out:
                shutil.rmtree(best_dir, ignore_errors=True)
            result.models, best_dir = models, out
        else:
            shutil.rmtree(out, ignore_errors=True)
    if best_dir is not None and best_dir != sparse:
        shutil.rmtree(sparse, ignore_errors=True)
        best_dir.rename(sparse)
    return result


def set_colmap_verbosity(verbose: bool) -> None:
    """COLMAP logs every step through glog on stderr; keep warnings only unless verbose."""
    pycolmap.logging.minloglevel = 0 if verbose else 1
