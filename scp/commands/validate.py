"""``scp validate``: command solved pressures, measure, and report the error.

    scp validate --rig R --calibration C --model M (--targets T | --random N | --grid xy)
                 -o validation.parquet [--seed N] [--mode least-norm|sparse|centred] [--json]
    scp validate --model M --dataset D -o validation.parquet        # model only, no rig

Writes the per-target Parquet, a YAML summary beside it (same name, .yaml) and a PNG report
(same name, .png). Everything that can be refused is refused before the rig moves: a model
whose inputs are not the rig's actuators, targets in the wrong units or dimension, a
calibration from another rig.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from scp.commands import epilog, flags, output_path, rig_option
from scp.errors import InputError

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": "validation"}


def _siblings(output: str) -> tuple[Path, Path, Path]:
    out = Path(output)
    if out.suffix.lower() != ".parquet":
        raise InputError(f"-o {output}: the validation table is a .parquet file")
    if not out.parent.exists():
        raise InputError(f"-o {output}: folder {out.parent} does not exist")
    from scp.artefacts import check_output

    yaml_path, png_path = out.with_suffix(".yaml"), out.with_suffix(".png")
    check_output(yaml_path, "validation-summary")   # never over an input, checked up front
    check_output(png_path, None)
    return out, yaml_path, png_path


def _print_summary(summary: dict[str, Any], title: str,
                   first: str = "measured - target") -> None:
    from rich.table import Table

    from scp.console import console

    rows = [(first, summary.get("error")),
            ("truth - target", summary.get("truth_error")),
            ("model (predicted - truth)", summary.get("model_error")),
            ("tracker (measured - truth)", summary.get("measurement_error"))]
    tab = Table(title=title, title_justify="left")
    for col in ("3-D error [mm]", "mean", "RMS", "95 %", "max", "within 1 mm"):
        tab.add_column(col, justify="right" if col != "3-D error [mm]" else "left")
    for name, st in rows:
        if not st or "3d" not in st:
            continue
        d = st["3d"]
        tab.add_row(name, f"{d['mean']:.3f}", f"{d['rms']:.3f}", f"{d['p95']:.3f}",
                    f"{d['max']:.3f}", f"{100 * st['within_1mm']:.0f} %")
    con = console()
    con.print(tab)
    unc = summary.get("uncertainty")
    if unc:
        con.print(f"errors within 2 predicted sigma: {100 * unc['within_2sigma']:.1f} % of "
                  f"{unc['count']} x {len(unc['per_axis'])} axis values (" + ", ".join(
                      f"{k} {100 * v:.0f} %" for k, v in unc["per_axis"].items())
                  + f"); every axis within: {100 * unc['all_axes_within_2sigma']:.0f} %")
    extra = [f"{summary['targets']} targets"]
    if summary.get("extrapolating"):
        extra.append(f"{summary['extrapolating']} extrapolating (outside the model's data)")
    if "reachable" in summary:
        apart = ("counted apart" if summary.get("unreachable_measured", 0)
                 or not summary["unreachable"] else "reported, not commanded")
        extra.append(f"{summary['reachable']} reachable, {summary['unreachable']} unreachable "
                     f"({apart})")
    if summary.get("unsettled"):
        extra.append(f"{summary['unsettled']} never settled (left out)")
    con.print("; ".join(extra))


def _model_only(model_path: str, dataset: str, output: str, as_json: bool, plot: bool) -> None:
    from scp.commands import collect_warnings
    from scp.validate import validate_dataset

    out, yaml_path, png_path = _siblings(output)
    with collect_warnings() as notes:    # e.g. in-sample: the model was fitted to it
        result = validate_dataset(model_path, dataset)
    if notes:
        result.summary["warnings"] = list(notes)
    result.save(out, yaml_path, png_path if plot else None)
    if as_json:                          # the notes are in the JSON, stderr stays quiet
        from scp.console import emit_json

        emit_json(result.summary)
    else:
        from rich.markup import escape

        from scp import console

        for note in notes:
            console.warn(escape(note))
        _print_summary(result.summary, f"model-only validation on {dataset}",
                       first="predicted - measured")


def _run(rig: str, calibration: str, model_path: str, output: str, targets: str | None,
         random_n: int | None, grid: str | None, grid_size: int, at: float | None,
         seed: int | None, mode: str, plan: str | None, plot: bool,
         closest: bool = False, quiet: bool = False,
         workspace: str | None = None) -> dict[str, Any]:
    from scp import console
    from scp.targets import GridTargets, RandomTargets
    from scp.validate import validate

    out, yaml_path, png_path = _siblings(output)
    chosen = [x is not None for x in (targets, random_n, grid)]
    if sum(chosen) != 1:
        raise InputError("give exactly one of --targets FILE, --random N or --grid PLANE")
    seed0 = 0 if seed is None else int(seed)
    spec: Any = targets if targets is not None else (
        RandomTargets(random_n, seed0, workspace) if random_n is not None
        else GridTargets(grid, grid_size, at, seed0))
    with flags(random="--random", grid="--grid", grid_size="--grid-size", at="--at",
               seed="--seed", closest="--closest"), \
            console.progress_callback("solving", False if quiet else None) as solving, \
            console.progress_callback("validating", False if quiet else None,
                                      transient=False) as measuring:
        result = validate(rig, calibration, model_path, spec, mode=mode, plan=plan, seed=seed,
                          progress=measuring, solve_progress=solving, closest=closest)
    result.save(out, yaml_path, png_path if plot else None)
    if not quiet:
        console.console().print(f"wrote {out}, {yaml_path}" + (f", {png_path}" if plot else ""))
    return result.summary


@click.command("validate", epilog=epilog(
    "scp validate --rig configs/rigs/sim.yaml --calibration out/calibration.yaml \\",
    "    --model out/model.yaml --random 40 --seed 1 -o out/validation.parquet",
    "scp validate --rig R --calibration C --model M --grid xy --grid-size 9 -o grid.parquet",
    "scp validate --model M --dataset held-out.parquet -o check.parquet   # no rig"))
@rig_option(required=False)
@click.option("--calibration", type=click.Path(dir_okay=False),
              help="Calibration from `scp calibrate` on this rig.")
@click.option("--model", "model_path", required=True, type=click.Path(dir_okay=False),
              help="Model artefact from `scp identify`.")
@click.option("--targets", type=click.Path(dir_okay=False), help="Targets: YAML, CSV, Parquet.")
@click.option("--random", "random_n", type=int, help="N random targets the model can reach.")
@click.option("--workspace", "workspace_path", type=click.Path(dir_okay=False),
              help="With --random: draw the targets from this `scp workspace` table.")
@click.option("--grid", type=click.Choice(["xy", "xz", "yz"]),
              help="A grid over a plane of the workspace.")
@click.option("--grid-size", type=int, default=7, show_default=True,
              help="Grid points per side.")
@click.option("--at", type=float, help="The grid plane's third coordinate (default: mean).")
@click.option("--dataset", type=click.Path(dir_okay=False),
              help="Model-only validation on a dataset (no rig); held out only if the "
                   "model was not fitted to it (a warning says when it was).")
@click.option("--plan", type=click.Path(dir_okay=False),
              help="Take the settling thresholds from this sweep plan.")
@click.option("--mode", type=click.Choice(["least-norm", "sparse", "centred"]),
              default="least-norm", show_default=True,
              help="Which minimiser `scp solve` returns when several exist: least pressure "
                   "norm, fewest energised actuators, or nearest the middle of the range.")
@click.option("--seed", type=int, help="Seed of the simulated rig and of random targets.")
@click.option("-o", "--output", required=True,
              type=output_path(".parquet", what="the validation table"),
              help="validation.parquet (summary .yaml and report .png beside it).")
@click.option("--closest", is_flag=True,
              help="Also measure unreachable targets, at their closest reachable point.")
@click.option("--no-plot", is_flag=True, help="Skip the PNG report.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def command(rig, calibration, model_path, targets, random_n, workspace_path, grid, grid_size,
            at, dataset, plan, mode, seed, output, closest, no_plot, as_json):
    """Validate a model: solve, command, measure, and report the error per target."""
    if dataset is not None:
        if rig or calibration or targets or random_n or grid:
            raise InputError("--dataset is model-only: give it without --rig, --calibration "
                             "or targets")
        _model_only(model_path, dataset, output, as_json, not no_plot)
        return
    if rig is None or calibration is None:
        raise InputError("--rig and --calibration are required (or --dataset for a model-only "
                         "check)")
    if workspace_path is not None and random_n is None:
        raise InputError("--workspace draws --random N targets: give --random N with it")
    summary = _run(rig, calibration, model_path, output, targets, random_n, grid, grid_size, at,
                   seed, mode, plan, not no_plot, closest, quiet=as_json,
                   workspace=workspace_path)
    if as_json:
        from scp.console import emit_json

        emit_json(summary)
    else:
        _print_summary(summary, f"validation on {summary['rig']} ({summary['mode']})")
