"""The calibrate stage: radial distortion per image before Hartley's focal lengths, then the calibration.

Pure numpy and OpenCV on the database snapshot (no pycolmap). Without distortion, a pinhole F of
barrel-distorted images gives focal lengths tens of percent off with a tight-looking sigma; so:

1. every verified pair: its two kappas (one lens per image) and their covariance
   (`distortion_pair.estimate_pair`, started from the pair's robust F of the observed pixels);
2. one kappa per image (`distortion_pool.pool`), 0 where no pair identifies it;
3. the matches undistorted with those kappas, every pair's robust F again (`pairs`), and per pair the
   sensitivity of its focal lengths to the two kappas (`distortion_pool.focal_kappa_jacobian`): a pair
   whose focal the lens uncertainty alone moves by more than `max_pair_sigma` is "distortion and focal
   not separable" and gives no focal; for the others the kappas' joint covariance becomes a nuisance of
   the calibration's fit (it widens the focal sigma);
4. `focal_lengths.focal_lengths_from_pairs`; where it finds camera groups, their images share one kappa
   unless their kappas disagree, and steps 3-4 run again with it;
5. COLMAP's SIMPLE_RADIAL k1 per image, k1 = kappa (f / s)^2 at the focal found (at COLMAP's own start
   where none is), with its sigma.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from colmap_hartley.calibrate import distortion_pool, pairs, radial
from colmap_hartley.calibrate.calibration_options import CalibrationOptions
from colmap_hartley.calibrate.distortion_options import DistortionOptions
from colmap_hartley.calibrate.distortion_pair import DistortionStatus, PairDistortion, estimate_pair
from colmap_hartley.calibrate.distortion_pool import PooledDistortion, focal_kappa_jacobian
from colmap_hartley.calibrate.focal_fit import Nuisance
from colmap_hartley.calibrate.focal_lengths import Calibration, focal_lengths_from_pairs
from colmap_hartley.calibrate.pair_focals import ImageInput, PairInput
from colmap_hartley.colmap.conventions import RADIAL_MODELS, default_focal
from colmap_hartley.parallel import PairMap
from colmap_hartley.statuses import describe

if TYPE_CHECKING:
    from colmap_hartley.colmap.database import Snapshot
    from colmap_hartley.solver.fundamental import FundamentalOptions

logger = logging.getLogger(__name__)

__all__ = ["ImageLens", "LensCalibration", "LensSharingDecision", "LensSharingVerdict", "calibrate"]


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


class LensSharingVerdict(StrEnum):
    ONE_LENS = "one lens"
    SEPARATE = "one kappa per image"  # one camera by the focal lengths, but the lenses differ


@dataclass
class LensSharingDecision:
    """Whether the images of one camera group share one lens, and the evidence."""

    verdict: LensSharingVerdict
    num_images: int
    kappa_spread: float  # std of the images' separate kappas
    chi2_per_merge: float  # robust chi-square increase per merged image (scaled by the separate fit's)

    @property
    def text(self) -> str:
        evidence = (f"kappa spread {self.kappa_spread:.4f}, chi-square increase per merged image "
                    f"{self.chi2_per_merge:.2g}")
        if self.verdict is LensSharingVerdict.ONE_LENS:
            return f"{self.num_images} images of one camera: one lens ({evidence})"
        return (f"{self.num_images} images of one camera by their focal lengths, but their lenses differ ({evidence}): "
                "one kappa per image")


@dataclass
class LensCalibration:
    """The calibration on undistorted matches, and the lens behind it."""

    calibration: Calibration
    geometries: list[pairs.PairGeometry]  # the pairs' F and inliers, undistorted (pinhole) pixels
    lenses: dict[str, ImageLens]  # empty when no distortion was estimated
    pairs: list[PairDistortion] = field(default_factory=list)
    notes: list[LensSharingDecision] = field(default_factory=list)  # lens sharing, for the report


@dataclass(frozen=True)
class _LensTask:
    """A pair's `estimate_pair` for the map over pairs: its observed matches and robust F."""

    x1: np.ndarray
    x2: np.ndarray
    size1: tuple[int, int]
    size2: tuple[int, int]
    options: DistortionOptions
    name1: str
    name2: str
    F_init: np.ndarray
    seed: int


@dataclass(frozen=True)
class _JacobianTask:
    """A pair's `focal_kappa_jacobian` for the map over pairs: its undistorted inliers and lenses."""

    x1u: np.ndarray
    x2u: np.ndarray
    size1: tuple[int, int]
    size2: tuple[int, int]
    kappa1: float
    kappa2: float
    options: DistortionOptions


