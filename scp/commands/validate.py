"""``scp validate``: command solved pressures, measure, and report the error.

    scp validate --rig R --calibration C --model M (--targets T | --random N | --grid xy)
                 -o validation.parquet [--seed N] [--mode least-norm|sparse] [--json]
    scp validate --model M --dataset D -o validation.parquet        # model only, no rig

Writes the per-target Parquet, a YAML summary beside it (same name, .yaml) and a PNG report
(same name, .png). Everything that can be refused is refused before the rig moves: a model
whose inputs are not the rig's actuators, targets in the wrong units or dimension, a
calibration from another rig.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import click
import numpy as np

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
    extra = [f"{summary['targets']} targets"]
    if "reachable" in summary:
        apart = ("counted apart" if summary.get("unreachable_measured", 0)
                 or not summary["unreachable"] else "reported, not commanded")
        extra.append(f"{summary['reachable']} reachable, {summary['unreachable']} unreachable "
                     f"({apart})")
    if summary.get("unsettled"):
        extra.append(f"{summary['unsettled']} never settled (left out)")
    con.print("; ".join(extra))


def _write_outputs(frame, summary, out, yaml_path, png_path, inputs, png_args, plot) -> None:
    from scp.artefacts import write_parquet, write_yaml

    write_parquet(out, "validation", frame, inputs=inputs)
    if plot:
        from scp.report import validation_png

        validation_png(png_path, **png_args)
        summary["report_png"] = str(png_path)
    summary["table"] = str(out)
    write_yaml(yaml_path, "validation-summary", {"summary": summary}, inputs=inputs)


def _model_only(model_path: str, dataset: str, output: str, as_json: bool, plot: bool) -> None:
    from scp.artefacts import read_parquet
    from scp.identify.affine import point_errors, predict_dataset
    from scp.model import load_model
    from scp.validate import error_stats

    out, yaml_path, png_path = _siblings(output)
    model = load_model(model_path)
    frame, _ = read_parquet(dataset, "dataset")
    if "n_kept" in frame.columns:
        frame = frame.loc[frame["n_kept"].to_numpy() > 0]
    errs = point_errors(model, frame, str(dataset))
    pred = predict_dataset(model, frame, str(dataset))
    cols = [ch.column for ch in model.outputs if f"{ch.column}_err" in errs.columns]
    names = [c.split("_")[0] for c in cols]
    measured = frame[cols].to_numpy(dtype=float)
    predicted = pred[cols].to_numpy(dtype=float)
    table = frame[[ch.column for ch in model.inputs]].reset_index(drop=True).copy()
    for j, c in enumerate(cols):
        table[f"measured_{c}"] = measured[:, j]
        table[f"predicted_{c}"] = predicted[:, j]
        table[f"error_{c}"] = predicted[:, j] - measured[:, j]
    table["error_3d_mm"] = np.linalg.norm(predicted - measured, axis=1)
    summary = {"kind": "model-only", "targets": int(len(table)),
               "error": error_stats(predicted - measured, names)}
    inputs = {"model": model_path, "dataset": dataset}
    png_args = dict(target=measured, achieved=predicted, truth=None,
                    reachable=np.ones(len(table), dtype=bool), summary=summary,
                    title=f"model {Path(model_path).name} on {Path(dataset).name}",
                    achieved_label="predicted")
    _write_outputs(table, summary, out, yaml_path, png_path, inputs, png_args, plot)
    if as_json:
        from scp.console import emit_json

        emit_json(summary)
    else:
        _print_summary(summary, f"model-only validation on {dataset}",
                       first="predicted - measured")


def run_validation(rig: str, calibration: str, model_path: str, output: str,
                   targets: str | None = None, random_n: int | None = None,
                   grid: str | None = None, grid_size: int = 7, at: float | None = None,
                   seed: int | None = None, mode: str = "least-norm", plan: str | None = None,
                   plot: bool = True, show_progress: bool | None = None,
                   closest: bool = False) -> dict[str, Any]:
    """The whole ``scp validate`` on a rig; returns the summary.

    A target the model cannot reach is reported and not commanded, unless ``closest``: then
    it is measured at its closest reachable point (its error counted apart). With no
    reachable target and no ``closest`` nothing moves: an InputError."""
    import pandas as pd

    from scp import console
    from scp.acquire.plan import SettleSpec, load_plan
    from scp.acquire.sweep import resolve_settle
    from scp.calibration import Calibration
    from scp.model import load_model
    from scp.rig.config import load_rig_config, open_rig
    from scp.solve import solution_columns, solver_for
    from scp.targets import load_targets
    from scp.validate import (
        check_model_fits_rig,
        measure_targets,
        output_pose_index,
        plane_grid_targets,
        random_reachable_targets,
        summarise,
    )

    out, yaml_path, png_path = _siblings(output)
    chosen = [x is not None for x in (targets, random_n, grid)]
    if sum(chosen) != 1:
        raise InputError("give exactly one of --targets FILE, --random N or --grid PLANE")
    cfg = load_rig_config(rig)
    cal = Calibration.load(calibration)
    cal.check_rig(cfg)
    model = load_model(model_path)
    out_idx = output_pose_index(model, str(model_path))
    lo, hi = check_model_fits_rig(model, cfg.actuators, cfg.p_min, cfg.p_max, str(model_path))
    bounds = {"min": {c.name: float(v) for c, v in zip(model.inputs, lo, strict=True)},
              "max": {c.name: float(v) for c, v in zip(model.inputs, hi, strict=True)}}
    solver = solver_for(model, bounds["min"], bounds["max"])
    seed0 = 0 if seed is None else int(seed)
    dropped = 0
    if targets is not None:
        T, names = load_targets(targets, model.outputs)
    elif random_n is not None:
        T, names = random_reachable_targets(model, lo, hi, int(random_n), seed0)
    else:
        T, names, dropped = plane_grid_targets(model, lo, hi, grid, grid_size, at, solver, seed0)
    from scp.commands.solve import solve_many

    sol = solve_many(solver, T, mode, show_progress=not model.is_affine)
    commanded = np.ones(len(T), bool) if closest else np.asarray(sol.reachable, bool)
    if not commanded.any():
        raise InputError(
            f"{targets or 'targets'}: none of the {len(T)} targets is reachable by "
            f"{model_path} (the nearest is {float(np.min(sol.residual)):.3g} mm from its "
            "closest reachable point); nothing was commanded. Add --closest to measure each "
            "at its closest reachable point")
    settle = load_plan(plan).settle if plan else SettleSpec()
    tip_only = None if settle.sensors == "all" else np.array([len(cfg.sensors) - 1])
    settle = resolve_settle(settle, cal.std, cal.rate_hz, tip_only)
    overrides: dict[str, Any] = {}
    if seed is not None:
        if cfg.kind != "sim":
            raise InputError(f"--seed applies to the sim rig only; {rig} is kind {cfg.kind!r}")
        overrides["seed"] = int(seed)

    con = console.console()
    wall0 = time.perf_counter()
    with console.progress(show_progress) as prog:
        which = np.flatnonzero(commanded)
        task = prog.add_task("validating", total=len(which), status="")

        def on_target(i: int, res: Any) -> None:
            err = "" if res.measured is None else (
                f"last error {np.linalg.norm(res.measured - T[which[i]]):.2f} mm")
            prog.update(task, advance=1, status=err)

        with open_rig(cfg, **overrides) as grig:
            results = measure_targets(grig, cal.zero, settle, sol.pressures[commanded],
                                      out_idx, on_target)
    results = _spread(results, commanded)
    wall = time.perf_counter() - wall0

    m = len(model.outputs)
    measured = np.array([r.measured if r.measured is not None else np.full(m, np.nan)
                         for r in results])
    settled = np.array([r.settled for r in results])
    has_truth = any(r.truth is not None for r in results)
    truth = (np.array([r.truth if r.truth is not None else np.full(m, np.nan)
                       for r in results]) if has_truth else None)
    axis = [ch.name for ch in model.outputs]
    summary = summarise(T, sol.predicted, measured, truth, sol.reachable, settled, axis,
                        commanded)
    summary.update({"kind": "rig", "rig": cfg.name, "mode": mode, "wall_s": round(wall, 2),
                    "grid_dropped_unreachable": dropped,
                    "targets_source": targets or (f"random {random_n} (seed {seed0})"
                                                  if random_n else f"grid {grid}")})
    cols = solution_columns(model, sol, T, names)
    for j, ch in enumerate(model.outputs):
        cols[f"measured_{ch.column}"] = measured[:, j]
        cols[f"error_{ch.column}"] = measured[:, j] - T[:, j]
        if truth is not None:
            cols[f"truth_{ch.column}"] = truth[:, j]
    cols["error_3d_mm"] = np.linalg.norm(measured - T, axis=1)
    if truth is not None:
        cols["truth_error_3d_mm"] = np.linalg.norm(truth - T, axis=1)
        cols["model_error_3d_mm"] = np.linalg.norm(sol.predicted - truth, axis=1)
    cols["settled"] = settled
    cols["settle_time_s"] = [np.nan if r.settle_time_s is None else r.settle_time_s
                             for r in results]
    frame = pd.DataFrame(cols)
    inputs = {"rig": rig, "calibration": calibration, "model": model_path}
    if targets is not None:
        inputs["targets"] = targets
    png_args = dict(target=T, achieved=measured, truth=truth, reachable=sol.reachable,
                    summary=summary, title=f"validation of {Path(model_path).name} on "
                    f"{cfg.name} ({len(T)} targets)")
    _write_outputs(frame, summary, out, yaml_path, png_path, inputs, png_args, plot)
    if show_progress is not False:
        con.print(f"wrote {out}, {yaml_path}" + (f", {png_path}" if plot else ""))
    return summary


def _spread(results: list[Any], commanded: np.ndarray) -> list[Any]:
    """Results of the commanded targets, back in target order (an uncommanded one: nothing
    measured, not settled)."""
    from scp.validate import TargetResult

    it = iter(results)
    return [next(it) if c else TargetResult(None, False, None, None) for c in commanded]


@click.command("validate")
@click.option("--rig", "rig", type=click.Path(dir_okay=False), help="Rig config YAML.")
@click.option("--calibration", type=click.Path(dir_okay=False),
              help="Calibration from `scp calibrate` on this rig.")
@click.option("--model", "model_path", required=True, type=click.Path(dir_okay=False),
              help="Model artefact from `scp identify`.")
@click.option("--targets", type=click.Path(dir_okay=False), help="Targets: YAML, CSV, Parquet.")
@click.option("--random", "random_n", type=int, help="N random targets the model can reach.")
@click.option("--grid", type=click.Choice(["xy", "xz", "yz"]),
              help="A grid over a plane of the workspace.")
@click.option("--grid-size", type=int, default=7, show_default=True,
              help="Grid points per side.")
@click.option("--at", type=float, help="The grid plane's third coordinate (default: mean).")
@click.option("--dataset", type=click.Path(dir_okay=False),
              help="Model-only validation on a held-out dataset (no rig).")
@click.option("--plan", type=click.Path(dir_okay=False),
              help="Take the settling thresholds from this sweep plan.")
@click.option("--mode", type=click.Choice(["least-norm", "sparse"]), default="least-norm",
              show_default=True)
@click.option("--seed", type=int, help="Seed of the simulated rig and of random targets.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="validation.parquet (summary .yaml and report .png beside it).")
@click.option("--closest", is_flag=True,
              help="Also measure unreachable targets, at their closest reachable point.")
@click.option("--no-plot", is_flag=True, help="Skip the PNG report.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def command(rig, calibration, model_path, targets, random_n, grid, grid_size, at, dataset, plan,
            mode, seed, output, closest, no_plot, as_json):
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
    summary = run_validation(rig, calibration, model_path, output, targets, random_n, grid,
                             grid_size, at, seed, mode, plan, not no_plot,
                             None if not as_json else None, closest)
    if as_json:
        from scp.console import emit_json

        emit_json(summary)
    else:
        _print_summary(summary, f"validation on {summary['rig']} ({summary['mode']})")
