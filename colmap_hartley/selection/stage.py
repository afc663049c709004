"""Post-mapping model selection: shared camera or one camera per image, principal point fixed or free.

After COLMAP's mapper has produced a model, two questions about its intrinsics are decided on the
reprojection residuals of that model, each by refining the competing models on the same observations
and testing the nested pair: (a) `select_cameras`, (b) `select_principal_points`. A change is made only
when it is both significant (F-test and BIC) and material (effect sizes relative, not counts): real
residuals are not Gaussian noise (docs/measurements.md, "Model selection after mapping").
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import pycolmap

from colmap_hartley.selection.camera_sharing import select_cameras
from colmap_hartley.selection.cameras import reassign_cameras
from colmap_hartley.selection.decisions import Choice, Decision, DecisionKind
from colmap_hartley.selection.mapper import MapperRun, mapper_refinement
from colmap_hartley.selection.observations import TrimStats, observations, residuals, trim_outliers
from colmap_hartley.selection.options import SelectionOptions
from colmap_hartley.selection.principal_points import select_principal_points
from colmap_hartley.selection.refine import FROM_THE_OPTIMUM, refine
from colmap_hartley.selection.subsample import subsample_for_selection
from colmap_hartley.serialize import jsonable

logger = logging.getLogger(__name__)

__all__ = ["Selection", "SelectionStage", "Staged", "select_model"]


class SelectionStage(StrEnum):
    """After which decision the model was handed back to the mapper (or trimmed)."""

    CAMERAS_SPLIT = "cameras split"
    PRINCIPAL_POINTS_FREED = "principal points freed"


@dataclass
class Staged:
    """A record of one step of the selection, with the stage it followed."""

    stage: SelectionStage
    record: MapperRun | TrimStats

    def to_json(self) -> dict:
        return {"stage": self.stage.value, **jsonable(self.record)}


@dataclass
class Selection:
    """The selection step's model and record."""

    model: pycolmap.Reconstruction
    decisions: list[Decision]
    mapper: list[Staged] = field(default_factory=list)  # each hand-back to COLMAP's mapper
    trimmed: list[Staged] = field(default_factory=list)  # what `trim_outliers` took out, and where
    seconds: float = 0.0
    observations_used: int = 0  # by the tests: all the model's, or a subset of its tracks
    skipped: str = ""  # why no decision was tried ("": tried)

    @property
    def freed(self) -> list[int]:
        return [c for d in self.decisions for c in d.freed]

    def focal_spread(self) -> dict[int, float]:
        """camera -> |log| of its focal's change between the principal-point decision's two fits (every
        principal point at the centre, every one free); an unusable free fit counts as no change.
        None where the decision freed every camera's point and the data determined each one: the test
        rejected the centre for all of them, so its fit is no candidate (on web-like photos the
        spread made the sigmas 5-10x wider than the errors). A point freed without being determined
        keeps it: such a fit biases the others' focal too (a rendered plane: 0.15 % for 6-15 % off)."""
        out = {}
        for d in self.decisions:
            if d.what is DecisionKind.PRINCIPAL_POINTS:
                if d.stats.per_camera and all(v.free and v.determined for v in d.stats.per_camera):
                    continue
                for v in d.stats.per_camera:
                    if v.focal_centre > 0 and v.focal_free > 0:  # (NaN fails both)
                        out[v.camera_id] = abs(math.log(v.focal_free / v.focal_centre))
        return out

    def to_json(self) -> dict:
        return {"decisions": [d.to_json() for d in self.decisions], "mapper": jsonable(self.mapper),
                "outliers_removed": jsonable(self.trimmed), "observations_used": self.observations_used,
                **({"skipped": self.skipped} if self.skipped else {}), "seconds": round(self.seconds, 3)}


