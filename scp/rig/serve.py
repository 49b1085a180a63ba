"""Serve a rig (normally the simulator) behind the UDP protocol of docs/wire-format.md.

The server stands for both the tracker relay and the pressure gateway of a real lab: it
streams the rig's tracker frames as pose lines to the controller, and accepts pressure
command lines, refusing (``nak``) any the rig's own limits forbid, exactly as a gateway
must. Time runs ``speed`` times faster than the wall clock (the simulator's virtual clock is
advanced in small ticks), so a lab can rehearse an experiment in real time and tests can
run the UDP path quickly; pose lines carry the rig time, so the controller reads the
simulator on its own clock (``clock: source`` in the udp rig config).

Pacing. A client with ``pace: true`` in its udp rig config says how far each of its reads
goes (``read <t>``, docs/wire-format.md); from its first such line on, rig time runs at most
``lead_s`` (:data:`PACE_LEAD_S`) beyond the latest one, and otherwise at ``speed``. So a
reader that falls behind (descheduled on a busy machine, slower than a ``fast`` stream)
finds every frame waiting in its socket instead of a kernel buffer that overflowed behind a
dense stream; rig time stands still while nobody reads, as on the direct simulator. A client
that never sends one (a controller written for a real rig) gets the free-running stream.

One client. The server obeys one controller at a time and streams poses to it only: the
configured ``send_to`` address, or else the first sender; with ``session`` set, only a
client whose ``hello`` names that session (docs/wire-format.md, section 2). Commands and
hellos from any other sender are not applied, answered ``nak`` and counted
(``foreign_commands``, ``sessions_refused``); the client's ``bye`` (sent when a udp rig is
closed) vents the rig and frees the server for the next client, and a new ``hello`` from
the client's own address (its process restarted) or naming the configured session takes
over.

Faults can be injected for tests: lost, reordered and garbage datagrams, a stall of the pose
stream, poses sent from another port, intruder frames from another port, and a jump of the
pose times (one far-off line, or a clock that restarts).
"""

from __future__ import annotations

import collections
import contextlib
import math
import random
import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.errors import InputError, SafetyError
from scp.rig.wire import CommandFormat, CommandStats, PoseFormat, is_session_id, split_lines

#: with ``speed="fast"`` the server picks the speed that streams about this many lines/s
FAST_LINES_PER_S = 8000.0
#: wall seconds one simulated block may take before the server reads commands again (a
#: client waits ``ack_timeout_s``, 0.25 s by default, per try)
BLOCK_WALL_S = 0.04
#: the shortest block of rig time simulated at once (below it the stream slips)
MIN_BLOCK_RIG_S = 0.004
#: rig seconds the stream may run ahead of a pacing client's latest ``read <t>``: 200 frames
#: at 100 Hz, well inside a default 212992-byte receive buffer (it holds ~500 frames), and
#: long enough that the server streams on while the client works (0.5 s ran 3x slower)
PACE_LEAD_S = 2.0

_GARBAGE = [
    b"tip1,1.0,2.0",                                  # too few fields
    b"tip1,abc,0,0,0,0,0,0",                          # not a number
    b"\xff\xfe\x00garbage\x80",                       # not ASCII
    b"nosuchsensor,1.0,0,0,0,0,0,0",                  # unknown sensor id
    b"tip1,1.0,99999999,0,0,0,0,0",                   # out of range
    b"tip1,1.0,0,0,0,0,0,0,0,0,0",                    # too many fields
    b"tip1,nan,0,0,0,0,0,0",                          # not a plain number
    b"\x00" * 40,
]


