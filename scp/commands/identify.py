"""``scp identify dataset.parquet -o model.yaml``: fit the quasi-static model.

Fits the static affine model of the paper's Eq. 5 (one MISO model per output, least squares
with an intercept) to an ``scp.dataset/1`` artefact and writes the ``scp.model/1`` artefact
``scp solve`` inverts, with per-output metrics (MATLAB-compare fit percent, RMSE, max error,
R^2, k-fold cross-validated RMSE, standard errors of the gains), the condition of the
regression, the data it came from and any identifiability warnings. With ``--transients``
it also fits the continuous-time transfer functions of Eq. 4/6 and reports their DC gains
beside the static gains.

With ``--basis quadratic|cubic|auto`` the same least squares runs on the features of a
:class:`scp.basis.Basis` (effective pressures above a threshold and their products; threshold
and, with ``auto``, degree chosen by cross-validation) and the model is ``kind: basis``; the
transfer functions are then fitted per feature (a Hammerstein model).

Sections the model gets besides its core (kept verbatim by :mod:`scp.model`)::

    identification: {method, condition, condition_scaled, residual_dof, folds, seed,
                     basis_selection: {requested, threshold, criterion, candidates}}
    metrics:                      # per output, in the output's unit
      x: {unit, fit_percent, rmse, max_abs_error, r_squared, cv_rmse, cv_fit_percent,
          gain_stderr: [per input], offset_stderr}
    position_error:               # 3-D tip error, when x, y, z share a unit
      {unit, fit: {median, mean, rms, p95, max}, cross_validated: {...}}
    data: {dataset: {path, sha256}, n_configurations, excluded_configurations,
           distinct_configurations, inputs: [{name, unit, min, max, data_min, data_max,
           distinct_values}], rig, tip_sensor}
    warnings: [...]
    transfer_functions:           # with --transients
      {method, split, transients: {path, sha256},
       outputs: {x: {order, n_zeros, delay_s, shared_denominator, validation_fit_percent,
                     order_fits: {"1": .., "2": .., "3": ..}, train_fit_percent,
                     n_train_segments, n_validation_segments, notes,
                     inputs: {p1: {numerator, denominator, dc_gain, static_gain,
                                   difference, relative_difference, identified}}}}}
"""

from __future__ import annotations

from typing import Any

import click

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": "model"}


def _parse_outputs(value: str | None) -> list[str] | None:
    if value is None:
        return None
    names = [v.strip() for v in value.split(",") if v.strip()]
    if not names:
        from scp.errors import InputError

        raise InputError("option '--outputs': give output names separated by commas, "
                         "e.g. x,y,z")
    return names


def _finite_or_none(v: float) -> float | None:
    import math

    return float(v) if math.isfinite(v) else None


BASES = ("affine", "quadratic", "cubic", "auto")
_DEGREES = {"affine": (1,), "quadratic": (2,), "cubic": (3,), "auto": (1, 2, 3)}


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


