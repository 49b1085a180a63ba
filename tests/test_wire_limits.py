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


def open_fake(gw: FakeGateway, unit: str, decimals: int, lo: float, hi: float,
              tolerance_kpa: float = 1000.0):
    """A udp rig of this wire format to the fake gateway. The limits are the point here, so
    the tolerance defaults to accept any resolution (the default, 1 kPa, refuses coarse
    ones: test_a_wire_coarser_than_the_tolerance_is_refused_when_the_rig_opens)."""
    cfg = udp_config({"command": {"pressure_unit": unit, "decimals": decimals,
                                  "tolerance_kpa": tolerance_kpa}},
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
        # the command's line (a paced rig's 'read' lines may come before it)
        line = next(ln for ln in gateway.lines[n0:] if command_values(ln) is not None)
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


# ---------------------------------------------------------------- issue 20: what is applied
@pytest.mark.parametrize(("unit", "decimals", "hi", "step"), [
    ("mpa", 1, 500.0, "100"),      # 149 kPa went out as 0.1 (100 kPa), [351, 49] as 0.4 0.0
    ("mpa", 0, 499.99, "1000"),    # every command was 0, silently
    ("bar", 1, 500.0, "10"),
    ("psi", 0, 500.0, "6.89476"),
])
def test_a_wire_coarser_than_the_tolerance_is_refused_when_the_rig_opens(unit, decimals, hi,
                                                                          step) -> None:
    cfg = udp_config({"command": {"pressure_unit": unit, "decimals": decimals}},
                     p_max=np.full(6, hi))
    with pytest.raises(InputError) as err:
        open_rig(cfg, listen=("127.0.0.1", 0), gateway=("127.0.0.1", 9),
                 tracker_source=("127.0.0.1", 9))
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"{cfg.path}: field 'udp.command.decimals': {decimals} decimal")
    assert f"a step of {step} kPa on the wire, coarser than the tolerance of 1 kPa " \
           "(udp.command.tolerance_kpa)" in msg


def test_the_finest_accepted_wires_and_an_explicit_tolerance(gateway) -> None:
    """kPa with 0 decimals, bar with 2 and MPa with 3 are 1 kPa steps: accepted by the
    default tolerance; a coarser wire is accepted when the config says so explicitly."""
    for unit, decimals in (("kpa", 0), ("bar", 2), ("mpa", 3), ("psi", 1)):
        CommandFormat(n=6, pressure_unit=unit, decimals=decimals).check_resolution("rig")
    with open_fake(gateway, "mpa", 2, 0.0, 500.0, tolerance_kpa=10):
        pass
    for bad in (0, -1, "1", float("nan"), True):
        with pytest.raises(InputError, match=r"udp-loopback\.yaml: field udp\.command\."
                                             r"tolerance_kpa: must be a positive number"):
            open_fake(gateway, "kpa", 2, 0.0, 500.0, tolerance_kpa=bad)


def test_the_cli_refuses_a_coarse_wire_in_one_line(tmp_path, cli) -> None:
    import yaml

    from tests.udp_helpers import LOOPBACK_YAML

    doc = yaml.safe_load(LOOPBACK_YAML.read_text())
    doc["udp"]["command"].update(pressure_unit="mpa", decimals=1)
    rig = tmp_path / "coarse.yaml"
    rig.write_text(yaml.safe_dump(doc))
    res = cli("calibrate", "--rig", str(rig), "-o", str(tmp_path / "cal.yaml"))
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "udp.command.decimals" in res.stderr
    assert not (tmp_path / "cal.yaml").exists()


