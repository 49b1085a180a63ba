"""Fitting the Gaussian process of a ``kind: gp`` model (prediction lives in scp/gp.py).

The GP models the residuals of the mean model (affine Eq. 5 or a basis model) over the
effective pressures u = max(p - theta, 0) / s of the mean's basis (or p / s), with one ARD
kernel shared by all outputs (squared-exponential or Matern 5/2) and a white-noise term, on
outputs normalised to zero mean and unit variance (Rasmussen & Williams 2006, Eq. 2.25-2.26,
5.8 for the marginal likelihood).

How, and why so (the budget is one minute for 5,000 configurations on a small machine):

1. The hyperparameters (length scales, signal and noise variance) maximise the log marginal
   likelihood (scikit-learn's ``GaussianProcessRegressor``, L-BFGS, one restart) on a
   space-filling subset of at most :data:`HYPER_MAX` configurations.
2. With those fixed, the posterior is computed on a space-filling subset of at most
   :data:`MAX_TRAIN` configurations (greedy farthest-point sampling in u; all of them when
   there are fewer): dual coefficients alpha and the inverse Cholesky factor for the variance.
3. Cross-validation refits the mean model and the posterior on each training fold (the
   hyperparameters stay those of step 1, fitted once on the whole data set: a mild optimism
   of nine numbers, stated in ``identification.selection``), so its errors and predicted std
   are held-out ones; they choose the kernel and calibrate the std (scp/uncertainty.py).

scikit-learn and scipy are imported here only, never at solve time.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.gp import ResidualGP, kernel_matrix
from scp.uncertainty import farthest_points

#: Most configurations the posterior is computed on (a space-filling subset beyond it).
MAX_TRAIN = 1000
#: Most configurations the marginal likelihood is maximised on.
HYPER_MAX = 350
#: Bounds of the hyperparameters (length scales in units of u, which runs 0..1).
LENGTH_BOUNDS = (0.03, 30.0)
NOISE_BOUNDS = (1e-6, 1.0)
SIGNAL_BOUNDS = (1e-3, 1e3)


@dataclass
class Hyper:
    kernel: str
    length_scales: np.ndarray
    signal_var: float
    noise_var: float
    log_marginal_likelihood: float


def effective_inputs(P: np.ndarray, threshold: np.ndarray | None, scale: np.ndarray
                     ) -> np.ndarray:
    if threshold is None:
        return P / scale
    return np.maximum(P - threshold, 0.0) / scale


def fit_hyper(U: np.ndarray, R: np.ndarray, kernel: str, seed: int = 0) -> Hyper:
    """Maximise the log marginal likelihood (scikit-learn) on at most HYPER_MAX rows of the
    inputs U (N, n) and residuals R (N, m), outputs normalised, one kernel for all."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

    idx = farthest_points(U, HYPER_MAX)
    Uh, Rh = U[idx], R[idx]
    Rh = (Rh - Rh.mean(axis=0)) / np.where(Rh.std(axis=0) > 0, Rh.std(axis=0), 1.0)
    n = U.shape[1]
    base = (RBF(np.full(n, 0.5), LENGTH_BOUNDS) if kernel == "se"
            else Matern(np.full(n, 0.5), LENGTH_BOUNDS, nu=2.5))
    k = ConstantKernel(1.0, SIGNAL_BOUNDS) * base + WhiteKernel(1e-2, NOISE_BOUNDS)
    gpr = GaussianProcessRegressor(k, normalize_y=False, n_restarts_optimizer=1,
                                   random_state=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gpr.fit(Uh, Rh)
    kk = gpr.kernel_
    ell = np.broadcast_to(np.asarray(kk.k1.k2.length_scale, dtype=float), (n,)).copy()
    return Hyper(kernel, ell,
                 float(kk.k1.k1.constant_value), float(kk.k2.noise_level),
                 float(gpr.log_marginal_likelihood_value_))


def posterior(U: np.ndarray, R: np.ndarray, hyper: Hyper, threshold: np.ndarray | None,
              scale: np.ndarray, max_train: int = MAX_TRAIN) -> ResidualGP:
    """The GP posterior on (at most max_train space-filling rows of) U, R with fixed
    hyperparameters: everything :class:`scp.gp.ResidualGP` needs to predict."""
    from scipy.linalg import cho_factor, solve_triangular

    idx = farthest_points(U, max_train)
    U, R = U[idx], R[idx]
    mu = R.mean(axis=0)
    sd = R.std(axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    Yn = (R - mu) / sd
    Z = U / hyper.length_scales
    c, w = hyper.signal_var, hyper.noise_var
    K = c * kernel_matrix(hyper.kernel, Z, Z)
    K[np.diag_indices_from(K)] += w
    jitter = 0.0
    for _ in range(6):
        try:
            L, _ = cho_factor(K + jitter * np.eye(len(K)), lower=True)
            break
        except np.linalg.LinAlgError:
            jitter = max(1e-10, 10 * jitter)
    else:  # pragma: no cover - w >= 1e-6 keeps K positive definite
        raise np.linalg.LinAlgError("GP covariance is not positive definite")
    L = np.tril(L)
    Linv = solve_triangular(L, np.eye(len(L)), lower=True)
    Kinv_y = Linv.T @ (Linv @ Yn)
    alpha = c * Kinv_y * sd
    return ResidualGP(kernel=hyper.kernel, length_scales=hyper.length_scales,
                      threshold=threshold, scale=scale, signal_var=c, noise_var=w + jitter,
                      y_mean=mu, y_std=sd, Z=Z, alpha=alpha, Linv=Linv,
                      std_scale=np.ones(R.shape[1]))


def gp_section_fit(hyper: Hyper, n_used: int, n_data: int) -> dict[str, Any]:
    return {"method": "log marginal likelihood (scikit-learn GaussianProcessRegressor, "
                      "L-BFGS-B, 1 restart) on a space-filling subset, outputs normalised, "
                      "one kernel for all outputs",
            "hyper_configurations": int(min(n_data, HYPER_MAX)),
            "train_configurations": int(n_used), "data_configurations": int(n_data),
            "max_train": MAX_TRAIN,
            "log_marginal_likelihood": float(hyper.log_marginal_likelihood)}


__all__ = ["HYPER_MAX", "MAX_TRAIN", "Hyper", "effective_inputs", "fit_hyper", "posterior"]
