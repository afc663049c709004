"""A pair's radial distortion: one kappa per image, jointly with the pair's F, from its verified matches.

numpy only (OpenCV only through `colmap_hartley.solver.fundamental` for a robust initial F when the
caller passes none: the pipeline has one per pair already). `estimate_pair`: a coarse sampling of one
shared distortion value (each candidate: undistort the matches, fit F by iteratively reweighted least
squares, score by a robust cost, `lens_residual`) finds the basin; a joint Levenberg-Marquardt fit of
(F, kappa1, kappa2) on all matches then polishes it and gives the 2 x 2 covariance of the two kappas
(from the curvature; optionally widened by a spatial block bootstrap, for few-image inputs). A pair
whose kappas are loose is "unidentified", never used. Units as in `radial`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from colmap_hartley.calibrate.distortion_options import DistortionOptions
from colmap_hartley.calibrate.lens_residual import NormalisedPair, band_sigma, cauchy_cost, fit_F_irls
from colmap_hartley.calibrate.radial import KAPPA_FOLD, undistort_with_jacobian
from colmap_hartley.solver import geometry
from colmap_hartley.statuses import describe

__all__ = ["DistortionStatus", "PairDistortion", "estimate_pair"]


class DistortionStatus(StrEnum):
    """What a pair (or an image's pooled estimate) says about its radial distortion."""

    OK = "ok"
    TOO_FEW = "too few matches"
    NO_START = "no initial F"
    UNIDENTIFIED = "unidentified"  # flat cost, optimum at the end of the range, or too uncertain


@dataclass
class PairDistortion:
    """A pair's radial distortion. kappa: [2] (image 1, image 2); cov: [2, 2]; F: [3, 3] of the undistorted
    pixels (x2u^T F x1u = 0), unit norm; status "ok" or why not (then kappa is still the best fit, for
    the report, but must not be used)."""

    name1: str
    name2: str
    status: DistortionStatus
    kappa: np.ndarray
    cov: np.ndarray
    F: np.ndarray | None
    num_matches: int
    num_inliers: int = 0
    sigma_px: float = np.nan
    cost_gain: float = np.nan  # robust cost at kappa = 0 minus at the optimum, in noise units (~ chi2 / 2)
    grid: np.ndarray | None = field(default=None, repr=False)
    grid_cost: np.ndarray | None = field(default=None, repr=False)
    inliers: np.ndarray | None = field(default=None, repr=False)
    detail: str = ""

    @property
    def usable(self) -> bool:
        return self.status is DistortionStatus.OK

    @property
    def status_text(self) -> str:
        return describe(self.status, self.detail)

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))

    @classmethod
    def failed(cls, name1: str, name2: str, status: DistortionStatus, num_matches: int, detail: str
               ) -> PairDistortion:
        """A pair without an estimate (kappa and cov NaN)."""
        return cls(name1, name2, status, np.full(2, np.nan), np.full((2, 2), np.nan), None, num_matches,
                   detail=detail)


# ------------------------------------------------------------------- joint Levenberg-Marquardt fit


