"""A random subset of a model's tracks, so that the selection's bundle adjustments and covariances cost
what tens of thousands of observations cost, whatever the number of points (not of images: every pose
stays; docs/scaling.md).

The intrinsics' statistics need thousands of observations, not millions: a model of 50 images has 200 000
(docs/scaling.md, "The selection on a subset of tracks"). Whole tracks are kept or dropped, so that every
kept point keeps all its views and the subset is a model of its own; the information a random subset
of tracks carries about a camera is, in expectation, its share of the camera's observations times the
whole model's, which is how `Observations.share` scales the covariances back.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pycolmap

from colmap_hartley.selection.observations import Observations, observations
from colmap_hartley.selection.options import SelectionOptions

__all__ = ["subsample_for_selection", "subsample_tracks"]


def _kept_per_image(rec: pycolmap.Reconstruction, kept: np.ndarray) -> dict[int, int]:
    counts: dict[int, int] = {}
    for pid in kept:
        for el in rec.points3D[int(pid)].track.elements:
            counts[el.image_id] = counts.get(el.image_id, 0) + 1
    return counts


def _top_up(rec: pycolmap.Reconstruction, keep: set[int], kept: dict[int, int], wanted: dict[int, int],
            rng: np.random.Generator) -> None:
    """Keep more tracks (in place) until every image of `wanted` (image -> observations it should have) has
    them, counting as it goes (`kept`: image -> observations kept): a track drawn for one image fills its
    other views too (drawn against the shortfall counted once at the start, tracks 30 views long made a
    subset of 30 000 observations 353 000 on a synthetic model of 400 images)."""
    for iid, n in sorted(wanted.items()):
        missing = n - kept.get(iid, 0)
        if missing <= 0:
            continue
        seen = np.fromiter((p.point3D_id for p in rec.images[iid].get_observation_points2D()), dtype=np.int64)
        candidates = np.array([p for p in np.unique(seen) if int(p) not in keep], dtype=np.int64)
        for pid in rng.permutation(candidates)[:missing]:
            keep.add(int(pid))
            for el in rec.points3D[int(pid)].track.elements:
                kept[el.image_id] = kept.get(el.image_id, 0) + 1


def subsample_tracks(rec: pycolmap.Reconstruction, max_observations: int, *, min_per_image: int, seed: int
                     ) -> tuple[pycolmap.Reconstruction, Observations]:
    """`rec` itself and its observations when it has at most `max_observations` (or the bound is 0);
    otherwise a copy that keeps a random subset of whole tracks holding about `max_observations`, with at
    least `min_per_image` observations in every image that has them (more tracks are drawn for the
    images below), and the copy's observations with `full_counts` set (image -> its observations in
    `rec`). The whole model's observations are never listed (on a model of 200 images, 900 000 of them,
    that took 2.4 s in Python)."""
    if max_observations <= 0 or rec.compute_num_observations() <= max_observations:
        return rec, observations(rec)
    rng = np.random.default_rng(seed)
    point_ids = np.array(sorted(rec.points3D), dtype=np.int64)
    track_len = np.array([rec.points3D[int(p)].track.length() for p in point_ids])
    order = rng.permutation(len(point_ids))
    taken = np.searchsorted(np.cumsum(track_len[order]), max_observations, side="right")
    keep = {int(p) for p in point_ids[order[:taken]]}
    full = {int(i): rec.images[i].num_points3D for i in rec.reg_image_ids()}
    kept = _kept_per_image(rec, np.array(sorted(keep)))
    _top_up(rec, keep, kept, {i: min(n, min_per_image) for i, n in full.items()}, rng)
    out = pycolmap.Reconstruction(rec)
    for pid in point_ids:
        if int(pid) not in keep:
            out.delete_point3D(int(pid))
    return out, dataclasses.replace(observations(out), full_counts={i: n for i, n in full.items() if n})


def subsample_for_selection(rec: pycolmap.Reconstruction, options: SelectionOptions, seed: int
                            ) -> tuple[pycolmap.Reconstruction, Observations]:
    """`subsample_tracks` with the selection's bounds (`max_observations`, `min_observations_per_image`)."""
    return subsample_tracks(rec, options.max_observations, min_per_image=options.min_observations_per_image,
                            seed=seed)
