"""The identification stage: a dataset in, a model with its metrics out (``scp.identify``).

Fits the static affine model of the paper's Eq. 5 (one MISO model per output, least squares
with an intercept) to an ``scp.dataset/1`` artefact and returns the ``scp.model/1`` model
``scp.solve`` inverts, with per-output metrics (MATLAB-compare fit percent, RMSE, max error,
R^2, k-fold cross-validated RMSE, standard errors of the gains), the condition of the
regression, the data it came from and any identifiability warnings. Given transients it also
fits the continuous-time transfer functions of Eq. 4/6 and reports their DC gains beside the
static gains.

With ``basis`` ``quadratic``, ``cubic`` or ``auto`` the same least squares runs on the
features of a :class:`scp.basis.Basis` (effective pressures above a threshold and their
products; threshold and, with ``auto``, degree chosen by cross-validation) and the model is
``kind: basis``; the transfer functions are then fitted per feature (a Hammerstein model).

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
    transfer_functions:           # given transients
      {method, split, transients: {path, sha256},
       outputs: {x: {order, n_zeros, delay_s, shared_denominator, validation_fit_percent,
                     order_fits: {"1": .., "2": .., "3": ..}, train_fit_percent,
                     n_train_segments, n_validation_segments, notes,
                     inputs: {p1: {numerator, denominator, dc_gain, static_gain,
                                   difference, relative_difference, identified}}}}}
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scp.errors import FitWarning, InputError, ScpWarning
from scp.identify.dataset import IdentificationData, load_dataset
from scp.models.lsq import check_folds
from scp.models.protocol import Built, ModelBase

__all__ = ["Identification", "identify", "transfer_functions"]

#: progress(done, total, what): called before each unit of work and once at the end
Progress = Callable[[int, int, str], None]


@dataclass
class Identification:
    """What :func:`identify` returns: the model and how well it fits."""

    model: ModelBase              # the scp.model/1 model; .save(path) writes it
    data: IdentificationData      # the dataset it was fitted to
    fit: Built                    # its fit: .predictions, .cv (held out), .identification
    warnings: list[str] = field(default_factory=list)  # scp's warnings issued on the way
    #: per output, the held-out step with the largest excursion and the transfer function's
    #: simulation of it: (t, measured, simulated, label); for the identify report
    step_examples: dict[str, Any] = field(default_factory=dict)

    @property
    def metrics(self) -> dict[str, Any]:
        """Per output: fit %, RMSE, max error, R^2, cross-validated RMSE and fit, stderrs."""
        return self.model.extra["metrics"]

    @property
    def selection(self) -> list[dict[str, Any]] | None:
        """The cross-validated basis candidates (None for Eq. 5 fitted directly)."""
        sel = self.model.extra["identification"].get("basis_selection")
        return None if sel is None else sel["candidates"]

    @property
    def kinds(self) -> list[dict[str, Any]] | None:
        """The model kinds compared on the same folds (kind gp or auto): each candidate's
        CV RMS and median 3-D error, which was chosen (``identification.selection``)."""
        sel = self.model.extra["identification"].get("selection")
        return None if sel is None else sel["candidates"]

    @property
    def transfer_functions(self) -> dict[str, Any] | None:
        """The Eq. 4/6 transfer-function section (None unless transients were given)."""
        return self.model.extra.get("transfer_functions")


def identify(data: IdentificationData | Any | str | os.PathLike, basis: str | None = None, *,
             outputs: list[str] | None = None, threshold: str | float | None = None,
             folds: int = 5, seed: int = 0, transients: str | os.PathLike | None = None,
             max_transients: int | None = None, progress: Progress | None = None,
             kind: str | None = None, options: dict[str, Any] | None = None
             ) -> Identification:
    """Fit a model of a registered kind (scp/models/) to a dataset; with ``transients``
    also the transfer functions of Eq. 4/6.

    ``data`` is a dataset from :func:`scp.load_dataset`, its path, or a sweep from
    :func:`scp.sweep` (``outputs`` picks the outputs to model, default x, y, z).
    ``folds``/``seed``: the k-fold cross-validation every kind is scored on.

    ``kind``: one of :func:`scp.models.kinds` (``affine`` is Eq. 5, ``basis`` Eq. 5 on a
    feature basis, ``gp`` a Gaussian process on the residuals of the better of the two), or
    ``auto``: every kind compared on the same folds, the best by 3-D tip error kept
    (scp/identify/selection.py). ``options`` are the kinds' own options by name (a kind's
    ``options``); ``basis`` and ``threshold`` are the basis kind's (``affine``, ``quadratic``,
    ``cubic`` or ``auto`` for the degrees the selection may choose; ``auto`` or a value for
    the effective pressures' threshold). Without ``kind``: basis when ``basis`` or
    ``threshold`` asks for one, else affine (Eq. 5). An option of a kind that is not fitted
    is an error."""
    given = {k: v for k, v in dict(basis=basis, threshold=threshold).items() if v is not None}
    given.update(options or {})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ScpWarning)
        result = _identify_any(data, given, outputs, folds, seed, transients,
                               max_transients, progress, kind)
    notes: list[str] = []
    for w in caught:  # the model records scp's warnings (once each); the caller sees them
        if issubclass(w.category, ScpWarning):
            if str(w.message) in notes:
                continue
            notes.append(str(w.message))
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    result.model.extra["warnings"] = notes
    result.warnings = notes
    return result


def _identify_any(data: Any, given: dict[str, Any], outputs: list[str] | None, folds: int,
                  seed: int, transients: str | os.PathLike | None,
                  max_transients: int | None, progress: Progress | None,
                  kind: str | None) -> Identification:
    from scp.identify.selection import resolve

    kind, options = resolve(kind, given)
    check_folds(folds)                # before the dataset is read
    if isinstance(data, IdentificationData):
        if outputs is not None:
            data = data.with_outputs(outputs)
    elif hasattr(data, "dataset"):  # a Sweep (scp.sweep's result)
        data = data.dataset(outputs)
    else:
        data = load_dataset(data, outputs)
    if transients is not None:   # the pair of one sweep, checked before any fit
        from scp.acquire.session import check_transients_pair

        check_transients_pair(data.meta, data.path, transients)
    built = _identify(data, folds, seed, kind, options)
    examples: dict[str, Any] = {}
    if transients is not None:
        built.model.extra["transfer_functions"] = transfer_functions(
            transients, built.model, max_transients, progress, examples)
    return Identification(model=built.model, data=data, fit=built, step_examples=examples)


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _input_box(data: Any) -> tuple[Any, Any]:
    lo = np.array([c.min for c in data.inputs])
    hi = np.array([c.max for c in data.inputs])
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        lo, hi = data.P.min(axis=0), data.P.max(axis=0)
    return lo, hi


def _identify(data: Any, folds: int, seed: int, kind: str,
              options: dict[str, dict[str, Any]]) -> Built:
    """Fit ``kind`` (every kind for ``auto``) on one set of folds, build the chosen
    candidate on all data and assemble the model's sections (module docstring)."""
    import time

    from scp import models
    from scp.identify.selection import AUTO, FitContext, select
    from scp.uncertainty import DataRegion

    lo, hi = _input_box(data)
    t_start = time.perf_counter()
    ctx = FitContext(data, folds, seed, lo, hi, options)
    sel = select(ctx, kind)
    best = sel.chosen
    built = models.get(best.kind).build(ctx.for_kind(best.kind), best)
    ident = {k: v for k, v in built.identification.items()
             if k not in built.after_selection}
    ident["seed"] = seed
    ident.update(ctx.records)
    if kind == AUTO or len(sel.candidates) > 1:
        ident["selection"] = {
            "requested": kind, "chosen": best.kind,
            "criterion": sel.criterion,
            "folds": folds, "seed": seed,
            "note": "every candidate on the same folds; the basis candidate's degree and "
                    "thresholds and the GP's hyperparameters were chosen on all folds, so "
                    "their CV errors are slightly optimistic",
            "candidates": sel.table()}
        if sel.left_out:
            ident["selection"]["left_out"] = sel.left_out
    ident.update({k: built.identification[k] for k in built.after_selection})
    extra: dict[str, Any] = {"identification": ident, "metrics": _metrics(data, built)}
    pe = _position_error(data, built)
    if pe is not None:
        extra["position_error"] = pe
    extra["data"] = _data_section(data)
    extra["warnings"] = []  # filled by identify with the warnings issued on the way
    ident["seconds"] = round(time.perf_counter() - t_start, 2)
    built.model.extra = extra
    built.model.region = DataRegion.from_data(data.P)
    return built