class _JointModel:
    """(F, kappa1, kappa2) -> residuals, F = U0 R(a) diag(1, s, 0) (V0 R(b))^T: 7 + 2 parameters
    (or 7 + 1 with one kappa shared by both images)."""

    def __init__(self, P: NormalisedPair, F0: np.ndarray, shared: bool):
        U, S, Vt = np.linalg.svd(F0)
        if np.linalg.det(U) < 0:
            U = -U
        if np.linalg.det(Vt) < 0:
            Vt = -Vt
        self.U0, self.V0, self.s0 = U, Vt.T, S[1] / S[0]
        self.P, self.shared = P, shared

    def F(self, p: np.ndarray) -> np.ndarray:
        U = self.U0 @ geometry.rotation(p[0:3])
        V = self.V0 @ geometry.rotation(p[3:6])
        return (U * np.array([1.0, p[6], 0.0])) @ V.T

    def kappas(self, p: np.ndarray) -> tuple[float, float]:
        return (float(p[7]), float(p[7])) if self.shared else (float(p[7]), float(p[8]))

    def start(self, kappa: float) -> np.ndarray:
        """The parameters of F0 itself with every kappa at `kappa`."""
        return np.concatenate([np.zeros(6), [self.s0], [kappa] if self.shared else [kappa, kappa]])

    def residuals(self, p: np.ndarray, und=None) -> np.ndarray:
        return self.P.residuals(self.F(p), und if und is not None else self.P.undistorted(*self.kappas(p)))

    def jacobian(self, p: np.ndarray, r0: np.ndarray, und) -> np.ndarray:
        """Forward differences. The F columns reuse the undistortion; a kappa column re-undistorts only
        the image(s) whose kappa it moves."""
        J = np.empty((len(r0), len(p)))
        F = self.F(p)
        h = 1e-6
        for k in range(len(p)):
            q = p.copy()
            q[k] += h
            if k < 7:
                r = self.P.residuals(self.F(q), und)
            elif self.shared:
                r = self.P.residuals(F, self.P.undistorted(q[7], q[7]))
            elif k == 7:
                r = self.P.residuals(F, (*undistort_with_jacobian(self.P.y1, q[7]), und[2], und[3]))
            else:
                r = self.P.residuals(F, (und[0], und[1], *undistort_with_jacobian(self.P.y2, q[8])))
            J[:, k] = (r - r0) / h
        return J


def _normal_equations(model: _JointModel, p: np.ndarray, r: np.ndarray, und, scale: float):
    """J^T W J and J^T W r at p, W the Cauchy (IRLS) weights; a residual without value has no weight."""
    fin = np.isfinite(r)
    rr = np.where(fin, r, 0.0)
    w = np.where(fin, 1.0 / (1.0 + (rr / scale) ** 2), 0.0)
    J = model.jacobian(p, r, und)
    J = np.where(np.isfinite(J), J, 0.0) * fin[:, None]
    return (J * w[:, None]).T @ J, (J * w[:, None]).T @ rr


def _lm(model: _JointModel, p0: np.ndarray, scale: float, lo: float, hi: float, *, cauchy: float, tol: float,
        max_iter: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on the Cauchy cost (IRLS weights in the normal equations), kappas kept in
    [lo, hi]. Returns parameters, residuals and the weighted normal matrix J^T W J at the solution."""
    p = p0.copy()
    sigma2 = (scale / cauchy) ** 2
    und = model.P.undistorted(*model.kappas(p))
    r = model.residuals(p, und)
    cost = cauchy_cost(r, scale)
    lam = 1e-3
    it = 0
    done = False
    while it < max_iter:
        it += 1
        H, g = _normal_equations(model, p, r, und, scale)
        improved = False
        for _ in range(10):
            A = H + lam * np.diag(np.maximum(np.diag(H), 1e-12))
            try:
                step = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            q = p + step
            q[7:] = np.clip(q[7:], lo, hi)
            und_q = model.P.undistorted(*model.kappas(q))
            rq = model.residuals(q, und_q)
            cq = cauchy_cost(rq, scale)
            if cq < cost:
                # converged when the cost fell by less than `tol` in units of sigma^2 (chi-square / 2)
                # or the step is below round-off of the parameters
                done = cost - cq < tol * sigma2 or np.max(np.abs(step)) < 1e-9
                p, r, und, cost = q, rq, und_q, cq
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or done:
            break
    return p, r, _normal_equations(model, p, r, und, scale)[0]


# ------------------------------------------------------------------------------------ per pair


def _kappa_bounds(o: DistortionOptions) -> tuple[float, float]:
    """The searched kappa range, its barrel end kept short of the fold."""
    lo, hi = o.kappa_range
    return max(lo, KAPPA_FOLD * 0.95), hi


def _noise_sigma(r: np.ndarray, o: DistortionOptions) -> float:
    """The match noise (px) of residuals `r`, within the options' bounds."""
    return float(np.clip(band_sigma(r, o.band_px), *o.sigma_bounds_px))


def _subset(n: int, m: int, seed: int) -> np.ndarray:
    if n <= m:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, m, replace=False))


