"""The UDP line codec (scp.rig.wire): property-based and example tests."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.errors import InputError
from scp.rig.wire import (
    POSITION_UNITS,
    TIME_UNITS,
    CommandFormat,
    CommandStats,
    PoseFormat,
    WireStats,
    euler_deg_to_quaternion,
    quaternion_to_euler_deg,
    split_lines,
)

SENSORS = ("tip1", "tip2")

FORMATS = {
    "default": PoseFormat(sensors=SENSORS),
    "polhemus": PoseFormat.from_section(
        {"fields": ["sensor", "t", "x", "y", "z", "yaw", "pitch", "roll"],
         "separator": "whitespace", "sensor_ids": {"1": "tip1", "2": "tip2"},
         "position_unit": "cm", "time_unit": "ms"},
        SENSORS),
    "quaternion": PoseFormat.from_section(
        {"angles": "quaternion", "separator": ";", "position_unit": "in"}, SENSORS),
    "single": PoseFormat.from_section(
        {"fields": ["x", "y", "z", "roll", "pitch", "yaw", "_"], "separator": "whitespace"},
        ("tip",)),
}

# a token alphabet that makes near-valid lines likely, so both branches are exercised
TOKENS = st.one_of(
    st.sampled_from(["tip1", "tip2", "1", "2", "tip3", "", "nan", "inf", "-", ".", "1e400",
                     "1_0", "0x10", "+.5", "5.", "-0.0", "1e-3", "\u00e9", "\x00"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**6, 10**6).map(str),
    st.text(max_size=6),
)
SEPARATORS = st.sampled_from([",", " ", ";", "\t", ", ", "  "])


@st.composite
def near_lines(draw) -> bytes:
    tokens = draw(st.lists(TOKENS, min_size=0, max_size=10))
    sep = draw(SEPARATORS)
    return sep.join(tokens).encode("utf-8", "surrogatepass")


ANY_LINE = st.one_of(st.binary(max_size=120), near_lines())


@st.composite
def mutated_lines(draw, fmt: PoseFormat) -> bytes:
    """A valid line of ``fmt``, then maybe one mutation: both outcomes are common."""
    vals = draw(st.lists(st.floats(-6000, 6000, allow_nan=False), min_size=7, max_size=7))
    line = fmt.format(draw(st.sampled_from(fmt.sensors)), abs(vals[0]),
                      [vals[1], vals[2], vals[3], vals[4] / 20, vals[5] / 20, vals[6] / 20])
    sep = fmt.separator or " "
    tokens = line.split(sep)
    kind = draw(st.sampled_from(["none", "replace", "drop", "insert", "truncate", "dup"]))
    if kind == "replace":
        tokens[draw(st.integers(0, len(tokens) - 1))] = draw(TOKENS)
    elif kind == "drop":
        del tokens[draw(st.integers(0, len(tokens) - 1))]
    elif kind == "dup":
        tokens.append(tokens[-1])
    out = sep.join(tokens).encode("utf-8", "surrogatepass")
    if kind == "insert":
        i = draw(st.integers(0, len(out)))
        out = out[:i] + draw(st.binary(min_size=1, max_size=3)) + out[i:]
    elif kind == "truncate":
        out = out[:draw(st.integers(0, len(out)))]
    return out


@pytest.mark.parametrize("name", sorted(FORMATS))
@settings(max_examples=300, deadline=None)
@given(line=ANY_LINE)
def test_any_bytes_is_a_sample_or_counted_once(name: str, line: bytes) -> None:
    check_sample_or_counted(FORMATS[name], line)


@pytest.mark.parametrize("name", sorted(FORMATS))
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_mutated_valid_lines_are_a_sample_or_counted_once(name: str, data) -> None:
    fmt = FORMATS[name]
    check_sample_or_counted(fmt, data.draw(mutated_lines(fmt)))


def test_the_mutation_strategy_reaches_both_outcomes() -> None:
    fmt = FORMATS["default"]
    stats = WireStats()

    @settings(max_examples=400, deadline=None, derandomize=True, database=None)
    @given(data=st.data())
    def parse_some(data) -> None:
        fmt.parse(data.draw(mutated_lines(fmt)), stats)

    parse_some()  # derandomized: the same 400 lines every run, so the counts are stable
    assert stats.valid > 10 and stats.malformed > 10 and stats.out_of_range > 2


def check_sample_or_counted(fmt: PoseFormat, line: bytes) -> None:
    stats = WireStats()
    out = fmt.parse(line, stats)
    assert stats.lines == 1
    if out is None:
        assert stats.valid == 0 and stats.rejected == 1
    else:
        assert stats.valid == 1 and stats.rejected == 0
        assert out.sensor in fmt.sensors
        assert len(out.pose) == 6 and all(math.isfinite(v) for v in out.pose)
        assert max(abs(v) for v in out.pose[:3]) <= fmt.max_abs_mm
        assert max(abs(v) for v in out.pose[3:]) <= fmt.max_abs_deg
        assert (out.t is None) == (not fmt.has_time)


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=400))
def test_any_datagram_splits_into_lines_each_counted(data: bytes) -> None:
    fmt = FORMATS["default"]
    stats = WireStats()
    lines = split_lines(data)
    results = [fmt.parse(ln, stats) for ln in lines]
    assert stats.lines == len(lines)
    assert stats.valid == sum(r is not None for r in results)
    assert stats.valid + stats.rejected == stats.lines
    assert all(b"\n" not in ln and b"\r" not in ln and ln.strip() for ln in lines)


POS = st.floats(-1500, 1500, allow_nan=False)
ANG = st.floats(-179.0, 179.0, allow_nan=False)


@pytest.mark.parametrize("name", sorted(FORMATS))
@settings(max_examples=200, deadline=None)
@given(sensor=st.sampled_from(SENSORS), t=st.floats(0, 1e5), x=POS, y=POS, z=POS,
       roll=ANG, pitch=st.floats(-85.0, 85.0), yaw=ANG)
def test_format_then_parse_round_trips(name, sensor, t, x, y, z, roll, pitch, yaw) -> None:
    fmt = FORMATS[name]
    if sensor not in fmt.sensors:
        sensor = fmt.sensors[0]
    line = fmt.format(sensor, t, (x, y, z, roll, pitch, yaw))
    stats = WireStats()
    got = fmt.parse(line.encode("ascii"), stats)
    assert got is not None, (line, stats)
    assert got.sensor == sensor
    # positions are written with `decimals` digits in the wire unit
    pos_tol = 0.5 * 10 ** -fmt.decimals * POSITION_UNITS[fmt.position_unit] + 1e-9
    for a, b in zip(got.pose[:3], (x, y, z), strict=True):
        assert abs(a - b) <= pos_tol
    ang_tol = 2e-3 if fmt.angles == "quaternion" else 0.5 * 10 ** -fmt.decimals + 1e-9
    for a, b in zip(got.pose[3:], (roll, pitch, yaw), strict=True):
        assert abs(a - b) <= ang_tol
    if fmt.has_time:
        assert abs(got.t - t) <= 0.5e-6 * TIME_UNITS[fmt.time_unit] + 1e-9


@settings(max_examples=300, deadline=None)
@given(roll=st.floats(-180, 180), pitch=st.floats(-89.5, 89.5), yaw=st.floats(-180, 180))
def test_quaternion_euler_round_trip(roll, pitch, yaw) -> None:
    q = euler_deg_to_quaternion(roll, pitch, yaw)
    assert abs(sum(c * c for c in q) - 1) < 1e-12
    r2, p2, y2 = quaternion_to_euler_deg(*q)

    def same_angle(a, b):
        return abs((a - b + 180) % 360 - 180) < 1e-6

    assert same_angle(p2, pitch)
    # near +/-180 deg roll and yaw wrap; compare on the circle
    assert same_angle(r2, roll) and same_angle(y2, yaw)


def test_quaternion_examples_match_the_zyx_convention() -> None:
    assert quaternion_to_euler_deg(1, 0, 0, 0) == (0.0, 0.0, 0.0)
    h = math.sqrt(0.5)
    r, p, y = quaternion_to_euler_deg(h, 0, 0, h)  # 90 deg about z
    assert abs(y - 90) < 1e-9 and abs(r) < 1e-9 and abs(p) < 1e-9
    r, p, y = quaternion_to_euler_deg(h, h, 0, 0)  # 90 deg about x
    assert abs(r - 90) < 1e-9 and abs(y) < 1e-9


# ---------------------------------------------------------------- examples
def test_polhemus_like_line_in_cm_and_ms() -> None:
    fmt = FORMATS["polhemus"]
    stats = WireStats()
    got = fmt.parse(b"2   1500   1.5  -2.0  39.81   30.0  -1.25  0.1\r\n", stats)
    assert got is not None
    assert got.sensor == "tip2"
    assert got.t == pytest.approx(1.5)
    assert got.pose == pytest.approx((15.0, -20.0, 398.1, 0.1, -1.25, 30.0))


def test_units_inches_and_quaternion() -> None:
    fmt = FORMATS["quaternion"]
    h = math.sqrt(0.5)
    got = fmt.parse(f"tip1;0.5;1;0;-2;{h};0;0;{h}".encode())
    assert got is not None
    assert got.pose[:3] == pytest.approx((25.4, 0.0, -50.8))
    assert got.pose[5] == pytest.approx(90.0)


@pytest.mark.parametrize(("line", "reason"), [
    (b"", "malformed"),
    (b"tip1,1,2,3", "malformed"),
    (b"tip1,1,0,0,0,0,0,0,0", "malformed"),
    (b"tip1,1,0,0,abc,0,0,0", "malformed"),
    (b"tip1,1,0,0,1_000,0,0,0", "malformed"),       # Python-only syntax is not plain decimal
    (b"tip1,1,0,0,0x10,0,0,0", "malformed"),
    (b"tip1,nan,0,0,0,0,0,0", "malformed"),
    (b"tip1,1,0,0,0,0,0,inf", "malformed"),
    ("tip1,1,0,0,0,0,0,\u00e9".encode(), "malformed"),
    (b"\xff\xfe", "malformed"),
    (b"tip9,1,0,0,0,0,0,0", "unknown_sensor"),
    (b"tip1,1,6000,0,0,0,0,0", "out_of_range"),
    (b"tip1,1,0,0,0,0,400,0", "out_of_range"),
    (b"tip1,1,1e400,0,0,0,0,0", "out_of_range"),
])
def test_rejections_are_counted_by_reason(line: bytes, reason: str) -> None:
    stats = WireStats()
    assert FORMATS["default"].parse(line, stats) is None
    assert getattr(stats, reason) == 1 and stats.rejected == 1


def test_quaternion_far_from_unit_is_out_of_range() -> None:
    stats = WireStats()
    assert FORMATS["quaternion"].parse(b"tip1;0;0;0;0;2;0;0;0", stats) is None
    assert stats.out_of_range == 1
    # slightly off unit norm is renormalised
    got = FORMATS["quaternion"].parse(b"tip1;0;0;0;0;1.02;0;0;0")
    assert got is not None and got.pose[3:] == pytest.approx((0, 0, 0))


@pytest.mark.parametrize(("section", "fragment"), [
    ({"fields": ["sensor", "t", "x", "y", "roll", "pitch", "yaw"]}, "missing z"),
    ({"angles": "quaternion",
      "fields": ["sensor", "t", "x", "y", "z", "roll", "pitch", "yaw", "qw", "qx", "qy", "qz"]},
     "not both"),
    ({"fields": ["sensor", "t", "x", "y", "z", "qw", "qx", "qy", "qz"]}, "set angles: quaternion"),
    ({"fields": ["sensor", "x", "x", "y", "z", "roll", "pitch", "yaw"]}, "twice"),
    ({"fields": ["sensor", "t", "x", "y", "z", "roll", "pitch", "yawn"]}, "unknown field"),
    ({"position_unit": "furlong"}, "position_unit"),
    ({"time_unit": "min"}, "time_unit"),
    ({"angles": "radians"}, "angles"),
    ({"angles": "quaternion", "fields": ["sensor", "t", "x", "y", "z", "roll", "pitch", "yaw"]},
     "lack qw"),
    ({"sensor_ids": {"1": "tip1"}}, "no wire id for sensor(s) tip2"),
    ({"sensor_ids": {"1": "tip1", "2": "elbow"}}, "elbow"),
    ({"separator": "x"}, "separator"),
    ({"fields": ["t", "x", "y", "z", "roll", "pitch", "yaw"]}, "'sensor' field is needed"),
    ({"colour": "red"}, "unknown field 'colour'"),
])
def test_bad_pose_sections_are_input_errors(section: dict, fragment: str) -> None:
    with pytest.raises(InputError, match="udp.pose") as err:
        PoseFormat.from_section(section, SENSORS)
    assert fragment in str(err.value)


def test_sensor_ids_as_a_list_follow_sensor_order() -> None:
    fmt = PoseFormat.from_section({"sensor_ids": [7, 8]}, SENSORS)
    assert fmt.parse(b"8,0,1,2,3,0,0,0").sensor == "tip2"
    assert fmt.format("tip1", 0.0, (0,) * 6).startswith("7,")


# ---------------------------------------------------------------- commands
N6 = st.lists(st.floats(0, 600, allow_nan=False), min_size=6, max_size=6)


@pytest.mark.parametrize("section", [{}, {"separator": ",", "decimals": 3},
                                     {"pressure_unit": "bar", "decimals": 4}])
@settings(max_examples=150, deadline=None)
@given(seq=st.integers(0, 2**32), p=N6)
def test_command_round_trip(section, seq, p) -> None:
    fmt = CommandFormat.from_section(section, 6)
    line = fmt.format(seq, p)
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    got = fmt.parse(line)
    assert got is not None
    assert got[0] == seq
    assert got[1] == pytest.approx(fmt.quantise(p), abs=1e-9)
    step = 10 ** -fmt.decimals * {"kpa": 1, "bar": 100}[fmt.pressure_unit]
    assert max(abs(a - b) for a, b in zip(got[1], p, strict=True)) <= step / 2 + 1e-9


def test_command_line_example() -> None:
    fmt = CommandFormat(n=6)
    assert fmt.format(17, [120, 0, 0, 250.5, 0, 0]) == b"17 120.00 0.00 0.00 250.50 0.00 0.00\n"


@settings(max_examples=300, deadline=None)
@given(line=ANY_LINE)
def test_any_bytes_to_the_gateway_parse_or_count(line: bytes) -> None:
    stats = CommandStats()
    got = CommandFormat(n=6).parse(line, stats)
    assert stats.lines == 1 and stats.valid + stats.malformed == 1
    if got is not None:
        assert len(got[1]) == 6 and got[0] >= 0
    CommandFormat.parse_reply(line)  # never raises


def test_replies_round_trip() -> None:
    r = CommandFormat.parse_reply(CommandFormat.format_ack(5, 12.25))
    assert (r.kind, r.seq, r.t) == ("ack", 5, pytest.approx(12.25))
    r = CommandFormat.parse_reply(CommandFormat.format_ack(6))
    assert (r.kind, r.seq, r.t) == ("ack", 6, None)
    r = CommandFormat.parse_reply(CommandFormat.format_nak(7, "p1 = 550 kPa\nis over"))
    assert (r.kind, r.seq, r.reason) == ("nak", 7, "p1 = 550 kPa is over")
    for bad in (b"ack", b"ack x", b"ack 1 nan", b"ack 1 2 3", b"hello 1", b"\xff"):
        assert CommandFormat.parse_reply(bad) is None
