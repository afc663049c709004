"""A random subset of a model's tracks, so that the selection's bundle adjustments and covariances cost
what a few thousand observations per camera cost, whatever the size of the model.

The intrinsics' statistics need thousands of observations, not millions: a model of 50 images has 200 000
(docs/scaling.md, "A selection whose cost is bounded"). Whole tracks are kept or dropped, so that every
kept point keeps all its views and the subset is a model of its own; the information a random subset
of tracks carries about a camera is, in expectation, its share of the camera's observations times the
whole model's, which is how `Observations.share` scales the covariances back.
"""

from __future__ import annotations

import numpy as np
import pycolmap

from colmap_hartley.selection.observations import Observations, observations

__all__ = ["subsample_tracks"]


def _top_up(keep: np.ndarray, point_index: np.ndarray, image_ids: np.ndarray, minimum: np.ndarray,
            images: np.ndarray, rng: np.random.Generator) -> None:
    """Keep more tracks (in place) for the images whose kept observations are below `minimum`."""
    for k, iid in enumerate(images):
        on_image = image_ids == iid
        have = int(keep[point_index[on_image]].sum())
        if have >= minimum[k]:  # (an earlier top-up may have filled it)
            continue
        candidates = np.unique(point_index[on_image & ~keep[point_index]])
        keep[rng.permutation(candidates)[:minimum[k] - have]] = True


def subsample_tracks(rec: pycolmap.Reconstruction, max_observations: int, *, min_per_image: int, seed: int,
                     obs: Observations | None = None) -> tuple[pycolmap.Reconstruction, Observations]:
    """`rec` itself and its observations when it has at most `max_observations` (or the bound is 0);
    otherwise a copy that keeps a random subset of whole tracks holding about `max_observations`, with at
    least `min_per_image` observations in every image that has them (more tracks are drawn for the
    images below), and the copy's observations with `full_counts` set (image -> its observations in
    `rec`)."""
    obs = obs if obs is not None else observations(rec)
    if max_observations <= 0 or len(obs.image_ids) <= max_observations:
        return rec, obs
    rng = np.random.default_rng(seed)
    point_ids, point_index, track_len = np.unique(obs.point_ids, return_inverse=True, return_counts=True)
    order = rng.permutation(len(point_ids))
    taken = np.searchsorted(np.cumsum(track_len[order]), max_observations, side="right")
    keep = np.zeros(len(point_ids), bool)
    keep[order[:taken]] = True
    images, total = np.unique(obs.image_ids, return_counts=True)
    kept = np.bincount(np.searchsorted(images, obs.image_ids[keep[point_index]]), minlength=len(images))
    minimum = np.minimum(total, min_per_image)
    short = kept < minimum
    _top_up(keep, point_index, obs.image_ids, minimum[short], images[short], rng)
    out = pycolmap.Reconstruction(rec)
    for pid in point_ids[~keep]:
        out.delete_point3D(int(pid))
    sel = keep[point_index]
    return out, Observations(obs.image_ids[sel], obs.point_ids[sel], obs.xy[sel],
                             full_counts={int(i): int(n) for i, n in zip(images, total)})
