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

from scp.basis import BASES, BASIS_DEGREES
from scp.errors import FitWarning, InputError, ScpWarning
from scp.identify.dataset import IdentificationData, load_dataset
from scp.model import Model

__all__ = ["Identification", "KINDS", "identify", "transfer_functions"]

#: The model kinds ``identify`` fits (``auto``: all of them, the best by CV kept).
KINDS = ("affine", "basis", "gp", "auto")

#: progress(done, total, what): called before each unit of work and once at the end
Progress = Callable[[int, int, str], None]


@dataclass
class Identification:
    """What :func:`identify` returns: the model and how well it fits."""

    model: Model                  # the scp.model/1 model; .save(path) writes it
    data: IdentificationData      # the dataset it was fitted to
    fit: Any                      # the least-squares fit (scp.identify.affine.AffineFit)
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


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def identify(data: IdentificationData | Any | str | os.PathLike, basis: str = "affine", *,
             outputs: list[str] | None = None, threshold: str | float = "auto",
             folds: int = 5, seed: int = 0, transients: str | os.PathLike | None = None,
             max_transients: int | None = None,
             progress: Progress | None = None, kind: str | None = None) -> Identification:
    """Fit Eq. 5, or Eq. 5 on a feature basis, to a dataset; with ``transients`` also the
    transfer functions of Eq. 4/6.

    ``data`` is a dataset from :func:`scp.load_dataset`, its path, or a sweep from
    :func:`scp.sweep` (``outputs`` picks the outputs to model, default x, y, z). ``basis``
    ``affine`` is the paper's Eq. 5 on the pressures themselves; ``quadratic`` / ``cubic``
    fit the same least squares on the effective pressures above a threshold and their
    products (scp.basis), the threshold chosen by cross-validation (``auto``) or given;
    ``auto`` also chooses the degree (1-3) by cross-validation. ``folds``/``seed``: the
    k-fold cross-validation.

    ``kind`` ``affine`` is Eq. 5, ``basis`` the basis model of ``basis``, ``gp`` a Gaussian
    process on the residuals of the better of the two (scp/identify/gp.py), ``auto`` all of
    them compared on the same folds, the best by 3-D tip error kept
    (scp/identify/selection.py). Without ``kind``: basis when ``basis`` or ``threshold``
    asks for one, else affine (Eq. 5)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ScpWarning)
        result = _identify_any(data, basis, outputs, threshold, folds, seed, transients,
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


def _identify_any(data: Any, basis: str, outputs: list[str] | None, threshold: str | float,
                  folds: int, seed: int, transients: str | os.PathLike | None,
                  max_transients: int | None, progress: Progress | None,
                  kind: str | None) -> Identification:
    if basis not in BASES:
        raise InputError(f"basis: {basis!r} is not one of {', '.join(BASES)}",
                         argument="basis")
    if kind is None or (kind == "affine" and (basis != "affine" or threshold != "auto")):
        # --basis/--threshold keep their meaning: a basis was asked for
        kind = "affine" if basis == "affine" and threshold == "auto" else "basis"
    if kind not in KINDS:
        raise InputError(f"kind: {kind!r} is not one of {', '.join(KINDS)}", argument="kind")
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
    fit, model = _identify(data, folds, seed, basis, threshold, kind)
    examples: dict[str, Any] = {}
    if transients is not None:
        model.extra["transfer_functions"] = transfer_functions(transients, model,
                                                               max_transients, progress,
                                                               examples)
    return Identification(model=model, data=data, fit=fit, step_examples=examples)


def _input_box(data: Any) -> tuple[Any, Any]:
    import numpy as np

    lo = np.array([c.min for c in data.inputs])
    hi = np.array([c.max for c in data.inputs])
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        lo, hi = data.P.min(axis=0), data.P.max(axis=0)
    return lo, hi


@dataclass
class _Fitted:
    """The least-squares fit and how its model was chosen."""

    fit: Any                         # scp.identify.affine.AffineFit (the mean model's)
    chosen: Any = None               # the basis (None: Eq. 5 on the pressures)
    selection: list[dict[str, Any]] | None = None   # the basis candidates
    model_selection: Any = None      # kinds gp/auto: scp.identify.selection.ModelSelection
    gp: Any = None                   # the residual GP, when chosen


def _identify(data: Any, folds: int, seed: int, basis: str, threshold: str | float,
              kind: str) -> tuple[Any, Any]:
    """Fit the model of ``kind`` and assemble its sections (module docstring)."""
    import time

    from scp.identify.selection import data_region

    lo, hi = _input_box(data)
    t_start = time.perf_counter()
    if kind == "affine":  # Eq. 5 itself
        f = _Fitted(_fit_eq5(data, folds, seed))
    elif kind == "basis":
        f = _fit_basis_kind(data, folds, seed, basis, threshold, lo, hi)
    else:  # gp or auto: every kind on the same folds
        f = _fit_selected(data, folds, seed, kind, lo, hi)
    fit, chosen = f.fit, f.chosen
    metrics = {ch.name: fit.metrics[i].to_doc(ch.unit) for i, ch in enumerate(data.outputs)}
    ident = _identification(data, f, seed, basis, threshold, kind, folds)
    unc = _uncertainty(data, f)
    if f.gp is not None:
        from scp.identify.gp import gp_section_fit

        ident["gp"] = gp_section_fit(f.model_selection.chosen.hyper, f.gp.n_train,
                                     data.n_configurations)
    extra: dict[str, Any] = {"identification": ident, "metrics": metrics}
    pe = _position_error(data, fit)
    if pe is not None:
        extra["position_error"] = pe
    extra["data"] = _data_section(data)
    extra["warnings"] = []  # filled by identify with the warnings issued on the way
    ident["seconds"] = round(time.perf_counter() - t_start, 2)
    model = Model(data.inputs, data.outputs, fit.gain, fit.offset, extra, chosen, f.gp, unc,
                  data_region(data.P))
    return fit, model


def _fit_eq5(data: Any, folds: int, seed: int) -> Any:
    from scp.identify.affine import fit_affine

    return fit_affine(data.P, data.Y, folds=folds, seed=seed,
                      input_names=[c.name for c in data.inputs])


def _fit_mean(data: Any, chosen: Any, folds: int, seed: int) -> Any:
    """Eq. 5 on the pressures (``chosen`` None) or on the basis ``chosen``."""
    from scp.identify.affine import fit_basis

    return (_fit_eq5(data, folds, seed) if chosen is None
            else fit_basis(data.P, data.Y, chosen, folds=folds, seed=seed))


def _is_eq5(chosen: Any, lo: np.ndarray) -> bool:
    """A degree-1 basis with no input ever below its threshold is Eq. 5 itself, which the
    exact affine solver inverts."""
    return chosen.degree == 1 and bool(np.all(np.asarray(chosen.threshold) <= lo))


def _fit_basis_kind(data: Any, folds: int, seed: int, basis: str, threshold: str | float,
                    lo: np.ndarray, hi: np.ndarray) -> _Fitted:
    """Kind ``basis``: the basis (threshold, and with ``auto`` degree) chosen by CV."""
    from scp.identify.selection import select_basis

    if threshold != "auto" and np.any(threshold >= hi):
        raise InputError(f"threshold: {threshold:g} is not below every input's "
                         f"maximum ({np.min(hi):g})", argument="threshold")
    chosen, selection = select_basis(data.P, data.Y, [c.name for c in data.inputs], lo, hi,
                                     degrees=BASIS_DEGREES[basis], thresholds=threshold,
                                     folds=folds, seed=seed)
    if _is_eq5(chosen, lo):
        chosen = None
    return _Fitted(_fit_mean(data, chosen, folds, seed), chosen, selection)


def _fit_selected(data: Any, folds: int, seed: int, kind: str, lo: np.ndarray,
                  hi: np.ndarray) -> _Fitted:
    """Kinds ``gp`` and ``auto``: every candidate kind on the same folds, the best kept;
    a chosen GP's metrics are those of the mean plus the GP."""
    from scp.identify.selection import final_gp, select_model

    model_selection = select_model(data.P, data.Y, [c.name for c in data.inputs],
                                   [ch.name for ch in data.outputs],
                                   [c.unit for c in data.outputs], lo, hi, kind=kind,
                                   folds=folds, seed=seed)
    best = model_selection.chosen
    chosen = best.basis
    if chosen is not None and _is_eq5(chosen, lo):
        chosen = None
    fit = _fit_mean(data, chosen, folds, seed)
    gp = None
    if best.kind == "gp":
        _theta, gp = final_gp(data.P, data.Y, best, lo, hi)
        _gp_metrics(data, fit, chosen, gp, best.cv)
    return _Fitted(fit, chosen, model_selection.basis_table, model_selection, gp)


