"""One focal length per image, or per shared camera, from the Hartley estimates of many pairs.

Pure numpy (no pycolmap). `focal_lengths_from_pairs` runs the steps, each in its module: every pair's
focal lengths and their bootstrap covariance (`pair_focals.solve_pairs`), the cameras (`camera_sharing`),
the joint fit of one log-focal per camera with the principal points (and the caller's lens) as
nuisances (`focal_fit.fit_focals`), and per image a status that says how far it can be trusted.
Focal lengths are in pixels; principal points are known (COLMAP's convention, pixel centre at 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from colmap_hartley.calibrate.calibration_options import CalibrationOptions, ShareMode
from colmap_hartley.calibrate.camera_sharing import SharedFocal, SharingDecision, group_cameras, pool_unidentified
from colmap_hartley.calibrate.focal_fit import GroupFit, Nuisance, fit_focals, principal_point_nuisance
from colmap_hartley.calibrate.pair_focals import ImageInput, PairEstimate, PairInput, solve_pairs
from colmap_hartley.calibrate.principal import PrincipalPointPrior, principal_point_priors
from colmap_hartley.statuses import describe

__all__ = ["POOLED_DETAIL", "Calibration", "FocalStatus", "ImageFocal", "focal_lengths_from_pairs"]


class FocalStatus(StrEnum):
    """How far an image's focal length can be trusted."""

    OK = "ok"  # backed by well-conditioned pairs, sigma within `CalibrationOptions.max_claim_sigma`
    PRIOR = "prior"  # the user's own value, kept
    SHARED = "shared"  # known only through its camera group
    WEAK = "weak"  # a value, but a loose one
    UNIDENTIFIABLE = "unidentifiable"  # no pair can tell: COLMAP's guess, bundle adjustment decides


# A size class no pair identifies: one camera assumed, its focal pooled over all of its pairs.
POOLED_DETAIL = "one camera assumed: a focal pooled over pairs none of which gives one alone"


@dataclass
class ImageFocal:
    name: str
    focal: float | None  # pixels; None when it cannot be identified
    sigma: float  # relative (std of log f); inf when unknown
    status: FocalStatus
    num_pairs: int  # usable pairs behind the estimate
    group: int = -1  # camera group index in Calibration.groups
    sigma_noise: float = np.inf  # the part of `sigma` due to match noise (principal point known)
    detail: str = ""
    principal_point: PrincipalPointPrior | None = None  # where its focal assumes the principal point

    @property
    def status_text(self) -> str:
        return describe(self.status, self.detail)


@dataclass
class Calibration:
    images: dict[str, ImageFocal]
    pairs: list[PairEstimate]
    groups: list[list[str]]  # images that share one focal length
    sharing: list[SharingDecision] = field(default_factory=list)


@dataclass
class _Cameras:
    """Camera groups and their joint fit."""

    groups: list[list[str]]
    group_of: dict[str, int]
    fit: GroupFit


def _fit_cameras(groups: list[list[str]], estimates: list[PairEstimate], images: dict[str, ImageInput],
                 pp_sigma: dict[str, tuple[float, float]], nuisances: list[Nuisance],
                 options: CalibrationOptions) -> _Cameras:
    """`fit_focals` over `groups`, the users' focal lengths fixed, the principal points a nuisance."""
    group_of = {n: g for g, members in enumerate(groups) for n in members}
    fixed = {group_of[n]: images[n].prior_focal for n in images if images[n].prior_focal is not None}
    fit = fit_focals(estimates, group_of, fixed, [principal_point_nuisance(estimates, group_of, pp_sigma),
                                                  *nuisances], shrink=options.pair_sigma_shrink,
                     misfit=options.pair_misfit)
    return _Cameras(groups, group_of, fit)


