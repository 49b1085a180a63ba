"""Issue 11, item 2: stale and jumping tracker times.

Only a fresh, accepted pose frame feeds the watchdog; a time that steps back or ahead of its
sensor's stream by more than ``udp.max_time_jump_s`` is a tracker fault (RigFault, vented);
a trial a faulty tracker left without samples is marked in the journal and re-run on resume.
A hand-driven relay on 127.0.0.1 plays the tracker and the gateway (no acks).
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from scp.errors import RigFault
from scp.rig.config import open_rig
from scp.rig.wire import PoseFormat
from tests.udp_helpers import HeldReceiver, SteppedClock, udp_config, wait_for

POSE = np.array([[1.0, 1, 200, 0, 0, 0], [2, 3, 150, 0, 1, 0]])


class Relay:
    """Tracker relay + blind gateway on one socket."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.address = self.sock.getsockname()
        self.fmt = PoseFormat(sensors=("tip1", "tip2"))
        self.client = None
        self.received: list[bytes] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()

    def send(self, t: float, sensors=("tip1", "tip2")) -> None:
        lines = [self.fmt.format(s, t, POSE[i]) for i, s in enumerate(("tip1", "tip2"))
                 if s in sensors]
        self.sock.sendto(("\n".join(lines) + "\n").encode(), self.client)

    def _listen(self) -> None:
        self.sock.settimeout(0.05)
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            with self._lock:
                if self.client is None:
                    self.client = addr
                self.received.extend(data.splitlines())

    def commands(self) -> list[list[float]]:
        """The pressure command lines received (session hello/bye lines left out)."""
        with self._lock:
            lines = [ln.split() for ln in self.received]
        return [[float(v) for v in tok[1:]] for tok in lines
                if len(tok) == 7 and b"hello" not in tok and b"bye" not in tok]

    def vents(self) -> int:
        return sum(1 for p in self.commands() if not any(p))

    def stream(self, times, period: float = 0.005) -> threading.Thread:
        def run() -> None:
            for t in times:
                if self._stop.is_set():
                    return
                self.send(t)
                time.sleep(period)
        th = threading.Thread(target=run, daemon=True)
        th.start()
        return th

    def __enter__(self) -> Relay:
        self._listener = threading.Thread(target=self._listen, daemon=True)
        self._listener.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._listener.join()      # it sees the stop within its 0.05 s socket timeout
        self.sock.close()


def open_relay_rig(relay: Relay, **kw):
    kw.setdefault("watchdog_s", 0.4)
    opener = threading.Thread(target=lambda: (wait_for(lambda: relay.client is not None),
                                              relay.send(0.01)), daemon=True)
    opener.start()
    rig = open_rig(udp_config({"ack": False}), listen=("127.0.0.1", 0), gateway=relay.address,
                   tracker_source=relay.address, max_age_s=5.0, **kw)
    opener.join()
    return rig


def _healthy_start(relay: Relay, rig) -> None:
    relay.stream([k / 100 for k in range(2, 40)], period=0.001).join()
    s = rig.read(0.3)
    assert len(s) >= 25


def test_a_relay_restarting_its_clock_is_a_fault_not_a_quiet_watchdog() -> None:
    """Before: the restarted (stale) times fed the watchdog, so the read hung for as long
    as they came (here 3 s) and then faulted as a silence, not as a clock jump."""
    with Relay() as relay:
        rig = open_relay_rig(relay)
        with pytest.raises(RigFault, match=r"tracker time jump: a pose line of tip\d from "
                                           r"127\.0\.0\.1:\d+ has t = 0\.0\d+ s, -2\.9\d+ s"):
            with rig:
                _healthy_start(relay, rig)
                relay.stream([k / 100 for k in range(40, 300)], period=0.001).join()
                assert len(rig.read(2.5)) > 200       # the real stream, delivered; it stalls
                # and the relay restarts its clock: times from 0 again, for up to 60 s
                feeder = relay.stream([k / 100 for k in range(1, 12000)], period=0.005)
                try:
                    rig.read(1.0)
                finally:
                    restarting = feeder.is_alive()
                    relay._stop.set()
                    feeder.join()
        assert restarting     # the fault came from the restarted clock, not from a silence
        assert rig.inner.stats()["time_jumps"] >= 1
        assert wait_for(lambda: relay.vents() >= 2)      # the read vented, and the guard