def _metrics(data: Any, built: Built) -> dict[str, Any]:
    """Per output, from (measured, predicted, held out) whatever the kind: fit %, RMSE,
    max error, R^2, CV RMSE and fit %, and the coefficients' standard errors if it has
    them."""
    from scp.identify.affine import OutputMetrics, max_abs_error, r_squared, rmse
    from scp.identify.metrics import fit_percent

    Y, pred, cv = data.Y, built.predictions, built.cv
    out = {}
    for i, ch in enumerate(data.outputs):
        se = built.stderr[i] if built.stderr is not None else (None, None)
        out[ch.name] = OutputMetrics(
            fit_percent=fit_percent(Y[:, i], pred[:, i]),
            rmse=rmse(Y[:, i], pred[:, i]),
            max_abs_error=max_abs_error(Y[:, i], pred[:, i]),
            r_squared=r_squared(Y[:, i], pred[:, i]),
            cv_rmse=None if cv is None else rmse(Y[:, i], cv[:, i]),
            cv_fit_percent=None if cv is None else fit_percent(Y[:, i], cv[:, i]),
            gain_stderr=se[0], offset_stderr=se[1]).to_doc(ch.unit)
    return out


def _position_error(data: Any, fit: Built) -> dict[str, Any] | None:
    """The 3-D tip error section, when x, y, z are outputs with one unit."""
    from scp.identify.affine import position_error_summary

    names = [ch.name for ch in data.outputs]
    pos_idx = [names.index(n) for n in ("x", "y", "z") if n in names]
    if len(pos_idx) != 3 or len({data.outputs[i].unit for i in pos_idx}) != 1:
        return None
    resid = fit.predictions[:, pos_idx] - data.Y[:, pos_idx]
    pe: dict[str, Any] = {"unit": data.outputs[pos_idx[0]].unit,
                          "fit": position_error_summary(np.linalg.norm(resid, axis=1))}
    if fit.cv is not None:
        cv_resid = fit.cv[:, pos_idx] - data.Y[:, pos_idx]
        pe["cross_validated"] = position_error_summary(np.linalg.norm(cv_resid, axis=1))
    return pe