@dataclass(frozen=True)
class Faults:
    """Fault injection. Fractions are per pose datagram (one tracker frame each)."""

    loss: float = 0.0             # drop this fraction of pose datagrams
    reorder: float = 0.0          # hold back this fraction, sending each after the next one
    garbage: float = 0.0          # after a datagram, also send a garbage datagram this often
    stall_after_s: float | None = None   # stop streaming poses after this much rig time
    other_port: bool = False      # send every pose from a second socket (another port)
    intruder: float = 0.0         # also send this fraction of frames, shifted, from another port
    intruder_offset_mm: float = 100.0
    ack_loss: float = 0.0         # drop this fraction of the gateway's replies (ack/nak)
    jump_after_s: float | None = None    # after this much streamed rig time, jump the times:
    jump_s: float = 1000.0               # ... by this much (rig s),
    jump_once: bool = True               # ... in one line of the first sensor (else: every
                                         # later time is shifted, a relay restarting its clock)

    def __post_init__(self) -> None:
        for name in ("loss", "reorder", "garbage", "intruder", "ack_loss"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise InputError(f"serve: {name} must be a fraction in [0, 1], got {v!r}",
                                 argument=name)
        for name in ("stall_after_s", "jump_after_s"):
            v = getattr(self, name)
            if v is not None and not v >= 0:
                raise InputError(f"serve: {name} must be >= 0, got {v!r}", argument=name)


def parse_speed(value: Any) -> float:
    """``1.0``, ``10`` or ``'fast'`` (returned as ``math.inf``: pick by line rate)."""
    if isinstance(value, str) and value.strip().lower() == "fast":
        return math.inf
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"serve: speed must be a number or 'fast', got {value!r}",
                         argument="speed") from None
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"serve: speed must be positive, got {value!r}", argument="speed")
    return v


