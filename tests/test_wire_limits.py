"""Issue 11, item 1: the number on the wire, read back in kPa, is inside the rig's limits.

The guard checks the float a caller commands; the UDP rig then writes it with a fixed number
of decimals in the gateway's unit. These tests read what actually reached a (fake) gateway on
127.0.0.1 and convert it back, for every pressure unit and 0-3 decimals.
"""

from __future__ import annotations

import socket
import threading
from decimal import Decimal
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.errors import InputError
from scp.rig.config import open_rig
from scp.rig.wire import PRESSURE_UNITS, CommandFormat, PoseFormat
from tests.udp_helpers import udp_config

UNITS = sorted(PRESSURE_UNITS)


class FakeGateway:
    """A pressure gateway and tracker relay on one loopback socket: records every line it
    receives, acks every line that starts with a sequence number, and answers every datagram
    with one pose frame (so a udp rig can open)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.address = self.sock.getsockname()
        self.lines: list[bytes] = []
        self._stop = threading.Event()
        self._fmt = PoseFormat(sensors=("tip1", "tip2"))
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            for line in data.splitlines():
                self.lines.append(line)
                head = line.split()[0] if line.split() else b""
                if head.isdigit():
                    self.sock.sendto(b"ack " + head + b"\n", addr)
            # a pose frame for every datagram, not only a new sender's: a rig opened later
            # may get a port an earlier one had (ephemeral ports are reused)
            frame = "\n".join(self._fmt.format(s, 1.0, [0, 0, 100, 0, 0, 0])
                              for s in ("tip1", "tip2"))
            self.sock.sendto((frame + "\n").encode(), addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


@pytest.fixture(scope="module")
def gateway():
    gw = FakeGateway()
    yield gw
    gw.close()


def open_fake(gw: FakeGateway, unit: str, decimals: int, lo: float, hi: float):
    cfg = udp_config({"command": {"pressure_unit": unit, "decimals": decimals}},
                     p_min=np.full(6, lo), p_max=np.full(6, hi))
    return open_rig(cfg, listen=("127.0.0.1", 0), gateway=gw.address,
                    tracker_source=gw.address)


def command_values(line: bytes) -> list[str] | None:
    """The pressure tokens of a command line (None for other lines, e.g. a session hello)."""
    tok = line.decode("ascii").split()
    if len(tok) != 7 or not all(t.replace(".", "", 1).lstrip("-").isdigit() for t in tok[1:]):
        return None
    return tok[1:]


def outside(tokens: list[str], unit: str, lo: float, hi: float) -> int:
    """How many of the tokens, read back in kPa (exactly, and as a double), are outside
    [lo, hi]; an all-zero line is a vent and is exactly 0."""
    f = PRESSURE_UNITS[unit]
    if all(Decimal(t) == 0 for t in tokens):
        return 0
    bad = 0
    slack = Fraction(max(lo, hi)) / 10 ** 12   # the limits' own error as doubles
    for t in tokens:
        exact = Fraction(Decimal(t)) * Fraction(f)
        approx = float(t) * f
        if not (Fraction(lo) - slack <= exact <= Fraction(hi) + slack and lo <= approx <= hi):
            bad += 1
    return bad


@pytest.mark.parametrize(("unit", "decimals", "lo", "hi", "cmd"), [
    ("psi", 0, 0.0, 500.0, 500.0),     # was 73 psi = 503.3 kPa
    ("bar", 0, 0.0, 455.0, 455.0),     # was 5 bar = 500 kPa
    ("mpa", 2, 0.0, 455.0, 455.0),     # was 0.46 MPa = 460 kPa
    ("bar", 1, 25.0, 400.0, 25.0),     # was 0.2 bar = 20 kPa, below min_kpa
])
def test_issue_cases_never_exceed_the_limits_on_the_wire(gateway, unit, decimals, lo, hi,
                                                         cmd) -> None:
    with open_fake(gateway, unit, decimals, lo, hi) as rig:
        n0 = len(gateway.lines)
        rig.command([cmd] * 6)
        line = gateway.lines[n0]
    tokens = command_values(line)
    assert tokens is not None, line
    assert outside(tokens, unit, lo, hi) == 0, line


def test_thousands_of_commands_on_the_wire_are_inside_the_limits(gateway) -> None:
    """Every unit x 0-3 decimals x random limits (some with a non-zero min_kpa), commands
    at, near and between the limits; every line the gateway received is checked."""
    rng = np.random.default_rng(11)
    checked = bad = vents = refused_configs = 0
    for unit in UNITS:
        for decimals in range(4):
            for lo in (0.0, float(rng.uniform(1, 60))):
                hi = float(rng.uniform(150, 600))
                try:
                    rig = open_fake(gateway, unit, decimals, lo, hi)
                except InputError as exc:   # no wire value of this resolution in [lo, hi]
                    assert "use more decimals" in str(exc)
                    refused_configs += 1
                    continue
                n0 = len(gateway.lines)
                with rig:
                    eps = 10.0 ** -rng.integers(1, 9, size=(100, 6))
                    cmds = rng.uniform(lo, hi, size=(100, 6))
                    edges = rng.integers(0, 4, size=(100, 6))
                    cmds = np.where(edges == 0, hi, cmds)
                    cmds = np.where(edges == 1, lo, cmds)
                    cmds = np.where(edges == 2, np.clip(hi - eps, lo, hi), cmds)
                    for k, p in enumerate(cmds):
                        rig.command(p)
                        if k % 40 == 0:
                            rig.vent()
                for line in gateway.lines[n0:]:
                    tokens = command_values(line)
                    if tokens is None:
                        continue
                    checked += 1
                    vents += all(Decimal(t) == 0 for t in tokens)
                    bad += outside(tokens, unit, lo, hi)
    print(f"wire lines checked: {checked} ({vents} vents), values outside the limits: {bad}, "
          f"configurations refused as inexpressible: {refused_configs}")
    assert bad == 0
    assert checked >= 3000


def inside(token: str, unit: str, lo: float, hi: float) -> bool:
    return outside([token], unit, lo, hi) == 0 and (Decimal(token) != 0 or lo <= 0)


def representable(unit: str, decimals: int, lo: float, hi: float) -> bool:
    """Is some number with ``decimals`` digits in ``unit`` inside [lo, hi] (by brute force
    near the edges; a wide interval always holds one)?"""
    step = PRESSURE_UNITS[unit] / 10 ** decimals
    if hi - lo > 3 * step:
        return True
    fmt = CommandFormat(n=1, pressure_unit=unit, decimals=decimals)
    first, last = int(lo // step) - 2, int(hi // step) + 3
    return any(inside(fmt._token(k), unit, lo, hi) for k in range(first, last))


@settings(max_examples=400, deadline=None)
@given(unit=st.sampled_from(UNITS), decimals=st.integers(0, 6),
       lo=st.floats(0, 300), width=st.floats(0, 300), frac=st.lists(
           st.floats(0, 1), min_size=6, max_size=6))
def test_wire_values_are_inside_any_limits(unit, decimals, lo, width, frac) -> None:
    hi = min(lo + width, 600.0)
    fmt = CommandFormat(n=6, pressure_unit=unit, decimals=decimals)
    p = [min(lo + u * (hi - lo), hi) for u in frac]
    try:
        tokens = fmt.wire_values(p, [lo] * 6, [hi] * 6)
    except ValueError:
        # only when no value of this resolution lies within the limits
        assert not representable(unit, decimals, lo, hi)
        return
    zero = [t for t, v in zip(tokens, p, strict=True) if v == 0]
    assert all(Decimal(t) == 0 for t in zero)
    assert outside([t for t, v in zip(tokens, p, strict=True) if v != 0] or ["0"],
                   unit, lo, hi) == 0
    # the round trip through the gateway's parser gives the same values
    line = fmt.format(7, p, [lo] * 6, [hi] * 6)
    seq, back = fmt.parse(line)
    assert seq == 7 and back == fmt.quantise(p, [lo] * 6, [hi] * 6)
    # and the quantisation error is at most one step of the wire's resolution
    step = PRESSURE_UNITS[unit] / 10 ** decimals
    assert max(abs(b - v) for b, v in zip(back, p, strict=True)) <= step * (1 + 1e-9)


def test_a_vent_is_exactly_zero_even_with_a_minimum() -> None:
    fmt = CommandFormat(n=3, pressure_unit="psi", decimals=2)
    assert fmt.format(1, [0.0, -0.0, 0], [20] * 3, [400] * 3) == b"1 0.00 0.00 0.00\n"
    assert CommandFormat(n=1, decimals=0).wire_values([0.0]) == ["0"]


def test_inexpressible_limits_are_a_config_error_naming_the_file() -> None:
    cfg = udp_config({"command": {"pressure_unit": "mpa", "decimals": 0}},
                     p_min=np.full(6, 10.0), p_max=np.full(6, 500.0))
    with pytest.raises(InputError, match=r"udp-loopback\.yaml: field 'udp\.command': no "
                                         r"0-decimal value in mpa lies within \[10, 500\] kPa"):
        open_rig(cfg, listen=("127.0.0.1", 0), gateway=("127.0.0.1", 9),
                 tracker_source=("127.0.0.1", 9))
