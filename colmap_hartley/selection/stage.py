"""Post-mapping model selection: shared camera or one camera per image, principal point fixed or free.

After COLMAP's mapper has produced a model, two questions about its intrinsics are decided on the
reprojection residuals of that model, each by refining the competing models on the SAME observations
and testing the nested pair:

(a) `select_cameras`: images that were given one shared camera keep it, or get one camera each.
(b) `select_principal_points`: per camera, the principal point stays at the image centre, or is freed.

A decision is a record (`Decision`): what was chosen, why, and the statistics (residual sums,
parameter counts, the noise sigma, the F statistic and its p-value, the BIC difference, the
effect-size test, time spent). See REPORT.md for why the rules are what they are; in short:

* Reprojection residuals of a real model are not independent Gaussian noise: the F-test is
  calibrated on synthetic Gaussian noise (F = 0.5-1.4 on these geometries), yet on every real
  single-camera model one camera per image gives F = 6-19 (p down to 1e-96) and the BIC favours the
  split on 5 of 9 such models; a robust (Huber) version is worse. Any extra parameter absorbs a
  little of what the model lacks (distortion beyond k1, a principal point off the centre, focus
  breathing). So significance alone is not the rule: a change is made only when it is BOTH
  significant (F-test at `alpha`, and BIC in favour) AND material: the split must move some image's
  focal length by more than `split_min_focal_change` (relative) at more than `split_z` standard
  errors, the standard error taken with the principal point free (a nuisance: an unknown principal
  point is what lets a ring's per-image focal lengths wander); a principal point is freed only
  when some camera's is determined and off the centre by more than `pp_min_shift` of the larger
  side (3 x the 1 % within which real cameras put it). Effect sizes are relative, not counts of
  observations, so they do not grow with the size of the data.
* The noise sigma is estimated from the residuals of the larger model with the right degrees of
  freedom: 2 x observations - (3 x points + 6 x frames - 7 + intrinsics). Points are parameters:
  with tracks of length 3 they take half the degrees of freedom, and the naive RSS / (2 M)
  underestimates sigma^2 by that factor.
* Standard errors of intrinsics come from COLMAP's own BA covariance (`estimate_ba_covariance`,
  Schur complement over the points), scaled by that sigma^2.

The figures behind the rules: docs/measurements.md, "Model selection after mapping".
"""

from __future__ import annotations

import copy
import logging
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import pycolmap
from scipy.special import fdtrc  # F's survival function (scipy.stats costs 0.3 s to import)

from colmap_hartley.colmap.bundle_adjustment import BA_MIN_RESIDUALS_FOR_THREADS, BundleSettings, Loss, bundle_adjuster
from colmap_hartley.serialize import jsonable
from colmap_hartley.validation import check_fields

logger = logging.getLogger(__name__)

__all__ = [
    "Choice",
    "Decision",
    "Fit",
    "Selection",
    "SelectionOptions",
    "mapper_refinement",
    "nested_test",
    "observations",
    "reassign_cameras",
    "refine",
    "residuals",
    "select_cameras",
    "select_model",
    "select_principal_points",
    "shared_camera_groups",
    "split_cameras",
    "trim_outliers",
]


class Choice(StrEnum):
    SPLIT = "split"  # one camera per image
    KEEP_SHARED = "keep shared"
    PP_FREE = "principal points free"
    PP_CENTRE = "principal points at the centre"


# ------------------------------------------------------------------------------------------ options