class RigServer:
    """Serve ``rig`` (a :class:`~scp.rig.guard.GuardedRig`) over UDP.

    listen: (host, port) for commands in, and the source of the pose stream; port 0 picks
    a free port (see :attr:`address`). send_to: where poses go, and the only address whose
    commands are obeyed; ``None``: the first client (the sender of the first ``hello`` or
    valid command), so a client only needs to know the server. session: if set, only a
    client that says ``hello <session>`` is served. Anything from another sender is not
    applied, answered ``nak`` and counted (see the module docstring).
    """

    def __init__(self, rig: Any, *, listen: tuple[str, int] = ("127.0.0.1", 0),
                 send_to: tuple[str, int] | None = None, speed: float = 1.0,
                 pose_format: PoseFormat | None = None,
                 command_format: CommandFormat | None = None,
                 faults: Faults | None = None, seed: int | None = None,
                 tick_s: float = 0.004, duration_s: float | None = None,
                 session: str | None = None, lead_s: float = PACE_LEAD_S):
        if session is not None and not is_session_id(session):
            raise InputError(f"serve: session must be 1-64 letters, digits, '.', '_' or '-', "
                             f"got {session!r}", argument="session")
        self.rig = rig
        self.pose_format = pose_format or PoseFormat(sensors=tuple(rig.sensors))
        self.command_format = command_format or CommandFormat(n=len(rig.actuators))
        self.faults = faults or Faults()
        self.speed = float(speed)
        self.tick_s = float(tick_s)
        self.lead_s = float(lead_s)
        self._paced_to = -math.inf    # the client's latest 'read <t>' (-inf: not pacing)
        self.duration_s = duration_s
        self.send_to = send_to
        self.session = session
        self.client: tuple[str, int] | None = None     # the one client served
        self.client_session: str | None = None
        self._foreign: set[tuple[str, int]] = set()
        self._stream_t0: float | None = None           # rig time of the first pose sent
        self.counters: collections.Counter[str] = collections.Counter()
        self.command_stats = CommandStats()
        self.last_applied: np.ndarray = np.zeros(len(rig.actuators))
        self._rng = random.Random(seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_seq: int | None = None
        self._last_reply = b""
        self._held: bytes | None = None
        self._wall_per_rig_s = 0.0   # measured simulation cost (see _max_step)
        self.error: BaseException | None = None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(listen)
            self._other.bind((self._sock.getsockname()[0], 0))
        except OSError as exc:
            self._sock.close()
            self._other.close()
            raise InputError(f"serve: cannot listen on {listen[0]}:{listen[1]}: "
                             f"{exc.strerror or exc}") from None
        self._sock.setblocking(False)
        self._address = self._sock.getsockname()
        self._other_address = self._other.getsockname()
        # the first read may import or precompute (the simulator loads scipy.signal): do it
        # now, so the first commands are answered promptly
        rig.read(0.02)
        self.v0 = float(rig.now())
        self.ready = threading.Event()

    @property
    def address(self) -> tuple[str, int]:
        return self._address

    @property
    def other_address(self) -> tuple[str, int]:
        """The second socket: source of ``other_port`` poses and intruder frames."""
        return self._other_address

    @property
    def rig_time(self) -> float:
        """Rig seconds served so far."""
        return float(self.rig.now()) - self.v0

    # ------------------------------------------------------------ lifetime
    def start(self) -> RigServer:
        self._thread = threading.Thread(target=self._run_catching, name="scp-serve",
                                        daemon=True)
        self._thread.start()
        return self

    def _run_catching(self) -> None:
        try:
            self.serve_forever()
        except BaseException as exc:  # surfaced to the test / CLI through .error
            self.error = exc

    def request_stop(self) -> None:
        """Ask the loop to stop (from a signal handler: no join)."""
        self._stop.set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    def close(self) -> None:
        self.stop()
        self._sock.close()
        self._other.close()

    def __enter__(self) -> RigServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------ the loop
    def serve_forever(self) -> None:
        """Run until :meth:`stop` or ``duration_s`` of rig time; vents the rig on leaving,
        after handling the commands that arrived before the stop (a client's last vents,
        which a gateway without acks never confirms)."""
        try:
            self._loop()
        finally:
            with contextlib.suppress(Exception):
                self._drain_commands()
            with contextlib.suppress(Exception):
                self.rig.vent()
                self.last_applied = np.zeros(len(self.rig.actuators))

    def _loop(self) -> None:
        speed = self.speed
        wall0 = time.monotonic()
        virt0 = float(self.rig.now())
        next_tick = wall0
        self.ready.set()
        while not self._stop.is_set():
            timeout = max(0.0, next_tick - time.monotonic())
            readable, _, _ = select.select([self._sock], [], [], timeout)
            if readable:
                self._drain_commands()
            now = time.monotonic()
            if now < next_tick:
                continue
            next_tick = max(next_tick + self.tick_s, now)
            if math.isinf(speed):  # 'fast': first measure the line rate with one step
                speed = self._fast_speed()
                wall0, virt0 = time.monotonic(), float(self.rig.now())
                continue
            target = virt0 + (now - wall0) * speed
            cap = self._paced_to + self.lead_s   # -inf: a client that does not pace
            if cap > -math.inf and target > cap:  # never run ahead of the reader
                target = cap
                wall0 = now - (target - virt0) / speed    # and do not race to catch up
            step = target - float(self.rig.now())
            max_step = self._max_step(speed)
            if step > max_step:  # the simulator cannot keep up: slip, do not jump
                step = max_step
                wall0 = now - (float(self.rig.now()) + step - virt0) / speed
            if step <= 0:
                continue
            if self.duration_s is not None:
                step = min(step, self.v0 + self.duration_s - float(self.rig.now()))
            started = time.monotonic()
            block = self.rig.read(step) if step > 0 else None
            self._note_cost(step, time.monotonic() - started)
            if block is not None:
                self._stream(block)
            if self.duration_s is not None and self.rig_time >= self.duration_s - 1e-9:
                break

    def _max_step(self, speed: float) -> float:
        """The longest block of rig time to simulate before reading commands again: at most
        4 ticks of rig time (command latency), and no longer than :data:`BLOCK_WALL_S` of wall
        time at the simulator's measured cost, so a command is answered well within a
        client's ack timeout however slow the machine (the stream slips instead)."""
        cap = max(0.05, 4 * self.tick_s * speed)
        if self._wall_per_rig_s <= 0:   # the cost is not known yet: measure it on 0.05 s
            return min(cap, 0.05)
        return min(cap, max(MIN_BLOCK_RIG_S, BLOCK_WALL_S / self._wall_per_rig_s))

    def _note_cost(self, rig_s: float, wall_s: float) -> None:
        """Track the wall seconds one rig second costs to simulate (the slowest of recent
        blocks weighs most: a loaded machine must not stall the command socket)."""
        if rig_s <= 1e-6:
            return
        cost = wall_s / rig_s
        old = self._wall_per_rig_s
        self._wall_per_rig_s = cost if old <= 0 or cost > old else 0.8 * old + 0.2 * cost

    def _fast_speed(self) -> float:
        block = self.rig.read(0.1)
        self._stream(block)
        lines_per_rig_s = max(len(block), 1) * len(self.rig.sensors) / 0.1
        self.speed = FAST_LINES_PER_S / lines_per_rig_s
        return self.speed

    # ------------------------------------------------------------ commands in
    def _drain_commands(self) -> None:
        while True:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from an earlier send
                continue
            for line in split_lines(data):
                self._on_command(line, addr)

    def _reply(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.faults.ack_loss and self._rng.random() < self.faults.ack_loss:
            self.counters["replies_dropped"] += 1
            return
        with contextlib.suppress(OSError):
            self._sock.sendto(data, addr)

    def _describe_client(self) -> str:
        who = f"{self.client[0]}:{self.client[1]}" if self.client else "nobody"
        return who + (f" (session {self.client_session})" if self.client_session else "")

    def _foreign_sender(self, addr: tuple[str, int], seq: int, reason: str) -> None:
        self.counters["foreign_commands"] += 1
        self._foreign.add(tuple(addr))
        self.counters["foreign_senders"] = len(self._foreign)
        self._reply(self.command_format.format_nak(seq, reason), addr)

    def _bind(self, addr: tuple[str, int], session: str | None) -> None:
        if self.client is not None and (tuple(addr), session) != (self.client,
                                                                  self.client_session):
            self._release()                          # a takeover: vent first
        self.client, self.client_session = tuple(addr), session
        self._last_seq, self._last_reply = None, b""
        self._paced_to = -math.inf
        self._drop_held()
        self.counters["clients"] += 1

    def _release(self) -> None:
        with contextlib.suppress(Exception):
            self.rig.vent()
        self.last_applied = np.zeros(len(self.rig.actuators))
        self.client = self.client_session = None
        self._last_seq, self._last_reply = None, b""
        self._paced_to = -math.inf
        self._drop_held()
        self.counters["releases"] += 1

    def _drop_held(self) -> None:
        """A datagram held back for reordering belongs to the client it was streamed for:
        sent to the next one, it is a time from before that client's stream (a jump)."""
        if self._held is not None:
            self._held = None
            self.counters["lost"] += 1

    def _not_for_us(self, addr: tuple[str, int]) -> str | None:
        """Why a command from ``addr`` is not obeyed (None: it is, binding a first client)."""
        addr = tuple(addr)
        if self.send_to is not None and addr != tuple(self.send_to):
            return f"not the configured controller {self.send_to[0]}:{self.send_to[1]}"
        if self.client is not None:
            return None if addr == self.client else \
                f"busy: serving another client, {self._describe_client()}"
        if self.session is not None:
            return "this server serves one session: send '<seq> hello <session>' first"
        self._bind(addr, None)
        return None

    def _on_session(self, seq: int, kind: str, session: str, addr: tuple[str, int]) -> None:
        c = self.counters
        addr = tuple(addr)
        fmt = self.command_format
        if kind == "bye":
            if addr == self.client and self.client_session in (None, session):
                self._release()
                self._reply(fmt.format_ack(seq), addr)
            else:
                self._foreign_sender(addr, seq, "not the client of this server")
            return
        if self.send_to is not None and addr != tuple(self.send_to):
            self._foreign_sender(addr, seq, f"not the configured controller "
                                            f"{self.send_to[0]}:{self.send_to[1]}")
            return
        if self.session is not None:
            if session != self.session:
                c["sessions_refused"] += 1
                self._foreign_sender(addr, seq, f"session {session} refused: this server "
                                                "was started for another session")
                return
        elif self.client is not None and addr != self.client:
            self._foreign_sender(addr, seq, f"busy: serving another client, "
                                            f"{self._describe_client()}")
            return
        self._bind(addr, session)
        c["hellos"] += 1
        self._reply(fmt.format_ack(seq), addr)

    def _on_command(self, line: bytes, addr: tuple[str, int]) -> None:
        c = self.counters
        c["command_lines"] += 1
        paced_to = self.command_format.parse_read(line)
        if paced_to is not None:
            if tuple(addr) == self.client or (self.send_to is not None
                                              and tuple(addr) == tuple(self.send_to)):
                c["read_lines"] += 1
                self._paced_to = max(self._paced_to, paced_to)
            else:
                c["foreign_read_lines"] += 1
            return
        sess = self.command_format.parse_session(line)
        if sess is not None:
            self._on_session(*sess, addr)
            return
        parsed = self.command_format.parse(line, self.command_stats)
        if parsed is None:
            c["malformed_commands"] += 1
            return
        seq, values = parsed
        refusal = self._not_for_us(addr)
        if refusal is not None:   # a gateway obeys its one controller only
            self._foreign_sender(addr, seq, refusal)
            return
        if seq == self._last_seq:  # a retry: the ack was lost; answer again, do not re-apply
            c["duplicate_commands"] += 1
            self._reply(self._last_reply, addr)
            return
        try:
            self.rig.command(np.array(values))
        except SafetyError as exc:  # the guard has vented the rig
            c["refused"] += 1
            self.last_applied = np.zeros(len(values))
            reply = self.command_format.format_nak(seq, str(exc))
        else:
            c["applied"] += 1
            self.last_applied = np.array(values)
            if not any(values):
                c["vents"] += 1
            reply = self.command_format.format_ack(seq, float(self.rig.now()))
        self._last_seq, self._last_reply = seq, reply
        self._reply(reply, addr)

    # ------------------------------------------------------------ poses out
    @property
    def destination(self) -> tuple[str, int] | None:
        return self.send_to if self.send_to is not None else self.client

    def _stream(self, block: Any) -> None:
        dest = self.destination
        c = self.counters
        f = self.faults
        if dest is None or len(block) == 0:
            c["frames_unsent"] += len(block)
            return
        fmt = self.pose_format
        sensors = list(self.rig.sensors)
        for i in range(len(block)):
            t = float(block.t[i])
            if self._stream_t0 is None:
                self._stream_t0 = t
            since = t - self._stream_t0   # stalls and jumps count from the first pose sent
            if f.stall_after_s is not None and since > f.stall_after_s:
                c["frames_stalled"] += 1
                continue
            pose = block.pose[i]
            t_wire = t
            if f.jump_after_s is not None and since > f.jump_after_s:
                if not f.jump_once:
                    t_wire = t + f.jump_s
                elif not c["time_jumps"]:
                    c["time_jumps"] += 1
                    self._send(self._sock, (fmt.format(sensors[0], t + f.jump_s, pose[0])
                                            + "\n").encode("ascii"), dest)
            data = ("\n".join(fmt.format(s, t_wire, pose[j]) for j, s in enumerate(sensors))
                    + "\n").encode("ascii")
            c["frames"] += 1
            if f.intruder and self._rng.random() < f.intruder:
                shifted = np.array(pose, dtype=float)
                shifted[:, 0] += f.intruder_offset_mm
                fake = ("\n".join(fmt.format(s, t, shifted[j]) for j, s in enumerate(sensors))
                        + "\n").encode("ascii")
                self._send(self._other, fake, dest)
                c["intruder_frames"] += 1
            if f.loss and self._rng.random() < f.loss:
                c["lost"] += 1
                continue
            sock = self._other if f.other_port else self._sock
            if f.reorder and self._held is None and self._rng.random() < f.reorder:
                self._held = data
                c["reordered"] += 1
            else:
                self._send(sock, data, dest)
                if self._held is not None:
                    self._send(sock, self._held, dest)
                    self._held = None
            if f.garbage and self._rng.random() < f.garbage:
                self._send(sock, self._rng.choice(_GARBAGE) + b"\n", dest)
                c["garbage"] += 1

    def _send(self, sock: socket.socket, data: bytes, dest: tuple[str, int]) -> None:
        try:
            sock.sendto(data, dest)
            self.counters["datagrams"] += 1
        except OSError:
            self.counters["send_errors"] += 1

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"listen": f"{self.address[0]}:{self.address[1]}",
                               "speed": self.speed, "rig_time_s": round(self.rig_time, 6)}
        counts = dict.fromkeys(("frames", "datagrams", "applied", "refused", "vents",
                                "malformed_commands", "duplicate_commands", "clients",
                                "foreign_commands", "foreign_senders"), 0)
        counts.update(self.counters)
        out.update({k: int(v) for k, v in sorted(counts.items())})
        out["last_applied_kpa"] = [float(v) for v in self.last_applied]
        return out
