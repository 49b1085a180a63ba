"""The pcc model kind: constant-curvature kinematics, spring actuation, fit, file, CLI.

The data the fits are tested on is not the simulator's: a synthetic tendon-driven arm of
three segments with its own actuation law (tendon lengths set by signed motor commands, a
gravity sag), and the real ASL trunk through the benchmark (benchmarks/identify_asl.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import scp
import scp.models
from scp.errors import InputError
from scp.models import pcc
from scp.models import pcc_actuation as act
from scp.models.pcc_kinematics import arc_functions, arc_transform, chain
from tests.conftest import run_cli


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


# ---------------------------------------------------------------- kinematics
@given(theta=st.floats(0, 2.5), phi=st.floats(-np.pi, np.pi), L=st.floats(1, 500))
@settings(max_examples=60, deadline=None)
def test_arc_transform_is_webster_and_jones_rz_ry_rz(theta, phi, L):
    """R = Rz(phi) Ry(theta) Rz(-phi), p = L/theta ((1-cos)cos phi, (1-cos) sin phi, sin)."""
    u = np.array([[theta * np.cos(phi), theta * np.sin(phi)]])
    R, p = arc_transform(u, np.array([L]))
    R_ref = _rz(phi) @ _ry(theta) @ _rz(-phi)
    if theta > 1e-3:
        k = theta / L
        p_ref = np.array([(1 - np.cos(theta)) / k * np.cos(phi),
                          (1 - np.cos(theta)) / k * np.sin(phi), np.sin(theta) / k])
    else:   # (1 - cos t) / t = t/2 - t^3/24 ..., sin t / t = 1 - t^2/6 ...: no cancellation
        side = L * (theta / 2 - theta**3 / 24)
        p_ref = np.array([side * np.cos(phi), side * np.sin(phi), L * (1 - theta**2 / 6)])
    np.testing.assert_allclose(R[0], R_ref, atol=1e-12)
    np.testing.assert_allclose(p[0], p_ref, atol=1e-9 * L)


def test_arc_series_join_the_exact_forms():
    t = np.array([0.1 - 1e-9, 0.1 + 1e-9])
    f1, f2, d1, d2 = arc_functions(t**2)
    for f in (f1, f2, d1, d2):
        assert abs(f[0] - f[1]) < 1e-8


def _synthetic_tendon_arm(n: int, seed: int, gravity: np.ndarray) -> tuple:
    """A 3-segment tendon arm, 2 signed motors a segment (each an antagonistic pair): the
    segment's bend follows the tendon lengths (Webster & Jones's tendon map), the motors'
    winding is nonlinear (a saturating spool), distal motors pull through proximal segments,
    and the tip sags along ``gravity`` with the arm's reach. Not the pcc model's law."""
    rng = np.random.default_rng(seed)
    U = rng.uniform(-100, 100, (n, 6))
    L = np.array([120.0, 100.0, 80.0])
    u = np.zeros((n, 3, 2))
    for s in range(3):
        a, b = U[:, 2 * s] / 100, U[:, 2 * s + 1] / 100
        wind = np.stack([np.tanh(1.4 * a), np.tanh(1.4 * b)], -1) * 0.9
        rot = np.array([[np.cos(0.5 * s), -np.sin(0.5 * s)], [np.sin(0.5 * s), np.cos(0.5 * s)]])
        u[:, s] = wind @ rot.T
        for t in range(s + 1, 3):              # tendons of distal segments routed through
            u[:, s] += 0.08 * U[:, 2 * t: 2 * t + 2] / 100
    Ls = np.broadcast_to(L, (n, 3)) * (1 - 0.03 * np.sum(u**2, -1))
    x = chain(u, Ls, np.zeros(2), np.diag([1.0, -1, -1]), np.array([5.0, -3, 400]),
              np.array([0.0, 0, 10]))
    reach = np.linalg.norm((x - x.mean(0))[:, :2], axis=1)
    x = x + gravity[None] * ((reach / 100.0) ** 2)[:, None]
    return U, x + rng.normal(0, 0.1, x.shape)


def test_fit_recovers_a_synthetic_tendon_arm_better_than_the_cubic_basis():
    """3 segments, signed inputs, gravity along x: 300 configurations, held-out 500."""
    U, Y = _synthetic_tendon_arm(800, 4, np.array([3.0, 0, 0]))
    seg = ((0, 1), (2, 3), (4, 5))
    lo, hi = np.full(6, -100.0), np.full(6, 100.0)
    f = pcc.fit(U[:300], Y[:300], seg, lo, hi)
    err = np.linalg.norm(f.predict(U[300:]) - Y[300:], axis=1)
    from scp.basis import Basis

    b = Basis(tuple(f"u{i}" for i in range(6)), degree=3)
    F = np.hstack([b.features(U), np.ones((len(U), 1))])
    coef, *_ = np.linalg.lstsq(F[:300], Y[:300], rcond=None)
    err_b = np.linalg.norm(F[300:] @ coef - Y[300:], axis=1)
    rms, rms_b = np.sqrt(np.mean(err**2)), np.sqrt(np.mean(err_b**2))
    assert rms < 0.75 * rms_b, (rms, rms_b)   # measured 12.4 against 20.6 mm


def _layout_theta(seed: int, stiffness: str = "exp", correction: tuple[int, int] = (0, 0)):
    structure = act.SpringStructure(((0, 1, 2), (3, 4)), (0.0,) * 3 + (-50.0,) * 2,
                                    (500.0,) * 3 + (50.0,) * 2,
                                    (True, True, True, False, False), True, 2.0, stiffness,
                                    *correction)
    layout = act.SpringLayout(structure)
    rng = np.random.default_rng(seed)
    theta = act.initial_theta(layout, np.zeros(3), 600.0, np.eye(3)) \
        + rng.normal(0, 0.05, layout.size)
    U = np.column_stack([rng.uniform(0, 500, (6, 3)), rng.uniform(-50, 50, (6, 2))])
    return layout, theta, U


@pytest.mark.parametrize("seed, stiffness", [(0, "exp"), (1, "exp"), (2, "sum")])
def test_parameter_and_input_jacobians_match_finite_differences(seed, stiffness):
    _check_jacobians(*_layout_theta(seed, stiffness))


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), degree=st.integers(0, 3), knots=st.integers(0, 4),
       stiffness=st.sampled_from(act.STIFFNESS_LAWS))
def test_jacobians_with_a_configuration_correction_match_finite_differences(
        seed, degree, knots, stiffness):
    """The correction W_s phi_s(g) (monomials of own and distal drives, hinges at knots),
    one-sided and signed inputs: d/dW, d/dtau through the drives, d/dU."""
    layout, theta, U = _layout_theta(seed % 1000, stiffness, (degree, knots))
    st_ = layout.structure
    n_w = sum(3 * st_.n_correction_features(s) for s in range(st_.n_segments))
    assert layout.size - layout.spring_size == n_w
    if degree >= 2:                # a distal drive's square is a feature of segment 1's
        assert (3, 3) in st_.correction_terms(0) and (0, 3) in st_.correction_terms(0)
    theta[layout.spring_size:] = np.random.default_rng(seed).normal(0, 0.3, n_w)
    _check_jacobians(layout, theta, U)


def _check_jacobians(layout, theta, U):
    R = np.diag([1.0, -1, -1])
    _, J = act.parameter_jacobian(layout, theta, U, R)
    for k in range(layout.size):
        h = 1e-6 * max(1.0, abs(theta[k]))
        e = np.zeros(layout.size)
        e[k] = h
        fd = (act.predict(layout, theta + e, U, R) - act.predict(layout, theta - e, U, R)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], fd, rtol=1e-5, atol=1e-6 * np.abs(J).max())
    _, Ju = act.input_jacobian(layout, theta, U, R)
    for j in range(U.shape[1]):
        e = np.zeros(U.shape[1])
        e[j] = 1e-3
        fd = (act.predict(layout, theta, U + e, R) - act.predict(layout, theta, U - e, R)) / 2e-3
        np.testing.assert_allclose(Ju[:, :, j], fd, rtol=1e-5, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(1e-3, 1e4))
def test_the_3x3_solves_match_lapack(seed, stiff):
    """The equilibrium's vectorised adjugate inverse and solve (symmetric positive definite
    3 x 3 systems: the backbone's diagonal plus springs) against numpy.linalg."""
    rng = np.random.default_rng(seed)
    avec = np.hstack([rng.normal(0, 0.3, (3, 2)), np.ones((3, 1))])
    w = stiff * rng.random((50, 3))
    M = act._spd(np.array([1.0, 1.0, 5.0]), w, act._outer_rows(avec))
    np.testing.assert_allclose(M, np.diag([1.0, 1.0, 5.0]) + np.einsum(
        "na,ai,aj->nij", w, avec, avec), rtol=1e-12, atol=1e-14 * np.abs(M).max())
    r = rng.normal(size=(50, 3))
    cond = np.linalg.cond(M).max()
    np.testing.assert_allclose(act._solve3(M, r), np.linalg.solve(M, r[..., None])[..., 0],
                               rtol=0, atol=1e-13 * cond * np.abs(np.linalg.solve(
                                   M, r[..., None])).max())
    np.testing.assert_allclose(act._inv3(M) @ M, np.broadcast_to(np.eye(3), M.shape),
                               atol=1e-13 * cond)


