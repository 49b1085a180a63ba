"""`scp describe`: kind-specific contents, provenance checked by hash, content sniffing."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ASL = ROOT / "datasets" / "asl-trunk" / "dataset.parquet"


def scp(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "scp.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd)


@pytest.fixture(scope="module")
def arts(tmp_path_factory):
    d = tmp_path_factory.mktemp("describe")
    rig = d / "rig.yaml"
    shutil.copy(ROOT / "configs" / "rigs" / "sim.yaml", rig)
    r = scp("calibrate", "--rig", rig, "--duration", "1", "-o", d / "cal.yaml")
    assert r.returncode == 0, r.stderr
    ds = d / "asl.parquet"
    shutil.copy(ASL, ds)
    r = scp("identify", ds, "-o", d / "model.yaml")
    assert r.returncode == 0, r.stderr
    return d


def describe(path):
    r = scp("describe", path, "--json")
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    return json.loads(r.stdout)


def test_model_shows_kind_bounds_metrics_and_cv(arts):
    info = describe(arts / "model.yaml")
    c = info["contents"]
    assert info["kind"] == "model" and c["kind"] == "affine"
    assert all({"name", "unit", "min", "max"} <= set(i) for i in c["inputs"])
    out = c["outputs"][0]["name"]
    m = c["metrics"][out]
    assert 0 < m["fit_percent"] <= 100 and m["cv_rmse"] >= m["rmse"] > 0
    r = scp("describe", arts / "model.yaml")
    assert "fit %" in r.stdout and "CV RMSE" in r.stdout and "model kind affine" in r.stdout


def test_calibration_shows_noise_and_drift_per_sensor(arts):
    c = describe(arts / "cal.yaml")["contents"]
    assert set(c["sensors"]) == {"tip1", "tip2"}
    for s in c["sensors"].values():
        assert 0.1 < s["noise_mm"] < 0.4  # the sim tracker's 0.2 mm
        assert s["drift_mm_per_s"] is not None


def test_dataset_shows_configurations_trials_and_coverage(arts):
    c = describe(arts / "asl.parquet")["contents"]
    assert c["configurations"] > 10
    assert c["coverage"] and all(v["data_max"] >= v["data_min"] for v in c["coverage"])


def test_provenance_is_checked_ok_changed_missing(arts, tmp_path):
    info = describe(arts / "cal.yaml")
    assert [s["status"] for s in info["provenance"]] == ["ok"]
    # a relative recorded path is found beside the artefact from another folder
    assert scp("describe", arts / "model.yaml", "--check", cwd=tmp_path).returncode == 0
    rig = arts / "rig.yaml"
    text = rig.read_text()
    try:
        rig.write_text(text.replace("noise_mm: 0.2 ", "noise_mm: 0.3 "))
        info = describe(arts / "cal.yaml")
        assert info["provenance"][0]["status"] == "changed"
        r = scp("describe", arts / "cal.yaml", "--check")
        assert r.returncode == 2 and "changed" in r.stderr
        rig.unlink()
        assert describe(arts / "cal.yaml")["provenance"][0]["status"] == "missing"
    finally:
        rig.write_text(text)


@pytest.mark.parametrize("cmd", [
    ["solve", "--model", "{pq}", "--target", "1,2,3"],
    ["validate", "--model", "{pq}", "--dataset", "{pq}", "-o", "{tmp}/v.parquet"],
])
def test_parquet_where_yaml_is_expected_names_the_kind(tmp_path, cmd):
    pq = tmp_path / "model.yaml"
    shutil.copy(ASL, pq)  # Parquet under a YAML name
    r = scp(*[a.format(pq=pq, tmp=tmp_path) for a in cmd])
    assert r.returncode == 2
    assert "is a Parquet file" in r.stderr and "scp.model/1" in r.stderr
    assert "codec" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_yaml_where_parquet_is_expected_names_the_kind(tmp_path):
    fake = tmp_path / "data.parquet"
    shutil.copy(ROOT / "configs" / "models" / "example-affine.yaml", fake)
    r = scp("identify", fake, "-o", tmp_path / "m.yaml")
    assert r.returncode == 2 and "not Parquet" in r.stderr and "scp.dataset/1" in r.stderr
    # describe goes by content, not by the name
    info = describe(fake)
    assert info["format"] == "yaml" and info["kind"] == "model"
