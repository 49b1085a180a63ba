"""The production solver against independent references: scipy's lsq_linear, the paper's
literal KKT procedure, brute-force enumeration, and the KKT conditions themselves."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from scp.solve.boxlsq import UPPER, BoxLSQ, solve_box_lsq
from scp.solve.reference import gaussian_elimination, qp_matrices, solve_reference


def cost(K, c, t, p, w=None):
    r = K @ p + c - t
    return float(r @ r) if w is None else float(r @ (w * r))


def random_problem(rng, kind):
    m = int(rng.integers(1, 5))
    n = int(rng.integers(1, 9))
    K = rng.normal(size=(m, n))
    if kind == "rank-deficient" and min(m, n) > 1:
        r = int(rng.integers(1, min(m, n)))
        K = rng.normal(size=(m, r)) @ rng.normal(size=(r, n))
    elif kind == "ill-conditioned" and min(m, n) > 1:
        U, _, Vt = np.linalg.svd(rng.normal(size=(m, n)), full_matrices=False)
        sv = np.logspace(0, -7, min(m, n))
        K = (U * sv) @ Vt
    elif kind == "zero-column":
        K[:, rng.integers(n)] = 0.0
    c = rng.normal(size=m)
    lo = rng.uniform(-2, 0, size=n)
    hi = lo + rng.uniform(0.1, 3, size=n)
    if kind == "fixed":
        i = rng.integers(n)
        hi[i] = lo[i]
    p_in = rng.uniform(lo, hi)
    if kind == "unreachable":
        t = K @ p_in + c + rng.normal(size=m) * 20
    elif kind == "boundary":  # a target exactly on the image of a box face
        face = rng.integers(n)
        p_in[face] = hi[face]
        t = K @ p_in + c
    else:
        t = K @ p_in + c + rng.normal(size=m) * rng.choice([0.0, 0.5, 3.0])
    return K, c, lo, hi, t


KINDS = ["plain", "rank-deficient", "ill-conditioned", "zero-column", "fixed", "unreachable",
         "boundary"]


def lsq_reference(K, c, t, lo, hi):
    """scipy's answer; bounds with lo == hi are substituted out (lsq_linear needs lo < hi)."""
    fixed = lo == hi
    if fixed.all():
        return lo.copy()
    rhs = t - c - K[:, fixed] @ lo[fixed]
    res = lsq_linear(K[:, ~fixed], rhs, bounds=(lo[~fixed], hi[~fixed]), method="bvls",
                     tol=1e-13)
    p = lo.copy()
    p[~fixed] = res.x
    return p


def kkt_ok(K, c, t, lo, hi, p, tol):
    g = 2 * K.T @ (K @ p + c - t)
    pg = p - np.clip(p - g, lo, hi)
    return np.abs(pg).max(initial=0.0) <= tol


@pytest.mark.slow
def test_ten_thousand_random_problems_match_lsq_linear_and_kkt():
    rng = np.random.default_rng(20251213)
    worst = 0.0
    count = 0
    for i in range(10_000):
        kind = KINDS[i % len(KINDS)]
        K, c, lo, hi, t = random_problem(rng, kind)
        sol = BoxLSQ(K, c, lo, hi).solve(t)
        p = sol.pressures[0]
        assert np.all(p >= lo) and np.all(p <= hi)
        ref = lsq_reference(K, c, t, lo, hi)
        f, fr = cost(K, c, t, p), cost(K, c, t, ref)
        # relative 1e-9; for a residual near zero an absolute floor at rounding level of
        # ||x* - c||^2 (1e-11: K's condition number here reaches 1e7)
        scale = 1.0 + float(np.sum((t - c) ** 2))
        rel = (f - fr) / max(fr, 1e-300)
        assert f <= fr * (1 + 1e-9) + 1e-11 * scale, (kind, i, f, fr)
        worst = max(worst, rel)
        gscale = 1.0 + np.abs(K).sum() * (np.abs(t - c).sum() + np.abs(K).sum() * 3)
        assert kkt_ok(K, c, t, lo, hi, p, 1e-8 * gscale), (kind, i)
        assert sol.stationarity[0] <= 1e-8 * gscale
        count += 1
    assert count == 10_000


def test_batch_equals_one_by_one_and_is_deterministic():
    rng = np.random.default_rng(7)
    for kind in KINDS:
        for _ in range(20):
            K, c, lo, hi, _ = random_problem(rng, kind)
            T = K @ rng.uniform(lo, hi, size=(40, K.shape[1])).T
            T = T.T + c + rng.normal(size=(40, K.shape[0])) * rng.choice([0.0, 1.0, 5.0])
            solver = BoxLSQ(K, c, lo, hi)
            batch = solver.solve(T)
            again = BoxLSQ(K, c, lo, hi).solve(T)
            np.testing.assert_array_equal(batch.pressures, again.pressures)
            # a second batch on the same solver looks targets up among learned regions
            warm = solver.solve(T)
            np.testing.assert_allclose(warm.pressures, batch.pressures, rtol=0,
                                       atol=1e-7 * (1 + np.abs(hi).max()))
            # the one-target path (explicit regions after the first), target by target in
            # order, compared in one call
            one = np.array([solver.solve(T[j]).pressures[0] for j in range(len(T))])
            np.testing.assert_allclose(one, batch.pressures, rtol=0,
                                       atol=1e-7 * (1 + np.abs(hi).max()))