def focal_lengths_from_pairs(pairs: list[PairInput], images: dict[str, ImageInput], options: CalibrationOptions,
                             *, seed: int, nuisances: list[Nuisance] = ()) -> Calibration:
    """Per-image focal lengths from the pairs, with status, uncertainty and camera sharing.
    `nuisances` beyond the principal points (lens distortion) widen the reported sigmas."""
    estimates = solve_pairs(pairs, images, options, seed=seed)
    groups, notes = group_cameras(estimates, images, options)
    floor = {n: d.excess_spread for d in notes for n in d.members}
    pp_prior = principal_point_priors({n: (im.width, im.height) for n, im in images.items()},
                                      {n: im.pp for n, im in images.items()}, options.principal_point_sigma,
                                      options.principal_point, options.crop_min_keep)
    pp_sigma = {n: p.sigma_px for n, p in pp_prior.items()}
    cams = _fit_cameras(groups, estimates, images, pp_sigma, nuisances, options)
    # Size classes none of whose images the pairs identify: one shared focal from all their pairs.
    merged: dict[frozenset[str], SharedFocal | None] = {}
    if options.share is not ShareMode.NEVER:
        merged, more = pool_unidentified(pairs, images, cams.group_of, cams.fit, options, seed=seed)
        notes.extend(more)
    if merged:
        groups = [g for g in groups if not any(set(g) <= m for m in merged)] + [sorted(m) for m in merged]
        cams = _fit_cameras(groups, estimates, images, pp_sigma, nuisances, options)
    return Calibration(_image_focals(cams, merged, estimates, images, floor, pp_prior, options), estimates,
                       cams.groups, notes)


def _image_focals(cams: _Cameras, merged: dict[frozenset[str], SharedFocal | None], estimates: list[PairEstimate],
                  images: dict[str, ImageInput], floor: dict[str, float], pp_prior: dict[str, PrincipalPointPrior],
                  options: CalibrationOptions) -> dict[str, ImageFocal]:
    """Every image's focal and status: the user's, a pooled camera's, the fit's (weak when loose), or none.
    `floor`: the least sigma of a merged camera's images (their spread beyond their own sigmas)."""
    pooled = {cams.group_of[next(iter(m))]: r for m, r in merged.items() if r is not None}
    unidentified_shared = {cams.group_of[next(iter(m))] for m, r in merged.items() if r is None}
    usable_pairs = {n: 0 for n in images}
    for e in estimates:
        if e.usable:
            usable_pairs[e.name1] += 1
            usable_pairs[e.name2] += 1
    fit = cams.fit
    out: dict[str, ImageFocal] = {}
    for g, members in enumerate(cams.groups):
        for n in members:
            k = usable_pairs[n]
            if images[n].prior_focal is not None:
                out[n] = ImageFocal(n, float(images[n].prior_focal), 0.0, FocalStatus.PRIOR, k, g)
            elif g in pooled:
                # An assumption, not a claim: on the bench 29 of 40 such focal lengths were 10 % off
                # (planes, identical photos), however tight their pooled spread (docs/reliability.md).
                out[n] = ImageFocal(n, pooled[g].focal, pooled[g].sigma, FocalStatus.WEAK, k, g,
                                    detail=POOLED_DETAIL)
            elif g in fit.focal:
                # "shared": known only through its camera group
                status, detail = (FocalStatus.OK if k else FocalStatus.SHARED), ""
                sigma = float(np.hypot(fit.sigma[g], floor.get(n, 0.0)))
                if sigma > options.max_claim_sigma:
                    status, detail = FocalStatus.WEAK, _weak_detail(sigma, pp_prior[n], len(images))
                out[n] = ImageFocal(n, fit.focal[g], sigma, status, k, g, fit.sigma_noise[g], detail)
            elif g in unidentified_shared:
                out[n] = ImageFocal(n, None, np.inf, FocalStatus.UNIDENTIFIABLE, 0, g,
                                    detail="degenerate or ill-conditioned pairs; one camera assumed, focal left to "
                                           "bundle adjustment")
            else:
                out[n] = ImageFocal(n, None, np.inf, FocalStatus.UNIDENTIFIABLE, 0, g,
                                    detail="no well-conditioned pair")
            out[n].principal_point = pp_prior[n]
    return out


def _weak_detail(sigma: float, prior: PrincipalPointPrior, num_images: int) -> str:
    """Why a focal is weak: near-degenerate pairs and the principal point's assumed error, or a
    principal point that may be anywhere (a cropped photo)."""
    by = f"{sigma:.0%}" if sigma <= 1.0 else "more than 100 %"
    if prior.source.known:
        return f"uncertain by {by} (near-degenerate pairs, principal point)"
    two = "; two views cannot determine a principal point" if num_images == 2 else ""
    return f"uncertain by {by} (principal point unknown: {prior.reason}{two})"
