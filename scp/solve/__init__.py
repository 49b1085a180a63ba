"""Inverse solve: the pressures that put the tip at a target (Eq. 7-16).

``boxlsq`` is the production solver for affine models (exact, batched); ``reference``
follows the paper's KKT procedure literally and is what the tests hold it to;
``gauss_newton`` solves every non-affine model (basis today, any kind with ``predict`` and
``jacobian``: batched projected Gauss-Newton from a warm-start table, NumPy only);
``nonlinear`` (BasisLSQ, scipy least squares and SLSQP from fixed starts, one target at a
time) is kept as its test oracle. This package imports NumPy only, so ``scp solve`` starts
fast. Calling the package, ``scp.solve(model, targets)``, is :func:`solve` (see
scp/_stage.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from scp._stage import make_stage_module
from scp.errors import InputError
from scp.models.protocol import ModelBase as Model
from scp.solve.boxlsq import BoxLSQ
from scp.solve.result import SolveResult
from scp.solve.solutions import ACTIVE_NAMES, MODES, Solutions

__all__ = ["BoxLSQ", "ModeSolver", "Solutions", "SolveResult", "MODES", "solve", "solve_file",
           "solve_batches", "solve_targets", "solver_for",
           "parse_channel_values", "diagnostics", "solution_record", "solution_columns",
           "tightened_bounds"]


def parse_channel_values(spec: str | None, names: list[str], option: str) -> dict[str, float]:
    """Parse ``400`` (every channel) or ``p1=300,p4=250`` into {name: value}."""
    if spec is None or spec.strip() == "":
        return {}
    spec = spec.strip()
    out: dict[str, float] = {}
    if "=" not in spec:
        try:
            v = float(spec)
        except ValueError:
            raise InputError(f"{option} {spec!r}: not a number") from None
        if not math.isfinite(v):
            raise InputError(f"{option} {spec!r}: not finite")
        return {n: v for n in names}
    for part in spec.split(","):
        key, sep, val = part.partition("=")
        key = key.strip()
        if not sep or key not in names:
            raise InputError(f"{option} {part.strip()!r}: expected NAME=VALUE with NAME one of "
                             f"{', '.join(names)}")
        try:
            v = float(val)
        except ValueError:
            raise InputError(
                f"{option} {part.strip()!r}: {val.strip()!r} is not a number") from None
        if not math.isfinite(v):
            raise InputError(f"{option} {part.strip()!r}: not finite")
        out[key] = v
    return out


def tightened_bounds(model: Model, p_min: dict[str, float] | None = None,
                     p_max: dict[str, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The model's bounds, tightened by the user; loosening past the model is refused."""
    lo, hi = model.p_min.copy(), model.p_max.copy()
    for i, ch in enumerate(model.inputs):
        if p_min and ch.name in p_min:
            v = p_min[ch.name]
            if v < ch.min:
                raise InputError(f"p_min {ch.name}={v:g} would loosen the model's limit "
                                 f"{ch.min:g} {ch.unit}; bounds can only be tightened",
                                 argument="p_min")
            lo[i] = v
        if p_max and ch.name in p_max:
            v = p_max[ch.name]
            if v > ch.max:
                raise InputError(f"p_max {ch.name}={v:g} would loosen the model's limit "
                                 f"{ch.max:g} {ch.unit}; bounds can only be tightened",
                                 argument="p_max")
            hi[i] = v
        if lo[i] > hi[i]:
            raise InputError(f"bounds for {ch.name}: min {lo[i]:g} is above max {hi[i]:g}")
    return lo, hi


def solver_for(model: Model, p_min: dict[str, float] | None = None,
               p_max: dict[str, float] | None = None,
               weights: dict[str, float] | None = None,
               reach_tol: float = 1e-6) -> ModeSolver:
    """Build the solver for a model, with optional tightened bounds and output weights:
    :class:`BoxLSQ` for an affine model (Eq. 5), :class:`GaussNewtonLSQ`
    (scp/solve/gauss_newton.py) for any other (a basis model, or any kind exposing
    ``predict`` and ``jacobian``), in a :class:`ModeSolver` (every mode of :data:`MODES`)."""
    lo, hi = tightened_bounds(model, p_min, p_max)
    w = np.ones(len(model.outputs))
    for j, ch in enumerate(model.outputs):
        if weights and ch.name in weights:
            if not weights[ch.name] > 0:
                raise InputError(f"weights {ch.name}={weights[ch.name]:g}: weights must be "
                                 "positive", argument="weights")
            w[j] = weights[ch.name]
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise InputError("model inputs need finite min and max bounds to be solved")
    if model.is_affine:   # Eq. 5 itself (the model's affine_part): the exact QP solver
        K, c = model.affine_part()

        def make(ref: np.ndarray) -> Any:
            return BoxLSQ(K, c + K @ ref, lo - ref, hi - ref, w, reach_tol)
    else:
        from scp.solve.gauss_newton import GaussNewtonLSQ

        def make(ref: np.ndarray) -> Any:
            inner = model if not ref.any() else _Shifted(model, ref)
            return GaussNewtonLSQ(inner, lo - ref, hi - ref, w, reach_tol)
    return ModeSolver(make, lo, hi)


