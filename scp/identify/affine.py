"""The static affine model of the paper's Eq. 5, fitted by least squares, with honest metrics.

For every output coordinate x_i (a MISO model, Section 2.3, Eq. 3 and 5)

    x_i = sum_j K_ij p_j + c_i

is fitted by ordinary least squares on the regression matrix X = [P, 1] (one row per
quasi-static configuration). What is reported per output, and how:

* fit percent as MATLAB's ``compare`` defines it (:func:`scp.identify.metrics.fit_percent`,
  the one the transfer functions use): ``100 (1 - ||y - yhat|| / ||y - mean(y)||)``, NaN
  for a constant output;
* RMSE and maximum absolute error, in the output's units;
* the coefficient of determination R^2 = 1 - SS_res / SS_tot;
* k-fold cross-validated RMSE, on deterministic shuffled folds (seeded), disjoint and
  covering every configuration once;
* the standard errors of the gains and offset, sqrt(diag(s^2 (X'X)^-1)) with
  s^2 = SS_res / (N - n - 1);
* the condition number of X (raw, in the data's units) and of X with unit-norm columns
  (the scale-free figure used to detect collinear inputs).

Warnings say when the data cannot identify a gain: an input that never varies, inputs that
are collinear (a near null space of the centred inputs), or too few configurations.

Only numpy is needed; nothing here reads files. Dataset helpers (``predict_dataset``,
``point_errors``) take a pandas DataFrame and an :class:`scp.model.Model`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.errors import DataWarning, InputError
from scp.identify.metrics import fit_percent
from scp.models.lsq import as_arrays as _as_arrays
from scp.models.lsq import check_folds, kfold_indices, regression_matrix

#: Relative spread below which an input is taken as never varied.
_CONSTANT_RTOL = 1e-9
#: Scaled condition number above which inputs are reported as collinear.
_COLLINEAR_COND = 1e8
#: Output names whose errors make up the 3-D (Euclidean) position error.
POSITION_OUTPUTS = ("x", "y", "z")


# ------------------------------------------------------------------ the fit itself
def min_configurations(n_inputs: int) -> int:
    """Fewest configurations Eq. 5 is fitted on: n + 1 coefficients per output plus one
    residual degree of freedom (without it neither standard errors nor fit are honest)."""
    return n_inputs + 2


def least_squares_affine(P: Any, Y: Any) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares K (m, n) and c (m,) of Eq. 5 from P (N, n) and Y (N, m).

    Solved with an SVD (numpy ``lstsq``); with rank-deficient data the minimum-norm solution
    is returned and :func:`identifiability_warnings` says which gains are not identified.
    """
    P, Y = _as_arrays(P, Y)
    X = regression_matrix(P)
    theta, *_ = np.linalg.lstsq(X, Y, rcond=None)
    return theta[:-1].T.copy(), theta[-1].copy()


# ------------------------------------------------------------------ metrics
def rmse(y: Any, yhat: Any) -> float:
    e = np.asarray(y, dtype=float) - np.asarray(yhat, dtype=float)
    return float(np.sqrt(np.mean(e * e)))


def max_abs_error(y: Any, yhat: Any) -> float:
    return float(np.max(np.abs(np.asarray(y, dtype=float) - np.asarray(yhat, dtype=float))))


def r_squared(y: Any, yhat: Any) -> float:
    """R^2 = 1 - SS_res / SS_tot (NaN when y is constant)."""
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    if ss_tot == 0.0:
        return float("nan")
    return 1.0 - float(np.sum((y - yhat) ** 2)) / ss_tot


def cross_validated_predictions(P: Any, Y: Any, folds: int = 5, seed: int = 0) -> np.ndarray:
    """Out-of-fold predictions of Eq. 5: each row predicted by the model fitted without its
    fold (k-fold cross-validation on :func:`kfold_indices`)."""
    P, Y = _as_arrays(P, Y)
    out = np.empty_like(Y)
    for test in kfold_indices(P.shape[0], folds, seed):
        train = np.ones(P.shape[0], dtype=bool)
        train[test] = False
        K, c = least_squares_affine(P[train], Y[train])
        out[test] = P[test] @ K.T + c
    return out


