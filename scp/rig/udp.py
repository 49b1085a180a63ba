"""The real rig over UDP: pose lines in from the tracker relay, pressure lines out to a gateway.

Rig config (``kind: udp``)::

    udp:
      listen: 127.0.0.1:9871          # where scp receives poses and acks (loopback by default)
      gateway: 127.0.0.1:9870         # where pressure commands go
      tracker_source: 127.0.0.1:9870  # the only accepted pose sender (default: the gateway);
                                      # a bare host accepts any port of that host
      reply_source: 127.0.0.1:9870    # the only accepted ack/nak sender (default: gateway)
      clock: source                   # source: the pose lines' own times are the rig clock
                                      # local: arrival time x time_scale (lines without 't')
      time_scale: 1.0                 # local clock only: rig seconds per wall second
      watchdog_s: 1.0                 # wall seconds without a fresh complete frame -> fault
      max_time_jump_s: 1.0            # clock source: a sensor's time stepping back or ahead
                                      # by more than this (rig s) is a tracker fault
      connect_timeout_s: 5.0          # wall seconds to wait for the first pose at open
      max_age_s: 0.5                  # frames buffered longer than this (wall) are stale
      command_latency_s: 0.0          # rig seconds until a command acts, when not acked
      ack: true                       # wait for 'ack <seq>' after every command
      ack_carries_rig_time: true      # the ack's time is on the tracker clock (served sim)
      ack_timeout_s: 0.25             # wall seconds per try
      retries: 3                      # re-sends of an unacknowledged command
      vent_repeats: 5                 # tries (or blind repeats, without acks) of a vent
      recv_buffer_bytes: 4194304      # socket receive buffer (a sped-up stream is dense)
      session: lab-a                  # the session id this client presents in its 'hello';
                                      # set: the gateway must accept it (scp serve --session);
                                      # absent: a fresh id per run, and a gateway that does
                                      # not answer hellos is still used
      pace: false                     # true: tell the gateway how far each read goes
                                      # ('read <t>'), so a served simulator never streams
                                      # more than a bounded lead ahead of this reader
      pose: {fields: [...], separator: ',', sensor_ids: {...}, position_unit: mm, ...}
      command: {separator: ' ', decimals: 2, pressure_unit: kpa, tolerance_kpa: 1.0}
                                      # a wire step coarser than tolerance_kpa is refused

The wire format is documented in docs/wire-format.md and implemented in :mod:`scp.rig.wire`.

Timing. ``read(d)`` returns the tracker frames (one pose per sensor at one time) in the
next ``d`` seconds of rig time, waiting in real time for them. With ``clock: source`` the
rig clock is the time carried in the pose lines, so a served simulator running faster than
real time (``scp serve --speed``) is read on its own virtual clock; the watchdog and ack
timeouts are always wall-clock (the monotonic clock, or the ``clock`` a test injects).
Only a fresh, complete frame (every sensor at one time, later than every complete frame
before it) feeds the watchdog, and a silence is the
tracker's only once the receiver has found the socket empty past the limit (poses queued
unread in a descheduled process's own socket are not); a pose time that steps back or
ahead of its sensor's stream by more than ``max_time_jump_s`` (a relay that restarted its
clock, a corrupted time) is a tracker fault: the next ``read`` or ``command`` vents and
raises RigFault. With ``pace: true`` each read tells the gateway the rig time it reads up
to (``read <t>``, docs/wire-format.md): ``scp serve`` then streams at most a bounded lead
beyond it and waits for a reader that fell behind (a busy machine) instead of overflowing
its socket; frames are then never skipped for their age, and the watchdog counts silence
from the later of the last fresh frame and the start of the read (the server is quiet
while nobody reads). ``now()`` is where the next read starts (the end of the
last read, or the moment the last command took effect), as on the simulator, so
``command(p); t0 = now(); read(d)`` yields frames after ``t0`` only. Stale frames are
never returned: frames older than the moment the last command took effect (the ack's
time, or the send time plus ``command_latency_s``), frames that arrive after their time
has already been delivered (reordered), and frames that sat in the buffer longer than
``max_age_s`` before a read.
"""

