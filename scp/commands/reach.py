"""``scp reach``: put the tip at targets by closed-loop correction from the tracker.

    scp reach --rig R --calibration C --model M (--target x,y,z | --targets FILE | --random N)
              [--seed S] [--tol 0.2] [--max-iter 8] [--mode least-norm|sparse]
              [--method broyden|shift] [--approach monotone|vent] [--step-kpa 100]
              [--hold] [--strict] -o reach.parquet [--json]

Writes the per-iteration Parquet (``scp.reach/1``, one row per target per measured
set-point), a YAML summary beside it (same name, .yaml) and a PNG (same name, .png). The
loop itself is :func:`scp.reach.reach` (docs/reach.md). Everything that can be refused is
refused before the rig moves. ``--strict`` exits with status 3 when a target is unreachable
(after writing the outputs); ``--hold`` (one target) keeps the final pressures until Ctrl-C,
then vents.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import click
import numpy as np

from scp.commands import epilog, output_path, rig_option
from scp.errors import InputError, Unreachable

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": "reach"}


def _siblings(output: str) -> tuple[Path, Path, Path]:
    out = Path(output)
    if out.suffix.lower() != ".parquet":
        raise InputError(f"-o {output}: the reach table is a .parquet file")
    if not out.parent.exists():
        raise InputError(f"-o {output}: folder {out.parent} does not exist")
    return out, out.with_suffix(".yaml"), out.with_suffix(".png")


def _print_summary(s: dict[str, Any]) -> None:
    from rich.table import Table

    from scp.console import console

    def f(v: Any, fmt: str = ".3f") -> str:
        return "-" if v is None else format(v, fmt)

    tab = Table(title=f"reach on {s['rig']} ({s['method']}, {s['approach']}, tol "
                f"{s['tol_mm']:g} mm)", title_justify="left")
    for col in ("3-D error [mm]", "median", "RMS", "95 %", "max"):
        tab.add_column(col, justify="right" if col != "3-D error [mm]" else "left")
    tab.add_row("open loop (iteration 0)", "", f(s["open_loop_rms_mm"]), "", "")
    tab.add_row("measured - target", f(s["median_mm"]), f(s["rms_mm"]), f(s["p95_mm"]),
                f(s["max_mm"]))
    if s.get("truth_rms_mm") is not None:
        tab.add_row("truth - target", "", f(s["truth_rms_mm"]), "", f(s["truth_max_mm"]))
    con = console()
    con.print(tab)
    con.print(f"{s['targets']} targets: {s['converged']} converged, {s['unreachable']} "
              f"unreachable; median {f(s['median_iterations'], 'g')} corrections, "
              f"{f(s['rig_seconds_per_target'], '.1f')} rig s per target")
    for t in s["not_converged"]:
        err = "-" if t["error_mm"] is None else f"{t['error_mm']:.3f} mm"
        con.print(f"  {t['name']}: {t['status']} at {err} ({t['reason']})")


def run_reach(rig: str, calibration: str, model_path: str, output: str,
              target: str | None = None, targets: str | None = None,
              random_n: int | None = None, seed: int | None = None, tol: float = 0.2,
              max_iter: int = 8, mode: str = "least-norm", method: str = "broyden",
              approach: str = "monotone", step_kpa: float = 100.0, plan: str | None = None,
              hold: bool = False, plot: bool = True,
              show_progress: bool | None = None) -> tuple[dict[str, Any], Any]:
    """The whole ``scp reach``: load, check, run the loop, write; returns (summary, result)."""
    from scp import console
    from scp.acquire.plan import SettleSpec, load_plan
    from scp.commands import flags
    from scp.reach import hold as hold_pressures
    from scp.reach import reach
    from scp.rig.config import open_rig

    out, yaml_path, png_path = _siblings(output)
    _check_options(target, targets, random_n, tol, max_iter, step_kpa)
    cfg, cal, model, lo, hi = _load(rig, calibration, model_path)
    seed0 = 0 if seed is None else int(seed)
    T, names = _targets(model, lo, hi, target, targets, random_n, seed0)
    if hold and len(T) != 1:
        raise InputError(f"--hold keeps one target; got {len(T)}")
    settle = load_plan(plan).settle if plan else SettleSpec()
    overrides = _sim_overrides(cfg, rig, seed)

    con = console.console()
    wall0 = time.perf_counter()
    with console.progress(show_progress) as prog:
        task = prog.add_task("reaching", total=len(T), status="")
        with flags(tol_mm="--tol", max_iter="--max-iter", step_kpa="--step-kpa",
                   method="--method", approach="--approach", seed="--seed"), \
                open_rig(cfg, **overrides) as grig:
            res = reach(grig, cal, model, T, names=names, tol_mm=tol, max_iter=max_iter,
                        mode=mode, method=method, approach=approach, settle=settle,
                        step_kpa=step_kpa, hold=hold, on_progress=_on_progress(prog, task))
            summary = res.summary()
            summary.update({"rig": cfg.name, "mode": mode,
                            "wall_s": round(time.perf_counter() - wall0, 2),
                            "targets_source": _targets_source(target, targets, random_n,
                                                              seed0)})
            _write(res, summary, out, yaml_path, png_path, rig, calibration, model_path,
                   targets, plot, f"reach with {Path(model_path).name} on {cfg.name}")
            if show_progress is not False:
                con.print(f"wrote {out}, {yaml_path}" + (f", {png_path}" if plot else ""))
            if hold:
                t = res.targets[0]
                con.print(f"holding {t.name} at {t.error_mm:.3f} mm ({t.status}); "
                          "Ctrl-C vents and exits")
                hold_pressures(grig, t.pressures)
    return summary, res


def _check_options(target: str | None, targets: str | None, random_n: int | None,
                   tol: float, max_iter: int, step_kpa: float) -> None:
    if sum(x is not None for x in (target, targets, random_n)) != 1:
        raise InputError("give exactly one of --target x,y,z, --targets FILE or --random N")
    if random_n is not None:
        from scp.targets import check_target_count

        check_target_count(random_n, f"--random {random_n}")
    if not tol > 0:
        raise InputError(f"--tol {tol:g}: must be positive")
    if max_iter < 0:
        raise InputError(f"--max-iter {max_iter}: must not be negative")
    if not step_kpa > 0:
        raise InputError(f"--step-kpa {step_kpa:g}: must be positive")


def _load(rig: str, calibration: str, model_path: str) -> tuple[Any, Any, Any, Any, Any]:
    """The rig config, the calibration (checked against it), the model (checked to fit
    it) and the model's pressure bounds on the rig."""
    from scp.calibration import Calibration
    from scp.model import load_model
    from scp.rig.config import load_rig_config
    from scp.validate import check_model_fits_rig, output_pose_index

    cfg = load_rig_config(rig)
    cal = Calibration.load(calibration)
    cal.check_rig(cfg)
    model = load_model(model_path)
    output_pose_index(model, str(model_path))
    lo, hi = check_model_fits_rig(model, cfg.actuators, cfg.p_min, cfg.p_max, str(model_path))
    return cfg, cal, model, lo, hi


