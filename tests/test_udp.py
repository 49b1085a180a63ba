"""The udp rig against the simulator served over loopback, with real sockets and faults.

Every test uses ephemeral ports on 127.0.0.1, so runs in parallel never collide.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scp.errors import InputError, RigFault, SafetyError
from scp.rig.guard import GuardedRig
from scp.rig.serve import PACE_LEAD_S, Faults, RigServer, parse_speed
from scp.rig.sim import SimRig
from scp.rig.udp import UdpRig, UdpSettings, parse_address
from scp.rig.wire import CommandFormat, PoseFormat
from tests.conftest import interruptible
from tests.udp_helpers import (
    LOOPBACK_YAML,
    ROOT,
    SIM_YAML,
    HeldReceiver,
    Recorder,
    SteppedClock,
    check_against_truth,
    open_udp,
    served,
    sim_config,
    udp_config,
    wait_for,
)

P = np.array([250.0, 0.0, 0.0, 150.0, 0.0, 0.0])
SCP = [sys.executable, "-m", "scp.cli"]


def ends_vented(server: RigServer, rec) -> None:
    """The served simulator's last command came from the client and was a vent."""
    assert wait_for(rec.vented), f"last command {rec.commands[-1:]}"
    assert not np.any(rec.inner.setpoint)
    assert server.counters["vents"] >= 1


# ---------------------------------------------------------------- the happy path
def test_stream_and_command_round_trip() -> None:
    with served() as (server, rec):
        with open_udp(server) as rig:
            inner: UdpRig = rig.inner
            s = rig.read(1.0)
            assert 95 <= len(s) <= 101          # 100 Hz for 1 s, minus nothing on loopback
            assert s.pose.shape[1:] == (2, 6)
            np.testing.assert_allclose(np.diff(s.t), 0.01, atol=1e-6)
            check_against_truth(s, rec)
            t_before = rig.now()
            rig.command(P)
            assert wait_for(lambda: len(rec.commands) >= 2)
            t_applied, p_applied = rec.commands[-1]
            np.testing.assert_allclose(p_applied, P)
            s = rig.read(3.0)
            check_against_truth(s, rec)
            # no frame from before the command took effect is ever returned
            assert s.t[0] > t_applied >= t_before
            # the arm moved, and settled near the simulator's own equilibrium
            tip_end = s.pose[-50:, 1, :3].mean(axis=0)
            eq = rec.inner.equilibrium(P)[1, :3]
            assert np.linalg.norm(tip_end - s.pose[0, 1, :3]) > 5.0
            assert np.linalg.norm(tip_end - eq) < 3.0
            st = inner.stats()
            assert st["acks"] == 2 and st.get("naks", 0) == 0 and st.get("retries", 0) == 0
            assert st["malformed"] == 0 and st.get("foreign_datagrams", 0) == 0
        ends_vented(server, rec)
        assert server.counters["applied"] == 3       # vent at open, P, vent at exit
        assert server.counters["refused"] == 0


def test_now_is_where_the_next_read_starts_even_when_the_caller_lags() -> None:
    """As on the simulator: command, t_cmd = now(), read -> every frame is after t_cmd and
    after the command took effect, however long the caller dawdled before commanding."""
    with served(speed=4.0) as (server, rec):
        with open_udp(server) as rig:
            for k in range(4):
                rig.read(0.3)
                at_lead(server, rec, rig)              # frames pile up unread, as far as they may
                rig.command(P * (k % 2))
                t_cmd = rig.now()
                t_applied = rec.commands[-1][0]
                assert t_cmd >= t_applied - 1e-6     # the ack carries 6 decimals
                s = rig.read(0.3)
                assert s.t[0] > t_cmd and s.t[0] - t_cmd < 0.02
                check_against_truth(s, rec)
        ends_vented(server, rec)


def at_lead(server: RigServer, rec, rig) -> None:
    """Wait (no clock) until the paced server stands at its lead, PACE_LEAD_S rig seconds
    beyond the last read it was told of; then check that it is no further than that ahead
    of the reader."""
    assert wait_for(lambda: float(rec.now()) >= server._paced_to + PACE_LEAD_S - 1e-6), \
        (float(rec.now()), server._paced_to)
    assert float(rec.now()) <= rig.now() + PACE_LEAD_S + 1e-6


