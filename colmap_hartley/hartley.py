"""Focal lengths and relative pose of two uncalibrated cameras: Hartley, ECCV 1992.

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
* Poses are COLMAP's `cam2_from_cam1`: X2 = R X1 + t with |t| = 1; 3D points are in camera 1's frame.

Status and conditioning
-----------------------
Every result carries a status (0 = ok; the codes are in `STATUS_NAMES`) and `conditioning`:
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

from dataclasses import dataclass

import numpy as np

STATUS_OK = 0
STATUS_INVALID = 1
STATUS_NO_REAL_ROOT = 2
STATUS_NEGATIVE_K2 = 3
STATUS_DEGENERATE = 4
STATUS_CHEIRALITY = 5
STATUS_NAMES: dict[int, str] = {
    STATUS_OK: "ok",
    STATUS_INVALID: "invalid input",
    STATUS_NO_REAL_ROOT: "no real root",
    STATUS_NEGATIVE_K2: "k^2 negative",
    STATUS_DEGENERATE: "degenerate: optical axes coplanar",
    STATUS_CHEIRALITY: "no pose puts the points in front of both cameras",
}

#: Below this conditioning the optical axes are coplanar to working precision (status degenerate).
#: It only catches configurations that are degenerate up to round-off; the pipeline applies its own,
#: noise-aware threshold on top.
DEFAULT_MIN_CONDITIONING = 1e-7
#: sigma3 / sigma2 of the normalised F above which it is not a fundamental matrix (status invalid).
RANK_TOLERANCE = 1e-6

# Eq. (9). E permutes and negates columns: V = W E is [-w2, w1, w3].
_E = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

# 2 x 2 minors of two rows of a 4 x 4 matrix, over the column pairs in this order. The complement of
# pair k is pair 5 - k; the signs are those of the Laplace expansion along two rows.
_PAIR_J = np.array([0, 0, 0, 1, 1, 2])
_PAIR_K = np.array([1, 2, 3, 2, 3, 3])
# The cofactor of column c is a 3 x 3 determinant over the other columns (i, j, k), expanded along
# one row: the minors of (j, k), (i, k), (i, j) of the two remaining rows.
_OTHER = np.array([[j for j in range(4) if j != c] for c in range(4)])
_PAIR_INDEX = {(int(j), int(k)): n for n, (j, k) in enumerate(zip(_PAIR_J, _PAIR_K))}
_OTHER_MINORS = np.array([[_PAIR_INDEX[(o[1], o[2])], _PAIR_INDEX[(o[0], o[2])], _PAIR_INDEX[(o[0], o[1])]]
                          for o in _OTHER.tolist()])
_COLUMN_SIGNS = np.array([1.0, -1.0, 1.0, -1.0])[:, None]

# Rows of M1 and Mx are the entries f11, f12, f21, f22 (eq. 23): their (p, q), 0-based.
_ROW_P = np.array([0, 0, 1, 1])
_ROW_Q = np.array([0, 1, 0, 1])
# The entries of f and g that eq. (25) reads: (3, 1), (3, 2), (1, 3), (2, 3), 0-based.
_ENTRY_P = np.array([2, 2, 0, 1])
_ENTRY_Q = np.array([0, 1, 2, 2])

_CHUNK = 4096  # batch items processed at once: the temporaries stay in cache


@dataclass(frozen=True)
class FocalResult:
    """Two focal lengths in pixels, with the status of their computation and its conditioning."""

    f1: float
    f2: float
    status: str
    conditioning: float

    @property
    def ok(self) -> bool:
        return self.status == STATUS_NAMES[STATUS_OK]


@dataclass(frozen=True)
class RelativePose:
    """Focal lengths, `cam2_from_cam1` = (R, t) with |t| = 1, and the triangulated points.

    When `status` is not "ok", the fields that could not be computed are None (focal lengths NaN).
    """

    f1: float
    f2: float
    R: np.ndarray | None  # [3, 3]
    t: np.ndarray | None  # [3]
    points3D: np.ndarray | None  # [N, 3] in camera 1's frame
    status: str
    conditioning: float
    F: np.ndarray | None  # [3, 3] the fundamental matrix used, unit Frobenius norm
    in_front: np.ndarray | None = None  # [N] bool: the point has positive depth in both cameras

    @property
    def ok(self) -> bool:
        return self.status == STATUS_NAMES[STATUS_OK]


# ---------------------------------------------------------------------------------------------
# Small linear algebra on many matrices at once, stored "structure of arrays": the batch axis is
# LAST (a vector is [3, N], a matrix [3, 3, N]), so that every operation runs over contiguous
# length-N rows. LAPACK's per-call overhead on 3 x 3 matrices would cost more than the algorithm.


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of [3, N] vectors."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


# Sums are written out term by term (not einsum or BLAS) so that every item's arithmetic is the same
# whatever the batch size: a batch gives exactly the numbers of single calls.
def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _frobenius2(G: np.ndarray) -> np.ndarray:
    return _dot(G[0], G[0]) + _dot(G[1], G[1]) + _dot(G[2], G[2])


def _signed_sum(t: np.ndarray) -> np.ndarray:
    """sum_k sign_k t[k] over the six column pairs, signs (+, -, +, +, -, +) of the Laplace expansion."""
    return ((t[0] - t[1]) + (t[2] + t[3])) + (t[5] - t[4])


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return v / np.where(n > 0, n, 1.0)


def _null_vector(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit null vector of rank-2 3 x 3 matrices ([3, 3, N], rows first) from the rows' cross products
    (the largest of the three), and the squared Frobenius norm of the cofactor matrix."""
    c01, c02, c12 = _cross(rows[0], rows[1]), _cross(rows[0], rows[2]), _cross(rows[1], rows[2])
    n01, n02, n12 = (_dot(c, c) for c in (c01, c02, c12))
    n = np.where(n01 >= np.maximum(n02, n12), c01, np.where(n02 >= n12, c02, c12))
    return _unit(n), n01 + n02 + n12


