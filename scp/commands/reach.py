"""``scp reach``: put the tip at targets by closed-loop correction from the tracker.

    scp reach --rig R --calibration C --model M (--target x,y,z | --targets FILE | --random N)
              [--seed S] [--tol 0.2] [--max-iter 8] [--mode least-norm|sparse|centred]
              [--method broyden|local|shift] [--approach monotone|vent] [--step-kpa 250]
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
from scp.errors import InputError, RigFault, Unreachable

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": "reach"}

#: the core's argument names (scp.reach.ReachOptions) as this command spells them
_FLAGS = {"tol_mm": "--tol", "max_iter": "--max-iter", "step_kpa": "--step-kpa",
          "method": "--method", "approach": "--approach"}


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
              approach: str = "monotone", step_kpa: float = 250.0, plan: str | None = None,
              hold: bool = False, plot: bool = True,
              show_progress: bool | None = None, data: tuple[str, ...] = ()
              ) -> tuple[dict[str, Any], Any]:
    """The whole ``scp reach``: load, check, run the loop, write; returns (summary, result)."""
    from scp import console
    from scp.acquire.plan import SettleSpec, load_plan
    from scp.commands import flags
    from scp.reach import ReachOptions, artefact_paths, reach
    from scp.reach import hold as hold_pressures
    from scp.rig.config import open_rig

    out, yaml_path, png_path = artefact_paths(output)
    _check_targets_source(target, targets, random_n)
    options = ReachOptions(tol_mm=tol, max_iter=max_iter, mode=mode, method=method,
                           approach=approach, step_kpa=step_kpa, hold=hold)
    with flags(**_FLAGS):
        options.check()               # the core's checks, before anything is loaded
    cfg, cal, model, lo, hi = _load(rig, calibration, model_path)
    seed0 = 0 if seed is None else int(seed)
    T, names = _targets(model, lo, hi, target, targets, random_n, seed0)
    if hold and len(T) != 1:
        raise InputError(f"--hold keeps one target; got {len(T)}")
    settle = load_plan(plan).settle if plan else SettleSpec()
    points = _load_points(data, model, calibration)
    overrides = _sim_overrides(cfg, rig, seed)

    con = console.console()
    wall0 = time.perf_counter()
    with console.progress(show_progress) as prog:
        task = prog.add_task("reaching", total=len(T), status="")
        with flags(**_FLAGS, seed="--seed"), open_rig(cfg, **overrides) as grig:
            def keep(res: Any) -> dict[str, Any]:
                """Write the artefacts of ``res`` together; its summary."""
                return res.save(out, _made_from(rig, calibration, model_path, targets, data),
                                {"rig": cfg.name, "mode": mode,
                                 "wall_s": round(time.perf_counter() - wall0, 2),
                                 "targets_source": _targets_source(target, targets, random_n,
                                                                   seed0)},
                                plot=plot,
                                title=f"reach with {Path(model_path).name} on {cfg.name}")

            try:
                res = reach(grig, cal, model, T, names=names, settle=settle, points=points,
                            on_progress=_on_progress(prog, task, show_progress is not False),
                            options=options)
            except (KeyboardInterrupt, RigFault) as exc:
                _keep_finished(exc, keep, out, yaml_path, png_path if plot else None)
                raise
            summary = keep(res)
            if show_progress is not False:
                con.print(f"wrote {out}, {yaml_path}" + (f", {png_path}" if plot else ""))
            if hold:
                _hold(grig, res.targets[0], hold_pressures)
    return summary, res


def _keep_finished(exc: BaseException, keep: Any, out: Path, yaml_path: Path,
                   png_path: Path | None) -> None:
    """Ctrl-C, SIGTERM or a rig fault stopped the loop (the core vented the rig): write the
    finished targets' artefacts together and say so (the CLI then exits 130, or 1)."""
    from rich.markup import escape

    from scp import console

    part = getattr(exc, "reach_partial", None)
    if part is None:
        return
    n, total = len(part.targets), part.extra.get("targets_requested", len(part.targets))
    if not n:
        console.warn(f"stopped before the first of {total} targets was finished; the rig was "
                     "vented; nothing was written")
        return
    keep(part)
    files = ", ".join(str(p) for p in (out, yaml_path, png_path) if p is not None)
    console.warn(escape(f"stopped after {n} of {total} targets; the rig was vented; the "
                        f"finished targets are in {files}"))


def _hold(grig: Any, t: Any, hold_pressures: Any) -> None:
    """``--hold``: keep the target's best pressures until Ctrl-C or SIGTERM, the documented
    way to end a hold (exit 0, the rig vented)."""
    from scp import console
    from scp.rig.guard import Terminated

    try:
        # said inside: a signal that lands while the line is printed ends the hold too
        console.info(f"holding {t.name} at {t.error_mm:.3f} mm ({t.status}); Ctrl-C vents "
                     "and exits")
        hold_pressures(grig, t.pressures)
    except (KeyboardInterrupt, Terminated) as exc:
        grig.vent()                   # hold vents on its way out; before it, this does
        why = "Ctrl-C" if isinstance(exc, KeyboardInterrupt) else "SIGTERM"
        console.info(f"released {t.name} on {why}: the rig was vented")


def _check_targets_source(target: str | None, targets: str | None,
                          random_n: int | None) -> None:
    """Exactly one source of targets (the tuning is checked by the core's ReachOptions)."""
    if sum(x is not None for x in (target, targets, random_n)) != 1:
        raise InputError("give exactly one of --target x,y,z, --targets FILE or --random N")
    if random_n is not None:
        from scp.targets import check_target_count

        check_target_count(random_n, f"--random {random_n}")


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


