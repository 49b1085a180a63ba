"""The sweep stage: a plan run on a rig into a dataset (``scp.sweep``; paper section 2.2).

:func:`prepare_sweep` resolves a plan on a rig (configurations, monotonic passes, schedule,
settling thresholds from the calibration's noise) without moving anything: it is what a dry
run shows. :func:`sweep` runs it: the journal (``<output>.journal/``, scp/acquire/journal.py;
exclusive: a second sweep on it is refused naming the first one's pid) is created, or
checked against the plan, rig, calibration, seed and schedule on resume; the
rig is opened (or the open rig given is used), every trial not yet in the journal is run by
:class:`scp.acquire.runner.SweepRunner`, and the journal is aggregated into the dataset (and
transients) frames, which are written together (both or neither: a full disk is a
StorageError naming the file). Everything that can be refused is refused before anything
moves.
Progress goes through a callback, ``progress(done, total, status)``; nothing here prints.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scp.errors import InputError, StorageError

__all__ = ["Sweep", "SweepSetup", "prepare_sweep", "sweep", "trials_in_journal",
           "transients_pairing_problem", "check_transients_pair"]

#: seed offset per resumed run, so a resumed simulator draws fresh noise
RUN_SEED_STRIDE = 1_000_003


@dataclass
class SweepSetup:
    """A plan resolved on a rig: what would run (nothing has moved)."""

    plan: Any                 # scp.acquire.plan.Plan
    config: Any               # scp.rig.config.RigConfig
    calibration: Any          # scp.calibration.Calibration, or None (a dry run only)
    seed: int
    configs: np.ndarray       # (n_configurations, n_actuators) kPa
    passes: list[list[int]]   # monotonic passes (configuration indices)
    schedule: list[Any]       # per pass, the ScheduledTrials
    settle: Any               # SettleSpec, resolved against the calibration's noise
    summary: dict[str, Any]   # plan_summary + seed (+ derivative_window_s)


@dataclass
class Sweep:
    """What :func:`sweep` returns: the dataset (and transients) frames and a summary."""

    frame: Any                # the scp.dataset/1 frame, one row per configuration
    meta: dict[str, Any]      # its metadata
    transients: Any           # the scp.transients/1 frame, or None
    transients_meta: dict[str, Any]
    made_from: dict[str, Any]
    summary: dict[str, Any]
    path: Path | None = None  # where the dataset was written, if it was

    def dataset(self, outputs: list[str] | None = None) -> Any:
        """The dataset ready for :func:`scp.identify` (an IdentificationData)."""
        from scp.identify.dataset import dataset_from_frame

        return dataset_from_frame(self.frame, self.meta, self.path or "<sweep>", outputs)

    def save(self, path: str | os.PathLike, transients: str | os.PathLike | None = None
             ) -> None:
        """Write the dataset (and the transients) artefacts atomically, and together: both
        appear, or (a write failed) neither."""
        from scp.artefacts import write_parquet, written_together

        if transients is not None and self.transients is None:
            raise InputError(f"{transients}: this sweep recorded no transients")
        with written_together():
            write_parquet(path, "dataset", self.frame, inputs=self.made_from, meta=self.meta)
            if transients is not None:
                write_parquet(transients, "transients", self.transients,
                              inputs=self.made_from, meta=self.transients_meta)
        self.path = Path(path)


def _path_of(obj: Any) -> str | None:
    """The path of an artefact given as a path or as an object loaded from one (or None)."""
    path = None if obj is None else getattr(obj, "path", obj)
    return None if path is None else str(path)


def prepare_sweep(rig: Any, calibration: Any, plan: Any, seed: int | None = None,
                  dry_run: bool = False) -> SweepSetup:
    """Resolve ``plan`` (a Plan or its path) on ``rig`` (a rig config, its path, or an open
    GuardedRig) with ``calibration`` (a Calibration or its path; only a dry run can do
    without). Refuses a plan beyond the rig's limits and a calibration from another rig."""
    from scp.acquire.aggregate import plan_summary
    from scp.acquire.plan import Plan, load_plan, order_passes, schedule
    from scp.acquire.runner import resolve_settle
    from scp.calibration import Calibration
    from scp.rig.config import RigConfig, load_rig_config

    pl = plan if isinstance(plan, Plan) else load_plan(plan)
    cfg = getattr(rig, "config", rig)
    cfg = cfg if isinstance(cfg, RigConfig) else load_rig_config(cfg)
    cal = calibration
    if cal is not None:
        if not isinstance(cal, Calibration):
            cal = Calibration.load(cal)
        cal.check_rig(cfg)
    elif not dry_run:
        raise InputError("calibration is required (only dry_run=True can do without it)",
                         argument=("calibration", "dry_run"))
    seed = pl.seed if seed is None else int(seed)
    configs = pl.configurations(cfg.actuators, cfg.p_min, cfg.p_max, seed)
    passes = order_passes(configs, pl.order_method)
    sched = schedule(passes, pl.repeats, seed, pl.shuffle)
    summary = plan_summary(pl, configs, passes, sched)
    summary["seed"] = seed
    settle = pl.settle
    if cal is not None:
        tip_only = None if settle.sensors == "all" else np.array([len(cfg.sensors) - 1])
        settle = resolve_settle(settle, cal.std, cal.rate_hz, tip_only)
        summary["derivative_window_s"] = settle.derivative_window_s
    return SweepSetup(pl, cfg, cal, seed, configs, passes, sched, settle, summary)


