"""The safety guard between scp and every rig, exercised on the simulated rig."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.errors import InputError, SafetyError
from scp.rig.config import open_rig
from scp.rig.guard import Terminated

ROOT = Path(__file__).resolve().parents[1]
SIM_YAML = ROOT / "configs" / "rigs" / "sim.yaml"


class Boom(Exception):
    pass


def _pressurise(rig) -> None:
    rig.command([400.0, 0, 0, 300.0, 0, 0])
    rig.read(1.0)
    assert rig.inner.pressures().max() > 250


@pytest.mark.parametrize("bad", [
    [float("nan"), 0, 0, 0, 0, 0],
    [0, 0, float("inf"), 0, 0, 0],
    [0, -1.0, 0, 0, 0, 0],
    [0, 0, 0, 0, 0, 500.001],
    [0, 0, 0, 600, 0, 0],
    [0, 0, 0, 0, 0],
    [[0] * 6],
    ["a", 0, 0, 0, 0, 0],
])
def test_guard_refuses_bad_commands_and_vents(bad):
    with open_rig(SIM_YAML) as rig:
        _pressurise(rig)
        with pytest.raises(SafetyError, match="refused"):
            rig.command(bad)
        np.testing.assert_array_equal(rig.inner.setpoint, np.zeros(6))  # vented
        assert rig.commands_sent == 1  # the refused command never reached the rig
        rig.read(3.0)
        assert rig.inner.pressures().max() < 1.0


@settings(max_examples=60, deadline=None)
@given(p=st.lists(st.floats(-50, 650, allow_nan=False), min_size=6, max_size=6))
def test_guard_accepts_exactly_the_commands_inside_the_limits(p):
    with open_rig(SIM_YAML) as rig:
        inside = all(0.0 <= v <= 500.0 for v in p)
        if inside:
            rig.command(p)
            np.testing.assert_array_equal(rig.inner.setpoint, p)
            np.testing.assert_array_equal(rig.last_command, p)
        else:
            with pytest.raises(SafetyError):
                rig.command(p)
            np.testing.assert_array_equal(rig.inner.setpoint, np.zeros(6))
            assert rig.commands_sent == 0


def test_rig_is_vented_after_an_exception_inside_open_rig():
    with pytest.raises(Boom):
        with open_rig(SIM_YAML) as rig:
            _pressurise(rig)
            sim = rig.inner
            raise Boom
    np.testing.assert_array_equal(sim.setpoint, np.zeros(6))
    assert sim._closed
    sim.read(3.0)  # the vent command really acts on the muscles
    assert sim.pressures().max() < 1.0


def test_rig_is_vented_after_keyboard_interrupt():
    with pytest.raises(KeyboardInterrupt):
        with open_rig(SIM_YAML) as rig:
            _pressurise(rig)
            sim = rig.inner
            raise KeyboardInterrupt
    np.testing.assert_array_equal(sim.setpoint, np.zeros(6))


def test_sigterm_becomes_a_fault_and_vents():
    with pytest.raises(Terminated):
        with open_rig(SIM_YAML) as rig:
            _pressurise(rig)
            sim = rig.inner
            os.kill(os.getpid(), signal.SIGTERM)
            rig.read(10.0)  # pragma: no cover - the signal handler raises first
    np.testing.assert_array_equal(sim.setpoint, np.zeros(6))
    assert signal.getsignal(signal.SIGTERM) is not None


def test_rig_is_vented_on_normal_exit():
    with open_rig(SIM_YAML) as rig:
        _pressurise(rig)
        sim = rig.inner
    np.testing.assert_array_equal(sim.setpoint, np.zeros(6))


def test_limits_above_hardware_maximum_are_refused(tmp_path):
    doc = yaml.safe_load(SIM_YAML.read_text())
    doc["actuators"]["max_kpa"] = 650
    path = tmp_path / "over.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError, match="hardware_max_kpa"):
        open_rig(path)


def test_tighter_configured_limits_are_enforced(tmp_path):
    doc = yaml.safe_load(SIM_YAML.read_text())
    doc["actuators"]["min_kpa"] = 10
    doc["actuators"]["max_kpa"] = [300, 300, 300, 200, 200, 200]
    path = tmp_path / "tight.yaml"
    path.write_text(yaml.safe_dump(doc))
    with open_rig(path) as rig:
        rig.command([10, 300, 10, 200, 10, 10])
        with pytest.raises(SafetyError, match="p4"):
            rig.command([10, 10, 10, 201, 10, 10])
        with pytest.raises(SafetyError, match="p1"):
            rig.command([0, 10, 10, 10, 10, 10])