class _Shifted:
    """A model of the pressures measured from ``ref``: h(q) = model(q + ref)."""

    def __init__(self, model: Any, ref: np.ndarray) -> None:
        self.model, self.ref = model, ref
        self.inputs, self.outputs = model.inputs, model.outputs

    def predict(self, Q: np.ndarray) -> np.ndarray:
        return self.model.predict(np.asarray(Q, dtype=float) + self.ref)

    def jacobian(self, Q: np.ndarray) -> np.ndarray:
        return self.model.jacobian(np.asarray(Q, dtype=float) + self.ref)


class ModeSolver:
    """A model's solver in every mode of :data:`MODES`. ``least-norm`` and ``sparse`` are
    the solver's own (:class:`BoxLSQ` for an affine model, GaussNewtonLSQ for any other);
    ``centred`` is the least-norm answer of the same problem in the pressures measured from
    the middle of the box, q = p - (p_min + p_max) / 2: among the minimisers of the residual
    the one nearest the middle (built on first use). With more inputs than outputs the
    minimisers form a family; least-norm takes the one with the lowest pressures, where a
    muscle is near its threshold and slack and the models err most, centred keeps every
    input mid-range (docs/ARCHITECTURE.md). Everything else is the base solver's."""

    def __init__(self, make: Callable[[np.ndarray], Any], lo: np.ndarray,
                 hi: np.ndarray) -> None:
        self._make, self._lo, self._hi = make, lo, hi
        self._mid = 0.5 * (lo + hi)
        self.base = make(np.zeros_like(lo))
        self._centred: Any = None

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_") or name == "base":   # not set yet (unpickling)
            raise AttributeError(name)
        return getattr(self.base, name)

    def solve(self, targets: np.ndarray, mode: str = "least-norm") -> Solutions:
        if mode != "centred":
            return self.base.solve(targets, mode)
        if self._centred is None:
            self._centred = self._make(self._mid)
        sol = self._centred.solve(targets, "least-norm")
        sol.pressures = np.clip(sol.pressures + self._mid, self._lo, self._hi)
        sol.mode = "centred"
        return sol


