"""The gp kind: a Gaussian process on the residuals of a mean model (any registered kind).

A gp model is its mean model plus a GP on that model's residuals (Rasmussen & Williams,
*Gaussian Processes for Machine Learning*, 2006, Eq. 2.25-2.26):

    u(p)   = max(p - theta, 0) / s         (effective pressures; p / s without a threshold)
    z(p)   = u(p) / ell                    (ARD: one length scale per input, shared by outputs)
    r_i(p) = mu_i + sum_t k(z(p), z_t) alpha_ti              posterior mean, output i
    v(p)   = c (1 - c k_*' (c K + w I)^-1 k_*)               posterior variance (normalised)
    std_i(p) = sigma_i * q_i * sqrt(v(p) + w)                predictive std of a measurement

with k the squared-exponential kernel exp(-r^2 / 2) or the Matern 5/2 kernel
(1 + sqrt5 r + 5 r^2 / 3) exp(-sqrt5 r), r = |z - z_t|; c the signal variance and w the
noise variance of the normalised residuals (shared by the outputs); sigma_i the output's
residual standard deviation; q_i a calibration factor chosen by cross-validation (so that the
share of held-out errors within 2 std is the Gaussian 95.4 %). The Jacobian dr/dp is
analytic (kernel derivative times dz/dp). The model's prediction and Jacobian are the mean's
plus the GP's; its std combines the GP's with the mean's coefficient std (so it grows away
from the data where the GP's own prior saturates).

**The file.** An affine or basis mean is stored as such a model's fields (``basis``,
``gain``, ``offset``, ``uncertainty``: the files scp has always written); any other kind's
mean as a nested ``mean:`` section (that kind's own fields with its ``kind:``), so a GP on
the residuals of, e.g., a constant-curvature model is one file. The GP itself is ``gp:``:
everything prediction needs (training inputs z_t, dual coefficients alpha, the inverse
Cholesky factor of c K + w I for the variance, as base64 little-endian float64 arrays,
scp/artefacts.py :func:`~scp.artefacts.encode_array`, the factor as its packed lower
triangle): no scikit-learn and no scipy at solve time. On load the factor is checked against
the kernel matrix it implies (L^-1 (c K + w I) L^-T = I on the training inputs, tested on
probe vectors), so a corrupted or edited factor is refused, not silently used for the std.

**Fitting** (scikit-learn and scipy imported only then; the budget is one minute for 5,000
configurations on a small machine):

1. The mean: the best by CV RMS of the candidates of the kinds in :data:`GPKind.uses` that
   apply to the data, on the same folds (affine, basis, pcc when the data's segments are
   known, any plug-in kind; the ``--gp-mean`` option names them instead).
2. The hyperparameters (length scales, signal and noise variance) maximise the log marginal
   likelihood (scikit-learn's ``GaussianProcessRegressor``, L-BFGS, one restart) on a
   space-filling subset of at most :data:`HYPER_MAX` configurations, over the inputs scaled
   to their range (measured better than the mean basis's effective pressures on the
   simulator: 4.3 vs 5.7 mm RMS, LHS plan), one kernel for all outputs normalised to zero
   mean and unit variance (Eq. 5.8 for the marginal likelihood).
3. With those fixed, the posterior is computed on a space-filling subset of at most
   :data:`MAX_TRAIN` configurations (greedy farthest-point sampling in u; all of them when
   there are fewer): dual coefficients alpha and the inverse Cholesky factor.
4. Cross-validation refits the mean and the posterior on each training fold (the
   hyperparameters stay those of step 2, fitted once on the whole data set: a mild optimism
   of nine numbers, stated in ``identification.selection``), so its errors and predicted std
   are held-out ones; they choose the kernel (squared-exponential or Matern 5/2) and
   calibrate the std (scp/uncertainty.py).
"""

from __future__ import annotations

import math
import os
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.artefacts import decode_array, encode_array
from scp.errors import InputError
from scp.models.protocol import Built, Candidate, KindOption, ModelBase

KERNELS = ("se", "matern52")
_SQRT5 = math.sqrt(5.0)
_CHUNK = 2048  # query rows per kernel block (bounds memory at 2048 x n_train)
#: Largest |z| a training input may have on load: z is in length scales of the inputs'
#: range (a fit's are below 1 / 0.03 = 34); beyond it the kernel arithmetic is not
#: representable.
MAX_TRAIN_INPUT = 1e6
#: Largest signal and noise variance a file may give (normalised residuals: the fit's
#: bounds are 1e3 and 1).
MAX_VARIANCE = 1e6
#: Largest deviation of L^-1 (c K + w I) L^-T from the identity accepted on load.
FACTOR_RTOL = 1e-3