@dataclass(kw_only=True)
class SelectionOptions:
    # Test, after mapping, whether shared cameras should be split and principal points freed.
    enabled: bool = True
    # Significance of the F-test (nested least squares, sigma from the larger model's residuals).
    alpha: float = 1e-3
    # A split must change some image's focal length by this much (relative) ...
    split_min_focal_change: float = 0.01
    # ... by more than this many of its standard errors (split model's BA covariance).
    split_z: float = 3.0
    # A principal point is freed only when it moves by more than this fraction of the larger image
    # side from the centre (3 x the 1 % within which real cameras put it) ...
    pp_min_shift: float = 0.03
    # ... is determined (one standard error, each coordinate) to better than this fraction ...
    pp_max_sigma: float = 0.01
    # ... and by more than this many standard errors (Wald, 2 dof).
    pp_z: float = 3.0
    # ... on a camera whose focal length the free model determines to this (relative std): where
    # it does not (forward motion: lund 1.7 %), the principal point rides on the same weak
    # perspective, and freeing it moved lund's focal by 5.7 %.
    pp_max_focal_sigma: float = 0.01
    # and lies inside the image, at least this fraction of its side from the border.
    pp_min_border: float = 0.05
    # A camera needs at least this many observations for its principal point to ask for the freeing
    # (a determined one with fewer is then freed with the others).
    pp_min_observations: int = 500
    # ... in a model of at least this many images (two views cannot separate the principal points
    # from their relative pose).
    pp_min_images: int = 3
    # Bundle adjustment: loss for all refinements ("trivial", "cauchy", "huber", "soft_l1") and
    # its scale in pixels.
    loss: Loss = Loss.TRIVIAL
    loss_scale: float = 1.0
    max_num_iterations: int = 100
    tolerance: float = 1e-10  # Ceres' function, gradient and parameter tolerances
    # Refine the distortion parameters as the mapper does.
    refine_extra_params: bool = True
    # Block-coordinate rounds for a subset of free principal points (see `refine`).
    max_alternations: int = 15
    alternation_tolerance: float = 1e-6
    # Before the final fit with freed principal points, observations whose error a Gaussian of the
    # model's robust sigma (from the median error) would exceed with probability below this leave
    # the model. The tail of real residuals is far heavier (10 % of them beyond that 0.1 % bound on
    # the cropped fountain), and a least-squares fit over it put the principal points 3.6 px further
    # off and the focal lengths 0.3 points further off there (docs/measurements.md, "Outliers and
    # the principal point"). Models whose principal points stay at the centre are not trimmed: they
    # stay COLMAP's (trimming them moved temple_ring's focal by 0.8 points: with a principal point
    # 19 px off the centre and held there, the misfit is the model's, not outliers). 0: no trim.
    trim_alpha: float = 1e-3

    def __post_init__(self):
        check_fields(self, positive=("alpha", "split_z", "pp_z", "loss_scale", "max_num_iterations", "tolerance",
                                     "max_alternations", "alternation_tolerance", "pp_min_images"),
                     non_negative=("pp_min_observations", "trim_alpha"),
                     fractions=("split_min_focal_change", "pp_min_shift", "pp_max_sigma", "pp_max_focal_sigma",
                                "pp_min_border"))


# ------------------------------------------------------------------------------------ observations


@dataclass
class Observations:
    image_ids: np.ndarray  # [M]
    point_ids: np.ndarray  # [M]
    xy: np.ndarray  # [M, 2]


def observations(rec: pycolmap.Reconstruction) -> Observations:
    """Every (image, point3D, keypoint xy) of the registered images, in a fixed order."""
    im_ids, pt_ids, xys = [], [], []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.images[image_id]
        pts = image.get_observation_points2D()
        if not pts:
            continue
        im_ids.append(np.full(len(pts), image_id, dtype=np.int64))
        pt_ids.append(np.fromiter((p.point3D_id for p in pts), dtype=np.int64, count=len(pts)))
        xys.append(np.array([p.xy for p in pts], dtype=np.float64))
    if not im_ids:
        return Observations(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))
    return Observations(np.concatenate(im_ids), np.concatenate(pt_ids), np.concatenate(xys))


def residuals(rec: pycolmap.Reconstruction, obs: Observations) -> np.ndarray:
    """Reprojection residuals [M, 2] (pixels) of `obs` in `rec`; NaN where the point is gone or behind."""
    out = np.full((len(obs.image_ids), 2), np.nan)
    for image_id in np.unique(obs.image_ids):
        sel = np.flatnonzero(obs.image_ids == image_id)
        image = rec.images[int(image_id)]
        ok = np.array([rec.exists_point3D(int(p)) for p in obs.point_ids[sel]])
        sel = sel[ok]
        if not len(sel):
            continue
        X = np.array([rec.points3D[int(p)].xyz for p in obs.point_ids[sel]])
        T = image.cam_from_world().matrix()
        Xc = X @ T[:, :3].T + T[:, 3]
        front = Xc[:, 2] > 1e-12
        proj = np.asarray(rec.cameras[image.camera_id].img_from_cam(Xc, check_cheirality=False))
        r = proj - obs.xy[sel]
        r[~front] = np.nan
        out[sel] = r
    return out


def trim_outliers(rec: pycolmap.Reconstruction, alpha: float) -> tuple[pycolmap.Reconstruction, dict]:
    """A copy of `rec` without the observations whose reprojection error exceeds the (1 - alpha)
    quantile of a Gaussian error of the model's robust sigma: sqrt(-2 ln alpha) sigma, the chi-square
    bound with 2 dof, where sigma = median error / sqrt(2 ln 2) (the Rayleigh median, unmoved by the
    tail). Points left with fewer than two observations go (COLMAP's `delete_observation`)."""
    rec = pycolmap.Reconstruction(rec)
    obs = observations(rec)
    norm = np.hypot(*residuals(rec, obs).T)
    stats = {"observations": int(len(norm)), "removed": 0, "sigma_px": None, "bound_px": None,
             "points_before": rec.num_points3D(), "points_after": rec.num_points3D()}
    if alpha <= 0 or not np.isfinite(norm).any():
        return rec, stats
    sigma = float(np.nanmedian(norm) / math.sqrt(2 * math.log(2)))
    bound = sigma * math.sqrt(-2 * math.log(alpha))
    bad = ~(norm <= bound)  # NaN (point behind the camera) counts as an outlier
    index = {}  # (image, point3D) -> point2D indices
    for iid in np.unique(obs.image_ids[bad]):
        for j, p in enumerate(rec.images[int(iid)].points2D):
            if p.has_point3D():
                index.setdefault((int(iid), int(p.point3D_id)), []).append(j)
    for iid, pid in zip(obs.image_ids[bad], obs.point_ids[bad]):
        points2D = rec.images[int(iid)].points2D
        for j in index[(int(iid), int(pid))]:
            if points2D[j].point3D_id == pid:  # still there: deleting a short track took its others
                rec.delete_observation(int(iid), j)
                break
    stats.update(removed=int(bad.sum()), sigma_px=sigma, bound_px=bound, points_after=rec.num_points3D())
    return rec, stats


