"""The simulated rig: dynamics, hysteresis, tracker artefacts, clock, seed, config."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.errors import InputError, RigFault
from scp.rig.base import Samples
from scp.rig.config import load_rig_config, open_rig
from scp.rig.sim import SimParams, SimRig

ROOT = Path(__file__).resolve().parents[1]
SIM_YAML = ROOT / "configs" / "rigs" / "sim.yaml"

QUIET = {"noise_mm": 0.0, "noise_deg": 0.0, "drift_mm_per_sqrt_s": 0.0,
         "drift_deg_per_sqrt_s": 0.0, "jump_rate_hz": 0.0}


def make(seed: int | None = 0, **overrides) -> SimRig:
    return SimRig.from_config(load_rig_config(SIM_YAML), seed=seed, **overrides)


def settle_time(traj: np.ndarray, start: np.ndarray, final: np.ndarray, dt: float,
                band: float) -> float:
    """Time after which the position stays within ``band`` of the step amplitude."""
    amp = np.linalg.norm(final - start)
    err = np.linalg.norm(traj - final, axis=1)
    outside = np.flatnonzero(err > band * amp)
    return (outside[-1] + 1) * dt if outside.size else 0.0


def test_default_config_loads_with_documented_defaults():
    cfg = load_rig_config(SIM_YAML)
    assert cfg.name == "sim-default" and cfg.kind == "sim"
    assert cfg.actuators == [f"p{i}" for i in range(1, 7)]
    assert np.all(cfg.p_max == 500) and np.all(cfg.hardware_max == 600)
    # every parameter the YAML sets equals the code's default: the file documents them
    assert SimParams.from_section(cfg.section, cfg.path) == SimParams()
    rig = SimRig.from_config(cfg)
    assert rig.identity == cfg.identity
    assert rig.sensors == ["tip1", "tip2"] and rig.rate_hz == 100.0


def test_rest_reads_the_vented_equilibrium():
    rig = make()
    s = rig.read(2.0)
    assert isinstance(s, Samples) and len(s) == 200
    assert s.pose.shape == (200, 2, 6)
    np.testing.assert_allclose(np.diff(s.t), 0.01, atol=1e-12)
    truth = rig.equilibrium(np.zeros(6))
    np.testing.assert_allclose(rig.true_pose(), truth, atol=1e-9)
    np.testing.assert_allclose(s.pose.mean(axis=0)[:, :3], truth[:, :3], atol=1.0)


def test_settled_pose_is_the_loading_equilibrium():
    rig = make()
    p = np.array([320.0, 40.0, 0.0, 150.0, 410.0, 90.0])
    rig.command(p)
    rig.read(8.0)
    np.testing.assert_allclose(rig.true_pose()[:, :3], rig.equilibrium(p)[:, :3], atol=0.02)
    assert np.linalg.norm(rig.true_pose()[1, :3] - rig.equilibrium(np.zeros(6))[1, :3]) > 50


def test_regulator_dead_time_then_motion():
    rig = make()
    rest = rig.true_pose()
    rig.command([500.0, 0, 0, 0, 0, 0])
    rig.read(0.04)
    np.testing.assert_allclose(rig.true_pose(), rest, atol=1e-9)  # nothing within 40 ms
    np.testing.assert_allclose(rig.pressures(), 0.0)
    rig.read(0.06)
    assert rig.pressures()[0] > 100  # the regulator is filling the muscle
    rig.read(0.5)
    assert rig.pressures()[0] == pytest.approx(500.0, abs=0.1)
    np.testing.assert_allclose(rig.setpoint, [500.0, 0, 0, 0, 0, 0])


def test_a_command_changes_nothing_within_the_dead_time_even_mid_transient():
    a, b = make(tracker=QUIET), make(tracker=QUIET)
    for rig in (a, b):
        rig.command([400.0, 0, 100, 0, 300, 0])
        rig.read(0.3)
    a.command([0.0, 250, 0, 500, 0, 0])
    sa, sb = a.read(0.04), b.read(0.04)
    # equal up to the simulator's equilibrium interpolation (equilibrium_tol_kpa)
    np.testing.assert_allclose(sa.pose, sb.pose, atol=0.05)
    np.testing.assert_allclose(a.true_pose(), b.true_pose(), atol=0.05)
    sa, sb = a.read(0.1), b.read(0.1)
    assert np.abs(sa.pose[-1] - sb.pose[-1]).max() > 1.0  # and then it does


def test_equilibrium_after_a_step_takes_the_dmsp10_settling_time():
    """DMSP-10 step settling median 0.67-1.0 s (docs/simulator.md), on the true tip path.

    The tracker has every artefact off (no noise, drift, jumps or distortion), so each
    sample of one 3 s read is the true pose at that sample (checked against ``true_pose``
    at the last one), the same path as ``true_pose`` after each of 300 one-sample reads."""
    rig = make(tracker={**QUIET, "distortion_mm": 0.0})
    rng = np.random.default_rng(0)
    t2, t5 = [], []
    for _ in range(12):
        rig.vent()
        rig.read(5.0)
        p0 = rng.uniform(0, 250, 6)
        rig.command(p0)
        rig.read(5.0)
        start = rig.true_pose()[1, :3]
        p1 = p0 + rng.uniform(0, 250, 6)
        rig.command(p1)
        samples = rig.read(3.0)
        assert len(samples) == 300
        traj = samples.pose[:, 1, :3]
        np.testing.assert_allclose(traj[-1], rig.true_pose()[1, :3], rtol=0, atol=1e-9)
        final = rig.equilibrium(p1)[1, :3]
        t2.append(settle_time(traj, start, final, 0.01, 0.02))
        t5.append(settle_time(traj, start, final, 0.01, 0.05))
    assert 0.67 <= np.median(t5) <= 1.0
    assert 0.67 <= np.median(t2) <= 1.0


def test_unloading_branch_differs_from_loading():
    rig = make(tracker=QUIET)
    levels = np.linspace(0, 500, 11)
    v = np.array([1.0, 0, 0, 1.0, 0, 0])
    load, unload = [], []
    for p in levels:
        rig.command(p * v)
        rig.read(4.0)
        load.append(rig.true_pose()[1, :3])
    for p in levels[::-1]:
        rig.command(p * v)
        rig.read(6.0)
        unload.append(rig.true_pose()[1, :3])
    load, unload = np.array(load), np.array(unload)[::-1]
    np.testing.assert_allclose(load, rig.equilibrium(levels[:, None] * v)[:, 1, :3], atol=0.05)
    gap = np.linalg.norm(unload - load, axis=1)
    stroke = np.linalg.norm(load[-1] - load[0])
    assert gap[0] < 0.05 and gap[-1] < 0.05  # the loop closes at both ends
    assert 0.04 < gap.max() / stroke < 0.10  # ~7 % of stroke (DESIGN.md 5)
    assert np.all(gap[2:-1] > 5.0)


def test_measured_noise_matches_configured_noise():
    for noise_mm, noise_deg in ((0.2, 0.05), (0.6, 0.2)):
        rig = make(tracker={"noise_mm": noise_mm, "noise_deg": noise_deg,
                            "drift_mm_per_sqrt_s": 0.0, "drift_deg_per_sqrt_s": 0.0})
        s = rig.read(60.0)  # 6000 samples
        std = s.pose.std(axis=0)
        np.testing.assert_allclose(std[:, :3], noise_mm, rtol=0.06)
        np.testing.assert_allclose(std[:, 3:], noise_deg, rtol=0.06)


def test_same_seed_same_samples_other_seed_other_samples():
    def run(seed):
        rig = make(seed=seed)
        out = [rig.read(0.5)]
        rig.command([300, 0, 100, 0, 200, 0])
        out.append(rig.read(1.3))
        rig.vent()
        out.append(rig.read(0.7))
        return Samples.concat(out, 2)

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.pose, b.pose)
    assert not np.allclose(a.pose, c.pose)


def test_sample_rate_is_configurable_and_reads_tile_the_clock():
    rig = make(tracker={"rate_hz": 250})
    blocks = [rig.read(d) for d in (0.013, 0.5, 0.0, 0.237, 0.25)]
    s = Samples.concat(blocks, 2)
    assert len(s) == 250
    np.testing.assert_allclose(np.diff(s.t), 0.004, atol=1e-9)
    assert rig.now() == pytest.approx(1.0)


def test_virtual_clock_runs_an_hour_in_seconds(monkeypatch):
    """An hour of rig time is 60 reads of 360,000 samples, none waiting on a wall clock
    (time.sleep is refused here) and no equilibrium solve per sample: the cost is counted,
    not timed (a CPU-time bound varies with the machine, the count does not)."""
    from scp.rig import physics, sim

    calls: list[int] = []
    solve = physics.equilibrium_configs

    def counted(P, *a, **kw):
        calls.append(len(np.atleast_2d(P)))
        return solve(P, *a, **kw)

    def no_sleep(seconds):
        raise AssertionError(f"the simulator slept {seconds} s of wall time")

    rig = make()
    monkeypatch.setattr(sim.physics, "equilibrium_configs", counted)
    monkeypatch.setattr(time, "sleep", no_sleep)
    n = 0
    for _ in range(60):
        n += len(rig.read(60.0))
    assert n == 360_000 and rig.now() == pytest.approx(3600.0)
    assert sum(calls) <= 60, calls       # at rest: no solve per sample (at most one a read)


def test_many_short_steps_are_cheap(monkeypatch):
    # what makes a step cheap is the look-ahead: one batched equilibrium solve per command,
    # over the samples where the pressure moves, not one per sample or per read (a wall-time
    # bound would fail on a loaded machine; the work count does not)
    from scp.rig import physics, sim

    calls: list[int] = []
    orig = physics.equilibrium_configs

    def counted(P, *a, **kw):
        calls.append(len(np.atleast_2d(P)))
        return orig(P, *a, **kw)

    rig = make()
    monkeypatch.setattr(sim.physics, "equilibrium_configs", counted)
    rng = np.random.default_rng(1)
    for _ in range(100):
        rig.command(rng.uniform(0, 500, 6))
        for _ in range(3):
            rig.read(0.5)
    assert len(calls) == 100
    # the pressure of a step moves for well under a second (dead time, 50-120 ms lags)
    assert max(calls) < 100 and sum(calls) < 100 * 60


def test_jump_zone_near_the_field_axis_makes_outliers():
    # put the symmetry axis under the resting tip: readings jump there
    rig = make(tracker={**QUIET, "jump_axis_xy_mm": [120.0, 0.0], "jump_rate_hz": 2.0,
                        "jump_mm": 6.0, "distortion_mm": 0.0})
    s = rig.read(30.0)
    dev = np.linalg.norm(s.pose[:, 1, :3] - rig.true_pose()[1, :3], axis=1)
    jumped = dev > 2.0
    assert 0.1 < jumped.mean() < 0.9
    assert np.all(dev[jumped] > 0.7 * 6.0 - 1e-9) and np.all(dev[jumped] < 1.3 * 6.0 + 1e-9)
    # episodes, not isolated samples: jumps come in runs
    starts = np.flatnonzero(np.diff(jumped.astype(int)) == 1)
    assert jumped.sum() > 5 * max(len(starts), 1)
    # away from the axis (the default) nothing jumps
    quiet = make(tracker={**QUIET, "jump_rate_hz": 2.0})
    s = quiet.read(30.0)
    dev = np.linalg.norm(s.pose[:, 1, :3] - quiet.true_pose()[1, :3], axis=1)
    assert dev.max() < 1.0


def test_static_distortion_is_smooth_and_below_a_millimetre():
    rig = make(tracker=QUIET)
    rng = np.random.default_rng(2)
    errs = []
    for _ in range(10):
        p = rng.uniform(0, 500, 6)
        rig.command(p)
        rig.read(6.0)
        s = rig.read(0.1)
        errs.append(s.pose[:, :, :3].mean(axis=0) - rig.true_pose()[:, :3])
    errs = np.array(errs)
    norm = np.linalg.norm(errs, axis=-1)
    assert norm.max() < 1.0
    assert norm.max() > 0.1  # there is a distortion, and it varies over the workspace
    assert np.ptp(norm) > 0.05


def test_drift_moves_the_zero_slowly():
    rig = make(tracker={**QUIET, "drift_rate_mm_per_s": 0.1})
    a = rig.read(1.0).pose.mean(axis=0)
    rig.read(8.0)
    b = rig.read(1.0).pose.mean(axis=0)
    np.testing.assert_allclose(b[:, :3] - a[:, :3], 0.9, atol=0.02)
    walk = make(tracker={**QUIET, "drift_mm_per_sqrt_s": 0.05})
    s = walk.read(100.0)
    wander = s.pose[-100:, 1, :3].mean(axis=0) - s.pose[:100, 1, :3].mean(axis=0)
    assert 0.01 < np.abs(wander).max() < 2.0


def test_silent_tracker_raises_rig_fault():
    rig = make(tracker={"silent": True})
    with pytest.raises(RigFault, match="silent"):
        rig.read(1.0)
    assert rig.now() == pytest.approx(1.0)


def test_single_sensor_reads_the_arm_tip(tmp_path):
    doc = yaml.safe_load(SIM_YAML.read_text())
    doc["sensors"] = ["tip"]
    path = tmp_path / "one.yaml"
    path.write_text(yaml.safe_dump(doc))
    rig = SimRig.from_config(load_rig_config(path))
    two = make()
    assert rig.read(0.1).pose.shape == (10, 1, 6)
    np.testing.assert_allclose(rig.equilibrium(np.zeros(6))[0], two.equilibrium(np.zeros(6))[1])


@pytest.mark.parametrize("change, field", [
    ({"tracker": {"nosie_mm": 1}}, "sim.tracker.nosie_mm"),
    ({"tracker": {"rate_hz": 0}}, "sim.tracker.rate_hz"),
    ({"tracker": {"noise_mm": -1}}, "sim.tracker.noise_mm"),
    ({"arm": {"mounting": "sideways"}}, "sim.arm.mounting"),
    ({"arm": {"base_mm": [1, 2]}}, "sim.arm.base_mm"),
    ({"arm": {"plate_mass_kg": [0.2, -0.1]}}, "sim.arm.plate_mass_kg"),
    ({"muscle": {"table": {"pressures_kpa": [260, 200, 441, 529, 650]}}}, "sim.muscle.table"),
    ({"structure": {"creep_fraction": 2}}, "sim.structure.creep_fraction"),
    ({"seed": -3}, "sim.seed"),
    ({"colour": "red"}, "sim.colour"),
])
def test_bad_sim_section_names_file_and_field(tmp_path, change, field):
    doc = yaml.safe_load(SIM_YAML.read_text())

    def merge(a, b):
        for k, v in b.items():
            if isinstance(v, dict) and isinstance(a.get(k), dict):
                merge(a[k], v)
            else:
                a[k] = v

    merge(doc["sim"], change)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError) as err:
        open_rig(path)
    msg = str(err.value)
    assert str(path) in msg and field in msg and "\n" not in msg


def test_open_rig_passes_overrides_and_seed():
    with open_rig(SIM_YAML, seed=11, tracker={"noise_mm": 0.0, "drift_mm_per_sqrt_s": 0.0}) as g:
        assert g.inner.seed == 11
        s = g.read(0.5)
        assert np.ptp(s.pose[:, 1, 0]) < 1e-9


@settings(max_examples=25, deadline=None)
@given(cuts=st.lists(st.floats(0.0, 0.7), min_size=1, max_size=12),
       at=st.lists(st.integers(0, 12), min_size=1, max_size=3),
       p=st.lists(st.floats(0, 500), min_size=6, max_size=6))
def test_how_time_is_read_does_not_change_what_happens(cuts, at, p):
    """Reading in chunks of any size gives the same samples as one read between commands
    (noise off): the dead time, the look-ahead equilibria and the filters tile exactly,
    also when a command interrupts a transient."""
    a, b = make(tracker=QUIET), make(tracker=QUIET)
    when = sorted({min(i, len(cuts)) for i in at})
    commands = [np.array(p) * (0.4 + 0.3 * n) for n in range(len(when))]
    chunks, whole, pending = [], [], 0.0
    for i in range(len(cuts) + 1):
        if i in when:
            cmd = commands[when.index(i)]
            whole.append(b.read(pending))
            pending = 0.0
            a.command(cmd)
            b.command(cmd)
        if i < len(cuts):
            chunks.append(a.read(cuts[i]))
            pending += cuts[i]
    chunks.append(a.read(1.0))
    whole.append(b.read(pending + 1.0))
    sa, sb = Samples.concat(chunks, 2), Samples.concat(whole, 2)
    assert len(sa) == len(sb)
    np.testing.assert_allclose(sa.t, sb.t, atol=1e-9)
    np.testing.assert_allclose(sa.pose, sb.pose, atol=1e-6)
    np.testing.assert_allclose(a.true_pose(), b.true_pose(), atol=1e-6)
