"""Model selection by cross-validation: the basis (degree, per-input thresholds) and the kind.

One set of k folds (:func:`scp.identify.affine.kfold_indices`, seeded) serves every
candidate, so their cross-validated errors are comparable:

* ``affine``: the paper's Eq. 5 on the pressures;
* ``basis``: Eq. 5 on the features of a :class:`scp.basis.Basis` (effective pressures
  e_j = max(p_j - theta_j, 0) / s_j and their products), degree and thresholds chosen by
  :func:`select_basis`: a shared threshold on a grid, then per-input thresholds by
  coordinate descent where the plan identifies them (at least 3 distinct values of that
  input in the lower 30 % of its range), else the shared one;
* ``gp``: the better of those two as the mean plus a Gaussian process on its residuals
  (scp/identify/gp.py), kernel (squared-exponential or Matern 5/2) chosen by the same CV.
  In each fold the mean and the GP posterior are refitted on the training part.

``auto`` keeps the candidate with the smallest cross-validated RMS of the 3-D tip error
(when the outputs include x, y, z in one unit; otherwise of the error norm over outputs),
or the simplest one (affine, then basis, then gp) within 2 % of it. Every candidate's CV
RMS and median are returned for ``identification.selection``. The choice of degree and
thresholds uses the same folds, so the basis candidate's CV error is slightly optimistic;
so is the GP's (hyperparameters fitted once on all data); affine's is not. The predictive
std of the chosen model is calibrated on
its held-out residuals (scp/uncertainty.py).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scp.basis import Basis
from scp.errors import InputError
from scp.identify.affine import _as_arrays, kfold_indices, regression_matrix
from scp.uncertainty import DataRegion, LinearStd, calibration_factor

KIND_CHOICES = ("affine", "basis", "gp", "auto")
_COLLINEAR_COND = 1e8
THRESHOLD_STEPS = np.arange(0.0, 0.30 + 1e-9, 0.02)
#: A simpler kind is kept when its CV RMS is within this fraction of the best one's.
SIMPLER_WITHIN = 0.02


@contextlib.contextmanager
def single_threaded_blas():
    """BLAS on one thread for many small solves (on a shared machine a 2-thread OpenBLAS is
    many times slower for 100 x 100 problems)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        yield
        return
    with threadpool_limits(1, user_api="blas"):
        yield


# ---------------------------------------------------------------- fast least squares CV
def _solve_normal(G: np.ndarray, B: np.ndarray) -> np.ndarray:
    """theta of min ||X theta - Y|| from G = X'X, B = X'Y, columns equilibrated."""
    d = np.sqrt(np.maximum(np.diag(G), 1e-300))
    Gs = G / np.outer(d, d)
    try:
        th = np.linalg.solve(Gs, B / d[:, None])
        if not np.all(np.isfinite(th)):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        th = np.linalg.lstsq(Gs, B / d[:, None], rcond=None)[0]
    return th / d[:, None]