def test_a_reader_slower_than_a_fast_stream_loses_no_pose() -> None:
    """Issue 20, the cause of the starved sweeps: at speed 40 a reader that is away 0.6 s of
    wall between reads of 0.25 rig s (a process descheduled on a busy machine) fell 24 rig s
    behind the stream each time; frames that waited past max_age_s were skipped, and a dense
    stream overflows the socket buffer (a gap the sweep calls a time jump, or a trial with
    poses for 4 % of its time). Paced (udp.pace in the loopback config), the server runs at
    most PACE_LEAD_S ahead of the reader: every frame of every read, back to back."""
    with served(speed=40.0) as (server, rec):
        with open_udp(server) as rig:
            at_lead(server, rec, rig)          # slow to start: paced from the opening on
            rig.command(P)
            parts = []
            for _ in range(6):
                parts.append(rig.read(0.25))
                at_lead(server, rec, rig)      # the reader is away until the stream waits for it
            t = np.concatenate([p.t for p in parts])
            np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-6)   # no gap, no skip
            check_against_truth(parts[-1], rec)
            assert rig.inner.stats()["read_lines"] >= 1
            assert rig.inner.reader_losses() == 0
        ends_vented(server, rec)
        assert server.counters["read_lines"] >= 1


def test_a_reader_that_comes_late_to_a_free_running_stream_counts_what_it_lost() -> None:
    """Unpaced (a real tracker does not wait), the frames that waited past max_age_s are
    skipped, and counted as this process's losses, not the tracker's silence."""
    clock = SteppedClock()
    with served(speed=40.0) as (server, rec):
        with open_udp(server, pace=False, max_age_s=0.2, clock=clock) as rig:
            inner: UdpRig = rig.inner
            rig.read(0.25)
            # the stream runs on: frames beyond this read arrive and wait unread ...
            assert wait_for(lambda: any(f[0] > rig.now() + 0.1 for f in list(inner._frames)))
            clock.step(1.0)            # ... while the reader is away 1 s (its clock says so)
            rig.read(0.25)
            assert inner.reader_losses() >= inner.stats()["late"] > 0


def test_a_client_that_does_not_pace_gets_the_free_running_stream() -> None:
    """A controller written for a real rig (no 'read' lines) is streamed to at speed."""
    with served(speed=40.0) as (server, rec):
        with open_udp(server, pace=False) as rig:
            rig.read(0.25)
            assert wait_for(lambda: float(rec.now()) > rig.now() + 10 * PACE_LEAD_S)
            assert not rig.inner.stats().get("read_lines")
        assert not server.counters.get("read_lines")


def test_formats_are_configurable_end_to_end() -> None:
    """cm, whitespace, numeric sensor ids, reordered fields and quaternions on the wire."""
    section = {"pose": {"fields": ["t", "sensor", "qw", "qx", "qy", "qz", "x", "y", "z"],
                        "separator": "whitespace", "sensor_ids": {"1": "tip1", "2": "tip2"},
                        "position_unit": "cm", "angles": "quaternion", "decimals": 4},
               "command": {"separator": ",", "pressure_unit": "bar", "decimals": 4}}
    cfg = udp_config(section)
    settings = UdpSettings.from_section(cfg.section, cfg.sensors, 6, cfg.path)
    with served(pose_format=settings.pose, command_format=settings.command) as (server, rec):
        with open_udp(server, cfg=cfg) as rig:
            rig.command(P)
            s = rig.read(1.0)
            check_against_truth(s, rec, atol=2e-3)
            assert np.allclose(rec.commands[-1][1], P)


# ---------------------------------------------------------------- faults
def test_twenty_percent_packet_loss() -> None:
    with served(Faults(loss=0.2)) as (server, rec):
        with open_udp(server) as rig:
            rig.command(P)
            s = rig.read(4.0)
            check_against_truth(s, rec)
            assert 0.70 * 400 <= len(s) <= 0.90 * 400
            assert server.counters["lost"] > 50
            gaps = np.diff(s.t)
            assert gaps.max() > 0.015          # the losses are visible as gaps, not filled
        ends_vented(server, rec)


def test_reordered_datagrams_are_sorted_or_dropped_never_misplaced() -> None:
    with served(Faults(reorder=0.3)) as (server, rec):
        with open_udp(server) as rig:
            rig.command(P)
            blocks = [rig.read(0.2) for _ in range(15)]
            ts = np.concatenate([b.t for b in blocks])
            assert np.all(np.diff(ts) > 0)     # across reads too: time never goes back
            for b in blocks:
                check_against_truth(b, rec)
            assert len(ts) >= 0.9 * 300
            assert server.counters["reordered"] > 30
        ends_vented(server, rec)


