"""How far to trust the mapped model's intrinsics: each camera's focal sigma (and its principal point's,
where free) from COLMAP's bundle-adjustment covariance at the final model, scaled by the noise the
model's own residuals show.

The principal point is a variable of the covariance problem for every camera of a model of three or more
images. Where the model frees it, the focal sigma is the marginal one; where it holds it at the centre (a
real camera's is not exactly there), the model's focal is the one that fits the centre, so its sigma is
the conditional one plus the principal-point prior carried by the regression of the focal on the point.
That prior is the one the image size gives before mapping (`calibrate.principal`): a camera's size, 1 % of
its larger side; a size no camera writes, a crop's (14 % of each side at the defaults).
Two views cannot separate a principal point from the relative pose, so theirs is held fixed. Coverage on
the shared sets: docs/reliability.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pycolmap

from colmap_hartley.calibrate.calibration_options import CalibrationOptions
from colmap_hartley.calibrate.principal import principal_point_priors
from colmap_hartley.selection.cameras import mean_focal
from colmap_hartley.selection.jackknife import correlated_focal_variances
from colmap_hartley.selection.observations import noise_variance
from colmap_hartley.selection.options import SelectionOptions
from colmap_hartley.selection.refine import intrinsic_covariance, variable_params
from colmap_hartley.selection.subsample import subsample_for_selection

__all__ = ["CameraSigma", "model_sigmas", "pp_priors"]


@dataclass(frozen=True)
class CameraSigma:
    """One camera's standard errors in the final model."""

    camera_id: int
    focal: float  # relative (std of log f)
    principal_point: tuple[float, float] | None  # pixels, where the model frees the principal point
    noise_px: float  # the reprojection noise sigma the covariance was scaled by
    focal_marginal: float = float("nan")  # relative, the principal point an unknown of the covariance
    focal_conditional: float = float("nan")  # relative, given the principal point where the model has it
    focal_model: float = 0.0  # relative: the focal's change between principal points at the centre and free
    focal_shared: float = float("nan")  # relative: what errors shared by regions or by images add (`jackknife`)
    trusted: bool = False  # "ok": `focal` within the bound an "ok" before mapping has (set by the caller)


def pp_priors(rec: pycolmap.Reconstruction, options: CalibrationOptions) -> dict[int, tuple[float, float]]:
    """camera_id -> the std (px, per axis) of its true principal point about the image centre, from the sizes of
    the model's images as before mapping (`principal_point_priors`; the widest of a camera's images)."""
    registered = [im for im in rec.images.values() if im.has_pose]
    sizes = {im.name: (im.camera.width, im.camera.height) for im in registered}
    priors = principal_point_priors(sizes, {n: (w / 2, h / 2) for n, (w, h) in sizes.items()},
                                    options.principal_point_sigma, options.principal_point, options.crop_min_keep)
    out: dict[int, tuple[float, float]] = {}
    for im in registered:
        (sx, sy), (ox, oy) = priors[im.name].sigma_px, out.get(int(im.camera_id), (0.0, 0.0))
        out[int(im.camera_id)] = (max(ox, sx), max(oy, sy))
    return out


def _held_focal_variance(c: np.ndarray, f_rows: list[int], p_rows: list[int], prior_var: np.ndarray) -> float:
    """Var of log f (times f^2) for a focal estimated with the principal point held at the centre: the
    conditional variance given the principal point, plus the prior's variance per axis (the true point's
    distance from the centre) carried by the regression of f on the point (g = C_fp C_pp^-1)."""
    f_var = float(np.mean([c[r, r] for r in f_rows]))
    C_fp = np.mean(c[np.ix_(f_rows, p_rows)], axis=0)
    C_pp = c[np.ix_(p_rows, p_rows)]
    try:
        g = np.linalg.solve(C_pp, C_fp)
    except np.linalg.LinAlgError:
        return f_var
    return max(f_var - float(g @ C_fp), 0.0) + float(np.sum(prior_var * g ** 2))


def model_sigmas(rec: pycolmap.Reconstruction, options: SelectionOptions, *, num_threads: int,
                 free_principal_points: set[int] = frozenset(),
                 pp_prior: dict[int, tuple[float, float]] | None = None,
                 model_spread: dict[int, float] | None = None, seed: int = 0) -> dict[int, CameraSigma]:
    """camera_id -> its sigmas in `rec` as it is (no refinement); {} when the covariance fails (a
    degenerate model). `free_principal_points`: the cameras whose principal point the model frees; the
    others are held at the centre, which is `pp_prior[camera]` px off per axis (one std; `pp_priors`).
    `model_spread`: camera -> |log| of its focal's change between the model selection's two fits
    (every principal point at the centre, every one free), added in quadrature: the covariance
    describes the noise of the chosen model, and which model is right is uncertain too (on the
    rendered bench the covariance alone covered 62 % of the errors at 2 sigma; docs/reliability.md).
    `Selection.focal_spread` gives none where the data rejected the centre for every camera.
    Beyond `options.max_observations` the covariance is that of a random subset of the tracks (`seed`),
    scaled to the whole model's by each camera's share of its observations. In a model of three or more
    images a third term, in quadrature, is what errors shared by neighbouring points, or by the
    observations of one image, add beyond the covariance (`jackknife`)."""
    pp_nuisance = rec.num_reg_images() >= options.pp_min_images
    sub, obs = subsample_for_selection(rec, options, seed)
    share = obs.share(sub) or {}
    cov = intrinsic_covariance(sub, principal_point_free=pp_nuisance, options=options, num_threads=num_threads,
                               share=share)
    if not cov:
        return {}
    n_intr = sum(len(c) for c in cov.values())
    noise = math.sqrt(noise_variance(sub, n_intr, obs))
    # Principal points refitted only where the model frees every one (one refit cannot free some).
    all_free = bool(free_principal_points) and set(map(int, rec.cameras)) <= set(map(int, free_principal_points))
    shared = correlated_focal_variances(rec, options, refine_pp=all_free, num_threads=num_threads,
                                        seed=seed) if pp_nuisance else {}
    out = {}
    for cid, c in cov.items():
        cam = rec.cameras[cid]
        idx = variable_params(cam, True, pp_nuisance, options.refine_extra_params)
        if c.shape[0] != len(idx):
            continue
        f_rows = [idx.index(i) for i in cam.focal_length_idxs()]
        focal = mean_focal(cam)
        f_var = max(float(np.mean([c[r, r] for r in f_rows])), 0.0)
        marginal, conditional = f_var, float("nan")
        pp = None
        if pp_nuisance:
            rows = [idx.index(i) for i in cam.principal_point_idxs()]
            if cid in free_principal_points:
                pp = tuple(noise * math.sqrt(max(float(c[r, r]), 0.0)) for r in rows)
            elif (pp_prior or {}).get(int(cid)):
                # held at the centre: the model's focal is the one that fits that point, not the best one
                prior_var = (np.asarray(pp_prior[int(cid)], float) / noise) ** 2
                f_var = _held_focal_variance(c, f_rows, rows, prior_var)
                conditional = _held_focal_variance(c, f_rows, rows, np.zeros(2))
        rel = noise / focal
        spread = (model_spread or {}).get(int(cid), 0.0)
        corr = shared.get(cid, 0.0)
        out[int(cid)] = CameraSigma(int(cid), math.sqrt(rel**2 * f_var + spread**2 + corr), pp, noise,
                                    rel * math.sqrt(marginal), rel * math.sqrt(conditional), spread,
                                    math.sqrt(corr) if cid in shared else float("nan"))
    return out