def _size(snap: Snapshot, name: str) -> tuple[int, int]:
    im = snap.images[name]
    return im.width, im.height


def _jacobian_task(t: _JacobianTask) -> np.ndarray:
    """A pool task: `focal_kappa_jacobian` of a pair's undistorted inliers, measured from the observed pixels."""
    return focal_kappa_jacobian(radial.distort_pixels(t.x1u, t.size1, t.kappa1),
                                radial.distort_pixels(t.x2u, t.size2, t.kappa2), t.size1, t.size2, t.kappa1,
                                t.kappa2, t.options)


def _distortion_task(t: _LensTask) -> PairDistortion:
    """A pool task: `estimate_pair` of one pair."""
    return estimate_pair(t.x1, t.x2, t.size1, t.size2, t.options, t.name1, t.name2, F_init=t.F_init, seed=t.seed)


def _kappa_nuisance(snap: Snapshot, geometries: list[pairs.PairGeometry], kappa: dict[str, float],
                    pooled: PooledDistortion, options: DistortionOptions,
                    calibration_options: CalibrationOptions, pool: PairMap | None = None
                    ) -> tuple[Nuisance, dict[tuple[str, str], str]]:
    """The kappas as a nuisance of the focal fit, and the pairs whose focal they leave undetermined
    (of the pairs the calibration can use at all)."""
    jac, not_separable = {}, {}
    max_pair_sigma = calibration_options.max_pair_sigma
    usable = [g for g in geometries if len(g.x1) >= calibration_options.min_inliers
              and g.homography_ratio <= calibration_options.max_homography_ratio]
    tasks = [_JacobianTask(g.x1, g.x2, _size(snap, g.name1), _size(snap, g.name2), kappa.get(g.name1, 0.0),
                           kappa.get(g.name2, 0.0), options) for g in usable]
    for g, J in zip(usable, (pool or PairMap()).map(_jacobian_task, tasks)):
        keys = [pooled.images[g.name1].group, pooled.images[g.name2].group]
        jac[(g.name1, g.name2)] = (J, keys)
        if np.all(np.isfinite(J)):
            spread = np.sqrt(np.maximum(np.diag(J @ pooled.covariance_of([g.name1, g.name2]) @ J.T), 0.0))
            if spread.max() > max_pair_sigma:
                not_separable[(g.name1, g.name2)] = (f"the lens's uncertainty alone moves the focal by "
                                                     f"{spread.max():.0%}")
    return Nuisance(jac, pooled.cov, pooled.index), not_separable


def _lens_groups(pd: list[PairDistortion], names: list[str], options: DistortionOptions,
                 camera_groups: list[list[str]], separate: PooledDistortion
                 ) -> tuple[dict[str, int], list[LensSharingDecision]]:
    """One kappa per camera group where the kappas allow it: the images of a group share one lens
    unless the shared kappa raises the pooling's robust chi-square by more than
    `share_lens_max_chi2` per merged image (in units of the separate fit's chi-square per degree
    of freedom: the pairs' own covariances are optimistic on real images)."""
    lens_group = {n: i for i, n in enumerate(names)}
    notes: list[LensSharingDecision] = []
    scale = max(1.0, separate.chi2 / max(separate.dof, 1))
    for members in camera_groups:
        if len(members) < 2:
            continue
        trial = {**lens_group, **{n: len(names) + len(notes) for n in members}}
        joint = distortion_pool.pool(pd, names, options, group_of=trial)
        per_merge = (joint.chi2 - separate.chi2) / scale / (len(members) - 1)
        spread = float(np.std([separate.images[n].kappa for n in members]))
        one = per_merge <= options.share_lens_max_chi2
        if one:
            lens_group = trial
        notes.append(LensSharingDecision(LensSharingVerdict.ONE_LENS if one else LensSharingVerdict.SEPARATE,
                                         len(members), spread, per_merge))
    return lens_group, notes


def _inputs(geometries: list[pairs.PairGeometry], not_separable: dict) -> list[PairInput]:
    return [PairInput(g.name1, g.name2, g.F, g.x1, g.x2, g.homography_ratio, not_separable.get((g.name1, g.name2), ""))
            for g in geometries]


