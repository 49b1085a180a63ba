"""``scp solve``: the pressures that put the tip at a target (Eq. 7-16).

One target from the command line, or many from a file. The one-target path imports only
NumPy, PyYAML and click (its table is plain text, so rich stays out of start-up); pyarrow
is imported only for Parquet files.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click
import numpy as np

from scp.errors import InputError, Unreachable

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": None}  # solution (YAML) or solutions (Parquet)


def _fmt(v: float) -> str:
    return f"{v:.3f}"


def _table(headers: list[str], rows: list[list[str]], right: set[int]) -> list[str]:
    """A plain aligned text table (the one-target path keeps rich out of start-up)."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]

    def line(cells: list[str]) -> str:
        return "  ".join(c.rjust(w) if i in right else c.ljust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()

    return [line(headers), "  ".join("-" * w for w in widths)] + [line(r) for r in rows]


def _print_one(model, rec: dict, target: np.ndarray) -> None:
    unit_in = model.inputs[0].unit
    out = [f"pressures ({rec['mode']})"]
    out += _table(["input", f"pressure [{unit_in}]" if unit_in else "value", "bound"],
                  [[ch.name, _fmt(rec["pressures"][ch.name]),
                    "" if rec["active"][ch.name] == "free" else rec["active"][ch.name]]
                   for ch in model.inputs], {1})
    out += ["", "position"]
    rows = []
    for ch, tv in zip(model.outputs, target, strict=True):
        pv = rec["predicted"][ch.name]
        rows.append([f"{ch.name} [{ch.unit}]" if ch.unit else ch.name, _fmt(tv), _fmt(pv),
                     _fmt(pv - tv)])
    out += _table(["output", "target", "predicted", "error", "predicted std"],
                  [r + ["-" if rec["predicted_std"][ch.name] is None
                        else _fmt(rec["predicted_std"][ch.name])]
                   for r, ch in zip(rows, model.outputs, strict=True)], {1, 2, 3, 4})
    kkt = rec["kkt"]
    out.append(f"residual {rec['residual_mm']:.6g} mm; KKT stationarity "
               f"{kkt['stationarity']:.2e}, complementarity {kkt['complementarity']:.2e}; "
               f"{rec['energised']} of {len(model.inputs)} inputs energised")
    if rec["extrapolating"]:
        out.append(f"extrapolating: true (the pressures are outside the data the model was "
                   f"identified on; distance to the nearest measured configuration "
                   f"{rec['distance_to_data']:.3g}, data radius "
                   f"{model.region.radius:.3g}): the prediction is not backed by data")
    if not rec["reachable"]:
        closest = ", ".join(f"{k}={v:.3f}" for k, v in rec["predicted"].items())
        out.append(f"unreachable: the closest reachable point is ({closest}), "
                   f"{rec['residual_mm']:.3f} mm from the target")
    sys.stdout.write("\n".join(out) + "\n")  # the solution is the result: stdout
    sys.stdout.flush()


EPILOG = """\b
Examples:
  scp solve --model configs/models/example-affine.yaml --target 30,20,-25
  scp solve --model out/demo/model.yaml --target 120,-30,55 --json | jq .pressures
  scp solve --model out/demo/model.yaml --targets configs/targets/demo.csv -o sol.parquet
  scp solve --model out/demo/model.yaml --targets configs/targets/demo.csv --format csv \\
      | cut -d, -f1-7          # name and pressures, one row per target
"""


#: how a cell a spreadsheet would run as a formula starts (OWASP, "CSV injection")
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def spreadsheet_safe(text: str) -> str:
    """``text`` with a leading ``'`` when a spreadsheet would read it as a formula."""
    return "'" + text if text.startswith(FORMULA_START) else text


def _write_rows(model, sol, names: list[str], sep: str) -> None:
    """One row per target on stdout: name, the pressures, residual, reachable.

    Quoted per RFC 4180 by the csv module (a name with the separator, a quote, a CR or a LF
    is one quoted field), rows ending in ``\n`` for a shell pipeline; a name that starts
    like a formula gets a leading ``'`` (:func:`spreadsheet_safe`)."""
    import csv
    import io

    buf = io.StringIO()
    # the dialect's line terminator is what makes the writer quote a CR or LF in a field:
    # CRLF quotes both; each row's own CRLF is then written as LF
    writer = csv.writer(buf, delimiter=sep, lineterminator="\r\n")

    def row(cells: list[str]) -> None:
        writer.writerow(cells)
        sys.stdout.write(buf.getvalue()[:-2] + "\n")
        buf.seek(0)
        buf.truncate()

    row(["name", *[ch.column for ch in model.inputs], "residual_mm", "reachable"])
    for i, name in enumerate(names):
        row([spreadsheet_safe(name), *[f"{v:.6g}" for v in sol.pressures[i]],
             f"{sol.residual[i]:.6g}", "true" if sol.reachable[i] else "false"])
    sys.stdout.flush()


@click.command("solve", epilog=EPILOG)
@click.option("--model", "model_path", required=True, type=click.Path(dir_okay=False),
              help="Model artefact (scp.model/1 YAML).")
@click.option("--target", help="One target, one value per model output: x,y,z.")
@click.option("--targets", "targets_path", type=click.Path(dir_okay=False),
              help="Many targets: YAML, CSV or Parquet.")
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Write solutions: .yaml for one target, .parquet for many.")
@click.option("--mode", type=click.Choice(["least-norm", "sparse"]), default="least-norm",
              show_default=True,
              help="Which minimiser when several exist: least pressure norm, or fewest "
                   "energised actuators.")
@click.option("--min", "min_spec", help="Tighten lower bounds: 50 or p1=50,p2=80.")
@click.option("--max", "max_spec", help="Tighten upper bounds: 400 or p3=300.")
@click.option("--weights", help="Per-output weights: x=1,y=1,z=0.5.")
@click.option("--tol", type=float, default=1e-6, show_default=True,
              help="Residual (output units) under which a target counts as reachable.")
@click.option("--strict", is_flag=True, help="Exit with status 3 if any target is unreachable.")
@click.option("--format", "fmt", type=click.Choice(["table", "csv", "tsv"]), default="table",
              show_default=True,
              help="csv/tsv: one row per target on stdout (name, pressures, residual, "
                   "reachable) for a shell pipeline; nothing on stderr. Fields are quoted per "
                   "RFC 4180; a name starting with = + - @, a tab or CR gets a leading ' so "
                   "a spreadsheet does not run it as a formula (OWASP CSV injection).")
@click.option("--json", "as_json", is_flag=True,
              help="Print JSON on stdout (nothing on stderr but errors).")
def command(model_path, target, targets_path, output, mode, min_spec, max_spec, weights, tol,
            strict, fmt, as_json):
    """Solve min ||h(p) - x*||^2 subject to the input bounds (Eq. 7-16): h(p) = K p + c for
    an affine model (exact active-set solver), any other model (a basis model K phi(p) + c)
    by batched projected Gauss-Newton from a table of warm starts (local, several starts)."""
    from scp.commands import flags
    from scp.model import load_model
    from scp.solve import parse_channel_values, solver_for

    if (target is None) == (targets_path is None):
        raise InputError("give exactly one of --target x,y,z or --targets FILE")
    if not tol >= 0:
        raise InputError(f"--tol {tol}: must be a non-negative number")
    if as_json and fmt != "table":
        raise InputError(f"give --json or --format {fmt}, not both")
    sep = {"csv": ",", "tsv": "\t"}.get(fmt)
    model = load_model(model_path)
    names_in = model.input_names
    with flags(p_min="--min", p_max="--max", weights="--weights"):
        solver = solver_for(
            model,
            parse_channel_values(min_spec, names_in, "--min"),
            parse_channel_values(max_spec, names_in, "--max"),
            parse_channel_values(weights, model.output_names, "--weights"),
            reach_tol=tol,
        )
    if output is not None:
        suffix = Path(output).suffix.lower()
        want = (".yaml", ".yml") if target is not None else (".parquet",)
        if suffix not in want:
            raise InputError(f"-o {output}: use a {' or '.join(want)} file for "
                             f"{'one target' if target is not None else 'many targets'}")
    inputs = {"model": model_path}
    if target is not None:
        _solve_one(model, solver, target, mode, output, inputs, strict, as_json, sep)
    else:
        _solve_many(model, solver, targets_path, mode, tol, output, inputs, strict, as_json,
                    sep)


def _solve_one(model, solver, target: str, mode: str, output: str | None, inputs: dict,
               strict: bool, as_json: bool, sep: str | None = None) -> None:
    """One target from the command line: solve, print (plain text or JSON), write YAML."""
    from scp.commands import flags
    from scp.solve import solution_record
    from scp.targets import parse_target

    with flags(target="--target"):
        t = parse_target(target, model.outputs)
    sol = solver.solve(t[None, :], mode)
    rec = solution_record(model, sol, 0, t)
    if output is not None:
        from scp.artefacts import write_yaml

        write_yaml(output, "solution", rec, inputs=inputs)
    if as_json:
        from scp.console import emit_json

        emit_json(rec)
    else:
        if sep is not None:
            _write_rows(model, sol, ["t1"], sep)
        else:
            _print_one(model, rec, t)
    if strict and not rec["reachable"]:
        raise Unreachable(f"target {target} is unreachable: closest reachable point is "
                          f"{rec['residual_mm']:.3f} mm away")


def _solve_many(model, solver, targets_path: str, mode: str, tol: float, output: str | None,
                inputs: dict, strict: bool, as_json: bool, sep: str | None = None) -> None:
    """Targets from a file: solve (a progress bar for a slow solver), write Parquet, print."""
    from scp.console import progress_callback
    from scp.solve import solve_targets
    from scp.targets import load_targets

    T, names = load_targets(targets_path, model.outputs)
    inputs["targets"] = targets_path
    with progress_callback("solving", False if (as_json or sep) else None) as progress:
        sol = solve_targets(solver, T, mode, None if model.is_affine else progress)
    n_unreach = int(np.sum(~sol.reachable))
    from scp.solve import diagnostics

    n_extrap = int(np.sum(diagnostics(model, sol.pressures)[1]))
    if output is not None:
        import pandas as pd

        from scp.artefacts import write_parquet
        from scp.solve import solution_columns

        frame = pd.DataFrame(solution_columns(model, sol, T, names))
        write_parquet(output, "solutions", frame, inputs=inputs,
                      meta={"mode": mode, "reach_tol": tol,
                            "inputs": [ch.to_doc(True) for ch in model.inputs],
                            "outputs": [ch.to_doc(False) for ch in model.outputs]})
    summary = {
        "targets": len(T),
        "reachable": len(T) - n_unreach,
        "unreachable": n_unreach,
        "extrapolating": n_extrap,
        "max_residual_mm": float(sol.residual.max()),
        "max_kkt_stationarity": float(sol.stationarity.max()),
        "mode": mode,
        "output": output,
    }
    if as_json:
        from scp.console import emit_json
        from scp.solve import solution_record

        emit_json(summary | {"solutions": [{"name": names[i],
                                            **solution_record(model, sol, i, T[i])}
                                           for i in range(min(len(T), 1000))]}
                  if output is None else summary)
    elif sep is not None:
        _write_rows(model, sol, names, sep)
    else:
        from scp.console import report_console

        con = report_console()  # the solutions are the result: stdout (progress: stderr)
        con.print(f"solved {len(T)} targets ({mode}): {len(T) - n_unreach} reachable, "
                  f"{n_unreach} unreachable (max residual {summary['max_residual_mm']:.3g} mm)"
                  + (f", {n_extrap} extrapolating" if n_extrap else "")
                  + (f"; wrote {output}" if output else ""))
        if output is None and len(T) <= 50:
            for i in range(len(T)):
                ps = " ".join(f"{v:8.2f}" for v in sol.pressures[i])
                con.print(f"{names[i]:>8}: {ps}  residual {sol.residual[i]:.3g}")
    if strict and n_unreach:
        raise Unreachable(f"{n_unreach} of {len(T)} targets are unreachable")
