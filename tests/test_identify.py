"""Identification of the static affine model (Eq. 5): fit, metrics, warnings, dataset checks,
the ``scp identify`` command and the prediction helpers ``scp validate`` uses."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.artefacts import sha256_file, write_parquet, write_yaml
from scp.cli import main as cli_main
from scp.errors import DataWarning, InputError, ScpWarning
from scp.identify.affine import (
    error_summary,
    fit_affine,
    fit_percent,
    gain_standard_errors,
    identifiability_warnings,
    kfold_indices,
    least_squares_affine,
    max_abs_error,
    point_errors,
    predict_dataset,
    r_squared,
    regression_condition,
    rmse,
)
from scp.identify.dataset import load_dataset
from scp.model import Channel, Model, load_model

REPO = Path(__file__).resolve().parents[1]
POSE = ("x", "y", "z", "roll", "pitch", "yaw")
POSE_UNITS = ("mm", "mm", "mm", "deg", "deg", "deg")


def make_dataset(path: Path, P: np.ndarray, Y: np.ndarray, *, unit: str = "kPa",
                 limits: tuple[float, float] = (0.0, 500.0), names: list[str] | None = None,
                 drop: list[str] = (), meta_inputs: list | None = None) -> Path:
    """Write an scp.dataset/1 Parquet as scp sweep would (inputs pJ_<unit>, pose columns)."""
    n = P.shape[1]
    names = names or [f"p{j + 1}" for j in range(n)]
    cols: dict[str, object] = {"config_id": np.arange(len(P))}
    for j, nm in enumerate(names):
        cols[f"{nm}_{unit.lower()}"] = P[:, j]
    outputs = []
    for i in range(Y.shape[1]):
        cols[f"{POSE[i]}_{POSE_UNITS[i]}"] = Y[:, i]
        outputs.append({"name": POSE[i], "unit": POSE_UNITS[i]})
    frame = pd.DataFrame(cols).drop(columns=list(drop))
    inputs = meta_inputs if meta_inputs is not None else [
        {"name": nm, "unit": unit, "min": limits[0], "max": limits[1]} for nm in names]
    write_parquet(path, "dataset", frame, meta={"inputs": inputs, "outputs": outputs})
    return path


def synthetic(N: int = 40, n: int = 6, m: int = 3, noise: float = 0.0, seed: int = 1):
    rng = np.random.default_rng(seed)
    P = rng.uniform(0, 500, size=(N, n))
    K = rng.normal(0, 0.2, size=(m, n))
    c = rng.normal(0, 10, size=m)
    Y = P @ K.T + c + noise * rng.standard_normal((N, m))
    return P, Y, K, c


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        cli_main(argv)
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


# ------------------------------------------------------------------ the fit
def test_exact_recovery_of_known_gains_from_noise_free_data():
    P, Y, K, c = synthetic(N=30, n=6, m=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ScpWarning)  # no caveat on well-spread data
        fit = fit_affine(P, Y, folds=5)
    np.testing.assert_allclose(fit.gain, K, rtol=0, atol=1e-10)
    np.testing.assert_allclose(fit.offset, c, rtol=0, atol=1e-8)
    for m in fit.metrics:
        assert m.fit_percent == pytest.approx(100.0, abs=1e-6)
        assert m.rmse < 1e-9 and m.max_abs_error < 1e-8 and m.cv_rmse < 1e-8
        assert m.r_squared == pytest.approx(1.0, abs=1e-12)


def test_two_input_recovery_any_units():
    # inputs of very different scales (a tendon command in [-1, 1] and a pressure in kPa)
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(-1, 1, 25), rng.uniform(0, 600, 25)])
    K = np.array([[120.0, -0.05]])
    Y = P @ K.T + 7.0
    K_hat, c_hat = least_squares_affine(P, Y)
    np.testing.assert_allclose(K_hat, K, atol=1e-9)
    np.testing.assert_allclose(c_hat, [7.0], atol=1e-9)


def test_metrics_against_hand_computed_values():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    yhat = np.array([1.5, 2.0, 2.5, 4.0])
    # ||y - yhat|| = sqrt(0.5), ||y - mean|| = sqrt(5)
    assert fit_percent(y, yhat) == pytest.approx(100 * (1 - math.sqrt(0.5) / math.sqrt(5)))
    assert fit_percent(y, yhat) == pytest.approx(68.3772233983)
    assert rmse(y, yhat) == pytest.approx(math.sqrt(0.5 / 4))
    assert max_abs_error(y, yhat) == pytest.approx(0.5)
    assert r_squared(y, yhat) == pytest.approx(0.9)
    assert math.isnan(fit_percent(np.ones(3), np.ones(3)))


def test_simple_regression_stderr_and_loo_cv_by_hand():
    # x = 0..3, y = 0,1,1,3: slope 0.9, intercept -0.1, residuals 0.1, 0.2, -0.7, 0.4
    P = np.array([[0.0], [1.0], [2.0], [3.0]])
    y = np.array([0.0, 1.0, 1.0, 3.0])
    fit = fit_affine(P, y, folds=4)            # 4 folds of 4 rows = leave-one-out
    assert fit.gain[0, 0] == pytest.approx(0.9)
    assert fit.offset[0] == pytest.approx(-0.1)
    m = fit.metrics[0]
    # s^2 = RSS/(N-2) = 0.7/2; se(slope) = sqrt(s^2/Sxx), Sxx = 5
    assert m.gain_stderr[0] == pytest.approx(math.sqrt(0.35 / 5))
    # se(intercept) = sqrt(s^2 (1/N + xbar^2/Sxx))
    assert m.offset_stderr == pytest.approx(math.sqrt(0.35 * (0.25 + 1.5 ** 2 / 5)))
    assert m.rmse == pytest.approx(math.sqrt(0.7 / 4))
    assert m.max_abs_error == pytest.approx(0.7)
    # leave-one-out residuals r_i / (1 - h_ii), h = 0.7, 0.3, 0.3, 0.7
    loo = np.array([0.1 / 0.3, 0.2 / 0.7, -0.7 / 0.7, 0.4 / 0.3])
    assert m.cv_rmse == pytest.approx(math.sqrt(np.mean(loo ** 2)))


def test_kfold_folds_are_disjoint_covering_and_deterministic():
    for N, k in [(10, 5), (103, 5), (7, 7), (50, 3)]:
        folds = kfold_indices(N, k, seed=11)
        assert len(folds) == k
        allidx = np.concatenate(folds)
        assert sorted(allidx.tolist()) == list(range(N))       # covering, each once
        assert len(set(allidx.tolist())) == N                   # disjoint
        sizes = [len(f) for f in folds]
        assert max(sizes) - min(sizes) <= 1
        again = kfold_indices(N, k, seed=11)
        assert all(np.array_equal(a, b) for a, b in zip(folds, again, strict=True))
    a = kfold_indices(100, 5, seed=0)
    b = kfold_indices(100, 5, seed=1)
    assert not all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    # shuffled, not contiguous blocks
    assert not np.array_equal(a[0], np.arange(20))
    with pytest.raises(InputError, match="folds"):
        kfold_indices(3, 5)
    with pytest.raises(InputError, match="at least 2"):
        kfold_indices(10, 1)


def test_cv_rmse_is_out_of_sample():
    P, Y, K, c = synthetic(N=60, n=3, m=1, noise=2.0, seed=5)
    fit = fit_affine(P, Y, folds=5)
    m = fit.metrics[0]
    assert m.cv_rmse > m.rmse          # out-of-fold errors exceed in-sample ones
    assert 1.5 < m.cv_rmse < 3.0        # and are near the noise level
    # the standard errors cover the truth at a plausible level
    z = np.abs(fit.gain[0] - K[0]) / np.array(m.gain_stderr)
    assert np.all(z < 5)


def test_stderr_matches_the_ols_covariance():
    P, Y, K, c = synthetic(N=50, n=4, m=2, noise=1.0, seed=8)
    fit = fit_affine(P, Y, folds=None)
    X = np.hstack([P, np.ones((50, 1))])
    R = Y - fit.predict(P)
    cov = np.linalg.inv(X.T @ X)
    for i in range(2):
        s2 = R[:, i] @ R[:, i] / (50 - 5)
        se = np.sqrt(s2 * np.diag(cov))
        np.testing.assert_allclose(fit.metrics[i].gain_stderr, se[:4], rtol=1e-9)
        assert fit.metrics[i].offset_stderr == pytest.approx(se[4], rel=1e-9)
        assert fit.metrics[i].cv_rmse is None


def test_condition_number():
    P = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    raw, scaled = regression_condition(P)
    assert raw == pytest.approx(np.linalg.cond(np.hstack([P, np.ones((4, 1))])))
    # the scaled figure does not depend on the inputs' units
    raw2, scaled2 = regression_condition(P * np.array([1000.0, 0.001]))
    assert scaled2 == pytest.approx(scaled, rel=1e-9)
    assert raw2 > 100 * raw


def test_warnings_for_gains_the_data_cannot_identify():
    rng = np.random.default_rng(0)
    P = rng.uniform(0, 1, (30, 4))
    P[:, 2] = 250.0                       # never varied
    w = identifiability_warnings(P, ["a", "b", "c", "d"])
    assert any("'c' never varies" in s for s in w)
    P = rng.uniform(0, 1, (30, 3))
    P = np.column_stack([P, P[:, 0] + 2 * P[:, 1]])   # d = a + 2 b
    w = identifiability_warnings(P, ["a", "b", "c", "d"])
    coll = [s for s in w if "collinear" in s]
    assert coll and "'a'" in coll[0] and "'b'" in coll[0] and "'d'" in coll[0]
    assert "'c'" not in coll[0]
    # the fit of such data still reports, with NaN standard errors for the confounded gains
    Y = P[:, :3] @ np.array([1.0, 2.0, 3.0]) + 4.0
    with pytest.warns(DataWarning, match="collinear"):
        fit = fit_affine(P, Y[:, None], folds=5, input_names=["a", "b", "c", "d"])
    se = fit.metrics[0].gain_stderr
    assert math.isnan(se[0]) and math.isnan(se[1]) and math.isnan(se[3])
    assert math.isfinite(se[2])
    assert fit.condition_scaled > 1e8
    # well-spread data: no warning
    assert identifiability_warnings(rng.uniform(0, 1, (30, 4))) == []


def test_too_few_configurations():
    P, Y, _, _ = synthetic(N=7, n=6, m=3)
    with pytest.raises(InputError, match="too few configurations"):
        fit_affine(P, Y)
    P, Y, _, _ = synthetic(N=10, n=6, m=3)
    with pytest.warns(DataWarning, match="fragile"):
        fit_affine(P, Y, folds=5)   # training folds of 8 rows < 7 coefficients? 8 >= 7: ok
    with pytest.warns(DataWarning, match="cross-validation skipped"):
        fit = fit_affine(P[:9], Y[:9], folds=3)   # train 6 rows < 7 coefficients
    assert fit.folds is None and fit.metrics[0].cv_rmse is None


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 6), m=st.integers(1, 3), seed=st.integers(0, 2 ** 31 - 1),
       scale=st.floats(1e-3, 1e3))
def test_property_recovers_random_gains_and_is_row_order_invariant(n, m, seed, scale):
    rng = np.random.default_rng(seed)
    N = n + 2 + int(rng.integers(0, 30))
    P = rng.uniform(-scale, scale, size=(N, n))
    K = rng.normal(0, 1, size=(m, n))
    c = rng.normal(0, 100, size=m)
    Y = P @ K.T + c
    fit = fit_affine(P, Y, folds=None)
    np.testing.assert_allclose(fit.gain * scale, K * scale, atol=1e-6 * (1 + np.abs(c).max()))
    np.testing.assert_allclose(fit.offset, c, atol=1e-6 * (1 + np.abs(c).max()))
    noisy = Y + rng.normal(0, 1, size=Y.shape)
    a = fit_affine(P, noisy, folds=None)
    perm = rng.permutation(N)
    b = fit_affine(P[perm], noisy[perm], folds=None)
    np.testing.assert_allclose(a.gain, b.gain, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(a.offset, b.offset, rtol=1e-6, atol=1e-6)
    for ma, mb in zip(a.metrics, b.metrics, strict=True):
        assert ma.rmse == pytest.approx(mb.rmse, rel=1e-6)
        assert ma.fit_percent == pytest.approx(mb.fit_percent, rel=1e-6, abs=1e-6)


def test_gain_standard_errors_without_residual_dof_are_nan():
    P = np.array([[0.0], [1.0]])
    se_k, se_c = gain_standard_errors(P, np.zeros(2))
    assert np.isnan(se_k).all() and np.isnan(se_c).all()


# ------------------------------------------------------------------ prediction helpers
def _model() -> Model:
    return Model(
        inputs=[Channel("p1", "kPa", 0, 500), Channel("p2", "kPa", 0, 500)],
        outputs=[Channel("x", "mm"), Channel("y", "mm"), Channel("z", "mm")],
        gain=np.array([[0.1, 0.0], [0.0, 0.2], [0.1, 0.1]]),
        offset=np.array([1.0, 2.0, 3.0]),
    )


def test_predict_dataset_and_point_errors_by_hand():
    frame = pd.DataFrame({"p1_kpa": [0.0, 100.0], "p2_kpa": [0.0, 50.0],
                          "x_mm": [1.0, 14.0], "y_mm": [2.0, 12.0], "z_mm": [3.0, 18.0]},
                         index=[10, 11])
    pred = predict_dataset(_model(), frame)
    assert list(pred.columns) == ["x_mm", "y_mm", "z_mm"]
    assert list(pred.index) == [10, 11]
    np.testing.assert_allclose(pred.loc[11].to_numpy(), [11.0, 12.0, 18.0])
    err = point_errors(_model(), frame)
    np.testing.assert_allclose(err.loc[10].to_numpy(), [0, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(err.loc[11, ["x_mm_err", "y_mm_err", "z_mm_err"]], [-3, 0, 0])
    assert err.loc[11, "position_err"] == pytest.approx(3.0)
    summ = error_summary(err)
    assert summ["x_mm_err"] == pytest.approx({"rmse": math.sqrt(9 / 2), "mean": -1.5,
                                              "max_abs": 3.0})
    assert summ["position_err"]["median"] == pytest.approx(1.5)
    assert summ["position_err"]["max"] == pytest.approx(3.0)
    # only the outputs the data measure are compared; no 3-D error without x, y and z
    err2 = point_errors(_model(), frame.drop(columns=["z_mm"]))
    assert "z_mm_err" not in err2 and "position_err" not in err2
    with pytest.raises(InputError, match="holdout.parquet: column 'p2_kpa' is missing"):
        predict_dataset(_model(), frame.drop(columns=["p2_kpa"]), source="holdout.parquet")
    bad = frame.copy()
    bad.loc[11, "p1_kpa"] = np.nan
    with pytest.raises(InputError, match="column 'p1_kpa' row 1"):
        predict_dataset(_model(), bad)


# ------------------------------------------------------------------ dataset checks
def test_load_dataset_selects_outputs(tmp_path):
    P, Y, _, _ = synthetic(N=20, n=3, m=6)
    path = make_dataset(tmp_path / "d.parquet", P, Y)
    d = load_dataset(path)
    assert [c.name for c in d.outputs] == ["x", "y", "z"]
    assert [c.column for c in d.inputs] == ["p1_kpa", "p2_kpa", "p3_kpa"]
    assert d.inputs[0].max == 500.0
    np.testing.assert_array_equal(d.Y, Y[:, :3])
    d2 = load_dataset(path, ["x", "roll", "yaw"])
    np.testing.assert_array_equal(d2.Y, Y[:, [0, 3, 5]])
    assert d.sha256 == sha256_file(path)
    with pytest.raises(InputError, match="output 'psi' is not in the dataset"):
        load_dataset(path, ["x", "psi"])
    # a planar dataset (x, y only): the default takes the position outputs it has
    flat = make_dataset(tmp_path / "xy.parquet", P, Y[:, :2])
    assert [c.name for c in load_dataset(flat).outputs] == ["x", "y"]
    with pytest.raises(InputError, match="output 'z' is not in the dataset"):
        load_dataset(flat, ["x", "y", "z"])


@pytest.mark.parametrize("case, message", [
    ("nan", r"d\.parquet: column 'y_mm' is NaN at row 4 \(config_id 4\)"),
    ("missing", r"d\.parquet: column 'p2_kpa' is missing"),
    ("few", r"d\.parquet: too few configurations: 5 rows for 6 inputs; need at least 8"),
    ("repeated", r"d\.parquet: too few configurations: 2 distinct input configurations"),
    ("schema", r"d\.parquet: is a 'scp.transients/1' artefact, expected 'scp.dataset/1'"),
    ("nometa", r"d\.parquet: metadata field 'inputs' is missing"),
    ("nomax", r"d\.parquet: metadata field 'inputs\[0\]\.max' is missing"),
    ("text", r"d\.parquet: column 'x_mm' is not numeric"),
])
def test_bad_datasets_fail_in_one_line_via_api_and_cli(tmp_path, capsys, case, message):
    P, Y, _, _ = synthetic(N=20, n=6, m=3)
    path = tmp_path / "d.parquet"
    if case == "nan":
        Y[4, 1] = np.nan
        make_dataset(path, P, Y)
    elif case == "missing":
        make_dataset(path, P, Y, drop=["p2_kpa"])
    elif case == "few":
        make_dataset(path, P[:5], Y[:5])
    elif case == "repeated":
        make_dataset(path, np.repeat(P[:2], 10, axis=0), Y)
    elif case == "schema":
        write_parquet(path, "transients", pd.DataFrame({"t_s": [0.0]}))
    elif case == "nometa":
        frame = pd.DataFrame({"p1_kpa": P[:, 0], "x_mm": Y[:, 0]})
        write_parquet(path, "dataset", frame)
    elif case == "nomax":
        make_dataset(path, P, Y, meta_inputs=[{"name": f"p{j + 1}", "unit": "kPa", "min": 0}
                                              for j in range(6)])
    elif case == "text":
        make_dataset(path, P, Y)
        import pyarrow.parquet as pq
        t = pq.read_table(path)
        frame = t.to_pandas()
        frame["x_mm"] = frame["x_mm"].astype(str)
        import pyarrow as pa
        t2 = pa.Table.from_pandas(frame, preserve_index=False).replace_schema_metadata(
            t.schema.metadata)
        pq.write_table(t2, path)
    with pytest.raises(InputError, match=message):
        load_dataset(path)
    rc, out, err = run_cli(["identify", str(path), "-o", str(tmp_path / "m.yaml")], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("scp: error: ")
    import re
    assert re.search(message, lines[0])
    assert not (tmp_path / "m.yaml").exists()


# ------------------------------------------------------------------ the command
def test_identify_command_writes_a_model_solve_can_load(tmp_path, capsys):
    P, Y, K, c = synthetic(N=64, n=6, m=6, noise=0.05, seed=4)
    ds = make_dataset(tmp_path / "sweep.parquet", P, Y)
    out = tmp_path / "model.yaml"
    rc, stdout, err = run_cli(["identify", str(ds), "-o", str(out), "--json"], capsys)
    assert rc == 0, err
    model = load_model(out)
    assert model.output_names == ["x", "y", "z"]
    assert model.input_names == [f"p{j}" for j in range(1, 7)]
    np.testing.assert_allclose(model.gain, K[:3], atol=1e-3)
    np.testing.assert_allclose(model.offset, c[:3], atol=0.1)
    np.testing.assert_allclose(model.p_max, 500.0)
    doc = yaml.safe_load(out.read_text())
    assert doc["made_from"]["dataset"]["sha256"] == sha256_file(ds)
    assert doc["data"]["dataset"]["sha256"] == sha256_file(ds)
    assert doc["data"]["n_configurations"] == 64
    assert doc["data"]["inputs"][0]["data_min"] == pytest.approx(P[:, 0].min())
    for name in ("x", "y", "z"):
        m = doc["metrics"][name]
        assert m["unit"] == "mm"
        assert m["fit_percent"] > 99 and m["r_squared"] > 0.9999
        assert 0.03 < m["cv_rmse"] < 0.08 and len(m["gain_stderr"]) == 6
    assert doc["identification"]["folds"] == 5
    assert doc["position_error"]["cross_validated"]["median"] < 0.2
    assert doc["warnings"] == []
    assert doc["data"]["excluded_configurations"] == 0
    js = json.loads(stdout)
    assert js["metrics"]["x"]["rmse"] == pytest.approx(doc["metrics"]["x"]["rmse"])
    assert js["gain"] == doc["gain"]
    assert err == ""  # --json: the JSON on stdout, nothing on stderr (issue 16)
    # the per-point helpers agree with the recorded fit
    from scp.artefacts import read_parquet
    frame, _ = read_parquet(ds, "dataset")
    e = point_errors(model, frame)
    assert np.sqrt(np.mean(e["x_mm_err"] ** 2)) == pytest.approx(doc["metrics"]["x"]["rmse"])
    assert np.median(e["position_err"]) == pytest.approx(doc["position_error"]["fit"]["median"])


def test_configurations_without_kept_trials_are_left_out(tmp_path, capsys):
    P, Y, K, c = synthetic(N=30, n=3, m=3)
    Y[[4, 9], :] = np.nan
    path = make_dataset(tmp_path / "d.parquet", P, Y)
    from scp.artefacts import read_parquet
    frame, meta = read_parquet(path, "dataset")
    frame["n_kept"] = 20
    frame.loc[[4, 9], "n_kept"] = 0
    write_parquet(path, "dataset", frame, meta={k: meta[k] for k in ("inputs", "outputs")})
    with pytest.warns(DataWarning, match="2 of 30 configurations have no kept trial"):
        d = load_dataset(path)
    assert d.n_configurations == 28 and d.excluded == 2
    out = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(path), "-o", str(out)], capsys)
    assert rc == 0 and "no kept trial" in err
    doc = yaml.safe_load(out.read_text())
    assert doc["data"]["excluded_configurations"] == 2
    np.testing.assert_allclose(doc["gain"], K, atol=1e-9)
    # a NaN in a row that claims kept trials is still an error, named by its original row
    frame.loc[12, "z_mm"] = np.nan
    write_parquet(path, "dataset", frame, meta={k: meta[k] for k in ("inputs", "outputs")})
    with pytest.raises(InputError, match="column 'z_mm' is NaN at row 12"):
        load_dataset(path)
    # scp sweep's `settled` flag says the same (a reader must skip settled == false rows)
    frame.loc[12, "z_mm"] = 1.0
    frame["n_kept"] = 20
    frame["settled"] = True
    frame.loc[[4, 9, 21], "settled"] = False
    frame.loc[21, "x_mm"] = np.nan
    write_parquet(path, "dataset", frame, meta={k: meta[k] for k in ("inputs", "outputs")})
    d = load_dataset(path)
    assert d.n_configurations == 27 and d.excluded == 3
    frame["n_kept"] = 0
    write_parquet(path, "dataset", frame, meta={k: meta[k] for k in ("inputs", "outputs")})
    with pytest.raises(InputError, match=r"too few configurations: 0 rows .*30 more had no kept"):
        load_dataset(path)


def test_identify_orientation_outputs_and_any_inputs(tmp_path, capsys):
    rng = np.random.default_rng(2)
    P = np.column_stack([rng.uniform(-1, 1, 30), rng.uniform(0, 10, 30)])
    Y = np.column_stack([P @ [3.0, 1.0], P @ [0.0, 2.0], P @ [1.0, 1.0], P @ [0.5, -0.5],
                         np.zeros(30), np.zeros(30)])
    ds = make_dataset(tmp_path / "d.parquet", P, Y, unit="N", names=["ta", "tb"],
                      limits=(-1, 10))
    out = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out), "--outputs", "x,roll",
                          "--folds", "3"], capsys)
    assert rc == 0, err
    model = load_model(out)
    assert model.output_names == ["x", "roll"]
    assert [c.column for c in model.inputs] == ["ta_n", "tb_n"]
    np.testing.assert_allclose(model.gain, [[3.0, 1.0], [0.5, -0.5]], atol=1e-9)
    doc = yaml.safe_load(out.read_text())
    assert doc["metrics"]["roll"]["unit"] == "deg"
    assert "position_error" not in doc      # no x, y, z triple


def test_identify_warns_about_an_input_never_varied(tmp_path, capsys):
    P, Y, _, _ = synthetic(N=30, n=3, m=3, noise=0.1)
    P[:, 1] = 100.0
    ds = make_dataset(tmp_path / "d.parquet", P, Y)
    out = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out)], capsys)
    assert rc == 0
    assert "warning" in err and "'p2' never varies" in err
    doc = yaml.safe_load(out.read_text())
    assert any("'p2' never varies" in w for w in doc["warnings"])
    assert doc["metrics"]["x"]["gain_stderr"][1] is None


def test_identify_bad_options_exit_2(tmp_path, capsys):
    P, Y, _, _ = synthetic(N=20, n=2, m=3)
    ds = make_dataset(tmp_path / "d.parquet", P, Y)
    rc, _, err = run_cli(["identify", str(ds), "-o", str(tmp_path / "m.yaml"), "--folds", "1"],
                         capsys)
    assert rc == 2 and "--folds" in err
    rc, _, err = run_cli(["identify", str(tmp_path / "none.parquet"), "-o",
                          str(tmp_path / "m.yaml")], capsys)
    assert rc == 2 and "none.parquet: no such file" in err
    rc, _, err = run_cli(["identify", str(ds), "-o", str(tmp_path / "nodir" / "m.yaml")], capsys)
    assert rc == 2 and "does not exist" in err
    bad_yaml = tmp_path / "m.yaml"
    write_yaml(bad_yaml, "model", {"kind": "affine"})
    rc, _, err = run_cli(["identify", str(bad_yaml), "-o", str(tmp_path / "m2.yaml")], capsys)
    assert rc == 2 and "m.yaml" in err


def test_identify_subprocess_end_to_end(tmp_path):
    P, Y, K, c = synthetic(N=25, n=4, m=3, seed=9)
    ds = make_dataset(tmp_path / "d.parquet", P, Y)
    out = tmp_path / "m.yaml"
    r = subprocess.run([sys.executable, "-m", "scp.cli", "identify", str(ds), "-o", str(out),
                        "--json"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["model"] == str(out)
    np.testing.assert_allclose(load_model(out).gain, K, atol=1e-9)
    Y[3, 0] = np.nan
    ds2 = make_dataset(tmp_path / "nan.parquet", P, Y)
    r = subprocess.run([sys.executable, "-m", "scp.cli", "identify", str(ds2), "-o", str(out)],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "column 'x_mm' is NaN at row 3" in r.stderr


ASL = REPO / "datasets" / "asl-trunk" / "dataset.parquet"


@pytest.mark.skipif(not ASL.exists(), reason="converted ASL trunk dataset not present")
def test_asl_trunk_affine_cross_validated_median_error(tmp_path, capsys):
    """Real data: 6 tendon inputs in pct; plain least squares gives ~33.8 mm (issue 5)."""
    out = tmp_path / "asl.yaml"
    rc, _, err = run_cli(["identify", str(ASL), "-o", str(out)], capsys)
    assert rc == 0, err
    doc = yaml.safe_load(out.read_text())
    med = doc["position_error"]["cross_validated"]["median"]
    assert 33.0 < med < 34.6
    assert doc["data"]["n_configurations"] == 3489
    assert [c["unit"] for c in doc["inputs"]] == ["pct"] * 6


# ------------------------------------------------------------------ transfer functions
def _first_order_transients(K: np.ndarray, T: np.ndarray, c: np.ndarray, n_steps: int = 8,
                            seed: int = 0) -> pd.DataFrame:
    """Step transients of x(t) = c + sum_j K_j u_j through first-order lags T_j (Eq. 6 with
    G_j = K_j / (T_j s + 1)), exact, plus tracker noise: the scp.transients/1 long format."""
    rng = np.random.default_rng(seed)
    n = K.shape[1]
    t = np.arange(0.0, 3.0, 0.02)
    u_prev = np.zeros(n)
    parts = []
    for step in range(-1, n_steps):
        u = u_prev + rng.uniform(10, 60, n) * (rng.random(n) < 0.7)
        u[step % n] += 40.0
        if step < 0:
            u = u_prev.copy()        # a zero vector commanded from vented: no step at all
        y = (K @ u_prev + c)[:, None] + sum(
            K[:, [j]] * (u[j] - u_prev[j]) * (1 - np.exp(-t / T[:, [j]])) for j in range(n))
        y = y + rng.normal(0, 0.01, y.shape)
        parts.append(transient_rows(step, 0, step, t, u, u_prev, y))
        u_prev = u
    return pd.concat(parts, ignore_index=True)


def transient_rows(trial: int, pass_id: int, step: int, t: np.ndarray, u: np.ndarray,
                   u_prev: np.ndarray, y: np.ndarray) -> pd.DataFrame:
    """One step's rows of the scp.transients/1 long format (outputs x, y, z in mm)."""
    part = {"trial_id": trial, "config_id": trial, "pass_id": pass_id, "step": step, "t_s": t}
    for j in range(u.size):
        part[f"p{j + 1}_kpa"] = np.full(t.size, u[j])
        part[f"p{j + 1}_kpa_prev"] = np.full(t.size, u_prev[j])
    for i, name in enumerate(("x_mm", "y_mm", "z_mm")[:y.shape[0]]):
        part[name] = y[i]
    return pd.DataFrame(part)


