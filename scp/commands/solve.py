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


class _Rows:
    """Rows on stdout, one per target: name, the pressures, residual, reachable; the
    header first, then each batch as it is solved (:meth:`write`).

    Quoted per RFC 4180 by the csv module (a name with the separator, a quote, a CR or a LF
    is one quoted field), rows ending in ``\n`` for a shell pipeline; a name that starts
    like a formula gets a leading ``'`` (:func:`spreadsheet_safe`)."""

    def __init__(self, model, sep: str) -> None:
        import csv
        import io

        self.buf = io.StringIO()
        # the dialect's line terminator is what makes the writer quote a CR or LF in a
        # field: CRLF quotes both; each row's own CRLF is then written as LF
        self.writer = csv.writer(self.buf, delimiter=sep, lineterminator="\r\n")
        self._row(["name", *[ch.column for ch in model.inputs], "residual_mm", "reachable"])

    def _row(self, cells: list[str]) -> None:
        self.writer.writerow(cells)
        sys.stdout.write(self.buf.getvalue()[:-2] + "\n")
        self.buf.seek(0)
        self.buf.truncate()

    def write(self, res) -> None:
        for i, name in enumerate(res.names):
            self._row([spreadsheet_safe(name), *[f"{v:.6g}" for v in res.pressures[i]],
                       f"{res.residual[i]:.6g}", "true" if res.reachable[i] else "false"])
        sys.stdout.flush()


@click.command("solve", epilog=EPILOG)
@click.option("--model", "model_path", required=True, type=click.Path(dir_okay=False),
              help="Model artefact (scp.model/1 YAML).")
@click.option("--target", help="One target, one value per model output: x,y,z.")
@click.option("--targets", "targets_path", type=click.Path(dir_okay=False),
              help="Many targets: YAML, CSV or Parquet (CSV and Parquet are read in record "
                   "batches: any number of targets in constant memory).")
@click.option("--random", "random_n", type=int,
              help="N random targets the model can reach: drawn from --workspace if given, "
                   "else the model's image of uniform random pressures.")
@click.option("--workspace", "workspace_path", type=click.Path(dir_okay=False),
              help="With --random: draw the targets from this `scp workspace` table.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of --random.")
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Write solutions: .yaml for one target, .parquet for many (written batch "
                   "by batch to a temporary file renamed at the end).")
@click.option("--mode", type=click.Choice(["least-norm", "sparse", "centred"]),
              default="least-norm", show_default=True,
              help="Which minimiser when several exist: least pressure norm, fewest "
                   "energised actuators, or nearest the middle of the pressure range.")
@click.option("--min", "min_spec", help="Tighten lower bounds: 50 or p1=50,p2=80.")
@click.option("--max", "max_spec", help="Tighten upper bounds: 400 or p3=300.")
@click.option("--weights", help="Per-output weights: x=1,y=1,z=0.5.")
@click.option("--tol", type=float, default=1e-6, show_default=True,
              help="Residual (output units) under which a target counts as reachable.")
@click.option("--strict", is_flag=True, help="Exit with status 3 if any target is unreachable.")
@click.option("--scheduler",
              help="Solve many targets on Dask: local:N (N worker processes here) or a "
                   "scheduler address tcp://host:8786 (needs pip install 'scp[dask]').")
@click.option("--format", "fmt", type=click.Choice(["table", "csv", "tsv"]), default="table",
              show_default=True,
              help="csv/tsv: one row per target on stdout (name, pressures, residual, "
                   "reachable) for a shell pipeline; nothing on stderr. Fields are quoted per "
                   "RFC 4180; a name starting with = + - @, a tab or CR gets a leading ' so "
                   "a spreadsheet does not run it as a formula (OWASP CSV injection).")
@click.option("--json", "as_json", is_flag=True,
              help="Print JSON on stdout (nothing on stderr but errors).")
def command(model_path, target, targets_path, random_n, workspace_path, seed, output, mode,
            min_spec, max_spec, weights, tol, strict, scheduler, fmt, as_json):
    """Solve min ||h(p) - x*||^2 subject to the input bounds (Eq. 7-16): h(p) = K p + c for
    an affine model (exact active-set solver), any other model (a basis model K phi(p) + c)
    by batched projected Gauss-Newton from a table of warm starts (local, several starts)."""
    from scp.commands import flags
    from scp.model import load_model
    from scp.solve import parse_channel_values

    if sum(x is not None for x in (target, targets_path, random_n)) != 1:
        raise InputError("give exactly one of --target x,y,z, --targets FILE or --random N")
    if workspace_path is not None and random_n is None:
        raise InputError("--workspace draws --random N targets: give --random N with it")
    if not tol >= 0:
        raise InputError(f"--tol {tol}: must be a non-negative number")
    if as_json and fmt != "table":
        raise InputError(f"give --json or --format {fmt}, not both")
    if scheduler is not None and target is not None:
        raise InputError("--scheduler solves many targets (--targets or --random), not one "
                         "--target")
    sep = {"csv": ",", "tsv": "\t"}.get(fmt)
    if output is not None:
        suffix = Path(output).suffix.lower()
        want = (".yaml", ".yml") if target is not None else (".parquet",)
        if suffix not in want:
            raise InputError(f"-o {output}: use a {' or '.join(want)} file for "
                             f"{'one target' if target is not None else 'many targets'}")
    model = load_model(model_path)
    inputs = {"model": model_path}
    with flags(p_min="--min", p_max="--max", weights="--weights", scheduler="--scheduler",
               random="--random", workspace="--workspace", target="--target"):
        options = {"p_min": parse_channel_values(min_spec, model.input_names, "--min"),
                   "p_max": parse_channel_values(max_spec, model.input_names, "--max"),
                   "weights": parse_channel_values(weights, model.output_names, "--weights"),
                   "reach_tol": tol}
        if target is not None:
            _solve_one(model, target, mode, output, inputs, options, strict, as_json, sep)
        else:
            _solve_many(model, targets_path, (random_n, workspace_path, seed), mode, output,
                        inputs, options, scheduler, strict, as_json, sep)


