"""The UDP wire format: ASCII pose lines in, pressure command lines out (docs/wire-format.md).

Pure codecs, no sockets. Both directions are configured in the ``udp:`` section of a rig
config (see :mod:`scp.rig.udp`):

* a **pose line** (tracker relay -> scp) is one sensor reading, fields in the configured
  order, e.g. ``tip1,12.345000,10.000,-2.500,398.100,0.10,-1.25,30.00``. Positions may be
  in mm, cm or inches; orientation either Euler angles in degrees (roll, pitch, yaw with
  R = Rz(yaw) Ry(pitch) Rx(roll), the Polhemus azimuth/elevation/roll convention) or a unit
  quaternion (qw, qx, qy, qz). :meth:`PoseFormat.parse` returns a :class:`PoseLine` in
  mm/deg, or ``None`` for a line it rejects; a rejected line is counted in
  :class:`WireStats` under exactly one reason, and no byte string ever raises.
* a **command line** (scp -> pressure gateway) is ``<seq> <v1> ... <vN>``: a sequence
  number and one set-point per actuator. The gateway may reply ``ack <seq> [<t>]`` or
  ``nak <seq> <reason>``.
* a **session line** (scp -> gateway) ``<seq> hello <session>`` when a rig is opened and
  ``<seq> bye <session>`` when it is closed: it names the one client a gateway serves
  (``scp serve``); a gateway that does not know sessions ignores it as a malformed command.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, NamedTuple

from scp.errors import InputError

#: millimetres per unit of the configured position unit
POSITION_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
#: seconds per unit of the configured time unit
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}
#: kPa per unit of the configured pressure unit
PRESSURE_UNITS = {"kpa": 1.0, "bar": 100.0, "mpa": 1000.0, "psi": 6.894757293168361}
ANGLE_KINDS = ("euler_deg", "quaternion")
EULER_FIELDS = ("roll", "pitch", "yaw")
QUAT_FIELDS = ("qw", "qx", "qy", "qz")
POSITION_FIELDS = ("x", "y", "z")
KNOWN_FIELDS = ("sensor", "t", *POSITION_FIELDS, *EULER_FIELDS, *QUAT_FIELDS, "_")

_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_UINT = re.compile(r"\d{1,12}")
_SESSION = re.compile(r"[A-Za-z0-9._-]{1,64}")
SESSION_KINDS = ("hello", "bye")
_SEPARATORS = {"comma": ",", "space": " ", "tab": "\t", "semicolon": ";",
               "whitespace": None}


class PoseLine(NamedTuple):
    """One decoded tracker reading: sensor name, time (s, or None if the line has no time
    field) and (x, y, z) in mm, (roll, pitch, yaw) in degrees."""

    sensor: str
    t: float | None
    pose: tuple[float, float, float, float, float, float]


@dataclass
class WireStats:
    """Counters of decoded and rejected lines. Every rejected line counts once, under one
    reason: ``malformed`` (not ASCII, wrong number of fields, a field that is not a plain
    decimal number), ``out_of_range`` (non-finite, beyond the configured position/angle
    bounds, or a quaternion far from unit norm) or ``unknown_sensor``."""

    lines: int = 0
    valid: int = 0
    malformed: int = 0
    out_of_range: int = 0
    unknown_sensor: int = 0

    @property
    def rejected(self) -> int:
        return self.malformed + self.out_of_range + self.unknown_sensor

    def as_dict(self) -> dict[str, int]:
        return {"lines": self.lines, "valid": self.valid, "malformed": self.malformed,
                "out_of_range": self.out_of_range, "unknown_sensor": self.unknown_sensor}


def _number(token: str) -> float | None:
    if _NUMBER.fullmatch(token) is None:
        return None
    return float(token)


def _decode(line: bytes | str) -> str | None:
    if isinstance(line, str):
        return line if line.isascii() else None
    try:
        return line.decode("ascii")
    except UnicodeDecodeError:
        return None


def _split(text: str, sep: str | None) -> list[str]:
    if sep is None:
        return text.split()
    return [tok.strip() for tok in text.split(sep)]


def split_lines(datagram: bytes) -> list[bytes]:
    """The non-empty lines of a datagram (LF or CRLF separated)."""
    return [ln for ln in datagram.replace(b"\r", b"\n").split(b"\n") if ln.strip()]


# ---------------------------------------------------------------- orientation
def quaternion_to_euler_deg(qw: float, qx: float, qy: float, qz: float) -> tuple[float, ...]:
    """Unit quaternion -> (roll, pitch, yaw) in degrees for R = Rz(yaw) Ry(pitch) Rx(roll)."""
    roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    s = max(-1.0, min(1.0, 2.0 * (qw * qy - qz * qx)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def euler_deg_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    """(roll, pitch, yaw) in degrees (R = Rz(yaw) Ry(pitch) Rx(roll)) -> (qw, qx, qy, qz)."""
    cr, sr = math.cos(math.radians(roll) / 2), math.sin(math.radians(roll) / 2)
    cp, sp = math.cos(math.radians(pitch) / 2), math.sin(math.radians(pitch) / 2)
    cy, sy = math.cos(math.radians(yaw) / 2), math.sin(math.radians(yaw) / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


# ---------------------------------------------------------------- pose lines
def _separator(value: Any, where: str) -> str | None:
    if not isinstance(value, str) or not value:
        raise InputError(f"{where}: must be a separator such as ',' or 'whitespace', "
                         f"got {value!r}")
    if value in _SEPARATORS:
        return _SEPARATORS[value]
    if len(value) != 1 or value.isalnum() or value in ".+-_\n\r":
        raise InputError(f"{where}: {value!r} cannot separate numbers; use one of "
                         f"',', ';', ' ', '\\t' or 'whitespace'")
    return value


@dataclass(frozen=True)
class PoseFormat:
    """How the tracker relay writes a pose line (the ``udp.pose`` section of a rig config)."""

    sensors: tuple[str, ...] = ("tip1", "tip2")
    fields: tuple[str, ...] = ("sensor", "t", "x", "y", "z", "roll", "pitch", "yaw")
    separator: str | None = ","          # None: any run of whitespace
    sensor_ids: Mapping[str, str] = field(default_factory=dict)  # wire id -> sensor name
    position_unit: str = "mm"
    time_unit: str = "s"
    max_abs_mm: float = 5000.0
    max_abs_deg: float = 360.0
    decimals: int = 3                    # digits after the point when formatting

    def __post_init__(self) -> None:
        where = "udp.pose"
        fields = tuple(self.fields)
        object.__setattr__(self, "fields", fields)
        object.__setattr__(self, "sensors", tuple(self.sensors))
        unknown = [f for f in fields if f not in KNOWN_FIELDS]
        if unknown:
            raise InputError(f"{where}.fields: unknown field {unknown[0]!r}; known: "
                             f"{', '.join(KNOWN_FIELDS)}")
        named = [f for f in fields if f != "_"]
        if len(set(named)) != len(named):
            raise InputError(f"{where}.fields: a field appears twice in {list(fields)}")
        missing = [f for f in POSITION_FIELDS if f not in fields]
        has_euler = [f for f in EULER_FIELDS if f in fields]
        has_quat = [f for f in QUAT_FIELDS if f in fields]
        if has_euler and has_quat:
            raise InputError(f"{where}.fields: give Euler angles or a quaternion, not both")
        if has_quat:
            missing += [f for f in QUAT_FIELDS if f not in fields]
        else:
            missing += [f for f in EULER_FIELDS if f not in fields]
        if missing:
            raise InputError(f"{where}.fields: missing {', '.join(missing)}")
        if "sensor" not in fields and len(self.sensors) != 1:
            raise InputError(f"{where}.fields: a 'sensor' field is needed for "
                             f"{len(self.sensors)} sensors")
        if self.position_unit not in POSITION_UNITS:
            raise InputError(f"{where}.position_unit: {self.position_unit!r}; known: "
                             f"{', '.join(POSITION_UNITS)}")
        if self.time_unit not in TIME_UNITS:
            raise InputError(f"{where}.time_unit: {self.time_unit!r}; known: "
                             f"{', '.join(TIME_UNITS)}")
        ids = dict(self.sensor_ids) or {s: s for s in self.sensors}
        for wid, name in ids.items():
            if name not in self.sensors:
                raise InputError(f"{where}.sensor_ids: {wid!r} maps to {name!r}, which is not "
                                 f"one of the rig's sensors {list(self.sensors)}")
            if not str(wid) or any(c.isspace() for c in str(wid)) or (
                    self.separator is not None and self.separator in str(wid)):
                raise InputError(f"{where}.sensor_ids: id {wid!r} cannot be written on the wire")
        if sorted(set(ids.values())) != sorted(self.sensors):
            lost = sorted(set(self.sensors) - set(ids.values()))
            raise InputError(f"{where}.sensor_ids: no wire id for sensor(s) {', '.join(lost)}")
        object.__setattr__(self, "sensor_ids", {str(k): v for k, v in ids.items()})
        if not (self.max_abs_mm > 0 and self.max_abs_deg > 0):
            raise InputError(f"{where}: max_abs_mm and max_abs_deg must be positive")
        object.__setattr__(self, "_index", {f: i for i, f in enumerate(fields) if f != "_"})
        object.__setattr__(self, "_wire_id", {v: k for k, v in self.sensor_ids.items()})

    # ------------------------------------------------------------ config
    @classmethod
    def from_section(cls, section: Mapping[str, Any] | None, sensors: Sequence[str],
                     where: str = "udp.pose") -> PoseFormat:
        """Build from the ``udp.pose`` mapping of a rig config; InputError names the field."""
        sec = dict(section or {})
        known = {"fields", "separator", "sensor_ids", "position_unit", "time_unit",
                 "max_abs_mm", "max_abs_deg", "decimals", "angles"}
        extra = sorted(set(sec) - known)
        if extra:
            raise InputError(f"{where}: unknown field {extra[0]!r}")
        kw: dict[str, Any] = {"sensors": tuple(sensors)}
        angles = sec.get("angles", "euler_deg")
        if angles not in ANGLE_KINDS:
            raise InputError(f"{where}.angles: {angles!r}; known: {', '.join(ANGLE_KINDS)}")
        if "fields" in sec:
            f = sec["fields"]
            if isinstance(f, str):
                f = f.replace(",", " ").split()
            if not isinstance(f, list) or not all(isinstance(x, str) for x in f):
                raise InputError(f"{where}.fields: must be a list of field names")
            kw["fields"] = tuple(f)
        else:
            ang = QUAT_FIELDS if angles == "quaternion" else EULER_FIELDS
            kw["fields"] = ("sensor", "t", *POSITION_FIELDS, *ang)
        if angles == "quaternion" and not set(QUAT_FIELDS) <= set(kw["fields"]):
            raise InputError(f"{where}.fields: angles is 'quaternion' but the fields lack "
                             "qw, qx, qy, qz")
        if angles == "euler_deg" and set(QUAT_FIELDS) & set(kw["fields"]):
            raise InputError(f"{where}.angles: the fields hold a quaternion; set "
                             "angles: quaternion")
        if "separator" in sec:
            kw["separator"] = _separator(sec["separator"], f"{where}.separator")
        if "sensor_ids" in sec:
            ids = sec["sensor_ids"]
            if isinstance(ids, list):  # the wire id of each sensor, in sensor order
                if len(ids) != len(sensors):
                    raise InputError(f"{where}.sensor_ids: {len(ids)} ids for "
                                     f"{len(sensors)} sensors")
                ids = {str(w): s for w, s in zip(ids, sensors, strict=True)}
            if not isinstance(ids, dict):
                raise InputError(f"{where}.sensor_ids: must map wire ids to sensor names")
            kw["sensor_ids"] = {str(k): v for k, v in ids.items()}
        for key in ("position_unit", "time_unit"):
            if key in sec:
                kw[key] = str(sec[key]).lower()
        for key in ("max_abs_mm", "max_abs_deg"):
            if key in sec:
                v = sec[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise InputError(f"{where}.{key}: must be a number, got {v!r}")
                kw[key] = float(v)
        if "decimals" in sec:
            d = sec["decimals"]
            if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 9:
                raise InputError(f"{where}.decimals: must be an integer 0-9, got {d!r}")
            kw["decimals"] = d
        return cls(**kw)

    @property
    def angles(self) -> str:
        return "quaternion" if "qw" in self.fields else "euler_deg"

    @property
    def has_time(self) -> bool:
        return "t" in self.fields

    # ------------------------------------------------------------ decode
    def parse(self, line: bytes | str, stats: WireStats | None = None) -> PoseLine | None:
        """Decode one pose line; ``None`` (counted in ``stats``) if it is rejected.

        Never raises, whatever the bytes.
        """
        if stats is None:
            stats = WireStats()
        stats.lines += 1
        text = _decode(line)
        if text is None:
            stats.malformed += 1
            return None
        tokens = _split(text.strip(), self.separator)
        if len(tokens) != len(self.fields):
            stats.malformed += 1
            return None
        idx: dict[str, int] = self._index  # type: ignore[attr-defined]
        values: dict[str, float] = {}
        for name, i in idx.items():
            if name == "sensor":
                continue
            v = _number(tokens[i])
            if v is None:
                stats.malformed += 1
                return None
            values[name] = v
        if "sensor" in idx:
            sensor = self.sensor_ids.get(tokens[idx["sensor"]])
            if sensor is None:
                stats.unknown_sensor += 1
                return None
        else:
            sensor = self.sensors[0]
        if not all(math.isfinite(v) for v in values.values()):
            stats.out_of_range += 1
            return None
        scale = POSITION_UNITS[self.position_unit]
        pos = (values["x"] * scale, values["y"] * scale, values["z"] * scale)
        if "qw" in values:
            q = (values["qw"], values["qx"], values["qy"], values["qz"])
            norm = math.sqrt(sum(c * c for c in q))
            if not 0.9 <= norm <= 1.1:
                stats.out_of_range += 1
                return None
            ang = quaternion_to_euler_deg(*(c / norm for c in q))
        else:
            ang = (values["roll"], values["pitch"], values["yaw"])
        if (max(abs(c) for c in pos) > self.max_abs_mm
                or max(abs(a) for a in ang) > self.max_abs_deg):
            stats.out_of_range += 1
            return None
        t = values["t"] * TIME_UNITS[self.time_unit] if "t" in values else None
        stats.valid += 1
        return PoseLine(sensor, t, (*pos, *ang))  # type: ignore[arg-type]

    # ------------------------------------------------------------ encode
    def format(self, sensor: str, t: float | None, pose: Sequence[float]) -> str:
        """Encode one reading (pose in mm/deg) as a line without the newline."""
        x, y, z, roll, pitch, yaw = (float(v) for v in pose)
        scale = POSITION_UNITS[self.position_unit]
        vals: dict[str, float] = {"x": x / scale, "y": y / scale, "z": z / scale}
        if self.angles == "quaternion":
            vals.update(zip(QUAT_FIELDS, euler_deg_to_quaternion(roll, pitch, yaw),
                            strict=True))
        else:
            vals.update(roll=roll, pitch=pitch, yaw=yaw)
        d = self.decimals
        out = []
        for f in self.fields:
            if f == "sensor":
                out.append(self._wire_id[sensor])  # type: ignore[attr-defined]
            elif f == "t":
                if t is None:
                    raise ValueError("this pose format carries a time field; give t")
                out.append(f"{t / TIME_UNITS[self.time_unit]:.6f}")
            elif f == "_":
                out.append("0")
            elif f in QUAT_FIELDS:
                out.append(f"{vals[f]:.{max(d, 6)}f}")
            else:
                out.append(f"{vals[f]:.{d}f}")
        sep = " " if self.separator is None else self.separator
        return sep.join(out)


# ---------------------------------------------------------------- commands
class Reply(NamedTuple):
    """A gateway reply: ``kind`` is 'ack' or 'nak'; ``t`` the rig time the command took
    effect (if the gateway says), ``reason`` the gateway's words for a nak."""

    kind: str
    seq: int
    t: float | None
    reason: str