def _sweep_id(meta: dict[str, Any]) -> str | None:
    sweep = meta.get("sweep")
    found = sweep.get("id") if isinstance(sweep, dict) else None
    return found if isinstance(found, str) else None


def _made_from_sha(meta: dict[str, Any], role: str) -> str | None:
    made_from = meta.get("made_from")
    entry = made_from.get(role) if isinstance(made_from, dict) else None
    return entry.get("sha256") if isinstance(entry, dict) else None


def transients_pairing_problem(dataset_meta: dict[str, Any],
                               transients_meta: dict[str, Any]) -> str | None:
    """Why a dataset and a transients artefact are not the two outputs of one sweep, or None.

    Both carry the sweep's id (``sweep.id``, made when its journal was created, kept on
    resume): the ids must match. Without an id on either (written before ids), their
    ``made_from`` plan, rig and calibration must hash the same."""
    d_id, t_id = _sweep_id(dataset_meta), _sweep_id(transients_meta)
    if d_id is not None and t_id is not None:
        return None if d_id == t_id else f"they are from different sweeps (id {t_id[:12]} " \
                                         f"vs the dataset's {d_id[:12]})"
    for role in ("plan", "rig", "calibration"):
        d_sha, t_sha = _made_from_sha(dataset_meta, role), _made_from_sha(transients_meta, role)
        if d_sha != t_sha:
            return (f"they were made from different {role}s (sha256 {str(t_sha)[:12]} vs the "
                    f"dataset's {str(d_sha)[:12]})")
    return None


def check_transients_pair(dataset_meta: dict[str, Any], dataset: str | os.PathLike,
                          transients: str | os.PathLike) -> None:
    """InputError unless ``transients`` were recorded by the sweep that made the dataset
    (its metadata ``dataset_meta``, read from ``dataset``)."""
    from scp.artefacts import read_parquet_meta

    problem = transients_pairing_problem(dataset_meta, read_parquet_meta(transients,
                                                                         "transients"))
    if problem is not None:
        raise InputError(f"{transients}: not the transients of the sweep that made "
                         f"{dataset}: {problem}")


def _check_transients_free(tpath: Path, out_path: Path) -> None:
    """Refuse to overwrite the transients of another sweep: an existing transients file
    may be replaced only by a sweep writing the dataset path they record (``sweep.dataset``)
    or over the dataset they pair with (the pair was moved, or written before that field)."""
    from scp.artefacts import existing_kind, read_parquet_meta

    if not tpath.is_file() or existing_kind(tpath) != "scp.transients":
        return   # nothing there, or another kind (check_output has decided)
    t_meta = read_parquet_meta(tpath, "transients")
    sweep = t_meta.get("sweep") if isinstance(t_meta.get("sweep"), dict) else {}
    recorded = sweep.get("dataset") if isinstance(sweep.get("dataset"), str) else None
    if recorded is not None and os.path.realpath(recorded) == os.path.realpath(out_path):
        return
    if out_path.is_file() and existing_kind(out_path) == "scp.dataset" and \
            transients_pairing_problem(read_parquet_meta(out_path, "dataset"), t_meta) is None:
        return   # the pair moved together (or written before sweep.dataset)
    other = f"of {recorded}" if recorded is not None else f"not of {out_path}"
    raise InputError(f"{tpath}: holds the transients of another sweep ({other}); this "
                     "sweep would overwrite them: give another transients path, or delete "
                     "the file first")


