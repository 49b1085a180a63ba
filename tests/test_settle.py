"""The settling detector on synthetic signals (settles, never settles, noisy, chunked, tracker
jumps) and the window mean in the simulated tracker's jump zone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scp.acquire.measure import command_and_measure, settle_and_measure
from scp.acquire.plan import SettleSpec
from scp.acquire.settle import (
    SettleDetector,
    auto_derivative_window,
    jump_flags,
    regression_slopes,
    settle_index,
    speed_noise_floor,
    still_mask,
    window_mean,
)
from scp.rig.config import load_rig_config
from scp.rig.sim import SimRig

RATE = 100.0


def step_response(duration=6.0, tau=0.5, amp=20.0, noise=0.0, ang_noise=0.0, seed=0,
                  sensors=2):
    """A first-order step of every coordinate: x(t) = amp (1 - exp(-t/tau))."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, duration, 1 / RATE)
    base = amp * (1 - np.exp(-t / tau))
    pose = np.repeat(base[:, None, None], sensors, axis=1).repeat(6, axis=2) * 1.0
    pose[..., 3:] *= 0.1                       # degrees: smaller amplitude
    pose[..., :3] += rng.normal(0, noise, pose[..., :3].shape) if noise else 0
    pose[..., 3:] += rng.normal(0, ang_noise, pose[..., 3:].shape) if ang_noise else 0
    return t, pose


def analytic_settle(tau, amp_mm, amp_deg, thr_mm, thr_deg):
    """Time at which |v| of the exponential drops under both thresholds (3 components)."""
    t_mm = tau * np.log(np.sqrt(3) * amp_mm / (tau * thr_mm))
    t_deg = tau * np.log(np.sqrt(3) * amp_deg / (tau * thr_deg))
    return max(t_mm, t_deg)


def test_regression_slope_of_a_line_is_exact():
    t = np.arange(0, 2, 0.01)
    y = np.stack([3.0 * t + 1, -0.5 * t], axis=1)
    s = regression_slopes(t, y, 0.25)
    assert np.all(np.isnan(s[:20]))            # no full window yet
    assert np.allclose(s[30:], [3.0, -0.5])


def test_pooled_slope_ignores_offsets_between_segments():
    t = np.arange(0, 3, 0.01)
    y = 0.7 * t
    breaks = np.zeros(len(t), bool)
    for k, off in ((50, 9.0), (130, -4.0), (131, 2.0), (220, 30.0)):
        y[k:] += off
        breaks[k] = True
    s = regression_slopes(t, y[:, None], 0.8, breaks)[:, 0]
    assert np.allclose(s[80:], 0.7)
    plain = regression_slopes(t, y[:, None], 0.8)[:, 0]
    assert np.nanmax(np.abs(plain - 0.7)) > 1.0


def test_noise_free_step_settles_when_the_analytic_speed_drops_plus_hold():
    t, pose = step_response()
    res = settle_index(t, pose, 0.1, 0.05, hold_s=0.2, derivative_window_s=0.1)
    assert res.index is not None
    expect = analytic_settle(0.5, 20.0, 2.0, 0.1, 0.05)
    # the causal regression lags by about half its window; then the 200 ms hold
    assert expect + 0.2 <= res.time_s <= expect + 0.2 + 0.1 + 0.03


def test_never_settles_when_it_keeps_moving():
    t = np.arange(0, 5, 1 / RATE)
    pose = np.zeros((len(t), 2, 6))
    pose[:, 1, 0] = 2.0 * np.sin(2 * np.pi * 0.5 * t)       # 0.5 Hz sway of the tip
    assert settle_index(t, pose).index is None
    # and creep slower than a still rig but above threshold (0.15 mm/s) never settles
    pose = np.zeros((len(t), 2, 6))
    pose[:, 0, 2] = 0.15 * t
    assert settle_index(t, pose).index is None
    pose[:, 0, 2] = 0.05 * t                                 # below threshold: settles
    assert settle_index(t, pose).index is not None


