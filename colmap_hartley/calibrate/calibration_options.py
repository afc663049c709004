"""How pairs are judged and combined into focal lengths (figures behind the defaults:
docs/measurements.md, "Calibration")."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from colmap_hartley.calibrate.principal import PrincipalPointMode
from colmap_hartley.validation import OptionError, check_fields

__all__ = ["CalibrationOptions", "ShareMode"]


class ShareMode(StrEnum):
    AUTO = "auto"  # one focal for images of one size when the pairs agree
    ALWAYS = "always"
    NEVER = "never"


@dataclass(kw_only=True)
class CalibrationOptions:
    """The focal lengths from the pairs: a pair's gates (`pair_focals`), the fit (`focal_fit`) and camera
    sharing (`camera_sharing`)."""

    # Bootstrap resamples of each pair's inliers: enough for a spread, cheap with the batch solver.
    bootstrap_samples: int = 32
    # The principal point's std about the centre (fraction of the larger side) for a camera's size: widens sigma.
    principal_point_sigma: float = 0.01
    # Where the principal points may be: from the image sizes (auto), near the centre, or anywhere (`principal`).
    principal_point: PrincipalPointMode = PrincipalPointMode.AUTO
    # A cropped photo keeps at least this fraction of each side (its pp prior: `principal.crop_offset_std`).
    crop_min_keep: float = 0.5
    # A pair's focal lengths are used only when this fraction of its resamples also gives real ones...
    min_ok_fraction: float = 0.8
    # ... and their spread (std of log f, ~ relative error) is below this.
    max_pair_sigma: float = 0.10
    # Below this conditioning the optical axes (nearly) meet: ill-conditioned however tight the bootstrap.
    min_conditioning: float = 0.02
    # Pairs with fewer inliers give no estimate.
    min_inliers: int = 30
    # A pair whose inliers one homography explains this well is a plane or a pure rotation: no focal lengths.
    max_homography_ratio: float = 0.9
    # One focal for images of one size: "auto" only on positive evidence that they are one camera.
    share: ShareMode = ShareMode.AUTO
    # That evidence: their true focal spread (std of log f) is below this ...
    share_max_spread: float = 0.02
    # ... with this confidence (a bound on the measured spread: noise only widens a spread).
    share_confidence: float = 0.95
    # One focal of a size class no pair identifies, from all its pairs: kept when its bootstrap spread is below this ...
    max_shared_sigma: float = 0.10
    # ... and when this fraction of its pairs, each alone, has its minimum within 15 % of the pooled one.
    min_shared_agreement: float = 0.5
    # How far the fit's weights are drawn from each pair's own spread toward the typical pair's (0: none).
    pair_sigma_shrink: float = 0.0
    # Pairs that disagree beyond their bootstraps share errors no bootstrap sees: a variance common to all
    # pairs, estimated from that disagreement, is added to each (random effects; off: the bootstraps alone).
    pair_misfit: bool = True
    # Smallest relative spread of a pair's focal lengths: the bootstrap cannot see every error (pp, distortion).
    min_pair_sigma: float = 0.003
    # Focal lengths outside [min, max] x the larger image side are implausible for any camera.
    focal_bounds: tuple[float, float] = (0.1, 20.0)
    # "ok" promises: at most 1 in 200 of the "ok" focal lengths are off by more than this (relative) ...
    claim_max_error: float = 0.10
    # ... where 1 in 200 errors exceed this many sigmas: the 99.5 % quantile of |error| / sigma on the
    # simulation bench (docs/reliability.md; 4.9 and 6.0 on its two halves, a Gaussian's would be 2.81).
    # Hence "ok" when sigma <= claim_max_error / claim_tail_z.
    claim_tail_z: float = 5.0

    @property
    def max_claim_sigma(self) -> float:
        """The largest sigma an "ok" focal may have (2 % at the defaults)."""
        return self.claim_max_error / self.claim_tail_z

    def __post_init__(self):
        check_fields(self, non_negative=("bootstrap_samples", "principal_point_sigma", "min_conditioning",
                                         "min_inliers", "min_pair_sigma"),
                     positive=("max_pair_sigma", "share_max_spread", "max_shared_sigma", "claim_max_error",
                               "claim_tail_z"),
                     fractions=("min_ok_fraction", "share_confidence", "pair_sigma_shrink", "crop_min_keep",
                                "max_homography_ratio", "min_shared_agreement"))
        lo, hi = self.focal_bounds
        if not 0 < lo < hi:
            raise OptionError(f"focal_bounds: expected 0 < min < max, got {list(self.focal_bounds)}")