from __future__ import annotations

import collections
import contextlib
import ipaddress
import math
import secrets
import select
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from scp.errors import InputError, RigFault
from scp.rig.base import Samples
from scp.rig.wire import (
    CommandFormat,
    PoseFormat,
    Reply,
    WireStats,
    is_reply,
    is_session_id,
    split_lines,
)

Address = tuple[str, int]

#: frame times within this of a window edge count as on it (sums of read durations drift)
_EPS_T = 1e-9
#: how many ack timeouts a reply is waited for at most while this process's receiver works
#: through a backlog of datagrams that arrived in time (UdpRig._wait_reply)
BACKLOG_WAIT = 8
#: wall seconds between re-sends of a ``read <t>`` line while a paced read waits
PACE_RESEND_S = 0.05
#: Linux's socket option for the count of datagrams dropped on a full receive buffer
#: (ancillary data of each datagram received after a drop); None elsewhere
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)


def parse_address(value: Any, where: str, *, port_optional: bool = False) -> tuple[str, Any]:
    """``"host:port"``, ``[host, port]`` or ``{host, port}`` -> (ip, port). Only IP literals
    (and ``localhost``) are accepted: scp never resolves names for the rig."""
    host: Any
    port: Any = None
    if isinstance(value, str):
        host, sep, port_s = value.rpartition(":")
        if not sep:
            host, port_s = value, ""
        port = port_s or None
    elif isinstance(value, (list, tuple)) and len(value) == 2:
        host, port = value
    elif isinstance(value, dict) and "host" in value:
        host, port = value.get("host"), value.get("port")
    else:
        raise InputError(f"{where}: expected 'host:port', got {value!r}")
    host = str(host).strip("[]")
    if host == "localhost":
        host = "127.0.0.1"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise InputError(f"{where}: {host!r} is not an IP address") from None
    if ip.version != 4:
        raise InputError(f"{where}: only IPv4 addresses are supported, got {host}")
    if port is None:
        if port_optional:
            return str(ip), None
        raise InputError(f"{where}: {value!r} has no port")
    try:
        port = int(port)
    except (TypeError, ValueError):
        raise InputError(f"{where}: port {port!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise InputError(f"{where}: port {port} is out of range")
    return str(ip), port


def format_address(addr: tuple[str, Any]) -> str:
    return f"{addr[0]}:{addr[1]}" if addr[1] is not None else f"{addr[0]}:*"


@dataclass(frozen=True)
class UdpSettings:
    """The ``udp:`` section of a rig config, checked."""

    pose: PoseFormat
    command: CommandFormat
    listen: Address = ("127.0.0.1", 9871)
    gateway: Address = ("127.0.0.1", 9870)
    tracker_source: tuple[str, int | None] | None = None   # None: the gateway address
    reply_source: tuple[str, int | None] | None = None     # None: the gateway address
    clock: str = "source"
    time_scale: float = 1.0
    watchdog_s: float = 1.0
    max_time_jump_s: float = 1.0
    connect_timeout_s: float = 5.0
    max_age_s: float = 0.5
    command_latency_s: float = 0.0
    ack: bool = True
    ack_carries_rig_time: bool = True
    ack_timeout_s: float = 0.25
    retries: int = 3
    vent_repeats: int = 5
    recv_buffer_bytes: int = 4 << 20
    session: str | None = None
    pace: bool = False

    @property
    def source(self) -> tuple[str, int | None]:
        return self.tracker_source if self.tracker_source is not None else self.gateway

    @property
    def replies_from(self) -> tuple[str, int | None]:
        return self.reply_source if self.reply_source is not None else self.gateway

    @classmethod
    def from_section(cls, sec: dict[str, Any], sensors: list[str], n_actuators: int,
                     path: Any = "rig") -> UdpSettings:
        w = f"{path}: field 'udp"
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(sec) - known)
        if unknown:
            raise InputError(f"{w}.{unknown[0]}' is not a known setting")
        try:
            pose = PoseFormat.from_section(sec.get("pose"), sensors)
            command = CommandFormat.from_section(sec.get("command"), n_actuators)
        except InputError as exc:
            raise InputError(f"{path}: field {exc}") from None
        kw: dict[str, Any] = {"pose": pose, "command": command}
        for key in ("listen", "gateway"):
            if key in sec:
                kw[key] = parse_address(sec[key], f"{w}.{key}'")
        for key in ("tracker_source", "reply_source"):
            if sec.get(key) is not None:
                kw[key] = parse_address(sec[key], f"{w}.{key}'", port_optional=True)
        if "clock" in sec:
            if sec["clock"] not in ("source", "local"):
                raise InputError(f"{w}.clock' is {sec['clock']!r}; use 'source' or 'local'")
            kw["clock"] = sec["clock"]
        for key in ("time_scale", "watchdog_s", "connect_timeout_s", "max_age_s",
                    "ack_timeout_s", "command_latency_s", "max_time_jump_s"):
            if key in sec:
                v = sec[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)) \
                        or not math.isfinite(v) or v < 0 or (v == 0 and key != "command_latency_s"):
                    raise InputError(f"{w}.{key}' must be a positive number, got {v!r}")
                kw[key] = float(v)
        for key in ("ack", "ack_carries_rig_time", "pace"):
            if key in sec:
                if not isinstance(sec[key], bool):
                    raise InputError(f"{w}.{key}' must be true or false, got {sec[key]!r}")
                kw[key] = sec[key]
        for key in ("retries", "vent_repeats", "recv_buffer_bytes"):
            if key in sec:
                v = sec[key]
                if isinstance(v, bool) or not isinstance(v, int) or v < 0 \
                        or (v == 0 and key != "retries"):
                    raise InputError(f"{w}.{key}' must be a whole number, got {v!r}")
                kw[key] = v
        if sec.get("session") is not None:
            if not is_session_id(sec["session"]):
                raise InputError(f"{w}.session' must be 1-64 letters, digits, '.', '_' or '-', "
                                 f"got {sec['session']!r}")
            kw["session"] = sec["session"]
        out = cls(**kw)
        if out.clock == "source" and not pose.has_time:
            raise InputError(f"{w}.clock' is 'source' but udp.pose.fields has no 't'; "
                             "use clock: local")
        if out.pace and out.clock != "source":
            raise InputError(f"{w}.pace' needs clock: source (the pace is in the pose "
                             "lines' rig time)")
        return out