def _solve_one(model, target: str, mode: str, output: str | None, inputs: dict,
               options: dict, strict: bool, as_json: bool, sep: str | None = None) -> None:
    """One target from the command line: the solve stage, printed (plain text or JSON),
    saved as YAML."""
    import scp.solve
    from scp.targets import parse_target

    t = parse_target(target, model.outputs)
    res = scp.solve(model, t[None, :], mode, names=["t1"], made_from=inputs, **options)
    rec = res.record(0)
    if output is not None:
        res.save(output)
    if as_json:
        from scp.console import emit_json

        emit_json(rec)
    elif sep is not None:
        _Rows(model, sep).write(res)
    else:
        _print_one(model, rec, t)
    if strict and not rec["reachable"]:
        raise Unreachable(f"target {target} is unreachable: closest reachable point is "
                          f"{rec['residual_mm']:.3f} mm away")


#: the most solutions --json prints without -o (the summary counts them all)
JSON_SOLUTIONS = 1000
#: the most solutions the table prints without -o (more: the summary line only)
TABLE_SOLUTIONS = 50


def _solve_many(model, targets_path: str | None, random: tuple, mode: str, output: str | None,
                inputs: dict, options: dict, scheduler: str | None, strict: bool,
                as_json: bool, sep: str | None = None) -> None:
    """Targets from a file (streamed in record batches) or drawn at random: the streamed
    solve stage, a progress bar (stderr), the Parquet table batch by batch, the summary."""
    from scp.commands import sigterm_as_interrupt
    from scp.console import progress_callback
    from scp.errors import Interrupted
    from scp.solve import stream

    shown: list = []       # the first solutions, for --json or the table without -o
    rows = _Rows(model, sep) if sep is not None else None
    done = 0

    def on_batch(res) -> None:
        nonlocal done
        if rows is not None:
            rows.write(res)
        elif output is None:
            keep = JSON_SOLUTIONS if as_json else TABLE_SOLUTIONS + 1
            for i in range(min(len(res), keep - len(shown))):
                shown.append((res.names[i], res.record(i) if as_json else
                              (res.pressures[i], res.residual[i])))
        done += len(res)

    total = None
    try:
        with sigterm_as_interrupt(), \
                progress_callback("solving", False if (as_json or sep) else None) as progress:
            if targets_path is not None:
                from scp.targets import count_targets

                total = count_targets(targets_path)
                run = stream.solve_file(model, targets_path, output, mode, made_from=inputs,
                                        scheduler=scheduler, progress=progress,
                                        on_batch=on_batch, **options)
            else:
                from scp.targets import random_targets

                T, names, made_from = random_targets(model, *random)
                total = len(T)
                run = stream.solve_batches(model, stream.array_batches(T, names), output,
                                           mode, made_from={**inputs, **made_from},
                                           scheduler=scheduler, total=total,
                                           progress=progress, on_batch=on_batch, **options)
    except KeyboardInterrupt:
        of = f" of {total}" if total else ""
        what = (f"{output} was not written (its temporary file was removed)" if output
                else "the output is incomplete")
        raise Interrupted(f"interrupted after {done}{of} targets: {what}; run the same "
                          "command again to solve them all") from None
    summary = run.summary
    n, n_unreach, n_extrap = summary["targets"], summary["unreachable"], summary["extrapolating"]
    if as_json:
        from scp.console import emit_json

        emit_json(summary | {"solutions": [{"name": name, **rec} for name, rec in shown]}
                  if output is None else summary)
    elif sep is None:
        from scp.console import report_console

        con = report_console()  # the solutions are the result: stdout (progress: stderr)
        con.print(f"solved {n} targets ({mode}): {n - n_unreach} reachable, "
                  f"{n_unreach} unreachable (max residual {summary['max_residual_mm']:.3g} mm)"
                  + (f", {n_extrap} extrapolating" if n_extrap else "")
                  + (f"; wrote {output}" if output else ""))
        if output is None and n <= TABLE_SOLUTIONS:
            for name, (p, r) in shown:
                ps = " ".join(f"{v:8.2f}" for v in p)
                con.print(f"{name:>8}: {ps}  residual {r:.3g}")
    if strict and n_unreach:
        raise Unreachable(f"{n_unreach} of {n} targets are unreachable")
