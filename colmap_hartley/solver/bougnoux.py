"""Bougnoux's closed-form focal lengths from a fundamental matrix (pure numpy).

Reference: S. Bougnoux, "From projective to Euclidean space under any practical situation, a criticism of
self-calibration", ICCV 1998; also Hartley & Zisserman, 2nd ed., exercise in section 19.

This is an independent formulation of the same quantity that Hartley's 1992 algorithm computes
(`colmap_hartley.solver.hartley`), written directly from the formula; the tests use it to cross-check that solver
and the benchmark compares the two.

Convention (the same as `colmap_hartley.solver.hartley`): ``x2^T F x1 = 0`` with x1, x2 homogeneous pixel
coordinates in image 1 and image 2; principal points ``pp1``, ``pp2`` in pixels; square pixels, zero skew,
``K_i = [[f_i, 0, pp_i.x], [0, f_i, pp_i.y], [0, 0, 1]]``.

With ``p_i = (pp_i, 1)``, ``I~ = diag(1, 1, 0)``, ``e2`` the epipole in image 2 (``F^T e2 = 0``) and ``e1``
the epipole in image 1 (``F e1 = 0``)::

    f1^2 = - (p2^T [e2]x I~ F p1) (p1^T F^T p2) / (p2^T [e2]x I~ F I~ F^T p2)
    f2^2 = - (p1^T [e1]x I~ F^T p2) (p2^T F p1) / (p1^T [e1]x I~ F^T I~ F p1)

Both are invariant to the scale of F and to the scale and sign of the epipoles. The factor ``p2^T F p1``
(the principal point of one image against the epipolar line of the other's) vanishes when the two optical
axes are coplanar; the focal lengths are then not determined and NaN (or an unstable value) comes back.
"""

from __future__ import annotations

import numpy as np

__all__ = ["bougnoux_focal_lengths", "bougnoux_batch", "bougnoux_squared_batch"]


def _as_pp(pp, n: int, name: str) -> np.ndarray:
    a = np.asarray(pp, dtype=np.float64)
    if a.shape == (2,):
        return np.broadcast_to(a, (n, 2))
    if a.shape == (n, 2):
        return a
    raise ValueError(f"{name} must have shape (2,) or ({n}, 2), got {a.shape}")


def _null_vector_of_columns(A: np.ndarray) -> np.ndarray:
    """Unit vector orthogonal to the columns of each rank-2 matrix in A (N,3,3): the largest of the three
    pairwise cross products of its columns (the left null vector for an exactly rank-2 matrix)."""
    c0, c1, c2 = A[:, :, 0], A[:, :, 1], A[:, :, 2]
    cands = np.stack([np.cross(c0, c1), np.cross(c0, c2), np.cross(c1, c2)], axis=1)  # (N,3,3)
    norms = np.linalg.norm(cands, axis=2)  # (N,3)
    best = np.argmax(norms, axis=1)
    idx = np.arange(A.shape[0])
    v = cands[idx, best]
    nv = norms[idx, best]
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / nv[:, None]


