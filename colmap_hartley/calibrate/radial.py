"""Radial distortion (COLMAP's SIMPLE_RADIAL k1) from image pairs, before Hartley's focal solver.

numpy only (no pycolmap; OpenCV only through `colmap_hartley.solver.fundamental` for a robust initial F when
the caller passes none: the pipeline has one per pair already). The steps, each a function:

1. `estimate_pair`: one radial parameter per image of a pair, jointly with the pair's F, from its
   verified matches. A coarse sampling of one shared distortion value (each candidate: undistort the
   matches, fit F by iteratively reweighted least squares, score by a robust cost) finds the basin;
   a joint Levenberg-Marquardt fit of (F, kappa1, kappa2) on all matches then polishes it and gives
   the 2 x 2 covariance of the two kappas (from the curvature; optionally widened by a spatial block
   bootstrap, for few-image inputs). A pair whose kappas are loose is "unidentified", never used.
2. `pool` / `pool_images`: one kappa per image (or per camera group) from all its pairs: a generalised
   least squares over the pairs' 2-D measurements with their covariances, Cauchy-reweighted, with a
   weak zero-mean prior (real lenses), a sigma per image and the joint covariance (the pooled kappas
   are strongly correlated: anything propagated from them needs it).
3. `undistort_pixels`, `kappa_to_k1`: undistort matches for Hartley's solver; the COLMAP k1 once
   the focal length is known.

The lens model and its parametrisation
--------------------------------------
COLMAP's SIMPLE_RADIAL: x_d = x_u (1 + k1 |x_u|^2) with x_u = (X/Z, Y/Z) (focal-normalised), pixel
= f x_d + c. Before f is known we work in coordinates normalised by a fixed reference scale s per
image, y = (pixel - c) / s with s = half the image diagonal and c the image centre (the principal
point the pipeline assumes, and the centre of distortion). The same polynomial,
y_d = y_u (1 + kappa |y_u|^2), is exactly COLMAP's with

    kappa = k1 (s / f)^2,   k1 = kappa (f / s)^2.

kappa is the relative radial displacement at the image corner (|y| = 1): kappa = -0.05 moves a
corner 5 % (46 px on a 1536 x 1024 image) towards the centre. The undistorted pixels c + s y_u form a
pinhole image with the same f and c, which is what Hartley's solver needs. For kappa below
-4/27 the polynomial folds back before the corner; the search range stops at -0.14.

The residual, and why it is comparable across candidates
--------------------------------------------------------
Each match is scored by its Sampson distance to the epipolar geometry measured in the DISTORTED
(observed) pixels: the epipolar residual e = u2^T F u1 of the undistorted points, divided by the norm
of its gradient with respect to the observed pixel coordinates (chain rule through the inverse
Jacobian of the distortion). Every candidate is scored on the same matches, in the same units, with
the same robust loss (Cauchy at 2.385 sigma, sigma the match noise from the MAD): the costs of two
candidates are two values of one (robust) negative log-likelihood, and the curvature at its minimum
is the information on kappa.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from colmap_hartley.calibrate import pair_blocks
from colmap_hartley.solver import geometry
from colmap_hartley.statuses import describe
from colmap_hartley.validation import OptionError, check_fields

logger = logging.getLogger(__name__)

__all__ = [
    "DistortionOptions",
    "DistortionStatus",
    "PairDistortion",
    "ImageDistortion",
    "reference_frame",
    "distort",
    "undistort",
    "distort_pixels",
    "undistort_pixels",
    "kappa_to_k1",
    "k1_to_kappa",
    "estimate_pair",
    "pool_images",
    "pool",
    "PooledDistortion",
    "sampson_distorted",
]

#: Below this kappa the polynomial x (1 + kappa x^2) has its turning point inside the image (|y| <= 1).
KAPPA_FOLD = -4.0 / 27.0


# ------------------------------------------------------------------------------------ the lens model


class DistortionStatus(StrEnum):
    """What a pair (or an image's pooled estimate) says about its radial distortion."""

    OK = "ok"
    TOO_FEW = "too few matches"
    NO_START = "no initial F"
    UNIDENTIFIED = "unidentified"  # flat cost, optimum at the end of the range, or too uncertain


def reference_frame(width: int, height: int) -> tuple[np.ndarray, float]:
    """Centre of distortion (the image centre, COLMAP's pixel convention) and reference scale s (half
    the image diagonal) of an image of `width` x `height` pixels."""
    return np.array([width / 2.0, height / 2.0]), 0.5 * float(np.hypot(width, height))


def distort(y: np.ndarray, kappa: float) -> np.ndarray:
    """y_d = y_u (1 + kappa |y_u|^2) on normalised coordinates [n, 2]."""
    y = np.asarray(y, float)
    r2 = np.einsum("ni,ni->n", y, y)
    return y * (1.0 + kappa * r2)[:, None]


def _undistort_radius(rd: np.ndarray, kappa: float, iters: int = 10) -> np.ndarray:
    """r >= 0 with r + kappa r^3 = rd on the branch through 0, by Newton from r = rd.

    For kappa < 0 the cubic is concave on r > 0, so Newton from r = rd (below the root) increases
    monotonically to it; for kappa > 0 it is convex and Newton decreases monotonically. Radii beyond the
    fold (kappa < 0: rd >= 2 / (3 sqrt(-3 kappa))) have no undistorted position: NaN.
    """
    r = np.array(rd, dtype=float, copy=True)
    if kappa == 0.0:
        return r
    beyond = ~(rd < (2.0 / 3.0) / np.sqrt(-3.0 * kappa)) if kappa < 0 else ~np.isfinite(rd)
    rd_in = rd[~beyond]
    ri = rd_in.copy()
    for _ in range(iters):
        g = ri + kappa * ri**3 - rd_in
        dg = 1.0 + 3.0 * kappa * ri * ri
        ri = ri - g / np.where(dg > 1e-12, dg, 1e-12)
        if not np.max(np.abs(g), initial=0.0) > 1e-13:  # converged (quadratically)
            break
    r[~beyond] = ri
    r[beyond] = np.nan
    return r


def undistort(y: np.ndarray, kappa: float) -> np.ndarray:
    """Inverse of `distort`: normalised distorted coordinates [n, 2] -> undistorted (NaN rows beyond
    the fold of a strong barrel model)."""
    y = np.asarray(y, float)
    rd = np.hypot(y[:, 0], y[:, 1])
    ru = _undistort_radius(rd, kappa)
    with np.errstate(invalid="ignore", divide="ignore"):
        fac = np.where(rd > 0, ru / np.where(rd > 0, rd, 1.0), 1.0)
    return y * fac[:, None]


def distort_pixels(x: np.ndarray, size: tuple[int, int], kappa: float) -> np.ndarray:
    """Pixels of a pinhole image -> pixels through the lens kappa (reference frame of `size`)."""
    c, s = reference_frame(*size)
    return c + s * distort((np.asarray(x, float) - c) / s, kappa)


def undistort_pixels(x: np.ndarray, size: tuple[int, int], kappa: float) -> np.ndarray:
    """Observed pixels -> pixels of the pinhole image with the same focal length and principal point."""
    c, s = reference_frame(*size)
    return c + s * undistort((np.asarray(x, float) - c) / s, kappa)


def kappa_to_k1(kappa: float, focal: float, size: tuple[int, int]) -> float:
    """COLMAP's SIMPLE_RADIAL k1 of a lens kappa (reference frame of `size`) at focal length `focal`."""
    return float(kappa) * (float(focal) / reference_frame(*size)[1]) ** 2


def k1_to_kappa(k1: float, focal: float, size: tuple[int, int]) -> float:
    return float(k1) * (reference_frame(*size)[1] / float(focal)) ** 2


def _undistort_with_jacobian(y: np.ndarray, kappa: float):
    """Undistorted points u [n, 2] and (dy_d/du)^-1 [n, 2, 2] (symmetric: a I + b u u^T inverted)."""
    u = undistort(y, kappa)
    r2 = np.einsum("ni,ni->n", u, u)
    a = 1.0 + kappa * r2
    b = 2.0 * kappa
    with np.errstate(invalid="ignore", divide="ignore"):
        c = b / (a * (a + b * r2))
        Dinv = np.eye(2)[None] / a[:, None, None] - c[:, None, None] * (u[:, :, None] * u[:, None, :])
    return u, Dinv


# ------------------------------------------------------------------------------------ the residual


class _Pair:
    """A pair's matches in normalised coordinates and the residual of (F, kappa1, kappa2)."""

    def __init__(self, x1, x2, size1, size2):
        self.c1, self.s1 = reference_frame(*size1)
        self.c2, self.s2 = reference_frame(*size2)
        self.y1 = (np.asarray(x1, float) - self.c1) / self.s1
        self.y2 = (np.asarray(x2, float) - self.c2) / self.s2
        self.n = len(self.y1)

    def subset(self, idx: np.ndarray) -> _Pair:
        out = object.__new__(_Pair)
        out.c1, out.s1, out.c2, out.s2 = self.c1, self.s1, self.c2, self.s2
        out.y1, out.y2, out.n = self.y1[idx], self.y2[idx], len(idx)
        return out

    def undistorted(self, k1: float, k2: float):
        return (*_undistort_with_jacobian(self.y1, k1), *_undistort_with_jacobian(self.y2, k2))

    def residuals(self, F: np.ndarray, und) -> np.ndarray:
        """Sampson distances in distorted pixels [n] (NaN where a point has no undistorted position)."""
        u1, D1, u2, D2 = und
        Fh1 = u1 @ F[:, :2].T + F[:, 2]  # F [u1; 1]
        Fth2 = u2 @ F[:2, :] + F[2, :]  # F^T [u2; 1]
        e = np.einsum("ni,ni->n", u2, Fh1[:, :2]) + Fh1[:, 2]
        g1 = np.einsum("nij,nj->ni", D1, Fth2[:, :2]) / self.s1
        g2 = np.einsum("nij,nj->ni", D2, Fh1[:, :2]) / self.s2
        G2 = np.einsum("ni,ni->n", g1, g1) + np.einsum("ni,ni->n", g2, g2)
        with np.errstate(invalid="ignore", divide="ignore"):
            return e / np.sqrt(G2)

    def F_pixels(self, F: np.ndarray) -> np.ndarray:
        """F of normalised undistorted coordinates -> F of undistorted pixels (x2^T F x1 = 0)."""
        T1 = np.array([[1 / self.s1, 0, -self.c1[0] / self.s1], [0, 1 / self.s1, -self.c1[1] / self.s1], [0, 0, 1]])
        T2 = np.array([[1 / self.s2, 0, -self.c2[0] / self.s2], [0, 1 / self.s2, -self.c2[1] / self.s2], [0, 0, 1]])
        Fp = T2.T @ F @ T1
        return Fp / np.linalg.norm(Fp)


def sampson_distorted(F_pixels: np.ndarray, x1, x2, size1, size2, kappa1: float, kappa2: float) -> np.ndarray:
    """Sampson distances (distorted pixels) of observed matches x1, x2 to an F of the undistorted
    pixels (x2u^T F x1u = 0) under lenses kappa1, kappa2."""
    P = _Pair(x1, x2, size1, size2)
    T1 = np.array([[P.s1, 0, P.c1[0]], [0, P.s1, P.c1[1]], [0, 0, 1.0]])
    T2 = np.array([[P.s2, 0, P.c2[0]], [0, P.s2, P.c2[1]], [0, 0, 1.0]])
    return P.residuals(T2.T @ F_pixels @ T1, P.undistorted(kappa1, kappa2))


def _cauchy_cost(r: np.ndarray, scale: float) -> float:
    """sum of scale^2 / 2 log(1 + (r / scale)^2); a point without undistorted position costs as a far
    outlier (100 scales)."""
    z2 = (r / scale) ** 2
    z2 = np.where(np.isfinite(z2), z2, 1e4)
    return float(0.5 * scale**2 * np.log1p(z2).sum())


def _fit_F_irls(P: _Pair, und, scale: float, F0: np.ndarray | None, iters: int) -> tuple[np.ndarray, np.ndarray]:
    """F (normalised coordinates, rank 2, unit norm) minimising the Cauchy cost of the distorted-frame
    Sampson distances at fixed undistortion, by reweighted linear least squares (Sampson weights 1/|grad|^2
    times the Cauchy weights, re-evaluated from the current F). Returns F and the final residuals."""
    u1, _, u2, _ = und
    ok = np.isfinite(u1).all(1) & np.isfinite(u2).all(1)
    u1 = np.where(ok[:, None], u1, 0.0)
    u2 = np.where(ok[:, None], u2, 0.0)
    A = geometry.epipolar_rows(u1, u2)
    F = F0
    w = ok.astype(float)
    for _ in range(iters):
        if F is not None:
            r = P.residuals(F, und)
            Fh1 = u1 @ F[:, :2].T + F[:, 2]
            e = np.einsum("ni,ni->n", u2, Fh1[:, :2]) + Fh1[:, 2]
            with np.errstate(invalid="ignore", divide="ignore"):
                g2 = (e / r) ** 2  # |grad|^2
                w = np.where(ok & np.isfinite(g2) & (g2 > 0), 1.0 / (1.0 + (r / scale) ** 2) / g2, 0.0)
            if not np.isfinite(w).all():
                w = np.where(np.isfinite(w), w, 0.0)
        M = (A * w[:, None]).T @ A
        F = geometry.unit(geometry.rank2(np.linalg.eigh(M)[1][:, 0].reshape(3, 3)))
    return F, P.residuals(F, und)


def _band_sigma(r: np.ndarray, band: float) -> float:
    """Noise sigma (px) from the residuals within `band` px: 1.4826 MAD, the band first narrowed to 3
    sigmas (two passes), so that matches far off the epipolar geometry do not inflate it."""
    r = np.abs(r[np.isfinite(r)])
    s = band / 3.0
    for _ in range(3):
        inb = r[r < max(3.0 * s, 1e-3)]
        if len(inb) < 8:
            return np.inf
        # the MAD of a Gaussian truncated at 3 sigma is within 0.3 % of the untruncated one
        s = geometry.robust_std(inb, centre=0.0)
    return s


def _mad_sigma(r: np.ndarray) -> float:
    """1.4826 MAD about 0 of the finite residuals (inf when none is)."""
    r = r[np.isfinite(r)]
    return geometry.robust_std(r, centre=0.0) if len(r) else np.inf


# ------------------------------------------------------------------- joint Levenberg-Marquardt fit


class _JointModel:
    """(F, kappa1, kappa2) -> residuals, F = U0 R(a) diag(1, s, 0) (V0 R(b))^T: 7 + 2 parameters
    (or 7 + 1 with one kappa shared by both images)."""

    def __init__(self, P: _Pair, F0: np.ndarray, shared: bool):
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
                r = self.P.residuals(F, (*_undistort_with_jacobian(self.P.y1, q[7]), und[2], und[3]))
            else:
                r = self.P.residuals(F, (und[0], und[1], *_undistort_with_jacobian(self.P.y2, q[8])))
            J[:, k] = (r - r0) / h
        return J


def _lm(model: _JointModel, p0: np.ndarray, scale: float, lo: float, hi: float, max_iter: int = 30,
        tol: float = 1e-3, cauchy: float = 2.385):
    """Levenberg-Marquardt on the Cauchy cost (IRLS weights in the normal equations), kappas kept in
    [lo, hi]. Returns parameters, residuals, weighted normal matrix J^T W J, cost, iterations."""
    p = p0.copy()
    sigma2 = (scale / cauchy) ** 2
    und = model.P.undistorted(*model.kappas(p))
    r = model.residuals(p, und)
    cost = _cauchy_cost(r, scale)
    lam = 1e-3
    it = 0
    done = False
    while it < max_iter:
        it += 1
        fin = np.isfinite(r)
        rr = np.where(fin, r, 0.0)
        w = np.where(fin, 1.0 / (1.0 + (rr / scale) ** 2), 0.0)
        J = model.jacobian(p, r, und)
        J = np.where(np.isfinite(J), J, 0.0) * fin[:, None]
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ rr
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
            cq = _cauchy_cost(rq, scale)
            if cq < cost:
                # converged when the cost fell by less than `tol` in units of sigma^2 (chi-square / 2:
                # 1e-3 is statistically nothing) or the step is below round-off of the parameters
                done = cost - cq < tol * sigma2 or np.max(np.abs(step)) < 1e-9
                p, r, und, cost = q, rq, und_q, cq
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or done:
            break
    # normal matrix at the solution
    fin = np.isfinite(r)
    rr = np.where(fin, r, 0.0)
    w = np.where(fin, 1.0 / (1.0 + (rr / scale) ** 2), 0.0)
    J = model.jacobian(p, r, und)
    J = np.where(np.isfinite(J), J, 0.0) * fin[:, None]
    H = (J * w[:, None]).T @ J
    return p, r, H, cost, it


# ------------------------------------------------------------------------------------ per pair


@dataclass(kw_only=True)
class DistortionOptions:
    """Whether and how radial distortion is estimated before the focal lengths, and how a pair's
    distortion is searched for and judged. kappa is in units of the half diagonal (relative radial
    displacement at the corner)."""

    # Estimate one radial parameter per image before Hartley's solver (for camera models with a
    # radial term: SIMPLE_RADIAL, RADIAL); off: F of the observed pixels, as a pinhole camera.
    enabled: bool = True
    # Each image's lens from its strongest pairs (most F inliers), this many (the union over the
    # images); 0: every pair. The lens is the costliest per-pair step (docs/measurements.md).
    max_pairs_per_image: int = 5
    # Images of one camera share one lens unless their kappas disagree: the shared kappa may raise
    # the pooling's robust chi-square by this much per merged image (the calibration's own test).
    share_lens_max_chi2: float = 4.0
    # Up to this many images there is no redundancy to measure a pair's scatter from: its kappa
    # covariance is widened by a spatial block bootstrap of this many resamples.
    few_images: int = 3
    few_images_bootstrap: int = 20
    # Central-difference step in kappa for the focal's sensitivity to the distortion.
    jacobian_step: float = 0.002
    # The sampled range of one shared kappa: strong barrel (-0.14: a corner moved 14 % inwards,
    # about the end of the polynomial's invertible range, -4/27) to strong pincushion.
    kappa_range: tuple[float, float] = (-0.14, 0.14)
    # The sampling step: half the width of the basin seen on real pairs (a sharp minimum is
    # +-0.02 wide for 30 matches already); the joint fit does the rest.
    grid_step: float = 0.02
    # Matches used for the sampling (a deterministic subset; the joint fit uses them all).
    grid_max_matches: int = 300
    # IRLS iterations per candidate F.
    grid_irls_iterations: int = 5
    # Threshold (px) of the initial robust F when none is given: COLMAP's verification threshold,
    # generous enough to keep matches that only a distortion model explains.
    init_max_error: float = 4.0
    # The noise sigma is measured on the residuals within this band (px; COLMAP's threshold).
    band_px: float = 4.0
    # Robust loss: Cauchy at this many noise sigmas (its 95 %-efficiency constant).
    cauchy: float = 2.385
    # The noise sigma (px) is the MAD of the residuals, kept within these bounds.
    sigma_bounds_px: tuple[float, float] = (0.05, 3.0)
    # A pair identifies its kappas when both have a standard deviation below this (a 1 % radial
    # displacement at the corner: ~9 px on 1536 x 1024) ...
    max_pair_sigma: float = 0.01
    min_inliers: int = 30
    # The joint fit stops when its cost falls by less than this in units of sigma^2 (chi-square / 2):
    # the remaining move of kappa is then a small fraction of its own sigma.
    lm_tolerance: float = 0.01
    # Spatial block bootstrap of a pair's kappa covariance (0: off): the matches of image 1 in a
    # block_grid x block_grid grid of cells, cells resampled with replacement, the joint fit repeated from
    # the estimate. The curvature of the cost sees only independent match noise; real images also have
    # errors that are correlated over regions (the distortion centre not at the image centre, feature
    # bias): on the lens sets the curvature's sigmas were 1.3-3.8x too small (z rms), the block
    # bootstrap's about right. Costs ~ block_bootstrap joint fits per pair: meant for few-image inputs,
    # where the pooling has no redundancy to measure the scatter from (`calibrate_with_distortion`
    # switches it on for up to 3 images).
    block_bootstrap: int = 0
    block_grid: int = 4
    # Prior on every image's kappa: N(0, prior_sigma^2). Real lenses stay within a few percent of
    # radial displacement at the corner; the prior only matters where no pair determines kappa.
    prior_sigma: float = 0.05
    # An image's kappa is "identified" when its posterior sigma is below this fraction of the prior's.
    identified_fraction: float = 0.2
    # ... and used only when it is this many of its sigmas away from 0: a lens the data do not ask
    # for would only add its noise to the focal (two images of a zoom: kappa 0.0026 +- 0.0022 moved
    # the focal by 4 %); its uncertainty still widens the focal sigma.
    min_z: float = 3.0
    # Cauchy constant of the pooling (on the Mahalanobis distance of a pair's 2-D measurement).
    pool_cauchy: float = 3.0

    def __post_init__(self):
        check_fields(self, positive=("share_lens_max_chi2", "jacobian_step", "grid_step", "grid_max_matches",
                                     "grid_irls_iterations", "init_max_error", "band_px", "cauchy", "max_pair_sigma",
                                     "min_inliers", "lm_tolerance", "block_grid", "prior_sigma", "pool_cauchy"),
                     non_negative=("block_bootstrap", "few_images", "few_images_bootstrap", "min_z",
                                   "max_pairs_per_image"),
                     fractions=("identified_fraction",))
        lo, hi = self.kappa_range
        if not lo < 0 < hi:
            raise OptionError(f"kappa_range: expected min < 0 < max, got {list(self.kappa_range)}")
        if not 0 < self.sigma_bounds_px[0] < self.sigma_bounds_px[1]:
            raise OptionError(f"sigma_bounds_px: expected 0 < min < max, got {list(self.sigma_bounds_px)}")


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


def _block_bootstrap_factor(P: _Pair, model: _JointModel, p: np.ndarray, o: DistortionOptions, lo: float, hi: float,
                            sig: float, shared: bool, cov: np.ndarray, seed: int) -> float:
    """Variance factor (>= 1) that brings the curvature covariance `cov` to the spread of kappa over a
    spatial block bootstrap (cells of image 1 resampled with replacement, the joint fit repeated from
    the estimate). The curvature's correlation structure is kept; only its size is taken from the
    bootstrap (20 resamples do not measure a 2 x 2 correlation well)."""
    rng = np.random.default_rng(seed + 7)
    g = o.block_grid
    u = np.clip(((P.y1 * P.s1 + P.c1) / (2 * P.c1) * g).astype(int), 0, g - 1)
    cell = u[:, 0] * g + u[:, 1]
    cells = [np.flatnonzero(cell == c) for c in range(g * g)]
    cells = [c for c in cells if len(c)]
    if len(cells) < 4:
        return 1.0
    F0 = model.F(p)
    draws = []
    for _ in range(o.block_bootstrap):
        idx = np.concatenate([cells[i] for i in rng.integers(0, len(cells), len(cells))])
        if len(idx) < max(o.min_inliers, 8):
            continue
        m = _JointModel(P.subset(idx), F0 / np.linalg.norm(F0), shared)
        q0 = np.concatenate([np.zeros(6), [m.s0], p[7:]])
        q, _, _, _, _ = _lm(m, q0, o.cauchy * sig, lo, hi, cauchy=o.cauchy, tol=o.lm_tolerance)
        draws.append(m.kappas(q))
    if len(draws) < max(5, o.block_bootstrap // 2):
        return 1.0
    sb = np.array(draws).std(axis=0, ddof=1)
    sc = np.sqrt(np.diag(cov))
    ratio = sb[:1] / sc[:1] if shared else sb / sc
    return float(max(1.0, np.max(ratio)) ** 2)


def _subset(n: int, m: int, seed: int) -> np.ndarray:
    if n <= m:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, m, replace=False))


