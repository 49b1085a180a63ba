"""``scp identify dataset.parquet -o model.yaml``: fit the quasi-static model.

Parses the options, calls :func:`scp.identify.stage.identify` (a model of a registered kind,
scp/models/, and with ``--transients`` the transfer functions of Eq. 4/6; the model's sections
are documented there), prints the tables and writes the ``scp.model/1`` artefact. ``--kind``
and each kind's own options come from the registry.
"""

from __future__ import annotations

from typing import Any

import click

from scp import models
from scp.commands import epilog, output_path
from scp.identify.selection import choices as kind_choices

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


def _f(v: float | None, fmt: str = ".3g") -> str:
    return "-" if v is None else format(v, fmt)


def _table(title: str, columns: tuple[str, ...], left: tuple[str, ...]) -> Any:
    from rich.table import Table

    t = Table(title=title, title_justify="left")
    for col in columns:
        t.add_column(col, justify="left" if col in left else "right")
    return t


def _summary_tables(data: Any, fit: Any, model: Any) -> None:
    """The fit, the model selection, the kind's own lines (a basis's thresholds), the gains
    (Eq. 5), the regression's condition and the transfer functions, on stderr."""
    from rich.markup import escape

    from scp import console

    con = console.console()
    con.print(_fit_table(data, model))
    sel = model.extra["identification"].get("selection")
    if sel:
        con.print(_selection_table(sel))
    for line in model.summary_lines(data.inputs[0].unit):
        con.print(line)
    if model.affine_part() is not None:
        con.print(_gains_table(data, model))
    line = _condition_line(model)
    if line:
        con.print(escape(line))
    tfs = model.extra.get("transfer_functions")
    if tfs:
        con.print(_tf_table(tfs, model.is_affine))


def _fit_table(data: Any, model: Any) -> Any:
    title = getattr(model, "fit_title", None) or model.label
    t = _table(f"{title}: {data.n_configurations} configurations, {len(data.inputs)} inputs",
               ("output", "unit", "fit %", "RMSE", "max |err|", "R²", "CV RMSE", "CV fit %"),
               ("output", "unit"))
    for ch in data.outputs:
        m = model.extra["metrics"][ch.name]
        t.add_row(ch.name, ch.unit, _f(m["fit_percent"], ".1f"), _f(m["rmse"]),
                  _f(m["max_abs_error"]), _f(m["r_squared"], ".3f"), _f(m["cv_rmse"]),
                  _f(m["cv_fit_percent"], ".1f"))
    return t


def _candidate(c: dict[str, Any]) -> str:
    """One line for a model-selection candidate (its kind says what it is)."""
    return models.get(c["kind"]).describe_candidate(c)


def _selection_table(sel: dict[str, Any]) -> Any:
    st = _table(f"model selection ({sel['folds']}-fold CV, the same folds for every "
                f"kind): {sel['criterion']}",
                ("kind", "model", "CV RMS", "CV median", "s", "chosen"), ("kind", "model"))
    for c in sel["candidates"]:
        st.add_row(c["kind"], _candidate(c), _f(c["cv_rms"]), _f(c["cv_median"]),
                   _f(c["seconds"], ".1f"), "*" if c["chosen"] else "")
    return st


def _gains_table(data: Any, model: Any) -> Any:
    from rich.table import Table

    gain, offset = model.affine_part()
    metrics = model.extra["metrics"]
    g = Table(title="gains ± standard error (output unit per input unit)", title_justify="left")
    g.add_column("input", no_wrap=True)
    for ch in data.outputs:
        g.add_column(f"{ch.name} ({ch.unit})" if ch.unit else ch.name, justify="right",
                     no_wrap=True)
    outs = [metrics[ch.name] for ch in data.outputs]
    for j, inp in enumerate(data.inputs):
        g.add_row(f"{inp.name} ({inp.unit})" if inp.unit else inp.name,
                  *[f"{gain[i, j]:.4g} ± {_f(m['gain_stderr'][j], '.2g')}"
                    for i, m in enumerate(outs)])
    g.add_row("offset", *[f"{offset[i]:.4g} ± {_f(m['offset_stderr'], '.2g')}"
                          for i, m in enumerate(outs)])
    return g


def _condition_line(model: Any) -> str:
    """The regression's condition (kinds fitted by least squares) and the median 3-D error."""
    ident = model.extra["identification"]
    parts = []
    if ident.get("condition", False) is not False:
        parts.append(f"condition of [{model.regressors}, 1]: {_f(ident['condition'])} "
                     f"(columns scaled: {_f(ident['condition_scaled'])})")
    pe = model.extra.get("position_error")
    if pe:
        text = f"median 3-D error {pe['fit']['median']:.3g} {pe['unit']}"
        if "cross_validated" in pe:
            text += (f", {ident['folds']}-fold cross-validated "
                     f"{pe['cross_validated']['median']:.3g} {pe['unit']}")
        parts.append(text)
    return "; ".join(parts)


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