def test_garbage_lines_are_counted_and_dropped() -> None:
    with served(Faults(garbage=0.3)) as (server, rec):
        with open_udp(server) as rig:
            s = rig.read(2.0)
            check_against_truth(s, rec)
            assert len(s) >= 195
            inner: UdpRig = rig.inner
            sent = server.counters["garbage"]
            assert sent > 30
            # every garbage line is counted once, under its reason; none becomes a sample
            assert wait_for(lambda: inner.wire.rejected == server.counters["garbage"])
            st = inner.stats()
            assert st["malformed"] > 0 and st["unknown_sensor"] > 0 and st["out_of_range"] > 0
        ends_vented(server, rec)


@pytest.mark.parametrize("pace", [True, False])
def test_stalled_stream_trips_the_watchdog_and_vents(pace: bool) -> None:
    """A tracker that goes quiet vents the rig within the watchdog's timeout, paced or not
    (paced, the silence counts from the start of the read at the latest: the stall here
    begins while the reader is away)."""
    with served(Faults(stall_after_s=1.5)) as (server, rec):
        rig = open_udp(server, watchdog_s=0.3, pace=pace, clock=time.monotonic)  # expiry
        with pytest.raises(RigFault, match=r"tracker watchdog: no fresh pose frame from "
                                           r"127\.0\.0\.1:\d+ for 0\.\d+ s \(limit 0\.3 s\); "
                                           r"the rig was vented"):
            with rig:
                rig.command(P)
                rig.read(0.5)
                assert pace or wait_for(lambda: server.counters["frames_stalled"] > 0)
                rig.read(5.0)
        assert rig.inner.stats()["watchdog_faults"] == 1
        ends_vented(server, rec)
        assert server.counters["frames_stalled"] > 0


def test_sender_on_another_port_is_ignored() -> None:
    with served(Faults(intruder=0.5)) as (server, rec):
        with open_udp(server) as rig:
            s = rig.read(2.0)
            check_against_truth(s, rec)          # the shifted intruder frames never got in
            inner: UdpRig = rig.inner
            assert server.counters["intruder_frames"] > 50
            assert wait_for(lambda: inner.stats()["foreign_datagrams"]
                            == server.counters["intruder_frames"])
        ends_vented(server, rec)


def test_poses_only_from_another_port_fail_to_open_and_vent() -> None:
    with served(Faults(other_port=True)) as (server, rec):
        with pytest.raises(RigFault, match=r"no pose from tracker 127\.0\.0\.1:\d+ .* "
                                           r"within 0\.5 s .*[1-9]\d* datagrams from other "
                                           r"senders ignored"):
            open_udp(server, connect_timeout_s=0.5, clock=time.monotonic)   # expiry
        ends_vented(server, rec)   # the vent sent on opening reached the gateway


def test_a_gateway_with_a_fixed_controller_ignores_other_senders() -> None:
    with served() as (server, rec):
        with open_udp(server) as rig:
            server.send_to = rig.inner.address       # as `scp serve --send-to`
            rig.command(P)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind(("127.0.0.1", 0))
                sock.sendto(b"900 0 0 0 0 0 300\n", server.address)
                assert wait_for(lambda: server.counters["foreign_commands"] == 1)
            finally:
                sock.close()
            np.testing.assert_allclose(rec.inner.setpoint, P)   # not obeyed
            check_against_truth(rig.read(0.5), rec)
        ends_vented(server, rec)


def test_over_limit_command_is_refused_by_the_guard_before_sending() -> None:
    with served() as (server, rec):
        with open_udp(server) as rig:
            rig.command(P)
            with pytest.raises(SafetyError, match="p2 = 550 kPa is outside"):
                rig.command([0, 550, 0, 0, 0, 0])
            assert wait_for(rec.vented)                       # the guard vented at once
        ends_vented(server, rec)
        assert max(float(p.max()) for _, p in rec.commands) == 250.0   # 550 never sent
        assert server.counters["refused"] == 0


def test_over_limit_command_sent_raw_is_refused_by_the_gateway() -> None:
    with served() as (server, rec):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(300)                # a hang bound
        try:
            sock.sendto(b"41 100 0 0 0 0 0\n", server.address)
            assert sock.recvfrom(4096)[0].startswith(b"ack 41 ")
            assert wait_for(lambda: rec.inner.setpoint[0] == 100)
            sock.sendto(b"42 100 0 0 600.5 0 0\n", server.address)
            reply = b""
            while not reply.startswith(b"nak"):          # poses stream to us meanwhile
                reply = sock.recvfrom(4096)[0]
            assert reply.startswith(b"nak 42 ") and b"p4 = 600.5 kPa is outside" in reply
            assert server.counters["refused"] == 1
            assert not np.any(rec.inner.setpoint)           # the gateway vented
            sock.sendto(b"43 1e3 0 0 0 0 0 0\n", server.address)   # wrong arity: malformed
            assert wait_for(lambda: server.counters["malformed_commands"] == 1)
        finally:
            sock.close()


