"""The whole pipeline through the CLI on the simulated rig, and validate's refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from scp.artefacts import read_parquet, read_parquet_meta, read_yaml, sha256_file
from tests.conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "configs" / "rigs" / "sim.yaml"
PLAN = ROOT / "configs" / "sweeps" / "small.yaml"


def scp(*args, check=True):
    return run_cli(*args, check=0 if check else None)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    d = tmp_path_factory.mktemp("pipeline")
    scp("calibrate", "--rig", RIG, "--seed", 3, "-o", d / "calibration.yaml")
    scp("sweep", "--rig", RIG, "--calibration", d / "calibration.yaml", "--plan", PLAN,
        "--seed", 3, "-o", d / "dataset.parquet")
    scp("identify", d / "dataset.parquet", "-o", d / "model.yaml")
    scp("solve", "--model", d / "model.yaml", "--target", "20,-10,0", "-o", d / "solution.yaml")
    r = scp("validate", "--rig", RIG, "--calibration", d / "calibration.yaml", "--model",
            d / "model.yaml", "--random", 12, "--seed", 3, "-o", d / "validation.parquet",
            "--json")
    return d, json.loads(r.stdout)


def made_from(path: Path) -> dict:
    if path.suffix == ".parquet":
        return read_parquet_meta(path)["made_from"]
    return yaml.safe_load(path.read_text())["made_from"]


def test_artefacts_chain_by_hash(pipeline):
    d, _ = pipeline
    chain = {
        "calibration.yaml": {"rig": RIG},
        "dataset.parquet": {"rig": RIG, "calibration": d / "calibration.yaml", "plan": PLAN},
        "model.yaml": {"dataset": d / "dataset.parquet"},
        "solution.yaml": {"model": d / "model.yaml"},
        "validation.parquet": {"rig": RIG, "calibration": d / "calibration.yaml",
                               "model": d / "model.yaml"},
        "validation.yaml": {"rig": RIG, "calibration": d / "calibration.yaml",
                            "model": d / "model.yaml"},
    }
    for name, inputs in chain.items():
        rec = made_from(d / name)
        for role, src in inputs.items():
            assert rec[role]["sha256"] == sha256_file(src), (name, role)


def test_validation_errors_are_finite_and_smaller_than_the_workspace(pipeline):
    d, summary = pipeline
    frame, _ = read_parquet(d / "validation.parquet", "validation")
    assert len(frame) == 12
    assert frame["settled"].all()
    err = frame["error_3d_mm"].to_numpy()
    assert np.all(np.isfinite(err))
    targets = frame[["target_x_mm", "target_y_mm", "target_z_mm"]].to_numpy()
    measured = frame[["measured_x_mm", "measured_y_mm", "measured_z_mm"]].to_numpy()
    span = np.linalg.norm(np.ptp(np.vstack([targets, measured]), axis=0))
    assert err.max() < span
    # measurement error (tracker) is small beside the model error, and both are recorded
    assert summary["measurement_error"]["3d"]["rms"] < 3.0
    np.testing.assert_allclose(summary["error"]["3d"]["max"], err.max(), rtol=1e-9)
    doc = read_yaml(d / "validation.yaml", "validation-summary")
    assert doc["summary"]["targets"] == 12
    png = d / "validation.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_model_only_validation_against_a_dataset(pipeline):
    d, _ = pipeline
    out = d / "model_only.parquet"
    r = scp("validate", "--model", d / "model.yaml", "--dataset", d / "dataset.parquet", "-o",
            out, "--json")
    s = json.loads(r.stdout)
    assert s["kind"] == "model-only" and s["error"]["3d"]["rms"] > 0
    frame, _ = read_parquet(out, "validation")
    assert "error_3d_mm" in frame.columns and len(frame) == s["targets"]


def test_refuses_a_model_whose_inputs_do_not_match_the_rig(pipeline, tmp_path):
    d, _ = pipeline
    doc = yaml.safe_load((d / "model.yaml").read_text())
    doc["inputs"] = doc["inputs"][:5]
    doc["gain"] = [row[:5] for row in doc["gain"]]
    for key in ("uncertainty", "data_region"):  # sized for six inputs: refused on their own
        doc.pop(key, None)
    bad = tmp_path / "model5.yaml"
    bad.write_text(yaml.safe_dump(doc))
    out = tmp_path / "v.parquet"
    r = scp("validate", "--rig", RIG, "--calibration", d / "calibration.yaml", "--model", bad,
            "--random", 3, "-o", out, check=False)
    assert r.returncode == 2 and "do not match the rig's actuators" in r.stderr
    assert not out.exists()


def test_refuses_targets_in_the_wrong_units_or_dimension(pipeline, tmp_path):
    d, _ = pipeline
    out = tmp_path / "v.parquet"
    wrong_unit = tmp_path / "t.csv"
    wrong_unit.write_text("x_cm,y_cm,z_cm\n1,2,3\n")
    r = scp("validate", "--rig", RIG, "--calibration", d / "calibration.yaml", "--model",
            d / "model.yaml", "--targets", wrong_unit, "-o", out, check=False)
    assert r.returncode == 2 and "wrong unit" in r.stderr
    wrong_dim = tmp_path / "t.yaml"
    wrong_dim.write_text("targets: [[1, 2]]\n")
    r = scp("validate", "--rig", RIG, "--calibration", d / "calibration.yaml", "--model",
            d / "model.yaml", "--targets", wrong_dim, "-o", out, check=False)
    assert r.returncode == 2 and "expected 3" in r.stderr
    assert not out.exists()


def test_refuses_a_calibration_from_another_rig(pipeline, tmp_path):
    d, _ = pipeline
    doc = yaml.safe_load(RIG.read_text())
    doc["name"] = "another-rig"
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(doc))
    out = tmp_path / "v.parquet"
    r = scp("validate", "--rig", other, "--calibration", d / "calibration.yaml", "--model",
            d / "model.yaml", "--random", 3, "-o", out, check=False)
    assert r.returncode == 2 and "another rig" in r.stderr
    assert not out.exists()


def test_grid_targets_over_a_plane(pipeline, tmp_path):
    d, _ = pipeline
    out = tmp_path / "grid.parquet"
    r = scp("validate", "--rig", RIG, "--calibration", d / "calibration.yaml", "--model",
            d / "model.yaml", "--grid", "xy", "--grid-size", 3, "--seed", 1, "-o", out, "--json",
            "--no-plot")
    s = json.loads(r.stdout)
    frame, _ = read_parquet(out, "validation")
    assert len(frame) + s["grid_dropped_unreachable"] == 9
    assert np.ptp(frame["target_z_mm"]) == 0  # one plane
    assert not out.with_suffix(".png").exists()
