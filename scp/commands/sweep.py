"""``scp sweep``: acquire quasi-static equilibria over a pressure plan (paper section 2.2).

    scp sweep --rig R --calibration C --plan P -o dataset.parquet
              [--transients transients.parquet] [--resume] [--dry-run] [--seed N] [--json]

Everything that can be refused is refused before anything moves: a plan beyond the rig's
limits (exit 2), a calibration made on another rig (exit 2), an output folder that does
not exist (exit 2), a journal from a different plan/rig/calibration/seed (exit 2). A rig
fault exits 1; Ctrl-C vents the rig and prints the command that resumes the sweep.
"""

from __future__ import annotations

import shlex
import time
from pathlib import Path
from typing import Any

import click
import numpy as np

from scp.errors import InputError, RigFault, StorageError

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": "dataset", "transients": "transients"}

#: seed offset per resumed run, so a resumed simulator draws fresh noise
_RUN_SEED_STRIDE = 1_000_003


def _resume_command(args: dict[str, Any]) -> str:
    parts = ["scp", "sweep", "--rig", str(args["rig"]), "--calibration",
             str(args["calibration"]), "--plan", str(args["plan"]), "-o", str(args["output"])]
    if args.get("transients"):
        parts += ["--transients", str(args["transients"])]
    if args.get("seed") is not None:
        parts += ["--seed", str(args["seed"])]
    parts.append("--resume")
    return " ".join(shlex.quote(p) for p in parts)


def _check_header(jdir: Path, header: dict[str, Any], expect: dict[str, Any]) -> None:
    for key, label in (("plan_sha256", "plan"), ("rig_sha256", "rig config"),
                       ("calibration_sha256", "calibration"), ("seed", "seed"),
                       ("schedule_sha256", "schedule"), ("transients", "--transients setting"),
                       ("configs", "set of configurations")):
        if header.get(key) != expect[key]:
            raise InputError(
                f"{jdir}: this journal was made with a different {label} "
                f"({header.get(key)!r} vs {expect[key]!r}); resume with the original inputs "
                "or delete the journal to start again")


