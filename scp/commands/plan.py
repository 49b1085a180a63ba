"""``scp plan``: write the sweep plan that teaches the model most per rig second.

    scp plan --rig R --space-filling N [--method sobol|lhs] -o plan.yaml
    scp plan --rig R --from MODEL [--dataset D ...] --n N [--pool-from workspace|box] -o plan.yaml
    scp plan --rig R --from MODEL --targets T.csv [--n N] [--dataset D ...] -o plan.yaml

Parses, loads the rig (its actuator limits), the model, datasets and targets, calls
:mod:`scp.acquire.design` and writes an ``scp.plan/1`` plan (a ``list`` design whose
``reasons`` say why each configuration was chosen) that ``scp sweep --plan`` runs. Everything
is checked before the file is written: a bad option or input is one line, exit 2, and no file.
"""

from __future__ import annotations

from typing import Any

import click

from scp.commands import epilog, output_path, rig_option

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": "plan"}


def _mode(space_filling: int | None, model: str | None, n: int | None,
          targets: str | None, datasets: tuple[str, ...], method: str | None,
          pool_from: str | None = None, box_share: float | None = None) -> str:
    from scp.errors import InputError

    if (space_filling is None) == (model is None):
        raise InputError("give one of --space-filling N or --from MODEL")
    if space_filling is not None:
        for flag, given in (("--n", n), ("--targets", targets), ("--dataset", datasets),
                            ("--pool-from", pool_from), ("--box-share", box_share)):
            if given:
                raise InputError(f"{flag} is for --from MODEL, not --space-filling")
        return "space-filling"
    if method is not None:
        raise InputError("--method is for --space-filling")
    if targets is not None:
        for flag, given in (("--pool-from", pool_from), ("--box-share", box_share)):
            if given is not None:
                raise InputError(f"{flag} is for --from MODEL --n N, not --targets (a "
                                 "task-aware plan's candidates are about the targets' "
                                 "solutions)")
        return "targets"
    if box_share is not None and pool_from == "box":
        raise InputError("--box-share is for --pool-from workspace (a box pool is all box)")
    if n is None:
        raise InputError("--from MODEL needs --n N (the next N configurations where it is "
                         "least sure) or --targets FILE")
    return "uncertain"


def _known(datasets: tuple[str, ...], model: Any) -> Any:
    """The configurations of the datasets (already measured; settled or not, a tried one is
    not worth planning again), checked against the model's inputs."""
    import numpy as np

    from scp.artefacts import read_parquet, require_columns
    from scp.errors import InputError
    from scp.model import parse_channels

    if not datasets:
        return None
    rows = []
    for path in datasets:
        frame, meta = read_parquet(path, "dataset")
        inputs = parse_channels(meta, path, "inputs", True, "metadata field")
        names = [c.name for c in inputs]
        if names != model.input_names:
            raise InputError(f"{path}: inputs {names} are not the model's {model.input_names}")
        require_columns(frame, [c.column for c in inputs], path)
        rows.append(frame[[c.column for c in inputs]].to_numpy(dtype=float))
    return np.vstack(rows)


