"""Hartley's focal lengths of every pair, and how well the pair determines them (numpy only).

`solve_pairs`: the focal lengths of every pair's robust F, with a bootstrap over the pair's inliers
that measures how well the pair determines them: a 2 x 2 covariance of (log f1, log f2). The two
errors are strongly correlated (a pair fixes their ratio better than their scale), which is why a
pair is one 2-D measurement, not two independent ones. Each pair's sensitivity to the principal
points (`principal_point_jacobian`) goes with it: near-degenerate pairs turn a small error there into
a large one in the focal length. Focal lengths are in pixels; principal points in COLMAP's convention.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from colmap_hartley.calibrate.calibration_options import CalibrationOptions
from colmap_hartley.solver import geometry, hartley
from colmap_hartley.statuses import describe

__all__ = ["ImageInput", "PairEstimate", "PairInput", "PairStatus", "principal_point_jacobian", "solve_pairs"]


class PairStatus(StrEnum):
    """What a pair says about its two focal lengths. The first five are the solver's own outcomes."""

    OK = "ok"
    INVALID = hartley.Status.INVALID.value
    NO_REAL_ROOT = hartley.Status.NO_REAL_ROOT.value
    NEGATIVE_K2 = hartley.Status.NEGATIVE_K2.value
    DEGENERATE = hartley.Status.DEGENERATE.value
    TOO_FEW_INLIERS = "too few inliers"
    PLANAR = "degenerate: planar scene or pure rotation"
    ILL_CONDITIONED = "ill-conditioned"  # optical axes nearly coplanar, or unstable under resampling
    IMPLAUSIBLE = "implausible focal length"
    NOT_SEPARABLE = "distortion and focal not separable"  # the lens's uncertainty alone moves the focal


@dataclass(frozen=True)
class PairInput:
    """A verified pair: its robust F (x2^T F x1 = 0, pixels) and inlier correspondences [n, 2]."""

    name1: str
    name2: str
    F: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    homography_ratio: float = 0.0  # fraction of the inliers one homography also explains
    not_separable: str = ""  # why distortion and focal cannot be told apart in this pair ("" when they can)


@dataclass(frozen=True)
class ImageInput:
    """An image's size, principal point, and a focal length the user fixed (prior), if any."""

    name: str
    width: int
    height: int
    pp: tuple[float, float]
    camera_key: object = None  # images with the same key already share a camera in the database
    prior_focal: float | None = None

    @property
    def max_side(self) -> int:
        return max(self.width, self.height)


@dataclass
class PairEstimate:
    name1: str
    name2: str
    num_inliers: int
    f1: float
    f2: float
    status: PairStatus
    conditioning: float
    sigma1: float  # bootstrap spread of log f1 (~ relative error); inf when unknown
    sigma2: float
    ok_fraction: float  # fraction of bootstrap resamples with real focal lengths
    rho: float = 0.0  # bootstrap correlation of log f1 and log f2
    pp_jacobian: np.ndarray | None = None  # [2, 4] d(log f1, log f2) / d(pp1, pp2), per pixel
    pp_sensitivity: tuple[float, float] = (np.nan, np.nan)  # change of log f1, log f2 for a
    # principal-point error of principal_point_sigma in both images
    detail: str = ""  # why, for people

    @property
    def usable(self) -> bool:
        return self.status is PairStatus.OK

    @property
    def status_text(self) -> str:
        return describe(self.status, self.detail)


@dataclass
class _Spread:
    """A pair's bootstrap: the fraction of resamples with real focal lengths and their robust covariance."""

    ok_fraction: float = 0.0
    sigma1: float = np.inf  # std of log f1
    sigma2: float = np.inf
    rho: float = 0.0


def _bootstrap_fundamentals(x1: np.ndarray, x2: np.ndarray, samples: int, rng) -> np.ndarray:
    """Linear 8-point F (normalised, rank 2) of `samples` resamples with replacement: [B, 3, 3]."""
    n = len(x1)
    counts = rng.multinomial(n, np.full(n, 1.0 / n), size=samples).astype(float)  # [B, n]
    return geometry.eight_point(x1, x2, weights=counts)


def _log_covariance(f1: np.ndarray, f2: np.ndarray) -> tuple[float, float, float]:
    """Robust (sigma1, sigma2, rho) of (log f1, log f2): MAD scales, and the correlation from the MAD
    scales of the sum and difference of the standardised variables."""
    if len(f1) < 5:
        return np.inf, np.inf, 0.0
    l1, l2 = np.log(f1), np.log(f2)
    s1, s2 = geometry.robust_std(l1), geometry.robust_std(l2)
    if not (s1 > 0 and s2 > 0):
        return s1, s2, 0.0
    z1, z2 = (l1 - np.median(l1)) / s1, (l2 - np.median(l2)) / s2
    sp, sm = geometry.robust_std(z1 + z2) ** 2, geometry.robust_std(z1 - z2) ** 2
    rho = (sp - sm) / (sp + sm) if sp + sm > 0 else 0.0
    return s1, s2, float(np.clip(rho, -0.98, 0.98))