def test_stale_times_within_the_bound_do_not_feed_the_watchdog() -> None:
    """A relay repeating an already delivered time: before, every line counted as 'heard'
    and the watchdog stayed quiet for as long as they came."""
    with Relay() as relay:
        rig = open_relay_rig(relay)
        with pytest.raises(RigFault, match=r"tracker watchdog: no fresh pose frame from "
                                           r"127\.0\.0\.1:\d+ for 0\.\d+ s \(limit 0\.4 s\); "
                                           r"the rig was vented \(\d+ valid pose lines, "
                                           r"[1-9]\d* stale"):
            with rig:
                _healthy_start(relay, rig)
                feeder = relay.stream([0.2] * 12000, period=0.005)  # up to 60 s of one time
                try:
                    rig.read(1.0)
                finally:
                    repeating = feeder.is_alive()
                    relay._stop.set()
                    feeder.join()
        assert repeating      # it fired while the stale time still came
        assert rig.inner.stats()["watchdog_faults"] == 1
        assert wait_for(lambda: relay.vents() >= 2)


def _read_while(rig, feed, seconds: float, seen: dict) -> None:
    """``rig.read(seconds)`` while ``feed(stop)`` runs in a thread; ``seen["feeding"]``: whether
    the feeder was still running when the read ended or faulted (it faulted because of the
    feed, not because the feed ended)."""
    stop = threading.Event()
    th = threading.Thread(target=feed, args=(stop,), daemon=True)
    th.start()
    try:
        rig.read(seconds)
    finally:
        seen["feeding"] = th.is_alive()
        stop.set()
        th.join()


def _replaying_relay_vents_the_rig(times) -> None:
    """A relay sends ``times`` (cycled) as fast as a real one would, for up to 60 s: the read
    must fault as a watchdog silence and the rig be vented while the relay is still at it."""
    with Relay() as relay:
        rig = open_relay_rig(relay)
        seen: dict = {}

        def replay(stop: threading.Event) -> None:
            end = time.monotonic() + 60.0
            while not stop.is_set() and time.monotonic() < end:
                for t in times:
                    relay.send(t)
                    time.sleep(0.002)
        with pytest.raises(RigFault, match=r"tracker watchdog: no fresh pose frame from "
                                           r"127\.0\.0\.1:\d+ for \d+\.\d+ s \(limit 0\.4 s\); "
                                           r"the rig was vented \(.* [1-9]\d* frames with no "
                                           r"new time"):
            with rig:
                _healthy_start(relay, rig)
                _read_while(rig, replay, 5.0, seen)
        assert seen["feeding"]       # vented because of the replay, not because the relay stopped
        assert rig.inner.stats()["watchdog_faults"] == 1
        assert wait_for(lambda: relay.vents() >= 2)      # the read vented, and the guard


def test_poses_waiting_in_a_descheduled_readers_socket_are_no_silence(monkeypatch) -> None:
    """Issue 20: the receiver thread gets no CPU for longer than the watchdog (a busy
    machine) while the tracker streams on; then the read runs. Before, it saw the silence
    since the last frame it had parsed and vented at once, with the poses queued in its own
    socket: a starved reader taken for a silent tracker. The rig's clock is stepped by hand
    (twice the watchdog passes while the receiver is held), and the receiver is let go once
    the read has judged that silence: nothing here depends on how fast anything ran."""
    clock = SteppedClock()
    with Relay() as relay:
        rig = open_relay_rig(relay, pace=False, clock=clock)
        with rig:
            _healthy_start(relay, rig)
            inner = rig.inner
            receiver = HeldReceiver(inner, monkeypatch)
            judged, verdicts = inner._silence_is_the_trackers, []

            def judge(*args):
                verdicts.append(judged(*args))
                receiver.let_go.set()           # the receiver gets the CPU back
                return verdicts[-1]

            monkeypatch.setattr(inner, "_silence_is_the_trackers", judge)
            receiver.hold()
            # the tracker streams on into the socket: 1.6 s of frames, unread
            relay.stream([k / 100 for k in range(40, 200)], period=0.001).join()
            clock.step(2.5 * inner.settings.watchdog_s)
            assert inner._silence() > 2 * inner.settings.watchdog_s
            try:
                s = rig.read(1.0)
            finally:
                receiver.let_go.set()
            assert verdicts and not verdicts[0]    # a silence judged: not the tracker's
            assert len(s) > 50 and inner.stats().get("watchdog_faults", 0) == 0