def test_the_dataset_and_journal_record_the_pressure_actually_sent(tmp_path) -> None:
    """MPa with 2 decimals, accepted explicitly (tolerance_kpa: 10): 149 kPa goes out as
    0.15 MPa (150 kPa), 351 as 0.35 and 49 as 0.05. Before, the journal and the dataset
    recorded the planned 149/351/49 while the rig was given 150/350/50."""
    import yaml

    import scp
    from scp.acquire.journal import Journal
    from tests.udp_helpers import open_udp, served

    section = {"command": {"pressure_unit": "mpa", "decimals": 2, "tolerance_kpa": 10}}
    cfg = udp_config(section)
    plan = tmp_path / "plan.yaml"
    plan.write_text(yaml.safe_dump({
        "schema": "scp.plan/1", "name": "odd", "seed": 0, "repeats": 1,
        "design": [{"kind": "list", "configs": [[149, 0, 0, 0, 0, 0], [351, 49, 0, 0, 0, 0]]}],
        "settle": {"timeout_s": 6.0, "vent_timeout_s": 4.0}}))
    fmt = CommandFormat(n=6, pressure_unit="mpa", decimals=2, tolerance_kpa=10)
    with served(speed=20.0, command_format=fmt) as (server, rec):
        with open_udp(server, cfg=cfg) as rig:
            cal = scp.calibrate(rig, duration_s=1.0, settle_s=5.0)   # creep after the vent: 5 s
            data = scp.sweep(rig, cal, scp.load_plan(plan), tmp_path / "ds.parquet")
    applied = {tuple(p) for _, p in rec.commands if np.any(p)}
    assert applied == {(150.0, 0, 0, 0, 0, 0), (350.0, 50.0, 0, 0, 0, 0)}
    got = {tuple(r) for r in data.frame[[f"p{i}_kpa" for i in range(1, 7)]].to_numpy()}
    assert got == applied
    j = Journal.open_existing(tmp_path / "ds.parquet.journal")
    try:
        sent = {(tuple(r["p"]), tuple(r["p_sent"])) for r in j.trials()}
    finally:
        j.close()
    assert sent == {((149.0, 0, 0, 0, 0, 0), (150.0, 0, 0, 0, 0, 0)),
                    ((351.0, 49.0, 0, 0, 0, 0), (350.0, 50.0, 0, 0, 0, 0))}


def test_validate_and_reach_record_the_pressure_actually_sent(tmp_path) -> None:
    """The same coarse wire (MPa, 2 decimals: 10 kPa steps, accepted by tolerance_kpa: 10).
    Before, ``scp.validate`` and ``scp.reach`` recorded the solver's pressures (e.g. 143.7
    kPa) while the rig was given the wire's (140); their tables now hold what was sent, as
    a sweep's dataset does."""
    import scp
    from scp.model import Channel, Model
    from tests.udp_helpers import open_udp, served

    names = [f"p{i}" for i in range(1, 7)]
    K = np.array([[0.10, -0.05, -0.05, 0.08, -0.04, -0.04],
                  [0.00, 0.09, -0.09, 0.00, 0.07, -0.07],
                  [-0.03, -0.03, -0.03, -0.02, -0.02, -0.02]])
    model = Model([Channel(n, "kPa", 0.0, 500.0) for n in names],
                  [Channel(c, "mm") for c in "xyz"], K, np.zeros(3))
    targets = model.predict(np.array([[143.7, 61.3, 0, 212.9, 0, 37.1],
                                      [0, 188.8, 96.4, 0, 251.3, 13.3]]))
    cfg = udp_config({"command": {"pressure_unit": "mpa", "decimals": 2,
                                  "tolerance_kpa": 10}})
    fmt = CommandFormat(n=6, pressure_unit="mpa", decimals=2, tolerance_kpa=10)
    columns = [f"{n}_kpa" for n in names]
    with served(speed=20.0, command_format=fmt) as (server, rec):
        with open_udp(server, cfg=cfg) as rig:
            cal = scp.calibrate(rig, duration_s=1.0, settle_s=5.0)   # creep after the vent: 5 s
            before = len(rec.commands)
            val = scp.validate(rig, cal, model, targets)
            validated = {tuple(p) for _, p in rec.commands[before:] if np.any(p)}
            before = len(rec.commands)
            res = scp.reach(rig, cal, model, targets[:1], max_iter=0, restarts=0,
                            start_floor=False)
            reached = [tuple(p) for _, p in rec.commands[before:] if np.any(p)]
    recorded = {tuple(r) for r in val.frame[columns].to_numpy()}
    assert recorded == validated and len(validated) == 2
    assert all(v % 10 == 0 for p in recorded for v in p)        # the wire's 10 kPa steps
    frame = res.frame()
    assert {tuple(r) for r in frame[columns].to_numpy()} == set(reached) and reached