def trials_in_journal(jdir: str | os.PathLike) -> int:
    """How many trials the sweep journal in ``jdir`` holds (0 when there is none). Only
    reads (never locks, repairs or writes: a dry run, or a look while a sweep runs)."""
    from scp.acquire.journal import Journal

    if not (Path(jdir) / "header.json").exists():
        return 0
    return len(Journal.open_existing(Path(jdir), read_only=True).done_ids())


def _check_header(jdir: Path, header: dict[str, Any], expect: dict[str, Any]) -> None:
    for key, label in (("plan_sha256", "plan"), ("rig_sha256", "rig config"),
                       ("calibration_sha256", "calibration"), ("seed", "seed"),
                       ("schedule_sha256", "schedule"), ("transients", "transients setting"),
                       ("configs", "set of configurations")):
        if header.get(key) != expect[key]:
            raise InputError(
                f"{jdir}: this journal was made with a different {label} "
                f"({header.get(key)!r} vs {expect[key]!r}); resume with the original inputs "
                "or delete the journal to start again",
                argument="transients" if key == "transients" else None)


def _open_journal(setup: SweepSetup, jdir: Path, resume: bool, record: bool,
                  paths: dict[str, Any]) -> Any:
    """Create the journal, or open it for a resume after checking it is this sweep's."""
    from scp.acquire.journal import Journal, schedule_hash
    from scp.artefacts import sha256_file

    cfg, pl = setup.config, setup.plan
    cal_path = _path_of(setup.calibration)
    expect = {"plan_sha256": pl.sha256, "rig_sha256": cfg.sha256,
              "calibration_sha256": None if cal_path is None else sha256_file(cal_path),
              "seed": setup.seed,
              "schedule_sha256": schedule_hash(setup.configs, setup.schedule),
              "transients": record, "configs": setup.configs.tolist()}
    if (jdir / "header.json").exists():
        if not resume:
            raise InputError(f"{jdir}: a sweep journal already exists; add resume=True to continue "
                             "it, or delete it to start again", argument="resume")
        journal = Journal.open_existing(jdir)   # locked: a second sweep is refused
        try:
            _check_header(jdir, journal.header, expect)
        except BaseException:
            journal.close()
            raise
        return journal
    if jdir.exists():
        raise InputError(f"{jdir}: exists but is not a sweep journal; remove it")
    import uuid

    header = dict(expect)
    header.update({"sweep_id": uuid.uuid4().hex,   # pairs the dataset with its transients
                   "plan": str(paths["plan"]), "rig": str(paths["rig"]),
                   "calibration": cal_path,
                   "rig_identity": cfg.identity, "actuators": cfg.actuators,
                   "sensors": cfg.sensors, "repeats": pl.repeats,
                   "n_trials": setup.summary["trials"], "n_passes": len(setup.schedule),
                   "settle": setup.settle.__dict__})
    return Journal.create(jdir, header)