def estimate_pair(x1: np.ndarray, x2: np.ndarray, size1: tuple[int, int], size2: tuple[int, int],
                  options: DistortionOptions | None = None, name1: str = "1", name2: str = "2",
                  shared: bool = False, F_init: np.ndarray | None = None, seed: int = 0) -> PairDistortion:
    """One radial parameter per image (or one shared, `shared=True`) and F of a pair of images from its
    verified matches x1, x2 [n, 2] (observed pixels, COLMAP convention, any outlier fraction the robust
    loss tolerates: these are matches that passed COLMAP's verification).

    1. Sampling: kappa1 = kappa2 = k on a grid over `kappa_range`; for each k the matches (a subset) are
       undistorted, F fitted by IRLS, and scored by the robust cost of the distorted-frame Sampson
       distances. The best candidate is the start.
    2. Joint fit: Levenberg-Marquardt on all matches over (F, kappa1, kappa2), Cauchy loss at 2.385 sigma,
       sigma re-estimated (MAD) at the start and refitted once when it moved.
    3. Uncertainty: cov = sigma^2 (J^T W J)^-1, the kappa block (the F parameters marginalised).
    Status "ok" when both kappa sigmas are below `max_pair_sigma` and the optimum lies inside the range;
    otherwise "unidentified: ..." (a narrow view, few matches: distortion and F trade off). `seed`
    draws the sampling's subset (and the bootstrap).
    """
    o = options or DistortionOptions()
    x1, x2 = np.asarray(x1, float), np.asarray(x2, float)
    n = len(x1)
    nan2 = np.full(2, np.nan)
    def fail(status: DistortionStatus, detail: str) -> PairDistortion:
        return PairDistortion(name1, name2, status, nan2.copy(), np.full((2, 2), np.nan), None, n, detail=detail)

    fin = np.isfinite(x1).all(1) & np.isfinite(x2).all(1)
    if fin.sum() < max(o.min_inliers, 8):
        return fail(DistortionStatus.TOO_FEW, f"({int(fin.sum())} < {o.min_inliers})")
    P = _Pair(x1[fin], x2[fin], size1, size2)
    lo_b, hi_b = o.kappa_range
    lo_b = max(lo_b, KAPPA_FOLD * 0.95)
    smin, smax = o.sigma_bounds_px

    # 0. a robust start: F of the observed pixels (the pipeline's MAGSAC F, or computed here)
    if F_init is None:
        from colmap_hartley.solver import fundamental  # OpenCV's MAGSAC; only when no F is given

        est = fundamental.estimate_fundamental(x1[fin], x2[fin], fundamental.FundamentalOptions(
            max_error=o.init_max_error), seed=seed, refine=False)
        if not est.ok:
            return fail(DistortionStatus.NO_START, f"({est.status})")
        F_init = est.F
    T1 = np.array([[P.s1, 0, P.c1[0]], [0, P.s1, P.c1[1]], [0, 0, 1.0]])
    T2 = np.array([[P.s2, 0, P.c2[0]], [0, P.s2, P.c2[1]], [0, 0, 1.0]])
    F0 = T2.T @ np.asarray(F_init, float) @ T1
    F0 /= np.linalg.norm(F0)

    # 1. sampling on a subset
    Q = P.subset(_subset(P.n, o.grid_max_matches, seed))
    sig = float(np.clip(_band_sigma(Q.residuals(F0, Q.undistorted(0.0, 0.0)), o.band_px), smin, smax))
    F0, r0 = _fit_F_irls(Q, Q.undistorted(0.0, 0.0), o.cauchy * sig, F0, o.grid_irls_iterations)
    sig = float(np.clip(_band_sigma(r0, o.band_px), smin, smax))
    grid = np.arange(lo_b, hi_b + 1e-9, o.grid_step)
    if not np.any(np.isclose(grid, 0.0)):
        grid = np.sort(np.append(grid, 0.0))
    costs = np.empty(len(grid))
    Fs = []
    F = None
    # sweep from 0 outwards so that each candidate starts from its neighbour's F
    order = np.argsort(np.abs(grid))
    starts: dict[int, np.ndarray] = {}
    for j in order:
        nb = j + 1 if grid[j] < 0 else j - 1
        F_start = starts.get(nb, F0)
        Fj, rj = _fit_F_irls(Q, Q.undistorted(grid[j], grid[j]), o.cauchy * sig, F_start, o.grid_irls_iterations)
        starts[j] = Fj
        costs[j] = _cauchy_cost(rj, o.cauchy * sig) / sig**2
    j = int(np.argmin(costs))
    Fs = starts
    k_start = grid[j]

    # 2. joint fit on all matches
    und = P.undistorted(k_start, k_start)
    F, r = _fit_F_irls(P, und, o.cauchy * sig, Fs[j], o.grid_irls_iterations)
    sig = float(np.clip(_band_sigma(r, o.band_px), smin, smax))
    model = _JointModel(P, F, shared)
    p0 = np.concatenate([np.zeros(6), [model.s0], [k_start] if shared else [k_start, k_start]])
    # a loose fit at the sampling's noise level, the noise re-measured, then the fit to convergence
    p, r, H, cost, iters = _lm(model, p0, o.cauchy * sig, lo_b, hi_b, cauchy=o.cauchy, tol=0.1)
    sig = float(np.clip(_band_sigma(r, o.band_px), smin, smax))
    p, r, H, cost, iters2 = _lm(model, p, o.cauchy * sig, lo_b, hi_b, cauchy=o.cauchy, tol=o.lm_tolerance)
    k = np.array(model.kappas(p))
    # 3. covariance of the kappas, F marginalised
    try:
        cov_full = np.linalg.inv(H) * sig**2
    except np.linalg.LinAlgError:
        cov_full = np.linalg.pinv(H) * sig**2
    if shared:
        cov = np.full((2, 2), cov_full[7, 7])
    else:
        cov = cov_full[7:9, 7:9]
    cov = 0.5 * (cov + cov.T)
    if o.block_bootstrap > 0 and np.all(np.isfinite(cov)) and np.all(np.diag(cov) > 0):
        cov = cov * _block_bootstrap_factor(P, model, p, o, lo_b, hi_b, sig, shared, cov, seed)
    # robust cost at kappa = 0 against the optimum: how much the data ask for distortion at all
    F_zero, r_zero = _fit_F_irls(P, P.undistorted(0.0, 0.0), o.cauchy * sig, model.F(p) / np.linalg.norm(model.F(p)),
                                 o.grid_irls_iterations)
    gain = (_cauchy_cost(r_zero, o.cauchy * sig) - _cauchy_cost(r, o.cauchy * sig)) / sig**2
    inl = np.zeros(n, bool)
    inl[np.flatnonzero(fin)] = np.abs(r) < o.cauchy * sig
    Fn = model.F(p)
    Fn /= np.linalg.norm(Fn)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    status, detail = DistortionStatus.OK, ""
    at_bound = np.any(np.isclose(k, lo_b, atol=1e-4)) or np.any(np.isclose(k, hi_b, atol=1e-4))
    if not np.all(np.isfinite(cov)) or (np.any(np.linalg.eigvalsh(cov) <= 0) if not shared else cov[0, 0] <= 0):
        status, detail = DistortionStatus.UNIDENTIFIED, "flat cost (no curvature in kappa)"
    elif at_bound:
        status, detail = DistortionStatus.UNIDENTIFIED, (
            f"optimum at the end of the range [{lo_b:.3g}, {hi_b:.3g}] (a lens beyond what one radial parameter "
            "models over the whole image, or no curvature at all)")
    elif sd.max() > o.max_pair_sigma:
        status, detail = DistortionStatus.UNIDENTIFIED, (
            f"kappa uncertain by {sd.max():.3f} (> {o.max_pair_sigma:g}; narrow view or few matches: distortion "
            "and F trade off)")
    return PairDistortion(name1, name2, status, k, cov, P.F_pixels(Fn), n, int(inl.sum()), sig, float(gain),
                          grid, costs - costs.min(), inl, detail)


