"""The batched solver for non-affine models (scp.solve.gauss_newton.GaussNewtonLSQ) against
independent oracles: BasisLSQ (scp.solve.nonlinear), scipy's least_squares from many random
starts, the KKT conditions, and a non-polynomial model written here (a smooth tanh map)
that only offers the model interface (inputs, outputs, p_min, p_max, predict, jacobian).

Basis models are built as in tests/test_solve_nonlinear.py: six actuators on 0..500 kPa,
effective pressures above a 50 kPa threshold, random gains.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from scp.basis import Basis
from scp.model import Channel, Model, load_model, save_model
from scp.solve import solver_for
from scp.solve.boxlsq import LOWER
from scp.solve.gauss_newton import GaussNewtonLSQ, halton
from scp.solve.nonlinear import BasisLSQ
from scp.solve.nonlinear import halton as halton_loop

NAMES = tuple(f"p{j}" for j in range(1, 7))
LO, HI = np.zeros(6), np.full(6, 500.0)


def basis_model(degree=2, seed=0, quad=20.0, lin=150.0, theta=50.0):
    rng = np.random.default_rng(seed)
    b = Basis(NAMES, degree, (theta,) * 6, (500.0,) * 6)
    K = rng.normal(0.0, quad, (3, b.n_features))
    K[:, :6] = rng.normal(0.0, lin, (3, 6))
    return Model([Channel(n, "kPa", 0.0, 500.0) for n in NAMES],
                 [Channel(n, "mm") for n in "xyz"], K, rng.normal(0.0, 20.0, 3), basis=b)


class TanhModel:
    """A smooth non-polynomial map (no basis, no thresholds): x = A tanh(B p / 500 + b) + c,
    with only the interface the solver may use."""

    kind = "tanh"
    is_affine = False

    def __init__(self, seed=0):
        rng = np.random.default_rng(seed)
        self.inputs = [Channel(n, "kPa", 0.0, 500.0) for n in NAMES]
        self.outputs = [Channel(n, "mm") for n in "xyz"]
        self.A = rng.normal(0, 120, (3, 4))
        self.B = rng.normal(0, 1.2, (4, 6))
        self.b = rng.normal(0, 0.5, 4)
        self.c = rng.normal(0, 10, 3)

    p_min = property(lambda self: LO.copy())
    p_max = property(lambda self: HI.copy())

    def predict(self, P):
        P = np.asarray(P, dtype=float)
        z = np.tanh(np.einsum("kn,Nn->Nk", self.B, np.atleast_2d(P) / 500.0) + self.b)
        out = np.einsum("mk,Nk->Nm", self.A, z) + self.c
        return out[0] if P.ndim == 1 else out

    def jacobian(self, P):
        P = np.asarray(P, dtype=float)
        z = np.tanh(np.einsum("kn,Nn->Nk", self.B, np.atleast_2d(P) / 500.0) + self.b)
        J = np.einsum("mk,Nk,kn->Nmn", self.A, 1.0 - z * z, self.B / 500.0)
        return J[0] if P.ndim == 1 else J


def reachable(model, rng, count):
    return model.predict(rng.uniform(LO, HI, (count, 6)))


def scipy_best(model, t, rng, starts=20):
    """The best residual and point scipy's trf reaches from random starts."""
    best, best_p = np.inf, None
    for _ in range(starts):
        r = least_squares(lambda p: model.predict(p) - t, rng.uniform(LO, HI),
                          jac=lambda p: model.jacobian(p), bounds=(LO, HI), method="trf",
                          ftol=1e-12, xtol=1e-12, gtol=1e-12)
        p = np.clip(r.x, LO, HI)
        res = float(np.linalg.norm(model.predict(p) - t))
        if res < best:
            best, best_p = res, p
    return best, best_p


# ------------------------------------------------------------------ pieces
def test_vectorised_halton_is_the_reference_sequence():
    np.testing.assert_array_equal(halton(40, 6), halton_loop(40, 6))
    np.testing.assert_array_equal(halton(5, 3, skip=17), halton_loop(5, 3, skip=17))