def gain_standard_errors(P: Any, residuals: Any) -> tuple[np.ndarray, np.ndarray]:
    """Standard errors of K (m, n) and c (m,): sqrt(diag(s^2 (X'X)^-1)) per output with
    s^2 = SS_res / (N - n - 1), the classical OLS covariance of the Eq. 5 coefficients.

    Coefficients the data cannot identify (in the null space of X) get NaN, as do all of
    them when there are no residual degrees of freedom."""
    P = np.asarray(P, dtype=float)
    R = np.asarray(residuals, dtype=float)
    if R.ndim == 1:
        R = R[:, None]
    X = regression_matrix(P)
    N, p = X.shape
    m = R.shape[1]
    dof = N - p
    if dof <= 0:
        nan = np.full((m, p), np.nan)
        return nan[:, :-1], nan[:, -1]
    _, s, Vt = np.linalg.svd(X, full_matrices=False)
    tol = s.max() * max(X.shape) * np.finfo(float).eps
    keep = s > tol
    # (X'X)^+ = V diag(1/s^2) V'; its diagonal from the kept singular directions only.
    V = Vt.T
    diag = np.sum((V[:, keep] / s[keep]) ** 2, axis=1)
    unidentified = np.zeros(p, dtype=bool)
    if not keep.all():
        unidentified = np.any(np.abs(V[:, ~keep]) > 1e-8, axis=1)
    s2 = np.sum(R * R, axis=0) / dof  # (m,)
    se = np.sqrt(np.outer(s2, diag))
    se[:, unidentified] = np.nan
    return se[:, :-1], se[:, -1]


def regression_condition(P: Any) -> tuple[float, float]:
    """Condition number of X = [P, 1]: (raw, with columns scaled to unit norm).

    The raw figure depends on the inputs' units; the scaled one does not and is what
    :func:`identifiability_warnings` uses to detect collinear inputs."""
    X = regression_matrix(P)
    raw = float(np.linalg.cond(X))
    norms = np.linalg.norm(X, axis=0)
    norms[norms == 0] = 1.0
    scaled = float(np.linalg.cond(X / norms))
    return raw, scaled


def identifiability_warnings(P: Any, input_names: list[str] | None = None) -> list[str]:
    """Say when the data cannot identify a gain of Eq. 5.

    * an input that never varies (its gain is confounded with the offset);
    * collinear inputs: the centred, scaled inputs have a (near) null direction; the inputs
      taking part in it are named;
    * too few configurations: fewer than n + 2 leaves no degree of freedom for the residual
      variance (no standard errors), fewer than 2 (n + 1) makes every metric fragile.
    """
    P = np.asarray(P, dtype=float)
    N, n = P.shape
    names = list(input_names) if input_names is not None else [f"p{j + 1}" for j in range(n)]
    out: list[str] = []
    spread = np.ptp(P, axis=0) if N else np.zeros(n)
    scale = np.maximum(np.max(np.abs(P), axis=0) if N else np.zeros(n), 1.0)
    constant = spread <= _CONSTANT_RTOL * scale
    for j in np.flatnonzero(constant):
        out.append(f"input '{names[j]}' never varies (always {P[0, j]:g}): its gain cannot be "
                   f"identified")
    if N < n + 2:
        out.append(f"only {N} configurations for {n} inputs: no residual degrees of freedom, "
                   f"standard errors cannot be computed")
    elif N < 2 * (n + 1):
        out.append(f"only {N} configurations for {n + 1} coefficients per output: metrics "
                   f"are fragile")
    varied = np.flatnonzero(~constant)
    if varied.size >= 2 and N >= 2:
        Z = P[:, varied] - P[:, varied].mean(axis=0)
        Z = Z / np.linalg.norm(Z, axis=0)
        _, s, Vt = np.linalg.svd(Z, full_matrices=False)
        if s.size and (s[-1] <= s[0] / _COLLINEAR_COND or s.size < varied.size):
            direction = Vt[-1] if s.size == varied.size else None
            if direction is None:
                involved = [names[j] for j in varied]
            else:
                big = np.abs(direction) > 0.1 * np.abs(direction).max()
                involved = [names[varied[i]] for i in np.flatnonzero(big)]
            out.append("inputs " + ", ".join(f"'{v}'" for v in involved) + " are collinear "
                       "in the data: their separate gains cannot be identified")
    return out