def test_gateway_limits_protect_a_misconfigured_rig() -> None:
    """The rig config allows 600 kPa, the served rig 500: the gateway refuses, scp faults
    (exit 1 in the CLI) and vents."""
    cfg = udp_config(p_max=np.full(6, 600.0))
    with served() as (server, rec):
        with pytest.raises(RigFault, match=r"gateway 127\.0\.0\.1:\d+ refused command \d+: "
                                           r"refused pressure command: p1 = 550"):
            with open_udp(server, cfg=cfg) as rig:
                rig.command(P)
                rig.command([550, 0, 0, 0, 0, 0])
        ends_vented(server, rec)
        assert server.counters["refused"] == 1


def test_a_datagram_held_back_for_reordering_never_reaches_the_next_client() -> None:
    """Issue 20, found under load: a paced server stopped with a reordered datagram held
    back, its client said bye, and the held frame went to the next client after its first
    frames: 'tracker time jump ... -7.240 s from that sensor's stream'."""
    with served(Faults(reorder=1.0), speed=40.0) as (server, rec):
        for _ in range(4):
            with open_udp(server) as rig:
                rig.read(1.0)
            assert wait_for(lambda: server.client is None)
            assert server._held is None
            assert rig.inner.stats().get("time_jumps", 0) == 0


def test_lost_acks_are_retried_without_reapplying() -> None:
    with served(Faults(ack_loss=0.5), seed=3) as (server, rec):
        with open_udp(server, lockstep=True, retries=10, ack_timeout_s=0.05) as rig:
            inner: UdpRig = rig.inner
            for k in range(8):
                rig.command(P * (k + 1) / 8)
            assert inner.stats()["retries"] > 0
            assert server.counters["duplicate_commands"] > 0
            # each distinct command was applied once, in order
            applied = [p for _, p in rec.commands][1:]
            assert len(applied) == 8
            np.testing.assert_allclose(applied[-1], P)
        ends_vented(server, rec)


class SlowSim:
    """The simulator at ``wall_per_rig_s`` wall seconds per rig second (a loaded machine)."""

    def __init__(self, rig, wall_per_rig_s: float):
        self.inner, self.wall_per_rig_s = rig, wall_per_rig_s
        self.blocks: list[float] = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def read(self, duration_s: float):
        self.blocks.append(duration_s)
        time.sleep(duration_s * self.wall_per_rig_s)
        return self.inner.read(duration_s)


def test_a_slow_simulator_at_high_speed_still_answers_every_command_promptly() -> None:
    """The server reads commands between blocks no longer than BLOCK_WALL_S of wall time,
    whatever the speed: at speed 200 a block used to be 3.2 rig s (1.6 s of wall here),
    past the client's 4 x 0.25 s of tries. Checked on the blocks the server simulated (rig
    seconds), not on a wall-clock margin."""
    from scp.rig.serve import BLOCK_WALL_S

    cfg = sim_config()
    rec = Recorder(SimRig.from_config(cfg, seed=1))
    slow = SlowSim(rec, wall_per_rig_s=0.5)
    server = RigServer(GuardedRig(slow, cfg.p_min, cfg.p_max, cfg.hardware_max),
                       listen=("127.0.0.1", 0), speed=200.0, seed=1).start()
    try:
        with open_udp(server) as rig:
            rig.read(0.5)
            for k in range(6):
                rig.command(P * (k + 1) / 6)
                rig.read(0.2)
        # after the first block (0.05 rig s, the cost is not known before it), none is
        # longer than BLOCK_WALL_S of wall at the measured 0.5 wall s per rig s
        assert len(slow.blocks) > 10
        assert max(slow.blocks[1:]) * 0.5 <= BLOCK_WALL_S * 1.01, max(slow.blocks)
    finally:
        server.close()
    assert server.error is None
    assert [p for _, p in rec.commands][-1].sum() == 0     # vented on exit