def test_dead_zones_are_found_from_predict_alone():
    s = GaussNewtonLSQ(basis_model(2, 1, theta=50.0), LO, HI)
    np.testing.assert_allclose(s.dead, 50.0, atol=1e-4)
    assert np.all(s.dead <= 50.0)  # never inside the live range
    assert np.all(GaussNewtonLSQ(TanhModel(0), LO, HI).dead == 0.0)


# ------------------------------------------------------------------ against the oracles
@pytest.mark.parametrize("degree,seed", [(1, 0), (2, 1), (3, 3)])
def test_reachable_targets_match_basislsq_with_a_kkt_certificate(degree, seed):
    model = basis_model(degree, seed)
    rng = np.random.default_rng(seed)
    T = reachable(model, rng, 10)
    ours = GaussNewtonLSQ(model, LO, HI).solve(T)
    ref = BasisLSQ(model, LO, HI).solve(T)
    assert np.all(ours.residual <= 1e-9), ours.residual.max()
    assert ours.reachable.all()
    assert np.all(ours.stationarity <= 1e-6) and np.all(ours.complementarity <= 1e-6)
    np.testing.assert_allclose(ours.predicted, model.predict(ours.pressures), atol=1e-9)
    assert np.array_equal(ours.active == LOWER, ours.pressures <= LO)
    # least norm: no larger than BasisLSQ's on (nearly) every target
    ratio = np.linalg.norm(ours.pressures, axis=1) / np.linalg.norm(ref.pressures, axis=1)
    assert np.mean(ratio <= 1.001) >= 0.8, ratio
    assert np.median(ratio) <= 1.0 + 1e-6


@pytest.mark.parametrize("degree,seed", [(1, 4), (2, 5)])
def test_unreachable_targets_end_at_the_closest_point_scipy_finds(degree, seed):
    model = basis_model(degree, seed)
    rng = np.random.default_rng(seed + 100)
    T = reachable(model, rng, 6) + rng.normal(0, 300, (6, 3))
    sol = GaussNewtonLSQ(model, LO, HI).solve(T)
    unreachable = 0
    for i, t in enumerate(T):
        ref, _ = scipy_best(model, t, rng)
        assert sol.residual[i] <= ref + 1e-6, (i, sol.residual[i], ref)
        unreachable += ref > 1e-3
        if ref > 1e-3:  # a KKT point of the bound-constrained problem
            scale = np.abs(2 * model.jacobian(sol.pressures[i]).T
                           @ (sol.predicted[i] - t)).max()
            assert sol.stationarity[i] <= 1e-6 * max(1.0, scale)
    assert unreachable >= 3
    assert not sol.reachable[np.argmax(sol.residual)]


@pytest.mark.slow
def test_a_non_polynomial_model_is_solved_through_the_interface_alone():
    model = TanhModel(3)
    rng = np.random.default_rng(3)
    T = np.vstack([reachable(model, rng, 6), reachable(model, rng, 3) + rng.normal(0, 80, (3, 3))])
    solver = solver_for(model)
    assert type(solver.base) is GaussNewtonLSQ
    sol = solver.solve(T)
    assert np.all(sol.residual[:6] <= 1e-9)
    for i, t in enumerate(T):
        ref, p_ref = scipy_best(model, t, rng, starts=12)
        assert sol.residual[i] <= ref + 1e-6
        if ref <= 1e-6:  # scipy's point is one minimiser: ours is the smaller
            assert np.linalg.norm(sol.pressures[i]) <= np.linalg.norm(p_ref) + 1e-6
    assert np.all((sol.pressures >= LO) & (sol.pressures <= HI))


