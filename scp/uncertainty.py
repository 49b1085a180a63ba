"""What a model knows about its own error: predictive std and the region its data cover.

:class:`LinearStd` is the predictive standard deviation of a least-squares model (affine
Eq. 5, or Eq. 5 on a basis phi(p)) for a new measurement at p:

    std_i(p) = q_i s_i sqrt(1 + x' (X'X)^-1 x),    x = [phi(p), 1]

(the classical OLS prediction interval; X = [phi(P), 1] the regression matrix of the fit,
s_i the residual standard deviation of output i, q_i a calibration factor chosen by
cross-validation so that 95.4 % of held-out errors fall within 2 std). The GP kind has its
own (scp/models/gp.py).

:class:`DataRegion` is where the data were measured: the input box actually covered and a
distance-to-data measure, the Euclidean distance from p (inputs scaled by the box's size) to
the nearest measured configuration (of a space-filling subset of at most
:data:`MAX_REGION_POINTS`). A point is *extrapolating* when it is outside the box or further
from the data than ``radius`` = 1.5 x the 95th percentile of the data's own
nearest-neighbour distances. NumPy only.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.artefacts import decode_array, encode_array
from scp.errors import InputError

#: Most configurations a model's data region keeps (a farthest-point subset beyond it).
MAX_REGION_POINTS = 2048
_BOX_RTOL = 1e-9
_CHUNK = 1024


def farthest_points(Z: np.ndarray, count: int) -> np.ndarray:
    """Indices of a space-filling subset of the rows of Z (greedy farthest-point sampling
    from the row nearest the centroid; deterministic). All rows when count >= len(Z)."""
    n = Z.shape[0]
    if count >= n:
        return np.arange(n)
    first = int(np.argmin(np.sum((Z - Z.mean(axis=0)) ** 2, axis=1)))
    chosen = [first]
    d = np.sum((Z - Z[first]) ** 2, axis=1)
    for _ in range(count - 1):
        j = int(np.argmax(d))
        chosen.append(j)
        d = np.minimum(d, np.sum((Z - Z[j]) ** 2, axis=1))
    return np.sort(np.array(chosen))


def nearest_distance(Q: np.ndarray, Z: np.ndarray, exclude_self: bool = False) -> np.ndarray:
    """Distance from each row of Q to its nearest row of Z (chunked)."""
    out = np.empty(Q.shape[0])
    zz = np.sum(Z * Z, axis=1)
    for i in range(0, Q.shape[0], _CHUNK):
        q = Q[i:i + _CHUNK]
        d2 = np.sum(q * q, axis=1)[:, None] + zz[None, :] - 2.0 * q @ Z.T
        if exclude_self:
            d2[np.arange(q.shape[0]), np.arange(i, i + q.shape[0])] = np.inf
        out[i:i + _CHUNK] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out


@dataclass
class DataRegion:
    """The measured input box, and the data points for the distance-to-data measure."""

    box_min: np.ndarray
    box_max: np.ndarray
    points: np.ndarray     # (M, n), scaled: (p - box_min) / span
    radius: float

    @property
    def span(self) -> np.ndarray:
        s = self.box_max - self.box_min
        return np.where(s > 0, s, 1.0)

    @classmethod
    def from_data(cls, P: np.ndarray) -> DataRegion:
        P = np.asarray(P, dtype=float)
        lo, hi = P.min(axis=0), P.max(axis=0)
        span = np.where(hi > lo, hi - lo, 1.0)
        Z = np.unique((P - lo) / span, axis=0)
        Z = Z[farthest_points(Z, MAX_REGION_POINTS)]
        if Z.shape[0] > 1:
            nn = nearest_distance(Z, Z, exclude_self=True)
            radius = 1.5 * float(np.percentile(nn, 95))
        else:
            radius = 0.0
        return cls(lo, hi, Z, radius)

    def distance(self, P: np.ndarray) -> np.ndarray:
        """Scaled distance from each input vector to the nearest measured configuration."""
        P = np.atleast_2d(np.asarray(P, dtype=float))
        return nearest_distance((P - self.box_min) / self.span, self.points)

    def outside_box(self, P: np.ndarray) -> np.ndarray:
        P = np.atleast_2d(np.asarray(P, dtype=float))
        tol = _BOX_RTOL * np.maximum(self.span, np.abs(self.box_max))
        return np.any((P < self.box_min - tol) | (P > self.box_max + tol), axis=1)

    def extrapolating(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flags (N,), distance (N,)): outside the measured box or further than
        ``radius`` from every measured configuration."""
        d = self.distance(P)
        return self.outside_box(P) | (d > self.radius * (1 + 1e-12)), d

    def to_doc(self) -> dict[str, Any]:
        return {"box_min": self.box_min.tolist(), "box_max": self.box_max.tolist(),
                "radius": float(self.radius),
                "distance": "Euclidean, inputs scaled by the box (p - box_min) / "
                            "(box_max - box_min), to the nearest measured configuration",
                "points": encode_array(self.points)}

    @classmethod
    def from_doc(cls, doc: Any, n: int, path: str | os.PathLike) -> DataRegion:
        if not isinstance(doc, dict):
            raise InputError(f"{path}: field 'data_region' must be a mapping")
        lo = _vector(doc.get("box_min"), n, path, "data_region.box_min")
        hi = _vector(doc.get("box_max"), n, path, "data_region.box_max")
        if np.any(lo > hi):
            raise InputError(f"{path}: field 'data_region.box_min' is above 'box_max'")
        r = doc.get("radius")
        if isinstance(r, bool) or not isinstance(r, int | float) or not math.isfinite(r) \
                or r < 0:
            raise InputError(f"{path}: field 'data_region.radius' must be a non-negative "
                             f"number, got {r!r}")
        pts = decode_array(doc.get("points"), path, "data_region.points", (None, n))
        if pts.shape[0] < 1:
            raise InputError(f"{path}: field 'data_region.points' has no rows")
        return cls(lo, hi, pts, float(r))


