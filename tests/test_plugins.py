"""Plug-ins by entry point (docs/plugins.md): the page's model kind and rig kind, installed as
an in-test distribution (a dist-info with entry_points.txt on sys.path), work through the
public path with nothing else touched: identify (alone, in auto, as a GP's mean), solve,
validate, reach and describe for the model kind; calibrate, sweep, identify and validate
on the rig kind."""

from __future__ import annotations

import json
import re
import sys

import numpy as np
import pytest
import yaml

from scp import models
from scp.model import load_model
from tests.conftest import ROOT, SIM_YAML, SMALL_PLAN, run_cli
from tests.test_identify import make_dataset

PAGE = ROOT / "docs" / "plugins.md"


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", PAGE.read_text(), flags=re.S)


def _entry_points() -> str:
    """The page's ``[project.entry-points."G"]`` tables as an entry_points.txt."""
    out = []
    for block in _blocks("toml"):
        block = re.sub(r'\[project\.entry-points\."([^"]+)"\]', r"[\1]", block)
        out.append(block.replace('"', ""))
    return "\n".join(out)


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    """The page's two plug-ins as an installed distribution, for this test only."""
    site = tmp_path / "site"
    site.mkdir()
    poly2, bench = _blocks("python")
    (site / "scp_poly2.py").write_text(poly2)
    (site / "scp_bench.py").write_text(bench)
    info = site / "scp_lab_plugins-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: scp-lab-plugins\n"
                                   "Version: 0.1\n")
    (info / "entry_points.txt").write_text(_entry_points())
    monkeypatch.syspath_prepend(str(site))
    import scp.rig.config as rig_config

    models.refresh()
    monkeypatch.setattr(rig_config, "_plugins", None)
    # scp identify builds its --kind choices and kind options when its module is imported
    # (a process that has the plug-in installed imports it with them): import it afresh
    monkeypatch.delitem(sys.modules, "scp.commands.identify", raising=False)
    yield site
    models.refresh()
    sys.modules.pop("scp.commands.identify", None)


def _smooth(P: np.ndarray) -> np.ndarray:
    u = P / 500.0
    return np.stack([40 * u[:, 0] + 25 * u[:, 1] ** 2, 30 * u[:, 1] * u[:, 2] - 10 * u[:, 0],
                     20 * u[:, 2] ** 2 + 5 * u[:, 0] * u[:, 1]], axis=1)


def test_the_kinds_are_registered_and_built_ins_load_no_plugin(plugins):
    assert models.kinds() == ["affine", "basis", "pcc", "gp", "poly2"]
    from scp.rig.config import rig_kinds

    assert rig_kinds() == ["sim", "udp", "bench"]