def test_prediction_of_a_point_does_not_depend_on_its_batch():
    layout, theta, U = _layout_theta(3)
    R = np.eye(3)
    whole = act.predict(layout, theta, U, R)
    for i in range(len(U)):
        np.testing.assert_array_equal(act.predict(layout, theta, U[i:i + 1], R)[0], whole[i])


# ---------------------------------------------------------------- the kind, through the CLI
def _tendon_files(d, segments: bool):
    import pandas as pd

    U, Y = _synthetic_tendon_arm(160, 9, np.array([0.0, 0.0, -2.0]))
    frame = pd.DataFrame(np.hstack([U, Y]), columns=[*(f"m{i}" for i in range(1, 7)),
                                                      "x", "y", "z"])
    frame.to_csv(d / "arm.csv", index=False)
    inputs = "\n".join(f"  - {{column: m{i}, name: m{i}, unit: pct, min: -100, max: 100}}"
                       for i in range(1, 7))
    rig = ("rig: {name: tendon-3, segments: [[m1, m2], [m3, m4], [m5, m6]]}\n" if segments
           else "rig: {name: tendon-3}\n")
    (d / "map.yaml").write_text(
        "schema: scp.import-map/1\ninputs:\n" + inputs + "\noutputs:\n"
        "  - {column: x, name: x, unit: mm}\n  - {column: y, name: y, unit: mm}\n"
        "  - {column: z, name: z, unit: mm}\n" + rig)
    run_cli("import-csv", d / "arm.csv", "--map", d / "map.yaml", "-o", d / "ds.parquet",
            check=0)
    return d / "ds.parquet"


