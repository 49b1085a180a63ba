"""End to end over loopback: calibrate, sweep, identify and validate through the udp rig
against `scp serve`, with real sockets, compared with the same pipeline on the direct sim rig.

Over UDP, the served simulator and each command run as separate processes, as a lab would
run them; the direct reference runs the same commands in-process (tests.conftest.run_cli),
which changes nothing it computes and spares four interpreter start-ups.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.conftest import run_cli
from tests.udp_helpers import still_udp_clocks

ROOT = Path(__file__).resolve().parents[1]
SIM_YAML = ROOT / "configs" / "rigs" / "sim.yaml"
LOOPBACK_YAML = ROOT / "configs" / "rigs" / "udp-loopback.yaml"
PLAN = ROOT / "configs" / "sweeps" / "small.yaml"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
POSE = ["x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg"]


def scp(*args: str, timeout: float = 180, in_process: bool = False) -> dict:
    """``scp ARGS --json`` as a separate process (in this one with ``in_process``); its JSON."""
    if in_process:
        res = run_cli(*args, "--json", cwd=ROOT)
    else:
        res = subprocess.run([sys.executable, "-m", "scp.cli", *args, "--json"], cwd=ROOT,
                             capture_output=True, text=True, timeout=timeout, env=ENV)
    assert res.returncode == 0, f"scp {' '.join(args)} -> {res.returncode}\n{res.stderr}"
    return json.loads(res.stdout.strip().splitlines()[-1])


#: pressures whose predicted tip positions (by the direct model) are the validation targets
TARGET_PRESSURES = [[150, 0, 0, 0, 0, 0], [0, 150, 0, 100, 0, 0], [0, 0, 200, 0, 0, 100],
                    [100, 100, 0, 0, 0, 200]]


def pipeline(rig: Path, out: Path, in_process: bool = False) -> dict:
    res = {"calibrate": scp("calibrate", "--rig", str(rig), "-o", str(out / "cal.yaml"),
                            in_process=in_process)}
    res["sweep"] = scp("sweep", "--rig", str(rig), "--calibration", str(out / "cal.yaml"),
                       "--plan", str(PLAN), "-o", str(out / "ds.parquet"),
                       "--transients", str(out / "tr.parquet"), in_process=in_process)
    # static identification only: the transfer-function fit costs ~30 s of CPU per dataset;
    # the transients themselves are compared below
    res["identify"] = scp("identify", str(out / "ds.parquet"), "-o", str(out / "model.yaml"),
                          in_process=in_process)
    return res


def validate(rig: Path, out: Path, targets: Path, in_process: bool = False) -> dict:
    return scp("validate", "--rig", str(rig), "--calibration", str(out / "cal.yaml"),
               "--model", str(out / "model.yaml"), "--targets", str(targets),
               "-o", str(out / "val.parquet"), "--no-plot", in_process=in_process)


def step_timing(path: Path) -> np.ndarray:
    """Per step with a tip x move above 20 mm: (time the move reaches 5 %, time it reaches
    63 %), seconds after the command."""
    import pandas as pd

    tr = pd.read_parquet(path)
    out = []
    for _, g in tr.groupby("trial_id"):
        g = g.sort_values("t_s")
        x = g["x_mm"].to_numpy()
        t = g["t_s"].to_numpy()
        x0, x1 = x[:3].mean(), x[-20:].mean()
        if abs(x1 - x0) < 20:
            continue
        frac = (x - x0) / (x1 - x0)
        out.append((t[np.argmax(frac > 0.05)], t[np.argmax(frac > 0.63)]))
    return np.array(out)


@pytest.fixture(scope="module")
def direct(tmp_path_factory) -> Path:
    from scp.model import load_model

    out = tmp_path_factory.mktemp("direct")
    pipeline(SIM_YAML, out, in_process=True)
    model = load_model(out / "model.yaml")
    targets = [model.gain @ np.array(p, dtype=float) + model.offset for p in TARGET_PRESSURES]
    (out / "targets.yaml").write_text(yaml.safe_dump(
        {"schema": "scp.targets/1", "unit": "mm",
         "targets": [[round(float(v), 3) for v in t] for t in targets]}))
    validate(SIM_YAML, out, out / "targets.yaml", in_process=True)
    return out


@pytest.fixture(scope="module")
def over_udp(tmp_path_factory, direct: Path):
    """`scp serve` in a subprocess on an ephemeral port; a udp rig config pointing at it."""
    out = tmp_path_factory.mktemp("udp")
    proc = subprocess.Popen([sys.executable, "-m", "scp.cli", "serve", "--rig", str(SIM_YAML),
                             "--listen", "127.0.0.1:0", "--speed", "fast", "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ENV)
    try:
        line = proc.stderr.readline()
        assert "listening on 127.0.0.1:" in line, line
        addr = line.split("listening on ")[1].split(",")[0]
        doc = yaml.safe_load(LOOPBACK_YAML.read_text())
        doc["udp"].update(listen="127.0.0.1:0", gateway=addr, tracker_source=addr)
        rig = out / "udp-loopback.yaml"
        rig.write_text(yaml.safe_dump(doc, sort_keys=False))
        results = pipeline(rig, out)
        results["validate"] = validate(rig, out, direct / "targets.yaml")
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr
        yield out, results, json.loads(stdout), rig
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_pipeline_over_udp_matches_the_direct_sim_rig(direct: Path, over_udp) -> None:
    import pandas as pd

    from scp.model import load_model

    udp, results, served, _ = over_udp
    # the sweep over UDP acquired every configuration, settled, with nothing dropped
    sw = results["sweep"]
    assert sw["trials_done"] == sw["trials"] and sw["trials_unsettled"] == 0
    assert sw["configurations_settled"] == sw["configurations"]

    # zero reference: the same arm, the same room
    cal_d = yaml.safe_load((direct / "cal.yaml").read_text())
    cal_u = yaml.safe_load((udp / "cal.yaml").read_text())
    assert cal_u["rig"]["name"] == "udp-loopback" and cal_u["rate_hz"] == pytest.approx(100, 0.02)
    for s in ("tip1", "tip2"):
        np.testing.assert_allclose(cal_u["sensors"][s]["mean"][:3],
                                   cal_d["sensors"][s]["mean"][:3], atol=0.3)
        # the tracker noise survives the trip unchanged (0.2 mm, 0.05 deg in sim.yaml)
        np.testing.assert_allclose(cal_u["sensors"][s]["std"], cal_d["sensors"][s]["std"],
                                   rtol=0.25)

    # the equilibria agree configuration by configuration
    a = pd.read_parquet(direct / "ds.parquet").sort_values("config_id")
    b = pd.read_parquet(udp / "ds.parquet").sort_values("config_id")
    assert list(a["config_id"]) == list(b["config_id"])
    pcols = [c for c in a.columns if c.endswith("_kpa") and c.startswith("p")]
    np.testing.assert_array_equal(a[pcols].to_numpy(), b[pcols].to_numpy())
    diff = np.abs(a[POSE].to_numpy() - b[POSE].to_numpy())
    assert diff[:, :3].max() < 0.5, diff
    assert diff[:, 3:].max() < 0.2, diff

    # and so do the identified models (Eq. 5) and the transfer functions' DC gains (Eq. 4/6)
    ma, mb = load_model(direct / "model.yaml"), load_model(udp / "model.yaml")
    assert np.abs(ma.gain - mb.gain).max() < 0.01 * np.abs(ma.gain).max() + 0.005
    np.testing.assert_allclose(mb.offset, ma.offset, atol=0.5)
    for o in ("x", "y", "z"):
        assert mb.extra["metrics"][o]["fit_percent"] == pytest.approx(
            ma.extra["metrics"][o]["fit_percent"], abs=1.0)

    # the recorded transients have the same timing: dead time and rise time per step
    ra, rb = step_timing(direct / "tr.parquet"), step_timing(udp / "tr.parquet")
    assert len(ra) == len(rb) > 10
    assert abs(np.median(rb[:, 0]) - np.median(ra[:, 0])) < 0.03   # server ticks: a few ms
    assert abs(np.median(rb[:, 1]) - np.median(ra[:, 1])) < 0.05
    assert np.all(rb[:, 0] > 0.03)      # nothing moves before the regulators' dead time

    # validation: the same targets, solved with each model, commanded and measured, land
    # on the same spots, and the errors agree
    va = pd.read_parquet(direct / "val.parquet")
    vb = pd.read_parquet(udp / "val.parquet")
    assert len(va) == len(vb) == len(TARGET_PRESSURES)
    assert vb["settled"].all() and va["settled"].all()
    cols = ["measured_x_mm", "measured_y_mm", "measured_z_mm"]
    np.testing.assert_allclose(vb[cols].to_numpy(), va[cols].to_numpy(), atol=1.0)
    np.testing.assert_allclose(vb["error_3d_mm"], va["error_3d_mm"], atol=1.0)
    assert results["validate"]["targets"] == len(TARGET_PRESSURES)

    # the gateway applied every command, refused none, and ends vented
    assert served["refused"] == 0 and served["malformed_commands"] == 0
    assert served["applied"] > sw["trials"]
    assert served["vents"] >= 3 * 2            # each command opens and closes the rig vented
    assert served["last_applied_kpa"] == [0.0] * 6



@pytest.mark.slow
def test_sweep_over_a_lossy_reordering_noisy_link_gives_the_same_dataset(
        direct: Path, tmp_path: Path, monkeypatch) -> None:
    """20 % loss, 10 % reordering, garbage and intruder frames: the udp rig drops what it
    must, the settling detector only sees fresh frames, and the dataset still matches. The
    commands run in this process, their udp rigs on a clock that stands still (the
    server drops no ack): no watchdog or ack limit expires because the machine is busy."""
    still_udp_clocks(monkeypatch)
    import pandas as pd

    proc = subprocess.Popen([sys.executable, "-m", "scp.cli", "serve", "--rig", str(SIM_YAML),
                             "--listen", "127.0.0.1:0", "--speed", "fast", "--loss", "0.2",
                             "--reorder", "0.1", "--garbage", "0.1", "--intruder", "0.1",
                             "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ENV)
    try:
        line = proc.stderr.readline()
        addr = line.split("listening on ")[1].split(",")[0]
        doc = yaml.safe_load(LOOPBACK_YAML.read_text())
        doc["udp"].update(listen="127.0.0.1:0", gateway=addr, tracker_source=addr)
        rig = tmp_path / "udp-lossy.yaml"
        rig.write_text(yaml.safe_dump(doc, sort_keys=False))
        # the link is the point here, not the client's process: the commands run in-process
        # (the pipeline test above runs them as processes)
        scp("calibrate", "--rig", str(rig), "-o", str(tmp_path / "cal.yaml"), in_process=True)
        sw = scp("sweep", "--rig", str(rig), "--calibration", str(tmp_path / "cal.yaml"),
                 "--plan", str(PLAN), "-o", str(tmp_path / "ds.parquet"), in_process=True)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    served = json.loads(stdout)
    assert served["lost"] > 0.15 * served["frames"] and served["garbage"] > 0
    assert served["intruder_frames"] > 0 and served["reordered"] > 0
    assert served["last_applied_kpa"] == [0.0] * 6
    assert sw["configurations_settled"] == sw["configurations"]
    a = pd.read_parquet(direct / "ds.parquet").sort_values("config_id")
    b = pd.read_parquet(tmp_path / "ds.parquet").sort_values("config_id")
    diff = np.abs(a[POSE].to_numpy() - b[POSE].to_numpy())
    assert diff[:, :3].max() < 0.5 and diff[:, 3:].max() < 0.2, diff
