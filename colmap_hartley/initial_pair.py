"""The seed of the reconstruction: which pair, and its relative pose and points.

Pure numpy and OpenCV (no pycolmap). A pair makes a good seed when it has many inliers, its focal
lengths are known, its points are triangulated at a useful angle, and its matches are not explained
by a homography (a plane, or a camera that only rotated).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from colmap_hartley import hartley


@dataclass
class SeedCandidate:
    name1: str
    name2: str
    num_inliers: int
    R: np.ndarray | None  # cam2_from_cam1
    t: np.ndarray | None
    points3D: np.ndarray | None  # [M, 3] camera-1 frame, the points kept
    idx1: np.ndarray | None  # [M] keypoint indices in image 1
    idx2: np.ndarray | None
    median_angle_deg: float
    homography_ratio: float
    score: float
    verdict: str  # "ok" or why the pair is not a good seed


def homography_ratio(x1: np.ndarray, x2: np.ndarray, max_error: float) -> float:
    """Fraction of the pair's F-inliers that one homography also explains."""
    if len(x1) < 8:
        return 1.0
    H, mask = cv2.findHomography(x1, x2, cv2.RANSAC, 2.0 * max_error, maxIters=2000, confidence=0.999)
    return float(mask.sum()) / len(x1) if H is not None else 0.0


def _reprojection_errors(K1, K2, R, t, X, x1, x2) -> np.ndarray:
    def proj(K, Xc):
        p = Xc @ K.T
        return p[:, :2] / p[:, 2:3]

    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = np.linalg.norm(proj(K1, X) - x1, axis=1)
        e2 = np.linalg.norm(proj(K2, X @ R.T + t) - x2, axis=1)
    return np.maximum(e1, e2)


def evaluate_pair(name1: str, name2: str, F: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                  idx1: np.ndarray, idx2: np.ndarray, K1: np.ndarray, K2: np.ndarray, *,
                  min_inliers: int, min_angle_deg: float, max_homography_ratio: float,
                  max_error: float = 1.0, h_ratio: float | None = None) -> SeedCandidate:
    """Relative pose from E = K2^T F K1 (section 3.3, steps 8-10), points and the seed criteria.

    `h_ratio`: the pair's homography ratio when already known (else computed here)."""
    n = len(x1)
    pose = hartley.pose_from_fundamental(F, K1, K2, x1, x2)
    if not pose.ok:
        return SeedCandidate(name1, name2, n, None, None, None, None, 0.0, 1.0, 0.0, pose.status)
    X = pose.points3D
    err = _reprojection_errors(K1, K2, pose.R, pose.t, X, x1, x2)
    keep = pose.in_front & (err < 4.0 * max_error)
    C2 = -pose.R.T @ pose.t
    a, b = X[keep], X[keep] - C2
    cosang = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    angles = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    median_angle = float(np.median(angles)) if len(angles) else 0.0
    if h_ratio is None:
        h_ratio = homography_ratio(x1, x2, max_error)
    kept = int(keep.sum())
    if kept < min_inliers:
        verdict = f"too few triangulated points ({kept} < {min_inliers})"
    elif median_angle < min_angle_deg:
        verdict = f"triangulation angle too small ({median_angle:.2f} < {min_angle_deg} deg)"
    elif h_ratio > max_homography_ratio:
        verdict = f"planar or pure rotation ({h_ratio:.0%} of inliers fit a homography)"
    else:
        verdict = "ok"
    # Points count, and the angle more: depth error grows as 1/angle, so up to ~8 degrees the angle
    # is weighed squared (beyond, matching gets harder, not better).
    score = kept * min(median_angle / 8.0, 1.0) ** 2 * (1.0 - h_ratio) if verdict == "ok" else 0.0
    return SeedCandidate(name1, name2, n, pose.R, pose.t, X[keep], np.asarray(idx1)[keep],
                         np.asarray(idx2)[keep], median_angle, h_ratio, float(score), verdict)


def choose(candidates: list[SeedCandidate]) -> SeedCandidate | None:
    """The best-scoring candidate that passed, else None."""
    good = [c for c in candidates if c.verdict == "ok"]
    return max(good, key=lambda c: c.score) if good else None
