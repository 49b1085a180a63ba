"""Sizes that cannot run are refused up front, naming the field or option and the limit
(issue 20, part 3): before, a plan with ``repeats: 100000000`` made ``scp sweep --dry-run``
grow to 5.6 GB, and ``scp reach --random 100000000`` grew until the kernel killed it."""

from __future__ import annotations

import json
import re

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scp.acquire.plan import MAX_CONFIGURATIONS, MAX_READ_S, MAX_TRIALS
from scp.targets import MAX_TARGETS
from tests.conftest import SIM_YAML, SMALL_PLAN, run_cli

SMALL = SMALL_PLAN.read_text()
N_SMALL = 11  # configurations of the small plan


def _plan(tmp_path, text: str):
    path = tmp_path / "plan.yaml"
    path.write_text(text)
    return path


def _dry_run(tmp_path, plan, *extra):
    return run_cli("sweep", "--rig", SIM_YAML, "--plan", plan, "--dry-run", *extra,
                   "-o", tmp_path / "ds.parquet")


def _refused(r, pattern: str) -> None:
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert re.search(pattern, lines[0]), lines[0]


def _with(**fields) -> str:
    text = SMALL
    for key, value in fields.items():
        text, n = re.subn(rf"(?m)^{key}: .*$", f"{key}: {value}", text)
        assert n == 1, key
    return text


@pytest.mark.parametrize("text, pattern", [
    (_with(repeats=10 ** 8), rf"field 'repeats' is 100000000: at most {MAX_TRIALS} trials"),
    (_with(repeats=10 ** 12), r"field 'repeats' is 1000000000000: at most"),
    (_with(repeats=MAX_TRIALS // N_SMALL + 1),
     rf"field 'repeats' is {MAX_TRIALS // N_SMALL + 1}: .* x {N_SMALL} configurations = "
     rf"\d+ trials, at most {MAX_TRIALS}"),
    ("schema: scp.plan/1\ndesign: {kind: lhs, n: 100000000}\nrepeats: 1\n",
     rf"field 'design\[0\].n' is 100000000: at most {MAX_CONFIGURATIONS} configurations"),
    ("schema: scp.plan/1\ndesign: {kind: factorial, levels: [" +
     ", ".join(str(5 * i) for i in range(100)) + "]}\nrepeats: 1\n",
     r"field 'design\[0\].levels' gives 1000000000000 configurations \(100 x 100 x 100 x 100 "
     rf"x 100 x 100\): at most {MAX_CONFIGURATIONS}"),
    ("schema: scp.plan/1\ndesign:\n" + "".join(
        f"  - {{kind: lhs, n: 40000, seed: {i}}}\n" for i in range(2)) + "repeats: 1\n",
     rf"field 'design' gives 80000 configurations: at most {MAX_CONFIGURATIONS}"),
    (SMALL.replace("settle:\n", "settle:\n  window_s: 1.0e9\n", 1),
     rf"field 'settle.window_s' is 1000000000.0: at most {MAX_READ_S:g} s"),
    (SMALL.replace("settle:\n", "settle:\n  chunk_s: 1.0e7\n", 1),
     r"field 'settle.chunk_s' is 10000000.0: at most"),
])
def test_a_plan_too_big_to_run_is_refused_by_dry_run(tmp_path, text, pattern):
    r = _dry_run(tmp_path, _plan(tmp_path, text))
    _refused(r, pattern)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.yaml"]


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(repeats=st.one_of(st.integers(1, 30),
                         st.integers(MAX_TRIALS // N_SMALL + 1, 10 ** 15)))
def test_dry_run_answers_every_repeats_count(tmp_path, repeats):
    """Any repeats count is answered at once: the trials when they can run, else exit 2."""
    r = _dry_run(tmp_path, _plan(tmp_path, _with(repeats=repeats)), "--json")
    if repeats * N_SMALL <= MAX_TRIALS:
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["trials"] == repeats * N_SMALL
    else:
        _refused(r, rf"field 'repeats' is {repeats}: .*at most {MAX_TRIALS}")


@pytest.mark.parametrize("n", [10 ** 8, 10 ** 12, MAX_TARGETS + 1])
def test_reach_random_beyond_the_limit_is_refused(tmp_path, n, sim_small):
    r = run_cli("reach", "--rig", SIM_YAML, "--calibration", sim_small.calibration,
                "--model", sim_small.model, "--random", n, "-o", tmp_path / "r.parquet")
    _refused(r, rf"--random {n}: at most {MAX_TARGETS} targets")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, pattern", [
    (["--random", 10 ** 8], rf"--random 100000000: at most {MAX_TARGETS} targets"),
    (["--grid", "xy", "--grid-size", 10 ** 4],
     rf"--grid-size 10000 \(10000 x 10000 points\): at most {MAX_TARGETS} targets"),
])
def test_validate_sizes_beyond_the_limit_are_refused(tmp_path, args, pattern, sim_small):
    r = run_cli("validate", "--rig", SIM_YAML, "--calibration", sim_small.calibration,
                "--model", sim_small.model, *args, "-o", tmp_path / "v.parquet")
    _refused(r, pattern)
    assert list(tmp_path.iterdir()) == []


def test_the_api_refuses_too_many_random_targets(sim_small):
    import scp

    with pytest.raises(scp.InputError, match=f"random {10 ** 9}: at most {MAX_TARGETS}"):
        scp.validate(SIM_YAML, sim_small.calibration, sim_small.model,
                     scp.RandomTargets(10 ** 9))


@pytest.mark.parametrize("args, pattern", [
    (["--duration", "1e8"], r"--duration 1e\+08: at most 3600 s"),
    (["--settle", "1e9"], r"--settle 1e\+09: at most 3600 s"),
])
def test_calibrate_durations_beyond_the_limit_are_refused(tmp_path, args, pattern):
    """Before: the recording is held in memory, and ``--duration 100000000`` grew until
    killed."""
    r = run_cli("calibrate", "--rig", SIM_YAML, *args, "-o", tmp_path / "cal.yaml")
    _refused(r, pattern)
    assert list(tmp_path.iterdir()) == []