def run_sweep(rig: str, calibration: str | None, plan: str, output: str,
              transients: str | None = None, resume: bool = False, dry_run: bool = False,
              seed: int | None = None, show_progress: bool | None = None,
              rig_overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The whole ``scp sweep`` (returns the JSON summary). See the module docstring."""
    from scp import console
    from scp.acquire.aggregate import plan_summary
    from scp.acquire.journal import Journal, journal_dir, schedule_hash
    from scp.acquire.plan import format_duration, load_plan, order_passes, schedule
    from scp.acquire.runner import resolve_settle
    from scp.rig.config import load_rig_config

    pl = load_plan(plan)
    cfg = load_rig_config(rig)
    cal = None
    if calibration is not None:
        from scp.calibration import Calibration

        cal = Calibration.load(calibration)
        cal.check_rig(cfg)
    elif not dry_run:
        raise InputError("--calibration is required (only --dry-run can do without it)")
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
    out_path = Path(output)
    jdir = journal_dir(out_path)
    total = summary["trials"]

    if dry_run:
        done = 0
        if resume and (jdir / "header.json").exists():
            j = _open_journal(jdir, read_only=True)   # --dry-run reads, never writes
            done = len(j.done_ids())
        summary["trials_done"] = done
        con = console.console()
        from rich.table import Table

        tab = Table(title=f"sweep plan {pl.name} ({plan}) on rig {cfg.name}",
                    title_justify="left", show_header=False)
        tab.add_column("what")
        tab.add_column("value", justify="right")
        tab.add_row("configurations", str(summary["configurations"]))
        tab.add_row("repeats", str(pl.repeats))
        tab.add_row("trials", str(total) + (f" ({done} already in the journal)" if done else ""))
        tab.add_row("passes per repeat (vent cycles)", str(summary["passes_per_repeat"]))
        tab.add_row("passes in all", str(summary["passes"]))
        tab.add_row("configurations per pass", f"{summary['pass_length_min']}"
                    f"-{summary['pass_length_max']}")
        tab.add_row("estimated rig time", format_duration(summary["estimated_rig_time_s"]))
        if settle.derivative_window_s is not None:
            tab.add_row("speed regression window", f"{settle.derivative_window_s:g} s")
        con.print(tab)
        show = min(len(passes), 5)
        for k in range(show):
            seq = " -> ".join("(" + ",".join(f"{v:g}" for v in configs[c]) + ")"
                              for c in passes[k][:4])
            more = f" ... ({len(passes[k])} configurations)" if len(passes[k]) > 4 else ""
            con.print(f"  pass {k}: {seq}{more}")
        if len(passes) > show:
            con.print(f"  ... and {len(passes) - show} more passes per repeat")
        return summary

    if not out_path.parent.exists():
        raise InputError(f"{out_path}: output folder {out_path.parent} does not exist")
    if transients is not None:
        tpath = Path(transients)
        if not tpath.parent.exists():
            raise InputError(f"{tpath}: output folder {tpath.parent} does not exist")
    assert cal is not None
    from scp.artefacts import check_output

    inputs = {"plan": plan, "rig": rig, "calibration": calibration}
    check_output(out_path, "dataset", inputs)
    if transients is not None:
        check_output(transients, "transients", inputs)
    expect = {"plan_sha256": pl.sha256, "rig_sha256": cfg.sha256,
              "calibration_sha256": _sha(calibration), "seed": seed,
              "schedule_sha256": schedule_hash(configs, sched),
              "transients": transients is not None, "configs": configs.tolist()}
    if (jdir / "header.json").exists():
        if not resume:
            raise InputError(f"{jdir}: a sweep journal already exists; add --resume to continue "
                             "it, or delete it to start again")
        journal = _open_journal(jdir)
        try:
            _check_header(jdir, journal.header, expect)
        except BaseException:
            journal.close()
            raise
    else:
        if jdir.exists():
            raise InputError(f"{jdir}: exists but is not a sweep journal; remove it")
        header = dict(expect)
        header.update({"plan": str(plan), "rig": str(rig), "calibration": str(calibration),
                       "rig_identity": cfg.identity, "actuators": cfg.actuators,
                       "sensors": cfg.sensors, "repeats": pl.repeats,
                       "n_trials": total, "n_passes": len(sched),
                       "settle": settle.__dict__})
        journal = Journal.create(jdir, header)

    args = {"rig": rig, "calibration": calibration, "plan": plan, "output": output,
            "transients": transients, "seed": seed if seed != pl.seed else None}
    try:
        return _run_and_write(journal, jdir, args, pl, cfg, cal, settle, configs, sched,
                              summary, rig_overrides, show_progress)
    except OSError as exc:  # a full disk, a permission: one line naming the file
        where = exc.filename or jdir
        raise StorageError(f"{where}: {(exc.strerror or str(exc)).lower()}; every finished "
                           f"trial is in {jdir}; free space and resume with: "
                           f"{_resume_command(args)}") from None
    finally:
        journal.close()


def _open_journal(jdir: Path, read_only: bool = False) -> Any:
    """Open a journal, saying what was repaired (a torn last line) as a warning."""
    import warnings

    from scp import console
    from scp.acquire.journal import Journal

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        j = Journal.open_existing(jdir, read_only=read_only)
    for w in caught:
        console.warn(str(w.message))
    return j


def _run_and_write(journal: Any, jdir: Path, args: dict[str, Any], pl: Any, cfg: Any,
                   cal: Any, settle: Any, configs: np.ndarray, sched: Any,
                   summary: dict[str, Any], rig_overrides: dict[str, Any] | None,
                   show_progress: bool | None) -> dict[str, Any]:
    from scp import console
    from scp.acquire.plan import format_duration
    from scp.acquire.runner import SweepRunner
    from scp.rig.config import open_rig

    seed, total = summary["seed"], summary["trials"]
    transients, out_path = args["transients"], Path(args["output"])
    done = journal.done_ids()
    run = journal.n_runs()
    trep = pl.transient_repeats
    wall0 = time.perf_counter()
    remaining = total - len(done)
    interrupted: BaseException | None = None
    stats = None
    if remaining:
        journal.append({"type": "run", "run": run, "started": time.time(),
                        "done_before": len(done)})
        overrides = dict(rig_overrides or {})
        if cfg.kind == "sim":
            overrides.setdefault("seed", seed + _RUN_SEED_STRIDE * run)
        pending_passes = sum(1 for p in sched if any(t.trial_id not in done for t in p))
        try:
            with console.progress(show_progress) as prog:
                task = prog.add_task(f"sweep {pl.name}", total=total, completed=len(done),
                                     status="")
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
                    prog.update(task, advance=1, status=f"rig {format_duration(rig_s)}, "
                                f"rig ETA {format_duration(eta)}, unsettled "
                                f"{st.trials_unsettled}")

                with open_rig(cfg, **overrides) as grig:
                    runner = SweepRunner(
                        grig, cal.zero, settle, configs, journal, run=run,
                        record_transient=(lambda tr: transients is not None
                                          and (trep is None or tr.repeat < trep)),
                        on_trial=on_trial)
                    try:
                        runner.run_schedule(sched, done)
                    finally:
                        stats = runner.stats
        except KeyboardInterrupt as exc:
            interrupted = exc
        except RigFault as exc:
            interrupted = exc
        if interrupted is not None:
            journal.close()
            from rich.markup import escape

            n_done = len(journal.done_ids())
            console.warn(escape(f"stopped after {n_done} of {total} trials; the rig was vented "
                                f"and every finished trial is in {jdir}. Resume with:\n  "
                                f"{_resume_command(args)}"))
            raise interrupted

    # ------------------------------------------------------------ aggregate
    from scp.acquire.aggregate import aggregate_trials, dataset_frame, transients_frame
    from scp.artefacts import write_parquet, written_together

    journal.sync()
    trials = journal.trials()
    agg = aggregate_trials(configs, trials, len(cfg.sensors), pl.outliers)
    frame = dataset_frame(agg, cfg.actuators, cfg.sensors)
    rig_time = float(sum(r["duration_s"] for r in journal.records
                         if r.get("type") in ("trial", "vent")))
    inputs = {"plan": args["plan"], "rig": args["rig"], "calibration": args["calibration"]}
    meta = {
        "inputs": [{"name": a, "unit": "kPa", "min": float(cfg.p_min[i]),
                    "max": float(cfg.p_max[i])} for i, a in enumerate(cfg.actuators)],
        "outputs": [{"name": n.rsplit("_", 1)[0], "unit": n.rsplit("_", 1)[1]}
                    for n in ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")],
        "tip_sensor": cfg.sensors[-1], "sensors": cfg.sensors, "rig": cfg.identity,
        "sweep": {"plan": pl.name, "repeats": pl.repeats, "seed": seed,
                  "passes": len(sched), "trials": len(trials),
                  "trials_unsettled": int(sum(1 for r in trials if not r["settled"])),
                  "rig_time_s": rig_time, "runs": journal.n_runs(),
                  "settle": settle.__dict__, "outliers": pl.outliers.__dict__},
    }
    with written_together():   # the dataset and its transients appear together, or neither
        write_parquet(out_path, "dataset", frame, inputs=inputs, meta=meta)
        if transients is not None:
            tf = transients_frame(journal, cfg.actuators)
            write_parquet(transients, "transients", tf, inputs=inputs,
                          meta={"inputs": meta["inputs"], "tip_sensor": cfg.sensors[-1],
                                "rig": cfg.identity})
    wall = time.perf_counter() - wall0
    summary.update({
        "output": str(out_path), "transients": transients, "journal": str(jdir),
        "trials_done": len(trials), "trials_unsettled": meta["sweep"]["trials_unsettled"],
        "trials_kept": int(agg.n_kept.sum()), "trials_dropped": int(agg.n_dropped.sum()),
        "configurations_settled": int((agg.n_kept > 0).sum()), "rig_time_s": rig_time,
        "wall_time_s": wall, "runs": journal.n_runs(),
    })
    if stats is not None:
        summary["samples_read"] = stats.samples
    return summary


def _sha(path: str | None) -> str | None:
    from scp.artefacts import sha256_file

    return None if path is None else sha256_file(path)


def _print_summary(s: dict[str, Any]) -> None:
    from scp import console
    from scp.acquire.plan import format_duration

    console.info(
        f"[green]wrote[/green] {s['output']}: {s['configurations']} configurations, "
        f"{s['trials_done']} trials ({s['trials_kept']} kept, {s['trials_dropped']} dropped, "
        f"{s['trials_unsettled']} unsettled), rig time {format_duration(s['rig_time_s'])}, "
        f"wall {s['wall_time_s']:.1f} s")
    if s.get("transients"):
        console.info(f"[green]wrote[/green] {s['transients']}")


@click.command("sweep")
@click.option("--rig", "rig", required=True, type=click.Path(dir_okay=False),
              help="Rig config YAML (configs/rigs/sim.yaml).")
@click.option("--calibration", "calibration", type=click.Path(dir_okay=False),
              help="Calibration from `scp calibrate` on this rig.")
@click.option("--plan", "plan", required=True, type=click.Path(dir_okay=False),
              help="Sweep plan YAML (configs/sweeps/*.yaml).")
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False),
              help="Dataset Parquet to write.")
@click.option("--transients", "transients", type=click.Path(dir_okay=False),
              help="Also write the step transients (for transfer-function fits).")
@click.option("--resume", is_flag=True, help="Continue the sweep in <output>.journal/.")
@click.option("--dry-run", is_flag=True, help="Print passes, trials and rig time; move nothing.")
@click.option("--seed", type=click.IntRange(min=0), default=None,
              help="Seed for random designs, pass order and the simulator (default: plan's).")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def command(rig: str, calibration: str | None, plan: str, output: str, transients: str | None,
            resume: bool, dry_run: bool, seed: int | None, as_json: bool) -> None:
    """Acquire quasi-static equilibria over a pressure plan, in monotonic passes."""
    from scp import console

    summary = run_sweep(rig, calibration, plan, output, transients=transients, resume=resume,
                        dry_run=dry_run, seed=seed)
    if as_json:
        console.emit_json(_jsonable(summary))
    elif not dry_run:
        _print_summary(summary)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj
