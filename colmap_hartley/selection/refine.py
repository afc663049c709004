"""One refinement of a candidate model (bundle adjustment with chosen intrinsics free) and the
standard errors of its intrinsics from COLMAP's BA covariance."""

from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from colmap_hartley.colmap.bundle_adjustment import BundleSettings, bundle_adjuster
from colmap_hartley.selection.observations import Observations, residuals
from colmap_hartley.selection.options import SelectionOptions

__all__ = ["Fit", "bundle_adjust", "intrinsic_covariance", "refine", "variable_params"]

logger = logging.getLogger(__name__)


@dataclass
class Fit:
    """One refinement of one candidate model, and what the tests need of it."""

    label: str
    rec: pycolmap.Reconstruction
    rss: float  # sum of squared residuals (px^2) over the common observations
    num_observations: int
    num_intrinsics: int  # variable intrinsic parameters
    num_structure: int  # 3 x points + 6 x frames - 7 (gauge)
    seconds: float
    usable: bool
    intrinsic_sigma: dict[int, np.ndarray] = field(default_factory=dict)  # camera -> std of variable params
    residuals: np.ndarray | None = None

    @property
    def dof(self) -> int:
        """Points and poses are parameters: 2 x observations - structure - intrinsics."""
        return 2 * self.num_observations - self.num_structure - self.num_intrinsics

    @property
    def sigma(self) -> float:
        return math.sqrt(self.rss / max(self.dof, 1))


def variable_params(camera: pycolmap.Camera, refine_focal: bool, refine_pp: bool, refine_extra: bool) -> list[int]:
    """The camera's parameter indices a bundle adjustment refines, in COLMAP's order (its covariance's rows)."""
    idx = []
    if refine_focal:
        idx += list(camera.focal_length_idxs())
    if refine_pp:
        idx += list(camera.principal_point_idxs())
    if refine_extra:
        idx += list(camera.extra_params_idxs())
    return sorted(idx)


# A refit that starts at (or next to) an optimum takes good Gauss-Newton steps at once: a large first trust
# region saves Levenberg-Marquardt's ramp-up (the jackknife's refits: 1.5-1.7x faster, the same results).
FROM_THE_OPTIMUM = 1e8


def bundle_adjust(rec: pycolmap.Reconstruction, *, refine_pp: bool, constant_cameras=(),
                  options: SelectionOptions, num_threads: int, covariance: bool = False,
                  initial_trust_region: float | None = None):
    """Bundle-adjust every registered image of `rec` in place (the intrinsics of `constant_cameras`
    held) as `options` say: (Ceres' summary, COLMAP's covariance where asked for and usable).
    `initial_trust_region`: Ceres' first trust-region radius (None: its default)."""
    settings = BundleSettings(refine_principal_point=refine_pp, refine_extra_params=options.refine_extra_params,
                              max_num_iterations=options.max_num_iterations, tolerance=options.tolerance,
                              loss=options.loss, loss_scale=options.loss_scale,
                              initial_trust_region_radius=initial_trust_region)
    config = pycolmap.BundleAdjustmentConfig()
    for iid in rec.reg_image_ids():
        config.add_image(iid)
    for cid in constant_cameras:
        config.set_constant_cam_intrinsics(int(cid))
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    adjuster = bundle_adjuster(rec, config, settings, num_threads=num_threads)
    summary = adjuster.solve()
    cov = None
    if covariance and summary.is_solution_usable():
        copt = pycolmap.BACovarianceOptions()
        copt.params = pycolmap.BACovarianceOptionsParams.ALL
        try:
            cov = pycolmap.estimate_ba_covariance(copt, rec, adjuster)
        except ValueError as exc:  # COLMAP's checks, e.g. a frame left without a pose (seen on the bench)
            logger.warning("COLMAP could not compute the model's covariance (%s): no focal_final_sigma", exc)
    return summary, cov


def intrinsic_covariance(rec: pycolmap.Reconstruction, *, principal_point_free: bool = True,
                         options: SelectionOptions, num_threads: int, share: dict[int, float] | None = None
                         ) -> dict[int, np.ndarray]:
    """camera_id -> covariance (unit noise; multiply by sigma^2) of its variable intrinsics, in
    COLMAP's parameter order, at the model AS IT IS (no iteration): the Schur complement over the
    points and poses of the BA problem. With `principal_point_free` the principal point is a
    variable of that problem, so the focal length's variance includes what an unknown principal
    point adds (the principal point as a nuisance parameter) even where the model keeps it fixed.
    `share`: camera -> the share of the whole model's observations `rec` holds (a subset of its tracks:
    `Observations.share`); the covariance is scaled by it to the whole model's."""
    o = copy.copy(options)
    o.max_num_iterations = 0
    rec = pycolmap.Reconstruction(rec)
    _, cov = bundle_adjust(rec, refine_pp=principal_point_free, options=o, num_threads=num_threads, covariance=True)
    out = {}
    if cov is None:
        return out
    for cid in rec.cameras:
        c = cov.get_other_params_cov(rec.cameras[cid].params)
        if c is not None:
            out[int(cid)] = np.asarray(c) * (share or {}).get(int(cid), 1.0)
    return out