def _complement_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors b1, b2 with [b1, b2, n] a rotation (det +1): b1 = n x e for the axis e most
    orthogonal to n, b2 = n x b1."""
    a = np.abs(n)
    zero = np.zeros_like(n[0])
    ex = _cross(n, np.array([zero + 1, zero, zero]))
    ey = _cross(n, np.array([zero, zero + 1, zero]))
    ez = _cross(n, np.array([zero, zero, zero + 1]))
    b1 = _unit(np.where((a[0] <= a[1]) & (a[0] <= a[2]), ex, np.where(a[1] <= a[2], ey, ez)))
    return b1, _cross(n, b1)


def _svd_rank2(G: np.ndarray):
    """SVD G = U diag(r, s, 0) W^T of rank-2 matrices [3, 3, N] with det(U) = det(W) = +1.

    Closed form: the null vectors from cross products, then the 2 x 2 SVD of G restricted to their
    orthogonal complements. Returns U, r, s, W ([3, 3, N]: U[i, j] is row i, column j) and sigma3 /
    sigma2 as estimated from det(G).
    """
    w3, adj2 = _null_vector(G)  # G w3 = 0
    u3, _ = _null_vector(G.transpose(1, 0, 2))  # u3^T G = 0
    a1, a2 = _complement_basis(u3)
    b1, b2 = _complement_basis(w3)
    Gb1 = G[:, 0] * b1[0] + G[:, 1] * b1[1] + G[:, 2] * b1[2]
    Gb2 = G[:, 0] * b2[0] + G[:, 1] * b2[1] + G[:, 2] * b2[2]
    a, b, c, d = _dot(a1, Gb1), _dot(a1, Gb2), _dot(a2, Gb1), _dot(a2, Gb2)
    # 2 x 2 SVD [[a, b], [c, d]] = Rot(phi) diag(sx, sy) Rot(theta), from its conformal and
    # anti-conformal parts (sx >= |sy|).
    e_, f_, g_, h_ = (a + d) / 2, (a - d) / 2, (c + b) / 2, (c - b) / 2
    q, p = np.hypot(e_, h_), np.hypot(f_, g_)
    sx, sy = q + p, q - p
    alpha, beta = np.arctan2(g_, f_), np.arctan2(h_, e_)
    theta, phi = (beta - alpha) / 2, (beta + alpha) / 2
    cp, sp, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    flip = np.where(sy < 0, -1.0, 1.0)  # s = |sy|: the sign moves into U's 2nd column, and into u3
    U = np.stack([cp * a1 + sp * a2, flip * (cp * a2 - sp * a1), flip * u3], axis=1)  # keeps det +1
    W = np.stack([ct * b1 - st * b2, st * b1 + ct * b2, w3], axis=1)  # Rot(theta) = W2^T
    r, s = sx, np.abs(sy)
    det = _dot(G[0], _cross(G[1], G[2]))
    # ||adj G||_F^2 = s1^2 s2^2 + s1^2 s3^2 + s2^2 s3^2 and det = s1 s2 s3: s3/s2 ~ |det| s1 / ||adj||^2.
    rank_ratio = np.abs(det) * r / np.where(adj2 > 0, adj2, np.inf)
    return U, r, s, W, rank_ratio


def _minor_quadratics(A0, A1, B0, B1):
    """2 x 2 minors of the rows (A0 - x B0, A1 - x B1) ([4, N] each) over the column pairs, as
    quadratics c0 + c1 x + c2 x^2 ([6, N] each)."""
    j, k = _PAIR_J, _PAIR_K
    a0j, a0k, a1j, a1k = A0[j], A0[k], A1[j], A1[k]
    b0j, b0k, b1j, b1k = B0[j], B0[k], B1[j], B1[k]
    c0 = a0j * a1k - a0k * a1j
    c1 = b0k * a1j + a0k * b1j - a0j * b1k - b0j * a1k
    c2 = b0j * b1k - b0k * b1j
    return c0, c1, c2


def _cofactor_rows(row_a: np.ndarray, row_b: np.ndarray, minors: np.ndarray):
    """(-1)^c times the 3 x 3 determinants of columns != c expanded along row_a, resp. row_b, with the
    2 x 2 minors [6, N] of the two other rows: cofactor rows of a 4 x 4 matrix up to a row sign."""
    m = minors[_OTHER_MINORS]  # [4, 3, N]
    ra, rb = row_a[_OTHER], row_b[_OTHER]
    ca = (ra[:, 0] * m[:, 0] - ra[:, 1] * m[:, 1] + ra[:, 2] * m[:, 2]) * _COLUMN_SIGNS
    cb = (rb[:, 0] * m[:, 0] - rb[:, 1] * m[:, 1] + rb[:, 2] * m[:, 2]) * _COLUMN_SIGNS
    return ca, cb


# ---------------------------------------------------------------------------------------------
# Section 3.3, steps 2-7, on normalised matrices.


def _magnifications_squared(G: np.ndarray):
    """Hartley's k1^2 and k2^2 (k = 1 / f) of normalised rank-2 matrices G [3, 3, N].

    Returns (k1sq, k2sq, status [N] int8, rank_ratio).
    """
    n = G.shape[2]
    status = np.zeros(n, np.int8)
    # Step 2: Q = U D W^T with det(U) = det(W) = +1; r, s the two largest singular values; V = W E.
    U, r, s, W, rank_ratio = _svd_rank2(G)
    V = np.stack([-W[:, 1], W[:, 0], W[:, 2]], axis=1)
    # Step 3: M1 (eq. 23) and Mx (eq. 24), [4 rows, 4 columns, N].
    Up, Vq = U[_ROW_P], V[_ROW_Q]  # [4, 3, N]: U_p. and V_q. of each row
    u0, u1, u2, v0, v1, v2 = Up[:, 0], Up[:, 1], Up[:, 2], Vq[:, 0], Vq[:, 1], Vq[:, 2]
    rs = r * s
    M1 = np.stack([u0 * v2, u1 * v2, u2 * v2, r * u0 * v0 + s * u1 * v1], axis=1)
    Mx = np.stack([-s * u2 * v0, -r * u2 * v1, r * u1 * v1 + s * u0 * v0, rs * u2 * v2], axis=1)
    # p(x) = det(M1 - x Mx) = a1 x + a3 x^3, exactly, by the Laplace expansion along rows (1, 2):
    # every 2 x 2 minor of M1 - x Mx is a quadratic in x. (The coefficients of x^0, x^2 and x^4
    # vanish by the paper's three identities and are not needed.)
    t0, t1, t2 = _minor_quadratics(M1[0], M1[1], Mx[0], Mx[1])
    d0, d1, d2 = _minor_quadratics(M1[2], M1[3], Mx[2], Mx[3])
    a1 = _signed_sum(t0 * d1[::-1] + t1 * d0[::-1])
    a3 = _signed_sum(t1 * d2[::-1] + t2 * d1[::-1])
    # Step 4: the non-zero roots are +-sqrt(-a1 / a3); either gives the same k^2 (Prop. 5.3).
    with np.errstate(divide="ignore", invalid="ignore"):
        x2 = -a1 / a3
    real = np.isfinite(x2) & (x2 > 0)
    status[~real] = STATUS_NO_REAL_ROOT
    x = np.sqrt(np.where(real, x2, 1.0))
    # Step 5: (M1 - x Mx)(alpha, beta, gamma, 1)^T = 0 (eq. 22). Every row of the cofactor matrix of
    # a singular 4 x 4 matrix is in its null space: take the largest, built from the minors at x.
    A = M1 - x * Mx
    c1_, c0_ = _cofactor_rows(A[0], A[1], d0 + x * (d1 + x * d2))
    c3_, c2_ = _cofactor_rows(A[2], A[3], t0 + x * (t1 + x * t2))
    C = np.stack([c0_, -c1_, c2_, -c3_])  # [row j, column, N], row signs (-1)^j
    best = np.argmax(C[:, 0] * C[:, 0] + C[:, 1] * C[:, 1] + C[:, 2] * C[:, 2] + C[:, 3] * C[:, 3], axis=0)
    nv = np.take_along_axis(C, best[None, None, :], axis=0)[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha, beta, gamma = nv[0] / nv[3], nv[1] / nv[3], nv[2] / nv[3]
    # Step 6: f = U X V^T and g = U X* V^T with X of eq. (16) and X* of eq. (18); only the entries
    # that eq. (25) reads are formed.
    up, vq = U[_ENTRY_P], V[_ENTRY_Q]  # [4, 3, N]
    u0, u1, u2, v0, v1, v2 = up[:, 0], up[:, 1], up[:, 2], vq[:, 0], vq[:, 1], vq[:, 2]
    f = (alpha * u0 + beta * u1 + gamma * u2) * v2 + r * u0 * v0 + s * u1 * v1
    g = gamma * (s * u0 * v0 + r * u1 * v1) - u2 * (s * alpha * v0 + r * beta * v1 - rs * v2)
    # Step 7, eq. (25): k2^2 = x g31/f31 = x g32/f32 and k1^2 = f13/(x g13) = f23/(x g23). The two
    # expressions of each agree (Prop. 5.1); their least-squares combination stays defined when one
    # of the entries vanishes.
    with np.errstate(divide="ignore", invalid="ignore"):
        k2sq = x * (g[0] * f[0] + g[1] * f[1]) / (f[0] * f[0] + f[1] * f[1])
        k1sq = (f[2] * g[2] + f[3] * g[3]) / (x * (g[2] * g[2] + g[3] * g[3]))
    finite = np.isfinite(k1sq) & np.isfinite(k2sq) & (k1sq != 0) & (k2sq != 0)
    both_negative = finite & (k1sq < 0) & (k2sq < 0)
    mixed = finite & ((k1sq < 0) != (k2sq < 0))  # Prop. 5.2 rules this out but for round-off
    pending = status == STATUS_OK
    status[pending & both_negative] = STATUS_NEGATIVE_K2
    status[pending & (~finite | mixed)] = STATUS_DEGENERATE
    return k1sq, k2sq, status, rank_ratio


def _normalise(F: np.ndarray, pp1: np.ndarray, pp2: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """G = S T2^T F T1 S / |.| ([3, 3, N]): origin at the principal points, unit `scale`, unit norm.

    T moves the origin to the principal point (x_pixel = T x_centred), S = diag(scale, scale, 1),
    so that G's focal lengths are f / scale, of order 1.
    """
    G = F.copy()
    # F T1: column 3 += px1 column 1 + py1 column 2; then T2^T (F T1): the same on the rows.
    G[:, 2] += pp1[0] * G[:, 0] + pp1[1] * G[:, 1]
    G[2] += pp2[0] * G[0] + pp2[1] * G[1]
    G[:2, :2] *= scale * scale
    G[:2, 2] *= scale
    G[2, :2] *= scale
    norm = np.sqrt(_frobenius2(G))
    return G / np.where(norm > 0, norm, 1.0)


def _conditioning(G: np.ndarray) -> np.ndarray:
    """|p2^T G p1| of the normalised G: Bougnoux's vanishing factor, in [0, 1]."""
    return np.abs(G[2, 2])