# ------------------------------------------------------------------------------------ per image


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


def pool_images(pairs: list[PairDistortion], names: list[str], options: DistortionOptions | None = None,
                group_of: dict[str, int] | None = None, iterations: int = 20) -> dict[str, ImageDistortion]:
    """Per-image result of `pool`."""
    return pool(pairs, names, options, group_of, iterations).images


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
    P = len(use)
    prior = 1.0 / o.prior_sigma**2
    counts = np.zeros(G, int)
    theta = np.zeros(G)
    w = np.ones(P)
    cov_theta = np.eye(G) / prior
    chi2, dof = 0.0, 0
    if P:
        slot = np.array([[gi[group_of[p.name1]], gi[group_of[p.name2]]] for p in use])
        np.add.at(counts, slot.ravel(), 1)
        meas = np.array([p.kappa for p in use])
        info = np.linalg.inv(np.array([p.cov for p in use]))

        def normal_equations(w):
            M = w[:, None, None] * info
            H, g = pair_blocks.normal_equations(slot, M, np.einsum("pij,pj->pi", M, meas), G)
            return H + prior * np.eye(G), g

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
        dof = max(2 * P - G, 1)
        chi2 = float(np.sum(w * d2))
        cov_theta = np.linalg.inv(H) * max(1.0, chi2 / dof)
    sig = np.sqrt(np.diag(cov_theta))
    out = {}
    unidentified = sig >= o.identified_fraction * o.prior_sigma
    # an unidentified kappa is used as 0 with the prior's sigma, independent of the others
    cov_used = cov_theta.copy()
    cov_used[unidentified, :] = 0.0
    cov_used[:, unidentified] = 0.0
    cov_used[unidentified, unidentified] = o.prior_sigma**2
    for n in names:
        i = gi[group_of[n]]
        if not unidentified[i] and abs(theta[i]) < o.min_z * sig[i]:
            out[n] = ImageDistortion(n, 0.0, float(sig[i]), DistortionStatus.OK, int(counts[i]), group_of[n],
                                     f"{theta[i]:+.4f} +- {sig[i]:.4f} is not distinct from 0: assumed 0")
        elif not unidentified[i]:
            out[n] = ImageDistortion(n, float(theta[i]), float(sig[i]), DistortionStatus.OK, int(counts[i]),
                                     group_of[n])
        else:
            why = "no usable pair" if counts[i] == 0 else f"its {counts[i]} pairs leave it uncertain by {sig[i]:.3f}"
            out[n] = ImageDistortion(n, 0.0, float(o.prior_sigma), DistortionStatus.UNIDENTIFIED, int(counts[i]),
                                     group_of[n], f"{why}; assumed 0")
    return PooledDistortion(out, cov_used, gi, chi2, dof)


