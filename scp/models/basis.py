"""The basis kind: Eq. 5 on the features phi(p) of a :class:`scp.basis.Basis`.

x = K phi(p) + c with phi the effective pressures e_j = max(p_j - theta_j, 0) / s_j and their
products up to degree 3 (scp/basis.py); the model is :class:`scp.models.linear.Model`.
Degree and thresholds are chosen by :func:`select_basis` on the identification's folds: a
shared threshold on a grid, then per-input thresholds by coordinate descent where the plan
identifies them (at least 3 distinct values of that input in the lower 30 % of its range),
else the shared one. The choice uses the same folds as the CV error it reports, so that
error is slightly optimistic. The candidates tried are recorded in
``identification.basis_selection``.

Options (``scp identify --kind basis``): ``--basis`` affine|quadratic|cubic|auto (the
degrees the selection may choose; default auto, 1-3) and ``--threshold`` auto|VALUE.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from scp.basis import Basis
from scp.errors import InputError
from scp.models import linear
from scp.models.lsq import (
    as_arrays,
    cv_lsq,
    identifiable,
    kfold_indices,
    normalised_cost,
    single_threaded_blas,
)
from scp.models.protocol import Candidate, KindOption

#: the bases ``--basis`` accepts, and the degrees each lets the selection choose from
#: (``affine`` is Eq. 5 itself: degree 1, with a threshold if one is given)
BASES = ("affine", "quadratic", "cubic", "auto")
BASIS_DEGREES = {"affine": (1,), "quadratic": (2,), "cubic": (3,), "auto": (1, 2, 3)}
THRESHOLD_STEPS = np.arange(0.0, 0.30 + 1e-9, 0.02)


def parse_threshold(value: Any) -> str | float:
    """``auto`` or a finite number (input units)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        v = float(value)
    elif isinstance(value, str) and value.strip().lower() == "auto":
        return "auto"
    else:
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise InputError(f"option '--threshold': {value!r} is not 'auto' or a "
                             f"number") from None
    if not math.isfinite(v):
        raise InputError(f"option '--threshold': {value!r} is not finite")
    return v


def parse_basis(value: Any) -> str:
    if value not in BASES:
        raise InputError(f"basis: {value!r} is not one of {', '.join(BASES)}",
                         argument="basis")
    return value