def test_an_ack_behind_this_processs_own_backlog_is_still_read(monkeypatch) -> None:
    """The receiver is held (a process starved on a busy machine) while the stream runs on
    and a command goes out: the ack arrives in time but waits in the socket behind a backlog
    of pose datagrams. The 0.4 s timeout is the gateway's, so the try lasts until the socket
    is drained (before: 'did not acknowledge ... after 1 tries of 0.4 s'). The rig's clock is
    stepped by hand past the timeout with the ack in the socket unread, and the receiver is
    let go only once the waiting command has looked at that clock: no outcome depends on how
    fast anything ran. Paced, the backlog is bounded (PACE_LEAD_S), so no receive buffer,
    however small, drops the ack."""
    import threading

    clock = SteppedClock()
    with served(speed=40.0) as (server, rec):
        with open_udp(server, retries=0, ack_timeout_s=0.4, clock=clock) as rig:
            inner: UdpRig = rig.inner
            rig.read(0.5)
            reply = server._reply
            receiver, acked = HeldReceiver(inner, monkeypatch), threading.Event()

            def replied(data, addr):
                reply(data, addr)
                if data.startswith(b"ack"):
                    acked.set()

            monkeypatch.setattr(server, "_reply", replied)
            receiver.hold()                        # the receiver gets no CPU from here
            failed: list[BaseException] = []

            def send() -> None:
                try:
                    rig.command(P)
                except BaseException as exc:   # reported below, on the test's thread
                    failed.append(exc)

            sender = threading.Thread(target=send, daemon=True)
            sender.start()
            assert wait_for(acked.is_set)          # the ack is in the socket, unread
            reads = clock.reads
            clock.step(1.0)                        # the 0.4 s try is over, 8 x 0.4 s is not
            assert wait_for(lambda: clock.reads > reads)   # the command saw it was late
            receiver.let_go.set()                  # it works through the backlog
            sender.join(timeout=SteppedClock.HANG_S)
            assert not sender.is_alive() and not failed, failed
            st = inner.stats()
            assert st["acks"] == 2 and st.get("retries", 0) == 0 and not st.get("ack_timeouts")
            np.testing.assert_allclose(rec.commands[-1][1], P)
        ends_vented(server, rec)


def test_gateway_that_never_acks_is_a_fault() -> None:
    with served(Faults(ack_loss=1.0)) as (server, rec):
        rig = open_udp(server, lockstep=True, retries=2, ack_timeout_s=0.05, vent_repeats=3)
        with pytest.raises(RigFault, match=r"did not acknowledge command \d+ after 3 tries"):
            with rig:
                rig.command(P)
        st = rig.inner.stats()
        assert st["vent_unconfirmed"] >= 1 and st["ack_timeouts"] >= 2
        ends_vented(server, rec)      # the zeros were sent (repeatedly) all the same


def test_local_clock_without_times_on_the_wire() -> None:
    section = {"clock": "local", "time_scale": 4.0, "pace": False,
               "pose": {"fields": ["sensor", "x", "y", "z", "roll", "pitch", "yaw"]}}
    cfg = udp_config(section)
    settings = UdpSettings.from_section(cfg.section, cfg.sensors, 6, cfg.path)
    with served(pose_format=settings.pose, speed=4.0) as (server, rec):
        with open_udp(server, cfg=cfg, clock=time.monotonic) as rig:  # its rig clock
            t0 = rig.now()
            s = rig.read(2.0)                  # 2 rig s = 0.5 wall s at time_scale 4
            assert rig.now() == pytest.approx(t0 + 2.0)
            assert len(s) > 0 and t0 < s.t[0] and s.t[-1] <= t0 + 2.0 + 1e-9
            truth = np.array(list(rec.emitted.values()))
            assert np.abs(s.pose.mean(axis=0) - truth.mean(axis=0))[:, :3].max() < 1.0
        ends_vented(server, rec)


# ---------------------------------------------------------------- configuration
@pytest.mark.parametrize(("section", "fragment"), [
    ({"listen": "0.0.0.0"}, "udp.listen' : '0.0.0.0' has no port"),
    ({"gateway": "gw.example.org:9870"}, "is not an IP address"),
    ({"gateway": "127.0.0.1:70000"}, "out of range"),
    ({"watchdog_s": 0}, "udp.watchdog_s' must be a positive number"),
    ({"ack": "yes"}, "udp.ack' must be true or false"),
    ({"retries": -1}, "udp.retries' must be a whole number"),
    ({"clock": "gps"}, "udp.clock'"),
    ({"colour": "red"}, "udp.colour' is not a known setting"),
    ({"pose": {"fields": ["sensor", "x", "y", "z", "roll", "pitch", "yaw"]}},
     "'source' but udp.pose.fields has no 't'"),
    ({"pose": {"position_unit": "furlong"}}, "udp.pose.position_unit"),
])
def test_bad_udp_sections_are_input_errors_naming_file_and_field(section, fragment) -> None:
    cfg = udp_config(section)
    with pytest.raises(InputError) as err:
        UdpSettings.from_section(cfg.section, cfg.sensors, 6, cfg.path)
    msg = str(err.value)
    assert "udp-loopback.yaml" in msg
    assert fragment.replace("' : '", "': '") in msg or fragment in msg


