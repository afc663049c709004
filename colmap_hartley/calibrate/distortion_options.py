"""Whether and how radial distortion is estimated before the focal lengths (figures behind the
defaults: docs/measurements.md, "Lens distortion")."""

from __future__ import annotations

from dataclasses import dataclass

from colmap_hartley.validation import OptionError, check_fields

__all__ = ["DistortionOptions"]


@dataclass(kw_only=True)
class DistortionOptions:
    """The lens stage (`stage`), a pair's search and judgement (`distortion_pair`) and the pooling per
    image (`distortion_pool`). kappa is in units of the half diagonal (relative radial displacement at
    the corner, `radial`)."""

    # One radial parameter per image before Hartley's solver (radial camera models); off: a pinhole F.
    enabled: bool = True
    # Each image's lens from its strongest pairs (their union; 0: every pair): the costliest per-pair step.
    max_pairs_per_image: int = 5
    # A camera's images share one lens unless that raises the pooling's robust chi-square this much per image.
    share_lens_max_chi2: float = 4.0
    # Up to this many images the pooling has no redundancy to measure a pair's scatter: block bootstrap.
    few_images: int = 3
    # Resamples of that block bootstrap (the value `block_bootstrap` takes for few images).
    few_images_bootstrap: int = 20
    # Central-difference step in kappa for the focal's sensitivity to the distortion.
    jacobian_step: float = 0.002
    # The sampled range of one shared kappa: strong barrel (near the fold, -4/27) to strong pincushion.
    kappa_range: tuple[float, float] = (-0.14, 0.14)
    # The sampling step: half the width of the basin on real pairs; the joint fit does the rest.
    grid_step: float = 0.02
    # Matches used for the sampling (a deterministic subset; the joint fit uses them all).
    grid_max_matches: int = 300
    # IRLS iterations per candidate F.
    grid_irls_iterations: int = 5
    # Threshold (px) of the initial robust F when none is given: COLMAP's, keeping matches only a lens explains.
    init_max_error: float = 4.0
    # The noise sigma is measured on the residuals within this band (px; COLMAP's threshold).
    band_px: float = 4.0
    # Robust loss: Cauchy at this many noise sigmas (its 95 %-efficiency constant).
    cauchy: float = 2.385
    # The noise sigma (px) is the MAD of the residuals, kept within these bounds.
    sigma_bounds_px: tuple[float, float] = (0.05, 3.0)
    # A pair identifies its kappas when both sigmas are below this (1 % at the corner, ~9 px on 1536 x 1024).
    max_pair_sigma: float = 0.01
    # Fewer matches give no estimate (distortion and F trade off).
    min_inliers: int = 30
    # The joint fit stops when its cost falls by less than this (units of sigma^2): a fraction of kappa's sigma.
    lm_tolerance: float = 0.01
    # Resamples of a spatial block bootstrap of a pair's kappa covariance (0: off): curvature misses regional errors.
    block_bootstrap: int = 0
    # That bootstrap's cells: a block_grid x block_grid grid over image 1.
    block_grid: int = 4
    # Prior N(0, prior_sigma^2) on every kappa: real lenses stay within a few percent; it decides only unseen ones.
    prior_sigma: float = 0.05
    # An image's kappa is "identified" when its posterior sigma is below this fraction of the prior's.
    identified_fraction: float = 0.2
    # ... and used only this many sigmas away from 0: a lens the data do not ask for only adds its noise.
    min_z: float = 3.0
    # Cauchy constant of the pooling (on the Mahalanobis distance of a pair's 2-D measurement).
    pool_cauchy: float = 3.0

    def __post_init__(self):
        check_fields(self, positive=("share_lens_max_chi2", "jacobian_step", "grid_step", "grid_max_matches",
                                     "grid_irls_iterations", "init_max_error", "band_px", "cauchy", "max_pair_sigma",
                                     "min_inliers", "lm_tolerance", "block_grid", "prior_sigma", "pool_cauchy"),
                     non_negative=("block_bootstrap", "few_images", "few_images_bootstrap", "min_z",
                                   "max_pairs_per_image"),
                     fractions=("identified_fraction",))
        lo, hi = self.kappa_range
        if not lo < 0 < hi:
            raise OptionError(f"kappa_range: expected min < 0 < max, got {list(self.kappa_range)}")
        if not 0 < self.sigma_bounds_px[0] < self.sigma_bounds_px[1]:
            raise OptionError(f"sigma_bounds_px: expected 0 < min < max, got {list(self.sigma_bounds_px)}")