def test_a_relay_freezing_one_time_ahead_of_the_reader_vents_the_rig() -> None:
    """Issue 20: a relay repeating one pose time not yet delivered. Before, each repeat
    completed a frame anew and reset the watchdog: the read blocked for as long as the relay
    repeated (72 s in the report), the gateway left at pressure."""
    _replaying_relay_vents_the_rig([0.5])


def test_a_relay_replaying_its_last_times_vents_the_rig() -> None:
    """Issue 20: a relay replaying the last 0.3 s of times, over and over."""
    _replaying_relay_vents_the_rig([k / 100 for k in range(40, 70)])


def test_one_sensor_alone_does_not_feed_the_watchdog() -> None:
    """Lines of one sensor never make a frame: the watchdog fires (before, they fed it)."""
    seen: dict = {}
    with Relay() as relay:
        rig = open_relay_rig(relay)
        with pytest.raises(RigFault, match="tracker watchdog: no fresh pose frame"):
            with rig:
                _healthy_start(relay, rig)

                def tip1_only(stop: threading.Event) -> None:
                    for k in range(40, 15000):
                        if stop.is_set():
                            return
                        relay.send(k / 100, sensors=("tip1",))
                        time.sleep(0.004)
                _read_while(rig, tip1_only, 1.0, seen)
        assert seen["feeding"]        # it fired while tip1 still talked


def test_one_far_future_line_is_a_fault_and_commands_are_refused() -> None:
    """Before: one line at t + 1000 s made every read return at once with nothing in it,
    so the following trials timed out 'unsettled' and were journaled as done."""
    with Relay() as relay:
        rig = open_relay_rig(relay)
        inner = rig.inner
        with pytest.raises(RigFault, match=r"tracker time jump: a pose line of tip1 .* "
                                           r"\+1000\.\d+ s from that sensor's stream \(limit "
                                           r"1 s, udp\.max_time_jump_s\); the rig was vented"):
            with rig:
                _healthy_start(relay, rig)
                relay.send(1000.4, sensors=("tip1",))
                assert wait_for(lambda: inner.stats().get("time_jumps", 0) == 1)
                n_vents = relay.vents()
                relay.stream([k / 100 for k in range(40, 200)])
                try:
                    rig.command([100, 0, 0, 0, 0, 0])
                finally:
                    assert wait_for(lambda: relay.vents() > n_vents)
        # the refused command never went out: the only lines are vents
        assert relay.commands() and not any(any(p) for p in relay.commands())


def test_normal_jitter_lost_and_reordered_lines_are_not_jumps() -> None:
    with Relay() as relay:
        with open_relay_rig(relay) as rig:
            _healthy_start(relay, rig)
            ts = [k / 100 for k in range(40, 140) if k % 7]     # lost frames
            ts[10], ts[11] = ts[11], ts[10]                      # one reordered pair
            ts.insert(30, ts[29] + 0.9)                          # a gap just inside the bound
            relay.stream(ts, period=0.002).join()
            s = rig.read(0.5)
            assert len(s) > 30
            assert rig.inner.stats().get("time_jumps", 0) == 0


# ---------------------------------------------------------------- the sweep journal
class StarvedRig:
    """The sweep's fake rig (tests/test_sweep.py) whose tracker goes quiet for the trials
    in ``starve`` (numbered by command): reads advance the clock and return nothing, as the
    udp rig did after a far-future pose time."""

    def __init__(self, starve, **kw):
        from tests.test_sweep import FakeRig

        self.rig = FakeRig(**kw)
        self.starve = set(starve)
        self.actuators, self.sensors, self.identity = (self.rig.actuators, self.rig.sensors,
                                                       self.rig.identity)

    def __getattr__(self, name):
        return getattr(self.rig, name)

    def command(self, p):
        self.rig.command(p)

    def vent(self):
        self.rig.vent()

    def read(self, d):
        s = self.rig.read(d)
        if self.rig.n_commands - 1 in self.starve and self.rig.history[-1][0] == "command":
            return type(s).empty(len(self.sensors))
        return s


