"""The stable parametrisation of a denominator (normalised time), and its inverse.

A denominator of degree n = 1..3 is ``(s + a)``, a quadratic with poles
``-sigma +/- (sigma - lo) sqrt(v)`` (real for v >= 0, complex for v < 0), or their product,
with ``a, sigma`` in ``[lo, hi]`` and ``v <= 1``: every stable real polynomial of degree <= 3
whose poles decay no slower than ``lo`` is reachable and nothing unstable is, so the
output-error minimisation (:mod:`scp.identify.tfest.varpro`) needs only box bounds.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["den_from_theta", "theta_from_den"]


def _quad_from_theta(log_sigma: float, v: float, lo: float) -> tuple[float, float]:
    """(b1, b0) of s^2 + b1 s + b0 with poles -sigma +/- (sigma - lo) sqrt(v) (v >= 0, real)
    or -sigma +/- i (sigma - lo) sqrt(-v) (v < 0, complex), written through d = (sigma-lo)^2 v|v|
    so that it is smooth in v; every pole then decays at least as fast as ``lo``."""
    sigma = math.exp(log_sigma)
    d = (sigma - lo) ** 2 * v * abs(v)
    return 2.0 * sigma, sigma * sigma - d


def den_from_theta(theta: np.ndarray, n: int, lo: float) -> np.ndarray:
    """A monic stable denominator from its parameters (normalised time).

    n = 1: (s + e^t0); n = 2: the quadratic of :func:`_quad_from_theta` (t0 = log sigma,
    t1 = v); n = 3: (s + e^t0) times that quadratic (t1, t2). With t0, log sigma in
    [log lo, log hi] and v in [-hi/lo, 1] this covers every real polynomial of degree <= 3 whose
    roots have real parts in [-2 hi, -lo], and nothing unstable.
    """
    if n == 1:
        return np.array([1.0, math.exp(theta[0])])
    if n == 2:
        b1, b0 = _quad_from_theta(theta[0], theta[1], lo)
        return np.array([1.0, b1, b0])
    a = math.exp(theta[0])
    b1, b0 = _quad_from_theta(theta[1], theta[2], lo)
    return np.array([1.0, a + b1, a * b1 + b0, a * b0])


def theta_from_den(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Inverse of :func:`den_from_theta`; roots outside [-2 hi, -lo] (unstable ones reflected
    into the left half plane first) are moved onto the nearest admissible value."""
    a = np.asarray(a, float) / a[0]
    n = a.size - 1
    r = np.roots(a)
    mags = np.clip(np.abs(np.real(r)), lo * (1 + 1e-9), hi)  # decay rates, reflected
    r = -mags + 1j * np.imag(r)

    def quad(pair: np.ndarray) -> list[float]:
        if np.all(np.abs(np.imag(pair)) < 1e-12 * np.abs(pair)):
            m1, m2 = np.sort(-np.real(pair))
            sigma = 0.5 * (m1 + m2)
            v = (0.5 * (m2 - m1)) / max(sigma - lo, 1e-300)
        else:
            sigma = float(-np.real(pair[0]))
            v = -abs(float(np.imag(pair[0]))) / max(sigma - lo, 1e-300)
        return [math.log(sigma), float(np.clip(v, -hi / lo, 1.0))]

    if n == 1:
        return np.array([math.log(mags[0])])
    if n == 2:
        return np.array(quad(r))
    i = int(np.argmin(np.abs(np.imag(r))))
    return np.array([math.log(float(-np.real(r[i]))), *quad(np.delete(r, i))])