def identify_dataset(dataset_path: str, outputs: list[str] | None = None, folds: int = 5,
                     seed: int = 0, basis: str = "affine",
                     threshold: str | float = "auto") -> tuple[Any, Any, Any]:
    """Load a dataset and fit Eq. 5, or Eq. 5 on a feature basis: (data, fit, Model).

    ``basis`` ``affine`` is the paper's Eq. 5 on the pressures themselves; ``quadratic`` /
    ``cubic`` fit the same least squares on the effective pressures above a threshold and
    their products (scp.basis), the threshold chosen by cross-validation (``auto``) or given;
    ``auto`` also chooses the degree (1-3) by cross-validation."""
    import numpy as np

    from scp.errors import InputError
    from scp.identify.affine import fit_affine, fit_basis, position_error_summary, select_basis
    from scp.identify.dataset import load_dataset
    from scp.model import Model

    if basis not in BASES:
        raise InputError(f"option '--basis': {basis!r} is not one of {', '.join(BASES)}")
    data = load_dataset(dataset_path, outputs)
    names_in = [c.name for c in data.inputs]
    selection = None
    if basis == "affine" and threshold == "auto":  # Eq. 5 itself
        chosen = None
        fit = fit_affine(data.P, data.Y, folds=folds, seed=seed, input_names=names_in)
    else:
        lo = np.array([c.min for c in data.inputs])
        hi = np.array([c.max for c in data.inputs])
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            lo, hi = data.P.min(axis=0), data.P.max(axis=0)
        if threshold != "auto" and np.any(threshold >= hi):
            raise InputError(f"option '--threshold': {threshold:g} is not below every input's "
                             f"maximum ({np.min(hi):g})")
        chosen, selection = select_basis(data.P, data.Y, names_in, lo, hi,
                                         degrees=_DEGREES[basis], thresholds=threshold,
                                         folds=folds, seed=seed)
        if chosen.degree == 1 and np.all(np.asarray(chosen.threshold) <= lo):
            # no input ever below its threshold: the candidate is Eq. 5 itself, which the
            # exact affine solver inverts
            chosen = None
            fit = fit_affine(data.P, data.Y, folds=folds, seed=seed, input_names=names_in)
        else:
            fit = fit_basis(data.P, data.Y, chosen, folds=folds, seed=seed)
    metrics = {ch.name: fit.metrics[i].to_doc(ch.unit) for i, ch in enumerate(data.outputs)}
    names = [ch.name for ch in data.outputs]
    n_coef = len(data.inputs) if chosen is None else chosen.n_features
    ident: dict[str, Any] = {
        "method": "ordinary least squares with an intercept (Eq. 5)" if chosen is None else
                  f"ordinary least squares with an intercept on a degree-{chosen.degree} "
                  f"basis of effective pressures (Eq. 5 with phi(p) for p)",
        "condition": _finite_or_none(fit.condition),
        "condition_scaled": _finite_or_none(fit.condition_scaled),
        "residual_dof": int(data.n_configurations - n_coef - 1),
        "folds": fit.folds,
        "seed": seed,
    }
    if selection is not None:
        ident["basis_selection"] = {
            "requested": basis, "threshold": threshold,
            "criterion": "mean normalised cross-validated squared error over outputs",
            "candidates": selection}
    extra: dict[str, Any] = {"identification": ident, "metrics": metrics}
    pos_idx = [names.index(n) for n in ("x", "y", "z") if n in names]
    if len(pos_idx) == 3 and len({data.outputs[i].unit for i in pos_idx}) == 1:
        unit = data.outputs[pos_idx[0]].unit
        resid = fit.predictions[:, pos_idx] - data.Y[:, pos_idx]
        pe: dict[str, Any] = {"unit": unit,
                              "fit": position_error_summary(np.linalg.norm(resid, axis=1))}
        if fit.cv_predictions is not None:
            cv_resid = fit.cv_predictions[:, pos_idx] - data.Y[:, pos_idx]
            pe["cross_validated"] = position_error_summary(np.linalg.norm(cv_resid, axis=1))
        extra["position_error"] = pe
    extra["data"] = {
        "dataset": {"path": str(data.path), "sha256": data.sha256},
        "n_configurations": data.n_configurations,
        "excluded_configurations": data.excluded,
        "distinct_configurations": int(np.unique(data.P, axis=0).shape[0]),
        "inputs": data.input_ranges(),
    }
    for key in ("rig", "tip_sensor"):
        if data.meta.get(key) is not None:
            extra["data"][key] = data.meta[key]
    extra["warnings"] = list(data.warnings) + list(fit.warnings)
    model = Model(data.inputs, data.outputs, fit.gain, fit.offset, extra, chosen)
    return data, fit, model


def transfer_function_section(transients_path: str, model: Any,
                              max_transients: int | None = None) -> dict[str, Any]:
    """Fit Eq. 4/6 transfer functions to recorded transients (see scp.identify.tfest)."""
    from scp.errors import InputError

    try:
        import scp.identify.tfest  # noqa: F401
    except ImportError:
        raise InputError(f"{transients_path}: transfer-function estimation "
                         f"(scp.identify.tfest) is not available in this build") from None
    return _transfer_functions(transients_path, model, max_transients)


