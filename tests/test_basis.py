"""Feature bases (scp.basis), basis models (scp.model) and their identification: the basis
selection by cross-validation, ``scp identify --basis``, and the Hammerstein transfer
functions fitted on the basis features."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.artefacts import write_parquet
from scp.basis import Basis
from scp.errors import InputError
from scp.identify.affine import fit_basis
from scp.model import Channel, Model, load_model, model_from_doc, save_model
from scp.models.basis import select_basis
from tests.conftest import run_cli as cli
from tests.test_identify import make_dataset, run_cli, transient_rows

NAMES = ("p1", "p2", "p3")


def _grid(levels, n=3):
    g = np.meshgrid(*[levels] * n, indexing="ij")
    return np.stack([a.ravel() for a in g], axis=1)


def _true_model(degree=2, theta=60.0, seed=3, n=3, m=3):
    rng = np.random.default_rng(seed)
    names = tuple(f"p{j + 1}" for j in range(n))
    b = Basis(names, degree, (theta,) * n, (500.0 - theta,) * n)
    K = rng.normal(0, 40.0, (m, b.n_features))
    c = rng.normal(0, 10.0, m)
    inputs = [Channel(nm, "kPa", 0.0, 500.0) for nm in names]
    outputs = [Channel(nm, "mm") for nm in ("x", "y", "z")[:m]]
    return Model(inputs, outputs, K, c, basis=b)


# ------------------------------------------------------------------ the basis itself
def test_identity_basis_is_the_pressures_and_names_say_the_products():
    b = Basis(NAMES)
    P = np.array([[1.0, 2.0, 3.0], [0.0, -5.0, 7.5]])
    assert b.is_identity and np.array_equal(b.features(P), P)
    q = Basis(NAMES, 2, (10.0,) * 3, (100.0,) * 3)
    assert q.names == ["p1", "p2", "p3", "p1^2", "p1*p2", "p1*p3", "p2^2", "p2*p3", "p3^2"]
    assert Basis(NAMES, 3).n_features == 3 + 6 + 10
    F = q.features(np.array([60.0, 5.0, 110.0]))
    e = np.array([0.5, 0.0, 1.0])  # below the threshold an input contributes nothing
    assert np.allclose(F[0], [*e, e[0] ** 2, 0, e[0] * e[2], 0, 0, e[2] ** 2])

@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 7), degree=st.sampled_from([1, 2, 3]), rows=st.integers(1, 9),
       seed=st.integers(0, 2**31 - 1))
def test_property_features_are_the_products_of_their_terms_in_any_batch(n, degree, rows,
                                                                         seed):
    """Each feature is the product of the effective pressures of its term (computed feature-
    major, in runs of one lower term times consecutive e_j); ``below`` gives the features of
    lower degree alone; a row's features are bit-identical alone or in its batch."""
    rng = np.random.default_rng(seed)
    b = Basis(tuple(f"p{j}" for j in range(n)), degree, (50.0,) * n, (450.0,) * n)
    P = rng.uniform(0, 500, (rows, n))
    e, _ = b.effective(P)
    ref = np.stack([np.prod(e[:, list(t)], axis=1) for t in b.terms], axis=1)
    F = b.features(P)
    assert F.shape == (rows, b.n_features) and F.flags.c_contiguous
    np.testing.assert_allclose(F, ref, rtol=1e-14, atol=0)
    low = b._monomials(e, below=degree)
    L = sum(1 for t in b.terms if len(t) < degree)
    assert np.array_equal(low[:, :L], F[:, :L])
    i = int(rng.integers(rows))
    assert np.array_equal(b.features(P[i]), F[i:i + 1])



@settings(max_examples=40, deadline=None)
@given(degree=st.sampled_from([1, 2, 3]), n=st.integers(1, 6), rows=st.integers(2, 40),
       seed=st.integers(0, 2**31 - 1))
