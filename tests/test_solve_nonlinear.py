"""The basis-model solver (scp.solve.nonlinear.BasisLSQ) against independent references:
scipy's least_squares and SLSQP from many random starts, the exact affine solver, the KKT
conditions, and the command line.

Basis models here are built in the test: six actuators on 0..500 kPa, effective pressures
above a 50 kPa threshold with scale 500, random gains that move the tip tens to hundreds of
millimetres over the box.

The least-norm claims are checked only where they are sound for a local method started at a
few points: degree-1 models with thresholds and mildly quadratic degree-2 models. With
strong products the problem has separated local minima and no such guarantee is made.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares, minimize

from scp.basis import Basis
from scp.model import Channel, Model, load_model, save_model
from scp.solve import solver_for
from scp.solve.boxlsq import LOWER, BoxLSQ
from scp.solve.gauss_newton import GaussNewtonLSQ
from scp.solve.nonlinear import BasisLSQ, _Map, halton

ROOT = Path(__file__).resolve().parents[1]
NAMES = tuple(f"p{j}" for j in range(1, 7))
LO, HI = np.zeros(6), np.full(6, 500.0)


def basis_model(degree=2, seed=0, quad=20.0, lin=150.0, theta=50.0, threshold=True):
    """x = K phi(p) + c with e_j = max(p_j - theta, 0) / 500; gains of linear features
    ~lin mm per unit e, of products ~quad (e <= 0.9, so the tip moves up to a few
    hundred mm)."""
    rng = np.random.default_rng(seed)
    b = Basis(NAMES, degree, (theta,) * 6 if threshold else None, (500.0,) * 6)
    K = rng.normal(0.0, quad, (3, b.n_features))
    K[:, :6] = rng.normal(0.0, lin, (3, 6))
    c = rng.normal(0.0, 20.0, 3)
    inputs = [Channel(n, "kPa", 0.0, 500.0) for n in NAMES]
    outputs = [Channel(n, "mm") for n in ("x", "y", "z")]
    return Model(inputs, outputs, K, c, basis=b)


def reachable_targets(model, rng, count):
    return model.predict(rng.uniform(LO, HI, (count, 6)))


def residual_of(model, p, t):
    return float(np.linalg.norm(model.predict(p) - t))


def energised(p, lo=LO):
    return int(np.sum(p > lo))


# ------------------------------------------------------------------ the model evaluation
@pytest.mark.parametrize("degree", [1, 2, 3])
@pytest.mark.parametrize("threshold", [True, False])
def test_fast_map_is_the_models_predict_and_jacobian(degree, threshold):
    model = basis_model(degree, seed=degree, threshold=threshold)
    h = _Map(model)
    rng = np.random.default_rng(1)
    P = rng.uniform(-20, 520, (40, 6))
    P[:5, :3] = 50.0  # exactly at the threshold
    P[5:10, 3:] = 10.0  # below it
    for p in P:
        x, J = h(p)
        np.testing.assert_allclose(x, model.predict(p), rtol=1e-13, atol=1e-10)
        np.testing.assert_allclose(J, model.jacobian(p), rtol=1e-13, atol=1e-12)


def test_halton_points_are_fixed_and_spread():
    a = halton(4, 6)
    assert np.array_equal(a, halton(4, 6))
    assert a.shape == (4, 6) and np.all((a > 0) & (a < 1))
    assert len({tuple(r) for r in a.round(6)}) == 4


# ------------------------------------------------------------------ reachable targets
@pytest.mark.parametrize("degree,seed", [(1, 0), (2, 1), (2, 2), (3, 3)])
def test_reachable_targets_are_reached_with_a_kkt_certificate(degree, seed):
    model = basis_model(degree, seed)
    solver = BasisLSQ(model, LO, HI)
    T = reachable_targets(model, np.random.default_rng(seed), 12)
    for mode in ("least-norm", "sparse"):
        sol = solver.solve(T, mode)
        assert np.all(sol.residual <= 1e-10), sol.residual.max()  # polished to rounding
        assert sol.reachable.all()
        assert np.all(sol.stationarity <= 1e-6), sol.stationarity.max()
        assert np.all(sol.complementarity <= 1e-6)
        assert np.all((sol.pressures >= LO) & (sol.pressures <= HI))
        np.testing.assert_allclose(sol.predicted, model.predict(sol.pressures), atol=1e-9)
        np.testing.assert_allclose(sol.predicted, T, atol=1e-6)
        assert np.all(sol.iterations > 0) and sol.mode == mode
        assert np.array_equal(sol.active == LOWER, sol.pressures <= LO)


# ------------------------------------------------------------------ minimal residual
def _reference_residual(model, t, rng, starts=30):
    """The best residual scipy's trf reaches from random starts, on the model's own
    predict and jacobian (not the solver's evaluation)."""
    best = np.inf
    for _ in range(starts):
        r = least_squares(lambda p: model.predict(p) - t, rng.uniform(LO, HI),
                          jac=lambda p: model.jacobian(p), bounds=(LO, HI), method="trf",
                          ftol=1e-12, xtol=1e-12, gtol=1e-12)
        best = min(best, residual_of(model, np.clip(r.x, LO, HI), t))
    return best


@pytest.mark.parametrize("degree,seed,quad", [
    (1, 4, 0.0), (2, 5, 20.0), pytest.param(2, 6, 60.0, marks=pytest.mark.slow),
    pytest.param(3, 7, 20.0, marks=pytest.mark.slow)])
@pytest.mark.slow
def test_residual_is_no_worse_than_thirty_random_starts(degree, seed, quad):
    model = basis_model(degree, seed, quad)
    rng = np.random.default_rng(seed + 100)
    reach = reachable_targets(model, rng, 2)
    far = reachable_targets(model, rng, 4) + rng.normal(0, 300, (4, 3))  # mostly outside
    T = np.vstack([reach, far])
    sol = BasisLSQ(model, LO, HI).solve(T)
    unreachable = 0
    for i, t in enumerate(T):
        ref = _reference_residual(model, t, rng)
        assert sol.residual[i] <= ref + 1e-6, (i, sol.residual[i], ref)
        unreachable += ref > 1e-3
    assert unreachable >= 2  # the test did look at unreachable targets


def test_where_dogbox_creeps_trf_finishes():
    # an unreachable target whose optimum leaves inputs under their thresholds (a
    # rank-deficient Jacobian): dogbox alone stalls 1.2 mm short of the best residual
    model = basis_model(1, 17, 0.0)
    rng = np.random.default_rng(17)
    t = model.predict(rng.uniform(LO, HI, (4, 6)))[0] + rng.normal(0, 300, (4, 3))[0]
    sol = BasisLSQ(model, LO, HI).solve(t)
    assert sol.residual[0] > 1.0
    assert sol.residual[0] <= _reference_residual(model, t, rng) + 1e-6


def test_unreachable_target_certificate_is_a_kkt_point_on_the_boundary():
    model = basis_model(2, 7)
    solver = BasisLSQ(model, LO, HI)
    t = model.predict(HI / 2) + np.array([2000.0, -1500.0, 1000.0])
    sol = solver.solve(t)
    assert not sol.reachable[0] and sol.residual[0] > 1.0
    scale = np.abs(2 * model.jacobian(sol.pressures[0]).T @ (sol.predicted[0] - t)).max()
    assert sol.stationarity[0] <= 1e-6 * max(1.0, scale)
    assert np.any(sol.active[0] != 0)  # an unreachable optimum presses on some bound


# ------------------------------------------------------------------ least norm
def _random_minimisers(model, t, rng, tol):
    """Norms of minimisers found independently: least_squares from random starts, and
    SLSQP least norm subject to h(p) = t from random starts (on the solver's fast
    evaluation, checked equal to the model's above, for speed)."""
    h_map = _Map(model)
    last: dict = {}

    def h(p):  # SLSQP asks for the constraint and its Jacobian at the same point: map once
        key = p.tobytes()
        if key not in last:
            last.clear()
            last[key] = h_map(p)
        return last[key]

    out = []
    for _ in range(12):
        r = least_squares(lambda p: model.predict(p) - t, rng.uniform(LO, HI),
                          jac=lambda p: model.jacobian(p), bounds=(LO, HI), method="trf",
                          ftol=1e-12, xtol=1e-12, gtol=1e-12)
        p = np.clip(r.x, LO, HI)
        if residual_of(model, p, t) <= tol:
            out.append(float(np.linalg.norm(p)))
    for _ in range(20):
        r = minimize(lambda p: (p @ p / 500.0 ** 2, 2 * p / 500.0 ** 2), rng.uniform(LO, HI),
                     jac=True, method="SLSQP", bounds=list(zip(LO, HI, strict=True)),
                     constraints=[{"type": "eq", "fun": lambda p: (h(p)[0] - t) / 500,
                                   "jac": lambda p: h(p)[1] / 500}],
                     options={"ftol": 1e-15, "maxiter": 200})
        p = np.clip(r.x, LO, HI)
        if residual_of(model, p, t) <= tol:
            out.append(float(np.linalg.norm(p)))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("degree,seed,quad", [(1, 10, 0.0), (1, 12, 0.0), (2, 10, 20.0)])
def test_least_norm_no_random_minimiser_is_smaller(degree, seed, quad):
    # (the degree-1 seeds are ones where SLSQP alone stops above a threshold: an input that
    # would be cheaper at zero must first pass its threshold, where it moves the tip)
    model = basis_model(degree, seed, quad)
    rng = np.random.default_rng(seed)
    T = reachable_targets(model, rng, 4)
    sol = BasisLSQ(model, LO, HI).solve(T)
    for i, t in enumerate(T):
        norms = _random_minimisers(model, t, rng, 1e-6)
        assert len(norms) >= 5
        ours = float(np.linalg.norm(sol.pressures[i]))
        assert ours <= min(norms) + 1e-6 * ours, (i, ours, min(norms))


def test_least_norm_puts_inputs_that_move_nothing_at_their_minimum():
    # bounds entirely under the thresholds: nothing moves the tip, so p = p_min
    model = basis_model(2, 11)
    for lo in (0.0, 10.0):
        sol = BasisLSQ(model, np.full(6, lo), np.full(6, 40.0)).solve(np.array([1.0, 2.0, 3.0]))
        assert np.array_equal(sol.pressures[0], np.full(6, lo))
        np.testing.assert_allclose(sol.predicted[0], model.offset)
    # a target made with three actuators under their threshold: they are left at zero
    p = np.array([300.0, 0.0, 250.0, 30.0, 420.0, 45.0])
    sol = BasisLSQ(model, LO, HI).solve(model.predict(p))
    assert sol.residual[0] <= 1e-6
    # p with its idle inputs at zero is one minimiser; the least-norm one is no larger
    assert np.linalg.norm(sol.pressures[0]) <= np.linalg.norm(np.where(p > 50, p, 0)) + 1e-6


# ------------------------------------------------------------------ sparse
@pytest.mark.parametrize("degree,seed", [(1, 12), (2, 13)])
def test_sparse_energises_no_more_than_least_norm_at_the_same_residual(degree, seed):
    model = basis_model(degree, seed)
    rng = np.random.default_rng(seed)
    T = np.vstack([reachable_targets(model, rng, 6),
                   reachable_targets(model, rng, 3) + rng.normal(0, 100, (3, 3))])
    solver = BasisLSQ(model, LO, HI)
    ln, sp = solver.solve(T), solver.solve(T, "sparse")
    for i in range(len(T)):
        assert energised(sp.pressures[i]) <= energised(ln.pressures[i])
        assert sp.residual[i] <= ln.residual[i] * (1 + 1e-6) + 1e-6
    assert np.all(sp.residual[:6] <= 1e-6)
    assert np.array_equal((sp.active != LOWER).sum(axis=1), (sp.pressures > LO).sum(axis=1))


def test_sparse_finds_a_target_made_by_three_actuators_with_three():
    model = basis_model(2, 14)
    rng = np.random.default_rng(14)
    solver = BasisLSQ(model, LO, HI)
    for _ in range(4):
        p = np.zeros(6)
        on = rng.choice(6, 3, replace=False)
        p[on] = rng.uniform(120, 480, 3)
        sol = solver.solve(model.predict(p), "sparse")
        assert sol.residual[0] <= 1e-6
        assert energised(sol.pressures[0]) <= 3


# ------------------------------------------------------------------ affine agreement
def test_identity_basis_gives_the_exact_affine_answer():
    rng = np.random.default_rng(15)
    K = rng.normal(0, 0.4, (3, 6))
    c = rng.normal(0, 5, 3)
    model = Model([Channel(n, "kPa", 0.0, 500.0) for n in NAMES],
                  [Channel(n, "mm") for n in "xyz"], K, c)
    assert model.is_affine
    T = np.vstack([reachable_targets(model, rng, 8), rng.normal(0, 300, (6, 3))])
    ours, exact = BasisLSQ(model, LO, HI), BoxLSQ(K, c, LO, HI)
    for mode in ("least-norm", "sparse"):
        a, b = ours.solve(T, mode), exact.solve(T, mode)
        np.testing.assert_allclose(a.residual, b.residual, rtol=1e-9, atol=1e-7)
        np.testing.assert_allclose(a.pressures, b.pressures, atol=1e-5)
        assert np.array_equal(a.active == LOWER, b.active == LOWER)


def test_weights_trade_the_axes_as_the_affine_solver_does():
    model = basis_model(2, 16)
    t = model.predict(HI) + np.array([200.0, 150.0, -250.0])
    w = np.array([1.0, 1.0, 0.01])
    plain, weighted = BasisLSQ(model, LO, HI).solve(t), BasisLSQ(model, LO, HI, w).solve(t)

    def wres(p):
        r = model.predict(p) - t
        return float(r @ (w * r))

    assert wres(weighted.pressures[0]) <= wres(plain.pressures[0]) + 1e-9
    # a smaller weight on z can only let the z error grow (optimality of both answers)
    assert abs(weighted.predicted[0, 2] - t[2]) >= abs(plain.predicted[0, 2] - t[2]) - 1e-9


def test_fixed_actuators_stay_where_min_equals_max():
    model = basis_model(2, 17)
    lo, hi = LO.copy(), HI.copy()
    lo[2] = hi[2] = 200.0
    lo[4] = hi[4] = 0.0
    t = model.predict(np.array([100.0, 200.0, 200.0, 300.0, 0.0, 150.0]))
    for mode in ("least-norm", "sparse"):
        sol = BasisLSQ(model, lo, hi).solve(t, mode)
        assert sol.pressures[0, 2] == 200.0 and sol.pressures[0, 4] == 0.0
        assert sol.residual[0] <= 1e-6


# ------------------------------------------------------------------ bounds, errors
SOLVER = BasisLSQ(basis_model(2, 18), LO, HI)


@settings(max_examples=30, deadline=None)
@given(t=st.lists(st.floats(-1e300, 1e300, allow_nan=False), min_size=3, max_size=3),
       cut=st.lists(st.floats(0, 500), min_size=6, max_size=6),
       width=st.lists(st.floats(0, 500), min_size=6, max_size=6),
       mode=st.sampled_from(["least-norm", "sparse"]))
def test_property_pressures_always_inside_tightened_bounds(t, cut, width, mode):
    lo = np.array(cut)
    hi = np.minimum(lo + np.array(width), 500.0)
    model = SOLVER.model
    solver = BasisLSQ(model, lo, hi)
    sol = solver.solve(np.array(t), mode)
    p = sol.pressures[0]
    assert np.all(np.isfinite(p))
    assert np.all((p >= lo) & (p <= hi))
    assert np.isfinite(sol.residual[0]) and sol.residual[0] >= 0


def test_bad_targets_and_modes_are_value_errors():
    for bad in (np.array([1.0, np.nan, 2.0]), np.array([[1.0, 2.0, np.inf]]), np.zeros(2),
                np.zeros((2, 4)), np.zeros((1, 1, 3))):
        with pytest.raises(ValueError):
            SOLVER.solve(bad)
    with pytest.raises(ValueError, match="mode"):
        SOLVER.solve(np.zeros(3), "fewest")
    with pytest.raises(ValueError):
        BasisLSQ(SOLVER.model, HI, LO)
    with pytest.raises(ValueError):
        BasisLSQ(SOLVER.model, LO, HI, weights=np.array([1.0, 0.0, 1.0]))


def test_a_far_target_is_solved_for_its_direction():
    model = SOLVER.model
    d = np.array([1.0, -1.0, 0.5])
    near = SOLVER.solve(model.predict(0.5 * HI) + 1e9 * d)
    far = SOLVER.solve(model.predict(0.5 * HI) + 1e200 * d)
    assert far.notes.get("far_target") == 1
    np.testing.assert_allclose(far.pressures, near.pressures, atol=0.5)


# ------------------------------------------------------------------ determinism
def test_deterministic_and_batch_equals_one_by_one():
    model = basis_model(2, 19)
    rng = np.random.default_rng(19)
    T = np.vstack([reachable_targets(model, rng, 4), rng.normal(0, 300, (3, 3))])
    for mode in ("least-norm", "sparse"):
        solver = BasisLSQ(model, LO, HI)
        batch = solver.solve(T, mode)
        fresh = BasisLSQ(model, LO, HI)
        for i in range(len(T))[::-1]:  # another order, another solver
            one = fresh.solve(T[i], mode)
            assert np.array_equal(one.pressures[0], batch.pressures[i])
            assert np.array_equal(one.residual[0], batch.residual[i])
            assert np.array_equal(one.stationarity[0], batch.stationarity[i])
        assert np.array_equal(solver.solve(T, mode).pressures, batch.pressures)


# ------------------------------------------------------------------ dispatch and CLI
def test_solver_for_dispatches_on_the_model_kind():
    affine = load_model(ROOT / "configs" / "models" / "example-affine.yaml")
    assert type(solver_for(affine).base) is BoxLSQ
    s = solver_for(basis_model(2, 20), p_max={"p1": 300.0}, weights={"z": 0.5})
    assert type(s.base) is GaussNewtonLSQ  # BasisLSQ is kept as the oracle of its tests
    assert s.hi[0] == 300.0 and s.w[2] == 0.5


def _cli(*args):
    from click.testing import CliRunner

    from scp.cli import cli

    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.mark.parametrize("mode", ["least-norm", "sparse"])
def test_cli_solves_a_basis_model_file(tmp_path, mode):
    model = basis_model(2, 21)
    path = tmp_path / "basis-model.yaml"
    save_model(path, model)
    p = np.array([320.0, 80.0, 0.0, 410.0, 150.0, 60.0])
    t = model.predict(p)
    res = _cli("solve", "--model", path, "--target", ",".join(f"{v:.12g}" for v in t),
               "--json", "--mode", mode)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    q = np.array([out["pressures"][n] for n in NAMES])
    assert np.all((q >= 0) & (q <= 500))
    assert out["reachable"] is True and out["residual_mm"] <= 1e-6
    np.testing.assert_allclose([out["predicted"][k] for k in "xyz"], t, atol=1e-6)
    np.testing.assert_allclose(load_model(path).predict(q), t, atol=1e-6)
    assert out["mode"] == mode
    if mode == "sparse":
        assert out["energised"] <= 4
    res = _cli("solve", "--model", path, "--target", "1e6,0,0", "--strict")
    assert getattr(res.exception, "exit_code", None) == 3  # Unreachable: scp exits 3