def test_overrides_are_checked_like_the_file() -> None:
    from scp.rig.config import open_rig

    with pytest.raises(InputError, match=r"udp\.watchdog_s' must be a positive number"):
        open_rig(udp_config(), watchdog_s=-1)
    with pytest.raises(InputError, match=r"udp\.colour' is not a known setting"):
        open_rig(udp_config(), colour="red")


def test_addresses_are_ip_literals() -> None:
    assert parse_address("localhost:5", "x") == ("127.0.0.1", 5)
    assert parse_address(["127.0.0.1", "9"], "x") == ("127.0.0.1", 9)
    assert parse_address("10.0.0.2", "x", port_optional=True) == ("10.0.0.2", None)
    with pytest.raises(InputError, match="IPv4"):
        parse_address("[::1]:5", "x")


def test_listen_defaults_to_loopback() -> None:
    cfg = udp_config({"listen": None})
    cfg.section.pop("listen")
    s = UdpSettings.from_section(cfg.section, cfg.sensors, 6, cfg.path)
    assert s.listen[0] == "127.0.0.1"
    assert s.replies_from == s.gateway
    cfg = udp_config({"reply_source": "127.0.0.1"})
    s = UdpSettings.from_section(cfg.section, cfg.sensors, 6, cfg.path)
    assert s.replies_from == ("127.0.0.1", None)


def test_speed_parsing() -> None:
    assert parse_speed("fast") == float("inf") and parse_speed("2.5") == 2.5
    # the core names its arguments, never a flag (the command adds the flag)
    for bad in ("0", "-1", "nan", "quick"):
        with pytest.raises(InputError, match="^serve: speed must") as info:
            parse_speed(bad)
        assert info.value.argument == "speed"
    for kw in ({"loss": 1.5}, {"ack_loss": -0.1}, {"stall_after_s": -1.0}):
        with pytest.raises(InputError, match=f"^serve: {next(iter(kw))} must") as info:
            Faults(**kw)
        assert info.value.argument == next(iter(kw)) and "--" not in str(info.value)


# ---------------------------------------------------------------- the command line
#: a bound on a child's exit after it was told to stop: only a hang reaches it
EXIT_HANG_S = 300