def _transfer_functions(path: str, model: Any, max_transients: int | None = None
                        ) -> dict[str, Any]:
    """Per output, the MISO transfer functions of Eq. 6, X(s) = sum_j G_xj(s) P_j(s), fitted
    by output-error minimisation (scp.identify.tfest) on alternate step transients and scored
    on the others; order 1..3 chosen by held-out fit. Each G_xj's DC gain G_xj(0) is set
    beside the static gain K_xj of Eq. 5 and their difference."""
    from scp import console
    from scp.artefacts import read_parquet, sha256_file
    from scp.identify import tfest

    frame, _meta = read_parquet(path, "transients")
    notes: list[str] = []
    outputs: dict[str, Any] = {}
    bar = console.progress(transient=True)
    with bar:
        task = bar.add_task("transfer functions", total=len(model.outputs), status="")
        for i, ch in enumerate(model.outputs):
            bar.update(task, status=ch.name)
            outputs[ch.name] = _output_transfer_functions(tfest, frame, path, model, i, notes,
                                                          max_transients)
            bar.advance(task)
    return {
        "method": "continuous-time MISO transfer functions (Eq. 4, 6) by output-error "
                  "prediction-error minimisation; order 1-3 chosen by held-out fit",
        "split": "by distinct step (repeats of a step stay together): alternate distinct "
                 "steps fit and validate "
                 "(the validation fit also chooses the order)",
        "transients": {"path": str(path), "sha256": sha256_file(path)},
        "outputs": outputs,
        "warnings": notes,
    }


def _output_transfer_functions(tfest: Any, frame: Any, path: str, model: Any, i: int,
                               notes: list[str], max_transients: int | None = None
                               ) -> dict[str, Any]:
    """One output's section: order, held-out fit, and per input G_xj with its DC gain."""
    import math
    import warnings

    import numpy as np

    from scp.errors import InputError

    ch = model.outputs[i]
    in_cols = [c.column for c in model.inputs]
    names = model.feature_names
    segs = tfest.segments_from_transients(frame, ch.column, in_cols, where=str(path))
    if not model.is_affine:
        # Hammerstein form: the commanded pressures pass through the model's basis phi, and
        # each feature gets its G (piecewise-constant set-points stay piecewise constant)
        segs = [tfest.Segment(t=sg.t, u=model.basis.features(sg.u), y=sg.y,
                              u0=model.basis.features(sg.u0)[0], y0=sg.y0, name=sg.name,
                              t_step=sg.t_step) for sg in segs]
    # A transient whose set-point did not change (e.g. a zero vector commanded from vented)
    # has no step to identify a G_xj from; it is left out of both fit and validation.
    stepped = [sg for sg in segs if sg.increments()[0].size]
    if len(stepped) < len(segs) and i == 0:
        notes.append(f"transfer functions: {len(segs) - len(stepped)} of {len(segs)} "
                     f"transients have no input step and are left out")
    segs = stepped
    n_available = len(segs)
    if max_transients is not None and len(segs) > max_transients:
        # an evenly spaced, deterministic subset across the whole sweep (all passes)
        keep = np.unique(np.linspace(0, len(segs) - 1, max_transients).round().astype(int))
        segs = [segs[k] for k in keep]
        if i == 0:
            notes.append(f"transfer functions: fitted on {len(segs)} of {n_available} step "
                         f"transients (--max-transients)")
    if len(segs) < 2:
        raise InputError(f"{path}: {len(segs)} step transient for output '{ch.name}'; "
                         f"need at least 2 (one to fit, one to validate)")
    train, val = tfest.split_by_step(segs)
    if not train or not val:
        train, val = tfest.split_alternate(segs)  # one distinct step only: its repeats
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", tfest.TfestWarning)
        tf, fits = tfest.select_order(train, val, input_names=names, output_name=ch.name,
                                      denominator="auto" if model.is_affine else "shared")
    for w in caught:
        if issubclass(w.category, tfest.TfestWarning):
            msg = f"transfer function {ch.name}: {w.message}"
            if msg not in notes:
                notes.append(msg)
    dc = tf.dc_gains
    per_input: dict[str, Any] = {}
    for j, name in enumerate(names):
        static = float(model.gain[i, j])
        entry: dict[str, Any] = {
            "numerator": [float(v) for v in tf.numerators[j]],
            "denominator": [float(v) for v in tf.denominators[j]],
            "dc_gain": _finite_or_none(float(dc[j])),
            "static_gain": static,
            "difference": _finite_or_none(float(dc[j]) - static),
            "identified": bool(tf.identified[j]),
        }
        if static != 0.0 and math.isfinite(float(dc[j])):
            entry["relative_difference"] = (float(dc[j]) - static) / abs(static)
        per_input[name] = entry
    return {
        "order": int(tf.order),
        "n_zeros": int(tf.n_zeros),
        "delay_s": float(tf.delay),
        "shared_denominator": bool(tf.shared_denominator),
        "validation_fit_percent": _finite_or_none(float(fits[tf.order])),
        "order_fits": {str(o): _finite_or_none(float(f)) for o, f in sorted(fits.items())},
        "train_fit_percent": _finite_or_none(float(tf.fit_percent)),
        "n_transients": n_available,
        "n_train_segments": len(train),
        "n_validation_segments": len(val),
        "inputs": per_input,
        "notes": list(tf.notes),
    }


