"""The simplified refined instrumental-variable (SRIVC) initialisation of the fit.

Young & Jakeman 1980: with the prefilter 1/A_hat(s) the model of Eq. 6 with a common
denominator is linear in (a, b); the instruments are the filtered noise-free auxiliary
output. Used by :mod:`scp.identify.tfest.fit` as a starting point for the output-error
minimisation, never as the estimate itself.
"""

from __future__ import annotations

import numpy as np

from scp.identify.tfest.simulate import Design, filter_output
from scp.identify.tfest.stable import den_from_theta
from scp.identify.tfest.varpro import Problem

__all__ = ["srivc"]


def srivc(design: Design, problem: Problem, p0: np.ndarray, tau: float,
           iterations: int = 5) -> np.ndarray | None:
    """Simplified refined instrumental variable (SRIVC, Young & Jakeman 1980), common denominator.

    With the prefilter 1/A_hat(s) the model A(s) y = sum_j B_j(s) u_j is linear in (a, b):
    y_f^(n) = -sum_{i<n} a_i y_f^(i) + sum_j sum_i b_ji u_jf^(i). Filtered inputs are exact (step
    superposition); the filtered measured output is simulated with first-order hold. The
    instruments replace y_f by the filtered noise-free auxiliary output B_hat/A_hat u, and each
    iteration updates (A_hat, B_hat). Starts from the denominator in ``p0`` with its optimal
    numerator; returns the denominator (normalised time), or None if the iteration breaks down.
    """
    n, nz, active = problem.n, problem.nz, problem.active
    sol = problem.solve(p0)
    a, b = sol["dens"][0], sol["coef"]
    for _ in range(iterations):
        resp = design.responses(a, n, tau)  # s^i/A_hat(s) on unit steps, i = 0..n
        reg_u = np.hstack([design.apply(j, resp)[:, : nz + 1] for j in active])
        yf = filter_output(design, a)  # s^i/A_hat(s) y, i = 0..n
        # filtered auxiliary output: s^i B_j / A_hat^2 u_j
        prod = np.polymul(a, a)
        resp2 = design.responses(prod, 2 * n, tau)
        xf = np.zeros((design.n_rows, n + 1))
        for k, j in enumerate(active):
            cols = design.apply(j, resp2)
            bk = b[k * (nz + 1):(k + 1) * (nz + 1)]
            for i in range(n + 1):
                xf[:, i] += cols[:, i: i + nz + 1] @ bk
        phi = np.hstack([-yf[:, :n], reg_u])
        zeta = np.hstack([-xf[:, :n], reg_u])
        scale = np.linalg.norm(phi, axis=0)
        scale[scale == 0] = 1.0
        try:
            sol_iv = np.linalg.solve((zeta / scale).T @ (phi / scale), (zeta / scale).T @ yf[:, n])
        except np.linalg.LinAlgError:
            return None
        sol_iv = sol_iv / scale
        if not np.all(np.isfinite(sol_iv)):
            return None
        a_next = den_from_theta(problem.theta(np.concatenate([[1.0], sol_iv[:n][::-1]])), n,
                                 problem.lo)
        b = sol_iv[n:]
        done = np.allclose(a_next, a, rtol=1e-7)
        a = a_next
        if done:
            break
    return a