def diagnostics(model: Model, pressures: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the model says about its answer at pressures (N, n): the predicted std per
    output (N, m), the extrapolation flag (N,) and the scaled distance to the nearest
    measured configuration (N,) (NaN / False for a model without those sections)."""
    P = np.atleast_2d(np.asarray(pressures, dtype=float))
    std = model.predict_std(P)
    flags, dist = model.extrapolating(P)
    return std, flags, dist


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def solution_record(model: Model, sol: Solutions, i: int,
                    target: np.ndarray) -> dict[str, Any]:
    """One solution as a plain dict (the --json output and the YAML solution body)."""
    std, flags, dist = diagnostics(model, sol.pressures[i])
    return {
        "target": {c.name: float(v) for c, v in zip(model.outputs, target, strict=True)},
        "pressures": {c.name: float(v) for c, v in zip(model.inputs, sol.pressures[i],
                                                       strict=True)},
        "predicted": {c.name: float(v) for c, v in zip(model.outputs, sol.predicted[i],
                                                       strict=True)},
        "residual_mm": float(sol.residual[i]),
        "reachable": bool(sol.reachable[i]),
        "active": {c.name: ACTIVE_NAMES[int(a)] for c, a in zip(model.inputs, sol.active[i],
                                                                 strict=True)},
        "kkt": {"stationarity": float(sol.stationarity[i]),
                "complementarity": float(sol.complementarity[i])},
        "mode": sol.mode,
        "energised": int(np.sum(sol.active[i] != 1)),
        "predicted_std": {c.name: _num(v) for c, v in zip(model.outputs, std[0], strict=True)},
        "extrapolating": bool(flags[0]),
        "distance_to_data": _num(float(dist[0])),
    }


def solution_columns(model: Model, sol: Solutions, targets: np.ndarray,
                     names: list[str]) -> dict[str, Any]:
    """The columns of the solutions table (scp.solutions/1), also the start of validate's:
    name, target_<output>, <input> pressures, predicted_<output>, residual, reachable,
    active_<input>, KKT residuals."""
    cols: dict[str, Any] = {"name": list(names)}
    for j, ch in enumerate(model.outputs):
        cols[f"target_{ch.column}"] = targets[:, j]
    for j, ch in enumerate(model.inputs):
        cols[ch.column] = sol.pressures[:, j]
    for j, ch in enumerate(model.outputs):
        cols[f"predicted_{ch.column}"] = sol.predicted[:, j]
    cols["residual_mm"] = sol.residual
    cols["reachable"] = sol.reachable
    for j, ch in enumerate(model.inputs):
        cols[f"active_{ch.name}"] = [ACTIVE_NAMES[a] for a in sol.active[:, j]]
    cols["energised"] = (sol.active != 1).sum(axis=1)
    cols["kkt_stationarity"] = sol.stationarity
    cols["kkt_complementarity"] = sol.complementarity
    std, flags, dist = diagnostics(model, sol.pressures)
    for j, ch in enumerate(model.outputs):
        cols[f"predicted_std_{ch.column}"] = std[:, j]
    cols["extrapolating"] = flags
    cols["distance_to_data"] = dist
    return cols


def solve_targets(solver: ModeSolver, targets: np.ndarray,
                  mode: str = "least-norm",
                  progress: Callable[[int, int, str], None] | None = None,
                  chunk: int = 4096) -> Solutions:
    """All targets at once, or, given ``progress(done, total, what)``, in chunks of ``chunk``
    reporting after each (a non-affine model); the answers are the same (batch invariant)."""
    if progress is None or len(targets) <= chunk:
        return solver.solve(targets, mode)
    parts = []
    done = 0
    progress(0, len(targets), "")
    for i in range(0, len(targets), chunk):
        parts.append(solver.solve(targets[i:i + chunk], mode))
        done += len(parts[-1])
        progress(done, len(targets), "")
    return Solutions.concat(parts)


def solve(model: Model, targets: Any, mode: str = "least-norm", *,
          p_min: dict[str, float] | None = None, p_max: dict[str, float] | None = None,
          weights: dict[str, float] | None = None, reach_tol: float = 1e-6,
          progress: Callable[[int, int, str], None] | None = None,
          names: list[str] | None = None,
          made_from: dict[str, Any] | None = None) -> SolveResult:
    """The pressures that put the model's outputs at ``targets`` (Eq. 7-16): min
    ||W (h(p) - x*)||^2 subject to p_min <= p <= p_max, per target.

    ``targets``: (N, m) or (m,) values of the model's outputs in their units. ``mode``:
    ``least-norm``, ``sparse`` or ``centred`` (which minimiser when several exist).
    ``p_min``/``p_max`` tighten the model's bounds per input name; ``weights`` weigh the
    outputs by name.
    Returns a :class:`SolveResult`: the :class:`Solutions` (``.pressures`` (N, n),
    ``.predicted``, ``.residual``, ``.reachable``, ``.active``, KKT residuals) with the
    targets, their ``names`` (default t1, t2, ...) and ``made_from`` (role -> path, the
    artefact header's provenance), which ``.save(path)`` writes (YAML for one target,
    Parquet for many) and ``.summary()`` counts. For a file of any size, streamed in
    constant memory (and on Dask): :func:`scp.solve.stream.solve_file`."""
    solver = solver_for(model, p_min, p_max, weights, reach_tol=reach_tol)
    from scp.solve.solutions import checked_targets

    try:
        t = checked_targets(np.asarray(targets, dtype=float), len(model.outputs))
    except (TypeError, ValueError) as exc:
        msg = str(exc) if str(exc).startswith("targets") else f"targets: {exc}"
        raise InputError(msg, argument="targets") from None
    return SolveResult.of(solve_targets(solver, t, mode, progress), model, t, names, made_from)


def __getattr__(name: str) -> Any:
    """The streamed run's functions, imported on first use (PEP 562)."""
    if name in ("solve_file", "solve_batches"):
        from scp.solve import stream

        return getattr(stream, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


make_stage_module(__name__, "scp.solve:solve")