def test_timeout_turns_a_late_settle_into_none():
    t, pose = step_response(tau=0.8)
    res = settle_index(t, pose, derivative_window_s=0.1)
    assert res.index is not None
    assert settle_index(t, pose, derivative_window_s=0.1, timeout_s=res.time_s - 0.05).index \
        is None


def test_noisy_tracker_settles_with_the_regression_window_and_not_with_differences():
    noise, ang = 0.03, 0.01
    t, pose = step_response(noise=noise, ang_noise=ang, seed=1, duration=8.0)
    # a raw first difference has a noise of sqrt(2) * 0.03 * 100 = 4 mm/s: never still
    raw = np.diff(pose[:, :, :3], axis=0) * RATE
    assert np.median(np.linalg.norm(raw, axis=2)) > 1.0
    res = settle_index(t, pose, derivative_window_s=0.5)
    assert res.index is not None
    expect = analytic_settle(0.5, 20.0, 2.0, 0.1, 0.05)
    assert expect < res.time_s < expect + 1.5
    # the documented noise floor is what makes it work
    assert 3 * speed_noise_floor(noise, RATE, 0.5) < 0.1


def test_a_jump_restarts_the_hold_unless_jumps_are_removed():
    t, pose = step_response(duration=6.0)
    base = settle_index(t, pose, derivative_window_s=0.2, jump_mm=None)
    k = base.index - 5
    pose2 = pose.copy()
    pose2[k:, 1, 0] += 5.0                       # the reading jumps by 5 mm and stays
    raw = settle_index(t, pose2, derivative_window_s=0.2, jump_mm=None)
    assert raw.index is not None and raw.time_s >= t[k] + 0.2 + 0.2 - 1e-9
    # with jump removal (the default) the isolated 5 mm step is not motion
    assert settle_index(t, pose2, derivative_window_s=0.2).index == base.index


def test_jump_zone_episodes_on_a_still_noisy_arm():
    """Jump episodes like the tracker's (several mm for ~0.4 s, every ~2 s) on a still arm:
    removed, the arm settles; not removed, the episodes keep breaking the hold."""
    rng = np.random.default_rng(5)
    t = np.arange(0, 10, 1 / RATE)
    pose = np.zeros((len(t), 1, 6))
    pose[:, 0, :3] = rng.normal(0, 0.2, (len(t), 3))
    pose[:, 0, 3:] = rng.normal(0, 0.05, (len(t), 3))
    flags = np.zeros(len(t), bool)
    for start in np.arange(0.5, 10, 1.7):
        span = (t >= start) & (t < start + 0.4)
        v = rng.normal(size=3)
        pose[span, 0, :3] += 6.0 * v / np.linalg.norm(v)
        flags[np.flatnonzero(span)[[0]]] = True
        flags[np.flatnonzero(span)[-1] + 1] = True
    found = jump_flags(pose[:, :, :3], 2.0)[:, 0]
    assert np.array_equal(found, flags)
    assert settle_index(t, pose, derivative_window_s=2.0, jump_mm=None).index is None
    res = settle_index(t, pose, derivative_window_s=2.0)
    assert res.index is not None and res.time_s < 2.5
    # fast real motion (a big smooth step) is never mistaken for jumps
    t2, step = step_response(tau=0.1, amp=200.0)
    assert not jump_flags(step[:, :, :3], 2.0).any()


def test_auto_window_meets_the_noise_floor():
    w = auto_derivative_window(0.2, 0.05, 100.0, 0.1, 0.05)
    assert 1.5 < w < 2.5
    assert speed_noise_floor(0.2, 100.0, w) <= 0.1 / 4 + 1e-3
    assert auto_derivative_window(0.01, 0.001, 960.0) == 0.2     # clipped to the minimum