def test_property_model_predict_and_jacobian_are_row_by_row(degree, n, rows, seed):
    """A basis model's predict and jacobian give a row bit-identical values alone, in its
    batch and in any slice of it (the contraction over features runs in a fixed order:
    Basis._monomials_t), and agree with the features and their derivatives to rounding."""
    rng = np.random.default_rng(seed)
    model = _true_model(degree, 60.0, seed % 1000, n)
    P = rng.uniform(0, 500, (rows, n))
    X, J = model.predict(P), model.jacobian(P)
    assert X.flags.c_contiguous and J.flags.c_contiguous
    a = int(rng.integers(rows))
    z = int(rng.integers(a + 1, rows + 1))
    assert np.array_equal(model.predict(P[a]), X[a])
    assert np.array_equal(model.jacobian(P[a]), J[a])
    assert np.array_equal(model.predict(P[a:z]), X[a:z])
    assert np.array_equal(model.jacobian(P[a:z]), J[a:z])
    np.testing.assert_allclose(X, model.basis.features(P) @ model.gain.T + model.offset,
                               rtol=1e-12, atol=1e-9)
    ref = np.einsum("mf,Nfn->Nmn", model.gain, model.basis.jacobian(P))
    np.testing.assert_allclose(J, ref, rtol=1e-12, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(degree=st.sampled_from([1, 2, 3]), theta=st.floats(0, 200),
       seed=st.integers(0, 2**31 - 1))
def test_jacobian_matches_finite_differences(degree, theta, seed):
    rng = np.random.default_rng(seed)
    b = Basis(NAMES, degree, (theta,) * 3, (500.0 - theta,) * 3)
    P = rng.uniform(0, 500, (5, 3))
    P[np.abs(P - theta) < 1e-3] += 1.0  # away from the kink
    J = b.jacobian(P)
    h = 1e-4
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        fd = (b.features(P + d) - b.features(P - d)) / (2 * h)
        near = np.abs(P[:, j] - theta) < 2 * h
        assert np.allclose(J[~near, :, j], fd[~near], atol=1e-6)


def test_bad_basis_documents_fail_in_one_line():
    for doc, msg in [({"degree": 4}, "basis.degree' must be 1, 2 or 3"),
                     ({"degree": 2, "threshold": [1, 2]}, "basis.threshold' has 2 values"),
                     ({"degree": 2, "scale": 0}, "basis.scale' must be positive"),
                     ({"degree": 2, "colour": 1}, "unknown field 'basis.colour'"),
                     ({"degree": 2, "features": ["x"]}, "basis.features' does not match"),
                     ([], "field 'basis' must be a mapping")]:
        with pytest.raises(InputError, match=msg):
            Basis.from_doc(doc, list(NAMES), "m.yaml")


# ------------------------------------------------------------------ the model
def test_basis_model_round_trips_and_predicts(tmp_path):
    m = _true_model()
    path = tmp_path / "m.yaml"
    save_model(path, m)
    doc = yaml.safe_load(path.read_text())
    assert doc["kind"] == "basis" and doc["basis"]["degree"] == 2
    back = load_model(path)
    P = np.random.default_rng(0).uniform(0, 500, (20, 3))
    assert np.allclose(back.predict(P), m.predict(P))
    assert back.predict(P[0]).shape == (3,)
    assert np.allclose(back.predict(P), m.basis.features(P) @ m.gain.T + m.offset)
    J = back.jacobian(P)
    fd = (m.predict(P + [1e-3, 0, 0]) - m.predict(P - [1e-3, 0, 0])) / 2e-3
    assert J.shape == (20, 3, 3) and np.allclose(J[:, :, 0], fd, atol=1e-6)


def test_model_kind_and_basis_errors(tmp_path):
    base = _true_model().to_doc()
    bad = dict(base, kind="basis")
    bad.pop("basis")
    with pytest.raises(InputError, match="field 'basis' is missing"):
        model_from_doc(bad, "m.yaml")
    with pytest.raises(InputError, match="only read with kind: basis"):
        model_from_doc(dict(base, kind="affine"), "m.yaml")
    with pytest.raises(InputError, match=r"field 'gain' has shape \[3, 3\], expected \[3, 9\]"):
        model_from_doc(dict(base, gain=[[0.0] * 3] * 3), "m.yaml")
    with pytest.raises(InputError, match="reads 'affine', 'basis', 'pcc' and 'gp' models"):
        model_from_doc(dict(base, kind="neural"), "m.yaml")


# ------------------------------------------------------------------ identification
def test_select_basis_recovers_degree_threshold_and_gains_from_noise_free_data():
    truth = _true_model(degree=2, theta=60.0)
    P = _grid(np.linspace(0, 500, 6))
    Y = truth.predict(P)
    b, table = select_basis(P, Y, list(NAMES), 0.0, 500.0, thresholds=[0, 30, 60, 90])
    assert (b.degree, b.threshold) == (2, (60.0,) * 3)
    fit = fit_basis(P, Y, b)
    assert np.allclose(fit.gain, truth.gain, atol=1e-8)
    assert np.allclose(fit.offset, truth.offset, atol=1e-8)
    assert all(mt.fit_percent > 99.999 for mt in fit.metrics)
    best = max((r for r in table if r["cv_fit_percent"] is not None),
               key=lambda r: r["cv_fit_percent"])
    assert best["degree"] == 2 and best["threshold"] == [60.0] * 3


def test_a_basis_the_configurations_cannot_identify_is_not_chosen():
    # three levels per input: a cubic's e^3 is aliased with e and e^2 (rank-deficient)
    truth = _true_model(degree=2, theta=0.0)
    P = _grid(np.array([0.0, 250.0, 500.0]))
    b, table = select_basis(P, truth.predict(P), list(NAMES), 0.0, 500.0,
                            degrees=(1, 2, 3), thresholds=[0.0])
    assert b.degree == 2
    cubic = [r for r in table if r["degree"] == 3]
    assert cubic and all(r["cv_fit_percent"] is None and "not identifiable" in r["skipped"]
                         for r in cubic)


def test_identify_cli_with_a_basis_and_its_errors(tmp_path, capsys):
    truth = _true_model(degree=2, theta=50.0)
    P = _grid(np.linspace(0, 500, 5))
    ds = make_dataset(tmp_path / "d.parquet", P, truth.predict(P))
    out = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out), "--basis", "quadratic",
                          "--threshold", "50"], capsys)
    assert rc == 0, err
    m = load_model(out)
    assert m.kind == "basis" and m.basis.threshold == (50.0,) * 3
    assert np.allclose(m.gain, truth.gain, atol=1e-7)
    assert "basis: degree 2, threshold 50 kPa, 9 features" in " ".join(err.split())
    assert "condition of [phi(P), 1]:" in err
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out), "--basis", "auto"], capsys)
    assert rc == 0, err
    assert load_model(out).basis.degree == 2
    # the affine default is still Eq. 5 itself
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out)], capsys)
    assert rc == 0 and load_model(out).kind == "affine"
    for args, msg in [(["--threshold", "abc"], "'--threshold': 'abc' is not 'auto' or a number"),
                      (["--threshold", "nan"], "is not finite"),
                      (["--basis", "quadratic", "--threshold", "600"], "is not below"),
                      (["--basis", "spline"], "Invalid value for '--basis'")]:
        bad = tmp_path / "bad.yaml"
        rc, _, err = run_cli(["identify", str(ds), "-o", str(bad), *args], capsys)
        assert rc == 2 and msg in err and not bad.exists(), err