# ------------------------------------------------------------------ determinism
def test_the_same_answer_alone_or_in_any_batch():
    model = basis_model(3, 19)
    rng = np.random.default_rng(19)
    T = np.vstack([reachable(model, rng, 5), reachable(model, rng, 4) + rng.normal(0, 200, (4, 3))])
    for mode in ("least-norm", "sparse"):
        batch = GaussNewtonLSQ(model, LO, HI).solve(T, mode)
        fresh = GaussNewtonLSQ(model, LO, HI)
        for i in range(len(T))[::-1]:
            one = fresh.solve(T[i], mode)
            assert np.array_equal(one.pressures[0], batch.pressures[i])
            assert np.array_equal(one.residual[0], batch.residual[i])
            assert np.array_equal(one.stationarity[0], batch.stationarity[i])
        big = np.vstack([rng.normal(0, 300, (50, 3)), T, reachable(model, rng, 40)])
        again = fresh.solve(big, mode)
        assert np.array_equal(again.pressures[50:50 + len(T)], batch.pressures)


def test_a_padded_batch_gets_the_pressures_of_an_unpadded_one(monkeypatch):
    """Batches of HEAP_PAD_MIN targets or more are solved with the C heap padded
    (gauss_newton._heap_padding): where memory comes from changes, not one bit of the
    answers (the same targets solved below the threshold, and one alone)."""
    import scp.solve.gauss_newton as gn

    model = basis_model(3, 23)
    rng = np.random.default_rng(23)
    T = np.vstack([reachable(model, rng, 70),
                   reachable(model, rng, 30) + rng.normal(0, 150, (30, 3))])
    assert len(T) >= gn.HEAP_PAD_MIN
    solver = GaussNewtonLSQ(model, LO, HI)
    padded = solver.solve(T)
    monkeypatch.setattr(gn, "HEAP_PAD_MIN", 10 ** 9)
    plain = solver.solve(T)
    assert np.array_equal(padded.pressures, plain.pressures)
    assert np.array_equal(padded.residual, plain.residual)
    assert np.array_equal(solver.solve(T[77]).pressures[0], padded.pressures[77])


# ------------------------------------------------------------------ the project's models
@pytest.mark.slow
@pytest.mark.parametrize("name", ["demo-quadratic", "lhs-cubic"])
def test_benchmark_models_exact_and_least_norm_against_basislsq(name):
    """The two models of benchmarks/solve_basis.py on 40 reachable and 10 unreachable
    targets drawn as the benchmark draws them: every reachable target at a residual under
    1e-6 mm, no unreachable one farther than BasisLSQ's + 0.01 mm, and the norm within
    1.001x BasisLSQ's on at least 90 % of the targets where both reach the same residual
    (the benchmark measures 94-96 %; the misses are other local minima of the least-norm
    stage, docs/ARCHITECTURE.md)."""
    from pathlib import Path

    model = load_model(Path(__file__).resolve().parents[1] / "benchmarks" / "models"
                       / f"{name}.yaml")
    lo, hi = model.p_min, model.p_max
    rng = np.random.default_rng(5)
    T = model.predict(rng.uniform(lo, hi, (50, 6)))
    T[40:] += rng.normal(0.0, 60.0, (10, 3))
    ours = GaussNewtonLSQ(model, lo, hi).solve(T)
    ref = BasisLSQ(model, lo, hi).solve(T)
    assert np.all(ours.residual[:40] <= 1e-6), ours.residual[:40].max()
    assert np.all(ours.residual[40:] <= ref.residual[40:] + 0.01)
    tol = np.where(np.arange(50) < 40, 1e-6, 0.01)
    same = np.abs(ours.residual - ref.residual) <= tol
    ratio = np.linalg.norm(ours.pressures, axis=1) / np.linalg.norm(ref.pressures, axis=1)
    assert same.sum() >= 45
    assert np.mean(ratio[same] <= 1.001) >= 0.9, np.sort(ratio[same])[-6:]


# ------------------------------------------------------------------ bounds, modes, edges
SOLVER = GaussNewtonLSQ(basis_model(2, 18), LO, HI)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(1, 9),
       far=st.lists(st.booleans(), min_size=9, max_size=9),
       mode=st.sampled_from(["least-norm", "sparse"]))