def test_identify_with_transients_reports_dc_gains_beside_static_gains(tmp_path, capsys):
    pytest.importorskip("scp.identify.tfest")
    K = np.array([[0.08, -0.03], [0.02, 0.05]])
    c = np.array([1.0, -2.0])
    T = np.array([[0.4, 0.7], [0.5, 0.3]])
    tr = tmp_path / "transients.parquet"
    write_parquet(tr, "transients", _first_order_transients(K, T, c))
    rng = np.random.default_rng(1)
    P = rng.uniform(0, 500, (30, 2))
    Y = np.column_stack([P @ K.T + c, np.zeros(30)])
    ds = make_dataset(tmp_path / "d.parquet", P, Y)
    out = tmp_path / "m.yaml"
    rc, stdout, err = run_cli(["identify", str(ds), "-o", str(out), "--outputs", "x,y",
                               "--transients", str(tr), "--json"], capsys)
    assert rc == 0, err
    doc = yaml.safe_load(out.read_text())
    assert doc["made_from"]["transients"]["sha256"] == sha256_file(tr)
    tfs = doc["transfer_functions"]
    assert tfs["transients"]["sha256"] == sha256_file(tr)
    for i, name in enumerate(("x", "y")):
        sec = tfs["outputs"][name]
        assert sec["validation_fit_percent"] > 90
        assert sec["n_train_segments"] == 4 and sec["n_validation_segments"] == 4
        assert set(sec["order_fits"]) == {"1", "2", "3"}
        for j, inp in enumerate(("p1", "p2")):
            g = sec["inputs"][inp]
            assert g["static_gain"] == pytest.approx(K[i, j], abs=1e-9)
            assert g["dc_gain"] == pytest.approx(K[i, j], rel=0.03)
            assert g["difference"] == pytest.approx(g["dc_gain"] - g["static_gain"])
            # the stored G_xj is a real transfer function with that DC gain
            assert g["numerator"][-1] / g["denominator"][-1] == pytest.approx(g["dc_gain"])
            if sec["order"] == 1:
                assert 1 / g["denominator"][-1] == pytest.approx(T[i, j], rel=0.1)
    assert any("1 of 9 transients have no input step" in w for w in doc["warnings"])
    assert json.loads(stdout)["transfer_functions"]["outputs"]["x"]["order"] >= 1
    assert err == ""  # --json keeps stderr quiet; the table is printed without it
    # the model stays the affine kind solve inverts
    assert load_model(out).gain.shape == (2, 2)


