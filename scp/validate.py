"""Validation: solve for targets, command the pressures, measure where the tip went.

For each target: solve (Eq. 7-16), vent and wait (the model holds on the loading branch
only, so every approach starts from a vented rig), command the pressures (a monotonic
step up from zero), wait for equilibrium with the sweep's settling detector, average the
window, and compare the measured tip position with the target. On the simulated rig the
noise-free equilibrium is recorded too, so model error (predicted - truth) and
measurement error (measured - truth) can be told apart.

The pure parts (target generation, summaries) take arrays; the runner takes a GuardedRig.
:func:`validate` is the stage (``scp.validate(rig, calibration, model, targets)``: calling
this module is calling it, see scp/_stage.py), :func:`validate_dataset` its model-only form.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scp._stage import make_stage_module
from scp.errors import InputError
from scp.models.protocol import ModelBase
from scp.rig.base import POSE_FIELDS
from scp.targets import (  # noqa: F401 - the generators validate resolves (and callers import)
    PLANES,
    GridTargets,
    RandomTargets,
    plane_grid_targets,
    random_reachable_targets,
)

__all__ = ["Validation", "RandomTargets", "GridTargets", "validate", "validate_dataset",
           "measure_targets", "summarise", "sigma_coverage", "error_stats",
           "random_reachable_targets", "plane_grid_targets", "check_model_fits_rig",
           "output_pose_index"]



# ---------------------------------------------------------------- model vs rig
def output_pose_index(model: ModelBase, source: str = "model") -> list[int]:
    """Index into the pose (POSE_FIELDS) of every model output; refuse other outputs."""
    idx = []
    for ch in model.outputs:
        col = ch.column
        if col not in POSE_FIELDS:
            raise InputError(f"{source}: output '{ch.name}' in {ch.unit or 'no unit'} is not a "
                             f"tracker pose value (expected one of {', '.join(POSE_FIELDS)})")
        idx.append(POSE_FIELDS.index(col))
    return idx


def check_model_fits_rig(model: ModelBase, actuators: list[str], p_min: np.ndarray,
                         p_max: np.ndarray, source: str = "model") -> tuple[np.ndarray, np.ndarray]:
    """The model's inputs must be the rig's actuators, in order; returns the solver bounds:
    the model's, tightened to the rig's configured limits."""
    names = [ch.name for ch in model.inputs]
    if names != list(actuators):
        raise InputError(f"{source}: inputs {names} do not match the rig's actuators "
                         f"{list(actuators)}")
    units = {ch.unit.lower() for ch in model.inputs}
    if units - {"kpa"}:
        raise InputError(f"{source}: inputs are in {sorted(units)}; the rig takes kPa")
    lo = np.maximum(model.p_min, p_min)
    hi = np.minimum(model.p_max, p_max)
    if np.any(lo > hi):
        i = int(np.argmax(lo > hi))
        raise InputError(f"{source}: input '{names[i]}' range [{model.p_min[i]:g}, "
                         f"{model.p_max[i]:g}] does not overlap the rig's limits "
                         f"[{p_min[i]:g}, {p_max[i]:g}]")
    return lo, hi


@dataclass
class TargetResult:
    measured: np.ndarray | None     # tip pose values of the model outputs, zeroed
    settled: bool
    settle_time_s: float | None
    truth: np.ndarray | None        # noise-free, relative to the noise-free zero pose
    sent: np.ndarray | None = None  # the pressures the rig was given (after a wire's rounding)


def measure_targets(rig: Any, zero: Callable[[np.ndarray], np.ndarray], settle: Any,
                    pressures: np.ndarray, out_idx: list[int],
                    on_target: Callable[[int, TargetResult], None] | None = None
                    ) -> list[TargetResult]:
    """Command each pressure vector from a vented rig and measure the settled tip
    (:func:`scp.acquire.measure.approach`); the rig's ground truth, when it has one, beside.

    rig: a GuardedRig; zero: Calibration.zero; settle: a resolved SettleSpec."""
    from scp.acquire.measure import TruthReference, approach

    truth_ref = TruthReference(rig, out_idx)
    tip = len(rig.sensors) - 1
    results = []
    for i, p in enumerate(pressures):
        out, _ = approach(rig, zero, settle, p)
        measured = None if out.mean is None else out.mean[tip][out_idx]
        res = TargetResult(measured, bool(out.settled), out.settle_time_s,
                           truth_ref.at(out.sent), out.sent)
        results.append(res)
        if on_target is not None:
            on_target(i, res)
    rig.vent()
    return results


# ---------------------------------------------------------------- summaries
def error_stats(err: np.ndarray, axis_names: list[str]) -> dict[str, Any]:
    """mean, median, RMS, 95th percentile and max of |error| per axis and in 3-D, and the
    share of targets within 1 (output unit) in 3-D."""
    out: dict[str, Any] = {"count": int(len(err))}
    if len(err) == 0:
        return out
    err = np.asarray(err, dtype=float).reshape(len(err), -1)
    mag = np.linalg.norm(err, axis=1)

    def stats(v: np.ndarray) -> dict[str, float]:
        a = np.abs(v)
        return {"mean": float(a.mean()), "median": float(np.median(a)),
                "rms": float(np.sqrt(np.mean(v * v))),
                "p95": float(np.percentile(a, 95)), "max": float(a.max())}

    out["per_axis"] = {n: stats(err[:, j]) for j, n in enumerate(axis_names)}
    out["3d"] = stats(mag)
    out["within_1mm"] = float(np.mean(mag <= 1.0))
    return out


def sigma_coverage(error: np.ndarray, std: np.ndarray, axis_names: list[str]
                   ) -> dict[str, Any] | None:
    """How often |error| <= 2 predicted std: pooled over axes (about 95 % for a calibrated
    Gaussian), per axis, and the share of targets with every axis within; the mean
    predicted std per axis. None without a predicted std."""
    error = np.asarray(error, dtype=float).reshape(len(error), len(axis_names))
    std = np.asarray(std, dtype=float).reshape(error.shape)
    ok = np.all(np.isfinite(std), axis=1) & np.all(np.isfinite(error), axis=1)
    if not ok.any():
        return None
    inside = np.abs(error[ok]) <= 2.0 * std[ok]
    return {"count": int(ok.sum()), "within_2sigma": float(inside.mean()),
            "per_axis": {n: float(inside[:, j].mean()) for j, n in enumerate(axis_names)},
            "all_axes_within_2sigma": float(inside.all(axis=1).mean()),
            "mean_predicted_std": {n: float(std[ok, j].mean())
                                   for j, n in enumerate(axis_names)}}


def summarise(target: np.ndarray, predicted: np.ndarray, measured: np.ndarray,
              truth: np.ndarray | None, reachable: np.ndarray, settled: np.ndarray,
              axis_names: list[str], predicted_std: np.ndarray | None = None,
              extrapolating: np.ndarray | None = None,
              commanded: np.ndarray | None = None) -> dict[str, Any]:
    """The validation summary: errors over reachable, settled targets; the rest counted.
    With the model's predicted std, the share of errors (measured - predicted) within
    2 std; with its extrapolation flags, how many solutions extrapolate.

    commanded: the targets whose pressures were commanded (default all); an unreachable
    target is commanded only on request (at its closest reachable point), and its error is
    summarised apart."""
    commanded = np.ones(len(target), bool) if commanded is None else np.asarray(commanded)
    use = reachable & settled & commanded
    summary: dict[str, Any] = {
        "targets": int(len(target)),
        "reachable": int(reachable.sum()),
        "unreachable": int((~reachable).sum()),
        "unsettled": int((~settled & commanded).sum()),
        "error": error_stats(measured[use] - target[use], axis_names),
    }
    if (~reachable).any():
        ur = ~reachable & settled & commanded
        summary["unreachable_measured"] = int((~reachable & commanded).sum())
        summary["unreachable_error"] = error_stats(measured[ur] - target[ur], axis_names)
    if truth is not None:
        summary["truth_error"] = error_stats(truth[use] - target[use], axis_names)
        summary["model_error"] = error_stats(predicted[use] - truth[use], axis_names)
        summary["measurement_error"] = error_stats(measured[use] - truth[use], axis_names)
    if predicted_std is not None:
        cov = sigma_coverage(measured[use] - predicted[use], predicted_std[use], axis_names)
        if cov is not None:
            summary["uncertainty"] = cov
    if extrapolating is not None:
        ex = np.asarray(extrapolating, dtype=bool)
        summary["extrapolating"] = int(ex.sum())
        if ex.any() and (use & ex).any():
            summary["extrapolating_error"] = error_stats(measured[use & ex] - target[use & ex],
                                                         axis_names)
    return summary


# ---------------------------------------------------------------- the stage
@dataclass
class Validation:
    """What :func:`validate` and :func:`validate_dataset` return."""

    frame: Any                     # per target: target, pressures, predicted, measured, errors
    summary: dict[str, Any]        # error statistics (see :func:`summarise`)
    made_from: dict[str, Any]      # role -> path of the artefacts it used
    report: dict[str, Any]         # the arguments of scp.report.validation_png

    def save(self, table: str | os.PathLike, summary: str | os.PathLike,
             png: str | os.PathLike | None = None) -> None:
        """Write the ``scp.validation/1`` table, the PNG report (if ``png``) and the
        ``scp.validation-summary/1`` YAML (which names the other two)."""
        from scp.artefacts import write_parquet, write_yaml

        write_parquet(table, "validation", self.frame, inputs=self.made_from)
        if png is not None:
            from scp.report import validation_png

            validation_png(png, **self.report)
            self.summary["report_png"] = str(png)
        self.summary["table"] = str(table)
        write_yaml(summary, "validation-summary", {"summary": self.summary},
                   inputs=self.made_from)


def _path(obj: Any) -> Any:
    return getattr(obj, "path", obj)


def _resolve_targets(targets: Any, model: ModelBase, lo: np.ndarray, hi: np.ndarray,
                     solver: Any) -> tuple[np.ndarray, list[str], int, str]:
    """(targets, names, grid points dropped, description) of any accepted ``targets``."""
    if isinstance(targets, RandomTargets) and targets.workspace is not None:
        from scp.targets import random_targets

        T, names, _ = random_targets(model, int(targets.n), targets.workspace, targets.seed)
        return T, names, 0, f"random {targets.n} from {targets.workspace} (seed {targets.seed})"
    if isinstance(targets, RandomTargets):
        T, names = random_reachable_targets(model, lo, hi, int(targets.n), targets.seed)
        return T, names, 0, f"random {targets.n} (seed {targets.seed})"
    if isinstance(targets, GridTargets):
        T, names, dropped = plane_grid_targets(model, lo, hi, targets.plane, targets.n_side,
                                               targets.at, solver, targets.seed)
        return T, names, dropped, f"grid {targets.plane}"
    if isinstance(targets, (str, os.PathLike)):
        from scp.targets import load_targets

        T, names = load_targets(targets, model.outputs)
        return T, names, 0, str(targets)
    from scp.solve.solutions import checked_targets

    try:
        T = checked_targets(np.asarray(targets, dtype=float), len(model.outputs))
    except (TypeError, ValueError) as exc:
        raise InputError(f"targets: {exc}") from None
    return T, [f"t{i + 1}" for i in range(len(T))], 0, "array"


def validate(rig: Any, calibration: Any, model: ModelBase | str | os.PathLike, targets: Any, *,
             mode: str = "least-norm", plan: Any = None, seed: int | None = None,
             progress: Callable[[int, int, str], None] | None = None,
             solve_progress: Callable[[int, int, str], None] | None = None,
             closest: bool = False) -> Validation:
    """Validate ``model`` on a rig without feedback: solve each target (Eq. 7-16), command the
    pressures from a vented rig, measure the settled tip, and summarise the errors.

    ``rig``: an open GuardedRig or a rig config (or its path; opened here after every check,
    ``seed`` seeding a simulator). ``calibration``: a Calibration or its path. ``model``: a
    ModelBase or its path. ``targets``: an (N, m) array of the model's outputs, a targets file
    (YAML, CSV, Parquet), :class:`RandomTargets` or :class:`GridTargets`. ``plan``: take the
    settling thresholds from this sweep plan (a Plan or its path). A target the model
    cannot reach is reported and not commanded, unless ``closest``: then it is measured at
    its closest reachable point (its error summarised apart). Everything that can be refused
    is refused before the rig moves, no reachable target (without ``closest``) included."""
    import time

    from scp.acquire.plan import Plan, SettleSpec, load_plan
    from scp.acquire.runner import resolve_settle
    from scp.calibration import Calibration
    from scp.model import load_model
    from scp.rig.config import RigConfig, load_rig_config
    from scp.solve import solve_targets, solver_for

    cfg = getattr(rig, "config", rig)
    cfg = cfg if isinstance(cfg, RigConfig) else load_rig_config(cfg)
    cal = calibration if isinstance(calibration, Calibration) else Calibration.load(calibration)
    cal.check_rig(cfg)
    model_path = _path(model) if not isinstance(model, ModelBase) else None
    model = model if isinstance(model, ModelBase) else load_model(model)
    where = str(model_path) if model_path is not None else "model"
    out_idx = output_pose_index(model, where)
    lo, hi = check_model_fits_rig(model, cfg.actuators, cfg.p_min, cfg.p_max, where)
    bounds = {"min": {c.name: float(v) for c, v in zip(model.inputs, lo, strict=True)},
              "max": {c.name: float(v) for c, v in zip(model.inputs, hi, strict=True)}}
    solver = solver_for(model, bounds["min"], bounds["max"])
    T, names, dropped, source = _resolve_targets(targets, model, lo, hi, solver)
    sol = solve_targets(solver, T, mode, None if model.is_affine else solve_progress)
    commanded = np.ones(len(T), bool) if closest else np.asarray(sol.reachable, bool)
    if not commanded.any():
        raise InputError(
            f"{source}: none of the {len(T)} targets is reachable by {where} (the nearest is "
            f"{float(np.min(sol.residual)):.3g} mm from its closest reachable point); nothing "
            "was commanded. closest=True measures each at its closest reachable point",
            argument="closest")
    which = np.flatnonzero(commanded)
    spec = plan if isinstance(plan, Plan) else (load_plan(plan) if plan else None)
    settle = spec.settle if spec is not None else SettleSpec()
    tip_only = None if settle.sensors == "all" else np.array([len(cfg.sensors) - 1])
    settle = resolve_settle(settle, cal.std, cal.rate_hz, tip_only)
    overrides: dict[str, Any] = {}
    if seed is not None:  # open_rig refuses it for a rig kind without a seed
        overrides["seed"] = int(seed)

    wall0 = time.perf_counter()

    def on_target(i: int, res: TargetResult) -> None:
        if progress is not None:
            progress(i + 1, len(which), "" if res.measured is None else
                     f"last error {np.linalg.norm(res.measured - T[which[i]]):.2f} mm")

    if progress is not None:
        progress(0, len(which), "")
    if hasattr(rig, "command"):  # an open GuardedRig
        results = measure_targets(rig, cal.zero, settle, sol.pressures[which], out_idx,
                                  on_target)
    else:
        from scp.rig.config import open_rig

        with open_rig(cfg, **overrides) as grig:
            results = measure_targets(grig, cal.zero, settle, sol.pressures[which], out_idx,
                                      on_target)
    it = iter(results)   # back in target order; an uncommanded target measured nothing
    results = [next(it) if c else TargetResult(None, False, None, None) for c in commanded]
    wall = time.perf_counter() - wall0

    frame, measured, truth, settled = _rig_frame(model, sol, T, names, results)
    from scp.solve import diagnostics

    std, extrap, _dist = diagnostics(model, sol.pressures)
    summary = summarise(T, sol.predicted, measured, truth, sol.reachable, settled,
                        [ch.name for ch in model.outputs], std, extrap, commanded)
    summary.update({"kind": "rig", "rig": cfg.name, "mode": mode, "wall_s": round(wall, 2),
                    "grid_dropped_unreachable": dropped, "targets_source": source})
    made_from = {k: v for k, v in (("rig", cfg.path), ("calibration", cal.path),
                                   ("model", model_path)) if v is not None}
    if isinstance(targets, (str, os.PathLike)):
        made_from["targets"] = targets
    name = Path(model_path).name if model_path is not None else "the model"
    report = dict(target=T, achieved=measured, truth=truth, reachable=sol.reachable,
                  summary=summary,
                  title=f"validation of {name} on {cfg.name} ({len(T)} targets)")
    return Validation(frame, summary, made_from, report)


def _rig_frame(model: ModelBase, sol: Any, T: np.ndarray, names: list[str],
               results: list[TargetResult]) -> tuple[Any, np.ndarray, np.ndarray | None,
                                                     np.ndarray]:
    """The per-target table (scp.validation/1) and the measured, truth and settled arrays."""
    import pandas as pd

    from scp.solve import solution_columns

    m = len(model.outputs)
    measured = np.array([r.measured if r.measured is not None else np.full(m, np.nan)
                         for r in results])
    settled = np.array([r.settled for r in results])
    has_truth = any(r.truth is not None for r in results)
    truth = (np.array([r.truth if r.truth is not None else np.full(m, np.nan)
                       for r in results]) if has_truth else None)
    cols = solution_columns(model, sol, T, names)
    applied = np.array(sol.pressures, dtype=float)   # a commanded target: what the rig
    for i, r in enumerate(results):                  # was given (a wire rounds them)
        if r.sent is not None:
            applied[i] = r.sent
    for j, ch in enumerate(model.inputs):
        cols[ch.column] = applied[:, j]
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
    return pd.DataFrame(cols), measured, truth, settled


def validate_dataset(model: ModelBase | str | os.PathLike, dataset: str | os.PathLike
                     ) -> Validation:
    """Model-only validation on a (held-out) dataset: the model's prediction at each measured
    configuration against the measured pose; no rig. Warns (ScpWarning) when the model file
    records the dataset among the data it was fitted to: such figures are in-sample."""
    from scp.artefacts import read_parquet
    from scp.identify.affine import point_errors, predict_dataset
    from scp.model import load_model

    model_path = _path(model) if not isinstance(model, ModelBase) else None
    model = model if isinstance(model, ModelBase) else load_model(model)
    if model_path is not None:
        _warn_if_fitted_to(model_path, dataset)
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
    P_ds = frame[[ch.column for ch in model.inputs]].to_numpy(dtype=float)
    out_pos = [[ch.column for ch in model.outputs].index(c) for c in cols]
    std = model.predict_std(P_ds)[:, out_pos]
    extrap = model.extrapolating(P_ds)[0]
    for j, c in enumerate(cols):
        table[f"predicted_std_{c}"] = std[:, j]
    table["extrapolating"] = extrap
    summary = {"kind": "model-only", "targets": int(len(table)),
               "error": error_stats(predicted - measured, names),
               "extrapolating": int(extrap.sum())}
    cov = sigma_coverage(measured - predicted, std, names)
    if cov is not None:
        summary["uncertainty"] = cov
    made_from = {k: v for k, v in (("model", model_path), ("dataset", dataset))
                 if v is not None}
    name = Path(model_path).name if model_path is not None else "the model"
    report = dict(target=measured, achieved=predicted, truth=None,
                  reachable=np.ones(len(table), dtype=bool), summary=summary,
                  title=f"model {name} on {Path(dataset).name}", achieved_label="predicted")
    return Validation(table, summary, made_from, report)


def _warn_if_fitted_to(model_path: str, dataset: str | os.PathLike) -> None:
    """One-line ScpWarning when the model's ``made_from`` records ``dataset``'s SHA-256."""
    import warnings

    from scp.artefacts import load_yaml_file, sha256_file
    from scp.errors import ScpWarning

    def shas(node: Any) -> set[str]:
        if isinstance(node, dict):
            own = {str(node["sha256"])} if "sha256" in node else set()
            return own.union(*(shas(v) for v in node.values()))
        if isinstance(node, list):
            return set().union(*(shas(v) for v in node))
        return set()

    doc = load_yaml_file(model_path)
    made = doc.get("made_from") if isinstance(doc, dict) else None
    if sha256_file(dataset) in shas(made):
        warnings.warn(f"{dataset} is data {model_path} was fitted to (its made_from): these "
                      "figures are in-sample, not held-out", ScpWarning, stacklevel=3)


make_stage_module(__name__, "scp.validate:validate")