def _initial_F(P: NormalisedPair, x1: np.ndarray, x2: np.ndarray, F_init: np.ndarray | None,
               o: DistortionOptions, seed: int) -> tuple[np.ndarray | None, str]:
    """A robust start: F of the observed pixels (the pipeline's MAGSAC F, or computed here) in normalised
    coordinates, unit norm; or None and why not."""
    if F_init is None:
        from colmap_hartley.solver import fundamental  # OpenCV's MAGSAC; only when no F is given

        est = fundamental.estimate_fundamental(x1, x2, fundamental.FundamentalOptions(
            max_error=o.init_max_error), seed=seed, refine=False)
        if not est.ok:
            return None, f"({est.status})"
        F_init = est.F
    F0 = P.F_normalised(np.asarray(F_init, float))
    F0 /= np.linalg.norm(F0)
    return F0, ""


@dataclass
class _Sampling:
    """The sampling of one shared kappa: the grid, its costs (noise units), the best kappa and its F."""

    grid: np.ndarray
    costs: np.ndarray
    kappa: float
    F: np.ndarray
    sigma: float  # the match noise (px) the candidates were scored at


def _sample(P: NormalisedPair, F0: np.ndarray, o: DistortionOptions, seed: int) -> _Sampling:
    """kappa1 = kappa2 = k on a grid over the range: for each k the matches (a subset drawn with `seed`)
    are undistorted, F fitted by IRLS and scored by the robust cost of the distorted-frame Sampson
    distances."""
    lo, hi = _kappa_bounds(o)
    Q = P.subset(_subset(P.n, o.grid_max_matches, seed))
    sig = _noise_sigma(Q.residuals(F0, Q.undistorted(0.0, 0.0)), o)
    F0, r0 = fit_F_irls(Q, Q.undistorted(0.0, 0.0), o.cauchy * sig, F0, o.grid_irls_iterations)
    sig = _noise_sigma(r0, o)
    grid = np.arange(lo, hi + 1e-9, o.grid_step)
    if not np.any(np.isclose(grid, 0.0)):
        grid = np.sort(np.append(grid, 0.0))
    costs = np.empty(len(grid))
    # sweep from 0 outwards so that each candidate starts from its neighbour's F
    starts: dict[int, np.ndarray] = {}
    for j in np.argsort(np.abs(grid)):
        nb = j + 1 if grid[j] < 0 else j - 1
        Fj, rj = fit_F_irls(Q, Q.undistorted(grid[j], grid[j]), o.cauchy * sig, starts.get(nb, F0),
                            o.grid_irls_iterations)
        starts[j] = Fj
        costs[j] = cauchy_cost(rj, o.cauchy * sig) / sig**2
    j = int(np.argmin(costs))
    return _Sampling(grid, costs, float(grid[j]), starts[j], sig)


@dataclass
class _JointFit:
    """The joint fit of (F, kappas) on all matches: its model, parameters, residuals, normal matrix and noise."""

    model: _JointModel
    p: np.ndarray
    r: np.ndarray
    H: np.ndarray
    sigma: float

    def F(self) -> np.ndarray:
        F = self.model.F(self.p)
        return F / np.linalg.norm(F)


