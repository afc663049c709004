"""Principal points after mapping: per camera, at the image centre or free (docs/measurements.md,
"Model selection after mapping" and "Outliers and the principal point")."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import pycolmap

from colmap_hartley.selection.cameras import mean_focal
from colmap_hartley.selection.decisions import Choice, Decision, DecisionKind
from colmap_hartley.selection.observations import Observations
from colmap_hartley.selection.options import SelectionOptions
from colmap_hartley.selection.refine import FROM_THE_OPTIMUM, Fit, intrinsic_covariance, refine
from colmap_hartley.selection.statistics import NestedTest, nested_test
from colmap_hartley.serialize import jsonable

__all__ = ["CameraVerdict", "PrincipalPointStats", "select_principal_points"]


@dataclass(frozen=True)
class CameraVerdict:
    """One camera's principal point: what the all-free fit says of it, and whether it is freed."""

    camera_id: int
    images: int
    observations: int
    pp_free: list[float]  # the all-free fit's estimate, px
    focal_sigma_rel: float  # the focal length's standard error in that fit, relative
    shift_px: float  # from the image centre
    shift_over_side: float  # ... over the larger side
    sigma_px: list[float]  # the principal point's standard errors
    z: float  # Wald statistic of the shift
    determined: bool  # no blockers
    material: bool  # determined and none of `small`: this camera asks for the freeing
    free: bool
    blockers: list[str]  # what keeps it at the centre in any case
    small: list[str]  # why it alone would not ask for a free principal point
    why: str
    focal_centre: float = float("nan")  # px, with every principal point at the centre
    focal_free: float = float("nan")  # px, with every principal point free (the all-free fit)


@dataclass
class PrincipalPointStats:
    """The statistics of the principal-point decision."""

    all_free_test: NestedTest | None  # every principal point free against none (None: not run or failed)
    final_test: NestedTest | None  # the freed ones against none
    per_camera: list[CameraVerdict]
    seconds_refine: float | None = None  # None: no refinement (too few views)
    subset_test: NestedTest | None = None  # the determined ones free against all free (None: not asked)

    def to_json(self) -> dict:
        out = {"all_free_test": jsonable(self.all_free_test), "final_test": jsonable(self.final_test),
               "subset_test": jsonable(self.subset_test), "per_camera": jsonable(self.per_camera)}
        if self.seconds_refine is not None:
            out["seconds_refine"] = jsonable(self.seconds_refine)
        return out


@dataclass(frozen=True)
class _Evidence:
    """What the all-free fit says of one camera's principal point, before the verdict."""

    camera_id: int
    images: int
    observations: int
    pp: np.ndarray
    shift: np.ndarray  # pp - image centre
    side: float  # the larger image side
    sigma: np.ndarray  # standard errors of pp, px (NaN: not computed)
    z: float
    border: float  # to the nearest border, fraction of that side
    focal_sigma: float  # relative

    @property
    def shift_px(self) -> float:
        return float(np.hypot(*self.shift))


def _evidence(cam: pycolmap.Camera, sig: np.ndarray | None, sigma_px: float, images: int,
              observations: int) -> _Evidence:
    """`sig`: the free fit's standard errors of the camera's variable intrinsics at unit noise."""
    w, h = cam.width, cam.height
    pp = np.array([cam.principal_point_x, cam.principal_point_y])
    shift = pp - np.array([w / 2, h / 2])
    nf = len(cam.focal_length_idxs())
    spp = sig[nf:nf + 2] * sigma_px if sig is not None and len(sig) >= nf + 2 else np.array([np.nan, np.nan])
    z = float(np.sqrt(np.sum((shift / spp) ** 2))) if np.all(spp > 0) else float("nan")
    border = min(pp[0] / w, 1 - pp[0] / w, pp[1] / h, 1 - pp[1] / h)
    sf = float(sig[0]) * sigma_px / mean_focal(cam) if sig is not None and len(sig) else float("nan")
    return _Evidence(int(cam.camera_id), images, observations, pp, shift, float(max(w, h)), spp, z, border, sf)


def _blockers(e: _Evidence, model_ok: bool, options: SelectionOptions) -> list[str]:
    """What keeps this camera's principal point at the centre in any case."""
    out = []
    singular = model_ok and not (np.all(np.isfinite(e.sigma)) and np.isfinite(e.focal_sigma))
    if not model_ok:  # (no standard errors computed then)
        out.append("freeing the principal points does not improve the model (F-test / BIC)")
    elif singular:
        # COLMAP's LDL^T met a negative pivot (its covariance clamps it to an infinite variance): unknown, not wide
        out.append("no standard error: COLMAP's covariance of the free fit failed or is numerically singular here")
    elif np.max(e.sigma) > options.pp_max_sigma * e.side:
        out.append(f"not determined (std {np.max(e.sigma):.1f} px > {options.pp_max_sigma * e.side:.1f} px)")
    if e.border < options.pp_min_border:
        out.append("the estimate leaves the image")
    if model_ok and not singular and e.focal_sigma > options.pp_max_focal_sigma:
        out.append(f"the focal length is not determined to {options.pp_max_focal_sigma:.0%} "
                   f"(std {e.focal_sigma:.1%}): too weak a perspective to trust a principal point")
    return out