def _gp_metrics(data: Any, fit: Any, chosen: Any, gp: Any, cv: np.ndarray) -> None:
    """Replace ``fit``'s metrics and predictions by those of the mean plus the GP (the
    gains' standard errors stay the mean's)."""
    from scp.identify.affine import (
        OutputMetrics,
        fit_percent,
        max_abs_error,
        r_squared,
        rmse,
    )

    pred = fit.predict(data.P if chosen is None else chosen.features(data.P)) \
        + gp.predict(data.P)
    Y = data.Y
    fit.metrics = [OutputMetrics(
        fit_percent=fit_percent(Y[:, i], pred[:, i]),
        rmse=rmse(Y[:, i], pred[:, i]),
        max_abs_error=max_abs_error(Y[:, i], pred[:, i]),
        r_squared=r_squared(Y[:, i], pred[:, i]),
        cv_rmse=rmse(Y[:, i], cv[:, i]),
        cv_fit_percent=fit_percent(Y[:, i], cv[:, i]),
        gain_stderr=fit.metrics[i].gain_stderr,
        offset_stderr=fit.metrics[i].offset_stderr) for i in range(len(data.outputs))]
    fit.predictions, fit.cv_predictions = pred, cv


def _method(chosen: Any, gp: Any) -> str:
    """The ``identification.method`` text."""
    if gp is not None:
        return (f"Gaussian process ({gp.kernel}, ARD, shared by the outputs) on the "
                f"residuals of " + ("Eq. 5" if chosen is None else
                                    f"a degree-{chosen.degree} basis model"))
    if chosen is None:
        return "ordinary least squares with an intercept (Eq. 5)"
    return (f"ordinary least squares with an intercept on a degree-{chosen.degree} "
            f"basis of effective pressures (Eq. 5 with phi(p) for p)")