def minimisers_by_enumeration(K, c, t, lo, hi):
    """Every pattern's reduced least-norm candidate that is feasible, with its cost/norm.

    All 3^n patterns (each actuator free, at its lower or at its upper bound), grouped by
    free set: one pseudo-inverse per free set, applied to all 2^(n - |free|) bound patterns
    of the others at once (the same candidates as one pinv per pattern, at numpy speed)."""
    n = K.shape[1]
    out = []
    for F in itertools.product((True, False), repeat=n):
        F = np.array(F)
        A = ~F
        at_upper = np.array(list(itertools.product((False, True), repeat=int(A.sum()))),
                            dtype=bool)  # (2^|A|, |A|), one row when all are free
        P = np.empty((len(at_upper), n))
        P[:, A] = np.where(at_upper, hi[A], lo[A])
        if F.any():
            rhs = t - c - P[:, A] @ K[:, A].T
            P[:, F] = rhs @ np.linalg.pinv(K[:, F]).T
        ok = np.all((P >= lo - 1e-10) & (P <= hi + 1e-10), axis=1)
        P = np.clip(P[ok], lo, hi)
        R = P @ K.T + c - t
        out.extend(zip(np.einsum("ij,ij->i", R, R).tolist(), P, strict=True))
    return out


@pytest.mark.slow
def test_least_norm_is_the_smallest_minimiser_and_matches_the_paper_reference():
    rng = np.random.default_rng(11)
    for i in range(400):
        kind = KINDS[i % len(KINDS)]
        K, c, lo, hi, t = random_problem(rng, kind)
        if K.shape[1] > 6:
            K, lo, hi = K[:, :6], lo[:6], hi[:6]
        p = BoxLSQ(K, c, lo, hi).solve(t).pressures[0]
        f = cost(K, c, t, p)
        ref = solve_reference(K, c, t, lo, hi)
        assert f <= cost(K, c, t, ref) * (1 + 1e-9) + 1e-12
        cands = minimisers_by_enumeration(K, c, t, lo, hi)
        fmin = min(fc for fc, _ in cands)
        assert f <= fmin * (1 + 1e-9) + 1e-12
        if kind == "ill-conditioned":
            continue  # near-minimisers differ visibly in p: least norm is ill-posed there
        norms = [float(q @ q) for fc, q in cands if fc <= f * (1 + 1e-9) + 1e-12]
        assert float(p @ p) <= min(norms) * (1 + 1e-7) + 1e-9, (kind, i)


@pytest.mark.slow
def test_sparse_mode_energises_fewest_actuators():
    rng = np.random.default_rng(5)
    for _ in range(150):
        m, n = 3, int(rng.integers(3, 7))
        K = rng.normal(size=(m, n))
        c = np.zeros(m)
        lo, hi = np.zeros(n), np.full(n, 2.0)
        t = K @ rng.uniform(0, 1, size=n)
        sparse = BoxLSQ(K, c, lo, hi).solve(t, mode="sparse")
        p = sparse.pressures[0]
        f = cost(K, c, t, p)
        cands = minimisers_by_enumeration(K, c, t, lo, hi)
        fmin = min(fc for fc, _ in cands)
        assert f <= fmin * (1 + 1e-9) + 1e-12
        fewest = min(int(np.sum(q > 1e-9)) for fc, q in cands if fc <= fmin * (1 + 1e-9) + 1e-12)
        assert int(np.sum(p > 1e-9)) == fewest
        assert fewest <= m  # a basic solution never needs more than rank(K) actuators
        ln = BoxLSQ(K, c, lo, hi).solve(t).pressures[0]
        assert float(ln @ ln) <= float(p @ p) + 1e-9


def test_weights_change_the_tradeoff_for_unreachable_targets():
    K = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    c = np.zeros(3)
    lo, hi = np.zeros(2), np.ones(2)
    t = np.array([1.0, 1.0, 0.0])
    w = np.array([1.0, 1.0, 100.0])
    p_w = BoxLSQ(K, c, lo, hi, weights=w).solve(t).pressures[0]
    res = lsq_linear(np.sqrt(w)[:, None] * K, np.sqrt(w) * (t - c), bounds=(lo, hi),
                     method="bvls", tol=1e-14)
    np.testing.assert_allclose(p_w, res.x, atol=1e-9)
    p_u = BoxLSQ(K, c, lo, hi).solve(t).pressures[0]
    assert p_w.sum() < p_u.sum()