# ------------------------------------------------------------------------------- camera assignment


def _camera_like(camera: pycolmap.Camera, camera_id: int) -> pycolmap.Camera:
    cam = pycolmap.Camera(model=camera.model_name, width=camera.width, height=camera.height,
                          params=np.array(camera.params, dtype=np.float64), camera_id=int(camera_id))
    cam.has_prior_focal_length = camera.has_prior_focal_length
    return cam


def _check_trivial_rigs(rec: pycolmap.Reconstruction) -> None:
    for rig in rec.rigs.values():
        if rig.num_sensors() != 1:
            raise ValueError(f"rig {rig.rig_id} has {rig.num_sensors()} sensors: only trivial rigs "
                             "(one camera per frame) can be re-assigned")


def reassign_cameras(rec: pycolmap.Reconstruction, cameras: dict[int, pycolmap.Camera],
                     camera_of: dict[int, int]) -> pycolmap.Reconstruction:
    """A new Reconstruction with the same images (ids, names, keypoints, poses), frames (ids) and
    points (ids, tracks), where image `i` uses camera `camera_of[i]` (default: its own) from
    `cameras` (default: `rec`'s). Every camera gets a trivial rig with rig_id = camera_id (COLMAP
    4.2.1: a shared camera is one rig with many frames, one frame per image); frame ids are kept,
    so the model stays consistent with a database that has the same assignment."""
    _check_trivial_rigs(rec)
    cams = {cid: _camera_like(c, cid) for cid, c in rec.cameras.items()}
    cams.update({cid: _camera_like(c, cid) for cid, c in cameras.items()})
    assign = {iid: int(camera_of.get(iid, im.camera_id)) for iid, im in rec.images.items()}
    out = pycolmap.Reconstruction()
    for cid in sorted(set(assign.values())):
        out.add_camera_with_trivial_rig(cams[cid])
    for iid in sorted(rec.images):
        src = rec.images[iid]
        cid = assign[iid]
        frame = pycolmap.Frame()
        frame.frame_id = src.frame_id
        frame.rig_id = cid
        frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid), iid))
        out.add_frame(frame)
        image = pycolmap.Image(name=src.name, keypoints=np.array([p.xy for p in src.points2D]).reshape(-1, 2),
                               camera_id=cid, image_id=iid)
        image.frame_id = src.frame_id
        out.add_image(image)
        if src.has_pose:
            out.frames[src.frame_id].rig_from_world = src.cam_from_world()
            out.register_frame(src.frame_id)
    for pid, p in rec.points3D.items():
        q = pycolmap.Point3D()
        q.xyz = p.xyz
        q.color = p.color
        q.track = pycolmap.Track(list(p.track.elements))
        q.error = p.error
        out.add_point3D_with_id(pid, q)
    return out


def split_cameras(rec: pycolmap.Reconstruction, image_ids=None, new_camera_ids: dict[int, int] | None = None
                  ) -> pycolmap.Reconstruction:
    """Every image in `image_ids` (default: all images of shared cameras) gets its own copy of its
    camera. `new_camera_ids[image_id]` chooses the new id (e.g. the database's per-image camera);
    otherwise the first image of a camera keeps the camera and the others get fresh ids."""
    if image_ids is None:
        image_ids = [i for g in shared_camera_groups(rec).values() for i in g]
    image_ids = sorted(int(i) for i in image_ids)
    next_id = max(rec.cameras) + 1
    cameras, camera_of, kept = {}, {}, set()
    for iid in image_ids:
        src = rec.cameras[rec.images[iid].camera_id]
        if new_camera_ids and iid in new_camera_ids:
            cid = int(new_camera_ids[iid])
        elif src.camera_id not in kept:
            cid = src.camera_id
            kept.add(cid)
        else:
            cid = next_id
            next_id += 1
        cameras[cid] = _camera_like(src, cid)
        camera_of[iid] = cid
    return reassign_cameras(rec, cameras, camera_of)


def shared_camera_groups(rec: pycolmap.Reconstruction) -> dict[int, list[int]]:
    """camera_id -> the registered images that use it, for cameras of more than one image."""
    groups: dict[int, list[int]] = {}
    for iid in rec.reg_image_ids():
        groups.setdefault(rec.images[iid].camera_id, []).append(int(iid))
    return {c: sorted(g) for c, g in groups.items() if len(g) > 1}


