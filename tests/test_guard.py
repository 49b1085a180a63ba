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


# ---------------------------------------------------------------- odd inputs (issue 11, item 4)
class Exploding:
    """A rig whose command raises: the guard must still vent."""

    def __init__(self, inner, exc: BaseException):
        self.inner, self.exc = inner, exc
        self.actuators, self.sensors, self.identity = inner.actuators, inner.sensors, {}
        self.vents = 0

    def command(self, p):
        raise self.exc

    def vent(self):
        self.vents += 1
        self.inner.vent()

    def now(self):
        return self.inner.now()

    def read(self, d):
        return self.inner.read(d)

    def close(self):
        self.inner.close()


_HUGE = [10 ** 309, -(10 ** 309), 10 ** 400, 2 ** 1024]
_ODD = st.one_of(
    st.sampled_from(_HUGE),
    st.integers(min_value=10 ** 308 * 2, max_value=10 ** 500),
    st.booleans(),
    st.sampled_from([np.bool_(True), np.bool_(False)]),
    st.text(max_size=5),
    st.sampled_from(["100", "1e2", b"100", "nan"]),
    st.lists(st.floats(0, 100), max_size=3),
    st.floats(allow_nan=True, allow_infinity=True).filter(lambda v: not np.isfinite(v)),
    st.complex_numbers(max_magnitude=100),
    st.none(),
    st.just({"p1": 1.0}),
)


def _odd_command(draw_odd, ok, where):
    cmd = list(ok)
    cmd[where] = draw_odd
    return cmd


@pytest.mark.parametrize("huge", _HUGE, ids=["1e309", "-1e309", "1e400", "2**1024"])
def test_ints_too_large_for_a_float_are_refused_and_vent(huge):
    """Before: OverflowError escaped GuardedRig.command and the rig stayed pressurised."""
    with open_rig(SIM_YAML) as rig:
        _pressurise(rig)
        with pytest.raises(SafetyError, match="refused pressure command: value 2 .* too large"):
            rig.command([0, huge, 0, 0, 0, 0])
        np.testing.assert_array_equal(rig.inner.setpoint, np.zeros(6))
        with pytest.raises(SafetyError, match="refused"):
            rig.command(np.array([0, huge, 0, 0, 0, 0], dtype=object))
        assert rig.commands_sent == 1


@settings(max_examples=300, deadline=None)
@given(odd=_ODD, where=st.integers(0, 5),
       ok=st.lists(st.floats(0, 500), min_size=6, max_size=6),
       container=st.sampled_from(["list", "tuple", "object-array"]))
def test_odd_values_in_a_command_are_refused_and_vent(odd, where, ok, container):
    cmd = _odd_command(odd, ok, where)
    if container == "tuple":
        cmd = tuple(cmd)
    elif container == "object-array":
        arr = np.empty(6, dtype=object)
        arr[:] = [None] * 6
        for i, v in enumerate(cmd):
            arr[i] = v
        cmd = arr
    with open_rig(SIM_YAML) as rig:
        rig.command([400.0, 0, 0, 0, 0, 0])
        with pytest.raises(SafetyError, match="^refused pressure command"):
            rig.command(cmd)
        np.testing.assert_array_equal(rig.inner.setpoint, np.zeros(6))
        assert rig.commands_sent == 1


@settings(max_examples=100, deadline=None)
@given(odd=st.one_of(
    st.booleans(), st.integers(), st.floats(), st.text(max_size=8), st.none(),
    st.lists(st.booleans(), min_size=6, max_size=6),
    st.lists(st.text(max_size=3), min_size=6, max_size=6),
    st.lists(st.lists(st.floats(0, 10), min_size=1, max_size=2), min_size=6, max_size=6),
    st.sampled_from([np.zeros((2, 6)), np.zeros((1, 6)), np.array(["1"] * 6),
                     np.array([True] * 6), np.zeros(6, dtype=complex), np.zeros(7),
                     np.array(5.0), {"a": 1}, set(), iter([0.0] * 6), "000000",
                     np.array([1, 2, 3, 4, 5, 6], dtype=np.uint8).view(bool)])))
def test_odd_whole_commands_are_refused_and_vent(odd):
    with open_rig(SIM_YAML) as rig:
        rig.command([0, 0, 300.0, 0, 0, 0])
        with pytest.raises(SafetyError, match="^refused pressure command"):
            rig.command(odd)
        np.testing.assert_array_equal(rig.inner.setpoint, np.zeros(6))
        assert rig.commands_sent == 1


def test_numpy_and_python_reals_are_accepted():
    with open_rig(SIM_YAML) as rig:
        rig.command([np.float32(1.5), np.int64(2), 3, 4.0, np.uint8(5), np.float64(6)])
        np.testing.assert_array_equal(rig.inner.setpoint, [1.5, 2, 3, 4, 5, 6])
        rig.command(np.arange(6, dtype=np.int16))
        assert rig.commands_sent == 2
        with pytest.raises(SafetyError, match="dtype object"):  # issue 20: plain arrays only
            rig.command(np.array([1.0, 2, 3, 4, 5, 6], dtype=object))


