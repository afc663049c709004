"""The focal lengths of two uncalibrated cameras from their fundamental matrix: Hartley, ECCV 1992.

R. I. Hartley, "Estimation of Relative Camera Positions for Uncalibrated Cameras" (the paper is in
shared/paper/hartley-1992.md). Equation numbers below are the paper's. Pure numpy, no pycolmap.

Conventions
-----------
* `F` is Hartley's Q in pixels: x2^T F x1 = 0 for homogeneous pixel coordinates x1 (image 1) and
  x2 (image 2); COLMAP's pixel convention (centre of the top-left pixel at (0.5, 0.5)) is fine as
  long as the principal points are given in the same convention.
* The principal points are known (the image centres by default in the pipeline); only the two
  focal lengths ("magnifications") are unknown, as in the paper: K = diag(f, f, 1) after shifting
  the origin to the principal point, i.e. Hartley's K = diag(1, 1, k) with k = 1 / f.
* The relative pose and the points (section 2.3, steps 1 and 8-10) are in `colmap_hartley.solver.pose`;
  the entrywise arithmetic and the rank-2 SVD of step 2 in `colmap_hartley.solver.entrywise`.

Status and conditioning
-----------------------
Every result carries a `Status` (the batch functions return its code, 0 = ok) and `conditioning`:
|p2^T G p1|, where G is F with the origin moved to the principal points, coordinates divided by
`scale` (by default the mean distance of the principal points from the pixel origin: the
half-diagonal of images whose principal point is the centre) and unit Frobenius norm, and p1 = p2 =
(0, 0, 1) are the principal points. It lies in [0, 1], and it is at most the distance (in units of
`scale`) of either principal point from the epipolar line of the other's. It is 0 exactly when the
optical axes are coplanar (they intersect, are parallel, or coincide as in forward motion, where
that epipolar line is not even defined): the configuration in which two focal lengths cannot be
recovered from F (Bougnoux's formula has this factor in its numerators). Near 0 the focal lengths are
unstable before they become impossible; callers choose how much they trust a pair from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from colmap_hartley.solver.entrywise import ArrayOps, FloatOps, frobenius2, svd_rank2


class Status(StrEnum):
    """Outcome of the solver for one F: the solver layer's whole vocabulary. The batch functions
    return its `code` (int8 arrays); `Status.from_code` maps back."""

    OK = "ok"
    INVALID = "invalid input"  # NaN, inf, zero or rank-3 F, bad principal point or scale
    NO_REAL_ROOT = "no real root"  # step 4: -a1 / a3 < 0
    NEGATIVE_K2 = "k^2 negative"  # step 7: k1^2, k2^2 < 0
    DEGENERATE = "degenerate: optical axes coplanar"
    CHEIRALITY = "no pose puts the points in front of both cameras"

    @property
    def code(self) -> int:
        return _CODES[self]

    @classmethod
    def from_code(cls, code) -> Status:
        return _MEMBERS[int(code)]


_MEMBERS = tuple(Status)
_CODES = {m: i for i, m in enumerate(_MEMBERS)}
# The codes as plain ints, for the batch arithmetic.
STATUS_OK, STATUS_INVALID, STATUS_NO_REAL_ROOT, STATUS_NEGATIVE_K2, STATUS_DEGENERATE, STATUS_CHEIRALITY = range(6)
STATUS_NAMES: dict[int, Status] = dict(enumerate(_MEMBERS))

#: Below this conditioning the optical axes are coplanar to working precision (status degenerate).
#: It only catches configurations that are degenerate up to round-off; the pipeline applies its own,
#: noise-aware threshold on top.
DEFAULT_MIN_CONDITIONING = 1e-7
#: sigma3 / sigma2 of the normalised F above which it is not a fundamental matrix (status invalid).
RANK_TOLERANCE = 1e-6

_CHUNK = 4096  # batch items processed at once: the temporaries stay in cache (L2)


@dataclass(frozen=True)
class FocalResult:
    """Two focal lengths in pixels, with the status of their computation and its conditioning."""

    f1: float
    f2: float
    status: Status
    conditioning: float

    @property
    def ok(self) -> bool:
        return self.status is Status.OK


# ---------------------------------------------------------------------------------------------
# Section 3.3, steps 3-5: the determinant of M1 - x Mx (eqs. 22-24) from 2 x 2 minors.

# Column pairs (j, k) of a 4 x 4 matrix, in this order; the complement of pair n is pair 5 - n,
# and the signs of the Laplace expansion along two rows are (+, -, +, +, -, +).
_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def _minor_quadratics(A0, A1, B0, B1):
    """2 x 2 minors of the rows (A0 - x B0, A1 - x B1) (4-tuples) over the column pairs, as
    quadratics c0 + c1 x + c2 x^2 (three 6-tuples). A0 and A1 are rows (p, 0) and (p, 1) of M1: their
    first three columns, v_q3 U_p., are proportional, so the constant terms of the pairs among them
    vanish exactly (None)."""
    c0, c1, c2 = [], [], []
    for j, k in _PAIRS:
        a0j, a0k, a1j, a1k, b0j, b0k, b1j, b1k = A0[j], A0[k], A1[j], A1[k], B0[j], B0[k], B1[j], B1[k]
        c0.append(a0j * a1k - a0k * a1j if k == 3 else None)
        c1.append(b0k * a1j + a0k * b1j - a0j * b1k - b0j * a1k)
        c2.append(b0j * b1k - b0k * b1j)
    return c0, c1, c2


def _minors(A0, A1):
    """2 x 2 minors of the rows A0, A1 (4-tuples) over the column pairs (a 6-tuple)."""
    return [A0[j] * A1[k] - A0[k] * A1[j] for j, k in _PAIRS]


def _signed_sum(e):
    """sum_n sign_n e[n] over the six column pairs, signs (+, -, +, +, -, +) of the Laplace expansion."""
    return ((e[0] - e[1]) + (e[2] + e[3])) + (e[5] - e[4])


def _cofactor_row(row, m):
    """The 3 x 3 determinants over the columns != c (c = 0..3) of `row` and the two rows whose 2 x 2
    minors are m (a 6-tuple, _PAIRS order), expanded along `row`: a cofactor row of a 4 x 4 matrix,
    up to the signs (-1)^(row + c)."""
    r0, r1, r2, r3 = row
    m01, m02, m03, m12, m13, m23 = m
    return (r1 * m23 - r2 * m13 + r3 * m12, r0 * m23 - r2 * m03 + r3 * m02,
            r0 * m13 - r1 * m03 + r3 * m01, r0 * m12 - r1 * m02 + r2 * m01)


# ---------------------------------------------------------------------------------------------
# Section 3.3, steps 2-7, on normalised matrices.


def _magnifications_squared(G, ops, need_rank: bool = True):
    """Hartley's k1^2 and k2^2 (k = 1 / f) of normalised rank-2 matrices G (9-tuple).

    Returns (k1sq, k2sq, status, rank_ratio); rank_ratio is None unless need_rank.
    """
    where, div, sqrt = ops.where, ops.div, ops.sqrt
    # Step 2: Q = U D W^T with det(U) = det(W) = +1; r, s the two largest singular values; V = W E.
    U, V, r, s, rank_ratio = svd_rank2(G, ops, need_rank)
    u00, u01, u02, u10, u11, u12, u20, u21, u22 = U
    v00, v01, v02, v10, v11, v12, v20, v21, v22 = V
    rs, mr, ms = r * s, -r, -s
    # Step 3: M1 (eq. 23) and Mx (eq. 24): their rows are the entries f11, f12, f21, f22, i.e.
    # (p, q) = (0, 0), (0, 1), (1, 0), (1, 1), 0-based, of U_p. and V_q.
    M1, Mx = [], []
    for up0, up1, up2 in ((u00, u01, u02), (u10, u11, u12)):
        ru0, su1, ru1, su0, msu2, mru2, rsu2 = r * up0, s * up1, r * up1, s * up0, ms * up2, mr * up2, rs * up2
        for vq0, vq1, vq2 in ((v00, v01, v02), (v10, v11, v12)):
            M1.append((up0 * vq2, up1 * vq2, up2 * vq2, ru0 * vq0 + su1 * vq1))
            Mx.append((msu2 * vq0, mru2 * vq1, ru1 * vq1 + su0 * vq0, rsu2 * vq2))
    # p(x) = det(M1 - x Mx) = a1 x + a3 x^3, exactly, by the Laplace expansion along rows (1, 2):
    # every 2 x 2 minor of M1 - x Mx is a quadratic in x. (The coefficients of x^0, x^2 and x^4
    # vanish by the paper's three identities and are not needed.)
    t0, t1, t2 = _minor_quadratics(M1[0], M1[1], Mx[0], Mx[1])
    d0, d1, d2 = _minor_quadratics(M1[2], M1[3], Mx[2], Mx[3])
    # The coefficients of x and x^3 of sum_n sign_n t_n(x) d_(5-n)(x); t0[n] = 0 for n = 0, 1, 3
    # and d0[5 - n] = 0 for n = 2, 4, 5 drop out of a1.
    a1 = _signed_sum([t1[0] * d0[5], t1[1] * d0[4], t0[2] * d1[3], t1[3] * d0[2], t0[4] * d1[1], t0[5] * d1[0]])
    a3 = _signed_sum([t1[n] * d2[5 - n] + t2[n] * d1[5 - n] for n in range(6)])
    del t0, t1, t2, d0, d1, d2
    # Step 4: the non-zero roots are +-sqrt(-a1 / a3); either gives the same k^2 (Prop. 5.3).
    x2 = div(-a1, a3)
    real = ops.isfinite(x2) & (x2 > 0)
    x = sqrt(where(real, x2, 1.0))
    # Step 5: (M1 - x Mx)(alpha, beta, gamma, 1)^T = 0 (eq. 22). Every row of the cofactor matrix of
    # a singular 4 x 4 matrix is in its null space: take the largest, built from the minors at x.
    A = [tuple(m - x * n for m, n in zip(m1, mx)) for m1, mx in zip(M1, Mx)]
    del M1, Mx
    tx, dx = _minors(A[0], A[1]), _minors(A[2], A[3])
    # Cofactor rows 1, 2 (from rows 2, 1 of A and the minors of rows 3, 4), rows 3, 4 (from rows 4,
    # 3 and the minors of rows 1, 2), up to signs that cancel in the ratios below.
    C = (_cofactor_row(A[1], dx), _cofactor_row(A[0], dx), _cofactor_row(A[3], tx), _cofactor_row(A[2], tx))
    del A, dx, tx
    n0, n1, n2, n3 = (c0 * c0 + c1 * c1 + c2 * c2 + c3 * c3 for c0, c1, c2, c3 in C)
    f01, f23 = n0 >= n1, n2 >= n3  # the first largest row, as argmax
    f = ops.maximum(n0, n1) >= ops.maximum(n2, n3)
    nv = [where(f, where(f01, c0, c1), where(f23, c2, c3)) for c0, c1, c2, c3 in zip(*C)]
    del C
    # The column signs (+, -, +, -) of the cofactors: (alpha, beta, gamma) = (-c0, c1, -c2) / c3.
    alpha, beta, gamma = div(-nv[0], nv[3]), div(nv[1], nv[3]), div(-nv[2], nv[3])
    # Step 6: f = U X V^T and g = U X* V^T with X of eq. (16) and X* of eq. (18); only the entries
    # that eq. (25) reads are formed: (3, 1), (3, 2), (1, 3), (2, 3), 0-based (p, q) below.
    sal, rbe = s * alpha, r * beta
    fs, gs = [], []
    for (up0, up1, up2), vqs in (((u20, u21, u22), ((v00, v01, v02), (v10, v11, v12))),
                                 ((u00, u01, u02), ((v20, v21, v22),)), ((u10, u11, u12), ((v20, v21, v22),))):
        lin, ru0, su1, su0, ru1 = alpha * up0 + beta * up1 + gamma * up2, r * up0, s * up1, s * up0, r * up1
        for vq0, vq1, vq2 in vqs:
            fs.append(lin * vq2 + ru0 * vq0 + su1 * vq1)
            gs.append(gamma * (su0 * vq0 + ru1 * vq1) - up2 * (sal * vq0 + rbe * vq1 - rs * vq2))
    f0, f1, f2, f3 = fs
    g0, g1, g2, g3 = gs
    # Step 7, eq. (25): k2^2 = x g31/f31 = x g32/f32 and k1^2 = f13/(x g13) = f23/(x g23). The two
    # expressions of each agree (Prop. 5.1); their least-squares combination stays defined when one
    # of the entries vanishes.
    k2sq = div(x * (g0 * f0 + g1 * f1), f0 * f0 + f1 * f1)
    k1sq = div(f2 * g2 + f3 * g3, x * (g2 * g2 + g3 * g3))
    isfinite = ops.isfinite
    finite = isfinite(k1sq) & isfinite(k2sq) & (k1sq != 0) & (k2sq != 0)
    neg1 = k1sq < 0
    same_sign = neg1 == (k2sq < 0)  # Prop. 5.2 rules out mixed signs but for round-off
    status = where(real, where(finite & same_sign, where(neg1, STATUS_NEGATIVE_K2, STATUS_OK), STATUS_DEGENERATE),
                   STATUS_NO_REAL_ROOT)
    return k1sq, k2sq, status, rank_ratio


def _normalise(F, px1, py1, px2, py2, scale, ops):
    """G = S T2^T F T1 S / |.| (9-tuple): origin at the principal points, unit `scale`, unit norm.

    T moves the origin to the principal point (x_pixel = T x_centred), S = diag(scale, scale, 1),
    so that G's focal lengths are f / scale, of order 1.
    """
    f00, f01, f02, f10, f11, f12, f20, f21, f22 = F
    # F T1: column 3 += px1 column 1 + py1 column 2; then T2^T (F T1): the same on the rows.
    f02, f12, f22 = f02 + (px1 * f00 + py1 * f01), f12 + (px1 * f10 + py1 * f11), f22 + (px1 * f20 + py1 * f21)
    f20, f21, f22 = f20 + (px2 * f00 + py2 * f10), f21 + (px2 * f01 + py2 * f11), f22 + (px2 * f02 + py2 * f12)
    s2 = scale * scale
    G = (f00 * s2, f01 * s2, f02 * scale, f10 * s2, f11 * s2, f12 * scale, f20 * scale, f21 * scale, f22)
    norm = ops.sqrt(frobenius2(G))
    norm = ops.where(norm > 0, norm, 1.0)
    return tuple(g / norm for g in G)


def _focal_solve(F, px1, py1, px2, py2, scale, min_conditioning, refine, ops):
    """The solver on one chunk (ops = ArrayOps, entries [N]) or one item (ops = FloatOps):
    F a 9-tuple, the principal points' coordinates and scale. Returns (f1, f2, status, conditioning)."""
    where, sqrt, isfinite = ops.where, ops.sqrt, ops.isfinite
    valid = (scale > 0) & isfinite(scale)
    for v in (px1, py1, px2, py2) + tuple(F):
        valid = valid & isfinite(v)
    if not ops.all(valid):  # placeholders keep the arithmetic quiet; these are reported invalid
        F = tuple(where(valid, v, 1.0 if i % 4 == 0 else 0.0) for i, v in enumerate(F))
        px1, py1, px2, py2 = (where(valid, v, 0.0) for v in (px1, py1, px2, py2))
        scale = where(valid, scale, 1.0)
    G = _normalise(F, px1, py1, px2, py2, scale, ops)
    valid = valid & (frobenius2(G) > 0.5)  # F == 0
    conditioning = abs(G[8])  # |p2^T G p1| of the normalised G: Bougnoux's vanishing factor, in [0, 1]
    k1sq, k2sq, status, rank_ratio = _magnifications_squared(G, ops)
    valid = valid & (rank_ratio <= RANK_TOLERANCE)
    ok = status == STATUS_OK
    if refine and ops.any(ok):
        # "Greater numerical accuracy is obtained by repeating the computation of k1 and k2 after
        # replacing Q by Q'" (end of 3.2): Q' = K2 Q K1 with K = diag(1, 1, k) (step 8).
        k1, k2 = sqrt(where(ok, k1sq, 1.0)), sqrt(where(ok, k2sq, 1.0))
        g00, g01, g02, g10, g11, g12, g20, g21, g22 = G
        Gp = (g00, g01, g02 * k1, g10, g11, g12 * k1, g20 * k2, g21 * k2, (g22 * k2) * k1)
        norm = sqrt(frobenius2(Gp))
        c1, c2, st2, _ = _magnifications_squared(tuple(ops.div(g, norm) for g in Gp), ops, need_rank=False)
        better = ok & (st2 == STATUS_OK)  # the revision is optional: keep pass 1 if it fails
        k1sq = where(better, k1sq * c1, k1sq)
        k2sq = where(better, k2sq * c2, k2sq)
    status = where(conditioning < min_conditioning, STATUS_DEGENERATE, status)
    status = where(valid, status, STATUS_INVALID)
    ok = status == STATUS_OK
    f1 = where(ok, scale / sqrt(where(ok, k1sq, 1.0)), math.nan)
    f2 = where(ok, scale / sqrt(where(ok, k2sq, 1.0)), math.nan)
    return f1, f2, status, where(valid, conditioning, 0.0)


