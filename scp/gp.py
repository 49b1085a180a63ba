"""The Gaussian-process part of a ``kind: gp`` model: prediction, Jacobian and variance in NumPy.

A gp model is its mean model (affine Eq. 5 or a :class:`scp.basis.Basis` model,
x = K phi(p) + c) plus a Gaussian process on that model's residuals (Rasmussen & Williams,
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
analytic (kernel derivative times dz/dp).

Everything prediction needs is stored in the model file (training inputs z_t, dual
coefficients alpha, the inverse Cholesky factor of c K + w I for the variance): no
scikit-learn and no scipy at solve time. Arrays are stored as base64 little-endian float64
(:func:`encode_array`), the inverse Cholesky factor as its packed lower triangle.
"""

from __future__ import annotations

import base64
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.errors import InputError

KERNELS = ("se", "matern52")
_SQRT5 = math.sqrt(5.0)
_CHUNK = 2048  # query rows per kernel block (bounds memory at 2048 x n_train)


# ---------------------------------------------------------------- array encoding
def encode_array(a: np.ndarray) -> dict[str, Any]:
    """A float array as ``{shape, base64}`` (little-endian float64)."""
    a = np.ascontiguousarray(np.asarray(a, dtype="<f8"))
    return {"shape": list(a.shape), "base64": base64.b64encode(a.tobytes()).decode("ascii")}


def decode_array(doc: Any, path: str | os.PathLike, key: str,
                 shape: tuple[int | None, ...] | None = None) -> np.ndarray:
    """The array of :func:`encode_array`; errors name the file and the field."""
    if not isinstance(doc, dict) or "base64" not in doc or "shape" not in doc:
        raise InputError(f"{path}: field '{key}' must be a mapping with 'shape' and 'base64'")
    sh = doc["shape"]
    if not isinstance(sh, list) or not all(isinstance(v, int) and not isinstance(v, bool)
                                           and v >= 0 for v in sh):
        raise InputError(f"{path}: field '{key}.shape' must be a list of sizes")
    try:
        raw = base64.b64decode(str(doc["base64"]), validate=True)
    except (ValueError, TypeError):
        raise InputError(f"{path}: field '{key}.base64' is not base64") from None
    if len(raw) != 8 * int(np.prod(sh, dtype=np.int64)):
        raise InputError(f"{path}: field '{key}' holds {len(raw) // 8} values for shape {sh}")
    a = np.frombuffer(raw, dtype="<f8").reshape(sh).astype(float)
    if shape is not None and (len(shape) != a.ndim or any(
            s is not None and s != v for s, v in zip(shape, a.shape, strict=False))):
        want = ["*" if s is None else s for s in shape]
        raise InputError(f"{path}: field '{key}' has shape {list(a.shape)}, expected {want}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{path}: field '{key}' has a value that is not finite")
    return a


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
                    or (positive and v <= 0) or v < 0:
                raise InputError(f"{path}: field 'gp.{key}' must be a "
                                 f"{'positive' if positive else 'non-negative'} number, "
                                 f"got {v!r}")
            return float(v)

        Z = decode_array(doc.get("train_inputs"), path, "gp.train_inputs", (None, n_inputs))
        n = Z.shape[0]
        if n < 1:
            raise InputError(f"{path}: field 'gp.train_inputs' has no rows")
        alpha = decode_array(doc.get("dual_coefficients"), path, "gp.dual_coefficients",
                             (n, n_outputs))
        packed = decode_array(doc.get("inverse_cholesky"), path, "gp.inverse_cholesky",
                              (n * (n + 1) // 2,))
        return cls(kernel=kernel,
                   length_scales=vec("length_scales", n_inputs, positive=True),
                   threshold=vec("threshold", n_inputs, optional=True),
                   scale=vec("scale", n_inputs, positive=True),
                   signal_var=num("signal_variance", True),
                   noise_var=num("noise_variance", False),
                   y_mean=vec("residual_mean", n_outputs),
                   y_std=vec("residual_std", n_outputs, positive=True),
                   Z=Z, alpha=alpha, Linv=unpack_lower(packed, n),
                   std_scale=vec("std_scale", n_outputs, positive=True))


__all__ = ["KERNELS", "ResidualGP", "decode_array", "encode_array", "kernel_matrix"]
