"""Trial outlier rejection: median/MAD with floors; jumps caught; angles on the circle."""

from __future__ import annotations

import numpy as np
import pytest

from scp.acquire.outliers import kept_mean_std, outlier_mask


def trials(n=20, sensors=2, noise_mm=0.1, noise_deg=0.02, seed=0):
    rng = np.random.default_rng(seed)
    truth = np.array([[12.0, -3.0, 40.0, 5.0, -8.0, 1.0], [30.0, 4.0, 70.0, 10.0, 3.0, -2.0]])
    v = np.repeat(truth[None, :sensors], n, axis=0).copy()
    v[..., :3] += rng.normal(0, noise_mm, v[..., :3].shape)
    v[..., 3:] += rng.normal(0, noise_deg, v[..., 3:].shape)
    return v, truth[:sensors]


@pytest.mark.parametrize("seed", range(5))
def test_injected_jumps_are_removed_and_nothing_else(seed):
    v, truth = trials(seed=seed)
    rng = np.random.default_rng(100 + seed)
    bad = rng.choice(len(v), size=4, replace=False)
    for b in bad:                          # tracker jump-zone readings: several mm off
        d = rng.normal(size=3)
        v[b, 1, :3] += rng.uniform(3.0, 8.0) * d / np.linalg.norm(d)
    keep = outlier_mask(v, k_mad=4.0, min_mm=0.5, min_deg=0.5)
    assert set(np.flatnonzero(~keep)) == set(bad)
    mean, std = kept_mean_std(v, keep)
    assert np.allclose(mean, truth, atol=0.1)
    # averaging everything would have been biased by the jumps
    assert np.abs(v.mean(axis=0) - truth)[1, :3].max() > 0.15
    assert np.all(std[..., :3] < 0.2)


def test_a_jump_in_one_sensor_only_is_enough():
    v, _ = trials(n=10)
    v[3, 0, 2] += 2.0
    keep = outlier_mask(v)
    assert list(np.flatnonzero(~keep)) == [3]


def test_floor_keeps_trials_that_agree_better_than_the_tracker_resolves():
    v, _ = trials(n=20, noise_mm=0.001, noise_deg=0.0001)
    v[5, 0, 0] += 0.05                     # 50x the MAD, but far below the 0.5 mm floor
    assert outlier_mask(v, min_mm=0.5).all()
    assert not outlier_mask(v, min_mm=0.0)[5]


def test_angles_are_compared_on_the_circle():
    v, _ = trials(n=12)
    v[:, 0, 5] = np.where(np.arange(12) % 2 == 0, 179.99, -179.99)
    v[7, 0, 5] = 150.0                     # really 30 deg off
    keep = outlier_mask(v)
    assert list(np.flatnonzero(~keep)) == [7]
    mean, _ = kept_mean_std(v, keep)
    assert abs(abs(mean[0, 5]) - 180.0) < 0.02


def test_too_few_trials_keeps_all_and_non_finite_is_dropped():
    v, _ = trials(n=2)
    v[1, 0, 0] += 10.0
    assert outlier_mask(v).all()           # no majority to trust
    v, _ = trials(n=5)
    v[2, 1, 4] = np.nan
    keep = outlier_mask(v)
    assert list(np.flatnonzero(~keep)) == [2]
    assert outlier_mask(np.zeros((0, 2, 6))).shape == (0,)


def test_kept_mean_std_edge_cases():
    v, _ = trials(n=4)
    mean, std = kept_mean_std(v, np.array([True, False, False, False]))
    assert np.array_equal(mean[..., :3], v[0][..., :3]) and np.all(np.isnan(std))
    mean, std = kept_mean_std(v, np.zeros(4, bool))
    assert np.all(np.isnan(mean))


def test_trusted_trials_centre_the_test_even_when_jumps_are_the_majority():
    v, truth = trials(n=5)
    v[[0, 2, 3], 0, :3] += np.array([5.0, -2.0, 1.0])       # three of five jumped
    assert not np.array_equal(outlier_mask(v), [False, True, False, False, True])
    trusted = np.array([False, True, False, False, False])   # the runner saw no jump in #1
    keep = outlier_mask(v, trusted=trusted)
    assert list(keep) == [False, True, False, False, True]   # #4 agrees with #1: kept too
    mean, _ = kept_mean_std(v, keep)
    assert np.allclose(mean, truth, atol=0.2)