def test_property_a_target_gets_the_same_pressures_in_any_batch(seed, count, far, mode):
    """Bit-identical answers for a target alone, in its batch, in the batch reversed and
    among other targets: every iteration of the solver is row by row (component-major
    arrays with sums in a fixed order, rows compacted as they finish)."""
    rng = np.random.default_rng(seed)
    model = SOLVER.model
    T = reachable(model, rng, count)
    T[np.array(far[:count])] += rng.normal(0.0, 150.0, (int(np.sum(far[:count])), 3))
    batch = SOLVER.solve(T, mode)
    rev = SOLVER.solve(T[::-1], mode)
    mixed = SOLVER.solve(np.vstack([reachable(model, rng, 5), T]), mode)
    assert np.array_equal(rev.pressures[::-1], batch.pressures)
    assert np.array_equal(mixed.pressures[5:], batch.pressures)
    i = int(rng.integers(count))
    one = SOLVER.solve(T[i], mode)
    assert np.array_equal(one.pressures[0], batch.pressures[i])
    assert np.array_equal(one.residual[0], batch.residual[i])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 5), n=st.integers(1, 8),
       rows=st.integers(1, 6))
def test_property_component_major_kernels_match_numpy(seed, m, n, rows):
    """The fixed-order kernels of the iterations against NumPy's: J J' + reg, its
    Cholesky solve, J x and J' y, for component-major arrays (rows last)."""
    from scp.solve.gauss_newton import _gram, _matvec, _rmatvec, _spd_solve

    rng = np.random.default_rng(seed)
    J = rng.normal(size=(m, n, rows))
    x, y = rng.normal(size=(n, rows)), rng.normal(size=(m, rows))
    A = _gram(J, 1e-3)
    Jr = J.transpose(2, 0, 1)
    ref = Jr @ Jr.transpose(0, 2, 1)
    ref += (1e-3 * np.trace(ref, axis1=1, axis2=2) / m + 1e-300)[:, None, None] * np.eye(m)
    low = np.tril(np.ones((m, m), dtype=bool))  # what the solve reads
    np.testing.assert_allclose(A.transpose(2, 0, 1)[:, low], ref[:, low], rtol=1e-12,
                               atol=1e-12)
    np.testing.assert_allclose(_spd_solve(A, y).T, np.linalg.solve(ref, y.T[:, :, None])[..., 0],
                               rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(_matvec(J, x).T, (Jr @ x.T[:, :, None])[..., 0], atol=1e-12)
    np.testing.assert_allclose(_rmatvec(J, y).T, (y.T[:, None, :] @ Jr)[:, 0], atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(t=st.lists(st.floats(-1e300, 1e300, allow_nan=False), min_size=3, max_size=3),
       cut=st.lists(st.floats(0, 500), min_size=6, max_size=6),
       width=st.lists(st.floats(0, 500), min_size=6, max_size=6),
       mode=st.sampled_from(["least-norm", "sparse"]))
def test_property_pressures_always_inside_tightened_bounds(t, cut, width, mode):
    lo = np.array(cut)
    hi = np.minimum(lo + np.array(width), 500.0)
    sol = GaussNewtonLSQ(SOLVER.model, lo, hi, table_size=256).solve(np.array(t), mode)
    p = sol.pressures[0]
    assert np.all(np.isfinite(p)) and np.all((p >= lo) & (p <= hi))
    assert np.isfinite(sol.residual[0]) and sol.residual[0] >= 0


def test_inputs_that_move_nothing_stay_at_their_minimum():
    model = basis_model(2, 11)
    for lo in (0.0, 10.0):
        sol = GaussNewtonLSQ(model, np.full(6, lo), np.full(6, 40.0)).solve(np.ones(3))
        assert np.array_equal(sol.pressures[0], np.full(6, lo))
    p = np.array([300.0, 0.0, 250.0, 30.0, 420.0, 45.0])  # three under the threshold
    sol = GaussNewtonLSQ(model, LO, HI).solve(model.predict(p))
    assert sol.residual[0] <= 1e-9
    assert np.linalg.norm(sol.pressures[0]) <= np.linalg.norm(np.where(p > 50, p, 0)) + 1e-6


def test_sparse_energises_no_more_than_least_norm():
    model = basis_model(2, 13)
    rng = np.random.default_rng(13)
    T = np.vstack([reachable(model, rng, 6), reachable(model, rng, 3) + rng.normal(0, 100, (3, 3))])
    solver = GaussNewtonLSQ(model, LO, HI)
    ln, sp = solver.solve(T), solver.solve(T, "sparse")
    assert np.all((sp.pressures > LO).sum(axis=1) <= (ln.pressures > LO).sum(axis=1))
    assert np.all(sp.residual <= ln.residual * (1 + 1e-6) + 1e-6)
    p = np.zeros(6)
    p[[0, 2, 5]] = [300.0, 200.0, 400.0]
    one = solver.solve(model.predict(p), "sparse")
    assert one.residual[0] <= 1e-6 and (one.pressures[0] > 0).sum() <= 3


def test_fixed_actuators_and_weights():
    model = basis_model(2, 17)
    lo, hi = LO.copy(), HI.copy()
    lo[2] = hi[2] = 200.0
    t = model.predict(np.array([100.0, 200.0, 200.0, 300.0, 0.0, 150.0]))
    sol = GaussNewtonLSQ(model, lo, hi).solve(t)
    assert sol.pressures[0, 2] == 200.0 and sol.residual[0] <= 1e-6
    far = model.predict(HI) + np.array([200.0, 150.0, -250.0])
    w = np.array([1.0, 1.0, 0.01])
    plain, weighted = GaussNewtonLSQ(model, LO, HI).solve(far), \
        GaussNewtonLSQ(model, LO, HI, w).solve(far)
    assert abs(weighted.predicted[0, 2] - far[2]) >= abs(plain.predicted[0, 2] - far[2]) - 1e-6


def test_bad_input_is_a_value_error():
    for bad in (np.array([1.0, np.nan, 2.0]), np.zeros(2), np.zeros((1, 1, 3))):
        with pytest.raises(ValueError):
            SOLVER.solve(bad)
    with pytest.raises(ValueError, match="mode"):
        SOLVER.solve(np.zeros(3), "fewest")
    with pytest.raises(ValueError):
        GaussNewtonLSQ(SOLVER.model, HI, LO)


def test_a_far_target_is_solved_for_its_direction():
    d = np.array([1.0, -1.0, 0.5])
    base = SOLVER.model.predict(0.5 * HI)
    near, far = SOLVER.solve(base + 1e9 * d), SOLVER.solve(base + 1e200 * d)
    assert far.notes.get("far_target") == 1
    np.testing.assert_allclose(far.pressures, near.pressures, atol=0.5)


# ------------------------------------------------------------------ dispatch and CLI
def test_cli_solves_a_basis_model_with_numpy_only(tmp_path):
    import subprocess
    import sys

    model = basis_model(3, 21)
    path = tmp_path / "m.yaml"
    save_model(path, model)
    t = model.predict(np.array([320.0, 80.0, 0.0, 410.0, 150.0, 60.0]))
    code = ("import sys, runpy; sys.argv = ['scp', 'solve', '--model', sys.argv[1], "
            "'--target', sys.argv[2], '--json']\n"
            "try:\n    runpy.run_module('scp.cli', run_name='__main__')\n"
            "except SystemExit: pass\n"
            "assert 'scipy' not in sys.modules, 'scipy imported'\n")
    r = subprocess.run([sys.executable, "-c", code, str(path), ",".join(f"{v:.12g}" for v in t)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["reachable"] is True and out["residual_mm"] <= 1e-6
    q = np.array([out["pressures"][n] for n in NAMES])
    np.testing.assert_allclose(load_model(path).predict(q), t, atol=1e-6)