def _joint_fit(P: NormalisedPair, s: _Sampling, o: DistortionOptions, shared: bool) -> _JointFit:
    """Levenberg-Marquardt on all matches over (F, kappa1, kappa2) from the sampling's best, Cauchy
    loss at `o.cauchy` sigmas: a loose fit at the sampling's noise level, the noise re-measured, then
    the fit to convergence."""
    lo, hi = _kappa_bounds(o)
    F, r = fit_F_irls(P, P.undistorted(s.kappa, s.kappa), o.cauchy * s.sigma, s.F, o.grid_irls_iterations)
    sig = _noise_sigma(r, o)
    model = _JointModel(P, F, shared)
    p, r, H = _lm(model, model.start(s.kappa), o.cauchy * sig, lo, hi, cauchy=o.cauchy, tol=0.1)
    sig = _noise_sigma(r, o)
    p, r, H = _lm(model, p, o.cauchy * sig, lo, hi, cauchy=o.cauchy, tol=o.lm_tolerance)
    return _JointFit(model, p, r, H, sig)


def _block_bootstrap_factor(P: NormalisedPair, fit: _JointFit, o: DistortionOptions, cov: np.ndarray,
                            seed: int) -> float:
    """Variance factor (>= 1) that brings the curvature covariance `cov` to the spread of kappa over a
    spatial block bootstrap (cells of image 1 resampled with replacement, the joint fit repeated from
    the estimate). The curvature's correlation structure is kept; only its size is taken from the
    bootstrap (20 resamples do not measure a 2 x 2 correlation well)."""
    lo, hi = _kappa_bounds(o)
    shared, sig, p = fit.model.shared, fit.sigma, fit.p
    rng = np.random.default_rng(seed + 7)
    g = o.block_grid
    u = np.clip(((P.y1 * P.s1 + P.c1) / (2 * P.c1) * g).astype(int), 0, g - 1)
    cell = u[:, 0] * g + u[:, 1]
    cells = [np.flatnonzero(cell == c) for c in range(g * g)]
    cells = [c for c in cells if len(c)]
    if len(cells) < 4:
        return 1.0
    F0 = fit.model.F(p)
    draws = []
    for _ in range(o.block_bootstrap):
        idx = np.concatenate([cells[i] for i in rng.integers(0, len(cells), len(cells))])
        if len(idx) < max(o.min_inliers, 8):
            continue
        m = _JointModel(P.subset(idx), F0 / np.linalg.norm(F0), shared)
        q0 = np.concatenate([np.zeros(6), [m.s0], p[7:]])
        q, _, _ = _lm(m, q0, o.cauchy * sig, lo, hi, cauchy=o.cauchy, tol=o.lm_tolerance)
        draws.append(m.kappas(q))
    if len(draws) < max(5, o.block_bootstrap // 2):
        return 1.0
    sb = np.array(draws).std(axis=0, ddof=1)
    sc = np.sqrt(np.diag(cov))
    ratio = sb[:1] / sc[:1] if shared else sb / sc
    return float(max(1.0, np.max(ratio)) ** 2)


def _kappa_covariance(P: NormalisedPair, fit: _JointFit, o: DistortionOptions, seed: int) -> np.ndarray:
    """cov = sigma^2 (J^T W J)^-1, the kappa block (the F parameters marginalised), widened by the block
    bootstrap when it is on."""
    try:
        cov_full = np.linalg.inv(fit.H) * fit.sigma**2
    except np.linalg.LinAlgError:
        cov_full = np.linalg.pinv(fit.H) * fit.sigma**2
    cov = np.full((2, 2), cov_full[7, 7]) if fit.model.shared else cov_full[7:9, 7:9]
    cov = 0.5 * (cov + cov.T)
    if o.block_bootstrap > 0 and np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0):
        cov = cov * _block_bootstrap_factor(P, fit, o, cov, seed)
    return cov


def _cost_gain(P: NormalisedPair, fit: _JointFit, o: DistortionOptions) -> float:
    """Robust cost at kappa = 0 against the optimum (noise units): how much the data ask for distortion."""
    scale = o.cauchy * fit.sigma
    _, r_zero = fit_F_irls(P, P.undistorted(0.0, 0.0), scale, fit.F(), o.grid_irls_iterations)
    return (cauchy_cost(r_zero, scale) - cauchy_cost(fit.r, scale)) / fit.sigma**2


