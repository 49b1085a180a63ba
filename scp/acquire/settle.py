"""Equilibrium detection on tracker samples (paper section 2.2).

"A configuration was considered stable when translational and rotational velocity norms
remained below 0.1 mm/s and 0.05 deg/s, respectively, for a continuous 200 ms interval.
Once these conditions were satisfied, a 500 ms time-averaging window was applied."

Velocities are not raw differences of samples: with a few tenths of a millimetre of
tracker noise at 100 Hz, a first difference has a noise of tens of mm/s, hundreds of
times the threshold. Each velocity component is instead the slope of a least-squares
line through the samples of the last ``derivative_window_s`` seconds (a causal,
first-order Savitzky-Golay derivative). For white noise of standard deviation sigma, n
samples spread evenly over a window W give a slope with standard deviation

    sigma_v = sigma * sqrt(12 / (n * W**2))          (see speed_noise_floor)

so the window is what makes the 0.1 mm/s criterion meaningful: e.g. sigma = 0.03 mm,
100 Hz, W = 0.5 s gives sigma_v = 0.029 mm/s. A sample counts as still when, for every
sensor considered, the norm of (vx, vy, vz) is below ``speed_mm_s`` and the norm of
(droll, dpitch, dyaw)/dt is below ``rate_deg_s``; until a full derivative window of
samples exists, a sample is never still. The trial has settled at the first sample
that ends an unbroken run of still samples at least ``hold_s`` long.

The window is best chosen from the tracker's measured noise (the calibration records it):
:func:`auto_derivative_window` returns the shortest window whose noise floor is a quarter
of each threshold, e.g. 2.0 s for 0.2 mm and 0.05 deg of noise at 100 Hz.

Tracker jumps. Near the field's symmetry axis an electromagnetic tracker's position
readings jump by millimetres for a fraction of a second (paper section 4). A jump is an
isolated sample-to-sample change larger than ``jump_mm`` (default 2 mm, ten times the
difference noise of a 0.2 mm tracker) whose neighbouring changes are small; a two-sample
spike (out and straight back) counts too. For the speed estimate the record is split at
the jumps and the slope pooled within the pieces, each with its own intercept
(:func:`regression_slopes` with ``breaks``), so the offsets of a jump, however large, are
not taken for motion and a still arm in the jump zone is seen to be still; real motion that
fast is never isolated (its neighbouring changes are large too) and is left alone. The
averaged window leaves the jumps out: the same pieces, each sensor's separately, are
grouped by level (:func:`baseline_mask`), the level that holds most of the still phase is
the sensor's reading and the samples of the excursions are not averaged. Where no level
holds a clear majority (the arm in the zone for a whole episode-filled window) there is no
baseline and the caller measures again. Trials with jumps are still counted, and not
trusted as the reference in aggregation (scp.acquire.aggregate.aggregate_trials).

Angles are unwrapped in time before the fit, so a reading crossing +-180 deg is not
taken for motion. Everything is vectorised over samples with cumulative sums (O(k));
:class:`SettleDetector` runs the same computation incrementally on chunks as they are
read from the rig, so a trial costs a few numpy calls per chunk, not Python per sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def speed_noise_floor(sigma: float, rate_hz: float, window_s: float) -> float:
    """Standard deviation of a regression slope over ``window_s`` of white noise ``sigma``."""
    n = max(int(round(rate_hz * window_s)), 2)
    return float(sigma * np.sqrt(12.0 / (n * window_s ** 2)))


def auto_derivative_window(noise_mm: float, noise_deg: float, rate_hz: float,
                           speed_mm_s: float = 0.1, rate_deg_s: float = 0.05,
                           margin: float = 4.0, lo: float = 0.2, hi: float = 5.0) -> float:
    """The shortest regression window (s) whose slope noise is ``1/margin`` of each threshold.

    sigma_v = sigma sqrt(12 / (rate W^3))  =>  W = (margin sigma sqrt(12 / rate) / thr)^(2/3),
    clipped to [lo, hi] and rounded up to 0.05 s.
    """
    need = 0.0
    for sigma, thr in ((noise_mm, speed_mm_s), (noise_deg, rate_deg_s)):
        if sigma > 0 and thr > 0 and rate_hz > 0:
            need = max(need, (margin * sigma * np.sqrt(12.0 / rate_hz) / thr) ** (2.0 / 3.0))
    return float(np.clip(np.ceil(need / 0.05 - 1e-9) * 0.05, lo, hi))


def jump_flags(pos: np.ndarray, jump_mm: float) -> np.ndarray:
    """(k, ...) bool: True at sample i when the step from i-1 to i is a tracker jump.

    pos: (k, ..., 3) positions (mm). A jump is a step longer than ``jump_mm`` whose
    neighbouring steps are shorter than half of it, or one of a two-sample spike (two long
    steps that nearly cancel, with steps around them shorter than half of theirs). "Half of
    it" is of the step itself, not of ``jump_mm``: a 6 mm jump next to a 1.2 mm noise step
    of a 0.2 mm tracker is still isolated, while smooth motion, whose consecutive steps are
    alike, never is.
    """
    pos = np.asarray(pos, dtype=float)
    k = len(pos)
    out = np.zeros(pos.shape[:-1], bool)
    if k < 2 or not np.isfinite(jump_mm) or jump_mm <= 0:
        return out
    d = np.diff(pos, axis=0)
    mag = np.linalg.norm(d, axis=-1)                       # (k-1, ...)
    big = mag > jump_mm
    zero = np.zeros((1,) + mag.shape[1:])
    prev = np.concatenate([zero, mag[:-1]])                # the step before each step
    nxt = np.concatenate([mag[1:], zero])                  # and after it
    step = big & (prev < 0.5 * mag) & (nxt < 0.5 * mag)
    # spike: big at i and i+1, cancelling, short steps at i-1 and i+2
    if len(mag) >= 2:
        half = 0.5 * np.minimum(mag[:-1], mag[1:])
        pair = big[:-1] & big[1:] & (np.linalg.norm(d[:-1] + d[1:], axis=-1) < 0.5 * jump_mm)
        pair &= (prev[:-1] < half) & (nxt[1:] < half)
        spike = np.zeros_like(step)
        spike[:-1] |= pair
        spike[1:] |= pair
        step |= spike
    out[1:] = step
    return out


def regression_slopes(t: np.ndarray, y: np.ndarray, window_s: float,
                      breaks: np.ndarray | None = None) -> np.ndarray:
    """Causal least-squares slopes: out[k] = slope of y over samples with t in
    (t[k] - window_s, t[k]]; NaN where fewer than a full window of samples precede k.

    breaks: (k,) bool, True where a new segment starts (a tracker jump). The slope is
    then the pooled within-segment slope, each segment with its own intercept:
    sum_s S_ty,s / sum_s S_tt,s with S_ty,s = sum (t - tbar_s)(y - ybar_s), so an offset
    between segments, however large, does not bias it. t: (k,) increasing; y: (k, ...).
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    k = len(t)
    out = np.full(y.shape, np.nan)
    if k < 3:
        return out
    tt = t - t[0]
    flat = (y - y[0]).reshape(k, -1)
    start = np.searchsorted(tt, tt - window_s, side="right")
    # a full window needs samples reaching back window_s (within one sample interval)
    dt = float(np.median(np.diff(tt)))
    full = tt - tt[start] >= window_s - 1.5 * dt
    z = np.zeros(1)
    zc = np.zeros((1, flat.shape[1]))
    c0 = np.concatenate([z, np.arange(1, k + 1, dtype=float)])
    c1 = np.concatenate([z, np.cumsum(tt)])
    c2 = np.concatenate([z, np.cumsum(tt * tt)])
    cy = np.concatenate([zc, np.cumsum(flat, axis=0)])
    cty = np.concatenate([zc, np.cumsum(tt[:, None] * flat, axis=0)])

    def part(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centred sums over samples [lo, hi): (S_ty per column, S_tt, n)."""
        n = c0[hi] - c0[lo]
        st = c1[hi] - c1[lo]
        inv = np.where(n > 0, 1.0 / np.maximum(n, 1.0), 0.0)
        stt = (c2[hi] - c2[lo]) - st * st * inv
        sty = (cty[hi] - cty[lo]) - (st * inv)[:, None] * (cy[hi] - cy[lo])
        return sty, stt, n

    end = np.arange(1, k + 1)
    if breaks is None or not np.any(np.asarray(breaks)[1:]):
        sty, stt, n = part(start, end)
    else:
        br = np.asarray(breaks, bool).copy()
        br[0] = False
        seg = np.cumsum(br)                                  # segment id of each sample
        seg_start = np.concatenate([[0], np.flatnonzero(br)])
        seg_end = np.concatenate([seg_start[1:], [k]])
        f_sty, f_stt, f_n = part(seg_start, seg_end)          # whole segments
        p_sty = np.concatenate([zc, np.cumsum(f_sty, axis=0)])
        p_stt = np.concatenate([z, np.cumsum(f_stt)])
        p_n = np.concatenate([z, np.cumsum(f_n)])
        sa, si = seg[start], seg[end - 1]
        same = sa == si
        first_hi = np.where(same, end, seg_end[sa])
        a_sty, a_stt, a_n = part(start, first_hi)
        last_lo = np.where(same, end, seg_start[si])
        b_sty, b_stt, b_n = part(last_lo, end)
        lo_mid = np.where(same, si, sa + 1)          # whole segments sa+1 .. si-1
        m_sty = p_sty[si] - p_sty[lo_mid]
        m_stt = p_stt[si] - p_stt[lo_mid]
        m_n = p_n[si] - p_n[lo_mid]
        sty = a_sty + b_sty + m_sty
        stt = a_stt + b_stt + m_stt
        n = a_n + b_n + m_n
    ok = full & (n >= 3) & (stt > 1e-12)
    slope = np.full(flat.shape, np.nan)
    slope[ok] = sty[ok] / stt[ok, None]
    return slope.reshape(y.shape)


def unwrap_angles(pose: np.ndarray) -> np.ndarray:
    """Unwrap the three angle columns (deg) of a (k, ..., 6) pose array along time.

    Skipped (a copy is returned) when every angle is within +-150 deg: a sampled angle can
    only have wrapped between two samples if one of them is near +-180 deg."""
    out = np.array(pose, dtype=float, copy=True)
    if len(out) > 1 and np.max(np.abs(out[..., 3:6])) > 150.0:
        out[..., 3:6] = np.unwrap(out[..., 3:6], period=360.0, axis=0)
    return out


def still_mask(t: np.ndarray, pose: np.ndarray, speed_mm_s: float, rate_deg_s: float,
               derivative_window_s: float, sensors: np.ndarray | None = None,
               jump_mm: float | None = 2.0) -> np.ndarray:
    """(k,) bool: is the rig still at each sample (all chosen sensors below both thresholds).

    pose: (k, n_sensors, 6) or (k, 6); sensors: indices of the sensors to consider (all);
    jump_mm: tracker jumps larger than this are removed first (None: no removal).
    """
    p = np.asarray(pose, dtype=float)
    if p.ndim == 2:
        p = p[:, None, :]
    if sensors is not None:
        p = p[:, sensors, :]
    p = unwrap_angles(p)
    if jump_mm:
        # a jump of any sensor splits the record; each sensor's slope is pooled within the
        # pieces (regression_slopes), so the jump offsets do not look like motion
        breaks = np.any(jump_flags(p[..., 0:3], jump_mm), axis=1)
        v = regression_slopes(t, p, derivative_window_s, breaks)
    else:
        v = regression_slopes(t, p, derivative_window_s)
    trans = np.sqrt(np.sum(v[..., 0:3] ** 2, axis=-1))    # (k, s)
    rot = np.sqrt(np.sum(v[..., 3:6] ** 2, axis=-1))
    with np.errstate(invalid="ignore"):
        still = (trans < speed_mm_s) & (rot < rate_deg_s)
    return np.all(still, axis=1)


def first_hold(t: np.ndarray, still: np.ndarray, hold_s: float,
               run_start: float | None = None) -> tuple[int | None, float | None]:
    """First index ending a still run of at least ``hold_s``; and the run start carried out.

    run_start: the start time of a still run that was in progress before t[0] (or None).
    Returns (index or None, run start time at the last sample or None).
    """
    k = len(t)
    if k == 0:
        return None, run_start
    idx = np.arange(k)
    last_false = np.maximum.accumulate(np.where(~still, idx, -1))
    first_t = run_start if run_start is not None else t[0]
    safe = np.clip(last_false + 1, 0, k - 1)
    start_t = np.where(last_false >= 0, t[safe], first_t)
    held = still & (t - start_t >= hold_s - 1e-9)
    hit = int(np.argmax(held)) if held.any() else None
    carry = float(start_t[-1]) if still[-1] else None
    return hit, carry


@dataclass
class SettleResult:
    index: int | None          # sample index at which the hold completed (None: never)
    time_s: float | None       # time of that sample since t_command


class SettleDetector:
    """Incremental settling detector: feed chunks of samples, get the settle index once.

    The whole trial record is kept (it is the transient); each feed recomputes speeds only
    for the new samples, using a look-back of one derivative window.
    """

    def __init__(self, speed_mm_s: float, rate_deg_s: float, hold_s: float,
                 derivative_window_s: float, sensors: np.ndarray | None = None,
                 jump_mm: float | None = 2.0):
        self.jump_mm = jump_mm
        self.speed_mm_s = speed_mm_s
        self.rate_deg_s = rate_deg_s
        self.hold_s = hold_s
        self.window = derivative_window_s
        self.sensors = sensors
        self._t: list[np.ndarray] = []
        self._p: list[np.ndarray] = []
        self._n = 0
        self._tail_t = np.zeros(0)
        self._tail_p: np.ndarray | None = None
        self._run_start: float | None = None
        self.index: int | None = None

    @property
    def n_samples(self) -> int:
        return self._n

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """All samples fed so far: (t, pose)."""
        if not self._t:
            return np.zeros(0), np.zeros((0, 0, 6))
        return np.concatenate(self._t), np.concatenate(self._p, axis=0)

    def feed(self, t: np.ndarray, pose: np.ndarray) -> int | None:
        """Add samples; return the settle index (into all samples fed) once it is known."""
        t = np.asarray(t, dtype=float)
        pose = np.asarray(pose, dtype=float)
        if pose.ndim == 2:
            pose = pose[:, None, :]
        if len(t) == 0:
            return self.index
        self._t.append(t)
        self._p.append(pose)
        base = self._n
        self._n += len(t)
        if self.index is not None:
            return self.index
        if self._tail_p is None:
            tail_t, tail_p = t, pose
        else:
            tail_t = np.concatenate([self._tail_t, t])
            tail_p = np.concatenate([self._tail_p, pose], axis=0)
        n_old = len(tail_t) - len(t)
        still = still_mask(tail_t, tail_p, self.speed_mm_s, self.rate_deg_s, self.window,
                           self.sensors, self.jump_mm)[n_old:]
        hit, self._run_start = first_hold(t, still, self.hold_s, self._run_start)
        if hit is not None:
            self.index = base + hit
        # keep one derivative window (plus a few samples for the jump test) of look-back
        dt = float(tail_t[-1] - tail_t[-2]) if len(tail_t) > 1 else 0.0
        keep = np.searchsorted(tail_t, tail_t[-1] - self.window - 4 * dt - 1e-9)
        self._tail_t = tail_t[keep:]
        self._tail_p = tail_p[keep:]
        return self.index


def settle_index(t: np.ndarray, pose: np.ndarray, speed_mm_s: float = 0.1,
                 rate_deg_s: float = 0.05, hold_s: float = 0.2,
                 derivative_window_s: float = 0.5, t_command: float | None = None,
                 timeout_s: float | None = None, sensors: np.ndarray | None = None,
                 jump_mm: float | None = 2.0) -> SettleResult:
    """The settle point of a whole record (pure function of the sample arrays).

    Returns the first sample at which translational and rotational speeds have stayed
    below their thresholds continuously for ``hold_s`` (paper section 2.2), or None
    (index and time) when that never happens, or only after ``timeout_s`` past
    ``t_command`` (default: the first sample time).
    """
    t = np.asarray(t, dtype=float)
    if len(t) == 0:
        return SettleResult(None, None)
    t0 = float(t[0]) if t_command is None else float(t_command)
    still = still_mask(t, pose, speed_mm_s, rate_deg_s, derivative_window_s, sensors, jump_mm)
    hit, _ = first_hold(t, still, hold_s)
    if hit is None or (timeout_s is not None and t[hit] - t0 > timeout_s):
        return SettleResult(None, None)
    return SettleResult(hit, float(t[hit] - t0))


def baseline_mask(pos: np.ndarray, flags: np.ndarray, jump_mm: float,
                  min_share: float = 2 / 3) -> np.ndarray | None:
    """(k, n) bool: the samples at each sensor's baseline level, its tracker jumps' excursions
    left out (module docstring); None when some sensor has no level holding at least
    ``min_share`` of the samples.

    pos: (k, n, 3) positions (mm) of a still arm; flags: (k, n) from :func:`jump_flags` on
    them. Each sensor's record is cut into pieces at its flags; pieces whose means lie
    within ``jump_mm / 2`` of each other share a level; the baseline is the level of the
    piece with the most samples at its level."""
    pos = np.asarray(pos, dtype=float)
    flags = np.asarray(flags, dtype=bool)
    k, n = flags.shape
    keep = np.zeros((k, n), bool)
    for s in range(n):
        piece = np.cumsum(flags[:, s])
        m = int(piece[-1]) + 1 if k else 0
        counts = np.bincount(piece, minlength=m).astype(float)
        means = np.stack([np.bincount(piece, weights=pos[:, s, a], minlength=m)
                          for a in range(3)], axis=1) / np.maximum(counts, 1.0)[:, None]
        near = np.linalg.norm(means[:, None, :] - means[None, :, :], axis=-1) < 0.5 * jump_mm
        support = near.astype(float) @ counts
        b = int(np.argmax(support))
        if support[b] < min_share * k:
            return None
        keep[:, s] = near[b][piece]
    return keep


def window_mean(t: np.ndarray, pose: np.ndarray, start: int, window_s: float,
                keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Mean and std of the samples in (t[start], t[start] + window_s] (paper: the 500 ms
    averaging window after the hold). Angles are averaged unwrapped, then wrapped to
    [-180, 180). ``keep``: (k, n) bool aligned with ``t``, the samples each of the n
    sensors averages (:func:`baseline_mask`); None: all. Returns (mean (..., 6), std
    (..., 6), number of samples: the fewest any sensor averaged)."""
    t = np.asarray(t, dtype=float)
    lo = start + 1
    hi = int(np.searchsorted(t, t[start] + window_s + 1e-9, side="right"))
    seg = unwrap_angles(np.asarray(pose, dtype=float)[lo:hi])
    if len(seg) == 0:
        shape = np.asarray(pose).shape[1:]
        return np.full(shape, np.nan), np.full(shape, np.nan), 0
    if keep is None:
        mean = seg.mean(axis=0)
        std = seg.std(axis=0, ddof=1) if len(seg) > 1 else np.zeros_like(mean)
        count = len(seg)
    else:
        w = np.asarray(keep, dtype=bool)[lo:hi].astype(float)       # (m, n)
        wn = w.sum(axis=0)                                           # (n,)
        mean = np.einsum("ms,msf->sf", w, seg) / np.maximum(wn, 1.0)[:, None]
        dev = np.einsum("ms,msf->sf", w, (seg - mean) ** 2)
        std = np.sqrt(dev / np.maximum(wn - 1.0, 1.0)[:, None])
        mean[wn == 0] = np.nan
        count = int(wn.min())
    mean[..., 3:6] = (mean[..., 3:6] + 180.0) % 360.0 - 180.0
    return mean, std, count
