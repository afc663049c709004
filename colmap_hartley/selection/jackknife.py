"""A focal sigma that errors shared by neighbouring points cannot hide from: a delete-one-block jackknife.

COLMAP's covariance takes every observation as independent. On real photos the errors of nearby points
move together (a lens that is not exactly SIMPLE_RADIAL, feature positions that shift alike with the
viewpoint), so the model's focal lengths move together by more than the covariance says: on fresh
web-like draws, halves of the points drawn at random agreed with each other to within the covariance,
halves drawn by region of the scene differed 2-2.5 times as much (docs/reliability.md, "After
mapping"). The jackknife deletes one region of the scene at a time (k-means blocks of the 3D points),
refits, and takes the spread of the refits: what the regions disagree on, whatever its cause. What it
shows beyond the covariance (on the same subset) is the part the covariance misses.

A second jackknife leaves out one group of images at a time: where each photo brings errors of its own
(its lens, crop, resampling), they move every focal of the model together, and the regions cannot show
it. On fresh web-like draws every final focal of a collection was 1.5 % long or short together, with
sigmas of 0.6 %; the refits without one image spread by 0.5-1.3 %. Both excesses are added: the
regions' and the images' errors are different parts of the misfit.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import numpy as np
import pycolmap

from colmap_hartley.selection.cameras import mean_focal
from colmap_hartley.selection.observations import Observations, noise_variance
from colmap_hartley.selection.options import SelectionOptions
from colmap_hartley.selection.refine import FROM_THE_OPTIMUM, bundle_adjust, intrinsic_covariance, variable_params
from colmap_hartley.selection.subsample import subsample_tracks

__all__ = ["correlated_focal_variances"]


def _kmeans(xyz: np.ndarray, k: int, rng: np.random.Generator, iterations: int = 20) -> np.ndarray:
    """The block of each point: Lloyd's k-means from a k-means++ start (numpy; scipy.cluster costs
    more to import than this takes)."""
    centres = [xyz[rng.integers(len(xyz))]]
    d2 = np.sum((xyz - centres[0]) ** 2, axis=1)
    for _ in range(1, k):  # k-means++: each next centre drawn with probability ~ its squared distance
        centres.append(xyz[rng.choice(len(xyz), p=d2 / d2.sum()) if d2.sum() > 0 else rng.integers(len(xyz))])
        d2 = np.minimum(d2, np.sum((xyz - centres[-1]) ** 2, axis=1))
    c = np.array(centres)
    label = np.zeros(len(xyz), int)
    for _ in range(iterations):
        label = np.argmin(np.sum(c**2, axis=1)[None] - 2 * xyz @ c.T, axis=1)  # |x - c|^2 less |x|^2
        counts = np.bincount(label, minlength=k)
        sums = np.stack([np.bincount(label, weights=xyz[:, j], minlength=k) for j in range(3)], 1)
        new = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], c)
        if np.allclose(new, c):
            break
        c = new
    return label


def _blocks(rec: pycolmap.Reconstruction, blocks: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Point ids and their block (k-means on the 3D positions, seeded)."""
    ids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
    xyz = np.array([rec.points3D[int(p)].xyz for p in ids])
    return ids, _kmeans(xyz, blocks, np.random.default_rng(seed))


def _image_groups(rec: pycolmap.Reconstruction, groups: int, seed: int) -> list[list[int]]:
    """The registered images in `groups` random groups of near-equal size (one image each when fewer)."""
    ids = np.array(sorted(rec.reg_image_ids()), dtype=np.int64)
    order = np.random.default_rng([seed, 1]).permutation(len(ids))
    g = min(groups, len(ids))
    return [sorted(int(i) for i in ids[order[k::g]]) for k in range(g)]


def _camera_observations(rec: pycolmap.Reconstruction, obs: Observations, ids: np.ndarray, label: np.ndarray,
                         blocks: int) -> dict[int, np.ndarray]:
    """camera_id -> its observations per block."""
    block = label[np.searchsorted(ids, obs.point_ids)]
    camera = np.array([rec.images[int(i)].camera_id for i in obs.image_ids], dtype=np.int64)
    return {int(c): np.bincount(block[camera == c], minlength=blocks) for c in np.unique(camera)}


def _without_points(ids: np.ndarray) -> Callable[[pycolmap.Reconstruction], None]:
    def remove(part: pycolmap.Reconstruction) -> None:
        for p in ids:
            part.delete_point3D(int(p))
    return remove


def _without_images(image_ids: list[int]) -> Callable[[pycolmap.Reconstruction], None]:
    def remove(part: pycolmap.Reconstruction) -> None:
        for i in image_ids:
            part.deregister_frame(part.images[i].frame_id)
    return remove


