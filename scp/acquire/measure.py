"""Settle and measure: the one procedure every stage uses to read an equilibrium off a rig.

After a command (or a vent) the tracker is read in chunks of ``spec.chunk_s``, every sample
zeroed against the calibration, and the incremental settling detector
(:class:`scp.acquire.settle.SettleDetector`, paper section 2.2) run until the rig has been
still for ``hold_s``; then the next ``window_s`` is averaged. A step not settled
``timeout_s`` after its command is unsettled (no mean, never averaged). Tracker jumps in the
still phase (the regression window and hold that led to the settle point, and the averaging
window) are counted and their excursions left out of the mean where each sensor has a clear
baseline level (scp.acquire.settle.baseline_mask); where one has not, the window is not
clean and a caller that needs a clean window measures again (:func:`measure_until_clean`).

:func:`settle_and_measure` is the core of a sweep trial (scp.acquire.runner), of validation
(scp.validate) and of every iteration of ``scp reach`` (scp.reach). :func:`approach` is the
hysteresis-safe way to reach a set-point: vent, wait until still, then one monotone step up
from zero, so the arm is on the loading branch the models are identified on.

Ground truth: a rig may offer it (``Rig.ground_truth``, scp/rig/base.py; the simulator does,
hardware does not); :class:`TruthReference` turns it into displacements from the noise-free
zero pose, comparable with the calibrated measurements.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.acquire.plan import SettleSpec
from scp.acquire.settle import SettleDetector, baseline_mask, jump_flags, window_mean
from scp.rig.base import ground_truth

__all__ = ["TR_COLS", "Measurement", "settle_and_measure", "vent_and_settle", "approach",
           "measure_until_clean", "TruthReference", "sensor_selection"]

TR_COLS = 7  # t_s + six tip pose values


@dataclass
class Measurement:
    """One settled (or timed-out) step: the averaged window and the transient that led to it."""

    settled: bool
    settle_time_s: float | None
    duration_s: float
    mean: np.ndarray | None          # (n_sensors, 6) zeroed window mean; None when unsettled
    wstd: np.ndarray | None
    n_window: int
    transient: np.ndarray            # (k, 7): t since command, tip pose zeroed
    window_jumps: int = 0            # samples with a tracker jump in the still phase
    n_samples: int = 0               # tracker samples read
    sent: np.ndarray | None = None   # the pressures the command applied (command_and_measure)
    jumps_removed: bool = False      # the mean leaves the jumps' excursions out (a baseline)

    @property
    def clean(self) -> bool:
        """Settled, with no tracker jump in the still phase or with its jumps left out of
        the mean: fit to be used."""
        return self.settled and self.mean is not None and \
            (self.window_jumps == 0 or self.jumps_removed)


def sensor_selection(spec: SettleSpec, n_sensors: int) -> np.ndarray | None:
    """The sensors the detector watches: all of them, or the tip (the last) only."""
    return None if spec.sensors == "all" else np.array([n_sensors - 1])


def settle_and_measure(rig: Any, zero: Callable[[np.ndarray], np.ndarray], spec: SettleSpec,
                       t_cmd: float, timeout_s: float, window_s: float) -> Measurement:
    """Read until settled (plus the averaging window) or ``timeout_s`` after ``t_cmd``.

    rig: anything with ``read`` and ``now`` (a GuardedRig); zero: ``Calibration.zero``;
    spec: a resolved SettleSpec (``scp.acquire.runner.resolve_settle``). ``window_s`` 0 waits
    for stillness only (a vent)."""
    s = spec
    assert s.derivative_window_s is not None, "resolve the derivative window first"
    tip = len(rig.sensors) - 1
    det = SettleDetector(s.speed_mm_s, s.rate_deg_s, s.hold_s, s.derivative_window_s,
                         sensor_selection(s, len(rig.sensors)), s.jump_mm or None)
    n_read = 0

    def read(duration: float) -> tuple[np.ndarray, np.ndarray]:
        nonlocal n_read
        blk = rig.read(duration)
        n_read += len(blk)
        return np.asarray(blk.t, dtype=float), zero(np.asarray(blk.pose, dtype=float))

    first = min(timeout_s, max(s.chunk_s, s.derivative_window_s + s.hold_s))
    t, z = read(first)
    det.feed(t, z)
    t_last = t[-1] if len(t) else t_cmd
    while det.index is None and t_last - t_cmd < timeout_s:
        t, z = read(min(s.chunk_s, max(timeout_s - (t_last - t_cmd), 1e-3)))
        if len(t) == 0:
            t_last = rig.now()
            continue
        det.feed(t, z)
        t_last = t[-1]
    tt, zz = det.arrays()
    idx = det.index
    if idx is not None and tt[idx] - t_cmd > timeout_s:
        idx = None
    if idx is not None and window_s > 0:
        need = tt[idx] + window_s
        while t_last < need - 1e-9:
            t, z = read(max(need - t_last, 1e-3))
            if len(t) == 0:
                break
            det.feed(t, z)
            t_last = t[-1]
        tt, zz = det.arrays()
    rel = tt - t_cmd
    if idx is None:
        end = len(tt)
    else:
        end = int(np.searchsorted(tt, tt[idx] + window_s + 1e-9, side="right"))
    tr = np.empty((end, TR_COLS))
    tr[:, 0] = rel[:end]
    tr[:, 1:] = zz[:end, tip, :] if end else np.zeros((0, 6))
    duration = float(t_last - t_cmd)
    if idx is None:
        return Measurement(False, None, duration, None, None, 0, tr, 0, n_read)
    mean, wstd, nwin = window_mean(tt, zz, idx, window_s)
    jumps, removed = 0, False
    if s.jump_mm:
        # jumps anywhere in the still phase (the derivative window and hold that led to the
        # settle point, and the averaging window): a jump episode that began before the
        # window can last through it, with no jump step inside the window itself
        lo = int(np.searchsorted(tt, tt[idx] - s.derivative_window_s - s.hold_s))
        flags = jump_flags(zz[lo:end, :, 0:3], s.jump_mm)
        jumps = int(flags[1:].any(axis=1).sum())
        if jumps:
            mean, wstd, nwin, removed = _without_jumps(tt, zz, idx, lo, end, flags, s.jump_mm,
                                                       window_s, (mean, wstd, nwin))
    return Measurement(True, float(tt[idx] - t_cmd), duration, mean, wstd, nwin, tr, jumps,
                       n_read, jumps_removed=removed)


def _without_jumps(tt: np.ndarray, zz: np.ndarray, idx: int, lo: int, end: int,
                   flags: np.ndarray, jump_mm: float, window_s: float,
                   raw: tuple[np.ndarray, np.ndarray, int]
                   ) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """The window's mean over each sensor's baseline samples (the still phase's jump
    excursions left out, scp.acquire.settle.baseline_mask), and True; or the ``raw`` window
    and False when a sensor has no clear baseline or keeps under half of the window."""
    keep = baseline_mask(zz[lo:end, :, 0:3], flags, jump_mm)
    if keep is None:
        return (*raw, False)
    full = np.ones(zz.shape[:2], bool)
    full[lo:end] = keep
    mean, wstd, nwin = window_mean(tt, zz, idx, window_s, keep=full)
    if 2 * nwin < raw[2] or nwin < 2:
        return (*raw, False)
    return mean, wstd, nwin, True


def vent_and_settle(rig: Any, zero: Callable[[np.ndarray], np.ndarray],
                    spec: SettleSpec) -> Measurement:
    """Vent and wait until the arm is still (or ``spec.vent_timeout_s``)."""
    rig.vent()
    t0 = rig.now()
    return settle_and_measure(rig, zero, spec, t0, max(spec.vent_timeout_s, spec.chunk_s), 0.0)


def sent_pressures(rig: Any, commanded: np.ndarray) -> np.ndarray:
    """The pressures (kPa) the last command actually applied: a rig that quantises them on
    a wire says so in ``last_sent`` (scp/rig/udp.py); any other applies them as given. What
    a sweep, a validation and a reach record (docs/ARCHITECTURE.md)."""
    sent = getattr(getattr(rig, "inner", rig), "last_sent", None)   # a GuardedRig's rig
    return np.asarray(commanded if sent is None else sent, dtype=float)


def command_and_measure(rig: Any, zero: Callable[[np.ndarray], np.ndarray], spec: SettleSpec,
                        pressures: np.ndarray) -> Measurement:
    """Command ``pressures`` (through the guard), settle and average one window; the
    measurement's ``sent`` is what the rig was given (:func:`sent_pressures`)."""
    rig.command(pressures)
    sent = sent_pressures(rig, pressures)
    t_cmd = rig.now()
    m = settle_and_measure(rig, zero, spec, t_cmd, spec.timeout_s, spec.window_s)
    m.sent = sent
    return m


