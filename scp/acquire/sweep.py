"""The sweep runner, its crash-safe journal, and the aggregation into the dataset.

Procedure (paper section 2.2, DESIGN.md section 2). For each pass of the schedule
(:func:`scp.acquire.plan.schedule`): vent the rig and wait until it is still (or
``settle.vent_timeout_s``); then for each configuration of the pass, in order (no
pressure ever decreases): command it through the GuardedRig, read the tracker in chunks
of ``settle.chunk_s``, zero every sample against the calibration, run the incremental
settling detector (:class:`scp.acquire.settle.SettleDetector`) until the rig has been
still for ``hold_s``, then average the next ``window_s``. A trial that is not settled
``timeout_s`` after its command is recorded as unsettled (no mean) and never averaged.
The samples from the command to the end of the trial are the trial's transient.

Journal (``<output>.journal/``, ``scp.journal/1``):

- ``header.json`` -- written once (atomically): plan, rig config and calibration
  (path, sha256), seed, repeats, the configurations, the schedule hash, whether
  transients are recorded.
- ``trials.jsonl`` -- one JSON object per line, appended as things happen:
  ``{"type": "run", ...}`` at every start or resume, ``{"type": "vent", ...}`` per vent,
  ``{"type": "trial", "trial_id", "config_id", "pass_id", "repeat", "step", "run",
  "p", "p_prev", "t_command", "settled", "settle_time_s", "duration_s", "n_window",
  "mean", "wstd", "tr_offset", "tr_rows"}`` per trial (``mean``/``wstd``: per sensor the
  six window values relative to the calibration; null when unsettled).
- ``transients.bin`` -- float32 rows ``(t_s, x, y, z, roll, pitch, yaw)`` of the tip
  sensor, appended per trial before its line; the line's ``tr_offset``/``tr_rows`` say
  where its rows are.

A trial's line is its commit record: it is written with one ``write`` call after the
transient bytes, so a SIGKILL either leaves the trial complete or absent (a torn last line
is discarded and the transient file truncated to the last committed trial on resume). What
``write`` has handed to the kernel survives the death of the process (crash, SIGKILL,
Ctrl-C); against power loss the files are fsync'd every FSYNC_EVERY_S seconds and on exit,
so at most those last seconds of trials would be redone (never duplicated). On resume
every trial already in the journal is skipped and the remaining trials of an interrupted
pass are reached again from a vent (still monotonically), so no trial is lost or done twice.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scp import __version__
from scp.acquire.measure import TR_COLS, Measurement, settle_and_measure
from scp.acquire.outliers import kept_mean_std, outlier_mask
from scp.acquire.plan import OutlierSpec, Plan, ScheduledTrial, SettleSpec
from scp.acquire.settle import auto_derivative_window
from scp.artefacts import now_iso
from scp.errors import InputError
from scp.rig.base import POSE_FIELDS

JOURNAL_SCHEMA = "scp.journal/1"
FSYNC_EVERY_S = 5.0


def journal_dir(output: str | os.PathLike) -> Path:
    output = Path(output)
    return output.with_name(output.name + ".journal")


def schedule_hash(configs: np.ndarray, sched: list[list[ScheduledTrial]]) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.asarray(configs, dtype=float)).tobytes())
    ids = np.array([(t.trial_id, t.config_id, t.pass_id, t.repeat, t.step)
                    for p in sched for t in p], dtype=np.int64)
    h.update(ids.tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------- journal
class Journal:
    """Append-only trial journal in a folder; see the module docstring for the format."""

    def __init__(self, folder: Path, header: dict[str, Any], records: list[dict[str, Any]]):
        self.folder = folder
        self.header = header
        self.records = records
        self._fd_lines: int | None = None
        self._fd_tr: int | None = None
        self._tr_rows = 0
        self._last_sync = time.monotonic()

    # ------------------------------------------------------------ open / create
    @classmethod
    def create(cls, folder: Path, header: dict[str, Any]) -> Journal:
        """Create the journal folder atomically: it is built under a temporary name and
        renamed into place complete, so a kill during creation leaves no half journal."""
        import shutil

        if folder.exists():
            raise InputError(f"{folder}: already exists")
        tmpdir = folder.with_name(f".{folder.name}.tmp")
        if tmpdir.exists():
            shutil.rmtree(tmpdir)
        tmpdir.mkdir()
        doc = {"schema": JOURNAL_SCHEMA, "scp_version": __version__, "created": now_iso()}
        doc.update(header)
        with open(tmpdir / "header.json", "w", encoding="utf-8") as fh:
            json.dump(doc, fh)
            fh.flush()
            os.fsync(fh.fileno())
        for name in ("trials.jsonl", "transients.bin"):
            with open(tmpdir / name, "ab") as fh:
                os.fsync(fh.fileno())
        _fsync_dir(tmpdir)
        os.rename(tmpdir, folder)
        _fsync_dir(folder.parent)
        j = cls(folder, doc, [])
        j._open()
        return j

    @classmethod
    def open_existing(cls, folder: Path) -> Journal:
        hpath = folder / "header.json"
        try:
            header = json.loads(hpath.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"{folder}: not a sweep journal (no header.json)") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"{hpath}: unreadable journal header ({exc})") from None
        if header.get("schema") != JOURNAL_SCHEMA:
            raise InputError(f"{hpath}: field 'schema' is {header.get('schema')!r}, "
                             f"expected '{JOURNAL_SCHEMA}'")
        records = _read_lines(folder / "trials.jsonl")
        j = cls(folder, header, records)
        j._repair_transients()
        j._open()
        return j

    def _repair_transients(self) -> None:
        path = self.folder / "transients.bin"
        end = 0
        for r in self.records:
            if r.get("type") == "trial" and r.get("tr_offset") is not None:
                end = max(end, int(r["tr_offset"]) + int(r["tr_rows"]))
        size = path.stat().st_size if path.exists() else 0
        row_bytes = TR_COLS * 4
        if size != end * row_bytes:
            with open(path, "ab") as fh:
                fh.truncate(end * row_bytes)
        self._tr_rows = end

    def _open(self) -> None:
        flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT
        self._fd_lines = os.open(self.folder / "trials.jsonl", flags, 0o644)
        self._fd_tr = os.open(self.folder / "transients.bin", flags, 0o644)
        self._tr_rows = max(self._tr_rows,
                            os.fstat(self._fd_tr).st_size // (TR_COLS * 4))

    # ------------------------------------------------------------ writing
    def append(self, record: dict[str, Any], transient: np.ndarray | None = None) -> None:
        assert self._fd_lines is not None and self._fd_tr is not None
        if transient is not None:
            data = np.ascontiguousarray(transient, dtype=np.float32)
            record["tr_offset"] = self._tr_rows
            record["tr_rows"] = int(data.shape[0])
            _write_all(self._fd_tr, data.tobytes())
            self._tr_rows += int(data.shape[0])
        line = (json.dumps(record, allow_nan=False, separators=(",", ":")) + "\n").encode()
        _write_all(self._fd_lines, line)
        self.records.append(record)
        if time.monotonic() - self._last_sync > FSYNC_EVERY_S:
            self.sync()

    def sync(self) -> None:
        for fd in (self._fd_tr, self._fd_lines):
            if fd is not None:
                os.fsync(fd)
        self._last_sync = time.monotonic()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sync()
        for fd in (self._fd_tr, self._fd_lines):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._fd_lines = self._fd_tr = None

    # ------------------------------------------------------------ reading
    def trials(self) -> list[dict[str, Any]]:
        """Committed trial records, first occurrence of each trial id."""
        seen: set[int] = set()
        out = []
        for r in self.records:
            if r.get("type") == "trial" and r["trial_id"] not in seen:
                seen.add(r["trial_id"])
                out.append(r)
        return out

    def done_ids(self) -> set[int]:
        return {r["trial_id"] for r in self.records if r.get("type") == "trial"}

    def n_runs(self) -> int:
        return sum(1 for r in self.records if r.get("type") == "run")

    def transient_rows(self) -> np.ndarray:
        path = self.folder / "transients.bin"
        data = np.fromfile(path, dtype=np.float32)
        return data[: (len(data) // TR_COLS) * TR_COLS].reshape(-1, TR_COLS)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _read_lines(path: Path) -> list[dict[str, Any]]:
    """Parse the journal lines; a torn or garbled tail (a crash mid-write) is cut off."""
    if not path.exists():
        return []
    raw = path.read_bytes()
    out: list[dict[str, Any]] = []
    good_end = 0
    pos = 0
    while pos < len(raw):
        nl = raw.find(b"\n", pos)
        if nl < 0:
            break
        try:
            out.append(json.loads(raw[pos:nl]))
        except json.JSONDecodeError:
            break
        pos = nl + 1
        good_end = pos
    if good_end != len(raw):
        with open(path, "r+b") as fh:
            fh.truncate(good_end)
    return out


# ---------------------------------------------------------------- the runner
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
        }
        self.journal.append(rec, out.transient if self.record_transient(tr) else None)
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


# ---------------------------------------------------------------- aggregation
@dataclass
class Aggregate:
    config_id: np.ndarray         # (c,)
    pressures: np.ndarray         # (c, n_act)
    mean: np.ndarray              # (c, n_sensors, 6)
    std: np.ndarray
    n_kept: np.ndarray
    n_dropped: np.ndarray
    n_unsettled: np.ndarray
    n_trials: np.ndarray
    settle_time_s: np.ndarray


def aggregate_trials(configs: np.ndarray, trials: list[dict[str, Any]], n_sensors: int,
                     outliers: OutlierSpec) -> Aggregate:
    """One row per configuration: outlier rejection over its settled trials
    (:func:`scp.acquire.outliers.outlier_mask`), mean and std of the kept ones, counts,
    and the median settle time of the kept trials. Trials with no tracker jump in their
    still phase (the regression window and hold before the settle point, and the averaging
    window) are the trusted ones: when there are any, the test is centred on them."""
    configs = np.asarray(configs, dtype=float)
    c = len(configs)
    by_cfg: list[list[dict[str, Any]]] = [[] for _ in range(c)]
    for r in trials:
        by_cfg[int(r["config_id"])].append(r)
    mean = np.full((c, n_sensors, 6), np.nan)
    std = np.full((c, n_sensors, 6), np.nan)
    n_kept = np.zeros(c, int)
    n_dropped = np.zeros(c, int)
    n_unsettled = np.zeros(c, int)
    n_trials = np.zeros(c, int)
    settle = np.full(c, np.nan)
    for k, recs in enumerate(by_cfg):
        n_trials[k] = len(recs)
        ok = [r for r in recs if r["settled"] and r["mean"] is not None]
        n_unsettled[k] = len(recs) - len(ok)
        if not ok:
            n_dropped[k] = len(recs)
            continue
        vals = np.array([r["mean"] for r in ok], dtype=float).reshape(len(ok), n_sensors, 6)
        clean = np.array([not r.get("jumps") for r in ok])
        keep = outlier_mask(vals, outliers.k_mad, outliers.min_mm, outliers.min_deg,
                            trusted=clean)
        n_kept[k] = int(keep.sum())
        n_dropped[k] = len(recs) - n_kept[k]
        if n_kept[k]:
            mean[k], std[k] = kept_mean_std(vals, keep)
            settle[k] = float(np.median([r["settle_time_s"] for r, kp in zip(ok, keep, strict=True)
                                         if kp]))
    return Aggregate(np.arange(c), configs, mean, std, n_kept, n_dropped, n_unsettled,
                     n_trials, settle)


def dataset_frame(agg: Aggregate, actuators: list[str], sensors: list[str]) -> Any:
    """The ``scp.dataset/1`` table (docs/ARCHITECTURE.md)."""
    import pandas as pd

    cols: dict[str, Any] = {"config_id": agg.config_id.astype(np.int64)}
    for a, name in enumerate(actuators):
        cols[f"{name}_kpa"] = agg.pressures[:, a]
    tip = len(sensors) - 1
    for f, name in enumerate(POSE_FIELDS):
        cols[name] = agg.mean[:, tip, f]
    for f, name in enumerate(POSE_FIELDS):
        cols[f"{name}_std"] = agg.std[:, tip, f]
    for s, sname in enumerate(sensors):
        for f, name in enumerate(POSE_FIELDS):
            cols[f"{sname}_{name}"] = agg.mean[:, s, f]
    for s, sname in enumerate(sensors):
        for f, name in enumerate(POSE_FIELDS):
            cols[f"{sname}_{name}_std"] = agg.std[:, s, f]
    cols["n_kept"] = agg.n_kept.astype(np.int64)
    cols["n_dropped"] = agg.n_dropped.astype(np.int64)
    cols["n_unsettled"] = agg.n_unsettled.astype(np.int64)
    cols["settle_time_s"] = agg.settle_time_s
    cols["settled"] = agg.n_kept > 0
    return pd.DataFrame(cols)


def transients_frame(journal: Journal, actuators: list[str]) -> Any:
    """The ``scp.transients/1`` table: one row per tracker sample of every recorded step."""
    import pandas as pd

    recs = [r for r in journal.trials() if r.get("tr_offset") is not None and r["tr_rows"]]
    recs.sort(key=lambda r: r["trial_id"])
    rows = journal.transient_rows()
    n_act = len(actuators)
    if not recs:
        data = np.zeros((0, TR_COLS))
        counts = np.zeros(0, int)
        idx = np.zeros(0, int)
    else:
        counts = np.array([r["tr_rows"] for r in recs])
        idx = np.concatenate([np.arange(r["tr_offset"], r["tr_offset"] + r["tr_rows"])
                              for r in recs])
        data = rows[idx].astype(float)

    def rep(key: str, dtype: Any) -> np.ndarray:
        return np.repeat(np.array([r[key] for r in recs], dtype=dtype), counts)

    cols: dict[str, Any] = {
        "trial_id": rep("trial_id", np.int64), "config_id": rep("config_id", np.int64),
        "pass_id": rep("pass_id", np.int64), "repeat": rep("repeat", np.int64),
        "step": rep("step", np.int64), "t_s": data[:, 0],
    }
    p = np.repeat(np.array([r["p"] for r in recs], dtype=float).reshape(-1, n_act), counts, 0)
    pp = np.repeat(np.array([r["p_prev"] for r in recs], dtype=float).reshape(-1, n_act),
                   counts, 0)
    for a, name in enumerate(actuators):
        cols[f"{name}_kpa"] = p[:, a]
    for a, name in enumerate(actuators):
        cols[f"{name}_kpa_prev"] = pp[:, a]
    for f, name in enumerate(POSE_FIELDS):
        cols[name] = data[:, 1 + f]
    cols["settled"] = rep("settled", bool)
    return pd.DataFrame(cols)


def plan_summary(plan: Plan, configs: np.ndarray, passes: list[list[int]],
                 sched: list[list[ScheduledTrial]]) -> dict[str, Any]:
    from scp.acquire.plan import estimate_rig_time

    n_trials = sum(len(p) for p in sched)
    lengths = [len(p) for p in passes]
    return {
        "plan": str(plan.path), "name": plan.name, "configurations": int(len(configs)),
        "repeats": plan.repeats, "trials": n_trials, "passes_per_repeat": len(passes),
        "passes": len(sched), "pass_length_min": min(lengths) if lengths else 0,
        "pass_length_max": max(lengths) if lengths else 0,
        "estimated_rig_time_s": estimate_rig_time(n_trials, len(sched), plan),
    }