def _carry(whole: pycolmap.Reconstruction, fitted: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
    """`whole` (its points) with the cameras, the camera of each image and the poses that `fitted`, a fit on
    a subset of its tracks, has. The poses are brought into `whole`'s frame first (the similarity of the
    projection centres: the subset's gauge is its own), since poses and intrinsics fit each other: a
    principal point freed 170 px off the centre turns its image by degrees, and with its old pose a
    bundle adjustment ended 6.5 % off on the synthetic bench (docs/scaling.md)."""
    out = reassign_cameras(whole, dict(fitted.cameras.items()),
                           {int(i): int(im.camera_id) for i, im in fitted.images.items()})
    ids = [i for i in fitted.reg_image_ids() if i in whole.images and whole.images[i].has_pose]
    if len(ids) < 3:
        return out
    sim = pycolmap.estimate_sim3d(np.array([fitted.images[i].projection_center() for i in ids]),
                                  np.array([whole.images[i].projection_center() for i in ids]))
    if sim is None:
        return out
    aligned = pycolmap.Reconstruction(fitted)
    aligned.transform(sim)
    for fid, frame in aligned.frames.items():
        if frame.has_pose and fid in out.frames:
            out.frames[fid].rig_from_world = frame.rig_from_world
    return out


def select_model(rec: pycolmap.Reconstruction, options: SelectionOptions, *, num_threads: int, seed: int,
                 write_split: Callable[[pycolmap.Reconstruction], pycolmap.Reconstruction],
                 db_path: str | os.PathLike[str], image_names: Iterable[str] = ()) -> Selection:
    """The whole step: (a) camera sharing, then (b) principal points, each tested on the model's
    observations as they are (on a random subset of its tracks beyond `options.max_observations`: the
    chosen intrinsics are then carried to the whole model). After a split, `write_split(model)` writes
    the new cameras into the database and returns the model with the database's camera ids; a changed
    model is handed back to COLMAP's mapper (`mapper_refinement`: images not registered yet,
    re-triangulation, global BA, filtering), with the principal points held where (b) put them, and
    bundle-adjusted once more with the chosen freedoms, outliers out first (docs/measurements.md,
    "Outliers and the principal point"). `image_names` (default: all) are the images the mapper may
    register."""
    t0 = time.perf_counter()
    image_names = list(image_names)
    sub, obs = subsample_for_selection(rec, options, seed)
    behind = int(np.isnan(residuals(sub, obs)[:, 0]).sum())
    if behind > len(obs.image_ids) // 2:  # no fit of it is a least-squares fit of these observations
        why = f"{behind} of {len(obs.image_ids)} observations lie behind their cameras: the model is left as it is"
        logger.warning("model selection skipped: %s", why)
        return Selection(rec, [], observations_used=len(obs.image_ids), skipped=why,
                         seconds=time.perf_counter() - t0)
    fit, decisions = select_cameras(sub, options, num_threads=num_threads, obs=obs)
    out = Selection(rec if obs.subsampled else fit.rec, list(decisions), observations_used=len(obs.image_ids))
    if any(d.choice is Choice.SPLIT for d in decisions):
        chosen = _carry(rec, fit.rec) if obs.subsampled else fit.rec
        rec, run = mapper_refinement(write_split(chosen), db_path, refine_principal_point=False,
                                     num_threads=num_threads, seed=seed, image_names=image_names)
        out.mapper.append(Staged(SelectionStage.CAMERAS_SPLIT, run))
        sub, obs = subsample_for_selection(rec, options, seed)
        out.observations_used = len(obs.image_ids)
        fit = refine(sub, "pp at centre", obs=obs, options=options, num_threads=num_threads,
                     initial_trust_region=FROM_THE_OPTIMUM)  # the mapper's optimum
    fit, dpp = select_principal_points(fit, options, num_threads=num_threads, obs=obs)
    out.decisions.append(dpp)
    out.model = rec if obs.subsampled else fit.rec
    if dpp.freed:
        chosen = _carry(rec, fit.rec) if obs.subsampled else fit.rec
        cur, run = mapper_refinement(chosen, db_path, refine_principal_point=False, num_threads=num_threads,
                                     seed=seed, image_names=image_names)
        out.mapper.append(Staged(SelectionStage.PRINCIPAL_POINTS_FREED, run))
        cur, trimmed = trim_outliers(cur, options.trim_alpha)
        out.trimmed.append(Staged(SelectionStage.PRINCIPAL_POINTS_FREED, trimmed))
        if trimmed.removed:
            logger.info("model selection: %d of %d observations beyond %.2f px (%.4g of a Gaussian of sigma %.2f px) "
                        "taken out before the final fit", trimmed.removed, trimmed.observations,
                        trimmed.bound_px, options.trim_alpha, trimmed.sigma_px)
        out.model = refine(cur, "final", obs=observations(cur), refine_pp=set(dpp.freed), options=options,
                           num_threads=num_threads, covariance=False).rec
    out.seconds = time.perf_counter() - t0
    return out