def _points_batch(pp, n: int, name: str) -> np.ndarray:
    pp = np.asarray(pp, dtype=float)
    if pp.shape == (2,):
        return np.broadcast_to(pp, (n, 2))
    if pp.shape != (n, 2):
        raise ValueError(f"{name} must have shape (2,) or ({n}, 2), got {pp.shape}")
    return pp


def _default_scale(pp1: np.ndarray, pp2: np.ndarray) -> np.ndarray:
    """The mean distance of the principal points ([N, 2] each) from the pixel origin, at least 1."""
    with np.errstate(invalid="ignore"):
        scale = np.maximum(0.5 * (np.hypot(pp1[:, 0], pp1[:, 1]) + np.hypot(pp2[:, 0], pp2[:, 1])), 1.0)
    return np.where(np.isfinite(scale), scale, 1.0)


def focal_lengths_batch(
    F: np.ndarray,
    pp1,
    pp2,
    *,
    scale=None,
    min_conditioning: float = DEFAULT_MIN_CONDITIONING,
    refine: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Hartley's focal lengths (section 3.3, steps 2-7) of many fundamental matrices at once.

    Args:
        F: [N, 3, 3] fundamental matrices, x2^T F x1 = 0 in pixels (any scale and sign).
        pp1, pp2: principal points in pixels, [2] for all or [N, 2].
        scale: [N] or scalar, the unit of the normalised coordinates (default: the mean distance of
            the two principal points from the origin, at least 1). Results do not depend on it
            beyond round-off; it makes the algebra well conditioned.
        min_conditioning: conditioning below which a pair is reported degenerate.
        refine: repeat the computation on Q' = K2 Q K1 (end of section 3.2). Off by default: the
            paper calls it a correction of round-off only, and on noise-free F it buys nothing at
            half the throughput (docs/measurements.md, "The focal solver").

    Returns:
        f1, f2: [N] focal lengths in pixels (NaN where status != 0),
        status: [N] int8, 0 = ok, codes in STATUS_NAMES,
        conditioning: [N] (module docstring), finite.
    """
    F = np.asarray(F, dtype=float)
    if F.ndim != 3 or F.shape[1:] != (3, 3):
        raise ValueError(f"F must have shape (N, 3, 3), got {F.shape}")
    n = len(F)
    pp1, pp2 = _points_batch(pp1, n, "pp1"), _points_batch(pp2, n, "pp2")
    scale = _default_scale(pp1, pp2) if scale is None else np.asarray(scale, dtype=float)
    scale = np.broadcast_to(scale, (n,))
    out = [np.empty(n), np.empty(n), np.empty(n, np.int8), np.empty(n)]
    with np.errstate(all="ignore"):
        for lo in range(0, n, _CHUNK):
            sl = slice(lo, lo + _CHUNK)
            # Structure of arrays: every entry a contiguous row over the chunk.
            Fc = tuple(np.ascontiguousarray(F[sl].reshape(-1, 9).T))
            (px1, py1), (px2, py2) = np.ascontiguousarray(pp1[sl].T), np.ascontiguousarray(pp2[sl].T)
            res = _focal_solve(Fc, px1, py1, px2, py2, np.ascontiguousarray(scale[sl]), min_conditioning,
                               refine, ArrayOps)
            for o, v in zip(out, res):
                o[sl] = v
    return out[0], out[1], out[2], out[3]


def focal_lengths(F, pp1, pp2, *, scale=None, min_conditioning: float = DEFAULT_MIN_CONDITIONING,
                  refine: bool = False) -> FocalResult:
    """Hartley's two focal lengths from one fundamental matrix (see `focal_lengths_batch`).

    The same code as the batch, on Python floats: exactly the batch's numbers.
    Never raises on bad values (NaN, inf, zero, rank 3): they come back as a status.
    """
    F = np.asarray(F, dtype=float)
    if F.shape != (3, 3):
        raise ValueError(f"F must have shape (3, 3), got {F.shape}")
    pp1, pp2 = np.asarray(pp1, float).reshape(1, 2), np.asarray(pp2, float).reshape(1, 2)
    s = float(_default_scale(pp1, pp2)[0]) if scale is None else float(scale)
    (px1, py1), (px2, py2) = pp1[0].tolist(), pp2[0].tolist()
    f1, f2, status, cond = _focal_solve(tuple(F.ravel().tolist()), px1, py1, px2, py2, s, min_conditioning,
                                        refine, FloatOps)
    return FocalResult(f1, f2, Status.from_code(status), cond)
