"""The numpy Levenberg-Marquardt against scipy.optimize.least_squares (an independent implementation of
the same cost) on seeded robust fits with outliers, every loss."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from colmap_hartley.solver.least_squares import LOSSES, levenberg_marquardt, robust_cost


def _problem(seed: int):
    """A damped oscillation a exp(-b t) cos(c t + d) + e, noise 0.05, 15 % gross outliers."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 6, 120)
    truth = np.array([rng.uniform(1, 2), rng.uniform(0.1, 0.5), rng.uniform(1, 3), rng.uniform(0, 1),
                      rng.uniform(-1, 1)])

    def model(p):
        return p[0] * np.exp(-p[1] * t) * np.cos(p[2] * t + p[3]) + p[4]

    y = model(truth) + rng.normal(0, 0.05, t.size)
    bad = rng.random(t.size) < 0.15
    y[bad] += rng.uniform(-2, 2, bad.sum())
    return (lambda p: model(p) - y), truth * (1 + rng.normal(0, 0.05, 5)), truth


@pytest.mark.parametrize("loss", LOSSES)
def test_it_reaches_the_cost_scipy_reaches(loss):
    for seed in range(12):
        fun, x0, truth = _problem(seed)
        ref = least_squares(fun, x0, loss=loss, f_scale=0.1, method="trf", x_scale=1.0)
        own = levenberg_marquardt(fun, x0, loss=loss, scale=0.1)
        best = robust_cost(fun(ref.x), loss, 0.1)
        assert np.isfinite(own.cost) and own.cost <= best * (1 + 1e-6) + 1e-12, (seed, own.cost, best)
        assert own.cost == pytest.approx(robust_cost(fun(own.x), loss, 0.1))
        if loss == "cauchy":  # a redescending loss recovers the truth despite the outliers
            assert np.allclose(own.x, truth, atol=0.05), (seed, own.x, truth)


def test_it_stops_at_a_minimum_and_never_raises_the_cost():
    fun, x0, _ = _problem(3)
    once = levenberg_marquardt(fun, x0, loss="cauchy", scale=0.1)
    again = levenberg_marquardt(fun, once.x, loss="cauchy", scale=0.1)
    assert once.converged and again.cost <= once.cost * (1 + 1e-9)
    few = levenberg_marquardt(fun, x0, loss="cauchy", scale=0.1, max_iterations=1)
    assert few.cost <= robust_cost(fun(x0), "cauchy", 0.1)


def test_an_unknown_loss_is_refused():
    with pytest.raises(ValueError, match="loss"):
        levenberg_marquardt(lambda p: p, np.zeros(2), loss="tukey")