def _small(e: _Evidence, options: SelectionOptions) -> list[str]:
    """Why this camera alone would not ask for a free principal point."""
    out = []
    if e.shift_px < options.pp_min_shift * e.side:
        out.append(f"{e.shift_px:.1f} px from the centre: within {options.pp_min_shift:.0%} of the "
                   "larger side, where real cameras put it")
    elif np.isfinite(e.z) and e.z < options.pp_z:
        out.append(f"not significant (z = {e.z:.1f})")
    if e.observations < options.pp_min_observations:
        # too few to ask on its own, but held at the centre it would bias the others once they are freed
        out.append(f"{e.observations} observations")
    return out


def _verdict(e: _Evidence, blockers: list[str], small: list[str], *, any_material: bool,
             free: bool, focals: tuple[float, float]) -> CameraVerdict:
    """`any_material`: some camera asks for the freeing; `free`: this one is freed in the end;
    `focals`: its focal length with every principal point at the centre and with every one free."""
    determined = not blockers
    material = determined and not small
    if free and not determined:
        why = ("freed although " + "; ".join(blockers) + ": the data reject holding it at the centre "
               "(every principal point free against the determined ones free)")
    elif any_material and determined:
        why = ("determined, significant and off the centre" if material else
               "determined (" + "; ".join(small) + "); freed with the others, which it would bias")
    else:
        why = "; ".join(blockers + ([] if any_material else small)) or "kept"
    return CameraVerdict(e.camera_id, e.images, e.observations, e.pp.tolist(), e.focal_sigma, e.shift_px,
                         e.shift_px / e.side, e.sigma.tolist(), e.z, determined, material, free, blockers, small, why,
                         *focals)


def _counts(rec: pycolmap.Reconstruction, obs: Observations) -> tuple[dict[int, int], dict[int, int]]:
    """camera -> its registered images, camera -> its observations (in the whole model, where `obs` is a
    subset of its tracks)."""
    n_obs = {c: 0 for c in rec.cameras}
    n_img = {c: 0 for c in rec.cameras}
    for iid in rec.reg_image_ids():
        n_img[rec.images[iid].camera_id] += 1
    counts = obs.full_counts or dict(zip(*np.unique(obs.image_ids, return_counts=True)))
    for iid, cnt in counts.items():
        n_obs[rec.images[int(iid)].camera_id] += int(cnt)
    return n_img, n_obs


def _all_free(fixed: Fit, *, obs: Observations, options: SelectionOptions, num_threads: int
              ) -> tuple[Fit, NestedTest | None, float]:
    """Every principal point free: the fit (with standard errors where it improves the model), its
    test against `fixed` (None: the fit failed) and the noise sigma."""
    free = refine(fixed.rec, "pp free", obs=obs, refine_pp=True, options=options, num_threads=num_threads,
                  covariance=False, initial_trust_region=FROM_THE_OPTIMUM)  # from the centre fit's optimum
    test = nested_test(fixed, free, alpha=options.alpha) if free.usable else None
    if test is not None and test.prefers_large:
        # the standard errors only where the model asks for free principal points: most keep the centre
        t_cov = time.perf_counter()
        cov = intrinsic_covariance(free.rec, principal_point_free=True, options=options, num_threads=num_threads,
                                   share=obs.share(free.rec))
        sigma = {c: np.sqrt(np.clip(np.diag(m), 0, None)) for c, m in cov.items()}
        free = dataclasses.replace(free, intrinsic_sigma=sigma, seconds=free.seconds + time.perf_counter() - t_cov)
    return free, test, test.sigma_px if test else fixed.sigma


def _fit_chosen(fixed: Fit, free: Fit, test_all: NestedTest | None, chosen: set[int], inside: set[int], *,
                obs: Observations, options: SelectionOptions, num_threads: int
                ) -> tuple[Fit, NestedTest | None, set[int], NestedTest | None]:
    """The model with the principal points of `chosen` free, its test against `fixed`, the cameras
    freed (none unless that model passes the F-test and BIC), and the test of that subset against
    every principal point free. When the data reject the subset for the all-free model (F-test and
    BIC at the same level), every camera is freed, if every free estimate stays inside the image
    (`inside` holds every camera): a principal point held at a wrong centre biases every camera of the model
    (seen on the bench: one cropped photo held at its centre took seven focal lengths 15-25 % off)."""
    if not chosen:
        return fixed, None, set(), None
    everyone = set(fixed.rec.cameras)
    against_all = None
    if chosen == everyone:
        out, final_test = free, test_all
    else:
        out = refine(fixed.rec, "pp free (subset)", obs=obs, refine_pp=chosen, options=options,
                     num_threads=num_threads)
        if free.usable and out.usable and inside == everyone:
            against_all = nested_test(out, free, alpha=options.alpha)
        if against_all is not None and against_all.prefers_large:
            out, final_test, chosen = free, test_all, everyone
        else:
            final_test = nested_test(fixed, out, alpha=options.alpha)
    if not (final_test.prefers_large and out.usable):
        return fixed, final_test, set(), against_all
    return out, final_test, chosen, against_all