def _data_section(data: Any) -> dict[str, Any]:
    """The ``data`` section: the dataset it came from and its inputs' ranges."""
    out: dict[str, Any] = {
        "dataset": {"path": str(data.path), "sha256": data.sha256},
        "n_configurations": data.n_configurations,
        "excluded_configurations": data.excluded,
        "distinct_configurations": int(np.unique(data.P, axis=0).shape[0]),
        "inputs": data.input_ranges(),
    }
    for key in ("rig", "tip_sensor"):
        if data.meta.get(key) is not None:
            out[key] = data.meta[key]
    return out


def transfer_functions(transients: str | os.PathLike, model: ModelBase,
                       max_transients: int | None = None,
                       progress: Progress | None = None,
                       examples: dict[str, Any] | None = None) -> dict[str, Any]:
    """Per output, the MISO transfer functions of Eq. 6, X(s) = sum_j G_xj(s) P_j(s), fitted
    by output-error minimisation (scp.identify.tfest) on alternate step transients and scored
    on the others; order 1..3 chosen by held-out fit. Each G_xj's DC gain G_xj(0) is set
    beside the static gain K_xj of Eq. 5 and their difference. Returns the model's
    ``transfer_functions`` section; caveats are issued as :class:`scp.errors.FitWarning`."""
    try:
        from scp.identify import tfest
    except ImportError:
        raise InputError(f"{transients}: transfer-function estimation "
                         f"(scp.identify.tfest) is not available in this build") from None
    from scp.artefacts import read_parquet, sha256_file

    path = str(transients)
    if model.linear_part() is None:
        raise InputError(f"{path}: the transfer functions are compared with static gains; "
                         f"a {model.kind} model has none")
    frame, _meta = read_parquet(path, "transients")
    outputs: dict[str, Any] = {}
    for i, ch in enumerate(model.outputs):
        if progress is not None:
            progress(i, len(model.outputs), ch.name)
        outputs[ch.name] = _output_transfer_functions(tfest, frame, path, model, i,
                                                      max_transients, examples)
    if progress is not None:
        progress(len(model.outputs), len(model.outputs), "")
    return {
        "method": "continuous-time MISO transfer functions (Eq. 4, 6) by output-error "
                  "prediction-error minimisation; order 1-3 chosen by held-out fit",
        "split": "by distinct step (repeats of a step stay together): alternate distinct "
                 "steps fit and validate "
                 "(the validation fit also chooses the order)",
        "transients": {"path": path, "sha256": sha256_file(path)},
        "outputs": outputs,
    }


