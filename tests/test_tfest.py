"""Continuous-time transfer-function estimation (scp.identify.tfest, Eq. 4 and 6).

Step transients of known systems are simulated with python-control, noise is added, and the
estimator must recover poles and DC gains within 2 %.
"""

from __future__ import annotations

import math
import warnings

import control
import numpy as np
import pandas as pd
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.errors import InputError
from scp.identify.tfest import (
    MisoTF,
    Segment,
    TfestWarning,
    fit_miso,
    fit_percent,
    segments_from_transients,
    select_order,
    split_alternate,
)

DT = 0.01


def _unit_steps(systems, n_samples, delay=0.0):
    """Unit-step responses of each G on the grid k*DT, delayed, by control.forced_response."""
    t = np.arange(n_samples) * DT
    out = []
    for g in systems:
        resp = np.zeros(n_samples)
        on = t >= delay - 1e-12
        tt = t[on] - t[on][0]
        resp[on] = np.asarray(control.forced_response(g, tt, np.ones(tt.size)).outputs).ravel()
        out.append(resp)
    return t, np.array(out)


def _sweep(systems, n_seg=40, n_samples=300, noise=0.02, delay=0.0, seed=0, amplitudes=None,
           jitter=0.0):
    """Step segments: each changes a random subset of inputs by a random amount."""
    rng = np.random.default_rng(seed)
    n_in = len(systems)
    t, steps = _unit_steps(systems, n_samples, delay)
    segs = []
    u_prev = np.full(n_in, 100.0)
    for s in range(n_seg):
        if amplitudes is not None:
            du = np.asarray(amplitudes(s, rng), float)
        else:
            du = rng.uniform(-40, 40, n_in) * (rng.random(n_in) < 0.6)
            if not np.any(du):
                du[s % n_in] = 30.0
        u_new = u_prev + du
        y0 = 10.0 + rng.normal()
        y = y0 + du @ steps + noise * rng.standard_normal(n_samples)
        tt = t.copy()
        if jitter:
            tt = t + rng.uniform(-jitter, jitter, n_samples) * DT
            tt[0] = 0.0
            y = y0 + sum(du[j] * _step_at(systems[j], tt - delay, t[-1] + DT) for j in range(n_in))
            y = y + noise * rng.standard_normal(n_samples)
        segs.append(Segment(t=tt, u=np.tile(u_new, (n_samples, 1)), y=y, u0=u_prev, y0=y0,
                            name=f"seg{s}"))
        u_prev = u_new
    return segs


_FINE: dict[tuple[int, float], tuple[np.ndarray, np.ndarray]] = {}


def _step_at(g, times, span):
    """Unit-step response at arbitrary times (zero before 0), interpolated on a fine grid."""
    key = (id(g), span)
    if key not in _FINE:
        grid = np.linspace(0, span, 40001)
        resp = np.asarray(control.forced_response(g, grid, np.ones(grid.size)).outputs).ravel()
        _FINE[key] = (grid, resp)
    grid, resp = _FINE[key]
    return np.where(times >= 0, np.interp(times, grid, resp), 0.0)


def _close(actual, expected, rel=0.02):
    actual = np.sort_complex(np.asarray(actual, complex))
    expected = np.sort_complex(np.asarray(expected, complex))
    assert actual.shape == expected.shape
    err = np.abs(actual - expected) / np.abs(expected)
    assert np.all(err < rel), f"{actual} vs {expected} (rel err {err})"


# units per kPa: a 40 kPa step moves the output by tens of mm
G1 = control.tf([0.5], [0.3, 1.0])  # pole -3.33
G2 = control.tf([0.4 * 4.0], [1.0, 2.4, 4.0])  # -1.2 +/- 1.6j
G3 = control.tf([0.3 * 12.0], [1.0, 1.5]) * control.tf([1.0], [1.0, 4.0, 8.0])  # -1.5, -2 +/- 2j