def build_plan(rig: str, output: str, space_filling: int | None, method: str | None,
               model_path: str | None, datasets: tuple[str, ...], n: int | None,
               targets: str | None, seed: int, repeats: int, round_kpa: float | None,
               pool: int, spread: float, template: str | None, name: str | None,
               pool_from: str | None = None, box_share: float | None = None
               ) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(plan body, made_from, summary): everything checked, nothing written."""
    from pathlib import Path

    from scp.acquire import design as dz
    from scp.acquire.plan import Plan, estimate_rig_time, format_duration, load_plan
    from scp.artefacts import read_yaml
    from scp.rig.config import load_rig_config

    mode = _mode(space_filling, model_path, n, targets, datasets, method, pool_from, box_share)
    cfg = load_rig_config(rig)
    lo, hi = cfg.p_min, cfg.p_max
    made_from: dict[str, Any] = {"rig": rig}
    model = None
    if model_path is not None:
        from scp.model import load_model
        from scp.validate import check_model_fits_rig

        model = load_model(model_path)
        lo, hi = check_model_fits_rig(model, cfg.actuators, cfg.p_min, cfg.p_max, model_path)
        made_from["model"] = model_path
        for k, path in enumerate(datasets):
            made_from["dataset" if k == 0 else f"dataset_{k + 1}"] = path
    tpl_plan, tpl_doc = None, None
    if template is not None:
        tpl_plan, tpl_doc = load_plan(template), read_yaml(template, "plan")
        made_from["template"] = template
    if mode == "space-filling":
        des = dz.space_filling(lo, hi, space_filling, seed, method or "sobol", round_kpa)
        what = f"{len(des)} space-filling configurations ({des.method}, seed {seed})"
    elif mode == "uncertain":
        pool_from = pool_from or dz.DEFAULT_POOL_FROM
        des = dz.most_uncertain(model, lo, hi, n, seed, known=_known(datasets, model),
                                pool=pool, pool_from=pool_from, box_share=box_share or 0.0,
                                spread=spread, round_kpa=round_kpa)
        among = ("Sobol candidates over the box" if pool_from == "box" else
                 "candidates where the solver goes for the model's workspace targets"
                 + (f", {box_share:g} of them from the box" if box_share else ""))
        what = (f"the {len(des)} configurations where {Path(model_path).name} is least sure "
                f"(greedy variance reduction over {des.info['pool']} {among}, "
                f"spread {spread:g} of the box, seed {seed})")
    else:
        from scp.targets import load_targets

        T, names = load_targets(targets, model.outputs)
        made_from["targets"] = targets
        des = dz.task_aware(model, T, lo, hi, n, seed, names=names,
                            known=_known(datasets, model), spread=spread, round_kpa=round_kpa)
        what = (f"{len(des)} configurations around the pressures {Path(model_path).name} "
                f"needs for the {len(T)} targets of {Path(targets).name}, jittered by its "
                f"predicted std (seed {seed})")
    des, n_passes = dz.in_pass_order(des)
    plan_name = name or Path(output).stem
    est_plan = tpl_plan or Plan(path=Path(output), name=plan_name, designs=[])
    trials = len(des) * repeats
    rig_s = estimate_rig_time(trials, n_passes * repeats, est_plan)
    description = (f"written by scp plan: {what}; {repeats} repeats, {n_passes} monotonic "
                   f"passes per repeat, about {format_duration(rig_s)} of rig time "
                   "(estimate). Each configuration's reason is in design.reasons.")
    body = dz.plan_document(des, cfg.actuators, name=plan_name, repeats=repeats, seed=seed,
                            description=description, template=tpl_doc)
    # the plan as scp sweep will read it: the same checks, before anything is written
    check = Plan(path=Path(output), name=plan_name, designs=[body["design"]], repeats=repeats)
    check.configurations(cfg.actuators, cfg.p_min, cfg.p_max)
    summary = {"plan": output, "mode": mode, "method": des.method,
               "configurations": len(des), "repeats": repeats, "trials": trials,
               "passes_per_repeat": n_passes, "estimated_rig_time_s": round(rig_s, 1),
               "limits": {"min": lo.tolist(), "max": hi.tolist()}, **des.info}
    return body, made_from, summary


def _print(summary: dict[str, Any], body: dict[str, Any]) -> None:
    from rich.markup import escape
    from rich.table import Table

    from scp import console
    from scp.acquire.plan import format_duration

    tab = Table(title=f"plan {body['name']}: {escape(summary['method'])}", title_justify="left",
                show_header=False)
    tab.add_column("what")
    tab.add_column("value", justify="right")
    tab.add_row("configurations", str(summary["configurations"]))
    tab.add_row("repeats", str(summary["repeats"]))
    tab.add_row("passes per repeat (vent cycles)", str(summary["passes_per_repeat"]))
    tab.add_row("estimated rig time", format_duration(summary["estimated_rig_time_s"]))
    std = summary.get("predicted_std")
    if std:
        for key, v in std.items():
            if key != "unit":
                tab.add_row(f"predicted std, {key.replace('_', ' ')}",
                            f"{v:.3g} {std['unit']}")
    con = console.console()
    con.print(tab)
    reasons = body["design"]["reasons"]
    for r in reasons[:3]:
        con.print(escape(f"  {r}"))
    if len(reasons) > 3:
        con.print(f"  ... ({len(reasons)} reasons in design.reasons)")
    console.info(f"[green]wrote[/green] {escape(summary['plan'])}")


@click.command("plan", epilog=epilog(
    "scp plan --rig configs/rigs/sim.yaml --space-filling 100 -o out/plan0.yaml",
    "scp plan --rig configs/rigs/sim.yaml --from out/model.yaml --dataset out/d0.parquet \\",
    "    --n 100 -o out/plan1.yaml",
    "scp plan --rig configs/rigs/sim.yaml --from out/model.yaml \\",
    "    --targets configs/targets/demo.csv --n 20 -o out/task.yaml",
    "scp sweep --rig configs/rigs/sim.yaml --plan out/plan1.yaml --dry-run -o x.parquet"))
@rig_option()
@click.option("--space-filling", "space_filling", type=click.IntRange(min=1), metavar="N",
              help="N space-filling configurations over the rig's actuator box (a start).")
@click.option("--method", type=click.Choice(["sobol", "lhs"]), default=None,
              help="Space-filling design: scrambled Sobol (default) or maximin Latin "
                   "hypercube.")
@click.option("--from", "model_path", type=click.Path(dir_okay=False), metavar="MODEL",
              help="Plan from this model's predictive std (scp identify's model).")
@click.option("--dataset", "datasets", multiple=True, type=click.Path(dir_okay=False),
              help="A dataset already measured (repeatable): its configurations count as "
                   "known, so the plan looks elsewhere.")
@click.option("--n", "n", type=click.IntRange(min=1), default=None,
              help="How many configurations (with --targets: default one per target).")
@click.option("--targets", type=click.Path(dir_okay=False),
              help="Targets the model will be asked for (CSV, YAML or Parquet): plan around "
                   "the pressures they need.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the design (and of the plan file).")
@click.option("--repeats", type=click.IntRange(min=1), default=3, show_default=True,
              help="Trials per configuration in the sweep.")
@click.option("--round-kpa", "round_kpa", type=click.FloatRange(min=0, min_open=True),
              default=1.0, show_default=True,
              help="Round every pressure to a multiple of this (then clip to the limits).")
@click.option("--pool", type=click.IntRange(min=1), default=4096, show_default=True,
              help="Candidates scored by the model (--from --n).")
@click.option("--pool-from", "pool_from", type=click.Choice(["workspace", "box"]),
              default=None,
              help="Where the candidates of --from --n are: workspace (default), where the "
                   "model's solver goes for targets across its workspace; box, a Sobol pool "
                   "over the whole input box.")
@click.option("--box-share", "box_share", type=click.FloatRange(0, 1), default=None,
              metavar="F",
              help="With --pool-from workspace: this share of the pool (0-1) from the box.")
@click.option("--spread", type=click.FloatRange(min=0, max=10, min_open=True), default=0.2,
              show_default=True,
              help="Correlation length of the selection, a fraction of the box per input: "
                   "larger spreads the batch more.")
@click.option("--template", type=click.Path(dir_okay=False), metavar="PLAN",
              help="Copy settle, outliers, order, transients and estimate from this plan.")
@click.option("--name", default=None, help="The plan's name (default: the output's stem).")
@click.option("-o", "--output", "output", required=True,
              type=output_path(".yaml", ".yml", what="a plan"), help="Plan YAML to write.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def command(rig: str, space_filling: int | None, method: str | None, model_path: str | None,
            datasets: tuple[str, ...], n: int | None, targets: str | None, seed: int,
            repeats: int, round_kpa: float, pool: int, pool_from: str | None,
            box_share: float | None, spread: float, template: str | None,
            name: str | None, output: str, as_json: bool) -> None:
    """Write a sweep plan: space-filling, where a model is least sure, or where targets
    need it."""
    from rich.markup import escape

    from scp import console
    from scp.artefacts import write_yaml
    from scp.commands import collect_warnings, flags

    with flags(n="--n", pool="--pool", pool_from="--pool-from", box_share="--box-share",
               spread="--spread", round_kpa="--round-kpa",
               method="--method", repeats="--repeats", model="--from"), \
            collect_warnings() as notes:
        body, made_from, summary = build_plan(
            rig, output, space_filling, method, model_path, datasets, n, targets, seed,
            repeats, round_kpa, pool, spread, template, name, pool_from, box_share)
    write_yaml(output, "plan", body, inputs=made_from)
    if as_json:
        console.emit_json(summary)
        return
    for w in notes:
        console.warn(escape(w))
    _print(summary, body)