# ------------------------------------------------------------------------------------------ refine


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
        return 2 * self.num_observations - self.num_structure - self.num_intrinsics

    @property
    def sigma(self) -> float:
        return math.sqrt(self.rss / max(self.dof, 1))


def _variable_params(camera: pycolmap.Camera, refine_focal: bool, refine_pp: bool, refine_extra: bool) -> list[int]:
    idx = []
    if refine_focal:
        idx += list(camera.focal_length_idxs())
    if refine_pp:
        idx += list(camera.principal_point_idxs())
    if refine_extra:
        idx += list(camera.extra_params_idxs())
    return sorted(idx)


def _bundle_adjust(rec: pycolmap.Reconstruction, *, refine_pp: bool, constant_cameras=(),
                   options: SelectionOptions, num_threads: int, covariance: bool = False):
    settings = BundleSettings(refine_principal_point=refine_pp, refine_extra_params=options.refine_extra_params,
                              max_num_iterations=options.max_num_iterations, tolerance=options.tolerance,
                              loss=options.loss, loss_scale=options.loss_scale)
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
        cov = pycolmap.estimate_ba_covariance(copt, rec, adjuster)
    return summary, cov


def intrinsic_covariance(rec: pycolmap.Reconstruction, *, principal_point_free: bool = True,
                         options: SelectionOptions, num_threads: int) -> dict[int, np.ndarray]:
    """camera_id -> covariance (unit noise; multiply by sigma^2) of its variable intrinsics, in
    COLMAP's parameter order, at the model AS IT IS (no iteration): the Schur complement over the
    points and poses of the BA problem. With `principal_point_free` the principal point is a
    variable of that problem, so the focal length's variance includes what an unknown principal
    point adds (the principal point as a nuisance parameter) even where the model keeps it fixed."""
    o = copy.copy(options)
    o.max_num_iterations = 0
    rec = pycolmap.Reconstruction(rec)
    _, cov = _bundle_adjust(rec, refine_pp=principal_point_free, options=o, num_threads=num_threads, covariance=True)
    out = {}
    if cov is None:
        return out
    for cid in rec.cameras:
        c = cov.get_other_params_cov(rec.cameras[cid].params)
        if c is not None:
            out[int(cid)] = np.asarray(c)
    return out


def refine(rec: pycolmap.Reconstruction, label: str, *, obs: Observations, options: SelectionOptions,
           num_threads: int, refine_pp: bool | set = False, covariance: bool = True) -> Fit:
    """Bundle-adjust a COPY of `rec` (poses, points, focal, distortion; principal points of the
    cameras in `refine_pp` when it is a set, of all when True) and measure it on `obs`.

    pycolmap 4.2.1 frees principal points for all variable cameras or none; a subset is reached by
    block-coordinate descent: (1) BA with principal points free and the other cameras' intrinsics
    constant, (2) BA with all principal points fixed at their current values and every camera's
    focal and distortion free; repeated until the residual sum drops by less than
    `alternation_tolerance` (each step lowers it; 5-10 rounds where focal, distortion and principal
    point are strongly coupled)."""
    rec = pycolmap.Reconstruction(rec)
    t0 = time.perf_counter()
    cam_ids = sorted(rec.cameras)
    if refine_pp is True:
        pp_set = set(cam_ids)
    elif refine_pp is False:
        pp_set = set()
    else:
        pp_set = {int(c) for c in refine_pp}
    usable = True
    cov = None
    if not pp_set or pp_set == set(cam_ids):
        summary, cov = _bundle_adjust(rec, refine_pp=bool(pp_set), options=options, num_threads=num_threads,
                                      covariance=covariance)
        usable = summary.is_solution_usable()
    else:
        prev = None
        for _ in range(options.max_alternations):
            s1, _ = _bundle_adjust(rec, refine_pp=True, constant_cameras=[c for c in cam_ids if c not in pp_set],
                                   options=options, num_threads=num_threads)
            s2, _ = _bundle_adjust(rec, refine_pp=False, options=options, num_threads=num_threads)
            usable = usable and s1.is_solution_usable() and s2.is_solution_usable()
            cost = float(np.nansum(residuals(rec, obs) ** 2))
            if prev is not None and prev - cost < options.alternation_tolerance * prev:
                break
            prev = cost
        # (no covariance for a subset: pycolmap cannot build that problem in one piece)
    seconds = time.perf_counter() - t0
    rec.update_point_3d_errors()
    res = residuals(rec, obs)
    # intrinsics counted
    n_intr = 0
    sig = {}
    for cid in cam_ids:
        cam = rec.cameras[cid]
        idx = _variable_params(cam, True, cid in pp_set, options.refine_extra_params)
        n_intr += len(idx)
        if cov is not None:
            c = cov.get_other_params_cov(rec.cameras[cid].params)
            if c is not None and c.shape[0] == len(idx):
                sig[cid] = np.sqrt(np.clip(np.diag(c), 0, None))
    n_frames = sum(1 for f in rec.frames.values() if f.has_pose)
    n_struct = 3 * rec.num_points3D() + 6 * n_frames - 7
    fit = Fit(label, rec, float(np.nansum(res ** 2)), int(np.isfinite(res[:, 0]).sum()), n_intr, n_struct,
              seconds, usable, sig, res)
    return fit