def _summary_tables(data: Any, fit: Any, model: Any) -> None:
    from rich.markup import escape
    from rich.table import Table

    from scp import console

    con = console.console()
    t = Table(title=f"Eq. 5 least squares{'' if model.is_affine else ' on the basis'}: "
                    f"{data.n_configurations} configurations, {len(data.inputs)} inputs",
              title_justify="left")
    for col in ("output", "unit", "fit %", "RMSE", "max |err|", "R²", "CV RMSE", "CV fit %"):
        t.add_column(col, justify="left" if col in ("output", "unit") else "right")

    def f(v: float | None, fmt: str = ".3g") -> str:
        return "-" if v is None else format(v, fmt)

    for ch in data.outputs:
        m = model.extra["metrics"][ch.name]
        t.add_row(ch.name, ch.unit, f(m["fit_percent"], ".1f"), f(m["rmse"]),
                  f(m["max_abs_error"]), f(m["r_squared"], ".3f"), f(m["cv_rmse"]),
                  f(m["cv_fit_percent"], ".1f"))
    con.print(t)
    if not model.is_affine:
        b = model.basis
        th = "none" if b.threshold is None else \
            f"{', '.join(sorted({f'{v:g}' for v in b.threshold}))} {data.inputs[0].unit}"
        con.print(f"basis: degree {b.degree}, threshold {th}, {b.n_features} features "
                  "(the gains per feature are in the model file)")
    g = Table(title="gains ± standard error (output unit per input unit)", title_justify="left")
    g.add_column("input", no_wrap=True)
    for ch in data.outputs:
        g.add_column(f"{ch.name} ({ch.unit})" if ch.unit else ch.name, justify="right",
                     no_wrap=True)
    for j, inp in enumerate(data.inputs):
        g.add_row(f"{inp.name} ({inp.unit})" if inp.unit else inp.name,
                  *[f"{fit.gain[i, j]:.4g} ± {f(fit.metrics[i].gain_stderr[j], '.2g')}"
                    for i in range(len(data.outputs))])
    g.add_row("offset", *[f"{fit.offset[i]:.4g} ± {f(fit.metrics[i].offset_stderr, '.2g')}"
                          for i in range(len(data.outputs))])
    if model.is_affine:
        con.print(g)
    ident = model.extra["identification"]
    line = (f"condition of [{'P' if model.is_affine else 'phi(P)'}, 1]: "
            f"{f(ident['condition'])} "
            f"(columns scaled: {f(ident['condition_scaled'])})")
    pe = model.extra.get("position_error")
    if pe:
        line += f"; median 3-D error {pe['fit']['median']:.3g} {pe['unit']}"
        if "cross_validated" in pe:
            line += (f", {fit.folds}-fold cross-validated "
                     f"{pe['cross_validated']['median']:.3g} {pe['unit']}")
    con.print(escape(line))
    tfs = model.extra.get("transfer_functions")
    if tfs:
        tt = Table(title="transfer functions (Eq. 4/6): DC gain vs static gain",
                   title_justify="left")
        for col in ("output", "input", "order", "DC gain", "static gain", "difference",
                    "held-out fit %"):
            tt.add_column(col, justify="left" if col in ("output", "input") else "right")
        for out_name, sec in tfs.get("outputs", {}).items():
            if not model.is_affine:  # one row per output: the worst feature's difference
                pairs = [(abs(g_["difference"]), abs(g_["static_gain"]))
                         for g_ in sec.get("inputs", {}).values()
                         if g_.get("difference") is not None]
                worst = max((d for d, _ in pairs), default=None)
                top = max((k for _, k in pairs), default=0.0)
                tt.add_row(out_name, f"{len(sec.get('inputs', {}))} features",
                           str(sec.get("order", "")), "-", f"max {top:.3g}",
                           "-" if worst is None else
                           f"max {worst:.3g}" + (f" ({100 * worst / top:.0f} %)" if top else ""),
                           f(sec.get("validation_fit_percent"), ".1f"))
                continue
            for in_name, g_ in sec.get("inputs", {}).items():
                tt.add_row(out_name, in_name, str(sec.get("order", "")),
                           f(g_.get("dc_gain"), ".4g"), f(g_.get("static_gain"), ".4g"),
                           f(g_.get("difference"), ".3g"), f(sec.get("validation_fit_percent"),
                                                             ".1f"))
        con.print(tt)


