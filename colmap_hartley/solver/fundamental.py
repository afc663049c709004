"""Robust fundamental matrix for real correspondences (numpy and OpenCV; no pycolmap).

Convention: ``x2^T F x1 = 0`` with x1, x2 in pixels (the convention of `colmap_hartley.solver.hartley`).

OpenCV's USAC_MAGSAC (MAGSAC++ scoring, its own local optimisation and polishing) finds F and its
inliers; a least-squares refinement of the Sampson error over a rank-2 parametrisation then
polishes F with a redescending loss, so that the few mismatches lying a few pixels off their
epipolar line do not bend it (docs/measurements.md, "Refinement of F"). The result carries a
status instead of raising on too few or degenerate correspondences.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np

from colmap_hartley.solver import geometry
from colmap_hartley.solver.geometry import sampson_distances
from colmap_hartley.solver.least_squares import levenberg_marquardt, robust_cost
from colmap_hartley.validation import check_fields

__all__ = [
    "FitStats",
    "FundamentalEstimate",
    "FundamentalOptions",
    "FundamentalStatus",
    "estimate_fundamental",
    "homography_ratio",
    "refine_fundamental",
    "sampson_distances",
]

#: Cauchy's 95 %-efficiency constant: the loss scale, in units of the noise sigma.
CAUCHY_SCALE = 2.385


@dataclass(kw_only=True)
class FundamentalOptions:
    """Robust F of each verified pair, for the focal lengths."""

    # Sampson-distance inlier threshold in pixels (COLMAP verifies with 4 px; F for focal lengths
    # needs the tighter set).
    max_error: float = 1.0
    confidence: float = 0.9999
    max_iters: int = 10000
    # Pairs with fewer verified matches are not estimated.
    min_matches: int = 30
    # Each image's strongest pairs (most verified matches) are estimated, this many (the union over
    # the images); 0: every pair. Bounds the per-pair work by the images, not by the pairs: an image's
    # focal is limited by its principal point and lens long before its tenth pair (docs/measurements.md).
    max_pairs_per_image: int = 10

    def __post_init__(self):
        check_fields(self, positive=("max_error", "max_iters", "min_matches"), fractions=("confidence",),
                     non_negative=("max_pairs_per_image",))


class FundamentalStatus(StrEnum):
    OK = "ok"
    TOO_FEW = "too few correspondences"  # fewer than 8 finite, distinct matches
    FAILED = "no model found"  # RANSAC found none, or fewer than 8 inliers


@dataclass(frozen=True)
class FitStats:
    num_correspondences: int
    num_inliers: int = 0
    inlier_ratio: float = 0.0
    rms_sampson_px: float = float("nan")  # RMS Sampson distance of the inliers to F
    noise_sigma_px: float = float("nan")  # robust noise estimate that scales the refinement's loss
    refined: bool = False  # the refinement lowered its cost and was kept
    time_s: float = 0.0
    detail: str = ""  # why it failed, for people


@dataclass(frozen=True)
class FundamentalEstimate:
    """F: [3, 3], ``x2^T F x1 = 0`` in pixels, unit Frobenius norm, rank 2; all NaN when no model was
    found. inlier_mask: [N] bool; num_inliers its count."""

    F: np.ndarray
    inlier_mask: np.ndarray
    num_inliers: int
    stats: FitStats
    status: FundamentalStatus = FundamentalStatus.OK

    @property
    def ok(self) -> bool:
        return self.status is FundamentalStatus.OK


def refine_fundamental(
    F: np.ndarray, x1: np.ndarray, x2: np.ndarray, *, loss: str = "linear", f_scale: float = 1.0,
    max_iterations: int = 50,
) -> tuple[np.ndarray, dict]:
    """Minimise the Sampson error (pixels) of correspondences x1, x2 [N, 2] over rank-2 F.

    Parametrisation (in Hartley-normalised coordinates, for conditioning): ``F_n = U diag(1, s, 0) V^T``
    with ``U = U0 R(w_u)``, ``V = V0 R(w_v)``, 7 parameters; rank 2 holds by construction.

    ``loss`` and ``f_scale`` are scipy.optimize.least_squares' (``"linear"``, ``"huber"``, ``"soft_l1"``,
    ``"cauchy"``; `least_squares.levenberg_marquardt`). The result is kept only if it lowers that cost.

    Returns the refined F (unit Frobenius norm) and a dict with the initial and final RMS Sampson error.
    """
    T1, T2 = geometry.normalising_transform(x1), geometry.normalising_transform(x2)
    T1i, T2i = np.linalg.inv(T1), np.linalg.inv(T2)
    Fn0 = T2i.T @ F @ T1i  # F = T2^T Fn T1
    U0, S0, V0t = np.linalg.svd(Fn0)
    if not S0[0] > 0:
        return F, {"refined": False}
    V0 = V0t.T
    s0 = S0[1] / S0[0]
    h1, h2 = geometry.homogeneous(x1), geometry.homogeneous(x2)

    def compose(p):
        U = U0 @ geometry.rotation(p[0:3])
        V = V0 @ geometry.rotation(p[3:6])
        Fn = (U * np.array([1.0, p[6], 0.0])) @ V.T
        return T2.T @ Fn @ T1

    def residuals(p):
        Fp = compose(p)
        Fx1 = h1 @ Fp.T
        Ftx2 = h2 @ Fp
        num = (h2 * Fx1).sum(axis=1)
        den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
        return num / np.sqrt(np.maximum(den, 1e-300))

    p0 = np.zeros(7)
    p0[6] = s0
    r0 = residuals(p0)
    sol = levenberg_marquardt(residuals, p0, loss=loss, scale=f_scale, max_iterations=max_iterations)
    r1 = residuals(sol.x)
    rms0 = float(np.sqrt(np.mean(r0**2)))
    rms1 = float(np.sqrt(np.mean(r1**2)))
    cost0, cost1 = robust_cost(r0, loss, f_scale), robust_cost(r1, loss, f_scale)
    if not np.isfinite(cost1) or cost1 > cost0:
        return geometry.unit(F), {"refined": False, "rms_before": rms0, "rms_after": rms0}
    return geometry.unit(compose(sol.x)), {"refined": True, "rms_before": rms0, "rms_after": rms1,
                                           "nfev": sol.nfev}


def _failure(n: int, status: FundamentalStatus, t0: float, detail: str = "") -> FundamentalEstimate:
    return FundamentalEstimate(F=np.full((3, 3), np.nan), inlier_mask=np.zeros(n, dtype=bool), num_inliers=0,
                               stats=FitStats(n, time_s=time.perf_counter() - t0, detail=detail), status=status)


def _finite_distinct(x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, str]:
    """Indices of the finite matches, and why they cannot determine F ("" when they can)."""
    idx = np.flatnonzero(np.isfinite(x1).all(axis=1) & np.isfinite(x2).all(axis=1))
    if len(idx) < 8:
        return idx, f"{len(idx)} finite matches"
    # Coincident points in either image (all the same, or fewer than 8 distinct) cannot determine F.
    if min(len(np.unique(np.round(x1[idx], 6), axis=0)), len(np.unique(np.round(x2[idx], 6), axis=0))) < 8:
        return idx, "fewer than 8 distinct points"
    return idx, ""


def _magsac(y1: np.ndarray, y2: np.ndarray, options: FundamentalOptions, seed: int):
    """OpenCV's USAC_MAGSAC: (rank-2 unit F, inlier mask), or (None, why)."""
    cv2.setRNGSeed(int(seed))
    try:
        F, mask = cv2.findFundamentalMat(np.ascontiguousarray(y1), np.ascontiguousarray(y2), cv2.USAC_MAGSAC,
                                         float(options.max_error), float(options.confidence),
                                         int(options.max_iters))
    except cv2.error as exc:  # degenerate input can make OpenCV throw
        return None, str(exc).strip().splitlines()[-1]
    if F is None or F.shape != (3, 3) or not np.isfinite(F).all():
        return None, ""
    return geometry.unit(geometry.rank2(F.astype(np.float64))), mask.ravel().astype(bool)