def _cross_rows(e: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Row vectors ``p^T [e]x`` for batches e, p (N,3): ``p^T [e]x = ([e]x^T p)^T = (p x e)^T``."""
    return np.cross(p, e)


def bougnoux_squared_batch(
    F: np.ndarray, pp1, pp2, *, enforce_rank2: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Squared focal lengths ``(f1^2, f2^2)`` for a stack of fundamental matrices, without any sign test.

    Args:
        F: (N, 3, 3) fundamental matrices, ``x2^T F x1 = 0`` in pixels.
        pp1, pp2: principal points, (2,) shared by all or (N, 2).
        enforce_rank2: project each F onto the rank-2 matrices (SVD, smallest singular value set to zero)
            first. The formula assumes rank 2; leave it on unless F is known to be rank 2.

    Returns:
        Two (N,) arrays; NaN where F is not finite or a denominator is zero.
    """
    F = np.asarray(F, dtype=np.float64)
    if F.ndim != 3 or F.shape[1:] != (3, 3):
        raise ValueError(f"F must have shape (N, 3, 3), got {F.shape}")
    n = F.shape[0]
    pp1 = _as_pp(pp1, n, "pp1")
    pp2 = _as_pp(pp2, n, "pp2")
    finite = np.isfinite(F).all(axis=(1, 2)) & np.isfinite(pp1).all(axis=1) & np.isfinite(pp2).all(axis=1)
    F = np.where(finite[:, None, None], F, 0.0)

    # Conditioning: F in pixels has entries of very different magnitudes (~1/f^2, 1/f, 1). Move the principal
    # points to the origin and divide pixel coordinates by a scale s, x_pix = T x_n with
    # T = [[s, 0, px], [0, s, py], [0, 0, 1]]; then F_n = T2^T F T1 and f = s * f_n. The formula is invariant
    # under this change of coordinates (it is the same geometric quantity), only the rounding changes.
    s = np.maximum(np.maximum(np.abs(pp1).max(axis=1), np.abs(pp2).max(axis=1)), 1.0)  # ~ half the image size
    T1 = np.zeros((n, 3, 3))
    T1[:, 0, 0] = s
    T1[:, 1, 1] = s
    T1[:, :2, 2] = pp1
    T1[:, 2, 2] = 1.0
    T2 = T1.copy()
    T2[:, :2, 2] = pp2
    Fn = np.swapaxes(T2, 1, 2) @ F @ T1
    fro = np.linalg.norm(Fn, axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        Fn = Fn / np.where(fro > 0, fro, 1.0)[:, None, None]
    if enforce_rank2:
        U, S, Vt = np.linalg.svd(Fn)
        S[:, 2] = 0.0
        Fn = (U * S[:, None, :]) @ Vt

    # Principal points in the normalised frame: the origin, kept general below (p = (0, 0, 1)).
    p1 = np.zeros((n, 3))
    p1[:, 2] = 1.0
    p2 = p1
    Itil = np.diag([1.0, 1.0, 0.0])
    FnT = np.swapaxes(Fn, 1, 2)

    e2 = _null_vector_of_columns(Fn)  # F^T e2 = 0 (orthogonal to F's columns)
    e1 = _null_vector_of_columns(FnT)  # F e1 = 0 (orthogonal to F's rows)

    l2 = _cross_rows(e2, p2)  # p2^T [e2]x, (N,3)
    l1 = _cross_rows(e1, p1)  # p1^T [e1]x
    Fp1 = np.einsum("nij,nj->ni", Fn, p1)  # F p1
    FTp2 = np.einsum("nji,nj->ni", Fn, p2)  # F^T p2
    p2Fp1 = np.einsum("ni,ni->n", p2, Fp1)  # p2^T F p1 = p1^T F^T p2

    IFp1 = Fp1 @ Itil  # I~ F p1 (I~ symmetric)
    IFTp2 = FTp2 @ Itil  # I~ F^T p2
    num1 = -np.einsum("ni,ni->n", l2, IFp1) * p2Fp1
    # p2^T [e2]x I~ F I~ F^T p2 = l2 . (I~ F I~ (F^T p2))
    den1 = np.einsum("ni,ni->n", l2, np.einsum("ij,njk,nk->ni", Itil, Fn, IFTp2))
    num2 = -np.einsum("ni,ni->n", l1, IFTp2) * p2Fp1
    den2 = np.einsum("ni,ni->n", l1, np.einsum("ij,nkj,nk->ni", Itil, Fn, IFp1))

    with np.errstate(invalid="ignore", divide="ignore"):
        f1sq = np.where(den1 != 0, num1 / np.where(den1 != 0, den1, 1.0), np.nan) * s**2
        f2sq = np.where(den2 != 0, num2 / np.where(den2 != 0, den2, 1.0), np.nan) * s**2
    bad = ~finite | ~(fro > 0)
    f1sq[bad] = np.nan
    f2sq[bad] = np.nan
    return f1sq, f2sq


def bougnoux_batch(F: np.ndarray, pp1, pp2, *, enforce_rank2: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Focal lengths ``(f1, f2)`` for a stack of fundamental matrices (N, 3, 3).

    Each is NaN where its square is not positive (no real solution under the assumed camera model, e.g. a
    wrong principal point or noise near a degenerate configuration) or not finite.
    """
    f1sq, f2sq = bougnoux_squared_batch(F, pp1, pp2, enforce_rank2=enforce_rank2)
    with np.errstate(invalid="ignore"):
        f1 = np.where(f1sq > 0, np.sqrt(np.where(f1sq > 0, f1sq, 0.0)), np.nan)
        f2 = np.where(f2sq > 0, np.sqrt(np.where(f2sq > 0, f2sq, 0.0)), np.nan)
    return f1, f2


def bougnoux_focal_lengths(F: np.ndarray, pp1, pp2, *, enforce_rank2: bool = True) -> tuple[float, float]:
    """Focal lengths ``(f1, f2)`` in pixels of camera 1 and camera 2 from one fundamental matrix.

    Args:
        F: (3, 3), ``x2^T F x1 = 0`` in pixels.
        pp1, pp2: (2,) principal points in pixels.

    Returns:
        ``(f1, f2)`` as floats, each NaN where f^2 <= 0 or not finite.
    """
    F = np.asarray(F, dtype=np.float64)
    if F.shape != (3, 3):
        raise ValueError(f"F must have shape (3, 3), got {F.shape}")
    pp1 = np.asarray(pp1, dtype=np.float64)
    pp2 = np.asarray(pp2, dtype=np.float64)
    if pp1.shape != (2,) or pp2.shape != (2,):
        raise ValueError(f"pp1 and pp2 must have shape (2,), got {pp1.shape} and {pp2.shape}")
    f1, f2 = bougnoux_batch(F[None], pp1, pp2, enforce_rank2=enforce_rank2)
    return float(f1[0]), float(f2[0])