@dataclass
class CommandStats:
    lines: int = 0
    valid: int = 0
    malformed: int = 0

    def as_dict(self) -> dict[str, int]:
        return {"lines": self.lines, "valid": self.valid, "malformed": self.malformed}


@dataclass(frozen=True)
class CommandFormat:
    """How a pressure command is written (the ``udp.command`` section of a rig config):
    ``<seq><sep><v1><sep>...<vN>`` with ``decimals`` digits, values in ``pressure_unit``.
    ``tolerance_kpa``: the coarsest wire resolution (:attr:`step_kpa`) a udp rig accepts
    (:meth:`check_resolution`)."""

    n: int
    separator: str | None = " "
    decimals: int = 2
    pressure_unit: str = "kpa"
    tolerance_kpa: float = 1.0

    def __post_init__(self) -> None:
        if self.pressure_unit not in PRESSURE_UNITS:
            raise InputError(f"udp.command.pressure_unit: {self.pressure_unit!r}; known: "
                             f"{', '.join(PRESSURE_UNITS)}")
        if not 0 <= self.decimals <= 6:
            raise InputError(f"udp.command.decimals: must be 0-6, got {self.decimals!r}")
        t = self.tolerance_kpa
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (
                math.isfinite(t) and t > 0):
            raise InputError(f"udp.command.tolerance_kpa: must be a positive number of kPa, "
                             f"got {t!r}")

    @property
    def step_kpa(self) -> float:
        """One step of the last decimal on the wire, in kPa: a set-point goes out within
        half of it (within one step when rounded toward the inside of the limits)."""
        return PRESSURE_UNITS[self.pressure_unit] / 10 ** self.decimals

    def check_resolution(self, where: str) -> None:
        """InputError naming ``udp.command.decimals`` when the wire is coarser than
        ``tolerance_kpa``: 1 decimal of MPa sends 149 kPa as 0.1 (100 kPa), 0 decimals
        every command of 0-499 kPa as 0."""
        if self.step_kpa > self.tolerance_kpa * (1 + 1e-9):
            unit = {"kpa": "kPa", "mpa": "MPa"}.get(self.pressure_unit, self.pressure_unit)
            raise InputError(
                f"{where}: field 'udp.command.decimals': {self.decimals} decimal"
                f"{'' if self.decimals == 1 else 's'} of {unit} is a step of "
                f"{self.step_kpa:g} kPa on the wire, coarser than the tolerance of "
                f"{self.tolerance_kpa:g} kPa (udp.command.tolerance_kpa); use more decimals "
                f"or a finer pressure_unit, or raise tolerance_kpa to accept it")

    @classmethod
    def from_section(cls, section: Mapping[str, Any] | None, n: int,
                     where: str = "udp.command") -> CommandFormat:
        sec = dict(section or {})
        kw: dict[str, Any] = {"n": n}
        if "separator" in sec:
            kw["separator"] = _separator(sec["separator"], f"{where}.separator")
        if "decimals" in sec:
            d = sec["decimals"]
            if isinstance(d, bool) or not isinstance(d, int):
                raise InputError(f"{where}.decimals: must be an integer, got {d!r}")
            kw["decimals"] = d
        if "pressure_unit" in sec:
            kw["pressure_unit"] = str(sec["pressure_unit"]).lower()
        if "tolerance_kpa" in sec:
            kw["tolerance_kpa"] = sec["tolerance_kpa"]
        return cls(**kw)

    @property
    def _sep(self) -> str:
        return " " if self.separator is None else self.separator

    def wire_values(self, pressures_kpa: Sequence[float],
                    p_min: Sequence[float] | None = None,
                    p_max: Sequence[float] | None = None) -> list[str]:
        """The numbers written on the wire for these set-points (kPa).

        Each is the nearest number with ``decimals`` digits in ``pressure_unit``; when that
        number, read back and converted to kPa, would fall outside ``[p_min, p_max]`` it is
        moved one step at a time toward the inside of the interval, so the value the gateway
        reads is always within the limits: read as :meth:`parse` reads it (a double times
        the unit) and also exactly (the decimal times the unit, up to the limits' own
        representation error of 1e-12). A set-point of exactly 0 (a
        vent) is written as 0, whatever ``p_min``. Raises ValueError for a non-finite value
        or when no number of this resolution lies within the limits.
        """
        f = PRESSURE_UNITS[self.pressure_unit]
        scale = 10 ** self.decimals
        out = []
        for i, p in enumerate(pressures_kpa):
            p = float(p)
            if not math.isfinite(p):
                raise ValueError(f"set-point {i + 1} is {p}, not a finite pressure")
            if p == 0.0:
                out.append(self._token(0))
                continue
            n = round(p / f * scale)
            if p_min is not None and p_max is not None:
                n = self._inside(n, float(p_min[i]), float(p_max[i]), i)
            out.append(self._token(n))
        return out

    def _token(self, n: int) -> str:
        d = self.decimals
        digits = str(abs(n)).rjust(d + 1, "0")
        text = digits if d == 0 else f"{digits[:-d]}.{digits[-d:]}"
        return f"-{text}" if n < 0 else text

    def _kpa(self, n: int) -> tuple[float, Fraction]:
        """The value of wire integer ``n`` in kPa: as a double (``float(token) * unit``, the
        way :meth:`parse` reads it) and exactly."""
        f = PRESSURE_UNITS[self.pressure_unit]
        return float(self._token(n)) * f, Fraction(n, 10 ** self.decimals) * Fraction(f)

    def _inside(self, n: int, lo: float, hi: float, i: int) -> int:
        # exactly: within the limits up to their own representation error as doubles (a
        # limit written 0.4 is stored as 0.400000000000000022..., and 0.4 on the wire is it)
        slack = Fraction(max(abs(lo), abs(hi))) * Fraction(1, 10 ** 12)
        flo, fhi = Fraction(lo) - slack, Fraction(hi) + slack

        def side(k: int) -> int:  # -1 below the interval, +1 above, 0 inside
            approx, exact = self._kpa(k)
            if approx > hi or exact > fhi:
                return 1
            if approx < lo or exact < flo:
                return -1
            return 0

        first = side(n)
        if first == 0:
            return n
        step = -first
        for _ in range(4):  # one step nearly always suffices; a few guard float ties
            n += step
            now = side(n)
            if now == 0:
                return n
            if now != first:
                break
        raise ValueError(f"no {self.decimals}-decimal value in {self.pressure_unit} lies "
                         f"within [{lo:g}, {hi:g}] kPa (set-point {i + 1})")

    def quantise(self, pressures_kpa: Sequence[float], p_min: Sequence[float] | None = None,
                 p_max: Sequence[float] | None = None) -> list[float]:
        """The set-points (kPa) as the gateway reads them after formatting and parsing."""
        f = PRESSURE_UNITS[self.pressure_unit]
        return [float(tok) * f for tok in self.wire_values(pressures_kpa, p_min, p_max)]

    def format(self, seq: int, pressures_kpa: Sequence[float],
               p_min: Sequence[float] | None = None,
               p_max: Sequence[float] | None = None) -> bytes:
        """The command line for these set-points; with limits, every value on the wire is
        within them (:meth:`wire_values`)."""
        if len(pressures_kpa) != self.n:
            raise ValueError(f"need {self.n} pressures, got {len(pressures_kpa)}")
        vals = self.wire_values(pressures_kpa, p_min, p_max)
        return (self._sep.join([str(int(seq)), *vals]) + "\n").encode("ascii")

    def parse(self, line: bytes | str,
              stats: CommandStats | None = None) -> tuple[int, list[float]] | None:
        """Gateway side: ``(seq, pressures in kPa)`` or None (counted) for a bad line.
        Values are not range-checked here: the gateway's own limits do that."""
        if stats is None:
            stats = CommandStats()
        stats.lines += 1
        text = _decode(line)
        tokens = None if text is None else _split(text.strip(), self.separator)
        if tokens is None or len(tokens) != self.n + 1 or _UINT.fullmatch(tokens[0]) is None:
            stats.malformed += 1
            return None
        vals = [_number(tok) for tok in tokens[1:]]
        if any(v is None for v in vals):
            stats.malformed += 1
            return None
        f = PRESSURE_UNITS[self.pressure_unit]
        stats.valid += 1
        return int(tokens[0]), [v * f for v in vals]  # type: ignore[operator]

    # ------------------------------------------------------------ sessions
    def format_session(self, seq: int, kind: str, session: str) -> bytes:
        """``<seq> hello <session>`` (or ``bye``), with the command separator."""
        if kind not in SESSION_KINDS or not is_session_id(session):
            raise ValueError(f"bad session line {kind!r} {session!r}")
        return (self._sep.join([str(int(seq)), kind, session]) + "\n").encode("ascii")

    def parse_session(self, line: bytes | str) -> tuple[int, str, str] | None:
        """Gateway side: ``(seq, 'hello' | 'bye', session)``, or None if the line is not a
        session line."""
        text = _decode(line)
        if text is None:
            return None
        tokens = _split(text.strip(), self.separator)
        if len(tokens) != 3 or _UINT.fullmatch(tokens[0]) is None \
                or tokens[1].lower() not in SESSION_KINDS or not is_session_id(tokens[2]):
            return None
        return int(tokens[0]), tokens[1].lower(), tokens[2]

    # ------------------------------------------------------------ pacing
    def format_read(self, t: float) -> bytes:
        """``read <t>``: this client is reading the pose stream up to rig time ``t`` (the
        end of its current read); a gateway that paces its stream (``scp serve``) runs at
        most a bounded lead beyond it. Unanswered; other gateways ignore it as malformed."""
        return (self._sep.join(["read", f"{float(t):.6f}"]) + "\n").encode("ascii")

    def parse_read(self, line: bytes | str) -> float | None:
        """Gateway side: the rig time of a ``read <t>`` line, or None if it is not one."""
        text = _decode(line)
        if text is None:
            return None
        tokens = _split(text.strip(), self.separator)
        if len(tokens) != 2 or tokens[0].lower() != "read":
            return None
        t = _number(tokens[1])
        return t if t is not None and math.isfinite(t) else None

    # ------------------------------------------------------------ replies
    @staticmethod
    def format_ack(seq: int, t: float | None = None) -> bytes:
        return (f"ack {int(seq)}" + ("" if t is None else f" {t:.6f}") + "\n").encode("ascii")

    @staticmethod
    def format_nak(seq: int, reason: str) -> bytes:
        clean = " ".join(reason.encode("ascii", "replace").decode("ascii").split())
        return f"nak {int(seq)} {clean or 'refused'}\n".encode("ascii")

    @staticmethod
    def parse_reply(line: bytes | str) -> Reply | None:
        """``ack <seq> [<t>]`` or ``nak <seq> <reason...>``; None for anything else."""
        text = _decode(line)
        if text is None:
            return None
        tokens = text.strip().split()
        if len(tokens) < 2 or tokens[0].lower() not in ("ack", "nak") \
                or _UINT.fullmatch(tokens[1]) is None:
            return None
        kind, seq = tokens[0].lower(), int(tokens[1])
        if kind == "ack":
            if len(tokens) > 3:
                return None
            t = _number(tokens[2]) if len(tokens) == 3 else None
            if len(tokens) == 3 and (t is None or not math.isfinite(t)):
                return None
            return Reply("ack", seq, t, "")
        return Reply("nak", seq, None, " ".join(tokens[2:]) or "refused")


def is_session_id(value: Any) -> bool:
    """1-64 characters of letters, digits, '.', '_' and '-'."""
    return isinstance(value, str) and _SESSION.fullmatch(value) is not None


def is_reply(line: bytes) -> bool:
    """Cheap test used by the receiver to route gateway replies away from the pose parser."""
    head = line.lstrip()[:4].lower()
    return head.startswith((b"ack ", b"nak "))