def _refine(F: np.ndarray, inl: np.ndarray, y1: np.ndarray, y2: np.ndarray, max_error: float):
    """The refinement policy: least squares over the matches within 3 x max_error of F, with a
    Cauchy loss at 2.385 sigma, sigma the MAD of the robust inliers' residuals (bounded to
    [0.05, 0.5] x max_error); kept when it lowers its cost and leaves 8 inliers or more.
    Returns (F, inlier mask, sigma, refined)."""
    band = np.abs(sampson_distances(F, y1, y2)) < 3.0 * max_error
    if band.sum() < 8:
        band = inl
    sigma = float(np.clip(geometry.robust_std(np.abs(sampson_distances(F, y1[inl], y2[inl])), centre=0.0),
                          0.05 * max_error, 0.5 * max_error))
    Fr, info = refine_fundamental(F, y1[band], y2[band], loss="cauchy", f_scale=CAUCHY_SCALE * sigma)
    if info.get("refined"):
        inl_r = np.abs(sampson_distances(Fr, y1, y2)) < max_error
        if inl_r.sum() >= 8:
            return Fr, inl_r, sigma, True
    return F, inl, sigma, False


def estimate_fundamental(x1: np.ndarray, x2: np.ndarray, options: FundamentalOptions | None = None, *,
                         seed: int = 0, refine: bool = True) -> FundamentalEstimate:
    """Robust fundamental matrix from pixel correspondences x1, x2 [N, 2] (``x2^T F x1 = 0``).

    Non-finite matches are ignored. `seed` seeds OpenCV's RNG (deterministic); `refine=False` keeps
    MAGSAC's F. Never raises on too few or degenerate correspondences (see ``status``).
    """
    t0 = time.perf_counter()
    options = options or FundamentalOptions()
    x1, x2 = np.asarray(x1, dtype=np.float64), np.asarray(x2, dtype=np.float64)
    if x1.ndim != 2 or x1.shape[1] != 2 or x2.shape != x1.shape:
        raise ValueError(f"x1 and x2 must both have shape (N, 2), got {x1.shape} and {x2.shape}")
    n = len(x1)
    idx, why = _finite_distinct(x1, x2)
    if why:
        return _failure(n, FundamentalStatus.TOO_FEW, t0, why)
    y1, y2 = x1[idx], x2[idx]
    F, inl = _magsac(y1, y2, options, seed)
    if F is None:
        return _failure(n, FundamentalStatus.FAILED, t0, inl)
    if inl.sum() < 8:
        return _failure(n, FundamentalStatus.FAILED, t0, "fewer than 8 inliers")
    sigma, refined = float("nan"), False
    if refine:
        F, inl, sigma, refined = _refine(F, inl, y1, y2, options.max_error)
    mask = np.zeros(n, dtype=bool)
    mask[idx[inl]] = True
    r = sampson_distances(F, y1[inl], y2[inl])
    stats = FitStats(n, int(inl.sum()), float(inl.sum()) / n, float(np.sqrt(np.mean(r**2))), sigma, refined,
                     time.perf_counter() - t0)
    return FundamentalEstimate(F=F, inlier_mask=mask, num_inliers=int(inl.sum()), stats=stats)


def homography_ratio(x1: np.ndarray, x2: np.ndarray, max_error: float) -> float:
    """Fraction of the pair's F-inliers that one homography also explains."""
    if len(x1) < 8:
        return 1.0
    H, mask = cv2.findHomography(x1, x2, cv2.RANSAC, 2.0 * max_error, maxIters=2000, confidence=0.999)
    return float(mask.sum()) / len(x1) if H is not None else 0.0
