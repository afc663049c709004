"""The lens stage: radial distortion per image before Hartley's focal lengths, then the calibration.

Pure numpy and OpenCV on the database snapshot (no pycolmap). Without distortion, a pinhole F of
barrel-distorted images gives focal lengths tens of percent off with a tight-looking sigma; so:

1. every verified pair: its two kappas (one lens per image) and their covariance (`radial.estimate_pair`,
   started from the pair's robust F of the observed pixels);
2. one kappa per image (`radial.pool`), 0 where no pair identifies it;
3. the matches undistorted with those kappas, every pair's robust F again (`pairs`), and per pair the
   sensitivity of its focal lengths to the two kappas (`radial.focal_kappa_jacobian`): a pair whose
   focal the lens uncertainty alone moves by more than `max_pair_sigma` is "distortion and focal not
   separable" and gives no focal; for the others the kappas' joint covariance becomes a nuisance of
   the calibration's fit (it widens the focal sigma);
4. `focal_fit.calibrate`; where it finds camera groups, their images share one kappa unless their
   kappas disagree, and steps 3-4 run again with it;
5. COLMAP's SIMPLE_RADIAL k1 per image, k1 = kappa (f / s)^2 at the focal found (at COLMAP's own start
   where none is), with its sigma.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from colmap_hartley.calibrate import focal_fit, pairs, radial
from colmap_hartley.calibrate.radial import DistortionOptions, DistortionStatus
from colmap_hartley.colmap.conventions import RADIAL_MODELS, default_focal
from colmap_hartley.parallel import PairMap
from colmap_hartley.statuses import describe

if TYPE_CHECKING:
    from colmap_hartley.colmap.database import Snapshot
    from colmap_hartley.solver.fundamental import FundamentalOptions

logger = logging.getLogger(__name__)

__all__ = ["ImageLens", "LensCalibration", "calibrate"]

@dataclass
class ImageLens:
    name: str
    kappa: float  # relative radial displacement at the image corner (0 when unidentified)
    kappa_sigma: float
    status: DistortionStatus
    detail: str
    k1: float  # COLMAP's SIMPLE_RADIAL k1 at the focal found (or at COLMAP's default start)
    k1_sigma: float
    num_pairs: int  # usable pairs behind kappa

    @property
    def status_text(self) -> str:
        return describe(self.status, self.detail)


@dataclass
class LensCalibration:
    """The calibration on undistorted matches, and the lens behind it."""

    calibration: focal_fit.Calibration
    geometries: list[pairs.PairGeometry]  # the pairs' F and inliers, undistorted (pinhole) pixels
    lenses: dict[str, ImageLens]  # empty when no distortion was estimated
    pairs: list[radial.PairDistortion] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # lens sharing, for the report


def _size(snap: Snapshot, name: str) -> tuple[int, int]:
    im = snap.images[name]
    return im.width, im.height


def _jacobian_task(task: tuple) -> np.ndarray:
    """A pool task: `radial.focal_kappa_jacobian` of a pair's undistorted inliers, measured from the
    observed pixels."""
    x1u, x2u, s1, s2, k1, k2, step = task
    return radial.focal_kappa_jacobian(radial.distort_pixels(x1u, s1, k1), radial.distort_pixels(x2u, s2, k2),
                                       s1, s2, k1, k2, step)


def _distortion_task(task: tuple) -> radial.PairDistortion:
    """A pool task: `radial.estimate_pair` (positional and keyword arguments)."""
    args, kwargs = task
    return radial.estimate_pair(*args, **kwargs)


def _kappa_nuisance(snap: Snapshot, geometries: list[pairs.PairGeometry], kappa: dict[str, float],
                    pooled: radial.PooledDistortion, options: DistortionOptions,
                    calibration_options: focal_fit.CalibrationOptions, pool: PairMap | None = None
                    ) -> tuple[focal_fit.Nuisance, dict[tuple[str, str], str]]:
    """The kappas as a nuisance of the focal fit, and the pairs whose focal they leave undetermined
    (of the pairs the calibration can use at all)."""
    jac, not_separable = {}, {}
    max_pair_sigma = calibration_options.max_pair_sigma
    usable = [g for g in geometries if len(g.x1) >= calibration_options.min_inliers
              and g.homography_ratio <= calibration_options.max_homography_ratio]
    tasks = [(g.x1, g.x2, _size(snap, g.name1), _size(snap, g.name2), kappa.get(g.name1, 0.0),
              kappa.get(g.name2, 0.0), options.jacobian_step) for g in usable]
    for g, J in zip(usable, (pool or PairMap()).map(_jacobian_task, tasks)):
        keys = [pooled.images[g.name1].group, pooled.images[g.name2].group]
        jac[(g.name1, g.name2)] = (J, keys)
        if np.all(np.isfinite(J)):
            spread = np.sqrt(np.maximum(np.diag(J @ pooled.covariance_of([g.name1, g.name2]) @ J.T), 0.0))
            if spread.max() > max_pair_sigma:
                not_separable[(g.name1, g.name2)] = (f"the lens's uncertainty alone moves the focal by "
                                                     f"{spread.max():.0%}")
    return focal_fit.Nuisance(jac, pooled.cov, pooled.index), not_separable


def _lens_groups(pd: list[radial.PairDistortion], names: list[str], options: DistortionOptions,
                 camera_groups: list[list[str]], separate: radial.PooledDistortion) -> tuple[dict, list[str]]:
    """One kappa per camera group where the kappas allow it: the images of a group share one lens
    unless the shared kappa raises the pooling's robust chi-square by more than
    `share_lens_max_chi2` per merged image (in units of the separate fit's chi-square per degree
    of freedom: the pairs' own covariances are optimistic on real images)."""
    lens_group = {n: i for i, n in enumerate(names)}
    notes = []
    scale = max(1.0, separate.chi2 / max(separate.dof, 1))
    for members in camera_groups:
        if len(members) < 2:
            continue
        trial = {**lens_group, **{n: len(names) + len(notes) for n in members}}
        joint = radial.pool(pd, names, options, group_of=trial)
        per_merge = (joint.chi2 - separate.chi2) / scale / (len(members) - 1)
        spread = float(np.std([separate.images[n].kappa for n in members]))
        if per_merge <= options.share_lens_max_chi2:
            lens_group = trial
            notes.append(f"{len(members)} images of one camera: one lens (kappa spread {spread:.4f}, chi-square "
                         f"increase per merged image {per_merge:.2g})")
        else:
            notes.append(f"{len(members)} images of one camera by their focal lengths, but their lenses differ "
                         f"(kappa spread {spread:.4f}, chi-square increase per merged image {per_merge:.2g}): "
                         "one kappa per image")
    return lens_group, notes


def _inputs(geometries: list[pairs.PairGeometry], not_separable: dict) -> list[focal_fit.PairInput]:
    return [focal_fit.PairInput(g.name1, g.name2, g.F, g.x1, g.x2, g.homography_ratio,
                                  not_separable.get((g.name1, g.name2), "")) for g in geometries]


def calibrate(snap: Snapshot, observed: list[pairs.PairGeometry], images_in: dict[str, focal_fit.ImageInput],
              options: focal_fit.CalibrationOptions, fundamental_options: FundamentalOptions,
              distortion: DistortionOptions, *, seed: int, progress: bool = False,
              pool: PairMap | None = None) -> LensCalibration:
    """Distortion per image, then the focal calibration of the undistorted pairs (module docstring).
    `observed` are the pairs' robust F of the observed pixels. Without distortion (disabled, or
    camera models without a radial term) it is the calibration of `observed`. `pool` spreads the
    per-pair work over processes."""
    names = sorted(images_in)
    radial_models = all(snap.images[n].model in RADIAL_MODELS for n in names)
    if not (distortion.enabled and radial_models):
        calib = focal_fit.calibrate(_inputs(observed, {}), images_in, options, seed=seed)
        return LensCalibration(calib, observed, {})
    o = distortion
    if len(names) <= o.few_images and o.block_bootstrap == 0:
        o = dataclasses.replace(o, block_bootstrap=o.few_images_bootstrap)
    by_pair = {(p.name1, p.name2): p for p in snap.pairs}
    pd: list[radial.PairDistortion | None] = []
    tasks = []
    for g in pairs.strongest_per_image(observed, o.max_pairs_per_image, key=lambda g: len(g.x1)):
        if g.homography_ratio > options.max_homography_ratio:
            # A plane or a pure rotation determines no F, so no lens either (a kappa would only bend
            # the matches away from their homography).
            pd.append(radial.PairDistortion(g.name1, g.name2, DistortionStatus.UNIDENTIFIED, np.full(2, np.nan),
                                            np.full((2, 2), np.nan), None, len(g.x1),
                                            detail=f"planar scene or pure rotation ({g.homography_ratio:.0%} of the "
                                                   "inliers fit one homography)"))
            continue
        pd.append(None)
        x1, x2 = pairs.verified_matches(snap, by_pair[(g.name1, g.name2)])
        tasks.append(((x1, x2, _size(snap, g.name1), _size(snap, g.name2), o, g.name1, g.name2),
                      {"F_init": g.F, "seed": seed}))
    with tqdm(total=len(tasks), desc="lens", unit="pair", disable=not progress or not tasks) as bar:
        estimated = iter((pool or PairMap()).map(_distortion_task, tasks, progress=lambda: bar.update(1)))
    pd = [d if d is not None else next(estimated) for d in pd]

    kept = {(g.name1, g.name2): g for g in observed}

    def run(pooled: radial.PooledDistortion):
        kappa = {n: v.kappa for n, v in pooled.images.items()}
        # No lens on either image: the pinhole F stands.
        geometries = pairs.estimate_pairs(snap, fundamental_options, seed=seed, progress=progress, kappa=kappa,
                                          reuse=kept, pool=pool, desc="pairs (undistorted)")
        nuisance, not_separable = _kappa_nuisance(snap, geometries, kappa, pooled, o, options, pool)
        calib = focal_fit.calibrate(_inputs(geometries, not_separable), images_in, options, seed=seed,
                                      nuisances=[nuisance])
        return geometries, calib

    pooled = radial.pool(pd, names, o)
    geometries, calib = run(pooled)
    notes = []
    if any(len(g) > 1 for g in calib.groups):
        lens_group, notes = _lens_groups(pd, names, o, calib.groups, pooled)
        if len(set(lens_group.values())) < len(names):
            grouped = radial.pool(pd, names, o, group_of=lens_group)
            # Calibrate again only where one lens per camera moves a kappa noticeably (a quarter of its
            # sigma): the focal lengths would not move either.
            if any(abs(grouped.images[n].kappa - pooled.images[n].kappa) > 0.25 * grouped.images[n].sigma
                   for n in names):
                pooled = grouped
                geometries, calib = run(pooled)
    return LensCalibration(calib, geometries, _lenses(pooled, calib, images_in), pd, notes)


def _lenses(pooled: radial.PooledDistortion, calib: focal_fit.Calibration,
            images_in: dict[str, focal_fit.ImageInput]) -> dict[str, ImageLens]:
    """COLMAP's k1 of every image, at its focal (COLMAP's default start, +-50 %, where none is known)."""
    out = {}
    for n, im in images_in.items():
        v = pooled.images[n]
        f = calib.images[n].focal
        f_sigma = calib.images[n].sigma if f is not None else 0.5
        f = f if f is not None else default_focal(im.width, im.height)
        size = (im.width, im.height)
        k1 = radial.kappa_to_k1(v.kappa, f, size)
        k1_sigma = float(np.hypot(v.sigma * radial.kappa_to_k1(1.0, f, size), 2.0 * abs(k1) * f_sigma))
        out[n] = ImageLens(n, v.kappa, v.sigma, v.status, v.detail, k1, k1_sigma, v.num_pairs)
    return out