def _focal_chunk(F, pp1, pp2, scale, min_conditioning, refine):
    """The batch solver on one chunk: F [3, 3, N], pp [2, N], scale [N] (all structure of arrays)."""
    valid = (
        np.all(np.isfinite(F), axis=(0, 1)) & np.all(np.isfinite(pp1), axis=0)
        & np.all(np.isfinite(pp2), axis=0) & np.isfinite(scale) & (scale > 0)
    )
    if not np.all(valid):  # placeholders keep the arithmetic quiet; these are reported invalid
        F = np.where(valid, F, np.eye(3)[:, :, None])
        pp1, pp2, scale = np.where(valid, pp1, 0.0), np.where(valid, pp2, 0.0), np.where(valid, scale, 1.0)
    with np.errstate(all="ignore"):
        G = _normalise(F, pp1, pp2, scale)
        valid &= _frobenius2(G) > 0.5  # F == 0
        conditioning = _conditioning(G)
        k1sq, k2sq, status, rank_ratio = _magnifications_squared(G)
        valid &= rank_ratio <= RANK_TOLERANCE
        ok = status == STATUS_OK
        if refine and np.any(ok):
            # "Greater numerical accuracy is obtained by repeating the computation of k1 and k2 after
            # replacing Q by Q'" (end of 3.2): Q' = K2 Q K1 with K = diag(1, 1, k) (step 8).
            k1, k2 = np.sqrt(np.where(ok, k1sq, 1.0)), np.sqrt(np.where(ok, k2sq, 1.0))
            Gp = G.copy()
            Gp[2] *= k2
            Gp[:, 2] *= k1
            Gp /= np.sqrt(_frobenius2(Gp))
            c1, c2, st2, _ = _magnifications_squared(Gp)
            better = ok & (st2 == STATUS_OK)  # the revision is optional: keep pass 1 if it fails
            k1sq = np.where(better, k1sq * c1, k1sq)
            k2sq = np.where(better, k2sq * c2, k2sq)
        status[conditioning < min_conditioning] = STATUS_DEGENERATE
        status[~valid] = STATUS_INVALID
        ok = status == STATUS_OK
        f1 = np.where(ok, scale / np.sqrt(np.where(ok, k1sq, 1.0)), np.nan)
        f2 = np.where(ok, scale / np.sqrt(np.where(ok, k2sq, 1.0)), np.nan)
    conditioning = np.where(valid, conditioning, 0.0)
    return f1, f2, status, conditioning


