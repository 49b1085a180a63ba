"""The sweep runner: a schedule of trials on a GuardedRig, each journaled as it ends.

Procedure (paper section 2.2, DESIGN.md section 2). For each pass of the schedule
(:func:`scp.acquire.plan.schedule`): vent the rig and wait until it is still (or
``settle.vent_timeout_s``); then for each configuration of the pass, in order (no
pressure ever decreases): command it through the GuardedRig, read the tracker in chunks
of ``settle.chunk_s``, zero every sample against the calibration, run the incremental
settling detector (:class:`scp.acquire.settle.SettleDetector`) until the rig has been
still for ``hold_s``, then average the next ``window_s``. A trial that is not settled
``timeout_s`` after its command is recorded as unsettled (no mean) and never averaged.
The samples from the command to the end of the trial are the trial's transient. Every
trial goes to the journal (:mod:`scp.acquire.journal`); on resume every trial already in
it is skipped and the remaining trials of an interrupted pass are reached again from a
vent (still monotonically), so no trial is lost or done twice.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scp.acquire.journal import TR_COLS, Journal
from scp.acquire.plan import ScheduledTrial, SettleSpec
from scp.acquire.settle import SettleDetector, auto_derivative_window, jump_flags, window_mean
from scp.errors import RigFault

#: an unsettled trial whose poses cover less than this share of its duration was starved by
#: the tracker, not unsettled by the arm: it is a tracker fault, and re-run on resume
MIN_POSE_COVERAGE = 0.5


def pose_coverage(t: np.ndarray, duration_s: float) -> float:
    """The share of ``duration_s`` the sample times ``t`` cover at their own median spacing
    (1 for an unbroken stream, 0.8 with a fifth of the samples lost, 0 with none)."""
    t = np.asarray(t, dtype=float)
    if duration_s <= 0:
        return 1.0
    if len(t) < 2:
        return 0.0
    dt = float(np.median(np.diff(t)))
    return min(1.0, len(t) * dt / duration_s) if dt > 0 else 0.0


@dataclass
class TrialOutcome:
    settled: bool
    settle_time_s: float | None
    duration_s: float
    mean: np.ndarray | None          # (n_sensors, 6) zeroed
    wstd: np.ndarray | None
    n_window: int
    transient: np.ndarray            # (k, 7): t since command, tip pose zeroed
    window_jumps: int = 0            # tracker jumps in the still phase (see settle_after_command)


@dataclass
class SweepStats:
    trials_done: int = 0
    trials_unsettled: int = 0
    vents: int = 0
    vents_unsettled: int = 0
    trial_rig_s: float = 0.0
    vent_rig_s: float = 0.0
    samples: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class SweepRunner:
    """Runs a schedule on a GuardedRig, journaling every trial.

    zero: maps an absolute (k, n_sensors, 6) pose array to displacements from the
    calibration reference (``Calibration.zero``).
    """

    def __init__(self, rig: Any, zero: Callable[[np.ndarray], np.ndarray], settle: SettleSpec,
                 configs: np.ndarray, journal: Journal, run: int = 0,
                 record_transient: Callable[[ScheduledTrial], bool] | None = None,
                 on_trial: Callable[[dict[str, Any], SweepStats], None] | None = None):
        self.rig = rig
        self.zero = zero
        self.spec = settle
        self.configs = np.asarray(configs, dtype=float)
        self.journal = journal
        self.run = run
        self.record_transient = record_transient or (lambda tr: True)
        self.on_trial = on_trial
        self.stats = SweepStats()
        n_sensors = len(rig.sensors)
        self.tip = n_sensors - 1
        self.sensor_idx = None if settle.sensors == "all" else np.array([self.tip])

    def _detector(self) -> SettleDetector:
        s = self.spec
        assert s.derivative_window_s is not None, "resolve the derivative window first"
        return SettleDetector(s.speed_mm_s, s.rate_deg_s, s.hold_s, s.derivative_window_s,
                              self.sensor_idx, s.jump_mm or None)

    def _read(self, duration: float) -> tuple[np.ndarray, np.ndarray]:
        blk = self.rig.read(duration)
        self.stats.samples += len(blk)
        return np.asarray(blk.t, dtype=float), self.zero(np.asarray(blk.pose, dtype=float))

    def settle_after_command(self, t_cmd: float, timeout_s: float, window_s: float
                             ) -> TrialOutcome:
        """Read until settled (+ window) or timeout; the core of one trial (or a vent)."""
        s = self.spec
        det = self._detector()
        first = min(timeout_s, max(s.chunk_s, s.derivative_window_s + s.hold_s))
        t, z = self._read(first)
        det.feed(t, z)
        t_last = t[-1] if len(t) else t_cmd
        while det.index is None and t_last - t_cmd < timeout_s:
            t, z = self._read(min(s.chunk_s, max(timeout_s - (t_last - t_cmd), 1e-3)))
            if len(t) == 0:
                t_last = self.rig.now()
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
                t, z = self._read(max(need - t_last, 1e-3))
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
        tr[:, 1:] = zz[:end, self.tip, :] if end else np.zeros((0, 6))
        duration = float(t_last - t_cmd)
        if idx is None:
            return TrialOutcome(False, None, duration, None, None, 0, tr)
        mean, wstd, nwin = window_mean(tt, zz, idx, window_s)
        jumps = 0
        if s.jump_mm:
            # jumps anywhere in the still phase (the derivative window and hold that led to
            # the settle point, and the averaging window): a jump episode that began before
            # the window can last through it, with no jump step inside the window itself
            lo = int(np.searchsorted(tt, tt[idx] - s.derivative_window_s - s.hold_s))
            flags = jump_flags(zz[lo:end, :, 0:3], s.jump_mm)
            jumps = int(flags[1:].any(axis=1).sum())
        return TrialOutcome(True, float(tt[idx] - t_cmd), duration, mean, wstd, nwin, tr,
                            jumps)

    def vent_and_wait(self, pass_id: int) -> None:
        s = self.spec
        self.rig.vent()
        t0 = self.rig.now()
        out = self.settle_after_command(t0, max(s.vent_timeout_s, s.chunk_s), 0.0)
        self.stats.vents += 1
        self.stats.vents_unsettled += 0 if out.settled else 1
        self.stats.vent_rig_s += out.duration_s
        self.journal.append({"type": "vent", "pass_id": pass_id, "run": self.run,
                             "settled": out.settled, "duration_s": out.duration_s})

    def run_trial(self, tr: ScheduledTrial, prev: np.ndarray) -> dict[str, Any]:
        s = self.spec
        p = self.configs[tr.config_id]
        self.rig.command(p)
        t_cmd = self.rig.now()
        out = self.settle_after_command(t_cmd, s.timeout_s, s.window_s)
        rec: dict[str, Any] = {
            "type": "trial", "trial_id": tr.trial_id, "config_id": tr.config_id,
            "pass_id": tr.pass_id, "repeat": tr.repeat, "step": tr.step, "run": self.run,
            "p": p.tolist(), "p_prev": np.asarray(prev, dtype=float).tolist(),
            "t_command": float(t_cmd), "settled": out.settled,
            "settle_time_s": out.settle_time_s, "duration_s": out.duration_s,
            "n_window": out.n_window, "jumps": out.window_jumps,
            "mean": None if out.mean is None else np.round(out.mean, 6).tolist(),
            "wstd": None if out.wstd is None else np.round(out.wstd, 6).tolist(),
            "tr_offset": None, "tr_rows": 0,
            "tracker_fault": False,
        }
        coverage = 1.0 if out.settled else pose_coverage(out.transient[:, 0], out.duration_s)
        if coverage < MIN_POSE_COVERAGE:
            rec["tracker_fault"] = True   # journaled (for the record), but not done
        self.journal.append(rec, out.transient if self.record_transient(tr) else None)
        if rec["tracker_fault"]:
            raise RigFault(
                f"tracker fault: trial {tr.trial_id} timed out with poses for only "
                f"{coverage:.0%} of its {out.duration_s:.1f} s; the trial will be re-run on "
                "resume")
        st = self.stats
        st.trials_done += 1
        st.trials_unsettled += 0 if out.settled else 1
        st.trial_rig_s += out.duration_s
        return rec

    def run_schedule(self, sched: Iterable[list[ScheduledTrial]], done: set[int]) -> None:
        """Run every trial not in ``done``; vent before each pass and at the end."""
        for trials in sched:
            todo = [tr for tr in trials if tr.trial_id not in done]
            if not todo:
                continue
            self.vent_and_wait(todo[0].pass_id)
            prev = np.zeros(self.configs.shape[1])
            for tr in todo:
                rec = self.run_trial(tr, prev)
                prev = self.configs[tr.config_id]
                if self.on_trial is not None:
                    self.on_trial(rec, self.stats)
        self.rig.vent()


def resolve_settle(spec: SettleSpec, noise_std: np.ndarray, rate_hz: float,
                   sensors: np.ndarray | None = None) -> SettleSpec:
    """Fix an ``auto`` derivative window from the tracker noise the calibration measured.

    noise_std: (n_sensors, 6) standard deviations at rest (Calibration.std)."""
    import dataclasses

    if spec.derivative_window_s is not None:
        return spec
    std = np.asarray(noise_std, dtype=float).reshape(-1, 6)
    if sensors is not None:
        std = std[sensors]
    w = auto_derivative_window(float(np.max(std[:, 0:3])), float(np.max(std[:, 3:6])),
                               float(rate_hz), spec.speed_mm_s, spec.rate_deg_s)
    return dataclasses.replace(spec, derivative_window_s=w)


