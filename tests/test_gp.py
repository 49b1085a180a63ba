"""The gp model kind (scp/models/gp.py), model selection on common folds
(scp/identify/selection.py), predictive std and the extrapolation flag, through
``scp identify --kind``, ``scp solve`` and the model file."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from scp.errors import InputError
from scp.model import load_model
from tests.test_identify import make_dataset, run_cli

ROOT = Path(__file__).resolve().parents[1]


def _smooth_map(P: np.ndarray) -> np.ndarray:
    """A non-polynomial map of 3 inputs (0-500) to x, y, z in mm."""
    u = P / 500.0
    return np.stack([80 * np.tanh(2 * u[:, 0] - u[:, 1]) + 10 * np.sin(3 * u[:, 2]),
                     60 * np.sin(2 * u[:, 1]) * np.cos(u[:, 0]),
                     -40 * (u ** 2).sum(axis=1) + 20 * np.exp(-u[:, 2])], axis=1)


@pytest.fixture(scope="module")
def gp_model(tmp_path_factory):
    """A gp model identified by the CLI on 150 noisy samples of a smooth 3-input map."""
    d = tmp_path_factory.mktemp("gp")
    rng = np.random.default_rng(4)
    P = rng.uniform(0, 500, (150, 3))
    Y = _smooth_map(P) + rng.normal(0, 0.05, (150, 3))
    ds = make_dataset(d / "ds.parquet", P, Y)
    out = d / "gp.yaml"
    from scp.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["identify", str(ds), "-o", str(out), "--kind", "gp"])
    assert exc.value.code in (0, None)
    return out, P, Y


def test_gp_prediction_and_jacobian_match_finite_differences(gp_model):
    path, P, Y = gp_model
    m = load_model(path)
    assert m.kind == "gp" and not m.is_affine
    rng = np.random.default_rng(0)
    Q = rng.uniform(20, 480, (25, 3))
    J = m.jacobian(Q)
    h = 1e-3
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = h
        fd = (m.predict(Q + dq) - m.predict(Q - dq)) / (2 * h)
        # away from the mean basis's thresholds the map is smooth: central differences agree
        np.testing.assert_allclose(J[:, :, j], fd, rtol=1e-5, atol=1e-6)
    # the GP follows the map it was fitted to far better than its own residual scale
    err = np.linalg.norm(m.predict(Q) - _smooth_map(Q), axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 1.0
    # a vector gives the row of the batch
    np.testing.assert_allclose(m.predict(Q[0]), m.predict(Q[:1])[0])
    np.testing.assert_allclose(m.jacobian(Q[0]), J[0])


def test_gp_model_round_trips_through_its_file(gp_model, tmp_path):
    path, P, _ = gp_model
    m = load_model(path)
    doc = yaml.safe_load(Path(path).read_text())
    assert doc["kind"] == "gp" and doc["gp"]["kernel"] in ("se", "matern52")
    assert doc["data"]["dataset"]["sha256"]
    assert doc["identification"]["gp"]["train_configurations"] == 150
    m.save(tmp_path / "again.yaml")
    m2 = load_model(tmp_path / "again.yaml")
    Q = np.random.default_rng(1).uniform(0, 500, (40, 3))
    np.testing.assert_array_equal(m.predict(Q), m2.predict(Q))
    np.testing.assert_array_equal(m.jacobian(Q), m2.jacobian(Q))
    np.testing.assert_array_equal(m.predict_std(Q), m2.predict_std(Q))
    np.testing.assert_array_equal(m.extrapolating(Q)[1], m2.extrapolating(Q)[1])


def test_bad_gp_sections_are_one_line_errors(gp_model, tmp_path, capsys):
    path, _, _ = gp_model
    doc = yaml.safe_load(Path(path).read_text())
    cases = [
        (("gp", "kernel"), "cubic", "gp.kernel"),
        (("gp", "length_scales"), [1.0, -1.0, 1.0], "gp.length_scales"),
        (("gp", "train_inputs", "shape"), [150, 2], "gp.train_inputs"),
        (("gp", "dual_coefficients", "base64"), "!!notbase64", "gp.dual_coefficients"),
        (("data_region", "radius"), -1, "data_region.radius"),
        (("uncertainty",), {"bogus": 1}, "uncertainty"),
    ]
    for keys, value, field in cases:
        bad = json.loads(json.dumps(doc))
        node = bad
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
        p = tmp_path / "bad.yaml"
        p.write_text(yaml.safe_dump(bad))
        rc, _, err = run_cli(["solve", "--model", str(p), "--target", "1,2,3"], capsys)
        assert rc == 2, field
        line = err.strip().splitlines()[-1]
        assert str(p) in line and field in line, (field, line)


def test_uncertainty_shrinks_near_data_and_grows_away(tmp_path, capsys):
    rng = np.random.default_rng(2)
    # data on two blobs: a hole in the middle of the box
    P = np.vstack([rng.uniform(0, 150, (60, 3)), rng.uniform(350, 500, (60, 3))])
    Y = _smooth_map(P) + rng.normal(0, 0.05, P.shape)
    ds = make_dataset(tmp_path / "ds.parquet", P, Y)
    rc, _, err = run_cli(["identify", str(ds), "-o", str(tmp_path / "m.yaml"), "--kind", "gp"],
                         capsys)
    assert rc == 0, err
    m = load_model(tmp_path / "m.yaml")
    near = m.predict_std(P[:20])
    hole = m.predict_std(np.full((1, 3), 250.0))
    far = m.predict_std(np.full((1, 3), 2000.0))
    assert np.all(hole[0] > 1.3 * np.median(near, axis=0))
    assert np.all(far[0] > 3 * np.median(near, axis=0)) and np.all(far[0] > hole[0])
    # the least-squares kinds carry their own std, smallest at the data's centre
    rc, _, err = run_cli(["identify", str(ds), "-o", str(tmp_path / "a.yaml"), "--kind",
                          "affine"], capsys)
    a = load_model(tmp_path / "a.yaml")
    s = a.predict_std(np.array([[75.0] * 3, [250.0] * 3, [1500.0] * 3]))
    assert np.all(np.isfinite(s)) and np.all(s[2] > s[1])


def test_extrapolation_is_flagged_outside_the_data(tmp_path, capsys):
    rng = np.random.default_rng(3)
    P = rng.uniform(0, 250, (120, 3))        # the box is 0-500, the data only 0-250
    Y = _smooth_map(P) + rng.normal(0, 0.05, P.shape)
    ds = make_dataset(tmp_path / "ds.parquet", P, Y)
    mp = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(mp), "--kind", "gp"], capsys)
    assert rc == 0, err
    m = load_model(mp)
    flags, dist = m.extrapolating(np.array([[100.0, 100, 100], [400.0, 100, 100]]))
    assert flags.tolist() == [False, True] and dist[1] > dist[0]
    inside = m.predict(np.array([120.0, 80.0, 150.0]))
    outside = m.predict(np.array([480.0, 60.0, 450.0]))
    for target, expect in ((inside, False), (outside, True)):
        rc, out, err = run_cli(["solve", "--model", str(mp), "--target",
                                ",".join(f"{v:.4f}" for v in target), "--json"], capsys)
        assert rc == 0, err
        rec = json.loads(out)
        assert rec["extrapolating"] is expect, rec
        assert set(rec["predicted_std"]) == {"x", "y", "z"}
    # many targets: the table says it per row, the summary counts it
    import pandas as pd

    tp = tmp_path / "t.csv"
    pd.DataFrame(np.vstack([inside, outside]), columns=["x_mm", "y_mm", "z_mm"]).to_csv(
        tp, index=False)
    rc, out, err = run_cli(["solve", "--model", str(mp), "--targets", str(tp), "-o",
                            str(tmp_path / "s.parquet"), "--json"], capsys)
    assert rc == 0, err
    assert json.loads(out)["extrapolating"] == 1
    frame = pd.read_parquet(tmp_path / "s.parquet")
    assert frame["extrapolating"].tolist() == [False, True]
    assert {"predicted_std_x_mm", "predicted_std_y_mm", "predicted_std_z_mm"} <= set(frame)


def test_auto_chooses_a_simpler_kind_where_the_data_are_affine(tmp_path, capsys):
    rng = np.random.default_rng(5)
    P = rng.uniform(0, 500, (120, 4))
    K = rng.normal(0, 0.2, (3, 4))
    Y = P @ K.T + 3.0 + rng.normal(0, 0.3, (120, 3))
    ds = make_dataset(tmp_path / "ds.parquet", P, Y)
    rc, _, err = run_cli(["identify", str(ds), "-o", str(tmp_path / "m.yaml"), "--kind",
                          "auto"], capsys)
    assert rc == 0, err
    doc = yaml.safe_load((tmp_path / "m.yaml").read_text())
    sel = doc["identification"]["selection"]
    kinds = [c["kind"] for c in sel["candidates"]]
    assert kinds[:2] == ["affine", "basis"] and kinds.count("gp") == 2
    assert sel["chosen"] in ("affine", "basis") and doc["kind"] in ("affine", "basis")
    assert all(c["cv_rms"] > 0 and c["cv_median"] > 0 for c in sel["candidates"])
    assert "model selection" in err and "Eq. 5 (the paper's model)" in err


def test_auto_chooses_the_gp_where_the_map_is_not_polynomial(gp_model, tmp_path, capsys):
    _, P, Y = gp_model
    ds = make_dataset(tmp_path / "ds.parquet", P, Y)
    rc, _, err = run_cli(["identify", str(ds), "-o", str(tmp_path / "m.yaml"), "--kind",
                          "auto"], capsys)
    assert rc == 0, err
    doc = yaml.safe_load((tmp_path / "m.yaml").read_text())
    sel = doc["identification"]["selection"]
    by = {(c["kind"], c.get("kernel")): c["cv_rms"] for c in sel["candidates"]}
    assert doc["kind"] == "gp" and min(by.values()) < 0.3 * by[("affine", None)]


def test_solve_of_a_gp_model_imports_no_sklearn(gp_model):
    path, _, _ = gp_model
    m = load_model(path)
    t = ",".join(f"{v:.4f}" for v in m.predict(np.array([200.0, 100.0, 300.0])))
    code = ("import sys\n"
            "from scp.cli import main\n"
            "try:\n"
            f"    main(['solve', '--model', {str(path)!r}, '--target', {t!r}, '--json'])\n"
            "except SystemExit as e:\n"
            "    assert e.code in (0, None), e.code\n"
            "print('SKLEARN', any(k.startswith('sklearn') for k in sys.modules))\n"
            "print('SCIPY', any(k.startswith('scipy') for k in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "SKLEARN False" in r.stdout
    # the model itself (predict, Jacobian, std, region) needs NumPy only; the solver in
    # front of it may still be the scipy one (scp.solve.nonlinear.BasisLSQ)
    code2 = ("import sys, numpy as np\nfrom scp.model import load_model\n"
             f"m = load_model({str(path)!r})\nP = np.full((3, 3), 200.0)\n"
             "m.predict(P); m.jacobian(P); m.predict_std(P); m.extrapolating(P)\n"
             "print(sorted({k.split('.')[0] for k in sys.modules} & {'scipy', 'sklearn'}))\n")
    r = subprocess.run([sys.executable, "-c", code2], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_per_input_thresholds_are_chosen_where_the_plan_identifies_them():
    from scp.basis import Basis
    from scp.models.basis import select_basis

    rng = np.random.default_rng(7)
    P = np.round(rng.uniform(0, 500, (400, 3)) / 5) * 5
    truth = Basis(("p1", "p2", "p3"), 2, (30.0, 90.0, 60.0), (470.0, 410.0, 440.0))
    K = rng.normal(0, 30, (3, truth.n_features))
    Y = truth.features(P) @ K.T + rng.normal(0, 0.01, (400, 3))
    b, table = select_basis(P, Y, ["p1", "p2", "p3"], 0.0, 500.0, degrees=(2,))
    np.testing.assert_allclose(b.threshold, truth.threshold, atol=10.0 + 1e-9)
    assert any(r.get("step", "").startswith("per-input") for r in table)
    # three levels: no per-input threshold is identified, the shared one stays
    G = np.array(np.meshgrid(*[[0.0, 250.0, 500.0]] * 3, indexing="ij")).reshape(3, -1).T
    b, table = select_basis(G, truth.features(G) @ K.T, ["p1", "p2", "p3"], 0.0, 500.0,
                            degrees=(2,))
    assert len(set(b.threshold)) == 1 and not any("step" in r for r in table)


def _edited_gp(path, tmp_path, edit):
    """A copy of the gp model file with ``edit(doc)`` applied to its ``gp`` section."""
    from scp.artefacts import decode_array, encode_array

    doc = yaml.safe_load(Path(path).read_text())
    edit(doc["gp"], decode_array, encode_array)
    out = tmp_path / "edited.yaml"
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def _factor(g, decode_array):
    n = g["n_train"]
    return decode_array(g["inverse_cholesky"], "f", "k", (n * (n + 1) // 2,)), n


@pytest.mark.parametrize("how", ["zero", "negated", "x100"])
def test_an_edited_inverse_cholesky_factor_is_refused(gp_model, tmp_path, capsys, how):
    """The factor is checked against the kernel matrix it implies: a zero or negated
    diagonal, or the factor scaled x100, would silently change every predicted std."""
    def edit(g, decode_array, encode_array):
        packed, n = _factor(g, decode_array)
        diag = np.cumsum(np.arange(1, n + 1)) - 1      # the diagonal in the packed triangle
        if how == "zero":
            packed[diag[3]] = 0.0
        elif how == "negated":
            packed[diag[0]] = -packed[diag[0]]
        else:
            packed = packed * 100.0
        g["inverse_cholesky"] = encode_array(packed)

    bad = _edited_gp(gp_model[0], tmp_path, edit)
    with pytest.raises(InputError, match=r"field 'gp\.inverse_cholesky'"):
        load_model(bad)
    rc, out, err = run_cli(["solve", "--model", str(bad), "--target", "1,2,3", "--json"], capsys)
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "gp.inverse_cholesky" in err


def test_non_representable_training_inputs_are_refused(gp_model, tmp_path, capsys):
    """1e308 in train_inputs was an internal IndexError in the solver's stage 2."""
    def edit(g, decode_array, encode_array):
        Z = decode_array(g["train_inputs"], "f", "k", (None, 3))
        Z[5, 1] = 1e308
        g["train_inputs"] = encode_array(Z)

    bad = _edited_gp(gp_model[0], tmp_path, edit)
    rc, out, err = run_cli(["solve", "--model", str(bad), "--target", "1,2,3", "--json"], capsys)
    assert rc == 2 and out == ""
    assert err.strip().splitlines() == [
        f"scp: error: {bad}: field 'gp.train_inputs' has the value 1e+308: training inputs "
        "are in length scales of the input range (at most 1e+06 is representable)"]


def test_a_signal_variance_that_overflows_is_refused_without_warnings(gp_model, tmp_path,
                                                                      capsys):
    """signal_variance 1e308 printed RuntimeWarnings despite --json and a null std."""
    def edit(g, decode_array, encode_array):
        g["signal_variance"] = 1e308

    bad = _edited_gp(gp_model[0], tmp_path, edit)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rc, out, err = run_cli(["solve", "--model", str(bad), "--target", "1,2,3", "--json"],
                               capsys)
    assert rc == 2 and out == ""
    assert "field 'gp.signal_variance' must be a positive number up to 1e+06" in err
    assert "RuntimeWarning" not in err and len(err.strip().splitlines()) == 1
