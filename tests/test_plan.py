"""Sweep plans: parsing, designs, limits, and the ordering into monotonic passes."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.acquire.plan import (
    estimate_rig_time,
    greedy_chains,
    is_monotone_pass,
    load_plan,
    optimal_chains,
    order_passes,
    schedule,
)
from scp.errors import InputError

ACT = [f"p{i}" for i in range(1, 7)]
LO = np.zeros(6)
HI = np.full(6, 500.0)
ROOT = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "plan.yaml"
    p.write_text("schema: scp.plan/1\n" + text)
    return p


def width_of_grid(levels: int, dims: int) -> int:
    """Largest rank level of a product of chains (de Bruijn et al.): the minimum number of
    chains covering the full factorial grid."""
    ranks = np.array(list(itertools.product(range(levels), repeat=dims))).sum(axis=1)
    return int(np.bincount(ranks).max())


def test_defaults_follow_the_paper(tmp_path):
    plan = load_plan(write(tmp_path, "design: {kind: factorial, levels: [0, 500]}\n"))
    assert plan.repeats == 20
    assert plan.settle.speed_mm_s == 0.1 and plan.settle.rate_deg_s == 0.05
    assert plan.settle.hold_s == 0.2 and plan.settle.window_s == 0.5
    assert plan.configurations(ACT, LO, HI).shape == (64, 6)


def test_factorial_per_actuator_and_per_segment(tmp_path):
    plan = load_plan(write(tmp_path, """
design:
  - kind: factorial
    levels: {p1: [0, 100, 200], p4: [0, 300]}
  - kind: factorial
    groups:
      - {actuators: [p1, p2, p3], levels: [0, 250]}
      - {actuators: [p4, p5, p6], levels: [0, 200, 400]}
"""))
    c = plan.configurations(ACT, LO, HI)
    first = c[:6]
    assert set(first[:, 0]) == {0, 100, 200} and set(first[:, 3]) == {0, 300}
    assert np.all(first[:, [1, 2, 4, 5]] == 0)
    # 8 * 27 = 216 from the grouped grid; the all-zero vector is shared (deduplicated)
    assert len(c) == 6 + 216 - 1
    assert len(np.unique(c, axis=0)) == len(c)


def test_lhs_is_seeded_and_within_limits(tmp_path):
    plan = load_plan(write(tmp_path, """
