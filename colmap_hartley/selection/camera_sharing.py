"""Camera sharing after mapping: images that were given one shared camera keep it, or get one camera each."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pycolmap

from colmap_hartley.selection.cameras import mean_focal, shared_camera_groups, split_cameras
from colmap_hartley.selection.decisions import Choice, Decision, DecisionKind, SharedCamera
from colmap_hartley.selection.observations import Observations, observations
from colmap_hartley.selection.options import SelectionOptions
from colmap_hartley.selection.refine import FROM_THE_OPTIMUM, Fit, intrinsic_covariance, refine
from colmap_hartley.selection.statistics import NestedTest, nested_test
from colmap_hartley.serialize import jsonable

__all__ = ["ImageFocalChange", "SplitStats", "select_cameras"]


@dataclass
class ImageFocalChange:
    """One image's focal length with its own camera, against the shared one."""

    image_id: int
    name: str
    focal: float
    change: float  # relative to the shared focal length
    focal_sigma: float  # px, the principal point free (a nuisance)
    focal_sigma_pp_fixed: float
    z: float  # |change| in standard errors (focal_sigma)


@dataclass
class SplitStats:
    """The statistics of a camera decision (report.json: the nested test's fields, then these)."""

    test: NestedTest
    shared_focal: float
    split_focal_change_median: float
    split_focal_change_max: float
    images_changed: int  # material changes: beyond `split_min_focal_change` at more than `split_z`
    per_image: list[ImageFocalChange]
    seconds_refine: float

    def to_json(self) -> dict:
        return {**jsonable(self.test), "shared_focal": jsonable(self.shared_focal),
                "split_focal_change_median": jsonable(self.split_focal_change_median),
                "split_focal_change_max": jsonable(self.split_focal_change_max), "images_changed": self.images_changed,
                "per_image": jsonable(self.per_image), "seconds_refine": jsonable(self.seconds_refine)}


def _focal_changes(group: list[int], current: Fit, split: Fit, camera_id: int, sigma_px: float, *,
                   obs: Observations, options: SelectionOptions, num_threads: int) -> list[ImageFocalChange]:
    shared_f = mean_focal(current.rec.cameras[camera_id])
    nuisance = intrinsic_covariance(split.rec, principal_point_free=True, options=options, num_threads=num_threads,
                                    share=obs.share(split.rec))
    changes = []
    for iid in group:
        cam = split.rec.cameras[split.rec.images[iid].camera_id]
        f = mean_focal(cam)
        s_fixed = split.intrinsic_sigma.get(cam.camera_id)
        sf_fixed = float(s_fixed[0]) * sigma_px if s_fixed is not None and len(s_fixed) else float("nan")
        c = nuisance.get(cam.camera_id)
        sf = float(np.sqrt(c[0, 0])) * sigma_px if c is not None else sf_fixed
        changes.append(ImageFocalChange(iid, split.rec.images[iid].name, f, f / shared_f - 1.0, sf, sf_fixed,
                                        abs(f - shared_f) / sf if sf > 0 else float("nan")))
    return changes


def _split_choice(st: SplitStats, split: Fit, group: list[int], options: SelectionOptions) -> tuple[Choice, str]:
    test = st.test
    stat = test.summary()
    if not split.usable:
        return Choice.KEEP_SHARED, "the split bundle adjustment did not converge"
    if test.prefers_large and st.images_changed:
        return Choice.SPLIT, (
            f"one camera per image fits better ({stat}) and {st.images_changed} of {len(group)} focal lengths move "
            f"by more than {options.split_min_focal_change:.0%} at more than {options.split_z:g} standard "
            f"errors (max {st.split_focal_change_max:.1%})")
    if test.prefers_large:
        return Choice.KEEP_SHARED, (
            f"the split lowers the residuals ({stat}) but no focal length moves by more than "
            f"{options.split_min_focal_change:.0%} at more than {options.split_z:g} standard errors "
            f"(largest change {st.split_focal_change_max:.2%}, largest z "
            f"{max(c.z for c in st.per_image):.1f}): unmodelled errors or focal lengths the views do not "
            "determine, not different cameras")
    return Choice.KEEP_SHARED, f"one camera per image does not fit better ({stat})"


def _camera_decision(rec: pycolmap.Reconstruction, current: Fit, camera_id: int, group: list[int], *,
                     obs: Observations, options: SelectionOptions, num_threads: int) -> tuple[Fit, Decision]:
    """The split of one shared camera, tested against `current`: the split fit and the decision."""
    t0 = time.perf_counter()
    split = refine(split_cameras(current.rec, group), f"camera {camera_id} split", obs=obs, options=options,
                   num_threads=num_threads)
    test = nested_test(current, split, alpha=options.alpha)
    changes = _focal_changes(group, current, split, camera_id, test.sigma_px, obs=obs, options=options,
                             num_threads=num_threads)
    big = [c for c in changes if abs(c.change) > options.split_min_focal_change
           and np.isfinite(c.z) and c.z > options.split_z]
    rel = np.array([c.change for c in changes])
    st = SplitStats(test, mean_focal(current.rec.cameras[camera_id]), float(np.median(np.abs(rel))),
                    float(np.max(np.abs(rel))), len(big), changes, split.seconds)
    choice, why = _split_choice(st, split, group, options)
    subject = SharedCamera(camera_id, [rec.images[i].name for i in group])
    return split, Decision(DecisionKind.CAMERAS, subject, choice, why, st, time.perf_counter() - t0)


def select_cameras(rec: pycolmap.Reconstruction, options: SelectionOptions, *, num_threads: int,
                   obs: Observations | None = None) -> tuple[Fit, list[Decision]]:
    """For every camera shared by several registered images: refine the model as it is and with one
    camera per image (on the same observations), and split when the data prefer it: the F-test at
    `alpha` AND the BIC favour the split AND at least one image's focal length moves by more than
    `split_min_focal_change` at more than `split_z` standard errors, the standard error taken with
    the principal point free (a nuisance parameter). The split's new cameras take fresh ids (the
    first image keeps the shared one). Returns the chosen model (refined) and one Decision per
    shared camera. Why: docs/measurements.md, "Model selection after mapping"."""
    obs = obs if obs is not None else observations(rec)
    decisions = []
    # the mapper left the model at its optimum (of all its tracks; this subset's is next to it)
    current = refine(rec, "as given", obs=obs, options=options, num_threads=num_threads, covariance=False,
                     initial_trust_region=FROM_THE_OPTIMUM)
    for cid, group in shared_camera_groups(rec).items():
        split, decision = _camera_decision(rec, current, cid, group, obs=obs, options=options,
                                           num_threads=num_threads)
        decisions.append(decision)
        if decision.choice is Choice.SPLIT:
            current = split
    return current, decisions
