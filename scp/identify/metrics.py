"""Goodness-of-fit figures shared by the static fit (Eq. 5) and the transfer functions (Eq. 6).

Only numpy; nothing here reads files.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scp.errors import InputError

__all__ = ["fit_percent"]


def fit_percent(y: Any, yhat: Any) -> float:
    """MATLAB ``compare``'s fit: ``100 (1 - ||y - yhat|| / ||y - mean(y)||)`` (percent).

    100 is a perfect fit, 0 is no better than the mean of ``y``, negative is worse. Arrays of
    any shape are compared element by element (flattened); the shapes must match.

    A constant ``y`` has no variation to explain: the normalisation is zero and the fit is
    undefined, so the result is NaN whatever ``yhat`` is (as R^2 is; written as ``null`` in a
    model file). Raises InputError naming the argument for mismatched sizes, an empty array
    or a non-finite value (NaN or inf), so a NaN result always means "constant ``y``".
    """
    y = _finite(y, "y")
    yhat = _finite(yhat, "yhat")
    if y.shape != yhat.shape:
        raise InputError(f"fit_percent: argument 'y' has {y.size} values, 'yhat' {yhat.size}")
    if np.ptp(y) == 0.0:
        return float("nan")
    dev = y - y.mean()
    scale = float(np.max(np.abs(dev)))  # both norms scaled: no underflow or overflow
    return 100.0 * (1.0 - float(np.linalg.norm((y - yhat) / scale))
                    / float(np.linalg.norm(dev / scale)))


def _finite(value: Any, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).ravel()
    except (TypeError, ValueError) as exc:
        raise InputError(f"fit_percent: argument '{name}' is not numeric: {exc}") from None
    if arr.size == 0:
        raise InputError(f"fit_percent: argument '{name}' is empty")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise InputError(f"fit_percent: argument '{name}' has a non-finite value (NaN or inf) "
                         f"at index {bad}")
    return arr