# ------------------------------------------------------------------ Hammerstein transfer functions
def _hammerstein_transients(model: Model, T: float, n_steps: int, seed: int = 0) -> pd.DataFrame:
    """Exact step transients of x(t) = K phi(p(t)) + c through one first-order lag T (the
    commanded set-point steps monotonically), plus tracker noise: scp.transients/1 long format."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 3.0, 0.02)
    parts = []
    u_prev = np.zeros(3)
    for step in range(n_steps):
        if step % 6 == 0:
            u_prev = np.zeros(3)  # a new pass from vented
        u = np.minimum(u_prev + rng.uniform(0, 160, 3), 500.0)
        y0, y1 = model.predict(u_prev), model.predict(u)
        y = y0[:, None] + (y1 - y0)[:, None] * (1 - np.exp(-t / T))[None, :]
        y = y + rng.normal(0, 0.01, y.shape)
        parts.append(transient_rows(step, step // 6, step % 6, t, u, u_prev, y))
        u_prev = u
    return pd.concat(parts, ignore_index=True)


@pytest.mark.slow
def test_identify_fits_hammerstein_transfer_functions_on_the_basis(tmp_path, capsys):
    pytest.importorskip("scp.identify.tfest")
    truth = _true_model(degree=2, theta=40.0, seed=5)
    P = _grid(np.linspace(0, 500, 5))
    ds = make_dataset(tmp_path / "d.parquet", P, truth.predict(P))
    tr = tmp_path / "t.parquet"
    write_parquet(tr, "transients", _hammerstein_transients(truth, 0.3, 60))
    out = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out), "--basis", "quadratic",
                          "--threshold", "40", "--transients", str(tr)], capsys)
    assert rc == 0, err
    doc = yaml.safe_load(out.read_text())
    for name in ("x", "y", "z"):
        sec = doc["transfer_functions"]["outputs"][name]
        assert sec["validation_fit_percent"] > 99
        assert sec["shared_denominator"]
        assert list(sec["inputs"]) == truth.basis.names  # one G per feature
        for k, g in enumerate(sec["inputs"].values()):
            assert g["static_gain"] == pytest.approx(truth.gain["xyz".index(name), k],
                                                     abs=1e-6)
            # DC gains are the static coefficients (the dynamics carry no gain of their own)
            assert g["dc_gain"] == pytest.approx(g["static_gain"],
                                                 abs=0.02 * np.abs(truth.gain).max())
        if sec["order"] == 1:
            den = next(iter(sec["inputs"].values()))["denominator"]
            assert 1 / den[-1] == pytest.approx(0.3, rel=0.05)
    # the held-out transients are other steps than the training ones
    assert "by distinct step" in doc["transfer_functions"]["split"]


def test_split_by_step_keeps_repeats_of_a_step_together():
    from scp.identify.tfest import Segment, split_by_step

    t = np.arange(0.0, 1.0, 0.1)
    segs = []
    for rep in range(3):
        for k in range(4):
            u = np.full((t.size, 2), 100.0 * (k + 1))
            segs.append(Segment(t=t, u=u, y=np.zeros(t.size), u0=np.full(2, 100.0 * k),
                                name=f"r{rep}k{k}", t_step=0.0))
    train, val = split_by_step(segs)
    key = lambda s: (tuple(s.u0), tuple(s.u[-1]))  # noqa: E731
    assert {key(s) for s in train}.isdisjoint({key(s) for s in val})
    assert len(train) == len(val) == 6 and not math.isnan(len(train))


def test_a_cubic_basis_beats_eq5_on_the_real_asl_trunk_data(tmp_path, capsys):
    """Real data (datasets/asl-trunk): the CV-chosen basis lowers the 5-fold cross-validated
    median 3-D error from Eq. 5's ~33.8 mm; the selection is recorded in the model."""
    asl = Path(__file__).resolve().parents[1] / "datasets" / "asl-trunk" / "dataset.parquet"
    out = tmp_path / "asl.yaml"
    rc, _, err = run_cli(["identify", str(asl), "-o", str(out), "--basis", "auto"], capsys)
    assert rc == 0, err
    doc = yaml.safe_load(out.read_text())
    assert doc["kind"] == "basis" and doc["basis"]["degree"] in (2, 3)
    med = doc["position_error"]["cross_validated"]["median"]
    assert med < 30.0
    cands = doc["identification"]["basis_selection"]["candidates"]
    affine_like = [c for c in cands if c["degree"] == 1 and c["cv_fit_percent"] is not None]
    best = max(c["cv_fit_percent"] for c in cands if c["cv_fit_percent"] is not None)
    assert affine_like and best > max(c["cv_fit_percent"] for c in affine_like)