# --------------------------------------------------------------------------------------- the tests


def nested_test(small: Fit, large: Fit, *, alpha: float = 1e-3) -> dict:
    """F-test, likelihood ratio (chi^2 with sigma from the larger model) and BIC of two nested
    least-squares fits on the same observations. Positive `delta_bic` favours the larger model."""
    q = large.num_intrinsics - small.num_intrinsics
    if q <= 0:
        raise ValueError("the larger model must have more intrinsic parameters")
    n = large.num_observations
    dof = large.dof
    s2 = large.rss / dof
    drss = small.rss - large.rss
    F = (drss / q) / s2
    p = float(fdtrc(q, dof, F)) if F > 0 else 1.0
    chi2 = drss / s2
    delta_bic = chi2 - q * math.log(2 * n)
    return {"extra_params": q, "observations": n, "dof": dof, "sigma_px": math.sqrt(s2),
            "rss_small": small.rss, "rss_large": large.rss, "delta_rss": drss,
            "rms_small_px": math.sqrt(small.rss / (2 * small.num_observations)),
            "rms_large_px": math.sqrt(large.rss / (2 * n)),
            "F": F, "p_value": p, "chi2": chi2, "chi2_per_param": chi2 / q, "delta_bic": delta_bic,
            "significant": bool(p < alpha), "bic_prefers_large": bool(delta_bic > 0)}


# --------------------------------------------------------------------------------------- decisions


@dataclass
class Decision:
    what: str  # "cameras" or "principal_points"
    subject: object  # camera id (and its images) or camera ids
    choice: Choice
    why: str
    stats: dict
    seconds: float
    freed: list[int] = field(default_factory=list)  # principal points: the cameras freed

    def to_json(self) -> dict:
        return {"what": self.what, "subject": self.subject, "choice": self.choice.value, "why": self.why,
                "stats": jsonable(self.stats), "seconds": round(self.seconds, 3)}


def _focal(cam: pycolmap.Camera) -> float:
    return float(np.mean([cam.params[i] for i in cam.focal_length_idxs()]))