def approach(rig: Any, zero: Callable[[np.ndarray], np.ndarray], spec: SettleSpec,
             pressures: np.ndarray, vent: bool = True) -> tuple[Measurement, float]:
    """Reach ``pressures`` hysteresis-safely and measure: vent and wait (unless ``vent`` is
    False, which the caller may only ask when no pressure decreases), then command.

    Returns the measurement and the rig seconds the whole approach took."""
    t0 = rig.now()
    if vent:
        vent_and_settle(rig, zero, spec)
    m = command_and_measure(rig, zero, spec, pressures)
    return m, float(rig.now() - t0)


def measure_until_clean(rig: Any, zero: Callable[[np.ndarray], np.ndarray], spec: SettleSpec,
                        first: Measurement, attempts: int) -> tuple[Measurement, int]:
    """Measure again at the same set-point while the window is unsettled or has a tracker
    jump, at most ``attempts`` more times. Returns the last measurement and the number of
    windows set aside; a measurement that is still not clean is returned as is (the caller
    must not use it)."""
    m, dropped = first, 0
    while not m.clean and dropped < attempts:
        dropped += 1
        m = settle_and_measure(rig, zero, spec, rig.now(), spec.timeout_s, spec.window_s)
    return m, dropped


class TruthReference:
    """Noise-free displacements of the rig's tip from its noise-free zero pose, when the rig
    offers ground truth (``Rig.ground_truth``); ``available`` is False otherwise."""

    def __init__(self, rig: Any, out_idx: list[int]):
        self._gt = ground_truth(rig)
        self._idx = list(out_idx)
        self._tip = len(rig.sensors) - 1
        self._zero = None
        if self._gt is not None:
            self._zero = np.asarray(self._gt.equilibrium(np.zeros(len(rig.actuators))))[self._tip]

    @property
    def available(self) -> bool:
        return self._gt is not None

    def at(self, pressures: np.ndarray) -> np.ndarray | None:
        """The noise-free loading-branch tip displacement (model outputs) for ``pressures``."""
        if self._gt is None:
            return None
        rel = np.asarray(self._gt.equilibrium(np.asarray(pressures, dtype=float)))[self._tip] \
            - self._zero
        rel[3:] = (rel[3:] + 180.0) % 360.0 - 180.0
        return rel[self._idx]