def _bootstrap(pairs: list[PairInput], pp1: np.ndarray, pp2: np.ndarray, samples: int, rng) -> list[_Spread]:
    """Every pair's `samples` resamples of its inliers (drawn pair by pair from `rng`), solved in one batch."""
    boot = [_bootstrap_fundamentals(p.x1, p.x2, samples, rng) if samples and len(p.x1) >= 8
            else np.zeros((0, 3, 3)) for p in pairs]
    sizes = [len(b) for b in boot]
    if sum(sizes):
        bf1, bf2, bst, _ = hartley.focal_lengths_batch(
            np.concatenate(boot), np.repeat(pp1, sizes, axis=0), np.repeat(pp2, sizes, axis=0))
    out = []
    lo = 0
    for size in sizes:
        hi = lo + size
        if size:
            ok_b = bst[lo:hi] == 0
            out.append(_Spread(float(ok_b.mean()), *_log_covariance(bf1[lo:hi][ok_b], bf2[lo:hi][ok_b])))
        else:
            out.append(_Spread())
        lo = hi
    return out


def _status(p: PairInput, solved: PairStatus, conditioning: float, f1: float, f2: float, spread: _Spread,
            images: dict[str, ImageInput], options: CalibrationOptions) -> tuple[PairStatus, str]:
    """A pair's status from the solver's (`solved`) and the gates of `options`, and why."""
    n_in = len(p.x1)
    lo_b, hi_b = options.focal_bounds
    side1, side2 = images[p.name1].max_side, images[p.name2].max_side
    ok = solved is PairStatus.OK
    worst = max(spread.sigma1, spread.sigma2)
    if p.not_separable:
        return PairStatus.NOT_SEPARABLE, p.not_separable
    if n_in < options.min_inliers:
        return PairStatus.TOO_FEW_INLIERS, f"({n_in} < {options.min_inliers})"
    if p.homography_ratio > options.max_homography_ratio:
        return PairStatus.PLANAR, f"({p.homography_ratio:.0%} of the inliers fit one homography)"
    if ok and conditioning < options.min_conditioning:
        return PairStatus.ILL_CONDITIONED, f"optical axes nearly coplanar (conditioning {conditioning:.3g})"
    if ok and (spread.ok_fraction < options.min_ok_fraction or worst > options.max_pair_sigma):
        return PairStatus.ILL_CONDITIONED, (f"unstable under resampling (spread {worst:.2g}, "
                                            f"{spread.ok_fraction:.0%} of resamples real)")
    if ok and not (lo_b * side1 <= f1 <= hi_b * side1 and lo_b * side2 <= f2 <= hi_b * side2):
        return PairStatus.IMPLAUSIBLE, ""
    return solved, ""


def solve_pairs(pairs: list[PairInput], images: dict[str, ImageInput], options: CalibrationOptions,
                *, seed: int) -> list[PairEstimate]:
    """Hartley's focal lengths of every pair, their status and bootstrap spread (resamples drawn
    with `seed`). All pairs' F (and all resamples) go through the batch solver in one call.
    """
    rng = np.random.default_rng(seed)
    if not pairs:
        return []
    pp1 = np.array([images[p.name1].pp for p in pairs], float)
    pp2 = np.array([images[p.name2].pp for p in pairs], float)
    F = np.array([p.F for p in pairs], float)
    f1, f2, status, cond = hartley.focal_lengths_batch(F, pp1, pp2)
    spreads = _bootstrap(pairs, pp1, pp2, options.bootstrap_samples, rng)
    J = principal_point_jacobian(F, pp1, pp2)
    out: list[PairEstimate] = []
    floor = options.min_pair_sigma
    for i, (p, sp) in enumerate(zip(pairs, spreads)):
        solved = PairStatus(hartley.Status.from_code(status[i]).value)
        st, detail = _status(p, solved, cond[i], f1[i], f2[i], sp, images, options)
        side1, side2 = images[p.name1].max_side, images[p.name2].max_side
        shift = options.principal_point_sigma * np.array([side1, side1, side2, side2])
        sens = tuple(float(v) for v in np.linalg.norm(J[i] * shift, axis=1))
        out.append(PairEstimate(p.name1, p.name2, len(p.x1), float(f1[i]), float(f2[i]), st, float(cond[i]),
                                max(sp.sigma1, floor), max(sp.sigma2, floor), sp.ok_fraction, sp.rho, J[i], sens,
                                detail))
    return out


def principal_point_jacobian(F: np.ndarray, pp1: np.ndarray, pp2: np.ndarray, step: float = 0.5) -> np.ndarray:
    """d(log f1, log f2) / d(pp1x, pp1y, pp2x, pp2y) per pair, [P, 2, 4], by central differences of
    `step` pixels (NaN where a shifted solve fails)."""
    P = len(F)
    J = np.full((P, 2, 4), np.nan)
    for k in range(4):
        d = np.zeros((P, 4))
        d[:, k] = step
        plus = hartley.focal_lengths_batch(F, pp1 + d[:, :2], pp2 + d[:, 2:])
        minus = hartley.focal_lengths_batch(F, pp1 - d[:, :2], pp2 - d[:, 2:])
        with np.errstate(invalid="ignore", divide="ignore"):
            J[:, 0, k] = (np.log(plus[0]) - np.log(minus[0])) / (2 * step)
            J[:, 1, k] = (np.log(plus[1]) - np.log(minus[1])) / (2 * step)
    return J