def _pair_lenses(snap: Snapshot, observed: list[pairs.PairGeometry], o: DistortionOptions,
                 options: CalibrationOptions, *, seed: int, progress: bool, pool: PairMap | None
                 ) -> list[PairDistortion]:
    """Step 1: the lenses of each image's strongest pairs (`o.max_pairs_per_image`), from their
    verified matches."""
    by_pair = {(p.name1, p.name2): p for p in snap.pairs}
    pd: list[PairDistortion | None] = []
    tasks = []
    for g in pairs.strongest_per_image(observed, o.max_pairs_per_image, key=lambda g: len(g.x1)):
        if g.homography_ratio > options.max_homography_ratio:
            # A plane or a pure rotation determines no F, so no lens either (a kappa would only bend
            # the matches away from their homography).
            pd.append(PairDistortion.failed(g.name1, g.name2, DistortionStatus.UNIDENTIFIED, len(g.x1),
                                            f"planar scene or pure rotation ({g.homography_ratio:.0%} of the "
                                            "inliers fit one homography)"))
            continue
        pd.append(None)
        x1, x2 = pairs.verified_matches(snap, by_pair[(g.name1, g.name2)])
        tasks.append(_LensTask(x1, x2, _size(snap, g.name1), _size(snap, g.name2), o, g.name1, g.name2, g.F, seed))
    with tqdm(total=len(tasks), desc="lens", unit="pair", disable=not progress or not tasks, leave=False) as bar:
        estimated = iter((pool or PairMap()).map(_distortion_task, tasks, progress=lambda: bar.update(1)))
    return [d if d is not None else next(estimated) for d in pd]


def calibrate(snap: Snapshot, observed: list[pairs.PairGeometry], images_in: dict[str, ImageInput],
              options: CalibrationOptions, fundamental_options: FundamentalOptions,
              distortion: DistortionOptions, *, seed: int, progress: bool = False,
              pool: PairMap | None = None) -> LensCalibration:
    """Distortion per image, then the focal calibration of the undistorted pairs (module docstring).
    `observed` are the pairs' robust F of the observed pixels. Without distortion (disabled, or
    camera models without a radial term) it is the calibration of `observed`. `pool` spreads the
    per-pair work over processes."""
    names = sorted(images_in)
    radial_models = all(snap.images[n].model in RADIAL_MODELS for n in names)
    if not (distortion.enabled and radial_models):
        calib = focal_lengths_from_pairs(_inputs(observed, {}), images_in, options, seed=seed)
        return LensCalibration(calib, observed, {})
    o = distortion
    if len(names) <= o.few_images and o.block_bootstrap == 0:
        o = dataclasses.replace(o, block_bootstrap=o.few_images_bootstrap)
    pd = _pair_lenses(snap, observed, o, options, seed=seed, progress=progress, pool=pool)
    kept = {(g.name1, g.name2): g for g in observed}

    def run(pooled: PooledDistortion):
        kappa = {n: v.kappa for n, v in pooled.images.items()}
        # No lens on either image: the pinhole F stands.
        geometries = pairs.estimate_pairs(snap, fundamental_options, seed=seed, progress=progress, kappa=kappa,
                                          reuse=kept, pool=pool, desc="pairs (undistorted)")
        nuisance, not_separable = _kappa_nuisance(snap, geometries, kappa, pooled, o, options, pool)
        calib = focal_lengths_from_pairs(_inputs(geometries, not_separable), images_in, options, seed=seed,
                                         nuisances=[nuisance])
        return geometries, calib

    pooled = distortion_pool.pool(pd, names, o)
    geometries, calib = run(pooled)
    notes: list[LensSharingDecision] = []
    if any(len(g) > 1 for g in calib.groups):
        lens_group, notes = _lens_groups(pd, names, o, calib.groups, pooled)
        if len(set(lens_group.values())) < len(names):
            grouped = distortion_pool.pool(pd, names, o, group_of=lens_group)
            # Calibrate again only where one lens per camera moves a kappa noticeably (a quarter of its
            # sigma): the focal lengths would not move either.
            if any(abs(grouped.images[n].kappa - pooled.images[n].kappa) > 0.25 * grouped.images[n].sigma
                   for n in names):
                pooled = grouped
                geometries, calib = run(pooled)
    return LensCalibration(calib, geometries, _lenses(pooled, calib, images_in), pd, notes)


def _lenses(pooled: PooledDistortion, calib: Calibration, images_in: dict[str, ImageInput]) -> dict[str, ImageLens]:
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
