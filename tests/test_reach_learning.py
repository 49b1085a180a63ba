"""The closed loop that learns (issue 23 part 3): the Jacobian refitted from the measured
equilibria (:func:`scp.reach.local_fit`, docs/reach.md Eq. R1), the loop going on from the
measured point nearest the target (its own, an earlier target's, or ``--data``), and the
per-iteration table complete enough to become data."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.reach import gain_fit, gain_update, local_fit, reach
from scp.rig.base import POSE_FIELDS
from scp.rig.config import open_rig
from tests import test_reach as _base
from tests.test_reach import SEED, SIM, cli, reachable

setup = _base.setup          # the module fixture: a calibration and two fitted models


# ---------------------------------------------------------------- the fit (Eq. R1)
@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_local_fit_recovers_the_slope_of_a_linear_residual(seed):
    """Residuals r = C p + c of an exactly linear map, points spanning all six inputs: the
    fit's D is C (the prior's pull mu is small against the points' spread)."""
    rng = np.random.default_rng(seed)
    C = rng.normal(size=(3, 6))
    p_c = rng.uniform(100, 400, 6)
    P = p_c + rng.uniform(-40, 40, size=(20, 6))
    R = P @ C.T + 3.0
    D = local_fit(P, R, p_c, C @ p_c + 3.0, bandwidth_kpa=60.0, mu=1e-6)
    np.testing.assert_allclose(D, C, atol=1e-6)


def test_local_fit_keeps_the_models_jacobian_where_no_point_is():
    """No points (or only the centre itself): D = 0. One step: the correction is along that
    step only (Broyden's secant, damped by mu), zero across it."""
    p_c = np.full(6, 200.0)
    r_c = np.zeros(3)
    assert not local_fit(np.zeros((0, 6)), np.zeros((0, 3)), p_c, r_c, 60.0, 25.0).any()
    assert not local_fit(p_c[None], np.ones((1, 3)), p_c, r_c, 60.0, 25.0).any()
    dp = np.zeros(6)
    dp[2] = 30.0
    D = local_fit((p_c + dp)[None], np.array([[3.0, 0, 0]]), p_c, r_c, 60.0, 25.0)
    w = np.exp(-0.5 * (30.0 / 60.0) ** 2)
    assert D[0, 2] == pytest.approx(3.0 * w * 30.0 / (25.0 + w * 900.0))
    assert np.count_nonzero(D) == 1


def test_a_far_point_counts_less_than_a_near_one():
    p_c = np.full(6, 200.0)
    near, far = p_c.copy(), p_c.copy()
    near[0] += 20.0
    far[0] -= 150.0
    # the near point says slope +1, the far one slope -1 (mm per kPa): the near one wins
    D = local_fit(np.array([near, far]), np.array([[20.0, 0, 0], [150.0, 0, 0]]), p_c,
                  np.zeros(3), 30.0, 1.0)
    assert D[0, 0] > 0.5


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_gain_fit_recovers_an_output_space_map(seed):
    """Measured displacements that are a fixed 3x3 map G of the model's predicted ones:
    three or more steps, in any six-input directions, fix G (Eq. R5), whatever the prior;
    the rank-one update (Eq. R4) reproduces the step it learnt from."""
    rng = np.random.default_rng(seed)
    G = np.eye(3) + 0.5 * rng.normal(size=(3, 3))
    A = rng.normal(size=(3, 6))
    p_c = rng.uniform(100, 400, 6)
    P = p_c + rng.uniform(-40, 40, size=(int(rng.integers(3, 9)), 6))
    F = P @ A.T
    X = 7.0 + (P - p_c) @ A.T @ G.T
    fit = gain_fit(P, X, F, p_c, np.full(3, 7.0), A @ p_c, np.eye(3), 120.0, 1e-9)
    np.testing.assert_allclose(fit, G, atol=1e-5)
    df, dx = F[0] - A @ p_c, X[0] - 7.0
    np.testing.assert_allclose(gain_update(np.eye(3), df, dx) @ df, dx, atol=1e-9)


