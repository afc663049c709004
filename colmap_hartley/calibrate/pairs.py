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

from colmap_hartley.calibrate import radial
from colmap_hartley.parallel import PairMap
from colmap_hartley.solver import fundamental

if TYPE_CHECKING:
    from colmap_hartley.colmap.database import Snapshot

logger = logging.getLogger(__name__)

__all__ = ["PairGeometry", "estimate_pairs", "strongest_per_image"]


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


def strongest_per_image(items: list, max_per_image: int, *, key=lambda p: p.num_inliers) -> list:
    """The union of each image's `max_per_image` strongest pairs (by `key`, ties by names), in their
    order; all of them for 0. `items` have ``name1`` and ``name2``."""
    if max_per_image <= 0:
        return list(items)
    by_image: dict[str, list] = {}
    for i, p in enumerate(items):
        for n in (p.name1, p.name2):
            by_image.setdefault(n, []).append(i)
    keep = set()
    for idx in by_image.values():
        idx.sort(key=lambda i: (-key(items[i]), items[i].name1, items[i].name2))
        keep.update(idx[:max_per_image])
    return [p for i, p in enumerate(items) if i in keep]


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


@dataclass(frozen=True)
class _Fit:
    """A pair's robust F, its inlier mask over the matches, the fit's statistics and homography ratio."""

    F: np.ndarray
    inliers: np.ndarray
    stats: fundamental.FitStats
    homography_ratio: float


def _fit(task: tuple) -> _Fit | None:
    """A pool task: (x1, x2, options, seed) -> the pair's `_Fit`, or None."""
    x1, x2, options, seed = task
    est = fundamental.estimate_fundamental(x1, x2, options, seed=seed)
    if not est.ok:
        return None
    m = est.inlier_mask
    return _Fit(est.F, m, est.stats, fundamental.homography_ratio(x1[m], x2[m], options.max_error))


def estimate_pairs(snapshot: Snapshot, options: fundamental.FundamentalOptions, *, seed: int,
                   progress: bool = False, kappa: dict[str, float] | None = None,
                   reuse: dict[tuple[str, str], PairGeometry] | None = None, pool: PairMap | None = None,
                   desc: str = "pairs") -> list[PairGeometry]:
    """Robust F of every verified pair of the snapshot with enough matches (pairs that give none are
    left out; with `options.max_pairs_per_image`, each image's strongest only), of the matches
    undistorted with the images' `kappa` when given. A pair with no lens on
    either image takes its geometry from `reuse` when there. `pool` spreads the pairs over processes."""
    pms = strongest_per_image([pm for pm in snapshot.pairs if len(pm.matches) >= options.min_matches],
                              options.max_pairs_per_image)
    kept = {}
    todo = []
    for pm in pms:
        if reuse is not None and not (kappa or {}).get(pm.name1) and not (kappa or {}).get(pm.name2):
            kept[(pm.name1, pm.name2)] = reuse.get((pm.name1, pm.name2))
        else:
            todo.append(pm)
    tasks = [(*verified_matches(snapshot, pm, kappa), options, seed) for pm in todo]
    with tqdm(total=len(tasks), desc=desc, unit="pair", disable=not progress or not tasks, leave=False) as bar:
        fits = (pool or PairMap()).map(_fit, tasks, progress=lambda: bar.update(1), releases_gil=True)
    for pm, (x1, x2, _, _), fit in zip(todo, tasks, fits):
        if fit is None:
            logger.debug("pair %s / %s: no fundamental matrix", pm.name1, pm.name2)
            kept[(pm.name1, pm.name2)] = None
            continue
        m = fit.inliers
        kept[(pm.name1, pm.name2)] = PairGeometry(pm.name1, pm.name2, fit.F, x1[m], x2[m], pm.matches[m, 0],
                                                  pm.matches[m, 1], fit.stats, fit.homography_ratio)
    out = (kept[(pm.name1, pm.name2)] for pm in pms)
    return [g for g in out if g is not None]
