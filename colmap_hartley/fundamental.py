"""Robust fundamental matrix for real correspondences (numpy, scipy, OpenCV; no pycolmap).

Convention: ``x2^T F x1 = 0`` with x1, x2 in pixels (the convention of `colmap_hartley.hartley`).

Two robust estimators:

- ``method="magsac"`` (default): OpenCV's USAC_MAGSAC (MAGSAC++ scoring, its own local optimisation and
  polishing), then a non-linear least-squares refinement of the Sampson error over a rank-2
  parametrisation on the inliers. OpenCV's loop takes no callback, so hypotheses with non-real focal
  lengths cannot be rejected inside it; ``require_real_focals`` only checks the final F.
- ``method="hartley-ransac"``: a vectorised LO-RANSAC in numpy: 7-point minimal solver on many samples at
  once, MSAC scoring of all hypotheses at once, hypotheses whose focal lengths are not real (Hartley's
  solver on the principal points) rejected inside the loop when ``require_real_focals`` is set, local
  optimisation by iterated least squares on the inliers, then the same final refinement.

Both return a `FundamentalEstimate` with a status instead of raising on too few or degenerate
correspondences.

Measured here (synthetic oblique pairs, 300 inliers + 30-50 % uniform outliers, 0.5-1 px noise, 300
trials, one core): both methods reach the same inlier recall (0.956) and precision (0.997); after the
final refinement they end at the same F (median focal error 0.73-0.79 %). MAGSAC takes 2.6 ms (4.6 ms
with refinement), "hartley-ransac" 24-31 ms. On near-degenerate pairs (optical axes 1-3 deg from
intersecting) the in-loop focal check returns real focal lengths for every pair (MAGSAC: 86-94 %), but
the share of focal lengths within 10 % of the truth is the same (25 % at 1 deg, 53 % at 3 deg): the check
turns "no focal" into a wrong focal rather than finding a better F. Hence "magsac" is the default.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares

__all__ = [
    "FundamentalEstimate",
    "METHODS",
    "estimate_fundamental",
    "sampson_distances",
    "refine_fundamental",
    "fundamental_7point_batch",
]

METHODS = ("magsac", "hartley-ransac")

# Status strings of FundamentalEstimate.status.
STATUS_OK = "ok"
STATUS_TOO_FEW = "too few correspondences"
STATUS_FAILED = "no model found"
STATUS_NO_REAL_FOCALS = "no real focal lengths"


@dataclass(frozen=True)
class FundamentalEstimate:
    """Result of `estimate_fundamental`.

    F: [3, 3], ``x2^T F x1 = 0`` in pixels, unit Frobenius norm, rank 2; all NaN when no model was found.
    inlier_mask: [N] bool. num_inliers: its count. status: "ok" or the reason for a failure.
    stats: inlier count and ratio, RMS Sampson error of the inliers (pixels), time, method details.
    """

    F: np.ndarray
    inlier_mask: np.ndarray
    num_inliers: int
    stats: dict = field(default_factory=dict)
    status: str = STATUS_OK

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK


# --------------------------------------------------------------------------------------------- helpers


def _homogeneous(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones((len(x), 1))], axis=1)


def _normalising_transform(x: np.ndarray) -> np.ndarray:
    """Hartley's normalisation: centroid to the origin, mean distance sqrt(2). Returns T with x_n = T x."""
    c = x.mean(axis=0)
    d = np.sqrt(((x - c) ** 2).sum(axis=1)).mean()
    s = np.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def _rank2(F: np.ndarray) -> np.ndarray:
    U, S, Vt = np.linalg.svd(F)
    S = S.copy()
    S[..., 2] = 0.0
    return (U * S[..., None, :]) @ Vt


def _unit(F: np.ndarray) -> np.ndarray:
    return F / np.linalg.norm(F, axis=(-2, -1), keepdims=True)


