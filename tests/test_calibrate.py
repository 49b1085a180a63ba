"""``scp calibrate`` and the calibration artefact (paper section 2.2)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from scp.artefacts import read_yaml, sha256_file
from scp.calibration import Calibration, calibrate_rig
from scp.errors import InputError, RigFault
from scp.rig.config import load_rig_config, open_rig
from tests.conftest import run_cli as scp

ROOT = Path(__file__).resolve().parents[1]
SIM_YAML = ROOT / "configs" / "rigs" / "sim.yaml"




def rig_yaml(tmp_path: Path, name: str = "rig.yaml", rig_name: str | None = None,
             **tracker) -> Path:
    doc = yaml.safe_load(SIM_YAML.read_text())
    doc["sim"]["tracker"].update(tracker)
    if rig_name:
        doc["name"] = rig_name
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# ---------------------------------------------------------------- the pure function
def test_calibrate_rig_records_mean_std_drift_and_count():
    with open_rig(SIM_YAML) as rig:
        rig.command([300, 0, 0, 0, 200, 0])  # calibration vents first
        rig.read(1.0)
        calls = []
        body = calibrate_rig(rig, duration_s=5.0, progress=lambda d, t: calls.append((d, t)))
        truth = rig.inner.equilibrium(np.zeros(6))
    assert body["rig"] == load_rig_config(SIM_YAML).identity
    assert body["duration_s"] == 5.0 and body["rate_hz"] == pytest.approx(100.0)
    assert calls[0] == (0.0, 5.0) and calls[-1][0] == pytest.approx(5.0)
    assert all(b[0] >= a[0] for a, b in zip(calls, calls[1:], strict=False))
    for s, name in enumerate(["tip1", "tip2"]):
        entry = body["sensors"][name]
        assert entry["samples"] == 500
        np.testing.assert_allclose(entry["mean"][:3], truth[s, :3], atol=1.0)
        np.testing.assert_allclose(entry["std"][:3], 0.2, rtol=0.2)
        np.testing.assert_allclose(entry["std"][3:], 0.05, rtol=0.2)
        assert max(abs(v) for v in entry["drift_per_s"][:3]) < 0.05


@pytest.mark.parametrize("tracker, message", [
    ({"noise_mm": 3.0}, "noise std"),
    ({"noise_deg": 2.0}, "noise std"),
    ({"drift_rate_mm_per_s": 0.5}, "drifts"),
    ({"drift_rate_deg_per_s": 0.3}, "drifts"),
    ({"silent": True}, "silent"),
    ({"noise_mm": 0.0, "noise_deg": 0.0, "drift_mm_per_sqrt_s": 0.0,
      "drift_deg_per_sqrt_s": 0.0}, "frozen"),
])
def test_calibrate_rig_refuses_implausible_trackers(tracker, message):
    with open_rig(SIM_YAML, tracker=tracker) as rig:
        with pytest.raises(RigFault, match=message) as err:
            calibrate_rig(rig, duration_s=2.0)
    assert str(err.value).startswith("calibration refused")


def test_short_calibration_does_not_mistake_noise_for_drift():
    for seed in range(5):
        with open_rig(SIM_YAML, seed=seed) as rig:
            body = calibrate_rig(rig, duration_s=0.5, settle_s=0.5)
        assert body["sensors"]["tip2"]["samples"] == 50


# ---------------------------------------------------------------- the artefact
def test_calibration_zero_and_identity_check(tmp_path):
    out = tmp_path / "cal.yaml"
    r = scp("calibrate", "--rig", str(SIM_YAML), "-o", str(out), "--duration", "1",
            cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    cal = Calibration.load(out)
    assert cal.sensors == ["tip1", "tip2"] and cal.mean.shape == (2, 6)
    cal.check_rig(load_rig_config(SIM_YAML))
    with open_rig(SIM_YAML) as rig:
        cal.check_rig(rig)
        pose = rig.read(1.0).pose
    z = cal.zero(pose)
    assert z.shape == pose.shape
    assert np.abs(z.mean(axis=0)).max() < 0.3
    # angle differences are wrapped: a reading of +179 against a reference of -179 is -2
    probe = cal.mean.copy()
    probe[1, 5] = cal.mean[1, 5] + 358.0
    np.testing.assert_allclose(cal.zero(probe)[1, 5], -2.0, atol=1e-9)
    one = cal.zero(pose[:, 1], sensor="tip2")
    np.testing.assert_allclose(one, z[:, 1])
    other = rig_yaml(tmp_path, "other.yaml", rig_name="another-arm")
    with pytest.raises(InputError) as err:
        cal.check_rig(load_rig_config(other))
    assert str(out) in str(err.value) and "another-arm" in str(err.value)
    with pytest.raises(InputError):
        cal.zero(np.zeros((5, 3, 6)))


def test_calibration_load_reports_bad_files(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("schema: scp.calibration/1\nrig: {name: x}\nsensors: {tip1: {mean: [1, 2]}}\n")
    with pytest.raises(InputError, match="sensors.tip1.mean"):
        Calibration.load(bad)
    model = tmp_path / "model.yaml"
    model.write_text("schema: scp.model/1\n")
    with pytest.raises(InputError, match="expected 'scp.calibration/1'"):
        Calibration.load(model)


# ---------------------------------------------------------------- the command line
def test_cli_good_calibration_writes_the_artefact(tmp_path):
    out = tmp_path / "calibration.yaml"
    r = scp("calibrate", "--rig", str(SIM_YAML), "-o", str(out), "--seed", "5", "--json",
            cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    doc = read_yaml(out, "calibration")
    assert doc["schema"] == "scp.calibration/1"
    assert doc["made_from"]["rig"]["sha256"] == sha256_file(SIM_YAML)
    assert doc["rig"]["name"] == "sim-default"
    assert doc["duration_s"] == 5.0 and doc["rate_hz"] == pytest.approx(100.0)
    assert doc["sensors"]["tip2"]["samples"] == 500
    assert len(doc["sensors"]["tip1"]["std"]) == 6
    out_json = json.loads(r.stdout)
    assert out_json["calibration"] == str(out)
    assert out_json["sensors"]["tip2"]["mean"] == doc["sensors"]["tip2"]["mean"]
    assert r.stderr == ""  # --json: nothing but the JSON (issue 16)
    r = scp("calibrate", "--rig", str(SIM_YAML), "-o", str(tmp_path / "table.yaml"),
            "--duration", "1", cwd=tmp_path)
    assert "tip2 std" in r.stderr and "wrote" in r.stderr  # the summary table, on stderr
    assert leftovers(tmp_path) == []
    # same seed, same calibration
    again = tmp_path / "again.yaml"
    scp("calibrate", "--rig", str(SIM_YAML), "-o", str(again), "--seed", "5", cwd=tmp_path)
    assert read_yaml(again, "calibration")["sensors"] == doc["sensors"]


@pytest.mark.parametrize("tracker, message", [
    ({"noise_mm": 3.0}, "noise std"),
    ({"drift_rate_mm_per_s": 0.5}, "drifts"),
    ({"silent": True}, "silent"),
])
def test_cli_refusals_exit_1_and_write_nothing(tmp_path, tracker, message):
    cfg = rig_yaml(tmp_path, **tracker)
    out = tmp_path / "cal.yaml"
    r = scp("calibrate", "--rig", str(cfg), "-o", str(out), "--duration", "2", cwd=tmp_path)
    assert r.returncode == 1
    assert message in r.stderr and "calibration refused" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()
    assert leftovers(tmp_path) == []
    # an existing calibration is left untouched by a refused one
    previous = "schema: scp.calibration/1\n# previous\n"  # (another kind needs --force)
    out.write_text(previous)
    r = scp("calibrate", "--rig", str(cfg), "-o", str(out), "--duration", "2", cwd=tmp_path)
    assert r.returncode == 1 and out.read_text() == previous


def test_cli_bad_input_exits_2(tmp_path):
    r = scp("calibrate", "--rig", str(tmp_path / "missing.yaml"), "-o", "c.yaml", cwd=tmp_path)
    assert r.returncode == 2 and "missing.yaml" in r.stderr
    r = scp("calibrate", "--rig", str(SIM_YAML), "-o", "c.yaml", "--duration", "0",
            cwd=tmp_path)
    assert r.returncode == 2 and "--duration" in r.stderr
    r = scp("calibrate", "--rig", str(SIM_YAML), "-o", str(tmp_path / "no" / "c.yaml"),
            cwd=tmp_path)
    assert r.returncode == 2 and "does not exist" in r.stderr
    assert not (tmp_path / "c.yaml").exists()


@pytest.mark.parametrize("flag, argument, value", [
    ("--duration", "duration_s", "0"), ("--settle", "settle_s", "-1"),
    ("--max-std-mm", "max_std_mm", "0"), ("--max-std-deg", "max_std_deg", "-0.5"),
    ("--max-drift-mm-per-s", "max_drift_mm_per_s", "nan"),
    ("--max-drift-deg-per-s", "max_drift_deg_per_s", "0"),
])
def test_each_argument_is_checked_once_in_the_core_and_named_as_the_command_spells_it(
        tmp_path, flag, argument, value):
    """The checks live in scp.calibration (the Python API refuses the same values, before
    the rig moves); ``scp calibrate`` names its flag in the same one line, exit 2."""
    kwargs = {"duration_s": 1.0, "settle_s": 0.0, argument: float(value)}
    with open_rig(load_rig_config(SIM_YAML)) as rig:
        before = rig.now()
        with pytest.raises(InputError, match=argument) as exc:
            calibrate_rig(rig, **kwargs)
        assert exc.value.argument == argument and rig.now() == before
    out = tmp_path / "c.yaml"
    r = scp("calibrate", "--rig", str(SIM_YAML), "-o", str(out), flag, value, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    line, = r.stderr.strip().splitlines()
    assert flag in line and argument not in line, line
    assert not out.exists()
