"""The options of the model selection after mapping (figures: docs/measurements.md, "Model selection after
mapping" and "Outliers and the principal point")."""

from __future__ import annotations

from dataclasses import dataclass

from colmap_hartley.colmap.bundle_adjustment import Loss
from colmap_hartley.validation import check_fields

__all__ = ["SelectionOptions"]


@dataclass(kw_only=True)
class SelectionOptions:
    # Test, after mapping, whether shared cameras should be split and principal points freed.
    enabled: bool = True
    # Significance of the F-test (nested least squares, sigma from the larger model's residuals).
    alpha: float = 1e-3
    # A split must change some image's focal length by this much (relative) ...
    split_min_focal_change: float = 0.01
    # ... by more than this many of its standard errors (split model's BA covariance).
    split_z: float = 3.0
    # A principal point is freed only when it moves by more than this fraction of the larger image
    # side from the centre (3 x the 1 % within which real cameras put it) ...
    pp_min_shift: float = 0.03
    # ... is determined (one standard error, each coordinate) to better than this fraction ...
    pp_max_sigma: float = 0.01
    # ... and by more than this many standard errors (Wald, 2 dof).
    pp_z: float = 3.0
    # ... on a camera whose focal length the free model determines to this (relative std): under a
    # weaker perspective (forward motion) the principal point rides on the focal length.
    pp_max_focal_sigma: float = 0.01
    # and lies inside the image, at least this fraction of its side from the border.
    pp_min_border: float = 0.05
    # A camera needs at least this many observations for its principal point to ask for the freeing
    # (a determined one with fewer is then freed with the others).
    pp_min_observations: int = 500
    # ... in a model of at least this many images (two views cannot separate the principal points
    # from their relative pose).
    pp_min_images: int = 3
    # Bundle adjustment: loss for all refinements ("trivial", "cauchy", "huber", "soft_l1") and
    # its scale in pixels.
    loss: Loss = Loss.TRIVIAL
    loss_scale: float = 1.0
    max_num_iterations: int = 100
    tolerance: float = 1e-10  # Ceres' function, gradient and parameter tolerances
    # Refine the distortion parameters as the mapper does.
    refine_extra_params: bool = True
    # Block-coordinate rounds for a subset of free principal points (see `refine`).
    max_alternations: int = 15
    alternation_tolerance: float = 1e-6
    # Before the final fit with freed principal points, observations whose error a Gaussian of the
    # model's robust sigma would exceed with probability below this leave the model: the tail of
    # real residuals is far heavier and pulls the principal points. Models that keep the centre are
    # not trimmed (their misfit is the model's). 0: no trim.
    trim_alpha: float = 1e-3
    # A refinement that leaves more than this share of the observations behind their cameras failed.
    max_behind: float = 0.01
    # The tests and the sigmas after mapping use a random subset of whole tracks holding about this
    # many observations (0: all), at least `min_observations_per_image` in every image that has them:
    # their cost then no longer grows with the points (it still does with the images: docs/scaling.md).
    max_observations: int = 30_000
    min_observations_per_image: int = 100
    # The focal sigma after mapping adds what errors shared by neighbouring points add beyond the
    # covariance: the spread of refits that each leave out one of this many regions of the scene (k-means
    # blocks of the points; `jackknife`), 0: none, on a random subset of whole tracks of about
    # `jackknife_observations`. Blocks of fewer than `jackknife_min_points` points are too few to say
    # anything; each refit starts at the model and runs at most `jackknife_iterations` iterations to
    # `jackknife_tolerance`. A second jackknife leaves out one of `jackknife_image_groups` random groups
    # of images at a time (0: none): what each photo's own errors move every focal by.
    jackknife_blocks: int = 16
    jackknife_image_groups: int = 16
    jackknife_observations: int = 8_000
    jackknife_min_points: int = 20
    jackknife_iterations: int = 25
    jackknife_tolerance: float = 1e-8

    def __post_init__(self):
        check_fields(self, positive=("alpha", "split_z", "pp_z", "loss_scale", "max_num_iterations", "tolerance",
                                     "jackknife_iterations", "jackknife_tolerance",
                                     "max_alternations", "alternation_tolerance", "pp_min_images"),
                     non_negative=("pp_min_observations", "trim_alpha", "max_observations",
                                   "min_observations_per_image", "jackknife_blocks", "jackknife_image_groups",
                                   "jackknife_min_points", "jackknife_observations"),
                     fractions=("max_behind", "split_min_focal_change", "pp_min_shift", "pp_max_sigma",
                                "pp_max_focal_sigma", "pp_min_border"))