def test_identify_max_transients_uses_an_even_subset(tmp_path, capsys):
    pytest.importorskip("scp.identify.tfest")
    K = np.array([[0.08, -0.03]])
    tr = tmp_path / "transients.parquet"
    write_parquet(tr, "transients", _first_order_transients(K, np.array([[0.4, 0.7]]),
                                                            np.array([1.0])))
    P = np.random.default_rng(1).uniform(0, 500, (30, 2))
    ds = make_dataset(tmp_path / "d.parquet", P, P @ K.T + 1.0)
    out = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out), "--outputs", "x",
                          "--transients", str(tr), "--max-transients", "6"], capsys)
    assert rc == 0, err
    doc = yaml.safe_load(out.read_text())
    sec = doc["transfer_functions"]["outputs"]["x"]
    assert sec["n_transients"] == 8
    assert sec["n_train_segments"] == 3 and sec["n_validation_segments"] == 3
    assert any("fitted on 6 of 8 step transients" in w for w in doc["warnings"])
    assert sec["validation_fit_percent"] > 90
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out), "--transients", str(tr),
                          "--max-transients", "1"], capsys)
    assert rc == 2 and "--max-transients" in err


def test_identify_with_a_bad_transients_file_exits_2(tmp_path, capsys):
    pytest.importorskip("scp.identify.tfest")
    P, Y, _, _ = synthetic(N=20, n=2, m=3)
    ds = make_dataset(tmp_path / "d.parquet", P, Y)
    rc, _, err = run_cli(["identify", str(ds), "-o", str(tmp_path / "m.yaml"), "--transients",
                          str(ds)], capsys)
    assert rc == 2 and "is a 'scp.dataset/1' artefact, expected 'scp.transients/1'" in err
    tr = tmp_path / "t.parquet"
    write_parquet(tr, "transients", pd.DataFrame({"trial_id": [0, 0], "t_s": [0.0, 0.1],
                                                  "p1_kpa": [1.0, 1.0]}))
    rc, _, err = run_cli(["identify", str(ds), "-o", str(tmp_path / "m.yaml"), "--transients",
                          str(tr)], capsys)
    assert rc == 2 and "missing column" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "m.yaml").exists()


@pytest.mark.parametrize("folds", [1, 0, -3])
def test_folds_are_checked_by_one_rule_at_every_entry_with_one_message(tmp_path, capsys,
                                                                       folds):
    """One rule (scp.models.lsq.check_folds): the stage (before it reads the dataset), the
    fit and the split refuse the same value with the same message; the command names its
    flag in one line, exit 2, and writes nothing."""
    import scp

    P, Y, _, _ = synthetic(N=20, n=2, m=3)
    ds = make_dataset(tmp_path / "d.parquet", P, Y)
    want = f"folds: must be at least 2, got {folds}"
    for call in (lambda: scp.identify(str(ds), folds=folds),
                 lambda: scp.identify(str(tmp_path / "not-read.parquet"), folds=folds),
                 lambda: fit_affine(P, Y, folds=folds), lambda: kfold_indices(20, folds)):
        with pytest.raises(InputError) as exc:
            call()
        assert str(exc.value) == want and exc.value.argument == "folds"
    out = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out), "--folds", str(folds)], capsys)
    assert rc == 2 and err.strip() == f"scp: error: option '--folds': must be at least 2, got " \
                                      f"{folds}", err
    assert not out.exists()