@pytest.fixture(scope="module")
def tendon_pcc(tmp_path_factory):
    """A dataset of the synthetic tendon arm whose rig declares its segments, and the pcc
    model identified from it through the CLI."""
    d = tmp_path_factory.mktemp("tendon")
    ds = _tendon_files(d, segments=True)
    out = run_cli("identify", ds, "--kind", "pcc", "-o", d / "pcc.yaml", "--report",
                  d / "fit.png", check=0)
    return d, ds, d / "pcc.yaml", out


def test_identify_pcc_reads_the_rigs_segments_and_solve_inverts_it(tendon_pcc):
    d, ds, model_path, out = tendon_pcc
    assert "segment 3 (m5, m6)" in out.stderr
    model = scp.load_model(model_path)
    assert model.kind == "pcc" and model.affine_part() is None
    med = model.extra["position_error"]["cross_validated"]["median"]
    run_cli("identify", ds, "--kind", "basis", "-o", d / "basis.yaml", check=0)
    basis = scp.load_model(d / "basis.yaml").extra["position_error"]["cross_validated"]
    assert med < basis["median"], (med, basis["median"])
    # a reachable target: the model's own image of a configuration inside the box
    p = np.array([30.0, -20, 10, 40, -60, 5])
    target = model.predict(p)
    sol = scp.solve(model, [target])
    assert sol.residual[0] < 1e-3
    np.testing.assert_allclose(model.predict(sol.pressures[0]), target, atol=1e-3)
    assert np.all(np.isfinite(model.predict_std(sol.pressures)))
    text = run_cli("describe", model_path, check=0)
    assert "pcc" in text.stdout + text.stderr and "rest length" in text.stdout + text.stderr


