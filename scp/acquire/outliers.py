"""Robust rejection of trials (paper section 2.2: "discarding any outliers exceeding
predefined variance thresholds").

For one configuration, each trial gives a window-mean pose per sensor. Per coordinate c
(every sensor, x, y, z, roll, pitch, yaw), with the median m_c and the robust standard
deviation s_c = 1.4826 * MAD_c over the trials, a trial is rejected when for any
coordinate

    |v_c - m_c| > max(k_mad * s_c, floor_c)

where floor_c is ``min_mm`` for positions and ``min_deg`` for angles. The floor keeps the
test from rejecting good trials when repeats agree far better than the tracker can resolve
(a MAD of a few micrometres); k_mad * s_c is the variance threshold proper. The median and
MAD have a breakdown point of 50 %, so jump-zone readings of the tracker (trials displaced
by millimetres to centimetres, or an angle flipped) are caught as long as they are a
minority of the repeats. With fewer than three trials there is no majority to trust, so
nothing is rejected -- unless some trials are known to be clean (the runner saw no tracker
jump while the rig was still): then the centre is the median of those trusted trials, and
every trial, trusted or not, is tested against it, so jumped trials are caught even when
they are the majority.

Angles are compared on the circle: deviations are wrapped to [-180, 180) before the test.
"""

from __future__ import annotations

import numpy as np

#: scale factor from MAD to the standard deviation of a normal distribution
MAD_TO_SIGMA = 1.482602218505602


def _wrap(d: np.ndarray) -> np.ndarray:
    return (d + 180.0) % 360.0 - 180.0


def robust_deviation(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-coordinate (median, robust sigma) of a (n_trials, ..., 6) array; angles circular."""
    v = np.asarray(values, dtype=float)
    med = np.median(v, axis=0)
    # circular median for angles: take the median of deviations from a reference trial
    ref = v[0, ..., 3:6]
    med_ang = ref + np.median(_wrap(v[..., 3:6] - ref), axis=0)
    med[..., 3:6] = _wrap(med_ang)
    dev = deviations(v, med)
    sigma = MAD_TO_SIGMA * np.median(np.abs(dev), axis=0)
    return med, sigma


def deviations(values: np.ndarray, centre: np.ndarray) -> np.ndarray:
    d = np.asarray(values, dtype=float) - centre
    d[..., 3:6] = _wrap(d[..., 3:6])
    return d


def outlier_mask(values: np.ndarray, k_mad: float = 4.0, min_mm: float = 0.5,
                 min_deg: float = 0.5, trusted: np.ndarray | None = None) -> np.ndarray:
    """(n_trials,) bool: True for the trials to keep.

    values: (n_trials, n_sensors, 6) or (n_trials, 6) window means (mm, deg). Trials with
    any non-finite coordinate are rejected. trusted: (n_trials,) bool, trials known to be
    clean (no tracker jump seen while the rig was still); when any is given the centre is
    their median instead of everyone's, so the test works even when jumped trials are the
    majority, and the trusted trials themselves pass the same test.
    """
    v = np.asarray(values, dtype=float)
    n = len(v)
    if n == 0:
        return np.zeros(0, bool)
    finite = np.all(np.isfinite(v.reshape(n, -1)), axis=1)
    keep = finite.copy()
    good = v[finite]
    tr = None if trusted is None else np.asarray(trusted, bool)[finite]
    if tr is not None and tr.any():
        # centre and spread from the trusted trials only (the spread is the floor alone
        # when fewer than three are trusted), so a majority of jumped trials cannot widen it
        med, sigma = robust_deviation(good[tr])
        if tr.sum() < 3:
            sigma = np.zeros_like(sigma)
    elif len(good) < 3:
        return keep
    else:
        med, sigma = robust_deviation(good)
    floor = np.zeros(med.shape)
    floor[..., 0:3] = min_mm
    floor[..., 3:6] = min_deg
    limit = np.maximum(k_mad * sigma, floor)
    dev = np.abs(deviations(good, med))
    ok = np.all((dev <= limit).reshape(len(good), -1), axis=1)
    keep[np.flatnonzero(finite)] = ok
    return keep


def kept_mean_std(values: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (ddof=1; NaN with fewer than two) over the kept trials; angles averaged
    around their circular median so +-180 deg does not break the mean."""
    v = np.asarray(values, dtype=float)[np.asarray(keep, bool)]
    shape = np.asarray(values).shape[1:]
    if len(v) == 0:
        return np.full(shape, np.nan), np.full(shape, np.nan)
    ref = v[0].copy()
    d = deviations(v, ref)
    mean = ref + d.mean(axis=0)
    mean[..., 3:6] = _wrap(mean[..., 3:6])
    std = d.std(axis=0, ddof=1) if len(v) > 1 else np.full(shape, np.nan)
    return mean, std
