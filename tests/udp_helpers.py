"""Helpers for the UDP tests: serve the simulator in a thread, record what it emitted."""

from __future__ import annotations

import contextlib
import select
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from scp.rig.base import Samples
from scp.rig.config import RigConfig, load_rig_config, open_rig
from scp.rig.guard import GuardedRig
from scp.rig.serve import Faults, RigServer
from scp.rig.sim import SimRig

ROOT = Path(__file__).resolve().parents[1]
SIM_YAML = ROOT / "configs" / "rigs" / "sim.yaml"
LOOPBACK_YAML = ROOT / "configs" / "rigs" / "udp-loopback.yaml"


class Recorder:
    """Wraps a rig; remembers every sample it emitted and every command it received."""

    def __init__(self, rig: Any):
        self.inner = rig
        self.actuators = rig.actuators
        self.sensors = rig.sensors
        self.identity = rig.identity
        self.rate_hz = float(getattr(rig, "rate_hz", 100.0))
        self.emitted: dict[int, np.ndarray] = {}
        self.commands: list[tuple[float, np.ndarray]] = []

    def key(self, t: float) -> int:
        return int(round(t * self.rate_hz))

    def now(self) -> float:
        return self.inner.now()

    def command(self, p: np.ndarray) -> None:
        self.inner.command(p)
        self.commands.append((self.inner.now(), np.array(p, dtype=float)))

    def vent(self) -> None:
        self.command(np.zeros(len(self.actuators)))

    def read(self, duration_s: float) -> Samples:
        s = self.inner.read(duration_s)
        for t, pose in zip(s.t, s.pose, strict=True):
            self.emitted[self.key(t)] = pose.copy()
        return s

    def close(self) -> None:
        self.inner.close()

    def vented(self) -> bool:
        return bool(self.commands) and not np.any(self.commands[-1][1])


def sim_config() -> RigConfig:
    return load_rig_config(SIM_YAML)


@contextlib.contextmanager
def served(faults: Faults | None = None, speed: float = 4.0, seed: int = 1,
           **kw: Any) -> Iterator[tuple[RigServer, Recorder]]:
    """The simulator served on an ephemeral loopback port, in a thread."""
    cfg = sim_config()
    rec = Recorder(SimRig.from_config(cfg, seed=seed))
    guarded = GuardedRig(rec, cfg.p_min, cfg.p_max, cfg.hardware_max)
    server = RigServer(guarded, listen=("127.0.0.1", 0), speed=speed, faults=faults,
                       seed=seed, **kw)
    server.start()
    try:
        yield server, rec
    finally:
        server.close()
    if server.error is not None:
        raise server.error


def udp_config(section: dict | None = None, **changes: Any) -> RigConfig:
    """The udp-loopback config, with its ``udp`` section updated by ``section``."""
    cfg = load_rig_config(LOOPBACK_YAML)
    sec = dict(cfg.section)
    for key, value in (section or {}).items():
        if isinstance(value, dict) and isinstance(sec.get(key), dict):
            sec[key] = {**sec[key], **value}
        else:
            sec[key] = value
    cfg.section = sec
    for key, value in changes.items():
        setattr(cfg, key, value)
    return cfg


def open_udp(server: RigServer, section: dict | None = None, cfg: RigConfig | None = None,
             lockstep: bool = False, **overrides: Any) -> GuardedRig:
    """A guarded UdpRig on an ephemeral port, talking to ``server``.

    Its wall clock (``clock``) is, unless given, a :class:`SteppedClock` that stands still:
    no watchdog, ack or age limit expires because a thread of this busy process was slow (a
    test of such an expiry passes ``clock=time.monotonic``). ``lockstep``: for a server
    that drops replies (``Faults.ack_loss``), a try for an ack ends as a timeout exactly
    when the server dropped that reply (:class:`Lockstep`)."""
    cfg = cfg or udp_config(section)
    overrides.setdefault("listen", ("127.0.0.1", 0))
    overrides.setdefault("gateway", server.address)
    overrides.setdefault("tracker_source", server.address)
    overrides.setdefault("clock", SteppedClock())
    if not lockstep:
        return open_rig(cfg, **overrides)
    steps = Lockstep()
    reply = server._reply

    def replied(data: bytes, addr: tuple[str, int]) -> None:
        dropped = server.counters["replies_dropped"]
        reply(data, addr)
        steps.handled(int(data.split()[1]), server.counters["replies_dropped"] == dropped)

    server._reply = replied
    return steps.open(cfg, **overrides)


def still_udp_clocks(monkeypatch: Any) -> None:
    """Every udp rig this process opens through :func:`scp.rig.config.open_rig` (the CLI
    run in-process included) gets a :class:`SteppedClock` that nobody steps, unless given a
    clock: for tests whose gateway drops no reply and whose tracker never goes quiet."""
    from scp.rig.udp import UdpRig

    opened = UdpRig.from_config.__func__

    def from_config(cls: type, cfg: Any, **overrides: Any) -> Any:
        overrides.setdefault("clock", SteppedClock())
        return opened(cls, cfg, **overrides)

    monkeypatch.setattr(UdpRig, "from_config", classmethod(from_config))