def _serve(*args: str) -> tuple[subprocess.Popen, tuple[str, int]]:
    """``scp serve`` in a child, once it says it listens (its ready line: SIGINT and SIGTERM
    stop it cleanly from then on). SIGINT at its default in the child (a suite started in
    the background passes it on ignored, and serve keeps an ignored signal ignored)."""
    proc = subprocess.Popen([*SCP, "serve", "--rig", str(SIM_YAML), "--listen", "127.0.0.1:0",
                             *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            preexec_fn=interruptible)
    line = proc.stderr.readline()
    assert "listening on" in line, line + proc.stderr.read()
    addr = line.split("listening on ")[1].split(",")[0]
    return proc, parse_address(addr, "serve")


def _serve_then_signal(use, sig: signal.Signals, *args: str) -> tuple[str, str]:
    """``scp serve --speed 5 --json ARGS``; ``use(address)``, then ``sig``: its stdout and
    stderr once it exited 0 (a child that hangs is killed and fails the test)."""
    proc, addr = _serve("--speed", "5", "--json", *args)
    try:
        use(addr)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=EXIT_HANG_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    return out, err


def _serve_session_then(sig: signal.Signals) -> None:
    """A client session against ``scp serve``, then ``sig``: exit 0, vented."""
    def session(addr) -> None:
        with open_udp_addr(addr) as rig:
            s0 = rig.read(0.5)
            rig.command(P)
            s1 = rig.read(2.5)
            assert np.linalg.norm(s1.pose[-1, 1, :3] - s0.pose[-1, 1, :3]) > 5.0

    out, err = _serve_then_signal(session, sig, "--seed", "4")
    summary = json.loads(out)
    assert summary["applied"] == 3 and summary["vents"] == 2 and summary["refused"] == 0
    assert summary["last_applied_kpa"] == [0.0] * 6
    assert "scp serve: stopped; the rig was vented" in err


def test_cli_serve_streams_acks_and_vents_on_sigterm() -> None:
    _serve_session_then(signal.SIGTERM)


def test_cli_serve_streams_acks_and_vents_on_ctrl_c() -> None:
    _serve_session_then(signal.SIGINT)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_cli_serve_stops_cleanly_on_a_signal_sent_the_moment_it_listens(sig) -> None:
    """The ready line comes once the handlers are in place: a signal sent on reading it
    stops the server (exit 0, vented), never by the default action (before, the banner came
    first: SIGTERM could kill it with -15, SIGINT end it as 'interrupted', 130)."""
    out, err = _serve_then_signal(lambda addr: None, sig)
    assert "scp serve: stopped; the rig was vented" in err
    assert json.loads(out)["last_applied_kpa"] == [0.0] * 6


def test_cli_serve_speaks_the_polhemus_template_format_without_acks() -> None:
    """`scp serve --wire` speaks a config's formats: cm, ms, numeric ids, azimuth first;
    the rig runs without acks (blind commands, repeated vents)."""
    from scp.rig.config import load_rig_config, open_rig

    tmpl = ROOT / "configs" / "rigs" / "udp-polhemus-template.yaml"
    proc, addr = _serve("--speed", "4", "--json", "--wire", str(tmpl))
    try:
        cfg = load_rig_config(tmpl)
        with open_rig(cfg, listen=("127.0.0.1", 0), gateway=addr, tracker_source=addr[0],
                      watchdog_s=2.0, clock=SteppedClock()) as rig:
            s0 = rig.read(0.5)
            assert len(s0) >= 45
            # the served sim hangs from z = 950 mm: its tip sits near z = 150 mm
            assert abs(np.median(s0.pose[:, 1, 2]) - 150) < 10
            rig.command(P)
            t_cmd = rig.now()
            s1 = rig.read(2.5)
            assert s1.t[0] > t_cmd
            assert np.linalg.norm(s1.pose[-1, 1, :3] - s0.pose[-1, 1, :3]) > 5.0
            st = rig.inner.stats()
            assert st.get("acks", 0) == 0 and st["commands_sent"] == 5 + 1
        # nothing confirms blind commands, but they are in the server's socket: a stopping
        # server handles what arrived before it stopped
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=EXIT_HANG_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    summary = json.loads(out)
    # each vent was sent 5 times: the gateway applied the first and only re-acked the
    # repeats; the client's final vent was applied (before the server's own one on exit)
    assert summary["applied"] == 3 and summary["duplicate_commands"] == 8
    assert summary["last_applied_kpa"] == [0.0] * 6


def open_udp_addr(addr):
    from scp.rig.config import open_rig

    """A udp rig on ``scp serve`` at ``addr``; its limits on a clock that stands still (no
    ack or watchdog limit expires because this busy machine was slow)."""
    return open_rig(udp_config(), listen=("127.0.0.1", 0), gateway=addr, tracker_source=addr,
                    clock=SteppedClock())


def test_cli_calibrate_exits_1_when_the_served_stream_stalls(tmp_path: Path) -> None:
    with served(Faults(stall_after_s=1.0), speed=2.0) as (server, rec):
        doc = yaml.safe_load(LOOPBACK_YAML.read_text())
        host, port = server.address
        doc["udp"].update(listen="127.0.0.1:0", gateway=f"{host}:{port}",
                          tracker_source=f"{host}:{port}", watchdog_s=0.4)
        cfg = tmp_path / "udp.yaml"
        cfg.write_text(yaml.safe_dump(doc))
        res = subprocess.run([*SCP, "calibrate", "--rig", str(cfg), "-o",
                              str(tmp_path / "cal.yaml"), "--settle", "0.2"], cwd=ROOT,
                             capture_output=True, text=True, timeout=EXIT_HANG_S,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
        assert res.returncode == 1, res.stderr
        assert "tracker watchdog" in res.stderr and "vented" in res.stderr
        assert "Traceback" not in res.stderr
        assert not (tmp_path / "cal.yaml").exists()
        ends_vented(server, rec)


def test_cli_serve_bad_usage_is_exit_2(cli) -> None:
    """Bad usage is one line naming the flag, exit 2, before anything is served."""
    for args, line in (
            (["--rig", str(LOOPBACK_YAML)], "serves a simulated rig"),
            (["--rig", str(SIM_YAML), "--speed", "warp"],
             "serve: --speed must be a number or 'fast', got 'warp'"),
            (["--rig", str(SIM_YAML), "--loss", "2"],
             "serve: --loss must be a fraction in [0, 1], got 2.0"),
            (["--rig", str(SIM_YAML), "--ack-loss", "-1"],
             "serve: --ack-loss must be a fraction in [0, 1], got -1.0"),
            (["--rig", str(SIM_YAML), "--stall-after", "-1"],
             "serve: --stall-after must be >= 0, got -1.0"),
            (["--rig", str(SIM_YAML), "--listen", "nowhere"], "--listen")):
        res = cli("serve", *args)
        assert res.returncode == 2, (args, res.stderr)
        assert line in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_server_format_objects_round_trip() -> None:
    """The served pose format and the rig's parser agree by construction."""
    fmt = PoseFormat(sensors=("tip1", "tip2"))
    line = fmt.format("tip2", 1.25, [1, 2, 3, 4, 5, 6])
    assert line == "tip2,1.250000,1.000,2.000,3.000,4.000,5.000,6.000"
    assert CommandFormat(n=6).parse(b"3 1 2 3 4 5 6") == (3, [1, 2, 3, 4, 5, 6])


def test_shipped_udp_configs_load_and_their_documented_lines_parse() -> None:
    from scp.rig.config import load_rig_config

    loop = load_rig_config(LOOPBACK_YAML)
    s = UdpSettings.from_section(loop.section, loop.sensors, 6, loop.path)
    assert s.listen == ("127.0.0.1", 9871) and s.clock == "source" and s.ack
    got = s.pose.parse(b"tip1,12.340000,120.512,-0.204,150.006,0.013,-0.052,0.031")
    assert got.sensor == "tip1" and got.t == 12.34 and got.pose[0] == 120.512
    assert s.command.format(42, [120, 0, 0, 250, 0, 0]) == \
        b"42 120.00 0.00 0.00 250.00 0.00 0.00\n"

    tmpl = load_rig_config(ROOT / "configs" / "rigs" / "udp-polhemus-template.yaml")
    s = UdpSettings.from_section(tmpl.section, tmpl.sensors, 6, tmpl.path)
    assert s.source == ("192.168.10.30", None) and not s.ack
    got = s.pose.parse(b"1,123456.000,12.345,-3.210,40.120,30.10,-1.20,0.50")
    assert got.sensor == "tip1" and got.t == pytest.approx(123.456)
    assert got.pose == pytest.approx((123.45, -32.1, 401.2, 0.5, -1.2, 30.1))
    doc = (ROOT / "docs" / "wire-format.md").read_text()
    assert "1,123456.000,12.345,-3.210,40.120,30.10,-1.20,0.50" in doc
    assert "42 120.00 0.00 0.00 250.00 0.00 0.00" in doc


# ---------------------------------------------------------------- the receiver, fuzzed
class RawRelay:
    """A hand-driven tracker relay + gateway on one socket, for byte-level tests."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(300)           # a hang bound
        self.address = self.sock.getsockname()
        self.fmt = PoseFormat(sensors=("tip1", "tip2"))
        self.k = 0
        self.client = None

    def frame(self) -> tuple[float, np.ndarray]:
        self.k += 1
        t = self.k / 100
        pose = np.array([[self.k % 7, 1, 200, 0, 0, 0], [2, self.k % 5, 150, 0, 1, 0]], float)
        lines = [self.fmt.format(s, t, pose[i]) for i, s in enumerate(("tip1", "tip2"))]
        self.sock.sendto(("\n".join(lines) + "\n").encode(), self.client)
        return t, pose

    def accept(self) -> None:
        """Wait for the rig's opening vent, then send it its first frame."""
        _, self.client = self.sock.recvfrom(4096)
        self.frame()


@pytest.fixture(scope="module")
def raw_rig():
    import threading

    relay = RawRelay()
    th = threading.Thread(target=relay.accept, daemon=True)
    th.start()
    from scp.rig.config import open_rig

    rig = open_rig(udp_config({"ack": False}), listen=("127.0.0.1", 0), gateway=relay.address,
                   tracker_source=relay.address, watchdog_s=5.0, max_age_s=5.0)
    th.join()
    with rig:
        yield relay, rig
    relay.sock.close()


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.lists(st.one_of(st.binary(max_size=200),
                               st.sampled_from([b"ack 1", b"nak 2 x", b"ack", b"tip1,1e9",
                                                b"tip2,0.0,1,1,1,1,1,1\n", b"\n\n\r"])),
                     max_size=3))
def test_any_datagrams_to_the_receiver_are_counted_and_never_break_it(raw_rig, junk) -> None:
    relay, rig = raw_rig
    inner: UdpRig = rig.inner
    for data in junk:
        relay.sock.sendto(data, relay.client)
    t, pose = relay.frame()
    s = rig.read(0.01)
    assert len(s) == 1 and s.t[0] == pytest.approx(t)
    np.testing.assert_allclose(s.pose[0], pose)
    st_ = inner.stats()
    assert st_["valid"] + st_["malformed"] + st_["out_of_range"] + st_["unknown_sensor"] \
        == st_["lines"]
    assert inner._thread.is_alive()