def sweep(rig: Any, calibration: Any, plan: Any, output: str | os.PathLike | None = None, *,
          transients: bool | str | os.PathLike = False, resume: bool = False,
          seed: int | None = None, rig_overrides: dict[str, Any] | None = None,
          progress: Callable[[int, int, str], None] | None = None) -> Sweep:
    """Run the sweep ``plan`` on ``rig`` and return the dataset (paper section 2.2).

    ``rig``: an open GuardedRig (from :func:`scp.open_rig`), or a rig config or its path
    (opened here only if trials remain, a simulator seeded per run). ``calibration``: a
    Calibration or its path. ``output``: the dataset path; the journal is
    ``<output>.journal/`` (``resume`` continues it) and the dataset (and, with
    ``transients`` a path, the transients) are written there at the end. Without
    ``output`` the journal is temporary and nothing is written. ``transients``: record the
    step transients (True or the path to write them to). A rig fault or Ctrl-C vents the
    rig, leaves every finished trial in the journal and is raised."""
    from scp.acquire.journal import journal_dir

    setup = prepare_sweep(rig, calibration, plan, seed)
    cfg, pl = setup.config, setup.plan
    record = transients is not False and transients is not None
    tpath = None if isinstance(transients, bool) or transients is None else Path(transients)
    with tempfile.TemporaryDirectory(prefix="scp-sweep-") as tmp:
        from scp.artefacts import check_output_folder

        out_path = Path(output) if output is not None else Path(tmp) / "dataset.parquet"
        check_output_folder(out_path)   # every output path, before anything is written
        if tpath is not None:
            check_output_folder(tpath)
            if os.path.abspath(tpath) == os.path.abspath(out_path):
                raise InputError(f"{tpath}: is also the dataset's path; write the transients "
                                 "to another file")
        jdir = journal_dir(out_path)
        paths = {"plan": _path_of(pl) if not isinstance(plan, (str, os.PathLike)) else plan,
                 "rig": _path_of(cfg) if not isinstance(rig, (str, os.PathLike)) else rig,
                 "output": None if output is None else out_path}
        if output is not None:   # never over an input, nor another kind (up front)
            from scp.artefacts import check_output

            inputs = {"plan": paths["plan"], "rig": paths["rig"],
                      "calibration": _path_of(setup.calibration)}
            check_output(out_path, "dataset", inputs)
            if tpath is not None:
                check_output(tpath, "transients", inputs)
                _check_transients_free(tpath, out_path)
        journal = _open_journal(setup, jdir, resume, record, paths)
        try:
            return _run(setup, journal, jdir, rig, out_path, output, tpath, transients,
                        record, paths, rig_overrides, progress)
        except OSError as exc:   # a full disk, a permission: one line naming the file
            raise StorageError(f"{exc.filename or jdir}: "
                               f"{(exc.strerror or str(exc)).lower()}; every finished trial "
                               f"is in {jdir}") from None
        finally:
            journal.close()


def _run(setup: SweepSetup, journal: Any, jdir: Path, rig: Any, out_path: Path, output: Any,
         tpath: Path | None, transients: Any, record: bool, paths: dict[str, Any],
         rig_overrides: dict[str, Any] | None,
         progress: Callable[[int, int, str], None] | None) -> Sweep:
    """Run what remains of the schedule and aggregate, the journal held open (and locked)
    throughout, so no other sweep can slip in between."""
    from scp.acquire.plan import format_duration
    from scp.acquire.runner import SweepRunner

    cfg, pl = setup.config, setup.plan
    total = setup.summary["trials"]
    done = journal.done_ids()
    run = journal.n_runs()
    trep = pl.transient_repeats
    wall0 = time.perf_counter()
    remaining = total - len(done)
    stats = None
    if remaining:
        journal.append({"type": "run", "run": run, "started": time.time(),
                        "done_before": len(done)})
        pending_passes = sum(1 for p in setup.schedule
                             if any(t.trial_id not in done for t in p))
        est_trial = pl.est_settle_s + pl.settle.window_s
        state = {"n": 0, "passes_seen": set()}

        def on_trial(rec: dict[str, Any], st: Any) -> None:
            state["n"] += 1
            state["passes_seen"].add(rec["pass_id"])
            left = remaining - state["n"]
            per = st.trial_rig_s / max(st.trials_done, 1) if st.trials_done else est_trial
            vent = st.vent_rig_s / max(st.vents, 1) if st.vents else pl.est_vent_s
            passes_left = max(pending_passes - len(state["passes_seen"]), 0)
            eta = left * per + passes_left * vent
            rig_s = st.trial_rig_s + st.vent_rig_s
            if progress is not None:
                progress(len(done) + state["n"], total,
                         f"rig {format_duration(rig_s)}, rig ETA {format_duration(eta)}, "
                         f"unsettled {st.trials_unsettled}")

        if progress is not None:
            progress(len(done), total, "")
        with _rig_session(rig, cfg, setup.seed, run, rig_overrides) as grig:
            runner = SweepRunner(
                grig, setup.calibration.zero, setup.settle, setup.configs, journal,
                run=run,
                record_transient=(lambda tr: record
                                  and (trep is None or tr.repeat < trep)),
                on_trial=on_trial)
            try:
                runner.run_schedule(setup.schedule, done)
            finally:
                stats = runner.stats
    journal.sync()
    result, counts = _aggregate(setup, journal, record, paths)
    if output is not None:
        result.save(out_path, tpath)
    runs = counts.pop("runs")
    result.summary.update({
        "output": None if output is None else str(out_path),
        "transients": None if tpath is None else str(transients),
        "journal": None if output is None else str(jdir), **counts,
        "wall_time_s": time.perf_counter() - wall0, "runs": runs})
    if stats is not None:
        result.summary["samples_read"] = stats.samples
    return result


