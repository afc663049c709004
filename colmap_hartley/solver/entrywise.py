"""The solver's arithmetic, written once for a batch and for single calls, and the closed-form SVD of
rank-2 3 x 3 matrices (step 2 of Hartley's section 3.3) in that arithmetic. Pure numpy.

A matrix is a tuple of its entries, row-major, and every entry is either a numpy array over the
batch (the batch axis, contiguous) or a Python float (a single call). Only + - * /, sqrt, abs,
copysign, comparisons and selections appear, which are correctly rounded or exact both in numpy and
in Python: a batch gives exactly the numbers of single calls. No stacking, gathering or reduction
(their order of summation could depend on the batch size), and the per-item cost of a single call
is that of Python float arithmetic instead of numpy's per-call overhead.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ArrayOps", "FloatOps", "frobenius2", "svd_rank2"]


class ArrayOps:
    """The primitives on numpy arrays (used under np.errstate(all="ignore"))."""

    where = staticmethod(np.where)
    sqrt = staticmethod(np.sqrt)
    div = staticmethod(np.true_divide)
    copysign = staticmethod(np.copysign)
    maximum = staticmethod(np.maximum)
    isfinite = staticmethod(np.isfinite)
    any = staticmethod(np.any)
    all = staticmethod(np.all)


def _float_div(a: float, b: float) -> float:
    """a / b with IEEE semantics (numpy's): +-inf or NaN when b == 0."""
    try:
        return a / b
    except ZeroDivisionError:
        if a != a or a == 0.0:
            return math.nan
        return math.copysign(math.inf, a) * math.copysign(1.0, b)


class FloatOps:
    """The same primitives on Python floats, with numpy's results for NaN, inf and division by 0."""

    @staticmethod
    def where(c, a, b):
        return a if c else b

    @staticmethod
    def sqrt(x: float) -> float:
        return math.sqrt(x) if x >= 0.0 else math.nan  # NaN stays NaN, -0.0 stays -0.0

    @staticmethod
    def maximum(a: float, b: float) -> float:
        return a if (a >= b or a != a) else b  # NaN propagates, as np.maximum

    div = staticmethod(_float_div)
    copysign = staticmethod(math.copysign)
    isfinite = staticmethod(math.isfinite)
    any = staticmethod(bool)
    all = staticmethod(bool)


#: Added to the half-angle norms of the 2 x 2 SVD: zero (by rounding) unless the singular values
#: are equal to ~1e-135, where it picks a rotation (any is valid) instead of dividing 0 by 0.
_TINY = 1e-150


def _unit3(x, y, z, nsq, ops):
    """(x, y, z) / sqrt(nsq), nsq its squared norm; left as it is when 0."""
    n = ops.sqrt(nsq)
    n = ops.where(n > 0, n, 1.0)
    return x / n, y / n, z / n


def _null_vectors(G, ops):
    """Unit right and left null vectors w3, u3 of rank-2 3 x 3 matrices (G w3 = 0, u3^T G = 0) from
    the cross products of the rows, resp. columns (the largest of the three), and the squared
    Frobenius norm of the cofactor matrix. The column cross products are the row cross products'
    entries: both come from the 9 cofactors."""
    maximum, where = ops.maximum, ops.where
    g00, g01, g02, g10, g11, g12, g20, g21, g22 = G
    x0, x1, x2 = g01 * g12 - g02 * g11, g02 * g10 - g00 * g12, g00 * g11 - g01 * g10  # row0 x row1
    y0, y1, y2 = g01 * g22 - g02 * g21, g02 * g20 - g00 * g22, g00 * g21 - g01 * g20  # row0 x row2
    z0, z1, z2 = g11 * g22 - g12 * g21, g12 * g20 - g10 * g22, g10 * g21 - g11 * g20  # row1 x row2
    # col0 x col1 = (z2, -y2, x2), col0 x col2 = (-z1, y1, -x1), col1 x col2 = (z0, -y0, x0).
    qx0, qx1, qx2, qy0, qy1, qy2, qz0, qz1, qz2 = (
        x0 * x0, x1 * x1, x2 * x2, y0 * y0, y1 * y1, y2 * y2, z0 * z0, z1 * z1, z2 * z2)
    n01, n02, n12 = qx0 + qx1 + qx2, qy0 + qy1 + qy2, qz0 + qz1 + qz2
    m01, m02, m12 = qz2 + qy2 + qx2, qz1 + qy1 + qx1, qz0 + qy0 + qx0
    adj2 = n01 + n02 + n12
    # Right: the largest of the row cross products (its squared norm is the largest norm).
    big = maximum(n02, n12)
    first, second = n01 >= big, n02 >= n12
    w3 = _unit3(where(first, x0, where(second, y0, z0)), where(first, x1, where(second, y1, z1)),
                where(first, x2, where(second, y2, z2)), maximum(n01, big), ops)
    # Left: the largest of the column cross products.
    big = maximum(m02, m12)
    first, second = m01 >= big, m02 >= m12
    u3 = _unit3(where(first, z2, where(second, -z1, z0)), where(first, -y2, where(second, y1, -y0)),
                where(first, x2, where(second, -x1, x0)), maximum(m01, big), ops)
    return w3, u3, adj2, (z0, z1, z2)


def _complement_basis(n, ops):
    """Unit vectors b1, b2 with [b1, b2, n] a rotation (det +1), n a unit vector: the branchless
    basis of Duff et al. (JCGT 2017), accurate for every n (|sign + n3| >= 1)."""
    n0, n1, n2 = n
    sign = ops.copysign(1.0, n2)
    a = -1.0 / (sign + n2)
    b = n0 * n1 * a
    sn0 = sign * n0
    return (1.0 + sn0 * n0 * a, sign * b, -sn0), (b, sign + n1 * n1 * a, -n1)


def _half_angle(x, y, m, ops):
    """cos and sin of atan2(y, x) / 2 (in [-pi/2, pi/2]) given m = |(x, y)|, without cancellation:
    they are proportional to (m + x, y) and, for x < 0, to (|y|, sign(y) (m - x))."""
    where = ops.where
    P = (m + abs(x)) + _TINY
    pos = x >= 0
    t = ops.sqrt(P * P + y * y)
    return where(pos, P, abs(y)) / t, where(pos, y, ops.copysign(P, y)) / t


def svd_rank2(G, ops, need_rank: bool):
    """SVD G = U diag(r, s, 0) W^T of rank-2 3 x 3 matrices with det(U) = det(W) = +1.

    Closed form: the null vectors from cross products, then the 2 x 2 SVD of G restricted to their
    orthogonal complements. Returns U and V = W E (eq. 9) as 9-tuples (row-major), r, s and
    sigma3 / sigma2 as estimated from det(G) (None unless need_rank).
    """
    sqrt = ops.sqrt
    g00, g01, g02, g10, g11, g12, g20, g21, g22 = G
    w3, u3, adj2, c12 = _null_vectors(G, ops)
    (a10, a11, a12), (a20, a21, a22) = _complement_basis(u3, ops)
    (b10, b11, b12), (b20, b21, b22) = _complement_basis(w3, ops)
    # G b1, G b2, then the 2 x 2 matrix [[a, b], [c, d]] = [a1, a2]^T G [b1, b2].
    h0, h1, h2 = g00 * b10 + g01 * b11 + g02 * b12, g10 * b10 + g11 * b11 + g12 * b12, g20 * b10 + g21 * b11 + g22 * b12
    k0, k1, k2 = g00 * b20 + g01 * b21 + g02 * b22, g10 * b20 + g11 * b21 + g12 * b22, g20 * b20 + g21 * b21 + g22 * b22
    a, b = a10 * h0 + a11 * h1 + a12 * h2, a10 * k0 + a11 * k1 + a12 * k2
    c, d = a20 * h0 + a21 * h1 + a22 * h2, a20 * k0 + a21 * k1 + a22 * k2
    del h0, h1, h2, k0, k1, k2
    # 2 x 2 SVD [[a, b], [c, d]] = Rot(phi) diag(sx, sy) Rot(theta), from its conformal and
    # anti-conformal parts (sx >= |sy|): with alpha = atan2(g_, f_) and beta = atan2(h_, e_),
    # theta = (beta - alpha) / 2 and phi = (beta + alpha) / 2, whose cosines and sines are formed
    # from those of the half angles (exactly these angles: no trigonometric function needed).
    e_, f_, g_, h_ = (a + d) * 0.5, (a - d) * 0.5, (c + b) * 0.5, (c - b) * 0.5
    q, p = sqrt(e_ * e_ + h_ * h_), sqrt(f_ * f_ + g_ * g_)
    sx, sy = q + p, q - p
    ca, sa = _half_angle(f_, g_, p, ops)  # alpha / 2
    cb, sb = _half_angle(e_, h_, q, ops)  # beta / 2
    cp, sp = cb * ca - sb * sa, sb * ca + cb * sa
    ct, st = cb * ca + sb * sa, sb * ca - cb * sa
    flip = ops.where(sy < 0, -1.0, 1.0)  # s = |sy|: the sign moves into U's 2nd column, and into u3
    fcp, fsp, mst = flip * cp, flip * sp, -st
    # U = [cp a1 + sp a2, flip (cp a2 - sp a1), flip u3] keeps det +1; W = [ct b1 - st b2,
    # st b1 + ct b2, w3] (Rot(theta) = W2^T) and V = W E = [-w2, w1, w3].
    U = (cp * a10 + sp * a20, fcp * a20 - fsp * a10, flip * u3[0],
         cp * a11 + sp * a21, fcp * a21 - fsp * a11, flip * u3[1],
         cp * a12 + sp * a22, fcp * a22 - fsp * a12, flip * u3[2])
    V = (mst * b10 - ct * b20, ct * b10 - st * b20, w3[0],
         mst * b11 - ct * b21, ct * b11 - st * b21, w3[1],
         mst * b12 - ct * b22, ct * b12 - st * b22, w3[2])
    r, s = sx, abs(sy)
    rank_ratio = None
    if need_rank:
        det = g00 * c12[0] + g01 * c12[1] + g02 * c12[2]  # row0 . (row1 x row2)
        # ||adj G||_F^2 = s1^2 s2^2 + s1^2 s3^2 + s2^2 s3^2 and det = s1 s2 s3: s3/s2 ~ |det| s1 / ||adj||^2.
        rank_ratio = abs(det) * r / ops.where(adj2 > 0, adj2, math.inf)
    return U, V, r, s, rank_ratio



def frobenius2(G):
    """The squared Frobenius norm of 3 x 3 matrices G (9-tuples)."""
    g00, g01, g02, g10, g11, g12, g20, g21, g22 = G
    return ((g00 * g00 + g01 * g01 + g02 * g02) + (g10 * g10 + g11 * g11 + g12 * g12)
            + (g20 * g20 + g21 * g21 + g22 * g22))