# ---------------------------------------------------------------- the loop
def test_affine_model_converges_within_eight_corrections(setup):
    """Issue 23: the affine (Eq. 5) model's Jacobian is wrong by tens of per cent; the
    output-space gain learnt from the measured steps (Eq. R4, R5), chosen because it
    predicts them better, converges on targets the arm reaches in a few corrections."""
    d, cal, _, affine, sim = setup
    T = reachable(sim, 5, seed=22, lo=100, hi=450)
    with open_rig(SIM, seed=SEED) as rig:
        res = reach(rig, cal, affine, T, tol_mm=0.2, max_iter=8)
    s = res.summary()
    assert s["converged"] >= 4, s["not_converged"]
    assert s["median_iterations"] <= 7


def test_corrections_keep_the_floor_until_the_loop_would_stop(setup):
    """Every correction keeps each pressure at or above the start's floor (20 % of the
    range: no muscle in its dead zone or slack) while that can help: targets the arm
    reaches with some muscles near zero are reached above the floor (six muscles, three
    coordinates); a target that needs pressures below it makes the loop release it."""
    d, cal, quad, _, sim = setup
    P = np.array([[400.0, 30.0, 30.0, 250.0, 30.0, 30.0],
                  [300.0, 0.0, 60.0, 300.0, 60.0, 0.0],
                  [450.0, 50.0, 50.0, 100.0, 50.0, 50.0]])
    T = sim.equilibrium(P)[:, -1, :3] - sim.equilibrium(np.zeros(6))[-1, :3]
    with open_rig(SIM, seed=SEED) as rig:
        res = reach(rig, cal, quad, T, tol_mm=0.2, max_iter=8)
    assert res.targets[0].converged and res.targets[1].converged
    for i in (0, 1):
        assert all(np.all(r.pressures >= 100.0 - 1e-6) for r in res.iterations
                   if r.target == i)
    assert min(float(np.min(r.pressures)) for r in res.iterations if r.target == 2) < 100.0



def test_data_from_an_earlier_reach_is_used_and_a_foreign_calibration_refused(setup,
                                                                              tmp_path):
    d, cal, quad, _, sim = setup
    t = ",".join(f"{v:.3f}" for v in reachable(sim, 1, seed=12)[0])
    args = ["reach", "--rig", SIM, "--calibration", d / "cal.yaml", "--model", d / "quad.yaml",
            "--target", t, "--seed", SEED, "--no-plot"]
    cli(*args, "-o", tmp_path / "a.parquet")
    a = pd.read_parquet(tmp_path / "a.parquet")
    assert a["status"].iloc[0] == "converged"
    cli(*args, "--method", "local", "--data", tmp_path / "a.parquet", "-o", tmp_path / "b.parquet")
    b = pd.read_parquet(tmp_path / "b.parquet")
    assert b["status"].iloc[0] == "converged" and b["iteration"].max() == 1
    # measured with another calibration: refused before the rig moves, one line, exit 2
    cli("calibrate", "--rig", SIM, "--seed", 99, "-o", tmp_path / "other.yaml")
    other = [x if x != d / "cal.yaml" else tmp_path / "other.yaml" for x in args]
    r = cli(*other, "--method", "local", "--data", tmp_path / "a.parquet", "-o",
            tmp_path / "c.parquet", check=False)
    assert r.returncode == 2 and "--data" in r.stderr and "calibration" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "c.parquet").exists()


def test_every_clean_row_is_a_complete_settled_equilibrium(setup, tmp_path):
    """What a dataset row needs is in the table: commanded pressures, the tip's full zeroed
    pose and its window std, the samples averaged, the rig time."""
    d, *_ , sim = setup
    t = ",".join(f"{v:.3f}" for v in reachable(sim, 1, seed=13)[0])
    out = tmp_path / "r.parquet"
    cli("reach", "--rig", SIM, "--calibration", d / "cal.yaml", "--model", d / "quad.yaml",
        "--target", t, "--seed", SEED, "--no-plot", "-o", out)
    df = pd.read_parquet(out)
    clean = df[df["clean"]]
    assert len(clean) >= 2
    for f in POSE_FIELDS:
        assert clean[f"tip_{f}"].notna().all() and (clean[f"tip_{f}_std"] >= 0).all()
    np.testing.assert_allclose(clean["tip_x_mm"], clean["measured_x_mm"])
    assert (clean["n_window"] > 10).all()
    assert clean["t_s"].is_monotonic_increasing