def select_basis(P: Any, Y: Any, input_names: list[str], p_min: Any, p_max: Any, *,
                 degrees: tuple[int, ...] = (1, 2, 3),
                 thresholds: Any = "auto", folds: int = 5,
                 seed: int = 0, per_input: bool = True) -> tuple[Basis, list[dict[str, Any]]]:
    """Choose a basis (degree, thresholds) by k-fold cross-validation.

    Candidates: every degree in ``degrees`` with every threshold in ``thresholds`` (input
    units, the same for every input; ``"auto"`` scans 0 to 30 % of the input range in 2 %
    steps above ``p_min``); the scale is ``p_max - threshold`` (features run from 0 to 1). A
    candidate whose folds would leave fewer rows than coefficients is skipped, and so is one
    the configurations cannot identify (rank-deficient features, e.g. a cubic on three
    levels): between the measured levels its prediction would be an artefact of the fit.
    The choice minimises the mean over outputs of the normalised cross-validated squared
    error. With ``thresholds="auto"`` and ``per_input``, the best candidate's thresholds are
    then refined one input at a time over the same grid (two passes of coordinate descent),
    for each input the plan identifies a threshold of (at least 3 distinct values in the
    lower 30 % of its range); the others keep the shared one. Returns the basis and the
    table of candidates tried (degree, threshold, cv_fit_percent = 100 (1 - sqrt(cost)))."""
    P, Y = as_arrays(P, Y)
    n = P.shape[1]
    lo = np.broadcast_to(np.asarray(p_min, dtype=float), (n,))
    hi = np.broadcast_to(np.asarray(p_max, dtype=float), (n,))
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi <= lo):
        raise InputError("basis selection needs finite input ranges with min < max")
    auto = isinstance(thresholds, str)
    if auto:
        if thresholds != "auto":
            raise InputError(f"threshold {thresholds!r}: give 'auto' or a value")
        candidates = [lo + f * (hi - lo) for f in THRESHOLD_STEPS]
    else:
        candidates = [np.full(n, float(t)) for t in np.atleast_1d(thresholds)]
    N = P.shape[0]
    fold_idx = kfold_indices(N, folds, seed)
    smallest_train = N - int(np.ceil(N / folds))
    table: list[dict[str, Any]] = []
    best: tuple[float, Basis] | None = None

    def score(basis: Basis) -> float | None:
        if smallest_train < basis.n_features + 1 or N < basis.n_features + 2:
            return None
        F = basis.features(P)
        if not identifiable(F):
            return math.nan
        return normalised_cost(Y, cv_lsq(F, Y, fold_idx))

    def row(basis: Basis, cost: float, step: str) -> dict[str, Any]:
        r: dict[str, Any] = {"degree": basis.degree,
                             "threshold": [float(v) for v in basis.threshold]}
        if math.isnan(cost):
            r["cv_fit_percent"] = None
            r["skipped"] = "not identifiable from these configurations (rank-deficient features)"
        else:
            r["cv_fit_percent"] = (100.0 * (1.0 - math.sqrt(cost))
                                   if math.isfinite(cost) else None)
        if step != "shared":
            r["step"] = step
        return r

    with single_threaded_blas():
        for degree in degrees:
            for th in candidates:
                if np.any(th >= hi) or not np.all(np.isfinite(th)):
                    continue
                basis = Basis(tuple(input_names), degree, tuple(th), tuple(hi - th))
                cost = score(basis)
                if cost is None:
                    continue
                table.append(row(basis, cost, "shared"))
                if math.isfinite(cost) and (best is None
                                            or cost < best[0] - 1e-12 * abs(best[0])):
                    best = (cost, basis)
        if best is None:
            raise InputError(f"data: too few configurations ({N}) for any candidate basis "
                             f"with {folds}-fold cross-validation")
        if auto and per_input:
            band = lo + 0.3 * (hi - lo)
            free = [j for j in range(n)
                    if np.unique(P[(P[:, j] >= lo[j]) & (P[:, j] <= band[j]), j]).size >= 3]
            for _ in range(2):
                improved = False
                for j in free:
                    for th_j in (c[j] for c in candidates):
                        th = np.array(best[1].threshold)
                        if th_j == th[j]:
                            continue
                        th[j] = th_j
                        basis = Basis(tuple(input_names), best[1].degree, tuple(th),
                                      tuple(hi - th))
                        cost = score(basis)
                        if cost is None or not math.isfinite(cost):
                            continue
                        if cost < best[0] - 1e-12 * abs(best[0]):
                            best, improved = (cost, basis), True
                            table.append(row(basis, cost, f"per-input {input_names[j]}"))
                if not improved:
                    break
    return best[1], table


class BasisKind(linear.LinearKind):
    name = "basis"
    label = "Eq. 5 on a feature basis"
    simplicity = 10
    options = (
        KindOption("basis", "The degrees the basis selection may choose: affine (1, Eq. 5 "
                   "on effective pressures with --threshold), quadratic (2), cubic (3), "
                   "auto (1-3, chosen by cross-validation).", "auto", "DEGREE", BASES,
                   parse_basis),
        KindOption("threshold", "Threshold of the effective pressures (input units): auto "
                   "= chosen by cross-validation, per input where the plan identifies it.",
                   "auto", "auto|VALUE", None, parse_threshold),
    )
    doc_keys = ("basis", "gain", "offset", "uncertainty")

    def implied_by(self, given: dict[str, Any]) -> bool:
        """``--basis`` quadratic/cubic/auto or a ``--threshold`` value ask for a basis."""
        return given.get("basis") not in (None, "affine") or \
            given.get("threshold") not in (None, "auto")

    def candidates(self, ctx: Any) -> list[Candidate]:
        t0 = time.perf_counter()
        basis_opt, threshold = ctx.options["basis"], ctx.options["threshold"]
        if threshold != "auto" and np.any(threshold >= ctx.hi):
            raise InputError(f"threshold: {threshold:g} is not below every input's "
                             f"maximum ({np.min(ctx.hi):g})", argument="threshold")
        data = ctx.data
        basis, table = select_basis(data.P, data.Y, [c.name for c in data.inputs], ctx.lo,
                                    ctx.hi, degrees=BASIS_DEGREES[basis_opt],
                                    thresholds=threshold, folds=ctx.n_folds, seed=ctx.seed)
        ctx.record("basis_selection", {
            "requested": basis_opt, "threshold": threshold,
            "criterion": "mean normalised cross-validated squared error over outputs",
            "candidates": table})
        row = {"basis": {"degree": basis.degree,
                         "threshold": [float(v) for v in basis.threshold]}}
        return [linear.candidate(ctx, self.name, basis, row, t0)]


KIND = BasisKind()