def _targets(model: Any, lo: Any, hi: Any, target: str | None, targets: str | None,
             random_n: int | None, seed0: int) -> tuple[Any, list[str]]:
    from scp.targets import load_targets, parse_target, random_reachable_targets

    if target is not None:
        return parse_target(target, model.outputs)[None, :], ["target"]
    if targets is not None:
        return load_targets(targets, model.outputs)
    return random_reachable_targets(model, lo, hi, int(random_n), seed0)


def _targets_source(target: str | None, targets: str | None, random_n: int | None,
                    seed0: int) -> str:
    return target and f"--target {target}" or targets or f"random {random_n} (seed {seed0})"


def _sim_overrides(cfg: Any, rig: str, seed: int | None) -> dict[str, Any]:
    if seed is None:
        return {}
    return {"seed": int(seed)}   # open_rig refuses it for a rig kind without a seed


def _on_progress(prog: Any, task: Any) -> Any:
    """The loop's progress callback: one bar step per finished target."""
    def on_progress(ev: Any) -> None:
        err = "no clean window" if not np.isfinite(ev.error_mm) else f"{ev.error_mm:.3f} mm"
        what = ev.status if ev.done else f"iteration {ev.iteration}"
        prog.update(task, advance=1 if ev.done else 0, status=f"{ev.name} {what}: {err}")

    return on_progress