def focal_kappa_jacobian(x1: np.ndarray, x2: np.ndarray, size1: tuple[int, int], size2: tuple[int, int],
                         kappa1: float, kappa2: float, step: float = 0.002) -> np.ndarray:
    """d(log f1, log f2) / d(kappa1, kappa2) [2, 2] of one pair by central differences: its inliers
    x1, x2 (observed pixels) undistorted at kappa +- step, F refitted (IRLS on the distorted-frame
    Sampson distance, from the same start), Hartley's focal lengths at the image centres. NaN where a
    shifted solve fails."""
    from colmap_hartley.solver import hartley

    P = _Pair(x1, x2, size1, size2)
    F0, r0 = _fit_F_irls(P, P.undistorted(kappa1, kappa2), 1.0, None, 8)
    scale = 2.385 * max(_mad_sigma(r0), 0.05)
    F0, _ = _fit_F_irls(P, P.undistorted(kappa1, kappa2), scale, F0, 8)
    # A small step from a converged F: three reweightings settle it.
    Fs = [P.F_pixels(_fit_F_irls(P, P.undistorted(kappa1 + d1, kappa2 + d2), scale, F0, 3)[0])
          for d1, d2 in ((step, 0), (-step, 0), (0, step), (0, -step))]
    f1, f2, st, _ = hartley.focal_lengths_batch(np.array(Fs), P.c1, P.c2)
    J = np.full((2, 2), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        for col, (a, b) in enumerate(((0, 1), (2, 3))):
            if st[a] == 0 and st[b] == 0:
                J[0, col] = (np.log(f1[a]) - np.log(f1[b])) / (2 * step)
                J[1, col] = (np.log(f2[a]) - np.log(f2[b])) / (2 * step)
    return J