def select_cameras(rec: pycolmap.Reconstruction, options: SelectionOptions, *, num_threads: int,
                   obs: Observations | None = None) -> tuple[Fit, list[Decision]]:
    """For every camera shared by several registered images: refine the model as it is and with one
    camera per image (on the same observations), and split when the data prefer it: the F-test at
    `alpha` AND the BIC favour the split AND at least one image's focal length moves by more than
    `split_min_focal_change` at more than `split_z` standard errors, the standard error taken with
    the principal point free (a nuisance parameter). The split's new cameras take fresh ids (the
    first image keeps the shared one). Returns the chosen model (refined) and one Decision per
    shared camera."""
    obs = obs if obs is not None else observations(rec)
    decisions = []
    current = refine(rec, "as given", obs=obs, options=options, num_threads=num_threads, covariance=False)
    for cid, group in shared_camera_groups(rec).items():
        t0 = time.perf_counter()
        split = refine(split_cameras(current.rec, group), f"camera {cid} split", obs=obs, options=options,
                       num_threads=num_threads)
        test = nested_test(current, split, alpha=options.alpha)
        shared_f = _focal(current.rec.cameras[cid])
        nuisance = intrinsic_covariance(split.rec, principal_point_free=True, options=options, num_threads=num_threads)
        changes = []
        for iid in group:
            cam = split.rec.cameras[split.rec.images[iid].camera_id]
            f = _focal(cam)
            s_fixed = split.intrinsic_sigma.get(cam.camera_id)
            sf_fixed = float(s_fixed[0]) * test["sigma_px"] if s_fixed is not None and len(s_fixed) else float("nan")
            c = nuisance.get(cam.camera_id)
            sf = float(np.sqrt(c[0, 0])) * test["sigma_px"] if c is not None else sf_fixed
            changes.append({"image_id": iid, "name": split.rec.images[iid].name, "focal": f,
                            "change": f / shared_f - 1.0, "focal_sigma": sf, "focal_sigma_pp_fixed": sf_fixed,
                            "z": abs(f - shared_f) / sf if sf > 0 else float("nan")})
        big = [c for c in changes if abs(c["change"]) > options.split_min_focal_change
               and np.isfinite(c["z"]) and c["z"] > options.split_z]
        rel = np.array([c["change"] for c in changes])
        st = {**test, "shared_focal": shared_f, "split_focal_change_median": float(np.median(np.abs(rel))),
              "split_focal_change_max": float(np.max(np.abs(rel))), "images_changed": len(big),
              "per_image": changes, "seconds_refine": split.seconds}
        fits_better = test["significant"] and test["bic_prefers_large"]
        stat = f"F = {test['F']:.1f}, p = {test['p_value']:.1e}, dBIC = {test['delta_bic']:.0f}"
        if not split.usable:
            choice, why = Choice.KEEP_SHARED, "the split bundle adjustment did not converge"
        elif fits_better and big:
            choice = Choice.SPLIT
            why = (f"one camera per image fits better ({stat}) and {len(big)} of {len(group)} focal lengths move "
                   f"by more than {options.split_min_focal_change:.0%} at more than {options.split_z:g} standard "
                   f"errors (max {st['split_focal_change_max']:.1%})")
        elif fits_better:
            choice = Choice.KEEP_SHARED
            why = (f"the split lowers the residuals ({stat}) but no focal length moves by more than "
                   f"{options.split_min_focal_change:.0%} at more than {options.split_z:g} standard errors "
                   f"(largest change {st['split_focal_change_max']:.2%}, largest z "
                   f"{max(c['z'] for c in changes):.1f}): unmodelled errors or focal lengths the views do not "
                   "determine, not different cameras")
        else:
            choice, why = Choice.KEEP_SHARED, f"one camera per image does not fit better ({stat})"
        decisions.append(Decision("cameras", {"camera_id": cid, "images": [rec.images[i].name for i in group]},
                                  choice, why, st, time.perf_counter() - t0))
        if choice is Choice.SPLIT:
            current = split
    return current, decisions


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
       pass F and BIC."""
    t0 = time.perf_counter()
    rec = fixed.rec
    n_model = rec.num_reg_images()
    if n_model < options.pp_min_images:
        why = (f"{n_model} registered images: too few views to separate the principal points from the relative "
               "pose; all stay at the image centre")
        return fixed, Decision("principal_points", sorted(rec.cameras), Choice.PP_CENTRE, why,
                               {"all_free_test": None, "final_test": None, "per_camera": []}, time.perf_counter() - t0)
    free = refine(rec, "pp free", obs=obs, refine_pp=True, options=options, num_threads=num_threads,
                  covariance=False)
    test_all = nested_test(fixed, free, alpha=options.alpha) if free.usable else None
    s = test_all["sigma_px"] if test_all else fixed.sigma
    model_ok = bool(test_all and test_all["significant"] and test_all["bic_prefers_large"])
    if model_ok:
        # The standard errors only where the model asks for free principal points: the covariance
        # is a quarter of the step's time (15 of 54 s at 100 images), and most models keep the centre.
        t_cov = time.perf_counter()
        cov = intrinsic_covariance(free.rec, principal_point_free=True, options=options, num_threads=num_threads)
        free.intrinsic_sigma = {c: np.sqrt(np.clip(np.diag(m), 0, None)) for c, m in cov.items()}
        free.seconds += time.perf_counter() - t_cov
    n_obs = {c: 0 for c in rec.cameras}
    n_img = {c: 0 for c in rec.cameras}
    for iid in rec.reg_image_ids():
        n_img[rec.images[iid].camera_id] += 1
    for iid, cnt in zip(*np.unique(obs.image_ids, return_counts=True)):
        n_obs[rec.images[int(iid)].camera_id] += int(cnt)
    per_cam, chosen = [], set()
    for cid in sorted(rec.cameras):
        cam = free.rec.cameras[cid]
        w, h = cam.width, cam.height
        side = float(max(w, h))
        pp = np.array([cam.principal_point_x, cam.principal_point_y])
        shift = pp - np.array([w / 2, h / 2])
        sig = free.intrinsic_sigma.get(cid)
        nf = len(cam.focal_length_idxs())
        spp = sig[nf:nf + 2] * s if sig is not None and len(sig) >= nf + 2 else np.array([np.nan, np.nan])
        z = float(np.sqrt(np.sum((shift / spp) ** 2))) if np.all(spp > 0) else float("nan")
        border = min(pp[0] / w, 1 - pp[0] / w, pp[1] / h, 1 - pp[1] / h)
        blockers = []  # what keeps this camera's principal point at the centre in any case
        sf = float(sig[0]) * s / _focal(cam) if sig is not None and len(sig) else float("nan")
        if not model_ok:  # (no standard errors computed then)
            blockers.append("freeing the principal points does not improve the model (F-test / BIC)")
        elif not np.all(np.isfinite(spp)) or np.max(spp) > options.pp_max_sigma * side:
            blockers.append(f"not determined (std {np.nanmax(spp):.1f} px > {options.pp_max_sigma * side:.1f} px)")
        if border < options.pp_min_border:
            blockers.append("the estimate leaves the image")
        if model_ok and (not np.isfinite(sf) or sf > options.pp_max_focal_sigma):
            blockers.append(f"the focal length is not determined to {options.pp_max_focal_sigma:.0%} "
                            f"(std {sf:.1%}): too weak a perspective to trust a principal point")
        small = []  # why this camera alone would not ask for a free principal point
        if np.hypot(*shift) < options.pp_min_shift * side:
            small.append(f"{np.hypot(*shift):.1f} px from the centre: within {options.pp_min_shift:.0%} of the "
                         "larger side, where real cameras put it")
        elif np.isfinite(z) and z < options.pp_z:
            small.append(f"not significant (z = {z:.1f})")
        if n_obs[cid] < options.pp_min_observations:
            # Too few to ask for a free principal point on its own; but where others are freed, one
            # held at the centre against a determined estimate would bias them all (a cropped
            # fountain with one camera of 360 observations held 254 px off: every focal 2-17 % off).
            small.append(f"{n_obs[cid]} observations")
        per_cam.append({"camera_id": cid, "images": n_img[cid], "observations": n_obs[cid],
                        "pp_free": pp.tolist(), "focal_sigma_rel": sf, "shift_px": float(np.hypot(*shift)),
                        "shift_over_side": float(np.hypot(*shift) / side), "sigma_px": spp.tolist(), "z": z,
                        "determined": not blockers, "material": not blockers and not small, "free": False,
                        "blockers": blockers, "small": small})
    # Principal points are coupled through the structure (a common shift trades with rotation): once
    # one camera's is materially off, every camera whose principal point is determined is freed.
    material = [c for c in per_cam if c["material"]]
    for c in per_cam:
        if material and c["determined"]:
            c["free"] = True
            chosen.add(c["camera_id"])
            c["why"] = ("determined, significant and off the centre" if c["material"] else
                        "determined (" + "; ".join(c["small"]) + "); freed with the others, which it would bias")
        else:
            c["why"] = "; ".join(c["blockers"] + ([] if material else c["small"])) or "kept"
    final_test = None
    if not chosen:
        out = fixed
    elif chosen == set(rec.cameras):
        out, final_test = free, test_all
    else:
        out = refine(rec, "pp free (subset)", obs=obs, refine_pp=chosen, options=options, num_threads=num_threads)
        final_test = nested_test(fixed, out, alpha=options.alpha)
    if chosen and not (final_test["significant"] and final_test["bic_prefers_large"] and out.usable):
        out, chosen = fixed, set()
        for c in per_cam:
            c["free"] = False
    if not model_ok:
        why = (("freeing every principal point does not improve the model enough "
                f"(F = {test_all['F']:.1f}, p = {test_all['p_value']:.1e}, dBIC = {test_all['delta_bic']:.0f})")
               if test_all else "the free-principal-point bundle adjustment failed")
    else:
        why = (f"{len(material)} of {len(per_cam)} cameras determine a principal point materially off the centre; "
               f"{len(chosen)} freed (every determined one)" if material else
               "the model improves with free principal points, but no camera's principal point is both "
               f"determined and more than {options.pp_min_shift:.0%} of the larger side off the centre: all stay "
               "at the centre (" + "; ".join(f"camera {c['camera_id']}: {c['why']}" for c in per_cam[:3])
               + ("; ..." if len(per_cam) > 3 else "") + ")")
        if chosen and len(chosen) < len(per_cam):
            kept = [c for c in per_cam if not c["free"]]
            why += "; kept at the centre: " + "; ".join(f"camera {c['camera_id']}: {c['why']}" for c in kept[:5])
    st = {"all_free_test": test_all, "final_test": final_test, "per_camera": per_cam,
          "seconds_refine": fixed.seconds + free.seconds}
    return out, Decision("principal_points", sorted(rec.cameras), Choice.PP_FREE if chosen else Choice.PP_CENTRE,
                         why, st, time.perf_counter() - t0, sorted(chosen))


@dataclass
class Selection:
    """The selection step's model and record."""

    model: pycolmap.Reconstruction
    decisions: list[Decision]
    mapper: list[dict] = field(default_factory=list)  # each hand-back to COLMAP's mapper
    trimmed: list[dict] = field(default_factory=list)  # what `trim_outliers` took out, and where
    seconds: float = 0.0

    @property
    def freed(self) -> list[int]:
        return [c for d in self.decisions for c in d.freed]

    def to_json(self) -> dict:
        return {"decisions": [d.to_json() for d in self.decisions], "mapper": jsonable(self.mapper),
                "outliers_removed": jsonable(self.trimmed), "seconds": round(self.seconds, 3)}