def test_each_fold_is_fitted_once_from_the_full_fit_and_the_gp_on_pcc_reuses_them(
        tendon_pcc, monkeypatch):
    """Cross-validation refits every fold from the full fit's parameters, and a GP on the
    pcc mean (both its kernels) uses those same fold fits: one full fit and one per fold,
    for each of the pcc kind's two candidates here (the springs alone and the correction:
    test_the_default_correction_is_chosen_by_cv_beside_the_springs_from_few_data)."""
    d, ds, _, _ = tendon_pcc
    real, calls = pcc.fit, []

    def counted(*args, **kwargs):
        calls.append(kwargs.get("warm") is not None)
        return real(*args, **kwargs)

    monkeypatch.setattr(pcc, "fit", counted)
    res = scp.identify(str(ds), kind="gp", options={"gp_mean": "pcc"})
    assert res.model.kind == "gp"
    assert calls.count(False) == 2 and calls.count(True) == 2 * 5, calls


def test_the_gp_takes_the_pcc_mean_where_it_applies_and_is_best(tendon_pcc, tmp_path):
    """Without --gp-mean the GP's mean is the best by CV of every kind that applies: on the
    tendon arm (segments declared) that is pcc, through the CLI and saved as the nested
    mean; on data without segments pcc is skipped, not an error."""
    import yaml

    d, ds, _, _ = tendon_pcc
    run_cli("identify", ds, "--kind", "gp", "-o", tmp_path / "gp.yaml", check=0)
    doc = yaml.safe_load((tmp_path / "gp.yaml").read_text())
    assert doc["kind"] == "gp" and doc["mean"]["kind"] == "pcc"
    plain = _tendon_files(tmp_path, segments=False)
    run_cli("identify", plain, "--kind", "gp", "-o", tmp_path / "gp2.yaml", check=0)
    doc = yaml.safe_load((tmp_path / "gp2.yaml").read_text())
    assert "mean" not in doc and "gain" in doc   # a linear mean, stored inline


