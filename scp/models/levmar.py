"""Bounded Levenberg-Marquardt on the normal equations: the pcc kind's nonlinear fit.

Minimises 1/2 ||r(x)||^2 over lb <= x <= ub given r and its Jacobian J. Each iteration forms
A = J'J and g = J'r once (one BLAS product, O(m n^2)) and solves the damped system

    (D^-1 A D^-1 + lambda I) z = -D^-1 g,     step = D^-1 z

by Cholesky (O(n^3 / 3)); D holds the largest column norms of J seen so far (the scaling of
MINPACK's lmder and of scipy's ``x_scale="jac"``). A rejected step costs one residual
evaluation and one Cholesky, no new Jacobian. scipy's trust-region reflective method takes
an SVD of the m x n Jacobian every iteration instead: for the pcc kind with its
configuration-space correction (m ~ 3,400 rows, n ~ 355 parameters) that SVD was half of
``scp identify``'s time (docs/pcc.md measures both).

* Damping: lambda starts at 1e-3 and follows Nielsen's update on the gain ratio rho
  (Nielsen 1999; Madsen, Nielsen & Tingleff, "Methods for non-linear least squares
  problems", 2004, Sec. 3.2): lambda *= max(1/3, 1 - (2 rho - 1)^3) on success, doubling
  factors on failure; a step is taken when rho > 1e-4.
* Bounds: a variable at a bound whose gradient pushes outward is held; a step that would
  cross a bound holds the crossing variables at it and re-solves for the rest (an active
  set, at most a few passes).
* A variable whose column norm is negligible (below 1e-6 of the largest) is held for the
  step: it has no local effect on the residuals, and the scaled step would move it
  without limit (an exponentiated stiffness at its lower bound).
* Stops when the relative cost reduction falls below ``ftol``, the scaled step below
  ``xtol``, the scaled projected gradient below ``gtol``, the damping beyond 1e16 (no
  descent left at this precision), or after ``max_nfev`` residual evaluations.

NumPy only. The result carries ``x``, ``cost`` (1/2 ||r||^2), ``fun``, ``jac`` (at ``x``),
``nfev``, ``njev`` and ``status`` (0: evaluations used up; 1: gradient; 2: cost or step;
3: damping), like scipy's ``OptimizeResult``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: the damping beyond which no step of this precision lowers the cost
LAMBDA_MAX = 1e16
#: a column norm below this share of the largest holds its variable for the step
NEGLIGIBLE_COLUMN = 1e-6


@dataclass
class LMResult:
    x: np.ndarray
    cost: float
    fun: np.ndarray
    jac: np.ndarray
    nfev: int
    njev: int
    status: int


def _step(As: np.ndarray, gs: np.ndarray, lam: float, x: np.ndarray, d: np.ndarray,
          lb: np.ndarray, ub: np.ndarray, free: np.ndarray) -> np.ndarray:
    """x + the damped scaled step over ``free``; a variable the step would carry past a
    bound is held at it and the others re-solved (raises LinAlgError if not positive)."""
    held = np.zeros_like(x)              # displacement of the variables held at a bound
    free = free.copy()
    for _ in range(8):
        if not free.any():
            break
        M = As[np.ix_(free, free)]
        M[np.diag_indices_from(M)] += lam
        rhs = -(gs[free] + As[np.ix_(free, ~free)] @ (held[~free] * d[~free]))
        L = np.linalg.cholesky(M)
        z = np.linalg.solve(L.T, np.linalg.solve(L, rhs))
        p = held.copy()
        p[free] = z / d[free]
        xn = x + p
        over = free & ((xn < lb) | (xn > ub))
        if not over.any():
            return np.clip(xn, lb, ub)
        held[over] = np.clip(xn[over], lb[over], ub[over]) - x[over]
        free &= ~over
    return np.clip(x + held, lb, ub)


def levenberg_marquardt(fun: Callable[[np.ndarray], np.ndarray],
                        jac: Callable[[np.ndarray], np.ndarray], x0: np.ndarray,
                        lb: np.ndarray, ub: np.ndarray, *, max_nfev: int = 100,
                        ftol: float = 1e-8, xtol: float = 1e-8, gtol: float = 1e-8
                        ) -> LMResult:
    """min 1/2 ||fun(x)||^2 over lb <= x <= ub from x0 (clipped into the box); ``jac(x)``
    is the (m, n) Jacobian of ``fun`` (module docstring)."""
    lb = np.broadcast_to(np.asarray(lb, dtype=float), np.shape(x0))
    ub = np.broadcast_to(np.asarray(ub, dtype=float), np.shape(x0))
    x = np.clip(np.asarray(x0, dtype=float), lb, ub)
    r = np.asarray(fun(x), dtype=float)
    nfev, njev = 1, 0
    cost = 0.5 * float(r @ r)
    J = np.asarray(jac(x), dtype=float)
    njev += 1
    lam, nu, d, status = 1e-3, 2.0, None, 0
    while nfev < max_nfev:
        A = J.T @ J
        g = J.T @ r
        col = np.sqrt(np.maximum(np.diag(A), 0.0))
        d = col if d is None else np.maximum(d, col)
        d = np.where(d > 0, d, 1.0)
        free = ~(((x <= lb) & (g > 0)) | ((x >= ub) & (g < 0)))
        free &= col > NEGLIGIBLE_COLUMN * max(col.max(), 1e-300)
        gs = g / d
        if not free.any() or np.max(np.abs(gs[free])) < gtol:
            status = 1
            break
        As = A / np.outer(d, d)
        taken = False
        while nfev < max_nfev and lam < LAMBDA_MAX:
            try:
                xn = _step(As, gs, lam, x, d, lb, ub, free)
            except np.linalg.LinAlgError:
                lam, nu = lam * nu, nu * 2
                continue
            s = xn - x
            rn = np.asarray(fun(xn), dtype=float)
            nfev += 1
            cn = 0.5 * float(rn @ rn)
            predicted = -(g @ s + 0.5 * s @ (A @ s))
            rho = (cost - cn) / predicted if predicted > 0 and np.isfinite(cn) else -1.0
            if rho > 1e-4:
                taken = True
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                break
            lam, nu = lam * nu, nu * 2
        if not taken:
            status = 3 if lam >= LAMBDA_MAX else 0
            break
        reduction = cost - cn
        small = np.linalg.norm(s * d) <= xtol * (xtol + np.linalg.norm(x * d))
        x, r, cost = xn, rn, cn
        J = np.asarray(jac(x), dtype=float)
        njev += 1
        if reduction <= ftol * cost or small:
            status = 2
            break
    return LMResult(x, cost, r, J, nfev, njev, status)