def _verdict(k: np.ndarray, cov: np.ndarray, o: DistortionOptions, shared: bool) -> tuple[DistortionStatus, str]:
    """The pair's status: OK when both kappa sigmas are below `max_pair_sigma` and the optimum lies inside
    the range, else UNIDENTIFIED and why."""
    lo, hi = _kappa_bounds(o)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    at_bound = np.any(np.isclose(k, lo, atol=1e-4)) or np.any(np.isclose(k, hi, atol=1e-4))
    if not np.all(np.isfinite(cov)) or (np.any(np.linalg.eigvalsh(cov) <= 0) if not shared else cov[0, 0] <= 0):
        return DistortionStatus.UNIDENTIFIED, "flat cost (no curvature in kappa)"
    if at_bound:
        return DistortionStatus.UNIDENTIFIED, (
            f"optimum at the end of the range [{lo:.3g}, {hi:.3g}] (a lens beyond what one radial parameter "
            "models over the whole image, or no curvature at all)")
    if sd.max() > o.max_pair_sigma:
        return DistortionStatus.UNIDENTIFIED, (
            f"kappa uncertain by {sd.max():.3f} (> {o.max_pair_sigma:g}; narrow view or few matches: distortion "
            "and F trade off)")
    return DistortionStatus.OK, ""


def estimate_pair(x1: np.ndarray, x2: np.ndarray, size1: tuple[int, int], size2: tuple[int, int],
                  options: DistortionOptions | None = None, name1: str = "1", name2: str = "2",
                  shared: bool = False, F_init: np.ndarray | None = None, seed: int = 0) -> PairDistortion:
    """One radial parameter per image (or one shared, `shared=True`) and F of a pair of images from its
    verified matches x1, x2 [n, 2] (observed pixels, COLMAP convention, any outlier fraction the robust
    loss tolerates: these are matches that passed COLMAP's verification).

    1. Sampling (`_sample`): one shared kappa on a grid; the best candidate is the start.
    2. Joint fit (`_joint_fit`): Levenberg-Marquardt on all matches over (F, kappa1, kappa2).
    3. Uncertainty (`_kappa_covariance`): the kappa block of sigma^2 (J^T W J)^-1.
    Status "ok" when both kappa sigmas are below `max_pair_sigma` and the optimum lies inside the range;
    otherwise "unidentified: ..." (a narrow view, few matches: distortion and F trade off). `seed`
    draws the sampling's subset (and the bootstrap).
    """
    o = options or DistortionOptions()
    x1, x2 = np.asarray(x1, float), np.asarray(x2, float)
    n = len(x1)
    fin = np.isfinite(x1).all(1) & np.isfinite(x2).all(1)
    if fin.sum() < max(o.min_inliers, 8):
        return PairDistortion.failed(name1, name2, DistortionStatus.TOO_FEW, n,
                                     f"({int(fin.sum())} < {o.min_inliers})")
    P = NormalisedPair(x1[fin], x2[fin], size1, size2)
    F0, why = _initial_F(P, x1[fin], x2[fin], F_init, o, seed)
    if F0 is None:
        return PairDistortion.failed(name1, name2, DistortionStatus.NO_START, n, why)
    sampling = _sample(P, F0, o, seed)
    fit = _joint_fit(P, sampling, o, shared)
    k = np.array(fit.model.kappas(fit.p))
    cov = _kappa_covariance(P, fit, o, seed)
    gain = _cost_gain(P, fit, o)
    inl = np.zeros(n, bool)
    inl[np.flatnonzero(fin)] = np.abs(fit.r) < o.cauchy * fit.sigma
    status, detail = _verdict(k, cov, o, shared)
    return PairDistortion(name1, name2, status, k, cov, P.F_pixels(fit.F()), n, int(inl.sum()), fit.sigma,
                          float(gain), sampling.grid, sampling.costs - sampling.costs.min(), inl, detail)