def test_a_trial_starved_by_the_tracker_is_a_fault_and_is_rerun_on_resume(tmp_path) -> None:
    """Before: the starved trials were journaled as unsettled and counted done, so resume
    never re-ran them and the dataset lost their configurations."""
    from scp.acquire.journal import Journal
    from tests.test_sweep import CONFIGS, run

    with pytest.raises(RigFault, match=r"tracker fault: trial \d+ timed out with poses for "
                                       r"only 0% of its 6\.\d s; the trial will be re-run on "
                                       r"resume"):
        run(tmp_path, StarvedRig({7}), repeats=2)
    jdir = tmp_path / "ds.parquet.journal"
    j = Journal.open_existing(jdir)
    faulty = [r for r in j.records if r.get("tracker_fault")]
    assert len(faulty) == 1 and not faulty[0]["settled"]
    assert faulty[0]["trial_id"] not in j.done_ids()
    assert len(j.done_ids()) == 7
    j.close()
    run(tmp_path, StarvedRig(set()), repeats=2)        # resume on a healthy tracker
    j = Journal.open_existing(jdir)
    trials = j.trials()
    assert sorted(r["trial_id"] for r in trials) == list(range(2 * len(CONFIGS)))
    assert all(r["settled"] and not r["tracker_fault"] for r in trials)
    assert faulty[0]["trial_id"] in {r["trial_id"] for r in trials}
    j.close()


class LateReaderRig(StarvedRig):
    """As StarvedRig, but the poses of the starved trials came and this process read them
    too late: the rig says so in ``reader_losses`` (as UdpRig does)."""

    def __init__(self, starve, **kw):
        super().__init__(starve, **kw)
        self.lost = 0

    def read(self, d):
        s = super().read(d)
        if len(s) == 0:
            self.lost += max(1, int(d * 100))
        return s

    def reader_losses(self) -> int:
        return self.lost


def test_a_starved_reader_is_told_from_a_silent_tracker(tmp_path) -> None:
    """Issue 20: the same starved trial, but the rig lost the poses by reading late (a busy
    machine): the fault says so, and the trial is still re-run on resume."""
    from scp.acquire.journal import Journal
    from tests.test_sweep import run

    with pytest.raises(RigFault, match=r"^reader starved: trial \d+ timed out with poses for "
                                       r"only 0% of its 6\.\d s, and this process lost \d+ "
                                       r"poses the tracker sent by reading them too late"):
        run(tmp_path, LateReaderRig({3}), repeats=1)
    j = Journal.open_existing(tmp_path / "ds.parquet.journal")
    faulty = [r for r in j.records if r.get("tracker_fault")]
    j.close()
    assert len(faulty) == 1 and faulty[0]["trial_id"] not in j.done_ids()


def test_pose_coverage_of_unbroken_lossy_and_empty_streams() -> None:
    from scp.acquire.runner import pose_coverage

    t = np.arange(0, 6, 0.01)
    assert pose_coverage(t, 6.0) == pytest.approx(1.0, abs=0.01)
    assert pose_coverage(t[np.arange(len(t)) % 5 != 0], 6.0) == pytest.approx(0.8, abs=0.01)
    assert pose_coverage(t[:2], 6.0) < 0.01 and pose_coverage(t[:0], 6.0) == 0.0


# ---------------------------------------------------------------- through scp serve
@pytest.mark.parametrize(("faults", "fragment"), [
    ({"jump_after_s": 1.0, "jump_s": 1000.0}, r"tip1 .* \+1000\.\d+ s from"),
    ({"jump_after_s": 1.0, "jump_s": -50.0, "jump_once": False}, r"tip\d .* -49\.9\d+ s from"),
])
def test_served_time_jumps_fault_and_vent(faults, fragment) -> None:
    from scp.rig.serve import Faults
    from tests.udp_helpers import open_udp, served

    with served(Faults(**faults)) as (server, rec):
        rig = open_udp(server, watchdog_s=2.0)
        with pytest.raises(RigFault, match=r"tracker time jump: a pose line of " + fragment):
            with rig:
                rig.command([200.0, 0, 0, 0, 0, 0])
                for _ in range(40):
                    rig.read(0.25)
        assert wait_for(rec.vented)
        assert not np.any(rec.inner.setpoint)
        assert rig.inner.stats()["time_jumps"] >= 1