def select_model(rec: pycolmap.Reconstruction, options: SelectionOptions, *, num_threads: int, seed: int,
                 write_split: Callable[[pycolmap.Reconstruction], pycolmap.Reconstruction],
                 db_path: str | os.PathLike[str], image_names: Iterable[str] = ()) -> Selection:
    """The whole step: (a) camera sharing, then (b) principal points, each tested on the model's
    observations as they are. After a split, `write_split(model)` writes the new cameras into the
    database and returns the model with the database's camera ids; a changed model is handed back to
    COLMAP's mapper (`mapper_refinement`: images not registered yet, re-triangulation, global BA,
    filtering), with the principal points held where (b) put them, and bundle-adjusted once more
    with the chosen freedoms. `image_names` (default: all) are the images the mapper may register."""
    t0 = time.perf_counter()
    image_names = list(image_names)
    obs = observations(rec)
    fit, decisions = select_cameras(rec, options, num_threads=num_threads, obs=obs)
    out = Selection(fit.rec, list(decisions))
    if any(d.choice is Choice.SPLIT for d in decisions):
        cur, rep = mapper_refinement(write_split(fit.rec), db_path, refine_principal_point=False,
                                     num_threads=num_threads, seed=seed, image_names=image_names)
        out.mapper.append({"stage": "cameras split", **rep})
        obs = observations(cur)
        fit = refine(cur, "pp at centre", obs=obs, options=options, num_threads=num_threads)
    fit, dpp = select_principal_points(fit, options, num_threads=num_threads, obs=obs)
    out.decisions.append(dpp)
    out.model = fit.rec
    if dpp.freed:
        cur, rep = mapper_refinement(fit.rec, db_path, refine_principal_point=False, num_threads=num_threads,
                                     seed=seed, image_names=image_names)
        out.mapper.append({"stage": "principal points freed", **rep})
        cur, trimmed = trim_outliers(cur, options.trim_alpha)
        out.trimmed.append({"stage": "principal points freed", **trimmed})
        if trimmed["removed"]:
            logger.info("model selection: %d of %d observations beyond %.2f px (%.4g of a Gaussian of sigma %.2f px) "
                        "taken out before the final fit", trimmed["removed"], trimmed["observations"],
                        trimmed["bound_px"], options.trim_alpha, trimmed["sigma_px"])
        out.model = refine(cur, "final", obs=observations(cur), refine_pp=set(dpp.freed), options=options,
                           num_threads=num_threads, covariance=False).rec
    out.seconds = time.perf_counter() - t0
    return out