def sampson_distances(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Signed Sampson distances (pixels) of correspondences x1, x2 [N, 2] to F [3, 3] or to each of a stack
    F [K, 3, 3] (then [K, N]). NaN where the gradient vanishes."""
    h1, h2 = _homogeneous(x1), _homogeneous(x2)
    Fx1 = np.einsum("...ij,nj->...ni", F, h1)
    Ftx2 = np.einsum("...ji,nj->...ni", F, h2)
    num = np.einsum("ni,...ni->...n", h2, Fx1)
    den = Fx1[..., 0] ** 2 + Fx1[..., 1] ** 2 + Ftx2[..., 0] ** 2 + Ftx2[..., 1] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / np.sqrt(den)


def _sampson_sq_stack(F: np.ndarray, h1: np.ndarray, h2: np.ndarray) -> np.ndarray:
    """Squared Sampson distances [K, N] for F [K, 3, 3] and homogeneous points h1, h2 [N, 3]."""
    Fx1 = np.matmul(F, h1.T)  # [K, 3, N]
    Ftx2 = np.matmul(np.swapaxes(F, 1, 2), h2.T)  # [K, 3, N]
    num = np.einsum("in,kin->kn", h2.T, Fx1)
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        e = num**2 / den
    return np.where(np.isfinite(e), e, np.inf)


def _eight_point(x1: np.ndarray, x2: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Normalised linear (optionally weighted) least squares for F from >= 8 correspondences, rank 2."""
    T1, T2 = _normalising_transform(x1), _normalising_transform(x2)
    h1 = _homogeneous(x1) @ T1.T
    h2 = _homogeneous(x2) @ T2.T
    A = (h2[:, :, None] * h1[:, None, :]).reshape(len(x1), 9)
    if weights is not None:
        A = A * weights[:, None]
    Fn = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 3)
    return _unit(T2.T @ _rank2(Fn) @ T1)


def _rodrigues(w: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        return np.eye(3) + K
    k = w / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def _robust_cost(r: np.ndarray, loss: str, f_scale: float) -> float:
    """0.5 * sum f_scale^2 rho((r / f_scale)^2), as scipy.optimize.least_squares defines it."""
    z = (r / f_scale) ** 2
    if loss == "linear":
        rho = z
    elif loss == "huber":
        rho = np.where(z <= 1, z, 2 * np.sqrt(z) - 1)
    elif loss == "soft_l1":
        rho = 2 * (np.sqrt(1 + z) - 1)
    elif loss == "cauchy":
        rho = np.log1p(z)
    else:
        raise ValueError(f"Unknown loss: {loss!r}")
    return float(0.5 * f_scale**2 * np.sum(rho))


def refine_fundamental(
    F: np.ndarray, x1: np.ndarray, x2: np.ndarray, *, loss: str = "linear", f_scale: float = 1.0,
    max_nfev: int = 100,
) -> tuple[np.ndarray, dict]:
    """Minimise the Sampson error (pixels) of correspondences x1, x2 [N, 2] over rank-2 F.

    Parametrisation (in Hartley-normalised coordinates, for conditioning): ``F_n = U diag(1, s, 0) V^T``
    with ``U = U0 R(w_u)``, ``V = V0 R(w_v)``, 7 parameters; rank 2 holds by construction.

    ``loss`` and ``f_scale`` are scipy's (``"linear"``, ``"huber"``, ``"soft_l1"``, ``"cauchy"``). The
    result is kept only if it lowers that cost.

    Returns the refined F (unit Frobenius norm) and a dict with the initial and final RMS Sampson error.
    """
    T1, T2 = _normalising_transform(x1), _normalising_transform(x2)
    T1i, T2i = np.linalg.inv(T1), np.linalg.inv(T2)
    Fn0 = T2i.T @ F @ T1i  # F = T2^T Fn T1
    U0, S0, V0t = np.linalg.svd(Fn0)
    if not S0[0] > 0:
        return F, {"refined": False}
    V0 = V0t.T
    s0 = S0[1] / S0[0]
    h1, h2 = _homogeneous(x1), _homogeneous(x2)

    def compose(p):
        U = U0 @ _rodrigues(p[0:3])
        V = V0 @ _rodrigues(p[3:6])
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
    method = "lm" if loss == "linear" and len(x1) >= 7 else "trf"
    sol = least_squares(residuals, p0, method=method, loss=loss, f_scale=f_scale, max_nfev=max_nfev,
                        x_scale=1.0)
    r1 = residuals(sol.x)
    rms0 = float(np.sqrt(np.mean(r0**2)))
    rms1 = float(np.sqrt(np.mean(r1**2)))
    cost0, cost1 = _robust_cost(r0, loss, f_scale), _robust_cost(r1, loss, f_scale)
    if not np.isfinite(cost1) or cost1 > cost0:
        return _unit(F), {"refined": False, "rms_before": rms0, "rms_after": rms0}
    return _unit(compose(sol.x)), {"refined": True, "rms_before": rms0, "rms_after": rms1, "nfev": sol.nfev}


# ----------------------------------------------------------------------------- 7-point minimal solver


def _det3(M: np.ndarray) -> np.ndarray:
    return (
        M[..., 0, 0] * (M[..., 1, 1] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 1])
        - M[..., 0, 1] * (M[..., 1, 0] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 0])
        + M[..., 0, 2] * (M[..., 1, 0] * M[..., 2, 1] - M[..., 1, 1] * M[..., 2, 0])
    )


