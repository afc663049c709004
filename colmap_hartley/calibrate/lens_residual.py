"""A pair's matches through two lenses: the epipolar residual in observed pixels, and F at fixed lenses.

numpy only. Each match is scored by its Sampson distance to the epipolar geometry measured in the
DISTORTED (observed) pixels: the epipolar residual e = u2^T F u1 of the undistorted points, divided by
the norm of its gradient with respect to the observed pixel coordinates (chain rule through the
inverse Jacobian of the distortion). Every candidate lens is scored on the same matches, in the same
units, with the same robust loss (Cauchy at 2.385 sigma, sigma the match noise from the MAD): the
costs of two candidates are two values of one (robust) negative log-likelihood, and the curvature at
its minimum is the information on kappa. Coordinates and kappa as in `radial`.
"""

from __future__ import annotations

import numpy as np

from colmap_hartley.calibrate import radial
from colmap_hartley.solver import geometry

__all__ = ["NormalisedPair", "sampson_distorted", "cauchy_cost", "fit_F_irls", "band_sigma", "mad_sigma"]


class NormalisedPair:
    """A pair's matches in normalised coordinates and the residual of (F, kappa1, kappa2)."""

    def __init__(self, x1, x2, size1, size2):
        self.c1, self.s1 = radial.reference_frame(*size1)
        self.c2, self.s2 = radial.reference_frame(*size2)
        self.y1 = (np.asarray(x1, float) - self.c1) / self.s1
        self.y2 = (np.asarray(x2, float) - self.c2) / self.s2
        self.n = len(self.y1)

    def subset(self, idx: np.ndarray) -> NormalisedPair:
        out = object.__new__(NormalisedPair)
        out.c1, out.s1, out.c2, out.s2 = self.c1, self.s1, self.c2, self.s2
        out.y1, out.y2, out.n = self.y1[idx], self.y2[idx], len(idx)
        return out

    def undistorted(self, k1: float, k2: float):
        """(u1, D1, u2, D2) of `radial.undistort_with_jacobian` for both images."""
        return (*radial.undistort_with_jacobian(self.y1, k1), *radial.undistort_with_jacobian(self.y2, k2))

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

    def F_normalised(self, F_pixels: np.ndarray) -> np.ndarray:
        """F of undistorted pixels -> F of normalised undistorted coordinates (not renormalised)."""
        T1 = np.array([[self.s1, 0, self.c1[0]], [0, self.s1, self.c1[1]], [0, 0, 1.0]])
        T2 = np.array([[self.s2, 0, self.c2[0]], [0, self.s2, self.c2[1]], [0, 0, 1.0]])
        return T2.T @ F_pixels @ T1

    def F_pixels(self, F: np.ndarray) -> np.ndarray:
        """F of normalised undistorted coordinates -> F of undistorted pixels (x2^T F x1 = 0), unit norm."""
        T1 = np.array([[1 / self.s1, 0, -self.c1[0] / self.s1], [0, 1 / self.s1, -self.c1[1] / self.s1], [0, 0, 1]])
        T2 = np.array([[1 / self.s2, 0, -self.c2[0] / self.s2], [0, 1 / self.s2, -self.c2[1] / self.s2], [0, 0, 1]])
        Fp = T2.T @ F @ T1
        return Fp / np.linalg.norm(Fp)


def sampson_distorted(F_pixels: np.ndarray, x1, x2, size1, size2, kappa1: float, kappa2: float) -> np.ndarray:
    """Sampson distances (distorted pixels) of observed matches x1, x2 to an F of the undistorted
    pixels (x2u^T F x1u = 0) under lenses kappa1, kappa2."""
    P = NormalisedPair(x1, x2, size1, size2)
    return P.residuals(P.F_normalised(F_pixels), P.undistorted(kappa1, kappa2))


def cauchy_cost(r: np.ndarray, scale: float) -> float:
    """sum of scale^2 / 2 log(1 + (r / scale)^2); a point without undistorted position costs as a far
    outlier (100 scales)."""
    z2 = (r / scale) ** 2
    z2 = np.where(np.isfinite(z2), z2, 1e4)
    return float(0.5 * scale**2 * np.log1p(z2).sum())


def fit_F_irls(P: NormalisedPair, und, scale: float, F0: np.ndarray | None, iters: int
               ) -> tuple[np.ndarray, np.ndarray]:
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


def band_sigma(r: np.ndarray, band: float) -> float:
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


def mad_sigma(r: np.ndarray) -> float:
    """1.4826 MAD about 0 of the finite residuals (inf when none is)."""
    r = r[np.isfinite(r)]
    return geometry.robust_std(r, centre=0.0) if len(r) else np.inf
