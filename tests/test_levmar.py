"""The bounded Levenberg-Marquardt solver (scp/models/levmar.py) against scipy's
least_squares (trust-region reflective) and the KKT conditions of the bounded problem."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from scp.models.levmar import levenberg_marquardt


def _problem(seed: int):
    """A random smooth nonlinear least-squares problem: r(x) = tanh(A x) * c + B x^2 - y
    (m = 30 residuals, n = 6 parameters) with a box that binds some of its parameters."""
    rng = np.random.default_rng(seed)
    m, n = 30, 6
    A = rng.normal(size=(m, n))
    B = 0.1 * rng.normal(size=(m, n))
    c = rng.uniform(0.5, 2.0, size=m)
    y = rng.normal(size=m)

    def fun(x):
        return np.tanh(A @ x) * c + B @ (x * x) - y

    def jac(x):
        t = np.tanh(A @ x)
        return (1 - t * t)[:, None] * c[:, None] * A + 2 * B * x[None, :]

    lb = np.where(rng.random(n) < 0.5, -np.inf, rng.uniform(-1.0, -0.05, n))
    ub = np.where(rng.random(n) < 0.5, np.inf, rng.uniform(0.05, 1.0, n))
    x0 = np.clip(rng.normal(scale=0.3, size=n), np.where(np.isfinite(lb), lb, -9) + 1e-3,
                 np.where(np.isfinite(ub), ub, 9) - 1e-3)
    return fun, jac, x0, lb, ub


def _projected_gradient(g, x, lb, ub):
    """The gradient with the components that point out of the box at an active bound
    dropped (zero at a KKT point)."""
    out = g.copy()
    out[(x <= lb + 1e-9) & (g > 0)] = 0.0
    out[(x >= ub - 1e-9) & (g < 0)] = 0.0
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_reaches_trf_cost_and_the_kkt_conditions(seed):
    fun, jac, x0, lb, ub = _problem(seed)
    ref = least_squares(fun, x0, jac=jac, bounds=(lb, ub), method="trf", x_scale="jac",
                        ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=2000)
    sol = levenberg_marquardt(fun, jac, x0, lb, ub, max_nfev=500, ftol=1e-12,
                              xtol=1e-12, gtol=1e-10)
    assert np.all(sol.x >= lb) and np.all(sol.x <= ub)
    # a local minimiser: no descent left inside the box (scaled by the residual size)
    g = jac(sol.x).T @ fun(sol.x)
    scale = np.linalg.norm(jac(sol.x), axis=0) * max(np.linalg.norm(fun(sol.x)), 1e-12)
    assert np.max(np.abs(_projected_gradient(g, sol.x, lb, ub)) / scale) < 1e-4
    # as low as scipy's from the same start (a non-convex problem: another basin may be
    # lower still, never one the reference finds and this misses by more than a sliver)
    assert sol.cost <= ref.cost * (1 + 1e-6) + 1e-9 or np.isclose(sol.cost, ref.cost,
                                                                    rtol=1e-3)
    assert sol.cost == pytest.approx(0.5 * float(fun(sol.x) @ fun(sol.x)))
    np.testing.assert_allclose(sol.jac, jac(sol.x))


def test_a_linear_problem_is_solved_in_one_step_like_lstsq():
    rng = np.random.default_rng(3)
    A, y = rng.normal(size=(50, 8)), rng.normal(size=50)
    sol = levenberg_marquardt(lambda x: A @ x - y, lambda x: A, np.zeros(8),
                              np.full(8, -np.inf), np.full(8, np.inf), max_nfev=50)
    np.testing.assert_allclose(sol.x, np.linalg.lstsq(A, y, rcond=None)[0], rtol=1e-6,
                               atol=1e-8)
    assert sol.njev <= 6


def test_a_bound_that_binds_holds_its_variable_there_like_lsq_linear():
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(5)
    A, y = rng.normal(size=(40, 5)), 3.0 * rng.normal(size=40)
    lb, ub = np.full(5, -0.2), np.full(5, 0.2)
    ref = lsq_linear(A, y, bounds=(lb, ub), tol=1e-12)
    sol = levenberg_marquardt(lambda x: A @ x - y, lambda x: A, np.zeros(5), lb, ub,
                              max_nfev=200, ftol=1e-14, xtol=1e-14)
    assert np.any(np.isclose(np.abs(ref.x), 0.2))        # the box binds
    np.testing.assert_allclose(sol.x, ref.x, atol=1e-6)


def test_a_parameter_without_effect_is_not_moved():
    """An exponentiated term far below the others has a vanishing column: the scaled step
    would fling it across its box, so it is held."""
    rng = np.random.default_rng(7)
    A, y = rng.normal(size=(30, 3)), rng.normal(size=30)

    def fun(x):
        return A @ x[:3] + np.exp(x[3]) - y

    def jac(x):
        return np.hstack([A, np.full((30, 1), np.exp(x[3]))])

    lb = np.array([-np.inf] * 3 + [np.log(1e-9)])
    ub = np.array([np.inf] * 3 + [np.log(1e6)])
    x0 = np.array([0.0, 0.0, 0.0, np.log(1e-9)])
    sol = levenberg_marquardt(fun, jac, x0, lb, ub, max_nfev=100)
    assert sol.x[3] == pytest.approx(np.log(1e-9))
    np.testing.assert_allclose(sol.x[:3], np.linalg.lstsq(A, y, rcond=None)[0], atol=1e-5)


def test_the_evaluation_budget_is_kept():
    fun, jac, x0, lb, ub = _problem(11)
    calls = []
    sol = levenberg_marquardt(lambda x: calls.append(1) or fun(x), jac, x0, lb, ub,
                              max_nfev=7, ftol=0, xtol=0, gtol=0)
    assert len(calls) == sol.nfev <= 7