def _decision_why(per_cam: list[CameraVerdict], test_all: NestedTest | None, model_ok: bool,
                  options: SelectionOptions) -> str:
    freed = [c for c in per_cam if c.free]
    if not model_ok:
        return (f"freeing every principal point does not improve the model enough ({test_all.summary()})"
                if test_all else "the free-principal-point bundle adjustment failed")
    material = [c for c in per_cam if c.material]
    if material:
        why = (f"{len(material)} of {len(per_cam)} cameras determine a principal point materially off the centre; "
               f"{len(freed)} freed (" + ("every one: the data reject holding the others at the centre"
                                          if len(freed) > sum(c.determined for c in per_cam) else
                                          "every determined one") + ")")
    else:
        why = ("the model improves with free principal points, but no camera's principal point is both "
               f"determined and more than {options.pp_min_shift:.0%} of the larger side off the centre: all stay "
               "at the centre (" + "; ".join(f"camera {c.camera_id}: {c.why}" for c in per_cam[:3])
               + ("; ..." if len(per_cam) > 3 else "") + ")")
    if freed and len(freed) < len(per_cam):
        kept = [c for c in per_cam if not c.free]
        why += "; kept at the centre: " + "; ".join(f"camera {c.camera_id}: {c.why}" for c in kept[:5])
    return why


def select_principal_points(fixed: Fit, options: SelectionOptions, *, num_threads: int,
                            obs: Observations) -> tuple[Fit, Decision]:
    """Free the principal points of the cameras whose data determine one off the centre; `fixed` is
    the model refined on `obs` with the principal points where they are.

    1. The model: at least `pp_min_images` registered images, and freeing every camera's principal
       point must pass the F-test and BIC (otherwise none is freed: the data do not ask for it).
    2. Per camera (from the all-free fit and its BA covariance), "determined": standard error below
       `pp_max_sigma` of the larger image side, the focal length's below `pp_max_focal_sigma`, and
       the estimate at least `pp_min_border` of the side inside the image; "material": determined,
       from at least `pp_min_observations`, and the shift from the centre exceeds `pp_min_shift` of
       the larger side (beyond where real cameras put it) at a Wald z above `pp_z`.
    3. If any camera is material, every determined camera is freed, however few its observations
       (principal points are coupled through the structure: one held at a wrong centre biases the
       others), the others stay at the centre; the model with those free is refitted and must again
       pass F and BIC. If the all-free model beats that one (F-test and BIC), every camera is freed
       (when every free estimate lies inside the image): the data, not the per-camera rules, then
       say the rest are off the centre too."""
    t0 = time.perf_counter()
    rec = fixed.rec
    cameras = sorted(rec.cameras)
    if rec.num_reg_images() < options.pp_min_images:
        why = (f"{rec.num_reg_images()} registered images: too few views to separate the principal points from the "
               "relative pose; all stay at the image centre")
        return fixed, Decision(DecisionKind.PRINCIPAL_POINTS, cameras, Choice.PP_CENTRE, why,
                               PrincipalPointStats(None, None, []), time.perf_counter() - t0)
    free, test_all, sigma_px = _all_free(fixed, obs=obs, options=options, num_threads=num_threads)
    model_ok = bool(test_all and test_all.prefers_large)
    n_img, n_obs = _counts(rec, obs)
    evidence = [_evidence(free.rec.cameras[c], free.intrinsic_sigma.get(c), sigma_px, n_img[c], n_obs[c])
                for c in cameras]
    blockers = [_blockers(e, model_ok, options) for e in evidence]
    small = [_small(e, options) for e in evidence]
    any_material = any(not b and not s for b, s in zip(blockers, small))
    chosen = {e.camera_id for e, b in zip(evidence, blockers) if any_material and not b}
    inside = {e.camera_id for e in evidence if e.border >= options.pp_min_border}
    out, final_test, freed, against_all = _fit_chosen(fixed, free, test_all, chosen, inside, obs=obs,
                                                      options=options, num_threads=num_threads)
    focals = {c: (mean_focal(fixed.rec.cameras[c]), mean_focal(free.rec.cameras[c]) if free.usable else math.nan)
              for c in cameras}
    per_cam = [_verdict(e, b, s, any_material=any_material, free=e.camera_id in freed, focals=focals[e.camera_id])
               for e, b, s in zip(evidence, blockers, small)]
    st = PrincipalPointStats(test_all, final_test, per_cam, fixed.seconds + free.seconds, against_all)
    return out, Decision(DecisionKind.PRINCIPAL_POINTS, cameras, Choice.PP_FREE if freed else Choice.PP_CENTRE,
                         _decision_why(per_cam, test_all, model_ok, options), st, time.perf_counter() - t0,
                         sorted(freed))
