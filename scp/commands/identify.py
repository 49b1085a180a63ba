"""``scp identify dataset.parquet -o model.yaml``: fit the quasi-static model.

Parses the options, calls :func:`scp.identify.stage.identify` (Eq. 5, or Eq. 5 on a feature
basis, and with ``--transients`` the transfer functions of Eq. 4/6; the model's sections are
documented there), prints the tables and writes the ``scp.model/1`` artefact.
"""

from __future__ import annotations

from typing import Any

import click

from scp.basis import BASES
from scp.commands import epilog, output_path

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": "model", "report": None}


def _parse_outputs(value: str | None) -> list[str] | None:
    if value is None:
        return None
    names = [v.strip() for v in value.split(",") if v.strip()]
    if not names:
        from scp.errors import InputError

        raise InputError("option '--outputs': give output names separated by commas, "
                         "e.g. x,y,z")
    return names


def _parse_threshold(value: str) -> str | float:
    from scp.errors import InputError

    if value.strip().lower() == "auto":
        return "auto"
    try:
        v = float(value)
    except ValueError:
        raise InputError(f"option '--threshold': {value!r} is not 'auto' or a number") from None
    if not v == v or v in (float("inf"), float("-inf")):
        raise InputError(f"option '--threshold': {value!r} is not finite")
    return v


def _f(v: float | None, fmt: str = ".3g") -> str:
    return "-" if v is None else format(v, fmt)


def _table(title: str, columns: tuple[str, ...], left: tuple[str, ...]) -> Any:
    from rich.table import Table

    t = Table(title=title, title_justify="left")
    for col in columns:
        t.add_column(col, justify="left" if col in left else "right")
    return t


def _summary_tables(data: Any, fit: Any, model: Any) -> None:
    """The fit, the model selection, the basis, the gains (affine), the regression's
    condition and the transfer functions, on stderr."""
    from rich.markup import escape

    from scp import console

    con = console.console()
    con.print(_fit_table(data, model))
    sel = model.extra["identification"].get("selection")
    if sel:
        con.print(_selection_table(sel))
    if not model.basis.is_identity:
        con.print(_basis_line(model.basis, data.inputs[0].unit))
    if model.kind == "affine":
        con.print(_gains_table(data, fit))
    con.print(escape(_condition_line(model, fit)))
    tfs = model.extra.get("transfer_functions")
    if tfs:
        con.print(_tf_table(tfs, model.is_affine))


def _fit_table(data: Any, model: Any) -> Any:
    t = _table(f"Eq. 5 least squares{'' if model.is_affine else ' on the basis'}: "
               f"{data.n_configurations} configurations, {len(data.inputs)} inputs",
               ("output", "unit", "fit %", "RMSE", "max |err|", "R²", "CV RMSE", "CV fit %"),
               ("output", "unit"))
    for ch in data.outputs:
        m = model.extra["metrics"][ch.name]
        t.add_row(ch.name, ch.unit, _f(m["fit_percent"], ".1f"), _f(m["rmse"]),
                  _f(m["max_abs_error"]), _f(m["r_squared"], ".3f"), _f(m["cv_rmse"]),
                  _f(m["cv_fit_percent"], ".1f"))
    return t


def _thresholds(values: Any) -> list[str]:
    """The distinct thresholds, as text, sorted."""
    return sorted({f"{v:g}" for v in values})


def _candidate(c: dict[str, Any]) -> str:
    """One line for a model-selection candidate."""
    b_ = c.get("basis")
    desc = ("Eq. 5 (the paper's model)" if c["kind"] == "affine" else
            ("mean Eq. 5" if b_ == "affine" else
             f"degree {b_['degree']}, threshold {'/'.join(_thresholds(b_['threshold']))}"))
    if c.get("kernel"):
        desc += f" + GP {c['kernel']}"
    return desc


def _selection_table(sel: dict[str, Any]) -> Any:
    st = _table(f"model selection ({sel['folds']}-fold CV, the same folds for every "
                f"kind): {sel['criterion']}",
                ("kind", "model", "CV RMS", "CV median", "s", "chosen"), ("kind", "model"))
    for c in sel["candidates"]:
        st.add_row(c["kind"], _candidate(c), _f(c["cv_rms"]), _f(c["cv_median"]),
                   _f(c["seconds"], ".1f"), "*" if c["chosen"] else "")
    return st