def test_certificate_fields_for_reachable_and_unreachable_targets():
    K = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 1.0]])
    c = np.array([0.1, -0.2])
    lo, hi = np.zeros(3), np.full(3, 2.0)
    s = BoxLSQ(K, c, lo, hi, reach_tol=1e-9)
    sol = s.solve(np.array([[1.0, 1.0], [50.0, 50.0]]))
    assert sol.reachable.tolist() == [True, False]
    assert sol.residual[0] < 1e-9
    np.testing.assert_allclose(sol.predicted[1], K @ hi + c)  # everything at the upper bound
    assert (sol.active[1] == UPPER).all()
    assert sol.residual[1] == pytest.approx(np.linalg.norm(K @ hi + c - 50.0))
    assert sol.stationarity.max() < 1e-9 and sol.complementarity.max() < 1e-8


def test_gaussian_elimination_and_qp_matrices_follow_eq_9_to_15():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 5))
    b = rng.normal(size=5)
    np.testing.assert_allclose(gaussian_elimination(A, b), np.linalg.solve(A, b), rtol=1e-10)
    assert gaussian_elimination(np.ones((3, 3)), np.ones(3)) is None
    K, c, t = rng.normal(size=(3, 6)), rng.normal(size=3), rng.normal(size=3)
    Q, f = qp_matrices(K, c, t)
    p = rng.normal(size=6)
    # 1/2 p'Qp + f'p equals ||Kp + c - t||^2 up to the constant ||c - t||^2 (Eq. 9)
    assert 0.5 * p @ Q @ p + f @ p + (c - t) @ (c - t) == pytest.approx(cost(K, c, t, p))


def test_invalid_problems_are_refused():
    K = np.ones((2, 2))
    with pytest.raises(ValueError):
        BoxLSQ(K, np.zeros(2), np.ones(2), np.zeros(2))
    with pytest.raises(ValueError):
        BoxLSQ(K * np.nan, np.zeros(2), np.zeros(2), np.ones(2))
    s = BoxLSQ(K, np.zeros(2), np.zeros(2), np.ones(2))
    with pytest.raises(ValueError):
        s.solve(np.array([1.0, np.nan]))
    with pytest.raises(ValueError):
        s.solve(np.zeros(3))
    with pytest.raises(ValueError):
        s.solve(np.zeros(2), mode="nonsense")


@st.composite
def problems(draw):
    m = draw(st.integers(1, 4))
    n = draw(st.integers(1, 7))
    fl = st.floats(-10, 10, allow_nan=False, allow_infinity=False, width=64)
    K = np.array(draw(st.lists(st.lists(fl, min_size=n, max_size=n), min_size=m, max_size=m)))
    c = np.array(draw(st.lists(fl, min_size=m, max_size=m)))
    t = np.array(draw(st.lists(st.floats(-100, 100, allow_nan=False), min_size=m, max_size=m)))
    lo = np.array(draw(st.lists(st.floats(-5, 5), min_size=n, max_size=n)))
    width = np.array(draw(st.lists(st.floats(0, 10), min_size=n, max_size=n)))
    return K, c, lo, lo + width, t


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems())
def test_property_optimal_feasible_kkt_and_deterministic(prob):
    K, c, lo, hi, t = prob
    sol = solve_box_lsq(K, c, t, lo, hi)
    p = sol.pressures[0]
    assert np.all(p >= lo) and np.all(p <= hi)
    ref = lsq_reference(K, c, t, lo, hi)
    f, fr = cost(K, c, t, p), cost(K, c, t, ref)
    scale = 1.0 + (np.abs(K).sum() * np.abs(hi).max(initial=1) + np.abs(t - c).sum()) ** 2
    assert f <= fr + 1e-9 * max(fr, 1e-3 * scale) + 1e-12 * scale
    np.testing.assert_array_equal(p, solve_box_lsq(K, c, t, lo, hi).pressures[0])


def test_learned_regions_serve_later_batches_with_the_same_answers():
    rng = np.random.default_rng(2)
    K = rng.normal(size=(3, 6))
    c = rng.normal(size=3)
    lo, hi = np.zeros(6), np.full(6, 5.0)
    T = (K @ rng.uniform(lo, hi, size=(5000, 6)).T).T + c + rng.normal(size=(5000, 3)) * 0.3
    solver = BoxLSQ(K, c, lo, hi)
    first = solver.solve(T[:2500])
    assert "explicit" not in first.notes  # nothing learned yet: all by the active set
    second = solver.solve(T)
    assert second.notes["explicit"] > 2500  # most targets found in a learned region
    cold = BoxLSQ(K, c, lo, hi).solve(T)
    np.testing.assert_allclose(second.pressures, cold.pressures, atol=1e-9)
    assert second.stationarity.max() < 1e-9
