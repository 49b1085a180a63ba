"""The paper's KKT procedure, followed literally (Sokolov et al. 2025, Section 2.4).

This is the readable reference the tests hold the production solver to. It is exact
but exponential in the number of actuators (3^n hypotheses), so it is for small n only.

For min ||K p + c - x*||^2 subject to p_min <= p <= p_max (Eq. 7-8), written as the QP
1/2 p'Qp + f'p with Q = 2 K'K (Eq. 10) and f = 2 K'(c - x*) (Eq. 11) (Eq. 9):

1. hypothesise the active bounds: each actuator is free, at p_min or at p_max (Eq. 12);
2. reduce the system to the free variables: Q_rr p_r = -(f_r + Q_ra p_a) (Eq. 13);
3. solve it by Gaussian elimination to upper-triangular form (Eq. 14) and back
   substitution (Eq. 15);
4. project the result onto the bounds (Eq. 16);
5. rebuild the full vector with the fixed bound pressures, and keep the hypothesis with
   the lowest cost.

Q is singular whenever there are more actuators than outputs (K is 3x6), so a reduced
system with more free variables than rank(K) has a singular Q_rr; Gaussian elimination
detects the zero pivot and that hypothesis is skipped. A minimiser with at most rank(K)
free variables always exists (a basic solution), so the optimal cost is still found.
"""

from __future__ import annotations

import itertools

import numpy as np

FREE, LOWER, UPPER = 0, 1, 2


def qp_matrices(K: np.ndarray, c: np.ndarray, target: np.ndarray,
                weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Q = 2 K'WK (Eq. 10) and f = 2 K'W(c - x*) (Eq. 11); W = diag(weights), default I."""
    w = np.ones(K.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    Q = 2.0 * K.T @ (w[:, None] * K)
    f = 2.0 * K.T @ (w * (c - target))
    return Q, f


def gaussian_elimination(A: np.ndarray, b: np.ndarray,
                         pivot_tol: float = 1e-12) -> np.ndarray | None:
    """Solve A x = b by Gaussian elimination with partial pivoting (Eq. 14) and back
    substitution (Eq. 15). Returns None when A is singular to ``pivot_tol`` (relative)."""
    n = A.shape[0]
    U = np.array(A, dtype=float)
    y = np.array(b, dtype=float)
    scale = max(np.abs(U).max(initial=0.0), 1e-300)
    for k in range(n):  # forward elimination to upper-triangular form (Eq. 14)
        piv = k + int(np.argmax(np.abs(U[k:, k])))
        if abs(U[piv, k]) <= pivot_tol * scale:
            return None
        if piv != k:
            U[[k, piv]] = U[[piv, k]]
            y[[k, piv]] = y[[piv, k]]
        for i in range(k + 1, n):
            factor = U[i, k] / U[k, k]
            U[i, k:] -= factor * U[k, k:]
            y[i] -= factor * y[k]
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):  # back substitution (Eq. 15)
        x[i] = (y[i] - U[i, i + 1:] @ x[i + 1:]) / U[i, i]
    return x


def solve_reference(K: np.ndarray, c: np.ndarray, target: np.ndarray, p_min: np.ndarray,
                    p_max: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Return a minimiser of ||W^(1/2)(K p + c - x*)||^2 over the box, by the paper's steps.

    Ties between hypotheses of equal cost are broken by the order of enumeration, so the
    answer is deterministic; it is *a* minimiser, not a particular one.
    """
    K = np.asarray(K, dtype=float)
    c = np.asarray(c, dtype=float)
    target = np.asarray(target, dtype=float)
    p_min = np.asarray(p_min, dtype=float)
    p_max = np.asarray(p_max, dtype=float)
    n = K.shape[1]
    w = np.ones(K.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    Q, f = qp_matrices(K, c, target, w)

    def cost(p: np.ndarray) -> float:
        r = K @ p + c - target
        return float(r @ (w * r))

    best_p = np.clip(np.zeros(n), p_min, p_max)
    best_cost = cost(best_p)
    # the reduced matrices depend only on which actuators are free, and so does a zero
    # pivot (pivoting looks at Q_rr alone): both are found once per free set
    reduced: dict[tuple[bool, ...], list | None] = {}
    for hypothesis in itertools.product((FREE, LOWER, UPPER), repeat=n):  # Eq. 12
        h = np.array(hypothesis)
        p = np.where(h == UPPER, p_max, p_min).astype(float)
        key = tuple(v == FREE for v in hypothesis)
        if key not in reduced:
            free = np.flatnonzero(h == FREE)
            fixed = np.flatnonzero(h != FREE)
            # the reduced system (Eq. 13): Q_rr, Q_ra; None once Q_rr is found singular
            reduced[key] = [free, fixed, Q[np.ix_(free, free)], Q[np.ix_(free, fixed)]]
        entry = reduced[key]
        if entry is None:
            continue
        free, fixed, Q_rr, Q_ra = entry
        if free.size:
            f_r = f[free] + Q_ra @ p[fixed]
            p_r = gaussian_elimination(Q_rr, -f_r)  # Eq. 14-15
            if p_r is None:
                reduced[key] = None
                continue
            p[free] = np.clip(p_r, p_min[free], p_max[free])  # projection (Eq. 16)
        value = cost(p)  # the rebuilt full vector
        if value < best_cost - 1e-15 * max(1.0, abs(best_cost)):
            best_cost, best_p = value, p
    return best_p