def _basis_line(b: Any, unit: str) -> str:
    th = "none" if b.threshold is None else f"{', '.join(_thresholds(b.threshold))} {unit}"
    return (f"basis: degree {b.degree}, threshold {th}, {b.n_features} features "
            "(the gains per feature are in the model file)")


def _gains_table(data: Any, fit: Any) -> Any:
    from rich.table import Table

    g = Table(title="gains ± standard error (output unit per input unit)", title_justify="left")
    g.add_column("input", no_wrap=True)
    for ch in data.outputs:
        g.add_column(f"{ch.name} ({ch.unit})" if ch.unit else ch.name, justify="right",
                     no_wrap=True)
    n_out = len(data.outputs)
    for j, inp in enumerate(data.inputs):
        g.add_row(f"{inp.name} ({inp.unit})" if inp.unit else inp.name,
                  *[f"{fit.gain[i, j]:.4g} ± {_f(fit.metrics[i].gain_stderr[j], '.2g')}"
                    for i in range(n_out)])
    g.add_row("offset", *[f"{fit.offset[i]:.4g} ± {_f(fit.metrics[i].offset_stderr, '.2g')}"
                          for i in range(n_out)])
    return g


def _condition_line(model: Any, fit: Any) -> str:
    ident = model.extra["identification"]
    line = (f"condition of [{'P' if model.is_affine else 'phi(P)'}, 1]: "
            f"{_f(ident['condition'])} "
            f"(columns scaled: {_f(ident['condition_scaled'])})")
    pe = model.extra.get("position_error")
    if pe:
        line += f"; median 3-D error {pe['fit']['median']:.3g} {pe['unit']}"
        if "cross_validated" in pe:
            line += (f", {fit.folds}-fold cross-validated "
                     f"{pe['cross_validated']['median']:.3g} {pe['unit']}")
    return line


def _tf_table(tfs: dict[str, Any], affine: bool) -> Any:
    tt = _table("transfer functions (Eq. 4/6): DC gain vs static gain",
                ("output", "input", "order", "DC gain", "static gain", "difference",
                 "held-out fit %"), ("output", "input"))
    for out_name, sec in tfs.get("outputs", {}).items():
        rows = _tf_rows(out_name, sec) if affine else [_tf_feature_row(out_name, sec)]
        for row in rows:
            tt.add_row(*row)
    return tt


def _tf_rows(out_name: str, sec: dict[str, Any]) -> list[tuple[str, ...]]:
    """One row per input of an affine model's output."""
    return [(out_name, in_name, str(sec.get("order", "")), _f(g_.get("dc_gain"), ".4g"),
             _f(g_.get("static_gain"), ".4g"), _f(g_.get("difference"), ".3g"),
             _f(sec.get("validation_fit_percent"), ".1f"))
            for in_name, g_ in sec.get("inputs", {}).items()]


def _tf_feature_row(out_name: str, sec: dict[str, Any]) -> tuple[str, ...]:
    """A basis model's output in one row: the worst feature's difference."""
    pairs = [(abs(g_["difference"]), abs(g_["static_gain"]))
             for g_ in sec.get("inputs", {}).values() if g_.get("difference") is not None]
    worst = max((d for d, _ in pairs), default=None)
    top = max((k for _, k in pairs), default=0.0)
    return (out_name, f"{len(sec.get('inputs', {}))} features", str(sec.get("order", "")),
            "-", f"max {top:.3g}",
            "-" if worst is None else
            f"max {worst:.3g}" + (f" ({100 * worst / top:.0f} %)" if top else ""),
            _f(sec.get("validation_fit_percent"), ".1f"))


@click.command("identify", epilog=epilog(
    "scp identify out/dataset.parquet -o out/model.yaml --report out/fit.png",
    "scp identify out/dataset.parquet --basis auto --transients out/transients.parquet \\",
    "    -o out/model.yaml",
    "scp identify datasets/asl-trunk/dataset.parquet -o asl.yaml --json | jq .metrics"))
@click.argument("dataset", type=click.Path(dir_okay=False, path_type=str))
@click.option("-o", "--output", required=True, type=output_path(".yaml", ".yml", what="a model"),
              help="Model to write (scp.model/1 YAML).")