def test_a_plugin_model_kind_identifies_alone_in_auto_and_as_a_gp_mean(plugins, tmp_path):
    rng = np.random.default_rng(1)
    P = rng.uniform(0, 500, (80, 3))
    ds = make_dataset(tmp_path / "ds.parquet", P, _smooth(P) + rng.normal(0, 0.05, (80, 3)))
    r = run_cli("identify", ds, "--kind", "poly2", "--ridge", "1e-6", "-o", tmp_path / "p.yaml")
    assert r.returncode == 0, r.stderr
    assert "full quadratic in the pressures: 80 configurations" in r.stderr
    m = load_model(tmp_path / "p.yaml")
    assert m.kind == "poly2" and not m.is_affine
    np.testing.assert_allclose(m.predict(P[:5]), _smooth(P[:5]), atol=0.1)
    doc = yaml.safe_load((tmp_path / "p.yaml").read_text())
    assert doc["identification"]["method"].startswith("ridge least squares")
    assert doc["metrics"]["x"]["cv_rmse"] < 0.2 and "gain_stderr" not in doc["metrics"]["x"]
    # auto: on the same folds as every other kind, in the table, chosen when best
    r = run_cli("identify", ds, "--kind", "auto", "-o", tmp_path / "a.yaml")
    assert r.returncode == 0, r.stderr
    sel = yaml.safe_load((tmp_path / "a.yaml").read_text())["identification"]["selection"]
    kinds = [c["kind"] for c in sel["candidates"]]
    assert kinds[:3] == ["affine", "basis", "poly2"] and "full quadratic, ridge" in r.stderr
    # the GP on its residuals: a nested mean section, loaded and solved
    r = run_cli("identify", ds, "--kind", "gp", "--gp-mean", "poly2", "-o", tmp_path / "g.yaml")
    assert r.returncode == 0, r.stderr
    gdoc = yaml.safe_load((tmp_path / "g.yaml").read_text())
    assert gdoc["kind"] == "gp" and gdoc["mean"]["kind"] == "poly2" and "gain" not in gdoc
    g = load_model(tmp_path / "g.yaml")
    assert g.label == "GP on the residuals of full quadratic in the pressures"
    target = g.predict(np.array([200.0, 300.0, 100.0]))
    r = run_cli("solve", "--model", tmp_path / "g.yaml", "--target",
                ",".join(f"{v:.6f}" for v in target), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["residual_mm"] < 1e-3


def test_options_of_a_plugin_kind_belong_to_it_and_it_says_when_it_does_not_apply(
        plugins, tmp_path):
    rng = np.random.default_rng(2)
    P = rng.uniform(0, 500, (15, 3))
    ds = make_dataset(tmp_path / "ds.parquet", P, _smooth(P))
    r = run_cli("identify", ds, "--kind", "affine", "--ridge", "1", "-o", tmp_path / "m.yaml")
    assert r.returncode == 2
    assert "option '--ridge' is an option of kind poly2; --kind affine" in r.stderr
    r = run_cli("identify", ds, "--kind", "poly2", "-o", tmp_path / "m.yaml")
    assert r.returncode == 2 and not (tmp_path / "m.yaml").exists()
    assert r.stderr.strip().splitlines() == [
        "scp: error: --kind poly2: needs at least 20 configurations for 10 coefficients, the "
        "data have 15"]
    r = run_cli("identify", ds, "--kind", "auto", "-o", tmp_path / "m.yaml")
    assert r.returncode == 0, r.stderr
    sel = yaml.safe_load((tmp_path / "m.yaml").read_text())["identification"]["selection"]
    assert "poly2" not in [c["kind"] for c in sel["candidates"]]
    assert sel["left_out"]["poly2"].startswith("needs at least 20 configurations")
    r = run_cli("identify", ds, "--kind", "poly2", "--ridge", "-1", "-o", tmp_path / "m.yaml")
    assert r.returncode == 2 and "option '--ridge': must be 0 or more" in r.stderr


def test_a_plugin_model_solves_validates_reaches_and_is_described_on_the_simulator(
        plugins, sim_demo, tmp_path):
    model = tmp_path / "poly2.yaml"
    r = run_cli("identify", sim_demo.dataset, "--kind", "poly2", "-o", model)
    assert r.returncode == 0, r.stderr
    r = run_cli("describe", model)
    assert r.returncode == 0
    shown = r.stderr + r.stdout
    assert "model kind poly2, 28 coefficients per output" in shown
    assert "u = p / scale, scale [500.0, 500.0, 500.0, 500.0, 500.0, 500.0]" in shown
    r = run_cli("solve", "--model", model, "--target", "120,-30,55", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["reachable"] is True
    r = run_cli("validate", "--rig", SIM_YAML, "--calibration", sim_demo.calibration,
                "--model", model, "--random", 3, "--seed", 1, "--no-plot",
                "-o", tmp_path / "v.parquet", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["targets"] == 3
    r = run_cli("reach", "--rig", SIM_YAML, "--calibration", sim_demo.calibration,
                "--model", model, "--random", 1, "--seed", 1, "--tol", 2.0, "--no-plot",
                "-o", tmp_path / "r.parquet", "--json")
    assert r.returncode == 0, r.stderr


def test_a_plugin_rig_kind_calibrates_sweeps_and_validates(plugins, tmp_path):
    rig = tmp_path / "bench.yaml"
    rig.write_text(_blocks("yaml")[0])
    cal, ds, model = tmp_path / "cal.yaml", tmp_path / "ds.parquet", tmp_path / "m.yaml"
    r = run_cli("calibrate", "--rig", rig, "--duration", 1, "-o", cal)
    assert r.returncode == 0, r.stderr
    r = run_cli("calibrate", "--rig", rig, "--seed", 3, "-o", tmp_path / "c2.yaml")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"scp: error: --seed applies to a simulated rig only; {rig} is kind 'bench'"]
    plan = tmp_path / "plan.yaml"
    plan.write_text(SMALL_PLAN.read_text().replace("p1, p2, p3], levels: [0, 300]",
                                                   "p1, p2, p3], levels: [0, 250]")
                    .replace("[100, 0, 0, 150, 0, 0]", "[100, 0, 150]")
                    .replace("[200, 0, 0, 300, 0, 150]", "[200, 50, 0]")
                    .replace("[0, 0, 0, 0, 250, 250]", "[0, 250, 250]"))
    r = run_cli("sweep", "--rig", rig, "--calibration", cal, "--plan", plan, "-o", ds)
    assert r.returncode == 0, r.stderr
    r = run_cli("identify", ds, "-o", model)
    assert r.returncode == 0, r.stderr
    m = load_model(model)
    n = 3
    angles = 2 * np.pi * np.arange(n) / n
    K = 0.2 * np.stack([np.cos(angles), np.sin(angles), -0.2 * np.ones(n)])
    np.testing.assert_allclose(m.gain, K, atol=0.01)   # the bench's own map, recovered
    r = run_cli("validate", "--rig", rig, "--calibration", cal, "--model", model,
                "--random", 3, "--no-plot", "-o", tmp_path / "v.parquet", "--json")
    assert r.returncode == 0, r.stderr
    error = json.loads(r.stdout)["error"]["3d"]
    assert error["rms"] < 1.0 and error["median"] <= error["rms"]