def test_affine_with_a_threshold_is_eq5_on_the_effective_pressures(tmp_path, capsys):
    rng = np.random.default_rng(2)
    P = rng.uniform(0, 500, (60, 3))
    K = rng.normal(0, 0.2, (3, 3))
    Y = np.maximum(P - 70.0, 0.0) @ K.T + 5.0
    ds = make_dataset(tmp_path / "d.parquet", P, Y)
    out = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out), "--threshold", "70"], capsys)
    assert rc == 0, err
    m = load_model(out)
    assert m.kind == "basis" and m.basis.degree == 1 and m.basis.threshold == (70.0,) * 3
    assert np.allclose(m.predict(P), Y, atol=1e-8)
    assert all(v["fit_percent"] > 99.999 for v in yaml.safe_load(out.read_text())["metrics"]
               .values())


def test_solve_many_targets_on_a_basis_model_in_chunks_equals_one_batch(tmp_path, capsys):
    """`scp solve --targets` solves a basis model in chunks (for its progress bar); the
    answers are those of one batch."""
    from scp.solve import solver_for

    truth = _true_model(degree=2, theta=50.0, seed=8)
    mpath = tmp_path / "m.yaml"
    save_model(mpath, truth)
    rng = np.random.default_rng(1)
    T = truth.predict(rng.uniform(0, 500, (40, 3)))
    tpath = tmp_path / "t.csv"
    pd.DataFrame(T, columns=["x_mm", "y_mm", "z_mm"]).to_csv(tpath, index=False)
    out = tmp_path / "s.parquet"
    rc, _, err = run_cli(["solve", "--model", str(mpath), "--targets", str(tpath), "-o",
                          str(out)], capsys)
    assert rc == 0, err
    got = pd.read_parquet(out)
    ref = solver_for(load_model(mpath)).solve(T)
    assert np.array_equal(got[["p1_kpa", "p2_kpa", "p3_kpa"]].to_numpy(), ref.pressures)
    assert got["reachable"].all() and (got["residual_mm"] < 1e-6).all()
    assert ((got[["p1_kpa", "p2_kpa", "p3_kpa"]] >= 0) & (got[["p1_kpa", "p2_kpa", "p3_kpa"]]
                                                          <= 500)).all().all()