class UdpRig:
    """A rig reached over UDP (see the module docstring). Open with
    :func:`scp.rig.config.open_rig` so the guard checks commands and vents on exit."""

    #: hardware knows no noise-free truth (the Rig protocol's optional capability)
    ground_truth = None

    def __init__(self, cfg: Any, settings: UdpSettings,
                 clock: Callable[[], float] = time.monotonic):
        #: the wall clock (seconds) of the watchdog, ack, connect and age limits: the
        #: monotonic clock; a test injects one it steps by hand, so an outcome that hangs on
        #: how long something took does not hang on how busy the machine is
        self._clock = clock
        self.actuators = list(cfg.actuators)
        self.sensors = list(cfg.sensors)
        self.identity = dict(cfg.identity)
        self.settings = settings
        self._p_min = np.asarray(cfg.p_min, dtype=float)
        self._p_max = np.asarray(cfg.p_max, dtype=float)
        self._name = getattr(cfg, "path", "rig")
        self._sensor_index = {s: i for i, s in enumerate(self.sensors)}
        for i, name in enumerate(self.actuators):  # the limits must be expressible on the wire
            try:
                settings.command.wire_values([self._p_max[i]], [self._p_min[i]],
                                             [self._p_max[i]])
            except ValueError:
                c = settings.command
                raise InputError(
                    f"{self._name}: field 'udp.command': no {c.decimals}-decimal value in "
                    f"{c.pressure_unit} lies within [{self._p_min[i]:g}, {self._p_max[i]:g}] "
                    f"kPa of actuator {name}; use more decimals") from None
        settings.command.check_resolution(self._name)   # what is sent is what is meant
        self.wire = WireStats()
        self.counters: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)
        self._cmd_lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._closed = threading.Event()
        self._drained_at = 0.0   # when the receiver last found the socket empty
        self._count_overflows = False
        self._overflowed = 0      # datagrams the kernel dropped on a full receive buffer
        self._wall0 = self._clock()
        self._frames: collections.deque[tuple[float, float, np.ndarray]] = collections.deque()
        self._partial: dict[float, tuple[float, dict[str, tuple[float, ...]]]] = {}
        self._replies: dict[int, Reply] = {}
        self._heard_t = -math.inf       # every sensor has been heard up to this time
        self._sensor_t: dict[str, float] = {}   # latest accepted time per sensor
        self._fault: str | None = None  # a latched tracker fault (time jump)
        self._complete_t = -math.inf    # latest time of a complete frame
        self._cursor = -math.inf        # rig time delivered by read() so far
        self._fresh_after = -math.inf   # the last command took effect at this rig time
        self._last_frame_wall = -math.inf   # wall time of the last fresh complete frame
        self._seq = 0
        #: the session id of this client's hello/bye (docs/wire-format.md, section 2)
        self.session = settings.session or secrets.token_hex(6)
        self._said_hello = False
        #: the last command as the gateway reads it (kPa, after the wire's quantisation):
        #: what a sweep, validate and reach record as applied (scp.acquire.measure)
        self.last_sent: list[float] = [0.0] * len(self.actuators)

    # ------------------------------------------------------------ opening
    @classmethod
    def from_config(cls, cfg: Any, *, clock: Callable[[], float] = time.monotonic,
                    **overrides: Any) -> UdpRig:
        """Open the rig described by ``cfg`` (a RigConfig). ``overrides`` replace settings
        of the ``udp`` section, e.g. ``listen=("127.0.0.1", 0)``, ``gateway="127.0.0.1:9"``;
        ``clock``: the wall clock of its time limits (see :class:`UdpRig`)."""
        sec = dict(cfg.section or {})
        sec.update(overrides)  # checked exactly as if they were in the file
        settings = UdpSettings.from_section(sec, list(cfg.sensors), len(cfg.actuators),
                                            getattr(cfg, "path", "rig"))
        rig = cls(cfg, settings, clock)
        rig.open()
        return rig

    def open(self) -> None:
        s = self.settings
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, s.recv_buffer_bytes)
            if SO_RXQ_OVFL is not None:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
                    self._count_overflows = True
                except OSError:
                    pass
            try:
                sock.bind(s.listen)
            except OSError as exc:
                raise RigFault(f"udp rig: cannot listen on {format_address(s.listen)}: "
                               f"{exc.strerror or exc}") from None
            sock.settimeout(0.05)
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        self._wall0 = self._clock()
        self._thread = threading.Thread(target=self._receive_loop, name="scp-udp-rx",
                                        daemon=True)
        self._thread.start()
        try:
            self._hello()  # say who we are: a gateway serving someone else refuses us here
            self.vent()  # start from a known, safe state
            deadline = self._clock() + s.connect_timeout_s
            with self._cv:
                while self._complete_t == -math.inf and self._fault is None:
                    left = deadline - self._clock()
                    if left <= 0:
                        break
                    self._cv.wait(min(left, 0.05))
                got = self._complete_t != -math.inf
                if got:
                    self._cursor = self._complete_t
                    if s.pace:   # from now on the stream waits for this reader
                        self._ask(self._cursor)
                fault = self._fault
            if fault is not None:
                raise RigFault(fault)
            if not got:
                raise RigFault(
                    f"udp rig: no pose from tracker {format_address(s.source)} on "
                    f"{format_address(self.address)} within {s.connect_timeout_s:g} s "
                    f"({self._ignored_summary()})")
        except BaseException:
            self.close()
            raise

    @property
    def address(self) -> Address:
        """The (host, port) scp listens on (the real port when configured as 0)."""
        if self._sock is None:
            return self.settings.listen
        return self._sock.getsockname()

    # ------------------------------------------------------------ receiving
    def _receive_loop(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._closed.is_set():
            try:
                if not select.select([sock], [], [], 0)[0]:   # all caught up (_wait_reply)
                    with self._cv:
                        self._drained_at = self._clock()
                        self._cv.notify_all()
                if self._count_overflows:
                    data, anc, _, addr = sock.recvmsg(65535, socket.CMSG_SPACE(4))
                    for level, kind, value in anc:
                        if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL:
                            self._overflowed = int.from_bytes(value[:4], sys.byteorder)
                else:
                    data, addr = sock.recvfrom(65535)
            except TimeoutError:
                with self._cv:
                    self._drained_at = self._clock()
                    self._cv.notify_all()
                continue
            except OSError:  # ICMP port unreachable from an earlier send, or closed
                if self._closed.is_set():
                    return
                continue
            wall = self._clock()
            with self._cv:
                self._on_datagram(data, addr, wall)
                self._cv.notify_all()

    def _from(self, addr: tuple[str, int], want: tuple[str, Any]) -> bool:
        return addr[0] == want[0] and (want[1] is None or addr[1] == want[1])

    def _on_datagram(self, data: bytes, addr: tuple[str, int], wall: float) -> None:
        c = self.counters
        c["datagrams"] += 1
        s = self.settings
        from_gateway = self._from(addr, s.replies_from)
        from_tracker = self._from(addr, s.source)
        if not (from_gateway or from_tracker):
            c["foreign_datagrams"] += 1
            return
        local_frame: dict[str, tuple[float, ...]] = {}
        for line in split_lines(data):
            if from_gateway and is_reply(line):
                reply = CommandFormat.parse_reply(line)
                if reply is None:
                    c["bad_replies"] += 1
                else:
                    self._replies[reply.seq] = reply
                    if len(self._replies) > 256:
                        for k in sorted(self._replies)[:128]:
                            del self._replies[k]
                continue
            if not from_tracker:
                c["unexpected_lines"] += 1
                continue
            got = s.pose.parse(line, self.wire)
            if got is None:
                continue
            if s.clock == "local":
                local_frame[got.sensor] = got.pose
                continue
            t = float(got.t)  # type: ignore[arg-type]
            last = self._sensor_t.get(got.sensor)
            if last is not None and abs(t - last) > s.max_time_jump_s:
                self._time_jump(got.sensor, t, last)
                continue
            if last is None or t > last:
                self._sensor_t[got.sensor] = t
                if len(self._sensor_t) == len(self.sensors):
                    self._heard_t = min(self._sensor_t.values())
            if t <= self._cursor + _EPS_T:
                c["stale"] += 1  # its time has already been delivered (reordered/late)
                continue
            entry = self._partial.get(t)
            if entry is None:
                entry = (wall, {})
                self._partial[t] = entry
            if got.sensor in entry[1]:
                c["duplicates"] += 1
                continue
            entry[1][got.sensor] = got.pose
            if len(entry[1]) == len(self.sensors):
                del self._partial[t]
                self._push_frame(t, wall, entry[1])
        if local_frame:
            t = (wall - self._wall0) * s.time_scale
            self._heard_t = max(self._heard_t, t)
            if len(local_frame) == len(self.sensors):
                self._push_frame(t, wall, local_frame)
            else:
                c["incomplete"] += 1
        if len(self._partial) > 64:  # frames that will never complete (a line was lost)
            horizon = sorted(self._partial)[-32]
            for t in [t for t in self._partial if t < horizon]:
                del self._partial[t]
                c["incomplete"] += 1

    def _time_jump(self, sensor: str, t: float, last: float) -> None:
        self.counters["time_jumps"] += 1
        if self._fault is None:
            s = self.settings
            self._fault = (
                f"tracker time jump: a pose line of {sensor} from {format_address(s.source)} "
                f"has t = {t:.6f} s, {t - last:+.3f} s from that sensor's stream (limit "
                f"{s.max_time_jump_s:g} s, udp.max_time_jump_s); the rig was vented")

    def _push_frame(self, t: float, wall: float, by_sensor: dict[str, tuple[float, ...]]) -> None:
        """A complete frame, kept for delivery unless its time is already waiting there. Only
        a frame whose time is later than every complete frame before it feeds the watchdog:
        a relay that freezes its time, or replays its last times, sends lines that complete
        frames again and again, and none of them is news from the tracker."""
        if t <= self._complete_t:
            self.counters["not_advancing"] += 1
            if any(f[0] == t for f in self._frames):
                return   # completed before and not delivered yet: the same frame again
        else:
            self._complete_t = t
            self._last_frame_wall = wall
        pose = np.empty((len(self.sensors), 6))
        for name, p in by_sensor.items():
            pose[self._sensor_index[name]] = p
        self._frames.append((t, wall, pose))
        self.counters["frames"] += 1
        if len(self._frames) > 200_000:  # nobody is reading; keep memory bounded
            self._frames.popleft()
            self.counters["stale"] += 1

    # ------------------------------------------------------------ the Rig interface
    def now(self) -> float:
        """The rig time the next ``read`` starts from: the end of the last read, or the
        moment the last command took effect if that is later (as on the simulator, whose
        clock stands still between reads)."""
        with self._lock:
            return max(self._cursor, self._fresh_after)

    def _local_now(self) -> float:
        return (self._clock() - self._wall0) * self.settings.time_scale

    def _latest(self) -> float:
        """The latest rig time heard from the tracker (a command sent now acts after it)."""
        if self.settings.clock == "local":
            return self._local_now()
        with self._lock:
            return max(self._heard_t, self._cursor, self._fresh_after)

    def _silence(self, since: float = -math.inf) -> float:
        return self._clock() - max(self._last_frame_wall, since)

    def _silence_is_the_trackers(self, silent: float, call_wall: float, pace: bool) -> bool:
        """A silence past the watchdog's limit is the tracker's only once the receiver has
        found the socket empty after the limit was passed: poses queued in this process's
        own socket, which a descheduled process (a busy machine) has not read yet, are no
        silence. A socket that never empties (a flood) still trips it after
        :data:`BACKLOG_WAIT` limits."""
        limit = self.settings.watchdog_s
        since = max(self._last_frame_wall, call_wall if pace else -math.inf)
        return self._drained_at > since + limit or silent > limit * BACKLOG_WAIT

    def _ask(self, t: float) -> None:
        """``read <t>`` to the gateway (pace: true); unanswered, re-sent while waiting."""
        sock = self._sock
        if sock is None:
            return
        try:
            sock.sendto(self.settings.command.format_read(t), self.settings.gateway)
            self.counters["read_lines"] += 1
        except OSError:
            self.counters["send_errors"] += 1

    def _watchdog_message(self, silent: float) -> str:
        s = self.settings
        return (f"tracker watchdog: no fresh pose frame from {format_address(s.source)} for "
                f"{silent:.2f} s (limit {s.watchdog_s:g} s); the rig was vented "
                f"({self._ignored_summary()})")

    def _ignored_summary(self) -> str:
        c, w = self.counters, self.wire
        return (f"{w.valid} valid pose lines, {c['stale']} stale, {c['not_advancing']} "
                f"frames with no new time, {w.rejected} rejected, "
                f"{c['foreign_datagrams']} datagrams from other senders ignored")

    def read(self, duration_s: float) -> Samples:
        duration_s = float(duration_s)
        if not math.isfinite(duration_s) or duration_s < 0:
            raise ValueError(f"read duration must be a finite non-negative number of seconds, "
                             f"got {duration_s}")
        s = self.settings
        n = len(self.sensors)
        call_wall = self._clock()
        fault = None
        pace = s.pace
        with self._cv:
            start = max(self._cursor, self._fresh_after)
            # frames that waited too long in the buffer: the caller fell behind (a paced
            # stream waits for the caller instead, so nothing in it is old)
            skipped_from = start
            for t, wall, _ in self._frames if not pace else ():
                if wall < call_wall - s.max_age_s and t > start:
                    start = t
            if start > skipped_from:   # this process read too late: not the tracker's doing
                self.counters["late"] += sum(1 for f in self._frames
                                             if skipped_from + _EPS_T < f[0] <= start + _EPS_T)
            end = start + duration_s
            asked = -math.inf
            while True:
                # the re-send cadence is real time whatever the clock (a line lost on the
                # way is asked again while a hand-stepped clock stands still)
                if pace and time.monotonic() - asked > PACE_RESEND_S \
                        and self._complete_t < end - _EPS_T:
                    self._ask(end)
                    asked = time.monotonic()
                if self._fault is not None:
                    fault = self._fault
                    break
                if s.clock == "local":
                    if self._local_now() >= end:
                        break
                elif self._complete_t >= end - _EPS_T or self._heard_t > end + _EPS_T:
                    break
                silent = self._silence(since=call_wall if pace else -math.inf)
                if silent > s.watchdog_s and self._silence_is_the_trackers(silent, call_wall,
                                                                           pace):
                    fault = self._watchdog_message(silent)
                    self.counters["watchdog_faults"] += 1
                    break
                self._cv.wait(0.01)
            keep: collections.deque[tuple[float, float, np.ndarray]] = collections.deque()
            out: dict[float, np.ndarray] = {}
            for frame in self._frames:
                t = frame[0]
                if t > end + _EPS_T:
                    keep.append(frame)
                elif t <= start + _EPS_T or t in out:
                    self.counters["stale"] += 1
                else:
                    out[t] = frame[2]
            self._frames = keep
            self._cursor = max(self._cursor, end)
            for t in [t for t in self._partial if t <= self._cursor + _EPS_T]:
                del self._partial[t]
                self.counters["incomplete"] += 1
        if fault is not None:
            unconfirmed = self.counters["vent_unconfirmed"]
            self.vent()
            if self.counters["vent_unconfirmed"] > unconfirmed:
                fault = fault.replace("the rig was vented", "a vent was sent, unacknowledged")
            raise RigFault(fault)
        if not out:
            return Samples.empty(n)
        ts = np.array(sorted(out))
        return Samples(ts, np.stack([out[t] for t in ts]))

    def command(self, pressures_kpa: np.ndarray) -> None:
        """Send one set-point per actuator. The numbers on the wire, read back in kPa, are
        within the configured limits (rounded toward the inside, see
        :meth:`scp.rig.wire.CommandFormat.wire_values`)."""
        if self._fault is not None:
            self.vent()
            raise RigFault(self._fault)
        self._send([float(v) for v in np.asarray(pressures_kpa, dtype=float)], vent=False)

    def vent(self) -> None:
        """Send zeros; with acks, retry until acknowledged (at most ``vent_repeats`` tries);
        without, send them ``vent_repeats`` times. Never raises."""
        self.counters["vents"] += 1
        try:
            self._send([0.0] * len(self.actuators), vent=True)
        except Exception:  # vent must be safe to call at any time
            self.counters["vent_unconfirmed"] += 1

    def _send(self, vals: list[float], *, vent: bool) -> None:
        s = self.settings
        sock = self._sock
        if sock is None:
            raise RigFault("udp rig: not open")
        with self._cmd_lock:
            self._seq += 1
            seq = self._seq
            line = s.command.format(seq, vals, self._p_min, self._p_max)
            tries = s.vent_repeats if vent else 1 + s.retries
            sent_at = self._latest()
            reply = None
            for attempt in range(tries if (s.ack or vent) else 1):
                if attempt:
                    self.counters["retries"] += 1
                try:
                    sock.sendto(line, s.gateway)
                    self.counters["commands_sent"] += 1
                except OSError:
                    self.counters["send_errors"] += 1
                if not s.ack:
                    continue
                reply = self._wait_reply(seq, s.ack_timeout_s)
                if reply is not None:
                    break
            self.last_sent = s.command.quantise(vals, self._p_min, self._p_max)
            if not s.ack:
                self._took_effect(sent_at + s.command_latency_s)
                return
            if reply is None:
                self.counters["ack_timeouts"] += 1
                if vent:
                    self.counters["vent_unconfirmed"] += 1
                    return
                msg = (f"pressure gateway {format_address(s.gateway)} did not acknowledge "
                       f"command {seq} after {tries} tries of {s.ack_timeout_s:g} s")
            elif reply.kind == "nak":
                self.counters["naks"] += 1
                msg = f"pressure gateway {format_address(s.gateway)} refused command {seq}: " \
                      f"{reply.reason}"
            else:
                self.counters["acks"] += 1
                if s.ack_carries_rig_time and s.clock == "source" and reply.t is not None:
                    self._took_effect(reply.t)
                else:
                    self._took_effect(sent_at + s.command_latency_s)
                return
        if vent:
            return
        self.vent()
        raise RigFault(msg)

    def _took_effect(self, t: float) -> None:
        with self._lock:
            if t > self._fresh_after:
                self._fresh_after = t

    def _wait_reply(self, seq: int, timeout: float) -> Reply | None:
        """The reply to ``seq`` within ``timeout`` wall seconds of the wire, or None.

        The timeout counts the gateway's time, not this process's: a reply that arrived in
        time but waits behind a backlog of pose datagrams (a dense sped-up stream, a process
        descheduled on a loaded machine) is still read. So past the deadline, the wait goes
        on until the receiver has drained the socket once (every datagram that arrived by
        the deadline has then been seen), up to :data:`BACKLOG_WAIT` timeouts in all."""
        start = self._clock()
        deadline, last = start + timeout, start + timeout * BACKLOG_WAIT
        with self._cv:
            while seq not in self._replies:
                now = self._clock()
                if now >= last or (now >= deadline and self._drained_at >= deadline):
                    return None
                self._cv.wait(deadline - now if now < deadline else min(0.05, last - now))
            return self._replies.pop(seq)

    def reader_losses(self) -> int:
        """Poses this process lost by reading too late, so far: frames skipped after waiting
        longer than ``max_age_s`` unread (``late``) and datagrams the kernel dropped on a
        full receive buffer (``overflowed``, Linux). A sweep tells a starved reader from a
        silent tracker by them (scp.acquire.runner)."""
        with self._lock:
            return self.counters["late"] + self._overflowed

    def stats(self) -> dict[str, int]:
        """All counters: wire (lines, valid, malformed, out_of_range, unknown_sensor) and
        rig (datagrams, foreign_datagrams, frames, stale, incomplete, duplicates,
        commands_sent, acks, naks, retries, ack_timeouts, vents, vent_unconfirmed,
        watchdog_faults, time_jumps, send_errors, not_advancing, late, overflowed,
        read_lines...)."""
        with self._lock:
            out = dict(self.counters)
            out.update(self.wire.as_dict())
            out["overflowed"] = self._overflowed
        return out

    def _session_line(self, kind: str, tries: int) -> Reply | None:
        """Send ``<seq> hello|bye <session>``; the gateway's reply, or None (none, or no
        acks configured)."""
        s = self.settings
        sock = self._sock
        if sock is None:
            return None
        with self._cmd_lock:
            self._seq += 1
            seq = self._seq
            line = s.command.format_session(seq, kind, self.session)
            for _ in range(tries if s.ack else 1):
                try:
                    sock.sendto(line, s.gateway)
                except OSError:
                    self.counters["send_errors"] += 1
                if not s.ack:
                    return None
                reply = self._wait_reply(seq, s.ack_timeout_s)
                if reply is not None:
                    return reply
        return None

    def _hello(self) -> None:
        s = self.settings
        gw = format_address(s.gateway)
        required = s.session is not None
        reply = self._session_line("hello", 1 + s.retries if required else 1)
        if reply is not None and reply.kind == "nak":
            self.counters["sessions_refused"] += 1
            raise RigFault(f"pressure gateway {gw} refused this client (session "
                           f"{self.session}): {reply.reason}")
        if reply is None and s.ack and required:
            raise RigFault(f"pressure gateway {gw} did not answer the hello of session "
                           f"{self.session} (udp.session); a gateway without sessions needs "
                           "no udp.session")
        self.counters["hellos_acked"] += reply is not None
        self._said_hello = True

    def close(self) -> None:
        if self._closed.is_set():
            return
        if self._said_hello:  # free the gateway for the next client (after the final vent)
            with contextlib.suppress(Exception):
                self._session_line("bye", 1)
        self._closed.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._sock is not None:
            self._sock.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        with contextlib.suppress(Exception):
            self.close()