def lsq_fit(F: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """theta ((F + 1), m) of Y ~ [F, 1] theta (SVD least squares)."""
    return np.linalg.lstsq(regression_matrix(F), Y, rcond=None)[0]


def cv_lsq(F: np.ndarray, Y: np.ndarray, folds: list[np.ndarray]) -> np.ndarray:
    """Out-of-fold predictions of the least squares Y ~ [F, 1] theta on the given folds
    (normal equations downdated per fold; the candidates are identifiable, see
    :func:`identifiable`)."""
    X = regression_matrix(F)
    G, B = X.T @ X, X.T @ Y
    out = np.empty_like(Y)
    for test in folds:
        Xt = X[test]
        th = _solve_normal(G - Xt.T @ Xt, B - Xt.T @ Y[test])
        out[test] = Xt @ th
    return out


def identifiable(F: np.ndarray) -> bool:
    """Full column rank of [F, 1] with unit-norm columns (condition below 1e8): every
    feature's coefficient is determined by the data, none is an arbitrary minimum-norm
    split between aliased features (e.g. a cubic term on three pressure levels)."""
    X = regression_matrix(F)
    X = X / np.maximum(np.linalg.norm(X, axis=0), 1e-300)
    sv = np.linalg.svd(X, compute_uv=False)
    return bool(X.shape[0] >= X.shape[1] and sv[-1] > sv[0] / _COLLINEAR_COND)


def normalised_cost(Y: np.ndarray, cv: np.ndarray) -> float:
    """Mean over outputs of ||y - y_cv||^2 / ||y - mean y||^2 (unit-free; lower is better)."""
    den = np.sum((Y - Y.mean(axis=0)) ** 2, axis=0)
    num = np.sum((Y - cv) ** 2, axis=0)
    ok = den > 0
    return float(np.mean(num[ok] / den[ok])) if ok.any() else float("inf")


# ---------------------------------------------------------------- basis selection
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
    P, Y = _as_arrays(P, Y)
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


# ---------------------------------------------------------------- kind selection
def position_index(output_names: list[str], units: list[str]) -> list[int] | None:
    idx = [output_names.index(n) for n in ("x", "y", "z") if n in output_names]
    if len(idx) == 3 and len({units[i] for i in idx}) == 1:
        return idx
    return None


def cv_scores(Y: np.ndarray, cv: np.ndarray, pos: list[int] | None) -> dict[str, float]:
    """CV RMS and median of the 3-D error (or of the per-output error norm), and the
    normalised cost."""
    idx = pos if pos is not None else list(range(Y.shape[1]))
    e = np.linalg.norm(cv[:, idx] - Y[:, idx], axis=1)
    return {"cv_rms": float(np.sqrt(np.mean(e * e))), "cv_median": float(np.median(e)),
            "cv_cost": normalised_cost(Y, cv)}


@dataclass
class Candidate:
    kind: str
    cv: np.ndarray                       # (N, m) out-of-fold predictions
    cv_std: np.ndarray | None = None     # (N, m) out-of-fold predicted std (gp)
    basis: Basis | None = None           # the basis (or mean basis for gp); None = affine
    kernel: str | None = None
    hyper: Any = None
    scores: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0


def _mean_features(basis: Basis | None, P: np.ndarray) -> np.ndarray:
    return P if basis is None else basis.features(P)


def _gp_inputs(basis: Basis | None, lo: np.ndarray, hi: np.ndarray
               ) -> tuple[np.ndarray | None, np.ndarray]:
    """The GP's input map: the pressures scaled to their range (measured better than the
    mean basis's effective pressures on the simulator: 4.3 vs 5.7 mm RMS, LHS plan)."""
    span = np.where(hi > lo, hi - lo, 1.0)
    return None, span


def gp_candidates(P: np.ndarray, Y: np.ndarray, mean_basis: Basis | None, lo: np.ndarray,
                  hi: np.ndarray, fold_idx: list[np.ndarray], kernels: tuple[str, ...],
                  seed: int, pos: list[int] | None) -> list[Candidate]:
    """CV of mean + GP for each kernel, on the given folds (see the module docstring)."""
    import time

    from scp.identify.gp import effective_inputs, fit_hyper, posterior

    thr, scale = _gp_inputs(mean_basis, lo, hi)
    F = _mean_features(mean_basis, P)
    theta = lsq_fit(F, Y)
    R = Y - regression_matrix(F) @ theta
    U = effective_inputs(P, thr, scale)
    out = []
    for kernel in kernels:
        t0 = time.perf_counter()
        hyper = fit_hyper(U, R, kernel, seed)
        cv = np.empty_like(Y)
        cv_std = np.empty_like(Y)
        for test in fold_idx:
            train = np.ones(len(P), dtype=bool)
            train[test] = False
            th_f = lsq_fit(F[train], Y[train])
            R_f = Y[train] - regression_matrix(F[train]) @ th_f
            g = posterior(U[train], R_f, hyper, thr, scale)
            cv[test] = regression_matrix(F[test]) @ th_f + g.predict(P[test])
            cv_std[test] = g.predict_std(P[test])
        c = Candidate("gp", cv, cv_std, mean_basis, kernel, hyper,
                      seconds=time.perf_counter() - t0)
        c.scores = cv_scores(Y, cv, pos)
        out.append(c)
    return out


@dataclass
class Selection:
    """The outcome of :func:`select_model`: the chosen candidate, the table, the parts."""

    chosen: Candidate
    candidates: list[Candidate]
    basis_table: list[dict[str, Any]] | None
    criterion: str
    folds: int
    seed: int

    def table(self) -> list[dict[str, Any]]:
        rows = []
        for c in self.candidates:
            r: dict[str, Any] = {"kind": c.kind, "cv_rms": c.scores["cv_rms"],
                                 "cv_median": c.scores["cv_median"],
                                 "chosen": c is self.chosen,
                                 "seconds": round(c.seconds, 2)}
            if c.basis is not None:
                r["basis"] = {"degree": c.basis.degree,
                              "threshold": [float(v) for v in c.basis.threshold]}
            elif c.kind != "affine":
                r["basis"] = "affine"
            if c.kernel is not None:
                r["kernel"] = c.kernel
            if c.cv_std is not None or c.kind != "gp":
                pass
            rows.append(r)
        return rows


def select_model(P: Any, Y: Any, input_names: list[str], output_names: list[str],
                 output_units: list[str], p_min: Any, p_max: Any, *, kind: str = "auto",
                 degrees: tuple[int, ...] = (1, 2, 3), thresholds: Any = "auto",
                 kernels: tuple[str, ...] = ("se", "matern52"), folds: int = 5,
                 seed: int = 0) -> Selection:
    """Compare the kinds on the same folds and keep the best (see the module docstring).

    ``kind`` affine|basis|gp evaluates that kind alone (gp needs the basis selection for
    its mean); ``auto`` all three."""
    import time

    if kind not in KIND_CHOICES:
        raise InputError(f"kind {kind!r} is not one of {', '.join(KIND_CHOICES)}")
    P, Y = _as_arrays(P, Y)
    N, n = P.shape
    lo = np.broadcast_to(np.asarray(p_min, dtype=float), (n,)).copy()
    hi = np.broadcast_to(np.asarray(p_max, dtype=float), (n,)).copy()
    fold_idx = kfold_indices(N, folds, seed)
    pos = position_index(output_names, output_units)
    cands: list[Candidate] = []
    basis_table = None
    with single_threaded_blas():
        if kind in ("affine", "auto", "gp"):
            t0 = time.perf_counter()
            c = Candidate("affine", cv_lsq(P, Y, fold_idx))
            c.seconds = time.perf_counter() - t0
            c.scores = cv_scores(Y, c.cv, pos)
            cands.append(c)
        if kind in ("basis", "auto", "gp"):
            t0 = time.perf_counter()
            basis, basis_table = select_basis(P, Y, input_names, lo, hi, degrees=degrees,
                                              thresholds=thresholds, folds=folds, seed=seed)
            c = Candidate("basis", cv_lsq(basis.features(P), Y, fold_idx), basis=basis)
            c.seconds = time.perf_counter() - t0
            c.scores = cv_scores(Y, c.cv, pos)
            cands.append(c)
        if kind in ("gp", "auto"):
            ls = [c for c in cands if c.kind in ("affine", "basis")]
            mean = min(ls, key=lambda c: c.scores["cv_rms"])
            cands.extend(gp_candidates(P, Y, mean.basis, lo, hi, fold_idx, kernels, seed,
                                       pos))
    pool = cands if kind == "auto" else [c for c in cands if c.kind == kind]
    # the simplest candidate (affine, basis, gp: the order of ``pool``) within
    # SIMPLER_WITHIN of the best CV RMS: a GP on the noise of affine data does not win by
    # luck of the folds
    best = min(c.scores["cv_rms"] for c in pool)
    chosen = next(c for c in pool if c.scores["cv_rms"] <= best * (1.0 + SIMPLER_WITHIN))
    crit = ("smallest cross-validated RMS of the 3-D tip error" if pos is not None else
            "smallest cross-validated RMS of the error norm over outputs")
    return Selection(chosen, cands, basis_table, crit, folds, seed)


# ---------------------------------------------------------------- the chosen model's parts
def linear_std(F: np.ndarray, Y: np.ndarray, theta: np.ndarray, cv: np.ndarray | None
               ) -> LinearStd:
    """The least-squares prediction std of the fit theta on features F, calibrated on the
    held-out residuals ``Y - cv`` (not calibrated: factor 1, without ``cv``)."""
    X = regression_matrix(F)
    N, k = X.shape
    R = Y - X @ theta
    dof = max(N - k, 1)
    s = np.sqrt(np.sum(R * R, axis=0) / dof)
    xtx_inv = np.linalg.pinv(X.T @ X)
    unc = LinearStd(xtx_inv, s, np.ones(Y.shape[1]))
    if cv is not None:
        unc.std_scale = calibration_factor(Y - cv, unc.predict_std(F))
    return unc


def final_gp(P: np.ndarray, Y: np.ndarray, cand: Candidate, lo: np.ndarray, hi: np.ndarray
             ) -> tuple[np.ndarray, Any]:
    """The mean's theta on all data and the GP posterior on its residuals, with the std
    calibrated on the candidate's held-out residuals and std."""
    from scp.identify.gp import effective_inputs, posterior

    thr, scale = _gp_inputs(cand.basis, lo, hi)
    F = _mean_features(cand.basis, P)
    theta = lsq_fit(F, Y)
    R = Y - regression_matrix(F) @ theta
    with single_threaded_blas():
        g = posterior(effective_inputs(P, thr, scale), R, cand.hyper, thr, scale)
    g.std_scale = calibration_factor(Y - cand.cv, cand.cv_std)
    return theta, g


def data_region(P: np.ndarray) -> DataRegion:
    return DataRegion.from_data(P)


__all__ = ["KIND_CHOICES", "Candidate", "Selection", "cv_lsq", "final_gp", "identifiable",
           "linear_std", "select_basis", "select_model"]
