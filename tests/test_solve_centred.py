"""``--mode centred``: among the minimisers of the residual, the one nearest the middle of the
input box (scp.solve.ModeSolver), for the exact affine solver and the Gauss-Newton one;
through ``scp.solve`` and the CLI (``scp solve``, ``scp validate``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import scp
from scp.model import Channel, Model, save_model
from tests.test_solve_nonlinear import basis_model
from tests.test_validate import RIG, pipeline  # noqa: F401 - the fixture
from tests.test_validate import scp as cli

NAMES = [f"p{i + 1}" for i in range(6)]


def affine(K: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> Model:
    n = K.shape[1]
    inputs = [Channel(f"p{i + 1}", "kPa", float(lo[i]), float(hi[i])) for i in range(n)]
    return Model(inputs, [Channel(a, "mm") for a in "xyz"], K, c)


def kkt_of_nearest_the_middle(K, c, t, lo, hi, p, tol=1e-6) -> bool:
    """p minimises |p - mid|^2 subject to K p + c = t and the box (a convex QP) iff, with
    g = p - mid - K' lambda for some lambda: g = 0 where p is inside the box, g >= 0 at a
    lower bound and g <= 0 at an upper one (lambda from the free coordinates)."""
    mid = 0.5 * (lo + hi)
    scale = float(np.max(hi - lo))
    at_lo, at_hi = p <= lo + 1e-7 * scale, p >= hi - 1e-7 * scale
    free = ~(at_lo | at_hi)
    lam = np.linalg.lstsq(K[:, free].T, (p - mid)[free], rcond=None)[0]
    g = (p - mid - K.T @ lam) / scale
    return bool(np.all(np.abs(g[free]) <= tol) and np.all(g[at_lo] >= -tol)
                and np.all(g[at_hi] <= tol))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(3, 6), seed=st.integers(0, 10_000))
def test_affine_centred_is_the_exact_minimiser_nearest_the_middle(n, seed):
    rng = np.random.default_rng(seed)
    K = rng.normal(0, 1, (3, n))
    c = rng.normal(0, 1, 3)
    lo = rng.uniform(0, 50, n)
    hi = lo + rng.uniform(100, 500, n)
    t = K @ rng.uniform(lo, hi) + c                       # reachable
    m = affine(K, c, lo, hi)
    sol = scp.solve(m, t, mode="centred")
    p = sol.pressures[0]
    assert sol.mode == "centred" and sol.reachable[0]
    assert np.all(p >= lo) and np.all(p <= hi)
    assert np.linalg.norm(K @ p + c - t) < 1e-6 * (1 + np.abs(t).max())
    assert kkt_of_nearest_the_middle(K, c, t, lo, hi, p)
    mid = 0.5 * (lo + hi)
    # least-norm is another minimiser, never nearer the middle
    q = scp.solve(m, t).pressures[0]
    assert np.linalg.norm(p - mid) <= np.linalg.norm(q - mid) + 1e-6


def test_nonlinear_centred_keeps_the_residual_and_moves_towards_the_middle():
    model = basis_model(2, seed=3)
    rng = np.random.default_rng(0)
    T = model.predict(rng.uniform(60, 440, (40, 6)))
    ln = scp.solve(model, T)
    ce = scp.solve(model, T, mode="centred")
    mid = np.full(6, 250.0)
    assert ce.mode == "centred"
    assert np.all(ce.pressures >= 0) and np.all(ce.pressures <= 500)
    both = ln.reachable & ce.reachable
    assert both.sum() >= 36
    assert np.all(ce.residual[both] < 1e-4)
    d_ce = np.linalg.norm(ce.pressures - mid, axis=1)[both]
    d_ln = np.linalg.norm(ln.pressures - mid, axis=1)[both]
    assert np.median(d_ce) < 0.7 * np.median(d_ln)
    # tightened bounds hold in this mode too, and move its middle
    tight = scp.solve(model, T[:8], mode="centred", p_min={"p1": 120.0},
                      p_max={"p2": 300.0})
    assert np.all(tight.pressures[:, 0] >= 120.0) and np.all(tight.pressures[:, 1] <= 300.0)


def test_solve_command_takes_the_mode_and_refuses_an_unknown_one(tmp_path):
    m = affine(np.array([[1.0, -0.5, 0.3, 0.2], [0.2, 1.0, -0.4, 0.1], [0.1, 0.3, 1.0, -0.6]]),
               np.zeros(3), np.zeros(4), np.full(4, 500.0))
    save_model(tmp_path / "m.yaml", m)
    r = cli("solve", "--model", tmp_path / "m.yaml", "--target", "60,40,120", "--mode",
            "centred", "-o", tmp_path / "s.yaml", "--json")
    out = json.loads(r.stdout)
    assert out["mode"] == "centred"
    r = cli("solve", "--model", tmp_path / "m.yaml", "--target", "60,40,120", "--mode",
            "middle", "-o", tmp_path / "t.yaml", check=False)
    assert r.returncode == 2 and "middle" in r.stderr
    assert not (tmp_path / "t.yaml").exists()


def test_validate_commands_the_centred_solutions(pipeline, tmp_path):  # noqa: F811
    from scp.artefacts import read_parquet

    d, _ = pipeline
    out = tmp_path / "v.parquet"
    r = cli("validate", "--rig", RIG, "--calibration", d / "calibration.yaml", "--model",
            d / "model.yaml", "--random", 6, "--seed", 5, "--mode", "centred", "-o", out,
            "--json", "--no-plot")
    assert json.loads(r.stdout)["mode"] == "centred"
    frame, _ = read_parquet(out, "validation")
    P = frame[[f"{n}_kpa" for n in NAMES]].to_numpy()
    T = frame[["target_x_mm", "target_y_mm", "target_z_mm"]].to_numpy()
    expect = scp.solve(scp.load_model(d / "model.yaml"), T, mode="centred")
    assert np.allclose(P, expect.pressures, atol=1e-6)


@pytest.mark.parametrize("mode", ["least-norm", "sparse"])
def test_the_other_modes_are_the_solvers_own(mode):
    model = basis_model(2, seed=4)
    T = model.predict(np.random.default_rng(1).uniform(60, 440, (10, 6)))
    solver = scp.solve.solver_for(model)
    assert np.array_equal(solver.solve(T, mode).pressures, solver.base.solve(T, mode).pressures)
