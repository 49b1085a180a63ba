"""Validation: solve for targets, command the pressures, measure where the tip went.

For each target: solve (Eq. 7-16), vent and wait (the model holds on the loading branch
only, so every approach starts from a vented rig), command the pressures (a monotonic
step up from zero), wait for equilibrium with the sweep's settling detector, average the
window, and compare the measured tip position with the target. On the simulated rig the
noise-free equilibrium is recorded too, so model error (predicted - truth) and
measurement error (measured - truth) can be told apart.

The pure parts (target generation, summaries) take arrays; the runner takes a GuardedRig.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.errors import InputError
from scp.model import Model
from scp.rig.base import POSE_FIELDS

PLANES = {"xy": (0, 1, 2), "xz": (0, 2, 1), "yz": (1, 2, 0)}


# ---------------------------------------------------------------- model vs rig
def output_pose_index(model: Model, source: str = "model") -> list[int]:
    """Index into the pose (POSE_FIELDS) of every model output; refuse other outputs."""
    idx = []
    for ch in model.outputs:
        col = ch.column
        if col not in POSE_FIELDS:
            raise InputError(f"{source}: output '{ch.name}' in {ch.unit or 'no unit'} is not a "
                             f"tracker pose value (expected one of {', '.join(POSE_FIELDS)})")
        idx.append(POSE_FIELDS.index(col))
    return idx


def check_model_fits_rig(model: Model, actuators: list[str], p_min: np.ndarray,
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


# ---------------------------------------------------------------- targets
def random_reachable_targets(model: Model, lo: np.ndarray, hi: np.ndarray, n: int,
                             seed: int = 0) -> tuple[np.ndarray, list[str]]:
    """N targets the model says are reachable: the model's image of uniform random
    pressures in the box (so each has an exact solution)."""
    if n < 1:
        raise InputError(f"--random {n}: need at least one target")
    rng = np.random.default_rng(seed)
    P = rng.uniform(lo, hi, size=(n, len(lo)))
    return model.predict(P), [f"r{i + 1}" for i in range(n)]


def plane_grid_targets(model: Model, lo: np.ndarray, hi: np.ndarray, plane: str,
                       n_side: int, at: float | None, solver: Any,
                       seed: int = 0) -> tuple[np.ndarray, list[str], int]:
    """A grid of targets over a plane of the model's workspace, reachable ones only.

    The grid spans the workspace's extent in the plane's two coordinates; the third is
    fixed at ``at`` (default: the workspace's mean). Returns targets, names and the number
    of grid points dropped as unreachable."""
    if plane not in PLANES:
        raise InputError(f"--grid {plane!r}: plane must be one of {', '.join(PLANES)}")
    names = [ch.name for ch in model.outputs]
    if names[:3] != ["x", "y", "z"]:
        raise InputError("--grid needs a model whose outputs are x, y, z")
    if n_side < 2:
        raise InputError(f"--grid-size {n_side}: need at least 2 points per side")
    a, b, c = PLANES[plane]
    rng = np.random.default_rng(seed)
    cloud = model.predict(rng.uniform(lo, hi, size=(4000, len(lo))))
    ga = np.linspace(cloud[:, a].min(), cloud[:, a].max(), n_side)
    gb = np.linspace(cloud[:, b].min(), cloud[:, b].max(), n_side)
    A, B = np.meshgrid(ga, gb, indexing="ij")
    T = np.zeros((A.size, 3))
    T[:, a], T[:, b] = A.ravel(), B.ravel()
    T[:, c] = float(cloud[:, c].mean()) if at is None else float(at)
    sol = solver.solve(T)
    keep = sol.reachable
    T = T[keep]
    if len(T) == 0:
        raise InputError(f"--grid {plane}: no reachable grid point (try another --at)")
    return T, [f"g{i + 1}" for i in range(len(T))], int((~keep).sum())


# ---------------------------------------------------------------- the run
@dataclass
class TargetResult:
    measured: np.ndarray | None     # tip pose values of the model outputs, zeroed
    settled: bool
    settle_time_s: float | None
    truth: np.ndarray | None        # noise-free, relative to the noise-free zero pose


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
        res = TargetResult(measured, bool(out.settled), out.settle_time_s, truth_ref.at(p))
        results.append(res)
        if on_target is not None:
            on_target(i, res)
    rig.vent()
    return results


# ---------------------------------------------------------------- summaries
def error_stats(err: np.ndarray, axis_names: list[str]) -> dict[str, Any]:
    """mean, RMS, 95th percentile and max of |error| per axis and in 3-D, and the share of
    targets within 1 (output unit) in 3-D."""
    err = np.asarray(err, dtype=float).reshape(len(err), -1)
    out: dict[str, Any] = {"count": int(len(err))}
    if len(err) == 0:
        return out
    mag = np.linalg.norm(err, axis=1)

    def stats(v: np.ndarray) -> dict[str, float]:
        a = np.abs(v)
        return {"mean": float(a.mean()), "rms": float(np.sqrt(np.mean(v * v))),
                "p95": float(np.percentile(a, 95)), "max": float(a.max())}

    out["per_axis"] = {n: stats(err[:, j]) for j, n in enumerate(axis_names)}
    out["3d"] = stats(mag)
    out["within_1mm"] = float(np.mean(mag <= 1.0))
    return out


def summarise(target: np.ndarray, predicted: np.ndarray, measured: np.ndarray,
              truth: np.ndarray | None, reachable: np.ndarray, settled: np.ndarray,
              axis_names: list[str]) -> dict[str, Any]:
    """The validation summary: errors over reachable, settled targets; the rest counted."""
    use = reachable & settled
    summary: dict[str, Any] = {
        "targets": int(len(target)),
        "reachable": int(reachable.sum()),
        "unreachable": int((~reachable).sum()),
        "unsettled": int((~settled).sum()),
        "error": error_stats(measured[use] - target[use], axis_names),
    }
    if (~reachable).any():
        ur = ~reachable & settled
        summary["unreachable_error"] = error_stats(measured[ur] - target[ur], axis_names)
    if truth is not None:
        summary["truth_error"] = error_stats(truth[use] - target[use], axis_names)
        summary["model_error"] = error_stats(predicted[use] - truth[use], axis_names)
        summary["measurement_error"] = error_stats(measured[use] - truth[use], axis_names)
    return summary
