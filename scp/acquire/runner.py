"""The sweep runner: a schedule of trials on a GuardedRig, each journaled as it ends.

Procedure (paper section 2.2; docs/ARCHITECTURE.md). For each pass of the schedule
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

from scp.acquire.journal import Journal
from scp.acquire.measure import Measurement, sent_pressures, settle_and_measure
from scp.acquire.plan import ScheduledTrial, SettleSpec
from scp.acquire.settle import auto_derivative_window
from scp.errors import RigFault

#: an unsettled trial whose poses cover less than this share of its duration was starved of
#: poses, not unsettled by the arm: a fault, re-run on resume. A silent tracker if the rig lost
#: none by reading late (:func:`reader_losses`), else a starved reader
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


def reader_losses(rig: Any) -> int:
    """Poses the reading process lost so far by reading too late (``UdpRig.reader_losses``:
    skipped after waiting unread, or dropped by a full socket buffer); 0 for a rig that
    cannot lose any (the simulator waits for its reader)."""
    count = getattr(getattr(rig, "inner", rig), "reader_losses", None)
    return int(count()) if callable(count) else 0


#: a trial's outcome is one settle-and-measure (scp/acquire/measure.py)
TrialOutcome = Measurement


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

    def settle_after_command(self, t_cmd: float, timeout_s: float, window_s: float
                             ) -> TrialOutcome:
        """Read until settled (+ window) or timeout; the core of one trial (or a vent):
        :func:`scp.acquire.measure.settle_and_measure`."""
        out = settle_and_measure(self.rig, self.zero, self.spec, t_cmd, timeout_s, window_s)
        self.stats.samples += out.n_samples
        return out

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
        lost_before = reader_losses(self.rig)
        self.rig.command(p)
        sent = sent_pressures(self.rig, p)
        t_cmd = self.rig.now()
        out = self.settle_after_command(t_cmd, s.timeout_s, s.window_s)
        rec: dict[str, Any] = {
            "type": "trial", "trial_id": tr.trial_id, "config_id": tr.config_id,
            "pass_id": tr.pass_id, "repeat": tr.repeat, "step": tr.step, "run": self.run,
            "p": p.tolist(), "p_prev": np.asarray(prev, dtype=float).tolist(),
            **({} if np.array_equal(sent, p) else {"p_sent": sent.tolist()}),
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
            lost = reader_losses(self.rig) - lost_before
            if lost:   # the poses came, this process had no time to read them
                raise RigFault(
                    f"reader starved: trial {tr.trial_id} timed out with poses for only "
                    f"{coverage:.0%} of its {out.duration_s:.1f} s, and this process lost "
                    f"{lost} poses the tracker sent by reading them too late (a busy machine; "
                    "a served simulator waits for a reader with udp.pace: true); the trial "
                    "will be re-run on resume")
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


