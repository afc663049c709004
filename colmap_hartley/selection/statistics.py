"""The test of two nested least-squares fits: F-test, likelihood ratio and BIC (docs/measurements.md,
"Model selection after mapping": why significance alone is not the rule)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from scipy.special import fdtrc  # F's survival function (scipy.stats is slow to import)

from colmap_hartley.selection.refine import Fit

__all__ = ["NestedTest", "nested_test"]


@dataclass
class NestedTest:
    """The smaller model against the larger on the same observations; sigma from the larger's residuals."""

    extra_params: int
    observations: int
    dof: int
    sigma_px: float
    rss_small: float
    rss_large: float
    delta_rss: float
    rms_small_px: float
    rms_large_px: float
    F: float
    p_value: float
    chi2: float
    chi2_per_param: float
    delta_bic: float  # positive: the BIC favours the larger model
    significant: bool  # the F-test at alpha
    bic_prefers_large: bool

    @property
    def prefers_large(self) -> bool:
        """Significant and favoured by the BIC: the larger model fits better."""
        return self.significant and self.bic_prefers_large

    def summary(self) -> str:
        return f"F = {self.F:.1f}, p = {self.p_value:.1e}, dBIC = {self.delta_bic:.0f}"


def nested_test(small: Fit, large: Fit, *, alpha: float) -> NestedTest:
    """F-test, likelihood ratio (chi^2 with sigma from the larger model) and BIC of two nested
    least-squares fits on the same observations."""
    q = large.num_intrinsics - small.num_intrinsics
    if q <= 0:
        raise ValueError("the larger model must have more intrinsic parameters")
    n = large.num_observations
    dof = large.dof
    drss = small.rss - large.rss
    rms = [math.sqrt(f.rss / (2 * max(f.num_observations, 1))) for f in (small, large)]
    if dof <= 0 or not large.rss > 0:
        # More parameters than observations, or an exact fit (a tiny model of identical photos): no
        # residual variance to test against, so no evidence for the larger model.
        return NestedTest(q, n, dof, 0.0, small.rss, large.rss, drss, *rms, 0.0, 1.0, 0.0, 0.0, -math.inf,
                          False, False)
    s2 = large.rss / dof
    F = (drss / q) / s2
    p = float(fdtrc(q, dof, F)) if F > 0 else 1.0
    chi2 = drss / s2
    delta_bic = chi2 - q * math.log(2 * n)
    return NestedTest(q, n, dof, math.sqrt(s2), small.rss, large.rss, drss, *rms, F, p, chi2, chi2 / q,
                      delta_bic, bool(p < alpha), bool(delta_bic > 0))