def _all_options() -> list[Any]:
    """Every kind's identify options (the first kind declaring a name owns it)."""
    seen: dict[str, Any] = {}
    for name in models.kinds():
        for opt in models.get(name).options:
            seen.setdefault(opt.name, (name, opt))
    return [opt for _, opt in seen.values()]


def _kind_options(f: Any) -> Any:
    """The ``--NAME`` options the registered kinds declare (scp/models/protocol.py)."""
    owners = {}
    for name in models.kinds():
        for opt in models.get(name).options:
            owners.setdefault(opt.name, name)
    for opt in reversed(_all_options()):
        default = opt.default if not isinstance(opt.default, tuple) else ",".join(opt.default)
        f = click.option(opt.flag, opt.name, default=None, metavar=opt.metavar,
                         type=click.Choice(opt.choices) if opt.choices else None,
                         help=f"[{owners[opt.name]}] {opt.help} Default: {default}.")(f)
    return f


@click.command("identify", epilog=epilog(
    "scp identify out/dataset.parquet -o out/model.yaml --report out/fit.png",
    "scp identify out/dataset.parquet --basis auto --transients out/transients.parquet \\",
    "    -o out/model.yaml",
    "scp identify datasets/asl-trunk/dataset.parquet -o asl.yaml --json | jq .metrics",
    "scp identify out/d0.parquet out/d1.parquet out/validation.parquet -o out/model.yaml"))
@click.argument("datasets", nargs=-1, required=True,
                type=click.Path(dir_okay=False, path_type=str))
@click.option("-o", "--output", required=True, type=output_path(".yaml", ".yml", what="a model"),
              help="Model to write (scp.model/1 YAML).")
@click.option("--outputs", "outputs", default=None, metavar="x,y,z",
              help="Outputs to model, comma-separated (default x,y,z; e.g. "
                   "x,y,z,roll,pitch,yaw).")
@click.option("--folds", default=5, show_default=True, type=int,
              help="Folds of the cross-validated RMSE.")
@click.option("--seed", default=0, show_default=True, type=int,
              help="Seed of the cross-validation shuffle.")
@click.option("--kind", "kind", default=None, type=click.Choice(kind_choices()),
              help="The model kind (scp/models/): affine: the paper's model, Eq. 5 (the "
                   "default unless --basis or --threshold asks for a basis). basis: Eq. 5 on "
                   "a feature basis (see --basis). gp: a Gaussian process on the residuals "
                   "of the better of the two. auto: every kind on the same cross-validation "
                   "folds, the best by 3-D tip error kept. Plug-in kinds (docs/plugins.md) "
                   "are listed too; each kind's options are marked [kind].")
@_kind_options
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
def command(datasets: tuple[str, ...], output: str, outputs: str | None, folds: int, seed: int,
            kind: str | None, transients: str | None, max_transients: int | None,
            report: str | None, as_json: bool, **kind_options: Any) -> None:
    """Fit the quasi-static model (Eq. 5, or a kind of --kind) to DATASETS and write it to
    --output.

    Several files make one dataset: the first a dataset (scp sweep, import-csv), then more
    datasets, validation tables (scp validate) or reach tables (scp reach) of the same rig
    and calibration; their settled equilibria are fitted together."""
    from rich.markup import escape

    from scp import console
    from scp.commands import collect_warnings, flags
    from scp.identify.stage import identify
    from scp.model import save_model

    given = {k: v for k, v in kind_options.items() if v is not None}
    with flags(outputs="option '--outputs'", folds="option '--folds'", kind="option '--kind'",
               **{o.name: f"option '{o.flag}'" for o in _all_options()}), \
            collect_warnings() as notes, \
            console.progress_callback("transfer functions",
                                      False if as_json else None) as progress:
        fitted = identify(datasets[0] if len(datasets) == 1 else list(datasets),
                          outputs=_parse_outputs(outputs), folds=folds, seed=seed,
                          transients=transients, max_transients=max_transients,
                          progress=progress, kind=kind, options=given)
    data, fit, model = fitted.data, fitted.fit, fitted.model
    made_from: dict[str, Any] = {("dataset" if k == 0 else f"dataset_{k + 1}"): path
                                 for k, path in enumerate(datasets)}
    dataset = datasets[0]
    if transients is not None:
        made_from["transients"] = transients
    doc = save_model(output, model, inputs=made_from)
    if report is not None:
        from pathlib import Path

        from scp.report import identify_png

        identify_png(report, model, data.P, data.Y, fit.predictions, fit.cv,
                     f"identification of {Path(output).name} from {Path(dataset).name}",
                     fitted.step_examples)
    if not as_json:  # --json: warnings and tables are in the JSON; stderr stays quiet
        for w in notes:
            console.warn(escape(w))
        _summary_tables(data, fit, model)
        console.info(f"wrote {output}")
    if as_json:
        head, body = model.json_keys()
        keys = ("schema", "made_from", "kind", *head, "inputs", "outputs", *body,
                "identification",
                "metrics", "position_error", "data", "transfer_functions", "warnings")
        console.emit_json({"model": output, **{k: doc[k] for k in keys if k in doc}})