def _points_batch(pp, n: int, name: str) -> np.ndarray:
    pp = np.asarray(pp, dtype=float)
    if pp.shape == (2,):
        return np.broadcast_to(pp, (n, 2))
    if pp.shape != (n, 2):
        raise ValueError(f"{name} must have shape (2,) or ({n}, 2), got {pp.shape}")
    return pp


def focal_lengths_batch(
    F: np.ndarray,
    pp1,
    pp2,
    *,
    scale=None,
    min_conditioning: float = DEFAULT_MIN_CONDITIONING,
    refine: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Hartley's focal lengths (section 3.3, steps 2-7) of many fundamental matrices at once.

    Args:
        F: [N, 3, 3] fundamental matrices, x2^T F x1 = 0 in pixels (any scale and sign).
        pp1, pp2: principal points in pixels, [2] for all or [N, 2].
        scale: [N] or scalar, the unit of the normalised coordinates (default: the mean distance of
            the two principal points from the origin, at least 1). Results do not depend on it
            beyond round-off; it makes the algebra well conditioned.
        min_conditioning: conditioning below which a pair is reported degenerate.
        refine: repeat the computation on Q' = K2 Q K1 (end of section 3.2).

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
    if scale is None:
        with np.errstate(invalid="ignore"):
            scale = np.maximum(0.5 * (np.hypot(pp1[:, 0], pp1[:, 1]) + np.hypot(pp2[:, 0], pp2[:, 1])), 1.0)
        scale = np.where(np.isfinite(scale), scale, 1.0)
    scale = np.broadcast_to(np.asarray(scale, dtype=float), (n,))
    out = [np.empty(n), np.empty(n), np.empty(n, np.int8), np.empty(n)]
    for lo in range(0, n, _CHUNK):
        sl = slice(lo, lo + _CHUNK)
        soa = (np.ascontiguousarray(F[sl].transpose(1, 2, 0)), np.ascontiguousarray(pp1[sl].T),
               np.ascontiguousarray(pp2[sl].T), np.ascontiguousarray(scale[sl]))
        for o, v in zip(out, _focal_chunk(*soa, min_conditioning, refine)):
            o[sl] = v
    return out[0], out[1], out[2], out[3]


def focal_lengths(F, pp1, pp2, *, scale=None, min_conditioning: float = DEFAULT_MIN_CONDITIONING,
                  refine: bool = True) -> FocalResult:
    """Hartley's two focal lengths from one fundamental matrix (see `focal_lengths_batch`).

    Never raises on bad values (NaN, inf, zero, rank 3): they come back as a status.
    """
    F = np.asarray(F, dtype=float)
    if F.shape != (3, 3):
        raise ValueError(f"F must have shape (3, 3), got {F.shape}")
    pp1, pp2 = np.asarray(pp1, float).reshape(1, 2), np.asarray(pp2, float).reshape(1, 2)
    f1, f2, status, cond = focal_lengths_batch(
        F[None], pp1, pp2, scale=None if scale is None else [scale],
        min_conditioning=min_conditioning, refine=refine,
    )
    return FocalResult(float(f1[0]), float(f2[0]), STATUS_NAMES[int(status[0])], float(cond[0]))


# ---------------------------------------------------------------------------------------------
# Steps 1 and 8-10: the linear F, the calibrated factorisation (section 2.3), triangulation.


def _check_correspondences(x1, x2) -> tuple[np.ndarray, np.ndarray]:
    x1, x2 = np.asarray(x1, dtype=float), np.asarray(x2, dtype=float)
    if x1.ndim != 2 or x1.shape[1] != 2 or x1.shape != x2.shape:
        raise ValueError(f"x1 and x2 must both have shape (N, 2), got {x1.shape} and {x2.shape}")
    return x1, x2


def _hartley_normalisation(x: np.ndarray) -> np.ndarray:
    """Similarity T with T x: centroid at 0, mean distance sqrt(2) (Hartley, PAMI 1997)."""
    c = x.mean(axis=0)
    d = np.mean(np.linalg.norm(x - c, axis=1))
    k = np.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[k, 0.0, -k * c[0]], [0.0, k, -k * c[1]], [0.0, 0.0, 1.0]])


