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

from scp.reach import local_fit, reach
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


# ---------------------------------------------------------------- the loop
def test_local_method_goes_on_from_an_earlier_targets_measured_point(setup):
    """The same target twice: the second loop starts from the first's converged point (the
    measured point nearest the target), so one correction is enough."""
    d, cal, quad, _, sim = setup
    T = reachable(sim, 1, seed=11)
    with open_rig(SIM, seed=SEED) as rig:
        res = reach(rig, cal, quad, np.vstack([T, T]), method="local", max_iter=8)
    first, second = res.targets
    assert first.converged and first.iterations >= 2
    assert second.converged and second.iterations == 1
    start = next(r for r in res.iterations if r.target == 1 and r.iteration == 0)
    step = next(r for r in res.iterations if r.target == 1 and r.iteration == 1)
    # the correction went from the first target's best point, not from its own start
    assert np.max(np.abs(step.pressures - first.pressures)) < 10.0
    assert np.max(np.abs(step.pressures - start.pressures)) > 10.0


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