@click.option("--outputs", "outputs", default=None, metavar="x,y,z",
              help="Outputs to model, comma-separated (default x,y,z; e.g. "
                   "x,y,z,roll,pitch,yaw).")
@click.option("--folds", default=5, show_default=True, type=int,
              help="Folds of the cross-validated RMSE.")
@click.option("--seed", default=0, show_default=True, type=int,
              help="Seed of the cross-validation shuffle.")
@click.option("--kind", "kind", default=None,
              type=click.Choice(("affine", "basis", "gp", "auto")),
              help="affine: the paper's model, Eq. 5 (the default unless --basis or "
                   "--threshold asks for a basis). basis: Eq. 5 on a feature basis (see "
                   "--basis). gp: a Gaussian process on the residuals of the better of the "
                   "two. auto: all of them on the same cross-validation folds, the best by "
                   "3-D tip error kept.")
@click.option("--basis", default="affine", show_default=True,
              type=click.Choice(BASES),
              help="affine: Eq. 5 on the pressures (the paper's model). quadratic/cubic: "
                   "Eq. 5 on effective pressures above a threshold and their products; auto: "
                   "the degree (1-3) chosen by cross-validation.")
@click.option("--threshold", default="auto", show_default=True, metavar="auto|VALUE",
              help="Threshold of the effective pressures (input units): auto = chosen by "
                   "cross-validation (none for --basis affine, which is Eq. 5 itself); a "
                   "value with --basis affine gives Eq. 5 on the effective pressures.")
@click.option("--transients", default=None, type=click.Path(dir_okay=False, path_type=str),
              help="Transients (scp.transients/1) to fit the transfer functions of Eq. 4/6.")
@click.option("--max-transients", default=None, type=click.IntRange(min=2), metavar="N",
              help="Fit the transfer functions on N evenly spaced step transients "
                   "(default: all).")
@click.option("--report", default=None, type=output_path(".png", what="the report"),
              metavar="FIT.png",
              help="Draw the fit: predicted vs measured per output (with CV error), "
                   "residuals against each input, held-out step responses (--transients).")
@click.option("--json", "as_json", is_flag=True, help="Print the fit as JSON on stdout.")
def command(dataset: str, output: str, outputs: str | None, folds: int, seed: int,
            kind: str | None, basis: str, threshold: str, transients: str | None,
            max_transients: int | None, report: str | None, as_json: bool) -> None:
    """Fit the quasi-static model (Eq. 5) to DATASET and write it to --output."""
    from rich.markup import escape

    from scp import console
    from scp.commands import collect_warnings, flags
    from scp.errors import InputError
    from scp.identify.stage import identify
    from scp.model import save_model

    if folds < 2:
        raise InputError(f"option '--folds': must be at least 2, got {folds}")
    with flags(outputs="option '--outputs'", folds="option '--folds'", basis="option '--basis'",
               threshold="option '--threshold'", kind="option '--kind'"), \
            collect_warnings() as notes, \
            console.progress_callback("transfer functions",
                                      False if as_json else None) as progress:
        fitted = identify(dataset, basis, outputs=_parse_outputs(outputs), folds=folds,
                          seed=seed, threshold=_parse_threshold(threshold),
                          transients=transients, max_transients=max_transients,
                          progress=progress, kind=kind)
    data, fit, model = fitted.data, fitted.fit, fitted.model
    made_from: dict[str, Any] = {"dataset": dataset}
    if transients is not None:
        made_from["transients"] = transients
    doc = save_model(output, model, inputs=made_from)
    if report is not None:
        from pathlib import Path

        from scp.report import identify_png

        identify_png(report, model, data.P, data.Y, fit.predictions, fit.cv_predictions,
                     f"identification of {Path(output).name} from {Path(dataset).name}",
                     fitted.step_examples)
    if not as_json:  # --json: warnings and tables are in the JSON; stderr stays quiet
        for w in notes:
            console.warn(escape(w))
        _summary_tables(data, fit, model)
        console.info(f"wrote {output}")
    if as_json:
        keys = ("schema", "made_from", "kind", "basis", "inputs", "outputs", "gain", "offset",
                "identification",
                "metrics", "position_error", "data", "transfer_functions", "warnings")
        console.emit_json({"model": output, **{k: doc[k] for k in keys if k in doc}})