def _alternate(rec: pycolmap.Reconstruction, pp_set: set[int], *, obs: Observations, options: SelectionOptions,
               num_threads: int) -> bool:
    """Block-coordinate descent to the subset model (in place); True when every step was usable."""
    usable = True
    others = [c for c in sorted(rec.cameras) if c not in pp_set]
    prev = None
    for _ in range(options.max_alternations):
        s1, _ = bundle_adjust(rec, refine_pp=True, constant_cameras=others, options=options, num_threads=num_threads)
        s2, _ = bundle_adjust(rec, refine_pp=False, options=options, num_threads=num_threads)
        usable = usable and s1.is_solution_usable() and s2.is_solution_usable()
        cost = float(np.nansum(residuals(rec, obs) ** 2))
        if prev is not None and prev - cost < options.alternation_tolerance * prev:
            break
        prev = cost
    return usable


def _intrinsics(rec: pycolmap.Reconstruction, pp_set: set[int], cov, refine_extra: bool,
                share: dict[int, float] | None) -> tuple[int, dict[int, np.ndarray]]:
    """The number of variable intrinsics, and camera -> their standard errors (unit noise) from `cov`,
    scaled to the whole model's where `rec` holds a `share` of its observations."""
    n_intr = 0
    sig = {}
    for cid in sorted(rec.cameras):
        idx = variable_params(rec.cameras[cid], True, cid in pp_set, refine_extra)
        n_intr += len(idx)
        if cov is not None:
            c = cov.get_other_params_cov(rec.cameras[cid].params)
            if c is not None and c.shape[0] == len(idx):
                sig[cid] = np.sqrt(np.clip(np.diag(c), 0, None) * (share or {}).get(cid, 1.0))
    return n_intr, sig


def refine(rec: pycolmap.Reconstruction, label: str, *, obs: Observations, options: SelectionOptions,
           num_threads: int, refine_pp: bool | set = False, covariance: bool = True,
           initial_trust_region: float | None = None) -> Fit:
    """Bundle-adjust a COPY of `rec` (poses, points, focal, distortion; principal points of the
    cameras in `refine_pp` when it is a set, of all when True) and measure it on `obs`.

    pycolmap 4.2.1 frees principal points for all variable cameras or none; a subset is reached by
    block-coordinate descent: (1) BA with principal points free and the other cameras' intrinsics
    constant, (2) BA with all principal points fixed at their current values and every camera's
    focal and distortion free; repeated until the residual sum drops by less than
    `alternation_tolerance` (each step lowers it). `initial_trust_region`: Ceres' first radius for a
    fit in one piece (`FROM_THE_OPTIMUM` where `rec` is at or next to an optimum; None: Ceres' default)."""
    rec = pycolmap.Reconstruction(rec)
    t0 = time.perf_counter()
    cam_ids = sorted(rec.cameras)
    if refine_pp is True:
        pp_set = set(cam_ids)
    elif refine_pp is False:
        pp_set = set()
    else:
        pp_set = {int(c) for c in refine_pp}
    cov = None
    if not pp_set or pp_set == set(cam_ids):
        summary, cov = bundle_adjust(rec, refine_pp=bool(pp_set), options=options, num_threads=num_threads,
                                     covariance=covariance, initial_trust_region=initial_trust_region)
        usable = summary.is_solution_usable()
    else:  # (no covariance for a subset: pycolmap cannot build that problem in one piece)
        usable = _alternate(rec, pp_set, obs=obs, options=options, num_threads=num_threads)
    seconds = time.perf_counter() - t0
    rec.update_point_3d_errors()
    res = residuals(rec, obs)
    # a fit that put points behind their cameras is not a fit of these observations (seen on synthetic models)
    usable = usable and np.isnan(res[:, 0]).sum() <= options.max_behind * len(res)
    n_intr, sig = _intrinsics(rec, pp_set, cov, options.refine_extra_params, obs.share(rec))
    n_frames = sum(1 for f in rec.frames.values() if f.has_pose)
    n_struct = 3 * rec.num_points3D() + 6 * n_frames - 7
    return Fit(label, rec, float(np.nansum(res ** 2)), int(np.isfinite(res[:, 0]).sum()), n_intr, n_struct,
               seconds, usable, sig, res)