class Lockstep:
    """A udp rig's waits for replies in lockstep with its gateway: the gateway reports each
    line it handled (:meth:`handled`: the sequence number, and whether it replied); a try
    whose reply was not sent ends at once as a timeout, one whose reply was sent waits for
    it (on a clock that stands still). So retries happen for lost replies, and only then,
    however busy the machine. The product's retry and vent logic runs unchanged; only the
    wait of one try (``UdpRig._wait_reply``) is replaced."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._events: dict[int, list[bool]] = {}
        self._consumed: dict[int, int] = {}

    def handled(self, seq: int, replied: bool) -> None:
        with self._cv:
            self._events.setdefault(seq, []).append(replied)
            self._cv.notify_all()

    def open(self, cfg: RigConfig, clock: Any, **overrides: Any) -> GuardedRig:
        """Open the udp rig ``cfg`` describes, as :func:`scp.rig.config.open_rig` does, with
        its reply waits in lockstep."""
        from scp.rig.udp import UdpRig, UdpSettings

        with self._cv:   # a new rig numbers its lines from 1 again
            self._events.clear()
            self._consumed.clear()
        sec = {**(cfg.section or {}), **overrides}
        settings = UdpSettings.from_section(sec, list(cfg.sensors), len(cfg.actuators),
                                            cfg.path)
        rig = UdpRig(cfg, settings, clock)
        wait_reply = rig._wait_reply

        def in_lockstep(seq: int, timeout: float) -> Any:
            with self._cv:
                k = self._consumed.get(seq, 0)
                self._consumed[seq] = k + 1
                self._cv.wait_for(lambda: len(self._events.get(seq, ())) > k,
                                  timeout=SteppedClock.HANG_S)
                events = self._events.get(seq, [])
            if len(events) <= k or not events[k]:    # dropped (or a hang): a timeout
                return None
            return wait_reply(seq, timeout)

        rig._wait_reply = in_lockstep
        rig.open()
        return GuardedRig(rig, cfg.p_min, cfg.p_max, cfg.hardware_max, cfg)


def wait_for(cond: Callable[[], bool], timeout: float = 120.0) -> bool:
    """Poll until ``cond()`` holds (True) or ``timeout`` wall seconds pass (its last value).
    Only for conditions that must come true: the bound keeps a broken test from hanging,
    it is no margin a loaded machine could miss (it used to be 3 s)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


class SteppedClock:
    """A wall clock for :class:`scp.rig.udp.UdpRig` (``open_udp(..., clock=c)``) that stands
    still until the test calls :meth:`step`: the rig's watchdog, ack and age limits then
    expire when the test says, never because the machine was busy. Its one tie to real time
    is a hang guard: HANG_S (1800) real seconds after it was made it jumps far ahead, so
    every wait on it ends and the test fails instead of hanging the suite."""

    HANG_S = 1800.0

    def __init__(self) -> None:
        self.t = 0.0
        self.reads = 0          # how often the rig has looked at it (a sign it decided)
        self._made = time.monotonic()

    def __call__(self) -> float:
        self.reads += 1
        if time.monotonic() - self._made > self.HANG_S:
            return self.t + 1e9
        return self.t

    def step(self, seconds: float) -> None:
        self.t += seconds


class HeldReceiver:
    """Holds a UdpRig's receiver thread before its next ``recvfrom`` (a process that gets
    no CPU on a busy machine) from :meth:`hold` until ``let_go`` is set; datagrams queue in
    its socket meanwhile. Undone by ``monkeypatch`` at the end of the test."""

    def __init__(self, inner: Any, monkeypatch: Any) -> None:
        import scp.rig.udp as udp_module

        self.held, self.let_go, self._hold = (threading.Event() for _ in range(3))
        receiver, held, let_go, on = inner._thread, self.held, self.let_go, self._hold

        class Descheduled:
            @staticmethod
            def select(*args: Any) -> Any:
                if on.is_set() and threading.current_thread() is receiver:
                    held.set()
                    let_go.wait()
                return select.select(*args)

        monkeypatch.setattr(udp_module, "select", Descheduled)

    def hold(self) -> None:
        """Hold the receiver; returns once it is held."""
        self._hold.set()
        assert wait_for(self.held.is_set), "the receiver never came round to its socket"


def check_against_truth(samples: Samples, rec: Recorder, atol: float = 6e-4) -> None:
    """Every frame received is exactly a frame the simulator emitted (within the wire's
    3 decimals): nothing foreign, shifted, stale-duplicated or mixed between sensors."""
    assert len(samples) > 0
    assert np.all(np.diff(samples.t) > 0), "frames out of order or duplicated"
    for t, pose in zip(samples.t, samples.pose, strict=True):
        truth = rec.emitted.get(rec.key(t))
        assert truth is not None, f"frame at t={t} was never emitted"
        np.testing.assert_allclose(pose, truth, atol=atol, rtol=0)