def test_fit_percent_matches_hand_computation():
    y = [1.0, 2.0, 3.0, 4.0]
    yhat = [1.0, 2.0, 3.0, 5.0]
    # ||y - yhat|| = 1; ||y - mean|| = sqrt(1.5^2 + 0.5^2 + 0.5^2 + 1.5^2) = sqrt(5)
    assert fit_percent(y, yhat) == pytest.approx(100 * (1 - 1 / math.sqrt(5)), abs=1e-12)
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, [2.5] * 4) == pytest.approx(0.0, abs=1e-12)


def test_one_fit_percent_with_nan_for_a_constant_output():
    """The static fit and the transfer functions share one fit_percent: a constant y has no
    variation to explain, so the fit is NaN whatever yhat is (not 100 or -inf)."""
    from scp.identify import affine, metrics

    assert fit_percent is metrics.fit_percent is affine.fit_percent
    assert math.isnan(fit_percent([2.0, 2.0, 2.0], [2.0, 2.0, 2.0]))
    assert math.isnan(fit_percent([2.0, 2.0, 2.0], [1.0, 2.0, 3.0]))
    assert fit_percent([[1.0, 2.0], [3.0, 4.0]], [1.0, 2.0, 3.0, 5.0]) == pytest.approx(
        100 * (1 - 1 / math.sqrt(5)))  # flattened
    with pytest.raises(InputError, match="argument 'yhat' has a non-finite value"):
        fit_percent([1.0, 2.0], [1.0, math.nan])
    with pytest.raises(InputError, match="argument 'y' is empty"):
        fit_percent([], [])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=30).flatmap(
    lambda y: st.tuples(st.just(y), st.lists(st.floats(-1e3, 1e3), min_size=len(y),
                                              max_size=len(y)))),
       st.floats(0.01, 100.0), st.floats(-1e3, 1e3))
def test_fit_percent_is_affine_invariant_and_at_most_100(pair, scale, shift):
    y, yhat = (np.array(v) for v in pair)
    f = fit_percent(y, yhat)
    if np.ptp(y) == 0.0:
        assert math.isnan(f)
        return
    assert f <= 100.0
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, np.full(y.size, y.mean())) == pytest.approx(0.0, abs=1e-9)
    if np.linalg.norm(y - y.mean()) > 1e-6 * max(1.0, np.max(np.abs(y))):
        g = fit_percent(scale * y + shift, scale * yhat + shift)
        assert g == pytest.approx(f, rel=1e-6, abs=1e-6)


def test_select_order_on_a_constant_validation_output_picks_the_lowest_order():
    """Held-out segments whose output never moves give every order a NaN score: the lowest
    order is chosen (and a NaN score never wins over a finite one)."""
    from scp.identify.tfest.order import choose_order

    segs = _sweep([G2], n_seg=16, seed=30)
    flat = [Segment(t=s.t, u=s.u, y=np.full(s.t.size, 3.0), u0=s.u0, y0=3.0, name="flat")
            for s in segs[8:]]
    with pytest.warns(TfestWarning, match="slowest admissible rate"):  # order 1 of a G2
        model, scores = select_order(segs[:8], flat, delay=0.0)
    assert all(math.isnan(v) for v in scores.values()) and model.order == 1
    assert choose_order({1: math.nan, 2: 90.0, 3: 90.3}) == 2
    assert choose_order({1: 80.0, 2: math.nan, 3: 99.0}) == 3