class _rig_session:
    """The rig to run on: the open rig given, or the config opened (and vented) here."""

    def __init__(self, rig: Any, cfg: Any, seed: int, run: int,
                 overrides: dict[str, Any] | None) -> None:
        self.rig, self.cfg, self.seed, self.run = rig, cfg, seed, run
        self.overrides = dict(overrides or {})
        self.opened: Any = None

    def __enter__(self) -> Any:
        if hasattr(self.rig, "command"):  # already an open GuardedRig
            return self.rig
        from scp.rig.config import open_rig

        if self.cfg.kind == "sim":
            self.overrides.setdefault("seed", self.seed + RUN_SEED_STRIDE * self.run)
        self.opened = open_rig(self.cfg, **self.overrides)
        return self.opened.__enter__()

    def __exit__(self, *exc: Any) -> None:
        if self.opened is not None:
            self.opened.__exit__(*exc)


def _aggregate(setup: SweepSetup, journal: Any, record: bool, paths: dict[str, Any]
               ) -> tuple[Sweep, dict[str, Any]]:
    """The journal's trials as the dataset (and transients) frames with their metadata, and
    the trial counts."""
    from scp.acquire.aggregate import aggregate_trials, dataset_frame, transients_frame

    cfg, pl = setup.config, setup.plan
    trials = journal.trials()
    agg = aggregate_trials(setup.configs, trials, len(cfg.sensors), pl.outliers)
    frame = dataset_frame(agg, cfg.actuators, cfg.sensors)
    rig_time = float(sum(r["duration_s"] for r in journal.records
                         if r.get("type") in ("trial", "vent")))
    made_from = {k: v for k, v in (("plan", paths["plan"]), ("rig", paths["rig"]),
                                   ("calibration", _path_of(setup.calibration)))
                 if v is not None}
    meta = {
        "inputs": [{"name": a, "unit": "kPa", "min": float(cfg.p_min[i]),
                    "max": float(cfg.p_max[i])} for i, a in enumerate(cfg.actuators)],
        "outputs": [{"name": n.rsplit("_", 1)[0], "unit": n.rsplit("_", 1)[1]}
                    for n in ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")],
        "tip_sensor": cfg.sensors[-1], "sensors": cfg.sensors, "rig": cfg.identity,
        "sweep": {"id": journal.header.get("sweep_id"),
                  "plan": pl.name, "repeats": pl.repeats, "seed": setup.seed,
                  "passes": len(setup.schedule), "trials": len(trials),
                  "trials_unsettled": int(sum(1 for r in trials if not r["settled"])),
                  "rig_time_s": rig_time, "runs": journal.n_runs(),
                  "settle": setup.settle.__dict__, "outliers": pl.outliers.__dict__},
    }
    tframe = transients_frame(journal, cfg.actuators) if record else None
    tmeta = {"inputs": meta["inputs"], "tip_sensor": cfg.sensors[-1], "rig": cfg.identity,
             "sweep": {"id": meta["sweep"]["id"], "plan": pl.name,
                       "dataset": None if paths.get("output") is None
                       else os.path.realpath(paths["output"])}}
    runs = journal.n_runs()
    counts = {
        "trials_done": len(trials), "trials_unsettled": meta["sweep"]["trials_unsettled"],
        "trials_kept": int(agg.n_kept.sum()), "trials_dropped": int(agg.n_dropped.sum()),
        "configurations_settled": int((agg.n_kept > 0).sum()), "rig_time_s": rig_time,
        "runs": runs,
    }
    return Sweep(frame, meta, tframe, tmeta, made_from, dict(setup.summary)), counts
