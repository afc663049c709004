"""The lens model: COLMAP's SIMPLE_RADIAL k1 in units that need no focal length (numpy only).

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

A pair's kappas are estimated in `distortion_pair`, one per image pooled in `distortion_pool`.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "KAPPA_FOLD",
    "reference_frame",
    "distort",
    "undistort",
    "undistort_with_jacobian",
    "distort_pixels",
    "undistort_pixels",
    "kappa_to_k1",
    "k1_to_kappa",
]

#: Below this kappa the polynomial x (1 + kappa x^2) has its turning point inside the image (|y| <= 1).
KAPPA_FOLD = -4.0 / 27.0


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


def undistort_with_jacobian(y: np.ndarray, kappa: float) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted points u [n, 2] and (dy_d/du)^-1 [n, 2, 2] (symmetric: a I + b u u^T inverted)."""
    u = undistort(y, kappa)
    r2 = np.einsum("ni,ni->n", u, u)
    a = 1.0 + kappa * r2
    b = 2.0 * kappa
    with np.errstate(invalid="ignore", divide="ignore"):
        c = b / (a * (a + b * r2))
        Dinv = np.eye(2)[None] / a[:, None, None] - c[:, None, None] * (u[:, :, None] * u[:, None, :])
    return u, Dinv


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
    """The lens kappa (reference frame of `size`) of COLMAP's SIMPLE_RADIAL k1 at focal length `focal`."""
    return float(k1) * (reference_frame(*size)[1] / float(focal)) ** 2
