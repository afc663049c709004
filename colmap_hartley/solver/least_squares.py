"""Levenberg-Marquardt for small robust least squares (a handful of parameters, many residuals), numpy only.

scipy.optimize does this too, but importing it costs about 0.5 s on every command, longer than the
refinements of a small collection take. The robust loss is handled by iteratively reweighted least
squares: each step solves the weighted normal equations with weights rho'(z), z = (r / scale)^2, and is
kept only if it lowers the robust cost, so the cost falls monotonically to a stationary point of it.
The loss names and the cost's definition are scipy.optimize.least_squares' ("linear", "huber",
"soft_l1", "cauchy"; cost = 0.5 sum scale^2 rho(z)).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["LOSSES", "Solution", "levenberg_marquardt", "robust_cost"]

LOSSES = ("linear", "huber", "soft_l1", "cauchy")


@dataclass(frozen=True)
class Solution:
    x: np.ndarray
    cost: float
    nfev: int  # residual evaluations, the Jacobian's included
    converged: bool


def _rho(z: np.ndarray, loss: str) -> np.ndarray:
    if loss == "linear":
        return z
    if loss == "huber":
        return np.where(z <= 1, z, 2 * np.sqrt(z) - 1)
    if loss == "soft_l1":
        return 2 * (np.sqrt(1 + z) - 1)
    if loss == "cauchy":
        return np.log1p(z)
    raise ValueError(f"Unknown loss: {loss!r} (one of {', '.join(LOSSES)})")


def _weights(z: np.ndarray, loss: str) -> np.ndarray:
    """rho'(z): each residual's weight in the reweighted normal equations."""
    if loss == "linear":
        return np.ones_like(z)
    if loss == "huber":
        return np.where(z <= 1, 1.0, 1 / np.sqrt(np.maximum(z, 1)))
    if loss == "soft_l1":
        return 1 / np.sqrt(1 + z)
    return 1 / (1 + z)  # cauchy


def robust_cost(r: np.ndarray, loss: str = "linear", scale: float = 1.0) -> float:
    """0.5 * sum scale^2 rho((r / scale)^2)."""
    return float(0.5 * scale**2 * np.sum(_rho((r / scale) ** 2, loss)))


def levenberg_marquardt(fun: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, *, loss: str = "linear",
                        scale: float = 1.0, max_iterations: int = 50, tolerance: float = 1e-8) -> Solution:
    """Minimise robust_cost(fun(x), loss, scale) from x0; the Jacobian by forward differences.
    Stops when a kept step lowers the cost by less than `tolerance` of it, or moves x by less than
    `tolerance` (relative), or when no damping finds a lower cost."""
    _rho(np.zeros(1), loss)  # an unknown loss fails here, not after the first evaluations
    x = np.asarray(x0, dtype=np.float64).copy()
    r = fun(x)
    nfev, cost = 1, robust_cost(r, loss, scale)
    damping, converged = 1e-3, False
    h, unit = np.sqrt(np.finfo(float).eps), np.eye(len(x))
    for _ in range(max_iterations):
        steps = h * np.maximum(1.0, np.abs(x))
        J = np.stack([(fun(x + unit[k] * steps[k]) - r) / steps[k] for k in range(len(x))], axis=1)
        nfev += len(x)
        w = _weights((r / scale) ** 2, loss)
        A, g = J.T @ (w[:, None] * J), J.T @ (w * r)
        diag = np.maximum(np.diag(A), 1e-12)  # Marquardt's scaling: the step is invariant to the units of x
        while damping < 1e12:
            try:
                dx = -np.linalg.solve(A + damping * np.diag(diag), g)
            except np.linalg.LinAlgError:
                damping *= 10
                continue
            r_new = fun(x + dx)
            nfev += 1
            cost_new = robust_cost(r_new, loss, scale)
            if np.isfinite(cost_new) and cost_new < cost:
                break
            damping *= 10
        else:
            return Solution(x, cost, nfev, True)  # no damping lowers the cost: a minimum to precision
        small = cost - cost_new <= tolerance * cost or np.linalg.norm(dx) <= tolerance * (1 + np.linalg.norm(x))
        x, r, cost, damping = x + dx, r_new, cost_new, max(damping / 10, 1e-12)
        if small:
            converged = True
            break
    return Solution(x, cost, nfev, converged)