seed: 3
design: {kind: lhs, n: 50, min_kpa: 100, max_kpa: [400, 400, 400, 300, 300, 300]}
"""))
    a = plan.configurations(ACT, LO, HI)
    b = plan.configurations(ACT, LO, HI)
    c = plan.configurations(ACT, LO, HI, seed=4)
    assert a.shape == (50, 6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.min() >= 100 and a[:, :3].max() <= 400 and a[:, 3:].max() <= 300
    # Latin: each of the 50 strata of every axis holds exactly one point
    strata = np.floor((a[:, 0] - 100) / 300 * 50).astype(int)
    assert sorted(strata) == list(range(50))


def test_explicit_list_and_beyond_limits_refused(tmp_path):
    plan = load_plan(write(tmp_path, "design: {kind: list, configs: [[0,0,0,0,0,600]]}\n"))
    with pytest.raises(InputError, match=r"p6 = 600 kPa is above the rig's limit 500"):
        plan.configurations(ACT, LO, HI)
    plan = load_plan(write(tmp_path, "design: {kind: list, configs: [[0,0,0,0,0]]}\n"))
    with pytest.raises(InputError, match=r"configs\[0\]' must have 6 values"):
        plan.configurations(ACT, LO, HI)


@pytest.mark.parametrize("text, match", [
    ("design: {kind: grid}\n", "design\\[0\\].kind"),
    ("design: {kind: factorial, levels: [0]}\nrepeats: 0\n", "repeats"),
    ("design: {kind: factorial, levels: [0]}\nsettle: {speed_mm_s: -1}\n", "settle.speed_mm_s"),
    ("design: {kind: factorial, levels: [0]}\nsettle: {speedd: 1}\n", "settle.speedd"),
    ("design: {kind: factorial, levels: {q9: [0]}}\n", "q9"),
    ("design: {kind: lhs, n: -4}\n", "design\\[0\\].n"),
    ("design: {kind: factorial, levels: [0]}\norder: {method: best}\n", "order.method"),
])
def test_bad_plans_name_the_field(tmp_path, text, match):
    with pytest.raises(InputError, match=match):
        load_plan(write(tmp_path, text)).configurations(ACT, LO, HI)


def test_wrong_schema(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("schema: scp.rig/1\nname: x\n")
    with pytest.raises(InputError, match="expected 'scp.plan/1'"):
        load_plan(p)


@pytest.mark.parametrize("levels, dims", [(2, 6), (3, 4), (3, 6), (4, 6)])
def test_full_factorial_needs_exactly_its_width_in_passes(levels, dims):
    lv = np.linspace(0, 500, levels)
    c = np.array(list(itertools.product(lv, repeat=dims)))
    passes = order_passes(c, "optimal")
    assert len(passes) == width_of_grid(levels, dims)
    assert sorted(i for p in passes for i in p) == list(range(len(c)))
    assert all(is_monotone_pass(c, p) for p in passes)
    # the chains step one level of one actuator at a time (a symmetric chain decomposition)
    step = lv[1] - lv[0]
    for p in passes:
        if len(p) > 1:
            assert np.abs(np.diff(c[p], axis=0)).max() <= step + 1e-9


configs_strategy = st.integers(1, 6).flatmap(lambda d: st.lists(
    st.lists(st.sampled_from([0.0, 50.0, 100.0, 250.0, 500.0]), min_size=d, max_size=d),
    min_size=1, max_size=60))


@settings(max_examples=60, deadline=None)
@given(configs_strategy, st.sampled_from(["optimal", "greedy", "auto"]))
def test_every_pass_is_monotone_and_covers_the_plan(rows, method):
    c = np.unique(np.array(rows), axis=0)
    passes = order_passes(c, method)
    assert sorted(i for p in passes for i in p) == list(range(len(c)))
    for p in passes:
        assert is_monotone_pass(c, p)
        seq = c[p]
        assert np.all(np.diff(seq, axis=0) >= 0)


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 5), st.integers(5, 80), st.integers(0, 10_000))
def test_optimal_cover_is_minimal_and_greedy_never_beats_it(dims, n, seed):
    rng = np.random.default_rng(seed)
    c = np.unique(rng.integers(0, 4, size=(n, dims)).astype(float) * 100, axis=0)
    opt = optimal_chains(c)
    # Dilworth: no cover by chains is smaller than an antichain; the rank level of the
    # sum is an antichain when each coordinate takes distinct levels -> lower bound check:
    # every two configurations with equal sums and different values are incomparable
    sums = c.sum(axis=1)
    lower = int(np.bincount((sums / 100).astype(int)).max())
    assert len(opt) >= lower
    assert len(greedy_chains(c)) >= len(opt)
    # brute-force optimum for small plans: the exact cover equals N - maximum matching,
    # cross-checked by a simple augmenting-path matching
    if len(c) <= 40:
        assert len(opt) == len(c) - _matching_size(c)


def _matching_size(c):
    n = len(c)
    adj = [[j for j in range(n) if j != i and np.all(c[i] <= c[j])] for i in range(n)]
    match_r = [-1] * n

    def aug(u, seen):
        for v in adj[u]:
            if not seen[v]:
                seen[v] = True
                if match_r[v] < 0 or aug(match_r[v], seen):
                    match_r[v] = u
                    return True
        return False

    return sum(aug(u, [False] * n) for u in range(n))


def test_schedule_repeats_every_pass_from_a_vent_in_a_seeded_order():
    c = np.array(list(itertools.product([0.0, 250.0, 500.0], repeat=3)))
    passes = order_passes(c)
    s1 = schedule(passes, 3, seed=1)
    s2 = schedule(passes, 3, seed=1)
    s3 = schedule(passes, 3, seed=2)
    assert [[t.trial_id for t in p] for p in s1] == [[t.trial_id for t in p] for p in s2]
    assert [p[0].config_id for p in s1] != [p[0].config_id for p in s3]
    assert len(s1) == 3 * len(passes)
    ids = [t.trial_id for p in s1 for t in p]
    assert ids == list(range(3 * len(c)))
    for r in range(3):
        cfgs = sorted(t.config_id for p in s1 for t in p if t.repeat == r)
        assert cfgs == list(range(len(c)))      # each repeat covers every configuration once
    assert all(is_monotone_pass(c, [t.config_id for t in p]) for p in s1)


def test_estimate_and_shipped_plans():
    for name in ("demo", "full4", "small"):
        plan = load_plan(ROOT / "configs" / "sweeps" / f"{name}.yaml")
        c = plan.configurations(ACT, LO, HI)
        assert len(c) > 0
    full = load_plan(ROOT / "configs" / "sweeps" / "full4.yaml")
    assert full.repeats == 20 and len(full.configurations(ACT, LO, HI)) == 4096
    demo = load_plan(ROOT / "configs" / "sweeps" / "demo.yaml")
    c = demo.configurations(ACT, LO, HI)
    # the demo must excite every input over its range
    assert all(len(np.unique(c[:, j])) >= 3 and c[:, j].max() >= 400 for j in range(6))
    assert estimate_rig_time(100, 10, demo) > 100 * demo.settle.window_s
