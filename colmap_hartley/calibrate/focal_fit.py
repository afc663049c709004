"""The joint fit of one log-focal per camera group over all usable pairs (numpy only).

`fit_focals`: generalised least squares over all usable pairs' 2-D measurements (`pair_focals`), one
log-focal per camera group, Cauchy-reweighted (IRLS) so that a wrong pair cannot drag the rest. It is
linear in log f, so it is solved exactly, with its covariance. Error sources that move several pairs
together (principal points, lens distortion) are `Nuisance`s propagated into the reported sigma.
What was tried and dropped is in docs/measurements.md ("Calibration").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from colmap_hartley.calibrate import pair_blocks
from colmap_hartley.calibrate.pair_focals import PairEstimate

__all__ = ["GroupFit", "Nuisance", "fit_focals", "principal_point_nuisance"]


@dataclass
class GroupFit:
    focal: dict[int, float]  # group -> focal (pixels), for the groups the pairs identify
    sigma: dict[int, float]  # group -> std of log f: match noise and principal point
    chi2: float  # robust chi-square of the fit
    dof: int
    weights: np.ndarray  # IRLS weight of each usable pair
    sigma_noise: dict[int, float] = field(default_factory=dict)  # match noise (and the pairs' misfit) alone
    tau: float = 0.0  # the std every pair has beyond its bootstrap (`misfit`)


@dataclass
class Nuisance:
    """An error source that moves several pairs' focal estimates together (principal points, lens
    distortion): per pair the derivatives of (log f1, log f2) by some of its parameters, and the
    parameters' covariance. The fit must not count those pairs as independent evidence about it."""

    jacobians: dict[tuple[str, str], tuple[np.ndarray, list]]  # pair -> (J [2, k], parameter keys [k])
    cov: np.ndarray  # [m, m]
    index: dict  # parameter key -> row of cov


def principal_point_nuisance(estimates: list[PairEstimate], group_of: dict[str, int],
                             pp_sigma_px: dict[str, tuple[float, float]]) -> Nuisance:
    """The principal points, independent per camera group (the images of a shared camera move
    together), with std `pp_sigma_px` (pixels, per image, x and y)."""
    keys = sorted({(group_of[n], axis) for n in group_of for axis in (0, 1)})
    index = {k: i for i, k in enumerate(keys)}
    var = np.zeros(len(keys))
    for n, g in group_of.items():
        for axis in (0, 1):
            var[index[(g, axis)]] = pp_sigma_px.get(n, (0.0, 0.0))[axis] ** 2
    jac = {(e.name1, e.name2): (e.pp_jacobian, [(group_of[e.name1], 0), (group_of[e.name1], 1),
                                                (group_of[e.name2], 0), (group_of[e.name2], 1)])
           for e in estimates if e.pp_jacobian is not None}
    return Nuisance(jac, np.diag(var), index)


