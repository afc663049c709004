"""A changed model handed back to COLMAP's mapper: registration of the images left out, re-triangulation,
global bundle adjustment and point filtering."""

from __future__ import annotations

import os
import time
from collections.abc import Iterable
from dataclasses import dataclass

import pycolmap

from colmap_hartley.colmap.bundle_adjustment import BA_MIN_RESIDUALS_FOR_THREADS

__all__ = ["MapperRun", "ModelSize", "mapper_refinement"]


@dataclass
class ModelSize:
    registered: int  # images
    points: int


@dataclass
class MapperRun:
    """What one hand-back to the mapper did."""

    before: ModelSize
    after: ModelSize
    newly_registered: list[int]  # image ids
    refine_principal_point: bool
    seconds: float


def _size(rec: pycolmap.Reconstruction) -> ModelSize:
    return ModelSize(rec.num_reg_images(), rec.num_points3D())


def _pipeline_options(pipeline_options: pycolmap.IncrementalPipelineOptions | None, *, num_threads: int,
                      seed: int) -> pycolmap.IncrementalPipelineOptions:
    o = pipeline_options or pycolmap.IncrementalPipelineOptions()
    if pipeline_options is None:
        o.num_threads = num_threads
        o.mapper.num_threads = num_threads
        o.ba_min_num_residuals_for_cpu_multi_threading = BA_MIN_RESIDUALS_FOR_THREADS
        o.random_seed = o.mapper.random_seed = o.triangulation.random_seed = seed
    return o


def _register_remaining(mapper: pycolmap.IncrementalMapper, o: pycolmap.IncrementalPipelineOptions,
                        mopts: pycolmap.IncrementalMapperOptions, tri: pycolmap.IncrementalTriangulatorOptions
                        ) -> list[int]:
    """Register the images the mapper finds, one at a time as the incremental mapper does; their ids."""
    registered = []
    while True:
        ok = False
        for iid in mapper.find_next_images(mopts, False):
            if mapper.register_next_image(mopts, iid):
                mapper.triangulate_image(tri, iid)
                mapper.iterative_local_refinement(o.ba_local_max_refinements, o.ba_local_max_refinement_change,
                                                  mopts, o.get_local_bundle_adjustment(), tri, iid)
                registered.append(int(iid))
                ok = True
                break
        if not ok:
            return registered


def mapper_refinement(rec: pycolmap.Reconstruction, db_path: str | os.PathLike[str], *,
                      pipeline_options: pycolmap.IncrementalPipelineOptions | None = None, register: bool = True,
                      refine_principal_point: bool | None = None, num_threads: int, seed: int,
                      image_names: Iterable[str] = ()) -> tuple[pycolmap.Reconstruction, MapperRun]:
    """What COLMAP's mapper does after its last image, on a model whose cameras changed: complete
    and merge tracks, re-triangulate, global BA and point filtering until the observations settle
    (`IncrementalMapper.iterative_global_refinement`); with `register`, images of the database (of
    `image_names` when given: one scene) that are not in the model yet are registered first (as
    the incremental mapper would).

    `rec` must use the database's camera, rig, frame and image ids (see `split_cameras`,
    `new_camera_ids`). `pipeline_options` is an `IncrementalPipelineOptions` (defaults: COLMAP's,
    `num_threads` threads, the seed). `refine_principal_point` defaults to "yes if any camera's principal
    point is off its centre" (a freed principal point stays free). Returns a new model and a record."""
    t0 = time.perf_counter()
    o = _pipeline_options(pipeline_options, num_threads=num_threads, seed=seed)
    pycolmap.set_random_seed(seed)
    if refine_principal_point is None:
        refine_principal_point = any(
            abs(c.principal_point_x - c.width / 2) > 1e-6 or abs(c.principal_point_y - c.height / 2) > 1e-6
            for c in rec.cameras.values())
    o.ba_refine_principal_point = bool(refine_principal_point)
    rec = pycolmap.Reconstruction(rec)
    before = _size(rec)
    with pycolmap.Database.open(str(os.fspath(db_path))) as db:
        copt = pycolmap.DatabaseCacheOptions()
        copt.min_num_matches = o.min_num_matches
        copt.image_names = set(image_names) or set(o.image_names)
        cache = pycolmap.DatabaseCache.create(db, copt)
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(rec)
    mopts, tri = o.get_mapper(), o.get_triangulation()
    registered = _register_remaining(mapper, o, mopts, tri) if register else []
    mapper.iterative_global_refinement(o.ba_global_max_refinements, o.ba_global_max_refinement_change, mopts,
                                       o.get_global_bundle_adjustment(), tri)
    out = pycolmap.Reconstruction(mapper.reconstruction)
    mapper.end_reconstruction(False)
    out.update_point_3d_errors()
    return out, MapperRun(before, _size(out), registered, bool(refine_principal_point), time.perf_counter() - t0)