def _output_transfer_functions(tfest: Any, frame: Any, path: str, model: ModelBase, i: int,
                               max_transients: int | None = None,
                               examples: dict[str, Any] | None = None) -> dict[str, Any]:
    """One output's section: order, held-out fit, and per input G_xj with its DC gain
    (and in ``examples`` the held-out step drawn by the identify report)."""
    ch = model.outputs[i]
    in_cols = [c.column for c in model.inputs]
    lin = model.linear_part()   # the x = K phi(p) + c part: its gains and features
    names = lin.feature_names
    segs = tfest.segments_from_transients(frame, ch.column, in_cols, where=str(path))
    if not model.is_affine:
        # Hammerstein form: the commanded pressures pass through the model's basis phi, and
        # each feature gets its G (piecewise-constant set-points stay piecewise constant)
        segs = [tfest.Segment(t=sg.t, u=lin.basis.features(sg.u), y=sg.y,
                              u0=lin.basis.features(sg.u0)[0], y0=sg.y0, name=sg.name,
                              t_step=sg.t_step) for sg in segs]
    # A transient whose set-point did not change (e.g. a zero vector commanded from vented)
    # has no step to identify a G_xj from; it is left out of both fit and validation.
    stepped = [sg for sg in segs if sg.increments()[0].size]
    if len(stepped) < len(segs) and i == 0:
        warnings.warn(f"transfer functions: {len(segs) - len(stepped)} of {len(segs)} "
                      f"transients have no input step and are left out", FitWarning,
                      stacklevel=3)
    segs = stepped
    n_available = len(segs)
    if max_transients is not None and len(segs) > max_transients:
        # an evenly spaced, deterministic subset across the whole sweep (all passes)
        keep = np.unique(np.linspace(0, len(segs) - 1, max_transients).round().astype(int))
        segs = [segs[k] for k in keep]
        if i == 0:
            warnings.warn(f"transfer functions: fitted on {len(segs)} of {n_available} step "
                          f"transients (max_transients)", FitWarning, stacklevel=3)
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
    for w in caught:  # said again with the output's name
        warnings.warn(f"transfer function {ch.name}: {w.message}", FitWarning, stacklevel=3)
    if examples is not None and val:
        # the held-out step with the largest excursion, for the identify report
        big = max(val, key=lambda sg: float(np.max(np.abs(sg.y - sg.y0))))
        sim = tf.simulate(big)
        examples[ch.name] = (big.t, big.y, sim,
                             f"(fit {tfest.fit_percent(big.y, sim):.0f} %)")
    dc = tf.dc_gains
    per_input: dict[str, Any] = {}
    for j, name in enumerate(names):
        static = float(lin.gain[i, j])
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
