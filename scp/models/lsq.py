"""The least-squares machinery the model kinds share: regression matrix, folds, CV, scores.

* :func:`kfold_indices`: the deterministic shuffled k-fold split every kind is scored on
  (one set of folds per identification, so the kinds' CV errors are comparable);
* :func:`regression_matrix`, :func:`lsq_fit`, :func:`cv_lsq`: Y ~ [F, 1] theta and its
  out-of-fold predictions (normal equations downdated per fold);
* :func:`identifiable`, :func:`normalised_cost`: whether features are determined by the
  data, and the unit-free CV cost the basis selection minimises;
* :func:`cv_scores`, :func:`position_index`: the CV RMS and median of the 3-D tip error
  (or of the error norm over outputs) that the ``auto`` selection compares;
* :func:`linear_std`: the least-squares prediction std, calibrated on held-out residuals.

NumPy only (threadpoolctl, when installed, keeps BLAS on one thread for many small solves).
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np

from scp.errors import InputError

_COLLINEAR_COND = 1e8


def as_arrays(P: Any, Y: Any) -> tuple[np.ndarray, np.ndarray]:
    """P (N, n) and Y (N, m) as finite float arrays (Y may be given as (N,))."""
    P = np.asarray(P, dtype=float)
    Y = np.asarray(Y, dtype=float)
    if P.ndim != 2:
        raise InputError(f"inputs: expected an (N, n) array, got shape {list(P.shape)}")
    if Y.ndim == 1:
        Y = Y[:, None]
    if Y.ndim != 2 or Y.shape[0] != P.shape[0]:
        raise InputError(f"outputs: expected ({P.shape[0]}, m) rows matching the inputs, "
                         f"got shape {list(Y.shape)}")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(Y))):
        raise InputError("inputs/outputs: values must be finite (found NaN or infinity)")
    return P, Y


def regression_matrix(P: np.ndarray) -> np.ndarray:
    """X = [P, 1]: the regressors of Eq. 5 with the intercept column last."""
    P = np.asarray(P, dtype=float)
    return np.hstack([P, np.ones((P.shape[0], 1))])


def check_folds(folds: int) -> None:
    """The one rule for a k-fold cross-validation's ``folds`` (the stage ``scp.identify``,
    :func:`kfold_indices` and ``fit_affine`` all ask it): at least 2."""
    if folds < 2:
        raise InputError(f"folds: must be at least 2, got {folds}", argument="folds")


def kfold_indices(n_rows: int, folds: int, seed: int = 0) -> list[np.ndarray]:
    """Deterministic shuffled k-fold split: a list of ``folds`` disjoint index arrays that
    together cover ``range(n_rows)`` exactly once; sizes differ by at most one."""
    check_folds(folds)
    if folds > n_rows:
        raise InputError(f"folds: {folds} folds need at least {folds} "
                         f"configurations, the data has {n_rows}", argument="folds")
    order = np.random.default_rng(seed).permutation(n_rows)
    return [np.sort(part) for part in np.array_split(order, folds)]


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


def position_index(output_names: list[str], units: list[str]) -> list[int] | None:
    """The columns of x, y, z when the outputs have all three in one unit, else None."""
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


def linear_std(F: np.ndarray, Y: np.ndarray, theta: np.ndarray, cv: np.ndarray | None
               ) -> Any:
    """The least-squares prediction std (scp.uncertainty.LinearStd) of the fit theta on
    features F, calibrated on the held-out residuals ``Y - cv`` (factor 1 without ``cv``)."""
    from scp.uncertainty import LinearStd, calibration_factor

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