@dataclass
class LinearStd:
    """The predictive std of a least-squares model (see the module docstring)."""

    xtx_inv: np.ndarray      # (F + 1, F + 1), the intercept last
    residual_std: np.ndarray  # s (m,)
    std_scale: np.ndarray     # q (m,)

    def predict_std(self, F: np.ndarray) -> np.ndarray:
        """std (N, m) for features F (N, F) of the model's basis (or the inputs: Eq. 5)."""
        X = np.hstack([F, np.ones((F.shape[0], 1))])
        lev = np.maximum(np.einsum("nf,fg,ng->n", X, self.xtx_inv, X), 0.0)
        return np.sqrt(1.0 + lev)[:, None] * (self.residual_std * self.std_scale)[None, :]

    def parameter_std(self, F: np.ndarray) -> np.ndarray:
        """The std of the fitted mean alone, q s sqrt(x' (X'X)^-1 x): (N, m)."""
        X = np.hstack([F, np.ones((F.shape[0], 1))])
        lev = np.maximum(np.einsum("nf,fg,ng->n", X, self.xtx_inv, X), 0.0)
        return np.sqrt(lev)[:, None] * (self.residual_std * self.std_scale)[None, :]

    def to_doc(self) -> dict[str, Any]:
        return {"method": "least-squares prediction interval, s sqrt(1 + x'(X'X)^-1 x), "
                          "scaled by a cross-validated factor",
                "residual_std": self.residual_std.tolist(),
                "std_scale": self.std_scale.tolist(),
                "xtx_inv": encode_array(self.xtx_inv)}

    @classmethod
    def from_doc(cls, doc: Any, n_features: int, m: int, path: str | os.PathLike
                 ) -> LinearStd:
        if not isinstance(doc, dict):
            raise InputError(f"{path}: field 'uncertainty' must be a mapping")
        unknown = sorted(set(doc) - {"method", "residual_std", "std_scale", "xtx_inv"})
        if unknown:
            raise InputError(f"{path}: unknown field 'uncertainty.{unknown[0]}'")
        k = n_features + 1
        M = decode_array(doc.get("xtx_inv"), path, "uncertainty.xtx_inv", (k, k))
        s = _vector(doc.get("residual_std"), m, path, "uncertainty.residual_std")
        q = _vector(doc.get("std_scale"), m, path, "uncertainty.std_scale")
        if np.any(s < 0) or np.any(q <= 0):
            raise InputError(f"{path}: field 'uncertainty.residual_std' / 'std_scale' must "
                             f"be non-negative / positive")
        return cls(M, s, q)


def _vector(raw: Any, n: int, path: str | os.PathLike, key: str) -> np.ndarray:
    if (not isinstance(raw, list) or len(raw) != n or any(
            isinstance(v, bool) or not isinstance(v, int | float) for v in raw)):
        raise InputError(f"{path}: field '{key}' must be a list of {n} numbers")
    a = np.array(raw, dtype=float)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{path}: field '{key}' has a value that is not finite")
    return a


def calibration_factor(residuals: np.ndarray, std: np.ndarray) -> np.ndarray:
    """q per output: the factor that puts 95.45 % of the held-out |residual| / std within 2
    (the Gaussian share), from cross-validated residuals and their predicted std (N, m)."""
    z = np.abs(residuals) / np.maximum(std, 1e-300)
    q = np.quantile(z, 0.9545, axis=0) / 2.0
    return np.where(np.isfinite(q) & (q > 0), q, 1.0)


__all__ = ["DataRegion", "LinearStd", "MAX_REGION_POINTS", "calibration_factor",
           "farthest_points", "nearest_distance"]