def _load_points(paths: tuple[str, ...], model: Any, calibration: str) -> Any:
    """The equilibria of ``--data`` files (datasets from ``scp sweep``, tables from an
    earlier ``scp reach``) as ``(P, X)`` in the model's inputs and outputs; each must have
    been measured with this calibration (its recorded SHA-256)."""
    if not paths:
        return None
    from scp.artefacts import read_parquet, read_parquet_meta, require_columns, sha256_file

    cal_sha = sha256_file(calibration)
    P, X = [], []
    for path in paths:
        kind = str(read_parquet_meta(path).get("schema", ""))
        if kind.startswith("scp.dataset/"):
            frame, meta = read_parquet(path, "dataset")
            if "n_kept" in frame.columns:
                frame = frame.loc[frame["n_kept"].to_numpy() > 0]
            out_cols = [c.column for c in model.outputs]
        elif kind.startswith("scp.reach/"):
            frame, meta = read_parquet(path, "reach")
            frame = frame.loc[frame["clean"].to_numpy(dtype=bool)]
            out_cols = [f"measured_{c.column}" for c in model.outputs]
        else:
            raise InputError(f"--data {path}: a dataset (scp sweep) or a reach table "
                             f"(scp reach) is needed, not {kind or 'an unknown file'}")
        used = (meta.get("made_from") or {}).get("calibration")
        if not isinstance(used, dict) or used.get("sha256") != cal_sha:
            raise InputError(f"--data {path}: not measured with --calibration {calibration} "
                             "(its made_from calibration differs): its positions would be "
                             "relative to another zero")
        in_cols = [c.column for c in model.inputs]
        require_columns(frame, in_cols + out_cols, path)
        P.append(frame[in_cols].to_numpy(dtype=float))
        X.append(frame[out_cols].to_numpy(dtype=float))
    return np.vstack(P), np.vstack(X)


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


def _on_progress(prog: Any, task: Any, lines: bool) -> Any:
    """The loop's progress callback: one bar step per finished target and, with ``lines``,
    one line on stderr for each ("r1 converged: 0.093 mm after 2 corrections (1 of 5)")."""
    from scp import console

    def on_progress(ev: Any) -> None:
        err = "no clean window" if not np.isfinite(ev.error_mm) else f"{ev.error_mm:.3f} mm"
        what = ev.status if ev.done else f"iteration {ev.iteration}"
        prog.update(task, advance=1 if ev.done else 0, status=f"{ev.name} {what}: {err}")
        if ev.done and lines:
            console.info(f"{ev.name} {ev.status}: {err} after {ev.iteration} corrections "
                         f"({ev.target + 1} of {ev.n_targets})")

    return on_progress


def _made_from(rig: str, calibration: str, model_path: str, targets: str | None,
               data: tuple[str, ...]) -> dict[str, str]:
    """The files a reach is made from (its artefacts' ``made_from``)."""
    inputs = {"rig": rig, "calibration": calibration, "model": model_path}
    if targets is not None:
        inputs["targets"] = targets
    for k, path in enumerate(data):
        inputs[f"data{k + 1}" if len(data) > 1 else "data"] = path
    return inputs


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
@click.option("--mode", type=click.Choice(["least-norm", "sparse", "centred"]),
              default="least-norm", show_default=True,
              help="Which open-loop solution to start from.")
@click.option("--method", type=click.Choice(["broyden", "local", "shift"]), default="broyden",
              show_default=True,
              help="Correction: Gauss-Newton in pressure space on the model with its "
                   "Jacobian corrected by Broyden's update (broyden) or refitted from every "
                   "point measured near the target (local), or the model solved for a "
                   "shifted target.")
@click.option("--approach", type=click.Choice(["monotone", "vent"]), default="monotone",
              show_default=True,
              help="monotone: move straight up when no pressure falls, else vent first; "
                   "vent: vent before every iteration.")
@click.option("--step-kpa", type=float, default=250.0, show_default=True,
              help="Trust region: no correction moves a pressure by more than this (kPa).")
@click.option("--plan", type=click.Path(dir_okay=False),
              help="Take the settling thresholds from this sweep plan.")
@click.option("--data", multiple=True, type=click.Path(dir_okay=False),
              help="Equilibria measured before with this calibration (a dataset, an "
                   "earlier reach table; repeatable): --method local fits from them too.")
@click.option("--hold", is_flag=True, help="One target: keep its pressures until Ctrl-C.")
@click.option("--strict", is_flag=True, help="Exit with status 3 if a target is unreachable.")
@click.option("-o", "--output", required=True,
              type=output_path(".parquet", what="the reach table"),
              help="reach.parquet (summary .yaml and figure .png beside it).")
@click.option("--no-plot", is_flag=True, help="Skip the PNG.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def command(rig, calibration, model_path, target, targets, random_n, seed, tol, max_iter, mode,
            method, approach, step_kpa, plan, data, hold, strict, output, no_plot, as_json):
    """Reach targets by closed-loop correction from the tracker."""
    summary, res = run_reach(rig, calibration, model_path, output, target, targets, random_n,
                             seed, tol, max_iter, mode, method, approach, step_kpa, plan,
                             hold, not no_plot, show_progress=False if as_json else None,
                             data=tuple(data))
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