# det(F2 + a F1) = c0 + c1 a + c2 a^2 + c3 a^3 from its values at a = 0, 1, -1, 2.
_CUBIC_FROM_SAMPLES = np.linalg.inv(np.vander(np.array([0.0, 1.0, -1.0, 2.0]), 4, increasing=True))


def fundamental_7point_batch(h1: np.ndarray, h2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All 7-point solutions for M samples at once.

    Args:
        h1, h2: [M, 7, 3] homogeneous (normalised) points of each sample.
    Returns:
        F [M, 3, 3, 3] (up to three solutions per sample, unit norm) and valid [M, 3] (real roots).
    """
    M = h1.shape[0]
    A = (h2[:, :, :, None] * h1[:, :, None, :]).reshape(M, 7, 9)
    # Null space of each 7x9 system: the last two right singular vectors.
    Vt = np.linalg.svd(A, full_matrices=True)[2]
    F1 = Vt[:, 7].reshape(M, 3, 3)
    F2 = Vt[:, 8].reshape(M, 3, 3)
    samples = np.stack([_det3(F2 + a * F1) for a in (0.0, 1.0, -1.0, 2.0)], axis=1)  # [M, 4]
    c = samples @ _CUBIC_FROM_SAMPLES.T  # [M, 4], c0..c3
    # Roots of c3 a^3 + c2 a^2 + c1 a + c0 via the companion matrix (c3 ~ 0 handled by the finite test).
    with np.errstate(invalid="ignore", divide="ignore"):
        comp = np.zeros((M, 3, 3))
        comp[:, 0, :] = -c[:, [2, 1, 0]] / c[:, 3:4]
        comp[:, 1, 0] = 1.0
        comp[:, 2, 1] = 1.0
        good = np.isfinite(comp).all(axis=(1, 2))
        comp[~good] = 0.0
        roots = np.linalg.eigvals(comp)  # [M, 3]
    real = (np.abs(roots.imag) <= 1e-8 * np.maximum(1.0, np.abs(roots.real))) & good[:, None]
    a = roots.real
    F = F2[:, None] + a[:, :, None, None] * F1[:, None]
    F = F / np.linalg.norm(F, axis=(2, 3), keepdims=True)
    return F, real


# ----------------------------------------------------------------------------------------- RANSAC


def _lo_refit(x1, x2, h1, h2, F, th2, iters=4):
    """Local optimisation: iterated least squares on the inliers with a shrinking-then-final threshold."""
    best_F, best_score = F, _msac_score(F[None], h1, h2, th2)[0]
    for k in range(iters):
        e2 = _sampson_sq_stack(best_F[None], h1, h2)[0]
        mult = max(1.0, 4.0 - k)  # wider inlier set first (1+3, then 3, 2, 1 x threshold)
        inl = e2 < mult * th2
        if inl.sum() < 8:
            break
        w = 1.0 / np.sqrt(np.maximum(e2[inl] / th2, 1e-2) + 1.0)  # mildly down-weight the larger residuals
        Fc = _eight_point(x1[inl], x2[inl], weights=w)
        sc = _msac_score(Fc[None], h1, h2, th2)[0]
        if sc < best_score:
            best_F, best_score = Fc, sc
    return best_F, best_score


def _msac_score(F: np.ndarray, h1: np.ndarray, h2: np.ndarray, th2: float) -> np.ndarray:
    e2 = _sampson_sq_stack(F, h1, h2)
    return np.minimum(e2, th2).sum(axis=1)


def _needed_iterations(inlier_ratio: float, confidence: float, sample_size: int = 7) -> float:
    w = inlier_ratio**sample_size
    if w <= 0:
        return np.inf
    if w >= 1:
        return 1
    return np.log(1 - confidence) / np.log1p(-w)


def _hartley_ransac(x1, x2, *, max_error, confidence, max_iters, rng, pp1, pp2, require_real_focals,
                    batch=256):
    n = len(x1)
    T1, T2 = _normalising_transform(x1), _normalising_transform(x2)
    h1p, h2p = _homogeneous(x1), _homogeneous(x2)  # pixels, for scoring
    h1n, h2n = h1p @ T1.T, h2p @ T2.T  # normalised, for the minimal solver
    th2 = float(max_error) ** 2
    if require_real_focals:
        from colmap_hartley.hartley import focal_lengths_batch

    best_F, best_score, best_inl = None, np.inf, 0
    iters, needed = 0, float(max_iters)
    n_hyp = n_rejected = 0
    while iters < min(needed, max_iters):
        m = int(min(batch, max(1, min(needed, max_iters) - iters)))
        # Samples of 7 distinct indices.
        idx = rng.integers(0, n, size=(m, 7))
        srt = np.sort(idx, axis=1)
        dup = (srt[:, 1:] == srt[:, :-1]).any(axis=1)
        while dup.any():
            idx[dup] = rng.integers(0, n, size=(int(dup.sum()), 7))
            srt = np.sort(idx, axis=1)
            dup = (srt[:, 1:] == srt[:, :-1]).any(axis=1)
        iters += m
        Fn, valid = fundamental_7point_batch(h1n[idx], h2n[idx])
        Fp = np.einsum("ji,mkjl,lo->mkio", T2, Fn, T1)  # T2^T Fn T1 back to pixels
        Fp = Fp[valid]
        if len(Fp) == 0:
            continue
        n_hyp += len(Fp)
        if require_real_focals:
            status = focal_lengths_batch(Fp, pp1, pp2)[2]
            keep = status == 0
            n_rejected += int((~keep).sum())
            Fp = Fp[keep]
            if len(Fp) == 0:
                continue
        scores = _msac_score(Fp, h1p, h2p, th2)
        j = int(np.argmin(scores))
        if scores[j] < best_score:
            Fc, sc = _lo_refit(x1, x2, h1p, h2p, _unit(Fp[j]), th2)
            if require_real_focals and focal_lengths_batch(Fc[None], pp1, pp2)[2][0] != 0:
                Fc, sc = _unit(Fp[j]), scores[j]  # the local optimisation left the real-focal set
            best_F, best_score = Fc, sc
            e2 = _sampson_sq_stack(best_F[None], h1p, h2p)[0]
            best_inl = int((e2 < th2).sum())
            needed = _needed_iterations(best_inl / n, confidence)
    info = {"iterations": int(iters), "hypotheses": int(n_hyp), "rejected_non_real_focals": int(n_rejected)}
    return best_F, info


# ------------------------------------------------------------------------------------- entry point


def _failure(n, status, t0, **extra) -> FundamentalEstimate:
    stats = {"num_inliers": 0, "inlier_ratio": 0.0, "rms_sampson_px": float("nan"),
             "time_s": time.perf_counter() - t0, "num_correspondences": int(n), "status": status, **extra}
    return FundamentalEstimate(F=np.full((3, 3), np.nan), inlier_mask=np.zeros(n, dtype=bool),
                               num_inliers=0, stats=stats, status=status)


def estimate_fundamental(
    x1: np.ndarray,
    x2: np.ndarray,
    *,
    max_error: float = 1.0,
    confidence: float = 0.9999,
    max_iters: int = 10000,
    method: str = "magsac",
    refine: bool = True,
    seed: int = 0,
    pp1=None,
    pp2=None,
    require_real_focals: bool = False,
) -> FundamentalEstimate:
    """Robust fundamental matrix from pixel correspondences x1, x2 [N, 2] (``x2^T F x1 = 0``).

    Args:
        max_error: inlier threshold on the Sampson distance, pixels (OpenCV's ransacReprojThreshold for
            "magsac").
        confidence, max_iters: RANSAC termination.
        method: "magsac" (OpenCV USAC_MAGSAC) or "hartley-ransac" (own vectorised LO-RANSAC, 7-point).
        refine: non-linear least squares of the Sampson error on the inliers after the robust loop; the
            inlier set is then recomputed with ``max_error`` on the refined F.
        seed: RNG seed (``cv2.setRNGSeed`` for OpenCV, numpy Generator for the own loop): deterministic.
        pp1, pp2: principal points (pixels), needed with ``require_real_focals``.
        require_real_focals: only accept an F from which Hartley's solver gets real focal lengths; for
            "hartley-ransac" hypotheses are rejected inside the loop, for "magsac" only the final F is
            checked (status "no real focal lengths" if it fails).

    Returns:
        FundamentalEstimate; never raises on too few or degenerate correspondences (see ``status``).
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise ValueError(f"Unknown method: {method!r}; expected one of {METHODS}")
    x1 = np.asarray(x1, dtype=np.float64)
    x2 = np.asarray(x2, dtype=np.float64)
    if x1.ndim != 2 or x1.shape[1] != 2 or x2.shape != x1.shape:
        raise ValueError(f"x1 and x2 must both have shape (N, 2), got {x1.shape} and {x2.shape}")
    if require_real_focals and (pp1 is None or pp2 is None):
        raise ValueError("require_real_focals needs the principal points pp1 and pp2")
    if not max_error > 0:
        raise ValueError(f"max_error must be positive, got {max_error}")
    n = len(x1)
    finite = np.isfinite(x1).all(axis=1) & np.isfinite(x2).all(axis=1)
    idx_f = np.flatnonzero(finite)
    if len(idx_f) < 8:
        return _failure(n, STATUS_TOO_FEW, t0, method=method)
    y1, y2 = x1[idx_f], x2[idx_f]
    # Coincident points in either image (all the same, or fewer than 8 distinct) cannot determine F.
    if min(len(np.unique(np.round(y1, 6), axis=0)), len(np.unique(np.round(y2, 6), axis=0))) < 8:
        return _failure(n, STATUS_TOO_FEW, t0, method=method, reason="fewer than 8 distinct points")

    info: dict = {}
    if method == "magsac":
        cv2.setRNGSeed(int(seed))
        try:
            F, mask = cv2.findFundamentalMat(
                np.ascontiguousarray(y1), np.ascontiguousarray(y2), cv2.USAC_MAGSAC, float(max_error),
                float(confidence), int(max_iters),
            )
        except cv2.error as exc:  # degenerate input can make OpenCV throw
            return _failure(n, STATUS_FAILED, t0, method=method, reason=str(exc).strip().splitlines()[-1])
        if F is None or F.shape != (3, 3) or not np.isfinite(F).all():
            return _failure(n, STATUS_FAILED, t0, method=method)
        F = _unit(_rank2(F.astype(np.float64)))
        inl = mask.ravel().astype(bool)
        info["inliers_robust"] = int(inl.sum())
    else:
        rng = np.random.default_rng(seed)
        F, info = _hartley_ransac(
            y1, y2, max_error=max_error, confidence=confidence, max_iters=max_iters, rng=rng,
            pp1=pp1, pp2=pp2, require_real_focals=require_real_focals,
        )
        if F is None:
            st = STATUS_NO_REAL_FOCALS if require_real_focals else STATUS_FAILED
            return _failure(n, st, t0, method=method, **info)
        inl = np.abs(sampson_distances(F, y1, y2)) < max_error
        info["inliers_robust"] = int(inl.sum())

    if inl.sum() < 8:
        return _failure(n, STATUS_FAILED, t0, method=method, reason="fewer than 8 inliers", **info)

    if refine:
        # Least squares over a band of 3 x max_error with a redescending (Cauchy) loss whose scale is
        # 2.385 sigma, Cauchy's 95 %-efficiency constant, sigma from the robust inliers' residuals (MAD).
        # Measured: on synthetic pairs it matches or beats Huber (median focal error 0.49 against 0.54 %
        # with 5 % near-line outliers); on real pairs it stops a few mismatches lying 2-6 px off the
        # epipolar line from bending F (fountain zoom, adjacent pairs: 0003/0004 -4.7 % with Huber
        # at 0.5 px, 1.0 % with this; its 38 verified pairs: median 4.3 -> 2.9 %; plain fountain, 31 pairs:
        # 0.9 -> 0.8 %, or 1.5 -> 1.7 % with fewer features). A hard threshold (the robust loop's inliers
        # alone) is worse than either.
        band = np.abs(sampson_distances(F, y1, y2)) < 3.0 * max_error
        if band.sum() < 8:
            band = inl
        r_inl = np.abs(sampson_distances(F, y1[inl], y2[inl]))
        sigma = float(np.clip(1.4826 * np.median(r_inl), 0.05 * max_error, 0.5 * max_error))
        Fr, rinfo = refine_fundamental(F, y1[band], y2[band], loss="cauchy", f_scale=2.385 * sigma)
        rinfo["noise_sigma_px"] = sigma
        info["refinement"] = rinfo
        if rinfo.get("refined"):
            inl_r = np.abs(sampson_distances(Fr, y1, y2)) < max_error
            accept = inl_r.sum() >= 8
            if accept and require_real_focals:
                from colmap_hartley.hartley import focal_lengths_batch

                accept = focal_lengths_batch(Fr[None], pp1, pp2)[2][0] == 0
            if accept:
                F, inl = Fr, inl_r
            else:
                info["refinement"]["refined"] = False

    status = STATUS_OK
    if require_real_focals:
        from colmap_hartley.hartley import focal_lengths_batch

        if focal_lengths_batch(F[None], pp1, pp2)[2][0] != 0:
            status = STATUS_NO_REAL_FOCALS

    mask_full = np.zeros(n, dtype=bool)
    mask_full[idx_f[inl]] = True
    r = sampson_distances(F, y1[inl], y2[inl])
    stats = {
        "num_inliers": int(inl.sum()),
        "inlier_ratio": float(inl.sum()) / n,
        "rms_sampson_px": float(np.sqrt(np.mean(r**2))),
        "time_s": time.perf_counter() - t0,
        "num_correspondences": int(n),
        "method": method,
        "status": status,
        **info,
    }
    return FundamentalEstimate(F=F, inlier_mask=mask_full, num_inliers=int(inl.sum()), stats=stats,
                               status=status)
