"""Relative pose and structure of two cameras from a fundamental matrix: Hartley, ECCV 1992,
section 2.3 and steps 1 and 8-10 of section 3.3 (the linear F, the calibrated factorisation,
triangulation). Pure numpy.

Poses are COLMAP's `cam2_from_cam1`: X2 = R X1 + t with |t| = 1; 3D points are in camera 1's frame.
The focal lengths come from `colmap_hartley.solver.hartley`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmap_hartley.solver import geometry
from colmap_hartley.solver.hartley import DEFAULT_MIN_CONDITIONING, Status, focal_lengths

# Eq. (9). E permutes and negates columns: V = W E is [-w2, w1, w3].
_E = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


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
    status: Status
    conditioning: float
    F: np.ndarray | None  # [3, 3] the fundamental matrix used, unit Frobenius norm
    in_front: np.ndarray | None = None  # [N] bool: the point has positive depth in both cameras

    @property
    def ok(self) -> bool:
        return self.status is Status.OK



def _check_correspondences(x1, x2) -> tuple[np.ndarray, np.ndarray]:
    x1, x2 = np.asarray(x1, dtype=float), np.asarray(x2, dtype=float)
    if x1.ndim != 2 or x1.shape[1] != 2 or x1.shape != x2.shape:
        raise ValueError(f"x1 and x2 must both have shape (N, 2), got {x1.shape} and {x2.shape}")
    return x1, x2


def fundamental_8point(x1, x2) -> np.ndarray:
    """Step 1: F with x2^T F x1 = 0 by linear least squares on N >= 8 matches (eq. 8), in normalised
    coordinates (Hartley 1997), rank 2 enforced, unit Frobenius norm. Raises ValueError on fewer
    than 8 matches or non-finite input."""
    x1, x2 = _check_correspondences(x1, x2)
    if len(x1) < 8:
        raise ValueError(f"the linear fundamental matrix needs at least 8 matches, got {len(x1)}")
    if not (np.all(np.isfinite(x1)) and np.all(np.isfinite(x2))):
        raise ValueError("the matches contain NaN or inf")
    return geometry.eight_point(x1, x2)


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
    with np.errstate(divide="ignore", invalid="ignore"):  # a ray along the baseline: a point at infinity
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
    with np.errstate(invalid="ignore"):  # points at infinity are not in front
        in_front = (X[:, 2] > 0) & ((X @ R.T + t)[:, 2] > 0)
    return R, t, X, in_front


def _failed(status: Status, conditioning: float, F, f1=np.nan, f2=np.nan) -> RelativePose:
    return RelativePose(f1, f2, None, None, None, status, conditioning, F)


def pose_from_fundamental(F, K1, K2, x1, x2, *, conditioning: float = np.nan) -> RelativePose:
    """Steps 8-10: Q' = K2^T F K1 (Hartley's K2 Q K1), its factorisation, cheirality, points."""
    x1, x2 = _check_correspondences(x1, x2)
    K1, K2, F = np.asarray(K1, float), np.asarray(K2, float), np.asarray(F, float)
    E = K2.T @ F @ K1
    y1, y2 = _rays(K1, x1), _rays(K2, x2)
    pose = pose_from_essential(E / np.linalg.norm(E), y1, y2)
    f1, f2 = float(K1[0, 0]), float(K2[0, 0])
    if pose is None:
        return _failed(Status.CHEIRALITY, conditioning, F, f1, f2)
    R, t, X, in_front = pose
    return RelativePose(f1, f2, R, t, X, Status.OK, conditioning, F, in_front)


def calibrated_relative_pose(x1, x2, K1, K2) -> RelativePose:
    """Section 2.3: relative pose of two calibrated cameras from N >= 8 matches (pixels).

    Q of eq. (8) is estimated linearly in normalised camera coordinates, then factorised.
    """
    x1, x2 = _check_correspondences(x1, x2)
    K1, K2 = np.asarray(K1, float), np.asarray(K2, float)
    y1, y2 = _rays(K1, x1), _rays(K2, x2)
    if len(x1) < 8 or not (np.all(np.isfinite(y1)) and np.all(np.isfinite(y2))):
        return _failed(Status.INVALID, np.nan, None, float(K1[0, 0]), float(K2[0, 0]))
    E = geometry.eight_point(y1[:, :2], y2[:, :2])
    F = np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)
    return pose_from_fundamental(F / np.linalg.norm(F), K1, K2, x1, x2)


def uncalibrated_relative_pose(x1, x2, pp1, pp2, *, scale=None,
                               min_conditioning: float = DEFAULT_MIN_CONDITIONING) -> RelativePose:
    """Section 3.3 in full: focal lengths, `cam2_from_cam1` and structure from N >= 8 matches.

    Step 1 is the normalised linear F (not robust: for real matches estimate F robustly with
    `colmap_hartley.solver.fundamental` and call `focal_lengths` and `pose_from_fundamental`).
    """
    x1, x2 = _check_correspondences(x1, x2)
    if len(x1) < 8 or not (np.all(np.isfinite(x1)) and np.all(np.isfinite(x2))):
        return _failed(Status.INVALID, 0.0, None)
    F = fundamental_8point(x1, x2)
    res = focal_lengths(F, pp1, pp2, scale=scale, min_conditioning=min_conditioning)
    if not res.ok:
        return _failed(res.status, res.conditioning, F)
    K1, K2 = geometry.intrinsics(res.f1, pp1), geometry.intrinsics(res.f2, pp2)
    return pose_from_fundamental(F, K1, K2, x1, x2, conditioning=res.conditioning)