def test_the_backbone_ends_at_the_predicted_tip_and_the_report_draws_it(tendon_pcc):
    d, _, model_path, _ = tendon_pcc
    model = scp.load_model(model_path)
    P = np.random.default_rng(2).uniform(-100, 100, (7, 6))
    pts = model.backbone(P, per_segment=5)
    assert pts.shape == (7, 3 * 5 + 2, 3)
    np.testing.assert_allclose(pts[:, -1], model.predict(P), atol=1e-9)
    # consecutive points of one arc are never farther apart than its length / 5
    rest = [g["rest_length"] for g in model.parameters()["segments"]]
    steps = np.linalg.norm(np.diff(pts[:, 1:-1], axis=1), axis=2)
    assert np.all(steps < 2 * max(rest) / 5)
    png = (d / "fit.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_pcc_model_file_round_trips(tendon_pcc, tmp_path):
    _, _, model_path, _ = tendon_pcc
    model = scp.load_model(model_path)
    model.save(tmp_path / "again.yaml")
    again = scp.load_model(tmp_path / "again.yaml")
    P = np.random.default_rng(0).uniform(-100, 100, (50, 6))
    np.testing.assert_array_equal(again.predict(P), model.predict(P))
    np.testing.assert_array_equal(again.jacobian(P), model.jacobian(P))
    np.testing.assert_allclose(again.predict_std(P), model.predict_std(P))


def test_the_stiffness_law_is_a_kind_option_recorded_in_the_file(tendon_pcc, tmp_path):
    import yaml

    d, ds, model_path, _ = tendon_pcc
    assert yaml.safe_load(model_path.read_text())["pcc"]["stiffness"] == "sum"   # default
    run_cli("identify", ds, "--kind", "pcc", "--stiffness", "exp", "-o", tmp_path / "e.yaml",
            check=0)
    doc = yaml.safe_load((tmp_path / "e.yaml").read_text())
    assert doc["pcc"]["stiffness"] == "exp"
    model = scp.load_model(tmp_path / "e.yaml")
    P = np.random.default_rng(1).uniform(-100, 100, (20, 6))
    # the file's parameters mean the law it names: read under the other law they differ
    del doc["pcc"]["stiffness"]            # a file from before the option: the "sum" law
    (tmp_path / "old.yaml").write_text(yaml.safe_dump(doc))
    old = scp.load_model(tmp_path / "old.yaml")
    assert old.structure.stiffness == "sum"
    assert np.abs(old.predict(P) - model.predict(P)).max() > 1e-3
    np.testing.assert_array_equal(
        model.predict(P), act.predict(act.SpringLayout(model.structure), model.theta, P,
                                      model.base_R))
    bad = run_cli("identify", ds, "--kind", "pcc", "--stiffness", "cubic", "-o",
                  tmp_path / "x.yaml")
    assert bad.returncode == 2 and "cubic" in bad.stderr and not (tmp_path / "x.yaml").exists()


@pytest.fixture(scope="module")
def corrected_pcc(tendon_pcc):
    """The pcc model with a configuration-space correction of 4 knots, through the CLI,
    beside the fixture's default one (the same data)."""
    d, ds, _, _ = tendon_pcc
    out = run_cli("identify", ds, "--kind", "pcc", "--correction", "2", "--correction-knots",
                  "4", "-o", d / "corrected.yaml", check=0)
    return d / "corrected.yaml", out


@pytest.fixture(scope="module")
def plain_pcc(tendon_pcc):
    """The spring model alone (``--correction 0 --correction-knots 0``) of the same data."""
    d, ds, _, _ = tendon_pcc
    run_cli("identify", ds, "--kind", "pcc", "--correction", "0", "--correction-knots", "0",
            "-o", d / "plain.yaml", check=0)
    return d / "plain.yaml"


def test_the_configuration_correction_is_an_option_recorded_in_the_file(tendon_pcc,
                                                                       corrected_pcc,
                                                                       plain_pcc, tmp_path):
    import yaml

    _, _, default_path, default_out = tendon_pcc
    path, out = corrected_pcc
    plain = yaml.safe_load(plain_pcc.read_text())["pcc"]
    assert plain["correction"] == 0 and plain["correction_knots"] == 0
    # the default: the 160 configurations' 480 coordinates are under twice the corrected
    # arm's 398 parameters, so the springs alone were cross-validated beside it, and the
    # CV chose the correction of degree 2 with 9 knots
    rows = [line for line in default_out.stderr.splitlines() if "│ pcc" in line]
    assert len(rows) == 2 and sum("correction (degree 2, 9 knots)" in r for r in rows) == 1
    default = yaml.safe_load(default_path.read_text())["pcc"]
    assert (default["correction"], default["correction_knots"]) == pcc.DEFAULT_CORRECTION
    doc = yaml.safe_load(path.read_text())
    assert doc["pcc"]["correction"] == 2 and doc["pcc"]["correction_knots"] == 4
    model = scp.load_model(path)
    st_ = model.structure
    assert (st_.correction, st_.correction_knots) == (2, 4)
    assert model.theta.size > model.arm.spring_size
    assert np.any(model.theta[model.arm.spring_size:] != 0)
    model.save(tmp_path / "again.yaml")
    again = scp.load_model(tmp_path / "again.yaml")
    P = np.random.default_rng(3).uniform(-100, 100, (30, 6))
    np.testing.assert_array_equal(again.predict(P), model.predict(P))
    np.testing.assert_array_equal(again.jacobian(P), model.jacobian(P))
    # the solver inverts it (the input Jacobian includes the correction's dW phi / dg)
    target = model.predict(np.array([30.0, -20, 10, 40, -60, 5]))
    sol = scp.solve(model, [target])
    assert sol.residual[0] < 1e-3
    shown = run_cli("describe", path, check=0)
    text = shown.stdout + shown.stderr
    assert "configuration correction of degree 2" in text, text
    assert "configuration correction of degree 2, 4 knots" in out.stderr
    # read without its correction fields (a file from before them), the parameters do not fit
    del doc["pcc"]["correction"], doc["pcc"]["correction_knots"]
    (tmp_path / "old.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError, match="pcc.parameters"):
        scp.load_model(tmp_path / "old.yaml")


@pytest.mark.parametrize("which", ["default", "4 knots"])
def test_the_correction_cuts_the_error_on_an_arm_outside_the_spring_family(
        tendon_pcc, corrected_pcc, plain_pcc, which):
    """The synthetic tendon arm (saturating spools, routed tendons, a sag): the correction
    (the default, and one of 4 knots) lowers the fit's residual, its CV median, and the
    error at configurations it never saw."""
    path = tendon_pcc[2] if which == "default" else corrected_pcc[0]
    plain, corrected = scp.load_model(plain_pcc), scp.load_model(path)
    U, Y = _synthetic_tendon_arm(400, 21, np.array([0.0, 0.0, -2.0]))

    def held_out(m):
        return float(np.sqrt(np.mean(np.sum((m.predict(U) - Y) ** 2, axis=1))))

    def error(m, which):
        return m.extra["position_error"][which]["median"]

    assert error(corrected, "fit") < 0.8 * error(plain, "fit")
    assert error(corrected, "cross_validated") < error(plain, "cross_validated")
    assert held_out(corrected) < 0.8 * held_out(plain), (held_out(corrected), held_out(plain))


@pytest.mark.parametrize("flag, value", [
    ("--correction", "5"), ("--correction", "two"), ("--correction", "-1"),
    ("--correction-knots", "31"), ("--correction-knots", "1.5"),
])
def test_a_bad_correction_is_one_line_exit_2(tendon_pcc, tmp_path, flag, value):
    _, ds, _, _ = tendon_pcc
    out = run_cli("identify", ds, "--kind", "pcc", flag, value, "-o", tmp_path / "m.yaml")
    assert out.returncode == 2, out.stderr
    assert f"'{flag}': '{value}' is not a whole number from 0 to" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert not (tmp_path / "m.yaml").exists()
    with pytest.raises(InputError, match=f"'{value}' is not a whole number"):
        scp.identify(str(ds), kind="pcc", options={flag[2:].replace("-", "_"): value})


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.update(segments=[["m1", "m2"], ["m3"]]), "'m4'"),
    (lambda s: s.update(parameters=s["parameters"][:-1]), "pcc.parameters"),
    (lambda s: s.update(base_rotation=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "rotation"),
    (lambda s: s.update(slack_width=-1), "pcc.slack_width"),
    (lambda s: s.update(stiffness="cubic"), "pcc.stiffness"),
    (lambda s: s.update(correction=5), "pcc.correction"),
    (lambda s: s.update(correction="2"), "pcc.correction"),
    (lambda s: s.update(correction_knots=True), "pcc.correction_knots"),
    (lambda s: s.update(correction=1), "pcc.parameters"),     # its W is not in the vector
    (lambda s: s.update(one_sided=[True]), "pcc.one_sided"),
    (lambda s: s.update(extra_field=1), "pcc.extra_field"),
])
def test_a_malformed_pcc_section_is_one_line_exit_2(tendon_pcc, tmp_path, edit, message):
    import yaml

    _, _, model_path, _ = tendon_pcc
    doc = yaml.safe_load(model_path.read_text())
    edit(doc["pcc"])
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError, match=message):
        scp.load_model(bad)
    out = run_cli("solve", "--model", bad, "--target", "0,0,0")
    assert out.returncode == 2 and message.strip("'") in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_pcc_without_segments_is_refused_and_auto_leaves_it_out(tmp_path):
    ds = _tendon_files(tmp_path, segments=False)
    out = run_cli("identify", ds, "--kind", "pcc", "-o", tmp_path / "m.yaml")
    assert out.returncode == 2 and "--segments" in out.stderr
    assert not (tmp_path / "m.yaml").exists()
    bad = run_cli("identify", ds, "--kind", "pcc", "--segments", "m1,m2;m3,m4;m5,m9",
                  "-o", tmp_path / "m.yaml")
    assert bad.returncode == 2 and "'m9'" in bad.stderr
    auto = run_cli("identify", ds, "--kind", "auto", "--json", "-o", tmp_path / "a.yaml",
                   check=0)
    model = scp.load_model(tmp_path / "a.yaml")
    assert model.kind != "pcc"
    left = model.extra["identification"]["selection"].get("left_out", {})
    assert "pcc" in str(left), auto.stdout[:300]