def test_fit_runs_blas_single_threaded_and_restores_it():
    """threadpoolctl limits every loaded BLAS to one thread during a fit, then restores it."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    import scipy.linalg  # noqa: F401  (scipy's own BLAS is loaded too)

    from scp.identify.tfest.simulate import single_threaded_blas

    before = {i["filepath"]: i["num_threads"] for i in threadpoolctl.threadpool_info()
              if i["user_api"] == "blas"}
    assert before, "no BLAS found by threadpoolctl"
    with single_threaded_blas():
        inside = {i["filepath"]: i["num_threads"] for i in threadpoolctl.threadpool_info()
                  if i["user_api"] == "blas"}
    assert set(inside) >= set(before) and set(inside.values()) == {1}
    after = {i["filepath"]: i["num_threads"] for i in threadpoolctl.threadpool_info()
             if i["user_api"] == "blas"}
    assert after == {k: v for k, v in after.items() if k in before} and \
        all(after[k] == before[k] for k in before)


@pytest.mark.parametrize("g, order", [(G1, 1), (G2, 2), (G3, 3)], ids=["first", "second", "third"])
def test_siso_poles_and_dc_gain_recovered(g, order):
    segs = _sweep([g], n_seg=30, seed=order)
    model = fit_miso(segs, order, delay=0.0)
    _close(model.poles()[0], control.poles(g))
    assert model.dc_gains[0] == pytest.approx(control.dcgain(g), rel=0.02)
    assert model.fit_percent > 98
    assert model.order == order and model.n_zeros == order - 1


def test_biproper_model_recovers_feedthrough():
    g = control.tf([0.3, 0.5], [1.0, 2.0])  # G(inf) = 0.3, G(0) = 0.25, pole -2
    segs = _sweep([g], n_seg=20, seed=14)
    model = fit_miso(segs, 1, n_zeros=1, delay=0.0)
    np.testing.assert_allclose(model.numerators[0], [0.3, 0.5], rtol=0.02)
    _close(model.poles()[0], [-2.0])
    proper = fit_miso(segs, 1, delay=0.0)  # strictly proper cannot jump at the step
    assert proper.fit_percent < model.fit_percent - 1


def test_miso_three_inputs_with_different_dynamics():
    ga = control.tf([0.4 * 4.0], [1.0, 2.4, 4.0])  # underdamped, -1.2 +/- 1.6j
    gb = control.tf([-0.6 * 30.0], [1.0, 11.0, 30.0])  # -5, -6
    gc = control.tf([0.3], [1.0, 1.5]) * control.tf([1.0], [0.05, 1.0])  # -1.5, -20
    systems = [ga, gb, gc]
    segs = _sweep(systems, n_seg=60, seed=7)
    model = fit_miso(segs, 2, delay=0.0, input_names=["p1", "p2", "p3"], output_name="x")
    assert not model.shared_denominator
    for j, g in enumerate(systems):
        _close(model.poles()[j], control.poles(g), rel=0.05 if j == 2 else 0.02)
        assert model.dc_gains[j] == pytest.approx(control.dcgain(g), rel=0.02)
    assert model.fit_percent > 98
    assert model.input_names == ["p1", "p2", "p3"] and model.output_name == "x"


def test_exact_simulation_agrees_with_control():
    segs = _sweep([G1, G3], n_seg=6, seed=3, delay=0.05)
    model = fit_miso(segs, 3, delay=0.05)
    for seg in segs[:3]:
        exact = model.simulate(seg)
        via_control = model.simulate(seg, method="control")
        assert np.max(np.abs(exact - via_control)) < 1e-3 * np.ptp(seg.y)
    # the model's G_j are python-control objects with the reported DC gains
    gains = [control.dcgain(g) for g in model.to_control()]
    np.testing.assert_allclose(gains, model.dc_gains, rtol=1e-9)


def test_input_delay_is_estimated():
    segs = _sweep([G2], n_seg=30, seed=11, delay=0.05)
    model = fit_miso(segs, 2, delay="estimate")
    assert model.delay == pytest.approx(0.05, abs=0.004)
    _close(model.poles()[0], control.poles(G2))
    assert model.dc_gains[0] == pytest.approx(control.dcgain(G2), rel=0.02)
    no_delay = fit_miso(segs, 2, delay=0.0)
    assert model.fit_percent > no_delay.fit_percent


@pytest.mark.parametrize("g, true_order", [(G2, 2), (G3, 3)], ids=["second", "third"])
def test_select_order_picks_true_order_on_held_out_segments(g, true_order):
    segs = _sweep([g], n_seg=40, seed=20 + true_order)
    train, val = split_alternate(segs)
    assert len(train) == 20 and len(val) == 20
    model, scores = select_order(train, val, delay=0.0)
    assert set(scores) == {1, 2, 3}
    assert model.order == true_order, scores
    assert scores[true_order] > scores[1] + 1


def test_segments_with_several_input_changes():
    # piecewise-constant inputs that change mid-segment (not the sweep's single step): the
    # response is the superposition of delayed steps; no compression applies
    rng = np.random.default_rng(13)
    n = 300
    t, steps = _unit_steps([G1, G2], n, delay=0.03)
    segs = []
    for s in range(12):
        cut = int(rng.integers(60, 200))
        d1, d2 = rng.uniform(-40, 40, 2), rng.uniform(-40, 40, 2)
        u0 = np.array([100.0, 100.0])
        u = np.vstack([np.tile(u0 + d1, (cut, 1)), np.tile(u0 + d1 + d2, (n - cut, 1))])
        late = np.zeros_like(steps)
        late[:, cut:] = steps[:, : n - cut]
        y = 1.0 + d1 @ steps + d2 @ late + 0.02 * rng.standard_normal(n)
        segs.append(Segment(t=t, u=u, y=y, u0=u0, y0=1.0, name=f"two-step {s}"))
    model = fit_miso(segs, 2, delay="estimate")
    assert model.delay == pytest.approx(0.03, abs=0.003)
    _close(model.poles()[1], control.poles(G2))
    np.testing.assert_allclose(model.dc_gains, [0.5, 0.4], rtol=0.02)
    seg = segs[0]
    assert np.max(np.abs(model.simulate(seg) - model.simulate(seg, method="control"))) < 1e-2


def test_jittered_sampling_uses_exact_off_grid_path():
    segs = _sweep([G2], n_seg=20, seed=5, jitter=0.2)
    model = fit_miso(segs, 2, delay=0.0)
    _close(model.poles()[0], control.poles(G2))
    assert model.dc_gains[0] == pytest.approx(control.dcgain(G2), rel=0.02)


def test_fixed_dc_gains_are_respected():
    segs = _sweep([G1, G2], n_seg=30, seed=9)
    model = fit_miso(segs, 2, delay=0.0, dc_gains=[0.5, 0.4])  # G1(0), G2(0)
    np.testing.assert_allclose(model.dc_gains, [0.5, 0.4], rtol=1e-9)
    _close(model.poles()[1], control.poles(G2))


def test_collinear_steps_fall_back_to_shared_denominator_with_warning():
    # every step moves inputs 1 and 2 together in proportion 2:1; input 3 never moves
    def prop(s, rng):
        a = rng.uniform(10, 40) * (1 if s % 2 else -1)
        return [a, a / 2, 0.0]

    segs = _sweep([G1, G1, G2], n_seg=20, seed=2, amplitudes=prop)
    with pytest.warns(TfestWarning) as caught:
        model = fit_miso(segs, 1, delay=0.0)
    messages = [str(w.message) for w in caught]
    assert any("collinear" in m for m in messages) and any("u3 never" in m for m in messages)
    assert model.shared_denominator
    assert model.identified == [True, True, False]
    assert math.isnan(model.dc_gains[2]) and model.numerators[2] == [0.0]
    assert np.all(np.isfinite(model.simulate(segs[0])))
    # the identifiable combination 2 K1 + K2 (per unit of input 2) is still right
    k = model.dc_gains
    assert 2 * k[0] + k[1] == pytest.approx(3 * control.dcgain(G1), rel=0.02)
    assert any("never changes" in n for n in model.notes)


def test_doc_round_trip_through_yaml():
    segs = _sweep([G1, G2], n_seg=20, seed=4)
    model = fit_miso(segs, 2, delay=0.0, input_names=["p1", "p2"], output_name="z")
    doc = yaml.safe_load(yaml.safe_dump(model.to_doc()))
    again = MisoTF.from_doc(doc)
    np.testing.assert_allclose(again.dc_gains, model.dc_gains)
    for a, b in zip(again.denominators, model.denominators, strict=True):
        np.testing.assert_allclose(a, b)
    np.testing.assert_allclose(again.simulate(segs[0]), model.simulate(segs[0]))
    assert doc["inputs"] == ["p1", "p2"] and doc["output"] == "z"
    with pytest.raises(InputError, match="model.yaml: transfer_functions.x: missing field"):
        MisoTF.from_doc({"denominators": [[1.0, 1.0]]}, where="model.yaml: transfer_functions.x")
    with pytest.raises(InputError, match="'inputs'|'input_names'"):
        MisoTF.from_doc({**doc, "inputs": ["p1"]})
    with pytest.raises(InputError, match="improper"):
        MisoTF.from_doc({**doc, "numerators": [[1.0, 2.0, 3.0, 4.0], [1.0]]})


def test_segments_from_transients_table():
    t, steps = _unit_steps([G1, G2], 300)
    rows = []
    prev = np.array([0.0, 0.0])
    for trial, new in enumerate([[50.0, 0.0], [50.0, 80.0], [120.0, 80.0], [0.0, 0.0]]):
        new = np.array(new)
        x = 3.0 + (new - prev) @ steps + prev @ [control.dcgain(G1), control.dcgain(G2)]
        for k in range(t.size):
            rows.append({"trial_id": trial, "config_id": trial, "pass_id": 0, "step": trial,
                         "t_s": t[k], "p1_kpa": new[0], "p2_kpa": new[1],
                         "p1_kpa_prev": prev[0], "p2_kpa_prev": prev[1], "x_mm": x[k]})
        prev = new
    frame = pd.DataFrame(rows).sample(frac=1.0, random_state=0)  # order must not matter
    segs = segments_from_transients(frame, "x_mm", ["p1_kpa", "p2_kpa"])
    assert len(segs) == 4
    assert np.all(np.diff(segs[1].t) > 0)
    np.testing.assert_allclose(segs[1].u0, [50.0, 0.0])
    np.testing.assert_allclose(segs[1].u[0], [50.0, 80.0])
    model = fit_miso(segs, 2, delay=0.0)
    assert model.fit_percent > 99.9
    assert model.delay == 0.0 and segs[0].t_step == 0.0
    # an angle output crossing +180 deg within a step is unwrapped, not a 360 deg jump
    frame["yaw_deg"] = (140.0 + frame["x_mm"] + 180.0) % 360.0 - 180.0  # 168 -> 200 deg
    yaw = segments_from_transients(frame, "yaw_deg", ["p1_kpa", "p2_kpa"])
    np.testing.assert_allclose(yaw[1].y - yaw[1].y0, segs[1].y - segs[1].y0, atol=1e-9)
    with pytest.raises(InputError, match="p3_kpa"):
        segments_from_transients(frame, "x_mm", ["p1_kpa", "p3_kpa"])
    with pytest.raises(InputError, match="y_mm"):
        segments_from_transients(frame, "y_mm", ["p1_kpa"])


def test_bad_input_raises_input_error():
    t = np.arange(10) * DT
    u = np.ones((10, 2))
    y = np.zeros(10)
    with pytest.raises(InputError, match="'y'.*non-finite"):
        Segment(t=t, u=u, y=np.where(t > 0.05, np.nan, 0.0))
    with pytest.raises(InputError, match="mismatched"):
        Segment(t=t, u=u[:9], y=y)
    with pytest.raises(InputError, match="empty"):
        Segment(t=[], u=np.zeros((0, 2)), y=[])
    with pytest.raises(InputError, match="increasing"):
        Segment(t=t[::-1], u=u, y=y)
    with pytest.raises(InputError, match="no segments"):
        fit_miso([], 1)
    seg = Segment(t=t, u=u, y=y, u0=[0.0, 0.0])
    with pytest.raises(InputError, match="order"):
        fit_miso([seg], 4)
    with pytest.raises(InputError, match="input columns"):
        fit_miso([seg, Segment(t=t, u=np.ones((10, 3)), y=y)], 1)
    with pytest.raises(InputError, match="no input changes"):
        fit_miso([Segment(t=t, u=u, y=y)], 1)
    with pytest.raises(InputError, match="delay"):
        fit_miso([seg], 1, delay=-1.0)
    with pytest.raises(InputError, match="n_zeros"):
        fit_miso([seg], 2, n_zeros=3)
    with pytest.raises(InputError, match="denominator"):
        fit_miso([seg], 1, denominator="common")
    with pytest.raises(InputError, match="max_time_constant"):
        fit_miso([seg], 1, max_time_constant=0.0)
    with pytest.raises(InputError, match="yhat"):
        fit_percent([1.0, 2.0], [1.0])


def test_segments_without_a_step_are_harmless():
    segs = _sweep([G1], n_seg=10, seed=12)
    t = np.arange(50) * DT
    rest = Segment(t=t, u=np.full((50, 1), 70.0), y=4.0 + 0.001 * np.sin(t), u0=[70.0])
    model = fit_miso([*segs, rest], 1, delay=0.0)
    _close(model.poles()[0], control.poles(G1))
    np.testing.assert_allclose(model.simulate(rest), 4.0)
    assert model.evaluate(segs) > 98


def test_no_warning_for_well_excited_data():
    segs = _sweep([G1, G2], n_seg=20, seed=8)
    with warnings.catch_warnings():
        warnings.simplefilter("error", TfestWarning)
        model = fit_miso(segs, 2, delay=0.0)
    assert model.notes == []
    # a first-order model of the second-order G2 is a structural misfit: its compromise time
    # constant would exceed what the records can settle, and the model says so
    with pytest.warns(TfestWarning, match="slowest admissible rate"):
        fit_miso(segs, 1, delay=0.0)


def test_structured_shared_problem_equals_the_generic_one():
    """Many inputs (a basis's features) on a compressed design: the structured problem that
    never forms the regression matrix gives the generic problem's coefficients, residual and
    Jacobian."""
    from scp.identify.tfest import simulate, varpro

    rng = np.random.default_rng(4)
    n_in, dt = 50, 0.01
    segs = []
    for s in range(40):
        k = int(rng.integers(60, 120))
        t = dt * (1 + np.arange(k))
        u0 = rng.uniform(0, 1, n_in)
        u = np.tile(u0 + rng.uniform(0, 0.5, n_in) * (rng.random(n_in) < 0.6), (k, 1))
        gain = rng.normal(0, 1, n_in)
        y = (u[0] - u0) @ gain * (1 - np.exp(-t / 0.2)) + rng.normal(0, 0.01, k)
        segs.append(Segment(t=t, u=u, y=y, u0=u0, y0=0.0, name=f"s{s}", t_step=0.0))
    design = simulate.CompressedDesign(segs, n_in, 1.0)
    active = list(range(n_in))
    for order in (1, 3):
        nz = order - 1
        args = (order, nz, active, True, 0.02, (0.0, 0.1), None, 0.5, 500.0)
        fast = varpro.make_problem(design, *args)
        slow = varpro.Problem(design, *args)
        assert isinstance(fast, varpro.StructuredProblem) and type(slow) is varpro.Problem
        p = fast.theta(np.poly(-rng.uniform(2, 20, order)))
        a, b = fast.solve(p), slow.solve(p)
        assert np.allclose(a["coef"], b["coef"], rtol=1e-7, atol=1e-9)
        assert np.allclose(a["resid"], b["resid"], atol=1e-9)
        assert np.allclose(fast.jac(p), slow.jac(p), rtol=1e-5, atol=1e-7)
        assert fast.cost(p) == pytest.approx(slow.cost(p), rel=1e-9)