@pytest.mark.slow
def test_on_the_simulated_rig_a_basis_model_validates_far_better_than_eq5(sim_demo, tmp_path):
    """The whole path on the simulator: sweep the demo plan, identify Eq. 5 and the
    CV-chosen basis (the session's ``sim_demo``), validate both on the same targets; the basis
    model's measured error is well under half of Eq. 5's, with every command inside the rig's
    limits. (No validation picture: drawing it is most of a validate's CPU and not checked
    here.)"""
    import json

    d = sim_demo.folder
    basis = load_model(d / "basis.yaml")
    assert basis.kind == "basis" and basis.basis.degree == 2  # three levels: no cubic
    rng = np.random.default_rng(5)
    T = basis.predict(rng.uniform(0, 500, (12, 6)))
    pd.DataFrame(T, columns=["x_mm", "y_mm", "z_mm"]).to_csv(tmp_path / "t.csv", index=False)
    rms = {}
    for name in ("affine", "basis"):
        out = tmp_path / f"v-{name}.parquet"
        r = cli("validate", "--rig", sim_demo.rig, "--calibration", sim_demo.calibration,
                "--model", d / f"{name}.yaml", "--targets", tmp_path / "t.csv", "--seed", 2,
                "-o", out, "--json", "--closest",  # the affine model cannot reach some
                "--no-plot",  # the picture is test_validate.py's
                check=0)
        rms[name] = json.loads(r.stdout)["error"]["3d"]["rms"]
        frame = pd.read_parquet(out)
        assert frame["settled"].all()
        P = frame[[f"p{j}_kpa" for j in range(1, 7)]].to_numpy()
        assert np.all((P >= 0) & (P <= 500))
    assert rms["basis"] < 0.5 * rms["affine"], rms


_JUNK = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True),
                  st.text(max_size=4), st.lists(st.floats(allow_nan=True), max_size=4))


@settings(max_examples=200, deadline=None)
@given(degree=_JUNK, threshold=_JUNK, scale=_JUNK, features=st.one_of(_JUNK, st.just(None)))
def test_any_basis_document_is_read_or_refused_in_one_line(degree, threshold, scale, features):
    doc = _true_model().to_doc()
    doc["basis"] = {"degree": degree, "threshold": threshold, "scale": scale}
    if features is not None:
        doc["basis"]["features"] = features
    try:
        m = model_from_doc(doc, "m.yaml")
    except InputError as exc:
        msg = str(exc)
        assert msg.startswith("m.yaml: ") and "\n" not in msg
    else:
        assert np.all(np.isfinite(m.predict(np.full(3, 250.0))))


def test_auto_on_affine_data_gives_the_affine_model(tmp_path, capsys):
    """When cross-validation prefers degree 1 with no effective threshold, the model is
    Eq. 5 itself (kind affine, the exact solver), with the selection recorded."""
    rng = np.random.default_rng(3)
    P = rng.uniform(0, 500, (80, 3))
    K = rng.normal(0, 0.2, (3, 3))
    ds = make_dataset(tmp_path / "d.parquet", P, P @ K.T + 2.0 + rng.normal(0, 0.05, (80, 3)))
    out = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out), "--basis", "auto"], capsys)
    assert rc == 0, err
    doc = yaml.safe_load(out.read_text())
    assert doc["kind"] == "affine" and "basis" not in doc
    assert np.allclose(load_model(out).gain, K, atol=1e-3)
    assert doc["identification"]["basis_selection"]["requested"] == "auto"