def _refit_log_focals(rec: pycolmap.Reconstruction, removals: list[Callable[[pycolmap.Reconstruction], None]],
                      cams: list[int], options: SelectionOptions, *, refine_pp: bool, num_threads: int
                      ) -> np.ndarray | None:
    """[removals, cameras] log focal of each refit of `rec` less one removal: NaN where it left the camera
    no image, inf where the refit left it no positive focal; None when a refit fails."""
    o = copy.copy(options)
    o.max_num_iterations, o.tolerance = options.jackknife_iterations, options.jackknife_tolerance
    logf = np.full((len(removals), len(cams)), np.nan)
    for b, remove in enumerate(removals):
        part = pycolmap.Reconstruction(rec)
        remove(part)
        seen = {part.images[i].camera_id for i in part.reg_image_ids()}
        summary, _ = bundle_adjust(part, refine_pp=refine_pp, options=o, num_threads=num_threads,
                                   initial_trust_region=FROM_THE_OPTIMUM)
        if not summary.is_solution_usable():
            return None
        for j, cid in enumerate(cams):
            if cid in seen:
                f = mean_focal(part.cameras[cid])
                logf[b, j] = math.log(f) if 0 < f < math.inf else math.inf
    return logf


def _jackknife_variances(logf: np.ndarray) -> np.ndarray:
    """Per column: the delete-one jackknife variance over its refits that hold the camera (inf where one
    lost its focal, NaN where fewer than two hold it)."""
    out = np.full(logf.shape[1], np.nan)
    for j in range(logf.shape[1]):
        v = logf[~np.isnan(logf[:, j]), j]
        if len(v) >= 2:
            out[j] = (len(v) - 1) / len(v) * np.sum((v - v.mean()) ** 2) if np.all(np.isfinite(v)) else math.inf
    return out


def correlated_focal_variances(rec: pycolmap.Reconstruction, options: SelectionOptions, *, refine_pp: bool,
                               num_threads: int, seed: int = 0) -> dict[int, float]:
    """camera_id -> the variance of its log focal that errors shared by neighbouring points, and by the
    observations of one image, add to what the covariance says: the delete-one-block jackknife's variance
    over `options.jackknife_blocks` blocks less the covariance's own, plus the same for the delete-one-group
    jackknife over `options.jackknife_image_groups` groups of images (both on a random subset of about
    `options.jackknife_observations` observations, whole tracks; the refits start at `rec`, principal
    points refined with `refine_pp`).
    The shared part does not average out over more points, so it is not scaled back to the whole
    model; the independent part is the covariance's, which is. A camera that one block holds more than
    half of is left out (deleting that block leaves it nearly unobserved: the refit says nothing), as is
    every camera when the subset has fewer than `jackknife_min_points` points per block, a refit fails
    or COLMAP's covariance does. A camera that some refit leaves without a positive focal has no bound
    (inf): without one region of the scene its focal is not determined (a temple ring of crops)."""
    g = options.jackknife_blocks
    if g < 2:
        return {}
    sub, obs = subsample_tracks(rec, options.jackknife_observations,
                                min_per_image=options.min_observations_per_image, seed=seed)
    if sub.num_points3D() < g * options.jackknife_min_points:
        return {}
    ids, label = _blocks(sub, g, seed)
    counts = _camera_observations(sub, obs, ids, label, g)
    cams = sorted(c for c, n in counts.items() if n.max() <= 0.5 * n.sum())
    if not cams:
        return {}
    cov = intrinsic_covariance(sub, principal_point_free=refine_pp, options=options, num_threads=num_threads)
    if not cov:
        return {}
    removals = [_without_points(ids[label == b]) for b in range(g)]
    if options.jackknife_image_groups >= 2:
        removals += [_without_images(group) for group in _image_groups(sub, options.jackknife_image_groups, seed)]
    logf = _refit_log_focals(sub, removals, cams, options, refine_pp=refine_pp, num_threads=num_threads)
    if logf is None:
        return {}
    noise2 = noise_variance(sub, sum(len(c) for c in cov.values()), obs)
    by_region, by_image = _jackknife_variances(logf[:g]), _jackknife_variances(logf[g:])
    out = {}
    for j, cid in enumerate(cams):
        cam, c = sub.cameras[cid], cov.get(cid)
        idx = variable_params(cam, True, refine_pp, options.refine_extra_params)
        if c is None or c.shape[0] != len(idx):
            continue
        own = noise2 * float(np.mean([c[idx.index(i), idx.index(i)] for i in cam.focal_length_idxs()])) \
            / mean_focal(cam) ** 2
        # each jackknife's excess over the covariance; a camera no image-group refit can do without adds none
        out[cid] = sum(max(float(v) - own, 0.0) for v in (by_region[j], by_image[j]) if not np.isnan(v))
    return out
