"""``scp sweep``: acquire quasi-static equilibria over a pressure plan (paper section 2.2).

    scp sweep --rig R --calibration C --plan P -o dataset.parquet
              [--transients transients.parquet] [--resume] [--dry-run] [--seed N] [--json]

Everything that can be refused is refused before anything moves: a plan beyond the rig's
limits (exit 2), a calibration made on another rig (exit 2), an output folder that does
not exist (exit 2), a journal from a different plan/rig/calibration/seed (exit 2). A rig
fault exits 1; Ctrl-C vents the rig and prints the command that resumes the sweep.
"""

from __future__ import annotations

import json
import shlex
from typing import Any

import click
import numpy as np

from scp.commands import collect_warnings, epilog, flags, output_path, rig_option
from scp.errors import RigFault, StorageError

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": "dataset", "transients": "transients"}


def _resume_command(args: dict[str, Any]) -> str:
    parts = ["scp", "sweep", "--rig", str(args["rig"]), "--calibration",
             str(args["calibration"]), "--plan", str(args["plan"]), "-o", str(args["output"])]
    if args.get("transients"):
        parts += ["--transients", str(args["transients"])]
    if args.get("seed") is not None:
        parts += ["--seed", str(args["seed"])]
    parts.append("--resume")
    return " ".join(shlex.quote(p) for p in parts)


def _dry_run(rig: str, calibration: str | None, plan: str, output: str, resume: bool,
             seed: int | None, quiet: bool = False) -> dict[str, Any]:
    """Print the passes, trials and rig time of the sweep; move nothing."""
    from rich.table import Table

    from scp import console
    from scp.acquire.journal import journal_dir
    from scp.acquire.plan import format_duration
    from scp.acquire.session import prepare_sweep, trials_in_journal

    with flags(calibration="--calibration"):
        setup = prepare_sweep(rig, calibration, plan, seed, dry_run=True)
    pl, cfg, summary, configs, passes = (setup.plan, setup.config, setup.summary,
                                         setup.configs, setup.passes)
    with collect_warnings() as notes:   # --dry-run only reads the journal
        done = trials_in_journal(journal_dir(output)) if resume else 0
    for note in notes:
        console.warn(note)
    summary["trials_done"] = done
    if quiet:  # --json: the summary goes to stdout, nothing to stderr
        return summary
    tab = Table(title=f"sweep plan {pl.name} ({plan}) on rig {cfg.name}",
                title_justify="left", show_header=False)
    tab.add_column("what")
    tab.add_column("value", justify="right")
    tab.add_row("configurations", str(summary["configurations"]))
    tab.add_row("repeats", str(pl.repeats))
    tab.add_row("trials", str(summary["trials"])
                + (f" ({done} already in the journal)" if done else ""))
    tab.add_row("passes per repeat (vent cycles)", str(summary["passes_per_repeat"]))
    tab.add_row("passes in all", str(summary["passes"]))
    tab.add_row("configurations per pass", f"{summary['pass_length_min']}"
                f"-{summary['pass_length_max']}")
    tab.add_row("estimated rig time", format_duration(summary["estimated_rig_time_s"]))
    if setup.settle.derivative_window_s is not None:
        tab.add_row("speed regression window", f"{setup.settle.derivative_window_s:g} s")
    con = console.report_console()  # the schedule is --dry-run's result: stdout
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


def _run(rig: str, calibration: str | None, plan: str, output: str, transients: str | None,
         resume: bool, seed: int | None, quiet: bool = False) -> dict[str, Any]:
    """Run the sweep with a progress bar; on Ctrl-C or a rig fault, say how to resume."""
    from rich.markup import escape

    from scp import console
    from scp.acquire.journal import journal_dir
    from scp.acquire.plan import load_plan
    from scp.acquire.session import sweep, trials_in_journal

    pl = load_plan(plan)
    args = {"rig": rig, "calibration": calibration, "plan": plan, "output": output,
            "transients": transients,
            "seed": seed if seed is not None and seed != pl.seed else None}
    notes: list[str] = []
    try:
        with flags(calibration="--calibration", dry_run="--dry-run", transients="--transients",
                   resume="--resume"), collect_warnings() as notes, \
                console.progress_callback(f"sweep {pl.name}", False if quiet else None,
                                          transient=False) as bar:
            result = sweep(rig, calibration, pl, output, transients=transients or False,
                           resume=resume, seed=seed, progress=bar)
    except StorageError as exc:      # a full disk: the file, then how to resume
        raise StorageError(f"{exc}; free space and resume with: {_resume_command(args)}"
                           ) from None
    except (KeyboardInterrupt, RigFault):
        jdir = journal_dir(output)
        if (jdir / "header.json").exists():
            total = json.loads((jdir / "header.json").read_text())["n_trials"]
            console.warn(escape(f"stopped after {trials_in_journal(jdir)} of {total} trials; "
                                f"the rig was vented and every finished trial is in {jdir}. "
                                f"Resume with:\n  {_resume_command(args)}"))
        raise
    finally:
        for note in notes:   # e.g. a torn last journal line, discarded
            console.warn(escape(note))
    return result.summary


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


@click.command("sweep", epilog=epilog(
    "scp sweep --rig configs/rigs/sim.yaml --calibration out/calibration.yaml \\",
    "    --plan configs/sweeps/demo.yaml --transients out/transients.parquet \\",
    "    -o out/dataset.parquet",
    "scp sweep --rig configs/rigs/sim.yaml --plan configs/sweeps/lhs.yaml --dry-run -o x.parquet",
    "scp sweep ... -o out/dataset.parquet --resume     # after Ctrl-C: the journal resumes"))
@rig_option()
@click.option("--calibration", "calibration", type=click.Path(dir_okay=False),
              help="Calibration from `scp calibrate` on this rig.")
@click.option("--plan", "plan", required=True, type=click.Path(dir_okay=False),
              help="Sweep plan YAML (configs/sweeps/*.yaml).")
@click.option("-o", "--output", "output", required=True,
              type=output_path(".parquet", what="a dataset"), help="Dataset Parquet to write.")
@click.option("--transients", "transients", type=output_path(".parquet", what="transients"),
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

    if dry_run:
        summary = _dry_run(rig, calibration, plan, output, resume, seed, quiet=as_json)
    else:
        summary = _run(rig, calibration, plan, output, transients, resume, seed,
                       quiet=as_json)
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