# ---------------------------------------------------------------- array packing
def pack_lower(L: np.ndarray) -> np.ndarray:
    return L[np.tril_indices(L.shape[0])]


def unpack_lower(v: np.ndarray, n: int) -> np.ndarray:
    L = np.zeros((n, n))
    L[np.tril_indices(n)] = v
    return L


# ---------------------------------------------------------------- kernels
def kernel_matrix(kind: str, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """k(a, b) for rows of A (N, d) and B (M, d), length scales already divided out."""
    d2 = (np.sum(A * A, axis=1)[:, None] + np.sum(B * B, axis=1)[None, :] - 2.0 * A @ B.T)
    np.maximum(d2, 0.0, out=d2)
    if kind == "se":
        return np.exp(-0.5 * d2)
    r = np.sqrt(d2)
    return (1.0 + _SQRT5 * r + (5.0 / 3.0) * d2) * np.exp(-_SQRT5 * r)


def _kernel_and_slope(kind: str, A: np.ndarray, B: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """k(a, b) and g(a, b) with dk/da = -g (a - b) (both (N, M)); g is smooth at r = 0."""
    d2 = (np.sum(A * A, axis=1)[:, None] + np.sum(B * B, axis=1)[None, :] - 2.0 * A @ B.T)
    np.maximum(d2, 0.0, out=d2)
    if kind == "se":
        k = np.exp(-0.5 * d2)
        return k, k
    r = np.sqrt(d2)
    ex = np.exp(-_SQRT5 * r)
    return (1.0 + _SQRT5 * r + (5.0 / 3.0) * d2) * ex, (5.0 / 3.0) * (1.0 + _SQRT5 * r) * ex


# ---------------------------------------------------------------- the residual GP
@dataclass
class ResidualGP:
    """The GP on the mean model's residuals (see the module docstring).

    ``Z`` (n_train, n_inputs): training inputs z_t = u(p_t) / ell; ``alpha`` (n_train, m):
    dual coefficients in output units (sigma_i c (cK + wI)^-1 y_i / sigma_i); ``Linv``
    (n_train, n_train): inverse Cholesky factor of c K + w I (normalised units)."""

    kernel: str
    length_scales: np.ndarray       # ell (n,), in units of u
    threshold: np.ndarray | None    # theta (n,) input units, or None
    scale: np.ndarray               # s (n,) input units
    signal_var: float               # c (normalised)
    noise_var: float                # w (normalised)
    y_mean: np.ndarray              # mu (m,)
    y_std: np.ndarray               # sigma (m,)
    Z: np.ndarray
    alpha: np.ndarray
    Linv: np.ndarray
    std_scale: np.ndarray           # q (m,), CV calibration of the predictive std

    def __post_init__(self) -> None:
        if self.kernel not in KERNELS:
            raise InputError(f"gp: kernel must be one of {', '.join(KERNELS)}, "
                             f"got {self.kernel!r}")
        self.length_scales = np.asarray(self.length_scales, dtype=float)
        self.scale = np.asarray(self.scale, dtype=float)
        if self.threshold is not None:
            self.threshold = np.asarray(self.threshold, dtype=float)
        self.y_mean = np.asarray(self.y_mean, dtype=float)
        self.y_std = np.asarray(self.y_std, dtype=float)
        self.std_scale = np.asarray(self.std_scale, dtype=float)

    @property
    def n_train(self) -> int:
        return int(self.Z.shape[0])

    # ------------------------------------------------------------ input map
    def inputs(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """z(P) (N, n) and dz/dp (N, n) (the map is diagonal)."""
        P = np.atleast_2d(np.asarray(P, dtype=float))
        inv = 1.0 / (self.scale * self.length_scales)
        if self.threshold is None:
            return P * inv, np.broadcast_to(inv, P.shape).copy()
        above = P > self.threshold
        return (np.where(above, (P - self.threshold) * inv, 0.0),
                np.where(above, inv, 0.0))

    # ------------------------------------------------------------ evaluation
    def predict(self, P: np.ndarray) -> np.ndarray:
        """Posterior mean of the residual, (N, m)."""
        z, _ = self.inputs(P)
        out = np.empty((z.shape[0], self.alpha.shape[1]))
        for i in range(0, z.shape[0], _CHUNK):
            out[i:i + _CHUNK] = kernel_matrix(self.kernel, z[i:i + _CHUNK], self.Z) @ self.alpha
        return out + self.y_mean

    def jacobian(self, P: np.ndarray) -> np.ndarray:
        """d(residual mean)/dp, (N, m, n)."""
        z, dz = self.inputs(P)
        N, n = z.shape
        out = np.empty((N, self.alpha.shape[1], n))
        for i in range(0, N, _CHUNK):
            zc = z[i:i + _CHUNK]
            _, g = _kernel_and_slope(self.kernel, zc, self.Z)
            # d/dz sum_t k(z, z_t) alpha_t = -sum_t g_t (z - z_t) alpha_t
            ga = g @ self.alpha                                   # (c, m)
            gza = np.einsum("ct,td,tm->cmd", g, self.Z, self.alpha, optimize=True)
            dr_dz = gza - ga[:, :, None] * zc[:, None, :]
            out[i:i + _CHUNK] = dr_dz * dz[i:i + _CHUNK, None, :]
        return out

    def latent_var(self, P: np.ndarray) -> np.ndarray:
        """Posterior variance of the normalised latent function, (N,)."""
        z, _ = self.inputs(P)
        out = np.empty(z.shape[0])
        c = self.signal_var
        for i in range(0, z.shape[0], _CHUNK):
            v = (c * kernel_matrix(self.kernel, z[i:i + _CHUNK], self.Z)) @ self.Linv.T
            out[i:i + _CHUNK] = np.maximum(c - np.sum(v * v, axis=1), 0.0)
        return out

    def predict_std(self, P: np.ndarray) -> np.ndarray:
        """Predictive standard deviation of a measurement, per output (N, m)."""
        v = self.latent_var(P) + self.noise_var
        return np.sqrt(v)[:, None] * (self.y_std * self.std_scale)[None, :]

    # ------------------------------------------------------------ files
    def to_doc(self) -> dict[str, Any]:
        return {
            "kernel": self.kernel,
            "length_scales": self.length_scales.tolist(),
            "threshold": None if self.threshold is None else self.threshold.tolist(),
            "scale": self.scale.tolist(),
            "signal_variance": float(self.signal_var),
            "noise_variance": float(self.noise_var),
            "residual_mean": self.y_mean.tolist(),
            "residual_std": self.y_std.tolist(),
            "std_scale": self.std_scale.tolist(),
            "n_train": self.n_train,
            "train_inputs": encode_array(self.Z),
            "dual_coefficients": encode_array(self.alpha),
            "inverse_cholesky": encode_array(pack_lower(self.Linv)),
        }

    @classmethod
    def from_doc(cls, doc: Any, n_inputs: int, n_outputs: int,
                 path: str | os.PathLike) -> ResidualGP:
        if not isinstance(doc, dict):
            raise InputError(f"{path}: field 'gp' must be a mapping")
        known = {"kernel", "length_scales", "threshold", "scale", "signal_variance",
                 "noise_variance", "residual_mean", "residual_std", "std_scale", "n_train",
                 "train_inputs", "dual_coefficients", "inverse_cholesky", "fit"}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise InputError(f"{path}: unknown field 'gp.{unknown[0]}'")
        kernel = doc.get("kernel")
        if kernel not in KERNELS:
            raise InputError(f"{path}: field 'gp.kernel' must be one of {', '.join(KERNELS)}, "
                             f"got {kernel!r}")

        def vec(key: str, size: int, positive: bool = False, optional: bool = False):
            raw = doc.get(key)
            if raw is None and optional:
                return None
            if (not isinstance(raw, list) or len(raw) != size or any(
                    isinstance(v, bool) or not isinstance(v, int | float) for v in raw)):
                raise InputError(f"{path}: field 'gp.{key}' must be a list of {size} numbers")
            a = np.array(raw, dtype=float)
            if not np.all(np.isfinite(a)) or (positive and np.any(a <= 0)):
                raise InputError(f"{path}: field 'gp.{key}' must be finite"
                                 + (" and positive" if positive else ""))
            return a

        def num(key: str, positive: bool) -> float:
            v = doc.get(key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or (positive and v <= 0) or v < 0 or v > MAX_VARIANCE:
                raise InputError(f"{path}: field 'gp.{key}' must be a "
                                 f"{'positive' if positive else 'non-negative'} number "
                                 f"up to {MAX_VARIANCE:g} (normalised residuals), got {v!r}")
            return float(v)

        Z = decode_array(doc.get("train_inputs"), path, "gp.train_inputs", (None, n_inputs))
        n = Z.shape[0]
        if n < 1:
            raise InputError(f"{path}: field 'gp.train_inputs' has no rows")
        alpha = decode_array(doc.get("dual_coefficients"), path, "gp.dual_coefficients",
                             (n, n_outputs))
        packed = decode_array(doc.get("inverse_cholesky"), path, "gp.inverse_cholesky",
                              (n * (n + 1) // 2,))
        gp = cls(kernel=kernel,
                   length_scales=vec("length_scales", n_inputs, positive=True),
                   threshold=vec("threshold", n_inputs, optional=True),
                   scale=vec("scale", n_inputs, positive=True),
                   signal_var=num("signal_variance", True),
                   noise_var=num("noise_variance", False),
                   y_mean=vec("residual_mean", n_outputs),
                   y_std=vec("residual_std", n_outputs, positive=True),
                 Z=Z, alpha=alpha, Linv=unpack_lower(packed, n),
                 std_scale=vec("std_scale", n_outputs, positive=True))
        gp.check(path)
        return gp

    def check(self, path: str | os.PathLike) -> None:
        """Refuse a file whose numbers do not make a GP: the inverse Cholesky factor must
        whiten the covariance it implies, L^-1 (c K + w I) L^-T = I on the training inputs
        (checked on four probe vectors, O(n^2)), and the posterior mean at the training
        inputs must be finite."""
        n = self.n_train
        big = float(np.max(np.abs(self.Z)))
        if big > MAX_TRAIN_INPUT:
            raise InputError(f"{path}: field 'gp.train_inputs' has the value {big:g}: "
                             f"training inputs are in length scales of the input range "
                             f"(at most {MAX_TRAIN_INPUT:g} is representable)")
        diag = np.diag(self.Linv)
        if np.any(diag <= 0):
            j = int(np.flatnonzero(diag <= 0)[0])
            raise InputError(f"{path}: field 'gp.inverse_cholesky' has a diagonal entry "
                             f"{diag[j]:g} at row {j}; a Cholesky factor's are positive")
        K = self.signal_var * kernel_matrix(self.kernel, self.Z, self.Z)
        K[np.diag_indices_from(K)] += self.noise_var
        V = np.random.default_rng(0).standard_normal((n, 4))
        W = self.Linv @ (K @ (self.Linv.T @ V))
        dev = float(np.max(np.linalg.norm(W - V, axis=0) / np.linalg.norm(V, axis=0)))
        if not dev <= FACTOR_RTOL:
            raise InputError(f"{path}: field 'gp.inverse_cholesky' does not match the "
                             f"kernel matrix of 'gp.train_inputs' (L^-1 K L^-T differs from "
                             f"the identity by {dev:.3g}): the file was changed")
        if not np.all(np.isfinite(kernel_matrix(self.kernel, self.Z, self.Z) @ self.alpha)):
            raise InputError(f"{path}: field 'gp.dual_coefficients' gives a prediction that "
                             f"is not finite")


# ---------------------------------------------------------------- fitting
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

    from scp.uncertainty import farthest_points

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

    from scp.uncertainty import farthest_points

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


# ---------------------------------------------------------------- the model
class GPModel(ModelBase):
    """A mean model (any kind's) plus a :class:`ResidualGP` on its residuals."""

    kind = "gp"

    def __init__(self, mean: ModelBase, gp: ResidualGP, extra: dict[str, Any] | None = None,
                 region: Any = None):
        self.mean, self.gp = mean, gp
        self.inputs, self.outputs = mean.inputs, mean.outputs
        self.extra = {} if extra is None else extra
        self.region = region

    @property
    def label(self) -> str:  # type: ignore[override]
        lin = self.mean.linear_part()
        if lin is self.mean:
            b = lin.basis
            what = "Eq. 5" if b.is_identity else f"basis degree {b.degree}"
        else:
            what = self.mean.label
        return f"GP on the residuals of {what}"

    @property
    def fit_title(self) -> str:
        return self.label

    def linear_part(self) -> Any:
        return self.mean.linear_part()

    def summary_lines(self, unit: str) -> list[str]:
        return self.mean.summary_lines(unit)

    def predict(self, pressures: np.ndarray) -> np.ndarray:
        p = np.asarray(pressures, dtype=float)
        P = np.atleast_2d(p)
        out = self.mean.predict(P) + self.gp.predict(P)
        return out[0] if p.ndim == 1 else out

    def jacobian(self, pressures: np.ndarray) -> np.ndarray:
        p = np.asarray(pressures, dtype=float)
        P = np.atleast_2d(p)
        J = self.mean.jacobian(P) + self.gp.jacobian(P)
        return J[0] if p.ndim == 1 else J

    def predict_std(self, pressures: np.ndarray) -> np.ndarray:
        """The GP's std, combined with the mean's coefficient std where it has one."""
        p = np.asarray(pressures, dtype=float)
        P = np.atleast_2d(p)
        out = self.gp.predict_std(P)
        mean_std = self.mean.coefficient_std(P)
        if mean_std is not None:
            out = np.hypot(out, mean_std)
        return out[0] if p.ndim == 1 else out

    def doc_body(self) -> dict[str, Any]:
        return self.to_doc()

    def json_keys(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return self.mean.json_keys() if _flat(self.mean) else ((), ("mean",))

    def to_doc(self) -> dict[str, Any]:
        gp = {"gp": self.gp.to_doc()}
        if _flat(self.mean):  # the fields scp has always written
            return self.layout(self.mean.doc_head(), self.mean.doc_body(),
                               self.mean.doc_tail(), gp)
        mean = self.mean.to_doc()
        for key in ("inputs", "outputs"):
            mean.pop(key, None)
        return self.layout({}, {"mean": mean}, {}, gp)


def _flat(mean: ModelBase) -> bool:
    """An affine or basis mean: stored in the top-level fields."""
    return mean.linear_part() is mean


# ---------------------------------------------------------------- the kind
def _parse_kinds(value: Any) -> tuple[str, ...]:
    from scp import models

    names = tuple(v.strip() for v in str(value).split(",") if v.strip())
    for name in names:
        if name == GPKind.name:
            raise InputError("option '--gp-mean': a GP's mean cannot be a GP")
        models.get(name, what="option '--gp-mean'")
    if not names:
        raise InputError("option '--gp-mean': give model kinds separated by commas")
    return names


def _applies(name: str, ctx: Any) -> bool:
    """Whether kind ``name`` can be fitted to this data (its ``applicable`` gives no reason):
    the GP's default means are the kinds that apply, a kind named by --gp-mean must."""
    from scp import models

    check = getattr(models.get(name), "applicable", None)
    return check is None or check(ctx.for_kind(name)) is None


class GPKind:
    name = "gp"
    label = "GP on the residuals of a mean model"
    simplicity = 30
    options = (
        KindOption("gp_mean", "Kinds whose best candidate (by CV) is the GP's mean, "
                   "comma-separated. Default: every other kind that applies to the data.",
                   None, "KIND,...", None, _parse_kinds),
    )
    required_keys: tuple[str, ...] = ()
    doc_keys = ("basis", "gain", "offset", "uncertainty", "mean", "gp")
    kernels = KERNELS

    @property
    def uses(self) -> tuple[str, ...]:
        from scp import models

        return tuple(n for n in models.kinds() if n != self.name)

    def implied_by(self, given: dict[str, Any]) -> bool:
        return False

    def applicable(self, ctx: Any) -> str | None:
        return None

    def candidates(self, ctx: Any) -> list[Candidate]:
        """CV of mean + GP for each kernel, on the given folds (the module docstring)."""
        from scp.models.lsq import single_threaded_blas

        named = ctx.options.get("gp_mean")
        kinds = named or [k for k in self.uses if _applies(k, ctx)]
        means = [c for k in kinds for c in ctx.candidates_of(k)]
        means = [c for c in means if c.refit is not None]
        if not means:
            raise InputError("option '--gp-mean': none of the kinds "
                             f"{', '.join(kinds)} gives a mean")
        mean = min(means, key=lambda c: c.scores["cv_rms"])
        P, Y = ctx.data.P, ctx.data.Y
        span = np.where(ctx.hi > ctx.lo, ctx.hi - ctx.lo, 1.0)
        everything = slice(None)   # a view: the same arrays as the mean's own fit
        R = Y - mean.refit(everything)(everything)
        U = effective_inputs(P, None, span)
        out = []
        row = _mean_row(mean)
        with single_threaded_blas():
            for kernel in self.kernels:
                t0 = time.perf_counter()
                hyper = fit_hyper(U, R, kernel, ctx.seed)
                cv = np.empty_like(Y)
                cv_std = np.empty_like(Y)
                for test in ctx.folds:
                    train = np.ones(len(P), dtype=bool)
                    train[test] = False
                    pred = mean.refit(train)
                    g = posterior(U[train], Y[train] - pred(train), hyper, None, span)
                    cv[test] = pred(test) + g.predict(P[test])
                    cv_std[test] = g.predict_std(P[test])
                out.append(Candidate(self.name, cv, cv_std, {**row, "kernel": kernel},
                                     (mean, hyper, span), seconds=time.perf_counter() - t0))
        return out

    def build(self, ctx: Any, cand: Candidate, mean: bool = False) -> Built:
        """The mean on all data and the GP posterior on its residuals, with the std
        calibrated on the candidate's held-out residuals and std."""
        from scp import models
        from scp.models.lsq import single_threaded_blas
        from scp.uncertainty import calibration_factor

        mean_cand, hyper, span = cand.state
        P, Y = ctx.data.P, ctx.data.Y
        m = models.get(mean_cand.kind).build(ctx.for_kind(mean_cand.kind), mean_cand,
                                             mean=True)
        everything = slice(None)
        R = Y - mean_cand.refit(everything)(everything)
        with single_threaded_blas():
            g = posterior(effective_inputs(P, None, span), R, hyper, None, span)
        g.std_scale = calibration_factor(Y - cand.cv, cand.cv_std)
        model = GPModel(m.model, g)
        ident = dict(m.identification)
        ident["method"] = (f"Gaussian process ({g.kernel}, ARD, shared by the outputs) on "
                           f"the residuals of {_residuals_of(m.model)}")
        ident["gp"] = gp_section_fit(hyper, g.n_train, ctx.data.n_configurations)
        return Built(model, m.predictions + g.predict(P), cand.cv, ident, m.stderr,
                     after_selection=("gp",))

    def from_doc(self, doc: dict[str, Any], inputs: list, outputs: list,
                 path: Any) -> GPModel:
        from scp import model as model_file
        from scp.models import linear

        if "gp" not in doc:
            raise InputError(f"{path}: field 'gp' is missing (kind: gp)")
        if "mean" in doc:
            sub = doc["mean"]
            if not isinstance(sub, dict) or not isinstance(sub.get("kind"), str):
                raise InputError(f"{path}: field 'mean' must be a mapping with 'kind'")
            if sub["kind"] == self.name:
                raise InputError(f"{path}: field 'mean.kind': a GP's mean cannot be a GP")
            mean = model_file.kind_from_doc(sub, inputs, outputs, path, where="mean.")
        else:
            mean = linear.from_doc(doc, inputs, outputs, path, self.name)
        gp = ResidualGP.from_doc(doc["gp"], len(inputs), len(outputs), path)
        return GPModel(mean, gp)

    def describe(self, doc: dict[str, Any]) -> dict[str, Any]:
        from scp.models import linear

        return linear.describe(doc)

    def describe_line(self, contents: dict[str, Any]) -> str:
        from scp.models import linear

        return linear.describe_line(contents)

    def describe_candidate(self, row: dict[str, Any]) -> str:
        from scp import models
        from scp.models import linear

        mean = row.get("mean")
        desc = (f"mean {models.get(mean).label}" if mean is not None
                else linear.describe_candidate(row))
        return desc + (f" + GP {row['kernel']}" if row.get("kernel") else "")


def _mean_row(mean: Candidate) -> dict[str, Any]:
    """The mean's part of a gp candidate's row in the selection table."""
    if "basis" in mean.row:
        return {"basis": mean.row["basis"]}
    if mean.kind == "affine":
        return {"basis": "affine"}
    return {"mean": mean.kind}


def _residuals_of(mean: ModelBase) -> str:
    if _flat(mean):
        b = mean.basis
        return "Eq. 5" if b.is_identity else f"a degree-{b.degree} basis model"
    return f"a {mean.kind} model ({mean.label})"


KIND = GPKind()
