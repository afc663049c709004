"""The one bundle-adjustment set-up of the two-view model and the model selection (pycolmap 4.2.1)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import pycolmap

__all__ = ["BA_MIN_RESIDUALS_FOR_THREADS", "BundleSettings", "Loss", "bundle_adjuster"]

# From this many residuals a solve uses its threads (COLMAP: 50000; docs/measurements.md, "Seed and mapping").
BA_MIN_RESIDUALS_FOR_THREADS = 10_000


class Loss(StrEnum):
    TRIVIAL = "trivial"
    CAUCHY = "cauchy"
    HUBER = "huber"
    SOFT_L1 = "soft_l1"


_LOSSES = {Loss.TRIVIAL: pycolmap.LossFunctionType.TRIVIAL, Loss.CAUCHY: pycolmap.LossFunctionType.CAUCHY,
           Loss.HUBER: pycolmap.LossFunctionType.HUBER, Loss.SOFT_L1: pycolmap.LossFunctionType.SOFT_L1}


@dataclass(frozen=True, kw_only=True)
class BundleSettings:
    """What a bundle adjustment refines and how long it may run."""

    refine_focal_length: bool = True
    refine_principal_point: bool = False
    refine_extra_params: bool = False
    max_num_iterations: int = 100
    tolerance: float | None = None  # Ceres' function, gradient and parameter tolerances (None: Ceres')
    loss: Loss | None = None  # None: COLMAP's default loss
    loss_scale: float = 1.0  # pixels
    initial_trust_region_radius: float | None = None  # None: Ceres' (1e4)


def bundle_adjuster(rec: pycolmap.Reconstruction, config: pycolmap.BundleAdjustmentConfig, settings: BundleSettings,
                    *, num_threads: int) -> pycolmap.CeresBundleAdjuster:
    """COLMAP's Ceres bundle adjuster of `rec` (changed in place by ``solve()``) for `config`."""
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = settings.refine_focal_length
    ba.refine_principal_point = settings.refine_principal_point
    ba.refine_extra_params = settings.refine_extra_params
    ba.print_summary = False
    if settings.loss is not None:
        ba.ceres.loss_function_type = _LOSSES[settings.loss]
        ba.ceres.loss_function_scale = settings.loss_scale
    solver = ba.ceres.solver_options
    solver.num_threads = num_threads
    ba.ceres.min_num_residuals_for_cpu_multi_threading = BA_MIN_RESIDUALS_FOR_THREADS
    solver.max_num_iterations = settings.max_num_iterations
    if settings.tolerance is not None:
        solver.function_tolerance = solver.gradient_tolerance = solver.parameter_tolerance = settings.tolerance
    if settings.initial_trust_region_radius is not None:
        solver.initial_trust_region_radius = settings.initial_trust_region_radius
    return pycolmap.create_default_ceres_bundle_adjuster(ba, config, rec)