def _linear_epipolar(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Least-squares Q of eq. (8)/(13) from N >= 8 homogeneous-normalised points, rank 2 enforced."""
    a = np.column_stack([x2[:, [0]] * x1, x2[:, [0]], x2[:, [1]] * x1, x2[:, [1]], x1, np.ones(len(x1))])
    Q = np.linalg.svd(a)[2][-1].reshape(3, 3)
    u, d, vt = np.linalg.svd(Q)
    return u @ np.diag([d[0], d[1], 0.0]) @ vt


def fundamental_8point(x1, x2) -> np.ndarray:
    """Step 1: F with x2^T F x1 = 0 by linear least squares on N >= 8 matches, in normalised
    coordinates (Hartley 1997), rank 2 enforced, unit Frobenius norm. Raises ValueError on fewer
    than 8 matches or non-finite input."""
    x1, x2 = _check_correspondences(x1, x2)
    if len(x1) < 8:
        raise ValueError(f"the linear fundamental matrix needs at least 8 matches, got {len(x1)}")
    if not (np.all(np.isfinite(x1)) and np.all(np.isfinite(x2))):
        raise ValueError("the matches contain NaN or inf")
    T1, T2 = _hartley_normalisation(x1), _hartley_normalisation(x2)
    h = lambda T, x: x @ T[:2, :2].T + T[:2, 2]  # noqa: E731
    F = T2.T @ _linear_epipolar(h(T1, x1), h(T2, x2)) @ T1
    return F / np.linalg.norm(F)


def _rays(K: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Normalised camera coordinates (z = 1) of pixels x [N, 2]."""
    return np.column_stack([x, np.ones(len(x))]) @ np.linalg.inv(K).T


def triangulate(R: np.ndarray, t: np.ndarray, y1: np.ndarray, y2: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation in camera 1's frame from normalised rays y1, y2 [N, 3]
    of cameras P1 = (I | 0) and P2 = (R | t)."""
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([R, t[:, None]])
    A = np.stack([
        y1[:, 0, None] * P1[2] - P1[0], y1[:, 1, None] * P1[2] - P1[1],
        y2[:, 0, None] * P2[2] - P2[0], y2[:, 1, None] * P2[2] - P2[1],
    ], axis=1)
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    Xh = np.linalg.svd(A)[2][:, -1]
    return Xh[:, :3] / Xh[:, 3:4]


def _depths(R, t, y1, y2):
    """Depths (l1, l2) with l1 R y1 + t ~ l2 y2 in the least-squares sense: cheap cheirality."""
    a = y1 @ R.T  # R y1
    aa, bb, ab = np.sum(a * a, 1), np.sum(y2 * y2, 1), np.sum(a * y2, 1)
    at, bt = a @ t, y2 @ t
    det = ab * ab - aa * bb
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = (bb * at - ab * bt) / det
        l2 = (ab * at - aa * bt) / det
    return l1, l2


def pose_from_essential(E: np.ndarray, y1: np.ndarray, y2: np.ndarray):
    """Section 2.3 steps 2-3 (and 3.3 steps 9-10): the four (R, t) of E = U D V^T, and the one that
    puts the most points in front of both cameras. Returns (R, t, points3D, in_front) or None."""
    U, _, Vt = np.linalg.svd(E)
    U = U * np.sign(np.linalg.det(U))  # det +1: the candidates are rotations
    Vt = Vt * np.sign(np.linalg.det(Vt))
    best, best_count = None, 0
    for R in (U @ _E @ Vt, U @ _E.T @ Vt):
        for t in (U[:, 2], -U[:, 2]):
            l1, l2 = _depths(R, t, y1, y2)
            count = int(np.sum((l1 > 0) & (l2 > 0)))
            if count > best_count:
                best, best_count = (R, t), count
    if best is None:
        return None
    R, t = best
    X = triangulate(R, t, y1, y2)
    in_front = (X[:, 2] > 0) & ((X @ R.T + t)[:, 2] > 0)
    return R, t, X, in_front


def _intrinsics(f: float, pp) -> np.ndarray:
    return np.array([[f, 0.0, pp[0]], [0.0, f, pp[1]], [0.0, 0.0, 1.0]])


def _failed(status: int, conditioning: float, F, f1=np.nan, f2=np.nan) -> RelativePose:
    return RelativePose(f1, f2, None, None, None, STATUS_NAMES[status], conditioning, F)


def pose_from_fundamental(F, K1, K2, x1, x2, *, conditioning: float = np.nan) -> RelativePose:
    """Steps 8-10: Q' = K2^T F K1 (Hartley's K2 Q K1), its factorisation, cheirality, points."""
    x1, x2 = _check_correspondences(x1, x2)
    K1, K2, F = np.asarray(K1, float), np.asarray(K2, float), np.asarray(F, float)
    E = K2.T @ F @ K1
    y1, y2 = _rays(K1, x1), _rays(K2, x2)
    pose = pose_from_essential(E / np.linalg.norm(E), y1, y2)
    f1, f2 = float(K1[0, 0]), float(K2[0, 0])
    if pose is None:
        return _failed(STATUS_CHEIRALITY, conditioning, F, f1, f2)
    R, t, X, in_front = pose
    return RelativePose(f1, f2, R, t, X, "ok", conditioning, F, in_front)


def calibrated_relative_pose(x1, x2, K1, K2) -> RelativePose:
    """Section 2.3: relative pose of two calibrated cameras from N >= 8 matches (pixels).

    Q of eq. (8) is estimated linearly in normalised camera coordinates, then factorised.
    """
    x1, x2 = _check_correspondences(x1, x2)
    K1, K2 = np.asarray(K1, float), np.asarray(K2, float)
    y1, y2 = _rays(K1, x1), _rays(K2, x2)
    if len(x1) < 8 or not (np.all(np.isfinite(y1)) and np.all(np.isfinite(y2))):
        return _failed(STATUS_INVALID, np.nan, None, float(K1[0, 0]), float(K2[0, 0]))
    E = _linear_epipolar(y1[:, :2], y2[:, :2])
    F = np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)
    return pose_from_fundamental(F / np.linalg.norm(F), K1, K2, x1, x2)


def uncalibrated_relative_pose(x1, x2, pp1, pp2, *, scale=None,
                               min_conditioning: float = DEFAULT_MIN_CONDITIONING) -> RelativePose:
    """Section 3.3 in full: focal lengths, `cam2_from_cam1` and structure from N >= 8 matches.

    Step 1 is the normalised linear F (not robust: for real matches estimate F robustly with
    `colmap_hartley.fundamental` and call `focal_lengths` and `pose_from_fundamental`).
    """
    x1, x2 = _check_correspondences(x1, x2)
    if len(x1) < 8 or not (np.all(np.isfinite(x1)) and np.all(np.isfinite(x2))):
        return _failed(STATUS_INVALID, 0.0, None)
    F = fundamental_8point(x1, x2)
    res = focal_lengths(F, pp1, pp2, scale=scale, min_conditioning=min_conditioning)
    if not res.ok:
        code = next(k for k, v in STATUS_NAMES.items() if v == res.status)
        return _failed(code, res.conditioning, F)
    K1, K2 = _intrinsics(res.f1, pp1), _intrinsics(res.f2, pp2)
    return pose_from_fundamental(F, K1, K2, x1, x2, conditioning=res.conditioning)
