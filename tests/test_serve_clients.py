"""Issue 11, item 3: `scp serve` serves one client.

A second sender is not obeyed (nak, counted) and the pose stream is never redirected to it;
the client is the configured ``--send-to``, or the first one, and with ``--session`` only a
client presenting that session id, so a rig opened against a server started for someone
else is refused at once.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import yaml

from scp.errors import InputError, RigFault
from scp.rig.serve import RigServer
from scp.rig.udp import UdpSettings
from scp.rig.wire import CommandFormat
from tests.udp_helpers import (
    LOOPBACK_YAML,
    ROOT,
    Lockstep,
    SteppedClock,
    check_against_truth,
    open_udp,
    served,
    udp_config,
    wait_for,
)

P = np.array([250.0, 0.0, 0.0, 150.0, 0.0, 0.0])


def foreign_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(300)                     # a hang bound
    return sock


def replies(sock: socket.socket, n: int = 1) -> list[bytes]:
    """The next ``n`` ack/nak lines the socket receives (pose lines are skipped)."""
    out: list[bytes] = []
    while len(out) < n:
        data = sock.recvfrom(65535)[0]
        out += [ln for ln in data.splitlines() if ln[:4] in (b"ack ", b"nak ")]
    return out


def test_a_foreign_sender_is_not_obeyed_and_gets_no_poses() -> None:
    """Before: without --send-to the server applied and acked a foreign command and
    redirected the pose stream to its sender."""
    with served() as (server, rec):
        with open_udp(server) as rig:
            rig.command(P)
            sock = foreign_socket()
            try:
                sock.sendto(b"900 0 0 0 0 0 300\n", server.address)
                assert replies(sock) == [b"nak 900 busy: serving another client, 127.0.0.1:"
                                         + str(rig.inner.address[1]).encode()
                                         + b" (session " + rig.inner.session.encode() + b")"]
                sock.sendto(b"901 0 0 0 0 0 300\n", server.address)
                assert replies(sock)[0].startswith(b"nak 901 busy")
                np.testing.assert_allclose(rec.inner.setpoint, P)      # not obeyed
                assert server.destination == rig.inner.address          # not redirected
                check_against_truth(rig.read(0.5), rec)                 # poses still ours
                sock.settimeout(0.3)
                with pytest.raises(TimeoutError):                        # and none to it
                    sock.recvfrom(65535)
            finally:
                sock.close()
            assert server.counters["foreign_commands"] == 2
            assert server.counters["foreign_senders"] == 1
            assert server.counters["applied"] == 2                       # vent at open, P


def test_a_second_rig_is_refused_while_the_first_is_open_then_served_after_it() -> None:
    with served() as (server, rec):
        with open_udp(server) as first:
            first.command(P)
            with pytest.raises(RigFault, match=r"pressure gateway 127\.0\.0\.1:\d+ refused this "
                                               r"client \(session [0-9a-f]{12}\): busy: serving "
                                               r"another client, 127\.0\.0\.1:\d+ \(session "):
                open_udp(server, connect_timeout_s=1.0)
            np.testing.assert_allclose(rec.inner.setpoint, P)   # the intruder's vent: ignored
            check_against_truth(first.read(0.3), rec)
        assert wait_for(lambda: server.client is None)         # bye: the server is free
        assert not np.any(rec.inner.setpoint)
        with open_udp(server) as second:                        # a new client, a new port
            second.command(P / 2)
            check_against_truth(second.read(0.3), rec)
            assert server.client == second.inner.address
        assert server.counters["clients"] == 2


def test_a_server_started_for_a_session_refuses_any_other() -> None:
    with served(session="alice") as (server, rec):
        for section in ({"session": "bob"}, {}):                 # another id, or none
            with pytest.raises(RigFault, match=r"refused this client \(session \w+\): session "
                                               r"\w+ refused: this server was started for "
                                               r"another session"):
                open_udp(server, section)
        assert not rec.commands                                  # nothing reached the rig
        assert server.counters["sessions_refused"] == 2
        sock = foreign_socket()                                   # a raw command, no hello
        try:
            sock.sendto(b"5 100 0 0 0 0 0\n", server.address)
            assert replies(sock)[0].startswith(b"nak 5 this server serves one session")
        finally:
            sock.close()
        with open_udp(server, {"session": "alice"}) as rig:
            rig.command(P)
            check_against_truth(rig.read(0.3), rec)
            assert server.client_session == "alice"
        assert wait_for(lambda: server.client is None)


def test_the_session_holder_may_take_over_from_a_dead_client() -> None:
    """A client killed without its bye: the same session (or the same address) takes over,
    venting first; anyone else is still refused."""
    with served(session="alice") as (server, rec):
        dead = open_udp(server, {"session": "alice"})
        dead.command(P)
        dead.inner._said_hello = False                 # dies without saying bye
        dead.inner.close()
        with open_udp(server, {"session": "alice"}) as rig:
            assert server.counters["releases"] == 1    # the takeover vented the rig first
            check_against_truth(rig.read(0.3), rec)
        with pytest.raises(RigFault, match="started for another session"):
            open_udp(server, {"session": "mallory"})


def test_a_restarted_client_on_its_own_address_takes_over() -> None:
    """No configured session: a new process on the dead client's port (a fixed
    udp.listen, as in configs/rigs/udp-loopback.yaml) is the same client; the rig is vented
    before it is served."""
    with served() as (server, rec):
        dead = open_udp(server)
        port = dead.inner.address[1]
        dead.command(P)
        dead.inner._said_hello = False                 # killed: no bye
        dead.inner.close()
        with open_udp(server, listen=("127.0.0.1", port)) as rig:
            assert server.counters["releases"] == 1
            assert server.client == ("127.0.0.1", port)
            rig.command(P / 2)
            check_against_truth(rig.read(0.3), rec)
        # ... its opening vent, its command, its final vent, and the server's on its bye
        np.testing.assert_allclose([p for _, p in rec.commands][-4:],
                                   [np.zeros(6), P / 2, np.zeros(6), np.zeros(6)])


def test_a_required_session_needs_a_gateway_that_answers_hellos() -> None:
    """A gateway that ignores session lines (every gateway before them): with udp.session
    set the rig refuses to run; without it the rig works as before."""
    import threading

    gw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gw.bind(("127.0.0.1", 0))
    gw.settimeout(0.05)
    stop = threading.Event()
    steps = Lockstep()
    fmt = CommandFormat(n=6)
    seen = []

    def old_gateway() -> None:   # acks commands, ignores anything else, streams one frame
        from scp.rig.wire import PoseFormat

        pf = PoseFormat(sensors=("tip1", "tip2"))
        k = 0
        while not stop.is_set():
            try:
                data, addr = gw.recvfrom(4096)
            except (TimeoutError, OSError):
                continue
            for line in data.splitlines():
                got = fmt.parse(line)
                seen.append(line)
                head = line.split()[0] if line.split() else b""
                if head.isdigit():     # a line the client waits on; ignored: no reply
                    steps.handled(int(head), got is not None)
                if got is not None:
                    gw.sendto(fmt.format_ack(got[0]), addr)
                    k += 1
                    frame = "\n".join(pf.format(s, k, [0, 0, 100, 0, 0, 0])
                                      for s in ("tip1", "tip2"))
                    gw.sendto((frame + "\n").encode(), addr)

    th = threading.Thread(target=old_gateway, daemon=True)
    th.start()
    addr = gw.getsockname()
    try:
        # the client's waits in lockstep with this gateway: a reply it waits for times out
        # when the gateway has ignored the line, never because a thread was slow
        kw = {"listen": ("127.0.0.1", 0), "gateway": addr, "tracker_source": addr,
              "retries": 1, "ack_timeout_s": 0.1, "clock": SteppedClock()}

        with pytest.raises(RigFault, match=r"did not answer the hello of session lab-a "
                                           r"\(udp\.session\)"):
            steps.open(udp_config({"session": "lab-a"}), **kw)
        with steps.open(udp_config(), **kw) as rig:
            rig.command(P)
        assert any(b" hello " in ln for ln in seen)
    finally:
        stop.set()
        th.join()
        gw.close()


def test_session_settings_are_checked() -> None:
    cfg = udp_config({"session": "two words"})
    with pytest.raises(InputError, match=r"udp-loopback\.yaml: field 'udp\.session' must be "
                                         r"1-64 letters"):
        UdpSettings.from_section(cfg.section, cfg.sensors, 6, cfg.path)
    with pytest.raises(InputError, match="^serve: session must be") as info:
        RigServer(None, session="x y")   # refused before anything is opened
    assert info.value.argument == "session"   # the command names the flag
    fmt = CommandFormat(n=6, separator=",")
    assert fmt.format_session(3, "hello", "a-1") == b"3,hello,a-1\n"
    assert fmt.parse_session(b"3,hello,a-1") == (3, "hello", "a-1")
    assert fmt.parse(b"3,hello,a-1") is None          # an old gateway sees a bad command
    assert fmt.parse_session(b"3,0,0,0,0,0,0") is None


SCP = [sys.executable, "-m", "scp.cli"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def test_cli_calibrate_against_a_server_started_for_someone_else_is_refused(tmp_path) -> None:
    proc = subprocess.Popen([*SCP, "serve", "--rig", str(ROOT / "configs/rigs/sim.yaml"),
                             "--listen", "127.0.0.1:0", "--session", "alice", "--speed", "5",
                             "--json"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        line = proc.stderr.readline()
        assert "poses to the first client of session alice" in line, line
        addr = line.split("listening on ")[1].split(",")[0]
        doc = yaml.safe_load(LOOPBACK_YAML.read_text())
        doc["udp"].update(listen="127.0.0.1:0", gateway=addr, tracker_source=addr,
                          session="bob")
        cfg = tmp_path / "bob.yaml"
        cfg.write_text(yaml.safe_dump(doc))
        res = subprocess.run([*SCP, "calibrate", "--rig", str(cfg), "-o",
                              str(tmp_path / "cal.yaml")], cwd=ROOT, capture_output=True,
                             text=True, timeout=300, env=ENV)
        assert res.returncode == 1, res.stderr
        assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
        assert "refused this client (session bob): session bob refused: this server was " \
               "started for another session" in res.stderr
        assert not (tmp_path / "cal.yaml").exists()
        proc.terminate()
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    import json

    summary = json.loads(out)
    assert summary["applied"] == 0 and summary["sessions_refused"] == 1
    assert summary["foreign_commands"] >= 1