@pytest.mark.parametrize("exc", [RuntimeError("wire"), OSError("sendto"), KeyboardInterrupt(),
                                 SafetyError("gateway")])
def test_every_exception_on_the_command_path_vents(exc):
    from scp.rig.guard import GuardedRig
    from scp.rig.sim import SimRig
    from tests.udp_helpers import sim_config

    cfg = sim_config()
    sim = SimRig.from_config(cfg, seed=0)
    sim.command(np.array([300.0, 0, 0, 0, 0, 0]))
    rig = GuardedRig(Exploding(sim, exc), cfg.p_min, cfg.p_max, cfg.hardware_max)
    with pytest.raises(type(exc)):
        rig.command([100.0, 0, 0, 0, 0, 0])
    assert rig.inner.vents == 1
    np.testing.assert_array_equal(sim.setpoint, np.zeros(6))
    assert rig.commands_sent == 0


# ---------------------------------------------------------------- issue 20, part 3: array kinds
class _Sub(np.ndarray):
    """An ndarray subclass (it could override comparisons, ufuncs or conversion)."""


_VALUE = st.one_of(st.floats(-1e6, 1e6), st.sampled_from([0.0, 500.0, 600.0, 1e5, -1.0]),
                   st.sampled_from([float("nan"), float("inf"), -float("inf")]))
_REFUSED_KINDS = ["masked", "object-array", "subclass", "matrix", "complex", "bool",
                  "str", "2-d", "nested-list", "wrong-length"]


def _shaped(kind: str, values: list[float], mask: list[bool]):
    """``values`` (6 of them) dressed as a command of the given kind."""
    if kind == "list":
        return list(values)
    if kind == "tuple":
        return tuple(values)
    if kind in ("float64", "float32", "int64"):
        return np.array(values).astype(kind) if kind != "int64" else \
            np.nan_to_num(np.array(values), posinf=1e6, neginf=-1e6).astype(np.int64)
    if kind == "masked":
        return np.ma.array(values, mask=mask)
    if kind == "object-array":
        return np.array(values, dtype=object)
    if kind == "subclass":
        return np.array(values).view(_Sub)
    if kind == "matrix":
        return np.asmatrix(values)
    if kind == "complex":
        return np.array(values, dtype=complex)
    if kind == "bool":
        return np.array(values, dtype=bool)
    if kind == "str":
        return np.array([str(v) for v in values])
    if kind == "2-d":
        return np.array([values])
    if kind == "nested-list":
        return [[v] for v in values]
    if kind == "wrong-length":
        return list(values) + [0.0]
    raise AssertionError(kind)


@settings(max_examples=300, deadline=None)
@given(values=st.lists(_VALUE, min_size=6, max_size=6),
       mask=st.lists(st.booleans(), min_size=6, max_size=6),
       kind=st.sampled_from(["list", "tuple", "float64", "float32", "int64", *_REFUSED_KINDS]))
def test_nothing_outside_the_limits_ever_reaches_the_rig_backend(values, mask, kind):
    """Before (issue 20): ``np.ma.array([600, 0, 0, 0, 0, 0], mask=[1, 0, 0, 0, 0, 0])`` passed
    the guard (the comparison skips masked entries) and the simulator was set to 600 kPa.
    Whatever the command, the backend only ever gets a plain finite float64 vector of six
    values within the limits, and exactly the values checked; masked arrays, object arrays,
    subclasses, complex, bool, string, 2-D and nested commands are refused whatever they hold."""
    with open_rig(SIM_YAML) as rig:
        sim = rig.inner
        sent: list = []
        real_command = sim.command

        def recording(p):
            sent.append(p)
            real_command(p)

        sim.command = recording
        command = _shaped(kind, values, mask)
        try:
            rig.command(command)
            accepted = True
        except SafetyError as e:
            assert str(e).startswith("refused pressure command")
            accepted = False
        for p in sent:
            assert type(p) is np.ndarray and p.dtype == np.float64 and p.shape == (6,)
            assert np.all(np.isfinite(p)) and np.all(p >= rig.p_min) and np.all(p <= rig.p_max)
        if kind in _REFUSED_KINDS:
            assert not accepted
        if accepted:
            np.testing.assert_array_equal(sent[0], np.asarray(command, dtype=float))
            np.testing.assert_array_equal(sim.setpoint, np.asarray(command, dtype=float))
        else:
            assert all(not p.any() for p in sent)  # only the vent went out
            np.testing.assert_array_equal(sim.setpoint, np.zeros(6))


def test_the_masked_array_of_the_report_is_refused():
    with open_rig(SIM_YAML) as rig:
        with pytest.raises(SafetyError, match="MaskedArray"):
            rig.command(np.ma.array([600, 0, 0, 0, 0, 0], mask=[1, 0, 0, 0, 0, 0]))
        with pytest.raises(SafetyError, match="MaskedArray"):
            rig.command(np.ma.array([100, 0, 0, 0, 0, 0], mask=False))
        np.testing.assert_array_equal(rig.inner.setpoint, np.zeros(6))
        assert rig.commands_sent == 0