def test_angle_wrap_is_not_motion():
    t = np.arange(0, 3, 1 / RATE)
    pose = np.zeros((len(t), 1, 6))
    pose[:, 0, 5] = 179.99 + np.where(np.arange(len(t)) % 2 == 0, 0.0, 0.02)
    pose[:, 0, 5] = (pose[:, 0, 5] + 180) % 360 - 180         # flips between +179.99, -179.99
    assert still_mask(t, pose, 0.1, 0.05, 0.5)[60:].all()
    mean, std, n = window_mean(t, pose, 100, 0.5)
    assert n == 50 and abs(abs(mean[0, 5]) - 180.0) < 0.02 and std[0, 5] < 0.02


@pytest.mark.parametrize("chunk", [1, 7, 10, 55, 1000])
def test_incremental_detector_matches_the_whole_record(chunk):
    t, pose = step_response(noise=0.03, ang_noise=0.005, seed=2)
    whole = settle_index(t, pose, derivative_window_s=0.3).index
    det = SettleDetector(0.1, 0.05, 0.2, 0.3)
    for a in range(0, len(t), chunk):
        det.feed(t[a:a + chunk], pose[a:a + chunk])
    assert det.index == whole
    tt, pp = det.arrays()
    assert np.array_equal(tt, t) and np.array_equal(pp, pose)


def test_sensor_selection():
    t = np.arange(0, 4, 1 / RATE)
    pose = np.zeros((len(t), 2, 6))
    pose[:, 0, 0] = np.sin(t * 5)               # the first sensor sways, the tip is still
    assert settle_index(t, pose).index is None
    assert settle_index(t, pose, sensors=np.array([1])).index is not None


def test_window_mean_averages_the_samples_after_the_settle_point():
    t = np.arange(0, 2, 0.01)
    pose = np.zeros((len(t), 1, 6))
    pose[:, 0, 0] = np.where(t > 1.0 + 1e-9, 2.0, 0.0)
    mean, std, n = window_mean(t, pose, 100, 0.5)              # window (1.0, 1.5]
    assert n == 50 and mean[0, 0] == pytest.approx(2.0) and std[0, 0] == pytest.approx(0.0)


def test_a_noisy_jump_next_to_a_long_noise_step_is_still_a_jump():
    """A 6 mm jump whose neighbouring step is 1.2 mm of noise (over half of ``jump_mm``,
    under half of the jump) is isolated; smooth motion of steps alike never is."""
    pos = np.zeros((20, 1, 3))
    pos[9, 0, 0] = 1.2                          # a long noise step into the jump
    pos[10:, 0, 0] = 7.2
    flags = jump_flags(pos, 2.0)[:, 0]
    assert flags[10] and flags.sum() == 1
    ramp = np.zeros((20, 1, 3))
    ramp[:, 0, 0] = 2.5 * np.arange(20)        # 250 mm/s at 100 Hz
    assert not jump_flags(ramp, 2.0).any()


def test_windows_in_the_jump_zone_average_their_baseline():
    """The simulated tracker near the field's axis (scp/rig/sim.py: ~6 mm for ~0.4 s, about
    every 2 s): most still phases hold a jump. Their windows average the baseline level
    and are clean (a quarter were, when every jump made the window unclean), and no clean
    window is off by a jump."""
    cfg = load_rig_config(Path(__file__).resolve().parents[1] / "configs/rigs/sim.yaml")
    rig = SimRig.from_config(cfg, seed=4)
    p = np.array([162.6, 184.1, 187.5, 100.0, 500.0, 100.0])
    truth = rig.equilibrium(p)[-1, :3]
    assert np.hypot(*truth[:2]) < 20.0          # inside the 40 mm zone
    spec = SettleSpec(derivative_window_s=1.95)
    first = command_and_measure(rig, lambda x: x, spec, p)
    assert first.settled
    ms = [settle_and_measure(rig, lambda x: x, spec, rig.now(), spec.timeout_s, spec.window_s)
          for _ in range(40)]
    assert sum(m.window_jumps > 0 for m in ms) >= 20
    clean = [m for m in ms if m.clean]
    assert len(clean) >= 24
    assert sum(m.jumps_removed for m in clean) >= 12
    for m in clean:
        assert np.linalg.norm(m.mean[-1, :3] - truth) < 1.5