def _identification(data: Any, f: _Fitted, seed: int, basis: str, threshold: str | float,
                    kind: str, folds: int) -> dict[str, Any]:
    """The ``identification`` section (without ``gp`` and ``seconds``)."""
    fit = f.fit
    n_coef = len(data.inputs) if f.chosen is None else f.chosen.n_features
    ident: dict[str, Any] = {
        "method": _method(f.chosen, f.gp),
        "condition": _finite_or_none(fit.condition),
        "condition_scaled": _finite_or_none(fit.condition_scaled),
        "residual_dof": int(data.n_configurations - n_coef - 1),
        "folds": fit.folds,
        "seed": seed,
    }
    if f.selection is not None:
        ident["basis_selection"] = {
            "requested": basis if kind == "basis" else "auto", "threshold": threshold,
            "criterion": "mean normalised cross-validated squared error over outputs",
            "candidates": f.selection}
    ms = f.model_selection
    if ms is not None:
        ident["selection"] = {
            "requested": kind, "chosen": ms.chosen.kind,
            "criterion": ms.criterion,
            "folds": folds, "seed": seed,
            "note": "every candidate on the same folds; the basis candidate's degree and "
                    "thresholds and the GP's hyperparameters were chosen on all folds, so "
                    "their CV errors are slightly optimistic",
            "candidates": ms.table()}
    return ident


def _uncertainty(data: Any, f: _Fitted) -> Any:
    """The predictive std of an affine/basis model, calibrated on its held-out residuals
    (with a GP: the mean's coefficient std; the GP's std is calibrated on its own)."""
    from scp.identify.selection import linear_std, lsq_fit, single_threaded_blas

    if f.fit.cv_predictions is None:
        return None
    F = data.P if f.chosen is None else f.chosen.features(data.P)
    with single_threaded_blas():
        if f.gp is None:
            return linear_std(F, data.Y, lsq_fit(F, data.Y), f.fit.cv_predictions)
        return linear_std(F, data.Y, lsq_fit(F, data.Y), None)


def _position_error(data: Any, fit: Any) -> dict[str, Any] | None:
    """The 3-D tip error section, when x, y, z are outputs with one unit."""
    from scp.identify.affine import position_error_summary

    names = [ch.name for ch in data.outputs]
    pos_idx = [names.index(n) for n in ("x", "y", "z") if n in names]
    if len(pos_idx) != 3 or len({data.outputs[i].unit for i in pos_idx}) != 1:
        return None
    resid = fit.predictions[:, pos_idx] - data.Y[:, pos_idx]
    pe: dict[str, Any] = {"unit": data.outputs[pos_idx[0]].unit,
                          "fit": position_error_summary(np.linalg.norm(resid, axis=1))}
    if fit.cv_predictions is not None:
        cv_resid = fit.cv_predictions[:, pos_idx] - data.Y[:, pos_idx]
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


def transfer_functions(transients: str | os.PathLike, model: Model,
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


def _output_transfer_functions(tfest: Any, frame: Any, path: str, model: Model, i: int,
                               max_transients: int | None = None,
                               examples: dict[str, Any] | None = None) -> dict[str, Any]:
    """One output's section: order, held-out fit, and per input G_xj with its DC gain
    (and in ``examples`` the held-out step drawn by the identify report)."""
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