# ------------------------------------------------------------------------------ mapper refinement


def mapper_refinement(rec: pycolmap.Reconstruction, db_path, *, pipeline_options=None, register: bool = True,
                      refine_principal_point: bool | None = None, num_threads: int = 1, seed: int = 0,
                      image_names: Iterable[str] = ()) -> tuple[pycolmap.Reconstruction, dict]:
    """What COLMAP's mapper does after its last image, on a model whose cameras changed: complete
    and merge tracks, re-triangulate, global BA and point filtering until the observations settle
    (`IncrementalMapper.iterative_global_refinement`); with `register`, images of the database (of
    `image_names` when given: one scene) that are not in the model yet are registered first (as
    the incremental mapper would).

    `rec` must use the database's camera, rig, frame and image ids (see `split_cameras`,
    `new_camera_ids`). `pipeline_options` is an `IncrementalPipelineOptions` (defaults: COLMAP's,
    one thread, the seed). `refine_principal_point` defaults to "yes if any camera's principal
    point is off its centre" (a freed principal point stays free). Returns a new model and a
    record (images registered, points, seconds)."""
    t0 = time.perf_counter()
    o = pipeline_options or pycolmap.IncrementalPipelineOptions()
    if pipeline_options is None:
        o.num_threads = num_threads
        o.mapper.num_threads = num_threads
        o.ba_min_num_residuals_for_cpu_multi_threading = BA_MIN_RESIDUALS_FOR_THREADS
        o.random_seed = o.mapper.random_seed = o.triangulation.random_seed = seed
    pycolmap.set_random_seed(seed)
    if refine_principal_point is None:
        refine_principal_point = any(
            abs(c.principal_point_x - c.width / 2) > 1e-6 or abs(c.principal_point_y - c.height / 2) > 1e-6
            for c in rec.cameras.values())
    o.ba_refine_principal_point = bool(refine_principal_point)
    rec = pycolmap.Reconstruction(rec)
    before = {"registered": rec.num_reg_images(), "points": rec.num_points3D()}
    with pycolmap.Database.open(str(os.fspath(db_path))) as db:
        copt = pycolmap.DatabaseCacheOptions()
        copt.min_num_matches = o.min_num_matches
        copt.image_names = set(image_names) or set(o.image_names)
        cache = pycolmap.DatabaseCache.create(db, copt)
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(rec)
    mopts, tri = o.get_mapper(), o.get_triangulation()
    registered = []
    if register:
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
                break
    mapper.iterative_global_refinement(o.ba_global_max_refinements, o.ba_global_max_refinement_change, mopts,
                                       o.get_global_bundle_adjustment(), tri)
    out = pycolmap.Reconstruction(mapper.reconstruction)
    mapper.end_reconstruction(False)
    out.update_point_3d_errors()
    rep = {"before": before, "after": {"registered": out.num_reg_images(), "points": out.num_points3D()},
           "newly_registered": registered, "refine_principal_point": bool(refine_principal_point),
           "seconds": time.perf_counter() - t0}
    return out, rep