@dataclass
class _Design:
    """The usable pairs as measurements of the free groups' log f.

    Each pair touches two unknowns: slot[p, i] is the free index of its image i (-1: fixed, whose log f
    enters as the constant c[p, i]); the normal equations are summed pair by pair (`pair_blocks`)."""

    use: list[PairEstimate]
    meas: np.ndarray  # [P, 2] log f1, log f2
    info: np.ndarray  # [P, 2, 2] inverse bootstrap covariances
    slot: np.ndarray  # [P, 2]
    c: np.ndarray  # [P, 2]
    size: int  # free unknowns

    def normal_equations(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        M = w[:, None, None] * self.info
        return pair_blocks.normal_equations(self.slot, M, np.einsum("pij,pj->pi", M, self.meas - self.c), self.size)

    def predicted(self, theta: np.ndarray) -> np.ndarray:
        return pair_blocks.at_slots(self.slot, theta) + self.c


def _design(use: list[PairEstimate], group_of: dict[str, int], fixed: dict[int, float], index: dict[int, int],
            shrink: float = 0.0) -> _Design:
    meas = np.log(np.array([[e.f1, e.f2] for e in use]))
    s = np.array([[e.sigma1, e.sigma2] for e in use])
    if shrink > 0:
        # A pair's spread is measured from its own noisy F, and correlates with its error where the
        # configuration is near-degenerate: weights drawn partly toward the typical pair's.
        s = np.exp((1 - shrink) * np.log(s) + shrink * np.median(np.log(s)))
    rho = np.array([e.rho for e in use])
    cov = np.stack([np.stack([s[:, 0] ** 2, rho * s[:, 0] * s[:, 1]], -1),
                    np.stack([rho * s[:, 0] * s[:, 1], s[:, 1] ** 2], -1)], 1)
    slot = np.array([[index.get(group_of[e.name1], -1), index.get(group_of[e.name2], -1)] for e in use])
    c = np.array([[0.0 if index.get(group_of[n], -1) >= 0 else np.log(fixed[group_of[n]])
                   for n in (e.name1, e.name2)] for e in use])
    return _Design(use, meas, np.linalg.inv(cov), slot, c, len(index))


def _irls(d: _Design, iterations: int, cauchy: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """theta, the final Cauchy weights w and squared Mahalanobis distances d2 of the pairs."""
    w = np.ones(len(d.use))
    theta = np.zeros(d.size)
    for _ in range(iterations):
        H, g = d.normal_equations(w)
        theta_new = np.linalg.lstsq(H, g, rcond=None)[0]
        r = d.predicted(theta_new) - d.meas
        d2 = np.einsum("pi,pij,pj->p", r, d.info, r)
        w = 1.0 / (1.0 + d2 / cauchy**2)
        converged = np.max(np.abs(theta_new - theta)) < 1e-10
        theta = theta_new
        if converged:
            break
    return theta, w, d2


def _pair_jacobians(d: _Design, nu: Nuisance):
    """(row of the pair in `d.use`, J [2, k], rows of its parameters in `nu.cov`) for every usable pair
    with a finite Jacobian."""
    for k, e in enumerate(d.use):
        J, keys = nu.jacobians.get((e.name1, e.name2), (None, ()))
        if J is not None and np.all(np.isfinite(J)):
            yield k, J, [nu.index[key] for key in keys]


def _nuisance_pair_cov(d: _Design, nuisances: Sequence[Nuisance]) -> np.ndarray:
    """[P, 2, 2]: what the nuisances' priors alone add to each pair's covariance, J_p C J_p^T (their
    spread between pairs, which the misfit must not count a second time)."""
    out = np.zeros((len(d.use), 2, 2))
    for nu in nuisances:
        for k, J, idx in _pair_jacobians(d, nu):
            out[k] += J @ nu.cov[np.ix_(idx, idx)] @ J.T
    return out


def _between_pair_variance(r: np.ndarray, cov: np.ndarray, unknowns: float, steps: int = 30) -> float:
    """tau^2, the variance every pair's log f has beyond its covariance `cov` [P, 2, 2] (errors that
    neither the resampling of one pair's inliers nor the nuisances' priors see: the scene's bias, a lens
    unlike its prior), from the pairs' residuals r [P, 2] of a fit of `unknowns` parameters: the tau^2
    at which the median pair's Mahalanobis distance under cov_p + tau^2 I is what two degrees of freedom
    give (a robust Paule-Mandel estimate: the wrong pairs do not set it), by bisection in log tau^2; 0
    when the pairs agree within their covariances."""
    expected = 2 * np.log(2) * max(2 * len(r) - unknowns, 1) / (2 * len(r))  # chi2(2)'s median

    def excess(tau2: float) -> float:
        d2 = np.einsum("pi,pij,pj->p", r, np.linalg.inv(cov + tau2 * np.eye(2)), r)
        return float(np.median(d2)) - expected

    if len(r) < 2 or excess(0.0) <= 0:
        return 0.0
    lo, hi = np.log(1e-10), np.log(1.0)  # tau from 0.001 % to 100 % of the focal
    if excess(1.0) > 0:
        return 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(float(np.exp(mid))) > 0 else (lo, mid)
    return float(np.exp(hi))


def _sandwich(d: _Design, w: np.ndarray, Hinv: np.ndarray, tau2: float) -> np.ndarray:
    """cov of theta when each pair's true covariance is S_p + tau^2 I but the fit weighs it by w_p S_p^-1:
    H^-1 (sum_p A_p^T M_p (S_p + tau^2 I) M_p A_p) H^-1, M_p = w_p S_p^-1 (the weights, and so the
    focal lengths, stay the bootstraps')."""
    M = w[:, None, None] * d.info
    meat_blocks = np.einsum("pij,pjk->pik", M, np.linalg.inv(d.info) + tau2 * np.eye(2))
    meat_blocks = np.einsum("pij,pjk->pik", meat_blocks, M)
    meat, _ = pair_blocks.normal_equations(d.slot, meat_blocks, np.zeros((len(d.use), 2)), d.size)
    return Hinv @ meat @ Hinv


def _with_nuisances(cov: np.ndarray, d: _Design, Hinv: np.ndarray, w: np.ndarray, nuisances: list[Nuisance]
                    ) -> np.ndarray:
    """`cov` of theta plus each nuisance's covariance propagated into theta.

    theta = H^-1 sum_p A_p^T w_p S_p^-1 (meas_p - c_p), linear in each pair's measurement, whose
    derivative by a nuisance parameter is the pair's Jacobian column: D = d theta / d parameters.
    gain[p] = w_p H^-1 A_p^T S_p^-1 [G, 2], A_p selecting the pair's free unknowns."""
    free_slot = d.slot >= 0
    safe = np.where(free_slot, d.slot, 0)
    cols = np.where(free_slot[:, None, :], Hinv[:, safe].transpose(1, 0, 2), 0.0)  # [P, G, 2]
    gain = w[:, None, None] * np.einsum("pai,pik->pak", cols, d.info)
    for nu in nuisances:
        D = np.zeros((d.size, len(nu.index)))
        for k, J, idx in _pair_jacobians(d, nu):
            contrib = gain[k] @ J  # [G, columns]
            for col, row in enumerate(idx):
                D[:, row] += contrib[:, col]
        cov = cov + D @ nu.cov @ D.T
    return cov


def fit_focals(estimates: list[PairEstimate], group_of: dict[str, int], fixed: dict[int, float],
               nuisances: list[Nuisance] = (), iterations: int = 20, cauchy: float = 3.0,
               shrink: float = 0.0, misfit: bool = False) -> GroupFit:
    """Generalised least squares of log f over the usable pairs, one unknown per free group.

    Each usable pair p between groups a and b measures (log f_a, log f_b) = (l1, l2) with the
    bootstrap covariance S_p; we minimise sum_p w_p r_p^T S_p^-1 r_p, r_p = (theta_a - l1, theta_b - l2),
    with Cauchy weights w_p on the Mahalanobis distance (IRLS). Groups in `fixed` (user priors,
    log f known) enter as constants. Groups reached by no usable pair are left out of the result.

    The weights come from the bootstrap (match noise) only. With `misfit`, the sigma also counts a
    variance common to all pairs that their disagreement beyond the bootstraps and the nuisances'
    own spread calls for (`_between_pair_variance`, through the sandwich `_sandwich`). Each nuisance
    (principal points, distortion) is propagated through the same linear solution and added to the reported sigma:
    an error of one image's principal point moves all of its pairs together, which the fit must
    not count as independent evidence.
    """
    use = [e for e in estimates if e.usable]
    free = sorted({group_of[n] for e in use for n in (e.name1, e.name2)} - set(fixed))
    index = {g: i for i, g in enumerate(free)}
    if not use or not free:
        return GroupFit({}, {}, 0.0, 0, np.zeros(len(use)))
    d = _design(use, group_of, fixed, index, shrink)
    theta, w, d2 = _irls(d, iterations, cauchy)
    H, _ = d.normal_equations(w)
    dof = max(2 * len(use) - d.size, 1)
    chi2 = float(np.sum(w * d2))
    Hinv = np.linalg.pinv(H)
    if misfit:
        tau2 = _between_pair_variance(d.predicted(theta) - d.meas,
                                      np.linalg.inv(d.info) + _nuisance_pair_cov(d, nuisances), d.size)
        cov_theta = _sandwich(d, w, Hinv, tau2)
    else:
        tau2 = 0.0
        cov_theta = Hinv * max(1.0, chi2 / dof)  # scatter beyond the bootstraps widens it
    sig_noise = np.sqrt(np.maximum(np.diag(cov_theta), 0.0))
    if nuisances:
        cov_theta = _with_nuisances(cov_theta, d, Hinv, w, nuisances)
    sig = np.sqrt(np.maximum(np.diag(cov_theta), 0.0))
    return GroupFit({g: float(np.exp(theta[i])) for g, i in index.items()},
                    {g: float(sig[i]) for g, i in index.items()}, chi2, dof, w,
                    {g: float(sig_noise[i]) for g, i in index.items()}, float(np.sqrt(tau2)))

