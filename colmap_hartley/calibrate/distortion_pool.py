"""One kappa per image (or per camera group) from all its pairs, and the focal's sensitivity to it.

numpy only. `pool`: a generalised least squares over the pairs' 2-D measurements with their
covariances (`distortion_pair`), Cauchy-reweighted, with a weak zero-mean prior (real lenses), a sigma
per image and the joint covariance (the pooled kappas are strongly correlated: anything propagated
from them needs it). `focal_kappa_jacobian`: how a pair's Hartley focal lengths move with its two
kappas, for that propagation. Units as in `radial`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmap_hartley.calibrate import pair_blocks
from colmap_hartley.calibrate.distortion_options import DistortionOptions
from colmap_hartley.calibrate.distortion_pair import DistortionStatus, PairDistortion
from colmap_hartley.calibrate.lens_residual import NormalisedPair, fit_F_irls, mad_sigma
from colmap_hartley.solver import hartley
from colmap_hartley.statuses import describe

__all__ = ["ImageDistortion", "PooledDistortion", "pool", "pool_images", "focal_kappa_jacobian"]


@dataclass
class ImageDistortion:
    name: str
    kappa: float  # reference units (half diagonal); 0 when unidentified (the prior's value)
    sigma: float  # posterior std of kappa
    status: DistortionStatus  # OK or UNIDENTIFIED (then assumed 0)
    num_pairs: int  # usable pairs behind the estimate
    group: int = -1
    detail: str = ""

    @property
    def status_text(self) -> str:
        return describe(self.status, self.detail)


@dataclass
class PooledDistortion:
    """`pool`'s result: per image, and the joint covariance of the unknowns (one per group; rows in
    `index`, group -> row). The pooled kappas are strongly correlated (a pair fixes the difference of its
    two kappas better than their sum), so anything propagated from them needs `cov`, not the sigmas."""

    images: dict[str, ImageDistortion]
    cov: np.ndarray
    index: dict[int, int]
    chi2: float = 0.0  # robust chi-square of the pairs' measurements against the pooled kappas
    dof: int = 0

    def covariance_of(self, names: list[str]) -> np.ndarray:
        rows = [self.index[self.images[n].group] for n in names]
        return self.cov[np.ix_(rows, rows)]


@dataclass
class _Solution:
    """The pooling's unknowns (one kappa per group), their covariance and the fit's robust chi-square."""

    theta: np.ndarray
    cov: np.ndarray
    chi2: float = 0.0
    dof: int = 0


def pool_images(pairs: list[PairDistortion], names: list[str], options: DistortionOptions | None = None,
                group_of: dict[str, int] | None = None, iterations: int = 20) -> dict[str, ImageDistortion]:
    """Per-image result of `pool`."""
    return pool(pairs, names, options, group_of, iterations).images


def _solve(use: list[PairDistortion], slot: np.ndarray, size: int, o: DistortionOptions, iterations: int
           ) -> _Solution:
    """The Cauchy-reweighted generalised least squares of `pool` over the usable pairs `use`, whose
    images are the unknowns slot[p] (of `size`)."""
    prior = 1.0 / o.prior_sigma**2
    meas = np.array([p.kappa for p in use])
    info = np.linalg.inv(np.array([p.cov for p in use]))

    def normal_equations(w):
        M = w[:, None, None] * info
        H, g = pair_blocks.normal_equations(slot, M, np.einsum("pij,pj->pi", M, meas), size)
        return H + prior * np.eye(size), g

    theta = np.zeros(size)
    w = np.ones(len(use))
    for _ in range(iterations):
        H, g = normal_equations(w)
        new = np.linalg.solve(H, g)
        r = pair_blocks.at_slots(slot, new) - meas
        d2 = np.einsum("pi,pij,pj->p", r, info, r)
        w = 1.0 / (1.0 + d2 / o.pool_cauchy**2)
        done = np.max(np.abs(new - theta)) < 1e-12
        theta = new
        if done:
            break
    H, _ = normal_equations(w)
    dof = max(2 * len(use) - size, 1)
    chi2 = float(np.sum(w * d2))
    return _Solution(theta, np.linalg.inv(H) * max(1.0, chi2 / dof), chi2, dof)


def _image_result(name: str, group: int, theta: float, sigma: float, count: int, unidentified: bool,
                  o: DistortionOptions) -> ImageDistortion:
    """An image's pooled kappa: 0 when not distinct from 0, or when unidentified (with the prior's sigma)."""
    if not unidentified and abs(theta) < o.min_z * sigma:
        return ImageDistortion(name, 0.0, float(sigma), DistortionStatus.OK, int(count), group,
                               f"{theta:+.4f} +- {sigma:.4f} is not distinct from 0: assumed 0")
    if not unidentified:
        return ImageDistortion(name, float(theta), float(sigma), DistortionStatus.OK, int(count), group)
    why = "no usable pair" if count == 0 else f"its {count} pairs leave it uncertain by {sigma:.3f}"
    return ImageDistortion(name, 0.0, float(o.prior_sigma), DistortionStatus.UNIDENTIFIED, int(count), group,
                           f"{why}; assumed 0")


def pool(pairs: list[PairDistortion], names: list[str], options: DistortionOptions | None = None,
         group_of: dict[str, int] | None = None, iterations: int = 20) -> PooledDistortion:
    """One kappa per image (or per group in `group_of`: images of one camera share their lens), from the
    usable pairs' 2-D measurements (kappa_a, kappa_b) with covariance C_p:

        minimise sum_p w_p r_p^T C_p^-1 r_p + sum_g kappa_g^2 / prior_sigma^2,

    w_p Cauchy weights on the Mahalanobis distance (IRLS), so that one wrong pair cannot drag an image.
    Linear in kappa, solved exactly; the covariance is the inverse normal matrix, widened by the
    robust chi-square per degree of freedom when the pairs scatter more than their covariances say (the
    curvature of one pair's cost misses systematic errors: principal point, feature bias).
    """
    o = options or DistortionOptions()
    group_of = group_of or {n: i for i, n in enumerate(names)}
    groups = sorted(set(group_of[n] for n in names))
    gi = {g: i for i, g in enumerate(groups)}
    use = [p for p in pairs if p.usable and p.name1 in group_of and p.name2 in group_of]
    G = len(groups)
    counts = np.zeros(G, int)
    solution = _Solution(np.zeros(G), np.eye(G) / (1.0 / o.prior_sigma**2))
    if use:
        slot = np.array([[gi[group_of[p.name1]], gi[group_of[p.name2]]] for p in use])
        np.add.at(counts, slot.ravel(), 1)
        solution = _solve(use, slot, G, o, iterations)
    theta = solution.theta
    sig = np.sqrt(np.diag(solution.cov))
    unidentified = sig >= o.identified_fraction * o.prior_sigma
    # an unidentified kappa is used as 0 with the prior's sigma, independent of the others
    cov_used = solution.cov.copy()
    cov_used[unidentified, :] = 0.0
    cov_used[:, unidentified] = 0.0
    cov_used[unidentified, unidentified] = o.prior_sigma**2
    out = {}
    for n in names:
        i = gi[group_of[n]]
        out[n] = _image_result(n, group_of[n], theta[i], sig[i], counts[i], unidentified[i], o)
    return PooledDistortion(out, cov_used, gi, solution.chi2, solution.dof)


def focal_kappa_jacobian(x1: np.ndarray, x2: np.ndarray, size1: tuple[int, int], size2: tuple[int, int],
                         kappa1: float, kappa2: float, options: DistortionOptions) -> np.ndarray:
    """d(log f1, log f2) / d(kappa1, kappa2) [2, 2] of one pair by central differences of
    `options.jacobian_step`: its inliers x1, x2 (observed pixels) undistorted at kappa +- step, F refitted
    (IRLS on the distorted-frame Sampson distance, from the same start), Hartley's focal lengths at the
    image centres. NaN where a shifted solve fails."""
    step = options.jacobian_step
    P = NormalisedPair(x1, x2, size1, size2)
    F0, r0 = fit_F_irls(P, P.undistorted(kappa1, kappa2), 1.0, None, 8)
    scale = options.cauchy * max(mad_sigma(r0), options.sigma_bounds_px[0])
    F0, _ = fit_F_irls(P, P.undistorted(kappa1, kappa2), scale, F0, 8)
    # A small step from a converged F: three reweightings settle it.
    Fs = [P.F_pixels(fit_F_irls(P, P.undistorted(kappa1 + d1, kappa2 + d2), scale, F0, 3)[0])
          for d1, d2 in ((step, 0), (-step, 0), (0, step), (0, -step))]
    f1, f2, st, _ = hartley.focal_lengths_batch(np.array(Fs), P.c1, P.c2)
    J = np.full((2, 2), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        for col, (a, b) in enumerate(((0, 1), (2, 3))):
            if st[a] == 0 and st[b] == 0:
                J[0, col] = (np.log(f1[a]) - np.log(f1[b])) / (2 * step)
                J[1, col] = (np.log(f2[a]) - np.log(f2[b])) / (2 * step)
    return J
