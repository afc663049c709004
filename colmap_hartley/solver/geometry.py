"""Small geometry shared by the solver, robust F, calibration, the seed, the demo and the export.

Pure numpy. Conventions (COLMAP's): pixel coordinates with the centre of the top-left pixel at
(0.5, 0.5); ``x2^T F x1 = 0`` for a fundamental matrix (Hartley's Q) of image 1 -> image 2;
``cam_from_world`` rotations map world to camera coordinates, the camera looking along +z with
image x to the right and image y down; ``cam2_from_cam1`` = (R, t) means X2 = R X1 + t.
Shapes are given as [N, 2] (N points), [B, 3, 3] (a batch of matrices).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "eight_point",
    "epipolar_rows",
    "homogeneous",
    "intrinsics",
    "look_at",
    "normalising_transform",
    "project",
    "rank2",
    "robust_std",
    "rotation",
    "sampson_distances",
    "skew",
    "unit",
]

#: MAD -> standard deviation of a normal distribution.
MAD_TO_STD = 1.4826


def homogeneous(x: np.ndarray) -> np.ndarray:
    """[N, 2] -> [N, 3] with a last coordinate of 1."""
    return np.concatenate([x, np.ones((len(x), 1))], axis=1)


def intrinsics(f: float, pp) -> np.ndarray:
    """K = [[f, 0, px], [0, f, py], [0, 0, 1]]: square pixels, no skew."""
    return np.array([[f, 0.0, pp[0]], [0.0, f, pp[1]], [0.0, 0.0, 1.0]])


def skew(v: np.ndarray) -> np.ndarray:
    """[v]_x, so that skew(v) @ w == cross(v, w)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation(w: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation matrix of the axis-angle vector `w` [3] (angle |w| radians), to first
    order I + [w]_x below 1e-12 rad."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3) + skew(w)
    K = skew(w / theta)
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """cam_from_world rotation of a camera at `eye` looking at `target` (+z), whose image y axis
    points along -up (image down), x = y x z to the right. `up` must not be parallel to the view."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def project(K: np.ndarray, X_cam: np.ndarray) -> np.ndarray:
    """Pixels [N, 2] of camera-frame points X_cam [N, 3] (no check of the depth's sign)."""
    x = X_cam @ K.T
    return x[:, :2] / x[:, 2:3]


def normalising_transform(x: np.ndarray) -> np.ndarray:
    """Hartley's normalisation (PAMI 1997): T [3, 3] with T x_h centred on the centroid of x [N, 2]
    and at a mean distance sqrt(2) from it (identity scale when all points coincide)."""
    c = x.mean(axis=0)
    d = np.linalg.norm(x - c, axis=1).mean()
    s = np.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def rank2(F: np.ndarray) -> np.ndarray:
    """The closest rank-2 matrix in Frobenius norm of F [3, 3] or of each F [B, 3, 3]."""
    U, S, Vt = np.linalg.svd(F)
    S = S.copy()
    S[..., 2] = 0.0
    return (U * S[..., None, :]) @ Vt


def unit(F: np.ndarray) -> np.ndarray:
    """F [..., 3, 3] scaled to unit Frobenius norm."""
    return F / np.linalg.norm(F, axis=(-2, -1), keepdims=True)


def epipolar_rows(y1: np.ndarray, y2: np.ndarray) -> np.ndarray:
    """Rows [N, 9] of the linear system of eq. (8): (y2, 1)^T F (y1, 1) = 0 for points y1, y2 [N, 2],
    F flattened row-major."""
    return np.column_stack([y2[:, [0]] * y1, y2[:, [0]], y2[:, [1]] * y1, y2[:, [1]], y1, np.ones(len(y1))])


def eight_point(x1: np.ndarray, x2: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Linear least-squares F (x2^T F x1 = 0) from N >= 8 matches x1, x2 [N, 2], in Hartley-normalised
    coordinates, rank 2 enforced, unit Frobenius norm: [3, 3].

    `weights` [N] scales each equation (weighted least squares); weights [B, N] solve B weighted
    problems at once (e.g. bootstrap resample counts, through their normal equations) and give
    [B, 3, 3]. No check of N or of finiteness: callers validate their input.
    """
    T1, T2 = normalising_transform(x1), normalising_transform(x2)
    A = epipolar_rows(x1 @ T1[:2, :2].T + T1[:2, 2], x2 @ T2[:2, :2].T + T2[:2, 2])
    if weights is not None and np.ndim(weights) == 2:
        # Weighted normal equations [B, 9, 9] as one BLAS product: an einsum was most of the bootstrap
        # (docs/measurements.md, "The focal solver").
        M = (weights @ (A[:, :, None] * A[:, None, :]).reshape(len(A), 81)).reshape(-1, 9, 9)
        Fn = rank2(np.linalg.eigh(M)[1][:, :, 0].reshape(-1, 3, 3))
        return unit(np.einsum("ji,bjk,kl->bil", T2, Fn, T1))  # T2^T Fn T1
    if weights is not None:
        A = A * weights[:, None]
    Fn = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 3)
    return unit(T2.T @ rank2(Fn) @ T1)


def sampson_distances(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Signed Sampson distances (pixels) of matches x1, x2 [N, 2] to F [3, 3], or to each of a
    stack F [K, 3, 3] (then [K, N]). NaN where the gradient vanishes."""
    h1, h2 = homogeneous(x1), homogeneous(x2)
    Fx1 = np.einsum("...ij,nj->...ni", F, h1)
    Ftx2 = np.einsum("...ji,nj->...ni", F, h2)
    num = np.einsum("ni,...ni->...n", h2, Fx1)
    den = Fx1[..., 0] ** 2 + Fx1[..., 1] ** 2 + Ftx2[..., 0] ** 2 + Ftx2[..., 1] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / np.sqrt(den)


def robust_std(v: np.ndarray, centre: float | None = None) -> float:
    """1.4826 x the median absolute deviation of `v` from `centre` (default: its median): the
    standard deviation of normal data, barely moved by outliers."""
    c = np.median(v) if centre is None else centre
    return float(MAD_TO_STD * np.median(np.abs(v - c)))
