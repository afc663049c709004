"""The seed of the reconstruction: which pair, and its relative pose and points.

Pure numpy and OpenCV (no pycolmap). A pair makes a good seed when it has many inliers, its focal
lengths are known, its points are triangulated at a useful angle, and its matches are not explained
by a homography (a plane, or a camera that only rotated).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from colmap_hartley.solver import geometry, hartley
from colmap_hartley.solver.fundamental import homography_ratio
from colmap_hartley.solver.pose import pose_from_fundamental
from colmap_hartley.statuses import describe
from colmap_hartley.validation import check_fields

__all__ = ["InitialPairOptions", "SeedCandidate", "SeedChoice", "Verdict", "choose_seed", "evaluate_pair",
           "homography_ratio"]


@dataclass(kw_only=True)
class InitialPairOptions:
    min_inliers: int = 50
    # Median triangulation angle (degrees) below which a pair is a poor seed. COLMAP asks 16 (then 4);
    # forward-moving sequences have no such pair, and 1 degree was enough to seed lund.
    min_triangulation_angle: float = 1.0
    # A pair whose homography explains this fraction of F's inliers is (nearly) planar or a rotation.
    max_homography_ratio: float = 0.85
    # Two-view bundle adjustment refines the focal lengths only of a pair this well conditioned;
    # with two views and noise it otherwise drifts (seen: 0.4-20 % at 0.5 px).
    refine_focal_min_conditioning: float = 0.1
    # Candidates: the pairs with the most inliers.
    max_candidates: int = 40
    # With two images the seed is the whole result: any sound pose beats no model (lund 01/02: 0.9
    # degrees), so the bars are lower.
    two_images_min_inliers: int = 15
    two_images_min_triangulation_angle: float = 0.25

    def __post_init__(self):
        check_fields(self, positive=("min_inliers", "max_candidates", "two_images_min_inliers"),
                     non_negative=("min_triangulation_angle", "refine_focal_min_conditioning",
                                   "two_images_min_triangulation_angle"),
                     fractions=("max_homography_ratio",))


class Verdict(StrEnum):
    OK = "ok"
    NO_POSE = hartley.Status.CHEIRALITY.value  # E gave no pose with the points in front of both cameras
    TOO_FEW_POINTS = "too few triangulated points"
    SMALL_ANGLE = "triangulation angle too small"
    PLANAR = "planar or pure rotation"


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
    verdict: Verdict
    detail: str = ""

    @property
    def verdict_text(self) -> str:
        return describe(self.verdict, self.detail)


@dataclass
class SeedChoice:
    seed: SeedCandidate | None  # the best candidate that passed, else None
    candidates: list[SeedCandidate]  # every candidate evaluated, in the order evaluated


def _reprojection_errors(K1, K2, R, t, X, x1, x2) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = np.linalg.norm(geometry.project(K1, X) - x1, axis=1)
        e2 = np.linalg.norm(geometry.project(K2, X @ R.T + t) - x2, axis=1)
    return np.maximum(e1, e2)


def evaluate_pair(name1: str, name2: str, F: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                  idx1: np.ndarray, idx2: np.ndarray, K1: np.ndarray, K2: np.ndarray, *,
                  min_inliers: int, min_angle_deg: float, max_homography_ratio: float,
                  max_error: float, h_ratio: float | None = None) -> SeedCandidate:
    """Relative pose from E = K2^T F K1 (section 3.3, steps 8-10), points and the seed criteria.

    `h_ratio`: the pair's homography ratio when already known (else computed here)."""
    n = len(x1)
    pose = pose_from_fundamental(F, K1, K2, x1, x2)
    if not pose.ok:
        return SeedCandidate(name1, name2, n, R=None, t=None, points3D=None, idx1=None, idx2=None,
                             median_angle_deg=0.0, homography_ratio=1.0, score=0.0, verdict=Verdict.NO_POSE)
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
        verdict, detail = Verdict.TOO_FEW_POINTS, f"({kept} < {min_inliers})"
    elif median_angle < min_angle_deg:
        verdict, detail = Verdict.SMALL_ANGLE, f"({median_angle:.2f} < {min_angle_deg} deg)"
    elif h_ratio > max_homography_ratio:
        verdict, detail = Verdict.PLANAR, f"({h_ratio:.0%} of inliers fit a homography)"
    else:
        verdict, detail = Verdict.OK, ""
    # Points count, and the angle more: depth error grows as 1/angle, so up to ~8 degrees the angle
    # is weighed squared (beyond, matching gets harder, not better).
    score = kept * min(median_angle / 8.0, 1.0) ** 2 * (1.0 - h_ratio) if verdict is Verdict.OK else 0.0
    return SeedCandidate(name1, name2, n, pose.R, pose.t, X[keep], np.asarray(idx1)[keep],
                         np.asarray(idx2)[keep], median_angle, h_ratio, float(score), verdict, detail)


def choose_seed(pairs: Sequence, focal_of: Callable[[str], float | None], pp_of: Callable[[str], tuple],
                default_focal_of: Callable[[str], float], num_images: int, options: InitialPairOptions,
                max_error: float) -> SeedChoice:
    """The best seed among the `max_candidates` pairs with the most inliers.

    `pairs` hold name1, name2, F, x1, x2, idx1, idx2 and homography_ratio (`pairs.PairGeometry`).
    Unknown focal lengths (`focal_of` None) take COLMAP's default guess and halve the pair's score
    each: a known calibration is worth more than a few more points, but not more than a usable
    triangulation angle (sacre_coeur: the only pair of known focal lengths had a 1-degree angle and
    gave a worse model than a 2-degree pair of guesses)."""
    min_inliers, min_angle = options.min_inliers, options.min_triangulation_angle
    if num_images == 2:
        min_inliers = min(min_inliers, options.two_images_min_inliers)
        min_angle = min(min_angle, options.two_images_min_triangulation_angle)

    def focal(name):
        f = focal_of(name)
        return f if f is not None else default_focal_of(name)

    evaluated = []
    for p in sorted(pairs, key=lambda p: -len(p.x1))[:options.max_candidates]:
        K1 = geometry.intrinsics(focal(p.name1), pp_of(p.name1))
        K2 = geometry.intrinsics(focal(p.name2), pp_of(p.name2))
        cand = evaluate_pair(p.name1, p.name2, p.F, p.x1, p.x2, p.idx1, p.idx2, K1, K2, min_inliers=min_inliers,
                             min_angle_deg=min_angle, max_homography_ratio=options.max_homography_ratio,
                             max_error=max_error, h_ratio=p.homography_ratio)
        cand.score *= 0.5 ** sum(focal_of(n) is None for n in (p.name1, p.name2))
        evaluated.append(cand)
    good = [c for c in evaluated if c.verdict is Verdict.OK]
    return SeedChoice(max(good, key=lambda c: c.score) if good else None, evaluated)