# ------------------------------------------------------------------ result
@dataclass
class OutputMetrics:
    """Metrics of one output's MISO model (units are the output's)."""

    fit_percent: float
    rmse: float
    max_abs_error: float
    r_squared: float
    cv_rmse: float | None
    cv_fit_percent: float | None
    gain_stderr: list[float] | None     # None: a kind without coefficient standard errors
    offset_stderr: float | None

    def to_doc(self, unit: str = "") -> dict[str, Any]:
        def num(v: float | None) -> float | None:
            return None if v is None or not np.isfinite(v) else float(v)

        doc = {
            "unit": unit,
            "fit_percent": num(self.fit_percent),
            "rmse": num(self.rmse),
            "max_abs_error": num(self.max_abs_error),
            "r_squared": num(self.r_squared),
            "cv_rmse": num(self.cv_rmse),
            "cv_fit_percent": num(self.cv_fit_percent),
        }
        if self.gain_stderr is not None:
            doc["gain_stderr"] = [num(v) for v in self.gain_stderr]
            doc["offset_stderr"] = num(self.offset_stderr)
        return doc


@dataclass
class AffineFit:
    """The result of :func:`fit_affine`: Eq. 5 coefficients and metrics (its caveats are
    issued as :class:`scp.errors.DataWarning`)."""

    gain: np.ndarray                # (m, n)
    offset: np.ndarray              # (m,)
    metrics: list[OutputMetrics]    # one per output
    condition: float                # cond([P, 1])
    condition_scaled: float         # cond of [P, 1] with unit-norm columns
    folds: int | None
    seed: int
    n_configurations: int
    cv_predictions: np.ndarray | None = None   # (N, m) out-of-fold predictions
    predictions: np.ndarray | None = None      # (N, m) in-sample predictions

    def predict(self, P: Any) -> np.ndarray:
        return np.asarray(P, dtype=float) @ self.gain.T + self.offset


def fit_affine(P: Any, Y: Any, *, folds: int | None = 5, seed: int = 0,
               input_names: list[str] | None = None) -> AffineFit:
    """Fit Eq. 5 (x_i = sum_j K_ij p_j + c_i, one MISO model per output) by least squares.

    P is (N, n) inputs, Y is (N, m) outputs. ``folds`` (>= 2) sets the k-fold
    cross-validation (``None`` skips it); when the data are too few for the requested folds
    or a training fold would have fewer rows than coefficients, cross-validation is skipped
    with a warning rather than reported on an under-determined fit.
    """
    P, Y = _as_arrays(P, Y)
    N, n = P.shape
    m = Y.shape[1]
    if N < min_configurations(n):
        raise InputError(f"data: too few configurations: {N} for {n} inputs ({n + 1} "
                         f"coefficients per output); need at least {min_configurations(n)}")
    K, c = least_squares_affine(P, Y)
    Yhat = P @ K.T + c
    R = Y - Yhat
    se_K, se_c = gain_standard_errors(P, R)
    cond_raw, cond_scaled = regression_condition(P)
    for note in identifiability_warnings(P, input_names):
        warnings.warn(note, DataWarning, stacklevel=2)

    cv: np.ndarray | None = None
    used_folds = folds
    if folds is not None:
        check_folds(folds)
        smallest_train = N - int(np.ceil(N / folds))
        if folds > N or smallest_train < n + 1:
            warnings.warn(f"cross-validation skipped: {folds} folds of {N} configurations "
                          f"leave fewer than {n + 1} rows to fit on", DataWarning, stacklevel=2)
            used_folds = None
        else:
            cv = cross_validated_predictions(P, Y, folds, seed)

    metrics = []
    for i in range(m):
        y = Y[:, i]
        metrics.append(OutputMetrics(
            fit_percent=fit_percent(y, Yhat[:, i]),
            rmse=rmse(y, Yhat[:, i]),
            max_abs_error=max_abs_error(y, Yhat[:, i]),
            r_squared=r_squared(y, Yhat[:, i]),
            cv_rmse=None if cv is None else rmse(y, cv[:, i]),
            cv_fit_percent=None if cv is None else fit_percent(y, cv[:, i]),
            gain_stderr=se_K[i].tolist(),
            offset_stderr=float(se_c[i]),
        ))
    return AffineFit(gain=K, offset=c, metrics=metrics, condition=cond_raw,
                     condition_scaled=cond_scaled, folds=used_folds, seed=seed,
                     n_configurations=N, cv_predictions=cv,
                     predictions=Yhat)


