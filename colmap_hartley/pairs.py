"""The pairs stage: the robust F of every verified pair, its inliers and its homography ratio.

Pure numpy and OpenCV on the database snapshot (no pycolmap call). With a lens per image
(`radial`), the matches are undistorted first: F is then that of pinhole images.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from colmap_hartley import fundamental, initial_pair, radial

if TYPE_CHECKING:
    from colmap_hartley.database import Snapshot

logger = logging.getLogger(__name__)

__all__ = ["PairGeometry", "estimate_pairs"]


@dataclass
class PairGeometry:
    """A verified pair with its robust F (x2^T F x1 = 0, pixels) and F's inliers."""

    name1: str
    name2: str
    F: np.ndarray  # [3, 3]
    x1: np.ndarray  # [n, 2] inlier keypoints (pixels, COLMAP convention)
    x2: np.ndarray
    idx1: np.ndarray  # [n] their keypoint indices
    idx2: np.ndarray
    fit: fundamental.FitStats
    homography_ratio: float  # fraction of the inliers one homography also explains


def verified_matches(snapshot: Snapshot, pm, kappa: dict[str, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A verified pair's matched keypoints [M, 2] in both images (observed pixels, or undistorted
    with the images' `kappa`, see `radial`)."""
    x1 = snapshot.keypoints[pm.name1][pm.matches[:, 0]]
    x2 = snapshot.keypoints[pm.name2][pm.matches[:, 1]]
    if kappa:
        im1, im2 = snapshot.images[pm.name1], snapshot.images[pm.name2]
        x1 = radial.undistort_pixels(x1, (im1.width, im1.height), kappa.get(pm.name1, 0.0))
        x2 = radial.undistort_pixels(x2, (im2.width, im2.height), kappa.get(pm.name2, 0.0))
    return x1, x2


def estimate_pair(snapshot: Snapshot, pm, options: fundamental.FundamentalOptions, *, seed: int,
                  kappa: dict[str, float] | None = None) -> PairGeometry | None:
    """Robust F of one verified pair `pm` (a `database.PairMatches`), of its matches undistorted with
    the images' `kappa` when given; None when it has too few matches or gives no F."""
    if len(pm.matches) < options.min_matches:
        return None
    x1, x2 = verified_matches(snapshot, pm, kappa)
    est = fundamental.estimate_fundamental(x1, x2, options, seed=seed)
    if not est.ok:
        logger.debug("pair %s / %s: %s", pm.name1, pm.name2, est.status)
        return None
    m = est.inlier_mask
    return PairGeometry(pm.name1, pm.name2, est.F, x1[m], x2[m], pm.matches[m, 0], pm.matches[m, 1], est.stats,
                        initial_pair.homography_ratio(x1[m], x2[m], options.max_error))


def estimate_pairs(snapshot: Snapshot, options: fundamental.FundamentalOptions, *, seed: int,
                   progress: bool = False) -> list[PairGeometry]:
    """Robust F of every verified pair of the snapshot (pairs that give none are left out)."""
    out = (estimate_pair(snapshot, pm, options, seed=seed)
           for pm in tqdm(snapshot.pairs, desc="pairs", unit="pair", disable=not progress))
    return [g for g in out if g is not None]