@click.command("identify")
@click.argument("dataset", type=click.Path(dir_okay=False, path_type=str))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=str),
              help="Model to write (scp.model/1 YAML).")
@click.option("--outputs", "outputs", default=None, metavar="x,y,z",
              help="Outputs to model, comma-separated (default x,y,z; e.g. "
                   "x,y,z,roll,pitch,yaw).")
@click.option("--folds", default=5, show_default=True, type=int,
              help="Folds of the cross-validated RMSE.")
@click.option("--seed", default=0, show_default=True, type=int,
              help="Seed of the cross-validation shuffle.")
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
@click.option("--json", "as_json", is_flag=True, help="Print the fit as JSON on stdout.")
def command(dataset: str, output: str, outputs: str | None, folds: int, seed: int,
            basis: str, threshold: str, transients: str | None, max_transients: int | None,
            as_json: bool) -> None:
    """Fit the quasi-static model (Eq. 5) to DATASET and write it to --output."""
    from rich.markup import escape

    from scp import console
    from scp.errors import InputError
    from scp.model import save_model

    if folds < 2:
        raise InputError(f"option '--folds': must be at least 2, got {folds}")
    data, fit, model = identify_dataset(dataset, _parse_outputs(outputs), folds, seed, basis,
                                        _parse_threshold(threshold))
    made_from: dict[str, Any] = {"dataset": dataset}
    if transients is not None:
        model.extra["transfer_functions"] = transfer_function_section(transients, model,
                                                                      max_transients)
        model.extra["warnings"].extend(model.extra["transfer_functions"].pop("warnings", []))
        made_from["transients"] = transients
    doc = save_model(output, model, inputs=made_from)
    for w in model.extra["warnings"]:
        console.warn(escape(w))
    _summary_tables(data, fit, model)
    console.info(f"wrote {output}")
    if as_json:
        keys = ("schema", "made_from", "kind", "basis", "inputs", "outputs", "gain", "offset",
                "identification",
                "metrics", "position_error", "data", "transfer_functions", "warnings")
        console.emit_json({"model": output, **{k: doc[k] for k in keys if k in doc}})