# ------------------------------------------------------------------ feature bases
def fit_basis(P: Any, Y: Any, basis: Any, *, folds: int | None = 5, seed: int = 0) -> AffineFit:
    """Eq. 5 with the features phi(p) of a :class:`scp.basis.Basis` in place of p:
    x_i = sum_k K_ik phi_k(p) + c_i, by the same least squares and with the same metrics
    (gains, standard errors and warnings are per feature)."""
    P, Y = _as_arrays(P, Y)
    return fit_affine(basis.features(P), Y, folds=folds, seed=seed, input_names=basis.names)


def position_error_summary(errors: Any) -> dict[str, float]:
    """Summary of 3-D (Euclidean) errors: median, mean, RMS, 95th percentile, max."""
    e = np.asarray(errors, dtype=float)
    return {
        "median": float(np.median(e)),
        "mean": float(np.mean(e)),
        "rms": float(np.sqrt(np.mean(e * e))),
        "p95": float(np.percentile(e, 95)),
        "max": float(np.max(e)),
    }


# ------------------------------------------------------------------ model on a dataset
def _input_matrix(model: Any, frame: Any, source: str) -> np.ndarray:
    cols = [ch.column for ch in model.inputs]
    missing = [c for c in cols if c not in frame.columns]
    if missing:
        raise InputError(f"{source}: column '{missing[0]}' is missing (model input "
                         f"'{model.inputs[cols.index(missing[0])].name}')")
    P = frame[cols].to_numpy(dtype=float)
    bad = ~np.isfinite(P)
    if bad.any():
        r, j = map(int, np.argwhere(bad)[0])
        raise InputError(f"{source}: column '{cols[j]}' row {r} is not a finite number")
    return P


def predict_dataset(model: Any, frame: Any, source: str = "<dataset>") -> Any:
    """Eq. 5 evaluated on every row of a dataset frame.

    Returns a DataFrame with one column per model output, named like the dataset's output
    columns (``x_mm`` ...), in the frame's row order and index."""
    import pandas as pd

    P = _input_matrix(model, frame, source)
    Yhat = model.predict(P)
    return pd.DataFrame(Yhat, columns=[ch.column for ch in model.outputs], index=frame.index)


def point_errors(model: Any, frame: Any, source: str = "<dataset>") -> Any:
    """Per-point errors of the model on a dataset: predicted minus measured, per output.

    Columns ``<output column>_err`` (e.g. ``x_mm_err``) for every model output the frame
    measures, and ``position_err`` (the 3-D Euclidean error, in the position unit) when the
    model has x, y and z outputs of one unit and the frame measures them."""
    import pandas as pd

    pred = predict_dataset(model, frame, source)
    out = pd.DataFrame(index=frame.index)
    found = {}
    for ch in model.outputs:
        col = ch.column
        if col not in frame.columns:
            continue
        meas = frame[col].to_numpy(dtype=float)
        out[f"{col}_err"] = pred[col].to_numpy() - meas
        found[ch.name] = ch
    if not found:
        raise InputError(f"{source}: none of the model's output columns "
                         f"({', '.join(ch.column for ch in model.outputs)}) is in the data")
    pos = [found.get(n) for n in POSITION_OUTPUTS]
    if all(pos) and len({ch.unit for ch in pos}) == 1:
        e = np.stack([out[f"{ch.column}_err"].to_numpy() for ch in pos], axis=1)
        out["position_err"] = np.linalg.norm(e, axis=1)
    return out


def error_summary(errors: Any) -> dict[str, dict[str, float]]:
    """Summaries of a :func:`point_errors` frame: per ``*_err`` column the RMSE, mean (bias)
    and max |error|; for ``position_err`` the :func:`position_error_summary`."""
    out: dict[str, dict[str, float]] = {}
    for col in errors.columns:
        e = errors[col].to_numpy(dtype=float)
        if col == "position_err":
            out[col] = position_error_summary(e)
        else:
            out[col] = {"rmse": float(np.sqrt(np.mean(e * e))), "mean": float(np.mean(e)),
                        "max_abs": float(np.max(np.abs(e)))}
    return out