def test_pcc_is_left_out_of_a_coarse_grid(sim_demo, tmp_path):
    """The demo plan's grid has three levels per input: the rig declares the segments, but
    pcc is not applicable (its actuator curves are free between the levels)."""
    out = run_cli("identify", sim_demo.dataset, "--kind", "pcc", "-o", tmp_path / "m.yaml")
    assert out.returncode == 2 and "takes 3 distinct values" in out.stderr
    assert not (tmp_path / "m.yaml").exists()


def test_pcc_kind_is_registered():
    assert "pcc" in scp.models.kinds()


def test_the_default_correction_is_chosen_by_cv_beside_the_springs_from_few_data():
    """auto: the correction (398 parameters on the 3-segment tendon arm) alone from 266
    configurations (798 coordinates) on, and both it and the spring model alone from fewer
    (the CV chooses); given values are kept whatever the data's size, bad ones refused."""
    seg, lo, hi = ((0, 1), (2, 3), (4, 5)), np.full(6, -100.0), np.full(6, 100.0)
    size = act.SpringLayout(pcc.structure_for(seg, lo, hi, 1.0,
                                              correction=pcc.DEFAULT_CORRECTION)).size
    n = -(-2 * size // 3)
    both = [(0, 0), pcc.DEFAULT_CORRECTION]
    assert pcc.corrections_for(seg, lo, hi, "sum", n) == [pcc.DEFAULT_CORRECTION]
    assert pcc.corrections_for(seg, lo, hi, "sum", n - 1) == both
    assert pcc.corrections_for(seg, lo, hi, "sum", n - 1, "auto", None) == both
    assert pcc.corrections_for(seg, lo, hi, "sum", 20, 2, 4) == [(2, 4)]
    assert pcc.corrections_for(seg, lo, hi, "sum", 10_000, "0", "0") == [(0, 0)]
    with pytest.raises(InputError, match="correction_knots"):
        pcc.corrections_for(seg, lo, hi, "sum", 10_000, 1, "many")