def _write(res: Any, summary: dict[str, Any], out: Path, yaml_path: Path, png_path: Path,
           rig: str, calibration: str, model_path: str, targets: str | None, plot: bool,
           title: str) -> None:
    from scp.artefacts import write_parquet, write_yaml

    inputs = {"rig": rig, "calibration": calibration, "model": model_path}
    if targets is not None:
        inputs["targets"] = targets
    write_parquet(out, "reach", res.frame(), inputs=inputs)
    if plot:
        from scp.report import reach_figure

        reach_figure(png_path, res, title)
        summary["report_png"] = str(png_path)
    summary["table"] = str(out)
    write_yaml(yaml_path, "reach-summary", {"summary": summary}, inputs=inputs)


@click.command("reach", epilog=epilog(
    "scp reach --rig configs/rigs/sim.yaml --calibration out/demo/calibration.yaml \\",
    "    --model out/demo/model.yaml --random 5 --seed 1 -o out/demo/reach.parquet",
    "scp reach --rig R --calibration C --model M --target 120,-30,55 --hold -o one.parquet"))
@rig_option()
@click.option("--calibration", required=True, type=click.Path(dir_okay=False),
              help="Calibration from `scp calibrate` on this rig.")
@click.option("--model", "model_path", required=True, type=click.Path(dir_okay=False),
              help="Model artefact from `scp identify` (any kind): the open-loop start.")
@click.option("--target", help="One target, one value per model output: x,y,z.")
@click.option("--targets", type=click.Path(dir_okay=False), help="Targets: YAML, CSV, Parquet.")
@click.option("--random", "random_n", type=int, help="N random targets the model can reach.")
@click.option("--seed", type=int, help="Seed of the simulated rig and of random targets.")
@click.option("--tol", type=float, default=0.2, show_default=True,
              help="Stop when the measured 3-D error is within this (mm).")
@click.option("--max-iter", type=int, default=8, show_default=True,
              help="At most this many corrections per target.")
@click.option("--mode", type=click.Choice(["least-norm", "sparse"]), default="least-norm",
              show_default=True, help="Which open-loop solution to start from.")
@click.option("--method", type=click.Choice(["broyden", "shift"]), default="broyden",
              show_default=True,
              help="Correction: Broyden-corrected Gauss-Newton in pressure space, or the "
                   "model solved for a shifted target.")
@click.option("--approach", type=click.Choice(["monotone", "vent"]), default="monotone",
              show_default=True,
              help="monotone: move straight up when no pressure falls, else vent first; "
                   "vent: vent before every iteration.")
@click.option("--step-kpa", type=float, default=100.0, show_default=True,
              help="Trust region: no correction moves a pressure by more than this (kPa).")
@click.option("--plan", type=click.Path(dir_okay=False),
              help="Take the settling thresholds from this sweep plan.")
@click.option("--hold", is_flag=True, help="One target: keep its pressures until Ctrl-C.")
@click.option("--strict", is_flag=True, help="Exit with status 3 if a target is unreachable.")
@click.option("-o", "--output", required=True,
              type=output_path(".parquet", what="the reach table"),
              help="reach.parquet (summary .yaml and figure .png beside it).")
@click.option("--no-plot", is_flag=True, help="Skip the PNG.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def command(rig, calibration, model_path, target, targets, random_n, seed, tol, max_iter, mode,
            method, approach, step_kpa, plan, hold, strict, output, no_plot, as_json):
    """Reach targets by closed-loop correction from the tracker."""
    summary, res = run_reach(rig, calibration, model_path, output, target, targets, random_n,
                             seed, tol, max_iter, mode, method, approach, step_kpa, plan,
                             hold, not no_plot, show_progress=False if as_json else None)
    if as_json:
        from scp.console import emit_json

        emit_json(summary)
    else:
        _print_summary(summary)
    if strict and summary["unreachable"]:
        bad = [t.name for t in res.targets if t.status == "unreachable"]
        raise Unreachable(f"{len(bad)} of {summary['targets']} targets unreachable "
                          f"({', '.join(bad[:5])}{'...' if len(bad) > 5 else ''}); the rig "
                          "ended at the closest reachable point")
