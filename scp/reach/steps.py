"""The closed loop's numerical steps, as named functions of arrays (no rig, no state):
the box-constrained Gauss-Newton step (docs/reach.md, Eq. R3), Broyden's secant update of
the Jacobian correction (Eq. R2), the locally weighted refit of that correction (Eq. R1),
the output-space gain's secant update and refit (Eq. R4, R5), the model's Jacobian by
central differences, and the step on the corrected model that combines them.
scp/reach/loop.py runs them against the rig.

numpy at module level; scipy inside :func:`box_step` only."""

from __future__ import annotations

from typing import Any

import numpy as np


def box_step(J: np.ndarray, e: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             damping: float) -> np.ndarray:
    """The damped, box-constrained Gauss-Newton step (docs/reach.md, Eq. R3)

        dp = argmin ||J dp - e||^2 + (damping ||J||)^2 ||dp||^2  over  lo <= dp <= hi,

    by bounded-variable least squares (scipy ``lsq_linear``, ``bvls``: the active set free
    to change). A coordinate with ``lo == hi`` is frozen at its bound."""
    from scipy.optimize import lsq_linear

    n = J.shape[1]
    if np.all(hi - lo <= 1e-9):
        return np.clip(np.zeros(n), lo, hi)
    free = hi - lo > 1e-9
    lam = damping * max(float(np.linalg.norm(J)), 1e-12)
    A = np.vstack([J[:, free], lam * np.eye(int(free.sum()))])
    base = np.where(free, 0.0, lo)               # frozen coordinates sit at their bound
    b = np.concatenate([e - J @ base, np.zeros(int(free.sum()))])
    res = lsq_linear(A, b, bounds=(lo[free], hi[free]), method="bvls")
    dp = base.copy()
    dp[free] = np.clip(res.x, lo[free], hi[free])
    return dp


def broyden_update(D: np.ndarray, dp: np.ndarray, dx: np.ndarray,
                   df_model: np.ndarray) -> np.ndarray:
    """Broyden's rank-one secant update of the Jacobian correction D (docs/reach.md,
    Eq. R2): after a step ``dp`` that moved the tip by ``dx`` while the model predicted
    ``df_model`` = f(p + dp) - f(p),

        D <- D + (dx - df_model - D dp) dp^T / (dp^T dp),

    the least change of D for which J_f + D reproduces the measured step (Broyden 1965)."""
    return D + np.outer(dx - df_model - D @ dp, dp) / float(dp @ dp)


def gain_update(G: np.ndarray, df_model: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """The secant update of the output-space gain G (docs/reach.md, Eq. R4): after a step
    that moved the tip by ``dx`` while the model predicted ``df_model``,

        G <- G + (dx - G df) df^T / (df^T df),

    Broyden's least change of G for which G df reproduces the measured step. The corrected
    model maps the model's own predicted displacement through G: a model whose Jacobian
    has the arm's row space but the wrong gain and direction in the outputs (the affine
    model's, measured: within about 10 % of G J once G is fitted) is corrected in every
    input direction by the three-by-three G, where the input-space update (Eq. R2) learns
    only along the steps taken."""
    den = float(df_model @ df_model)
    if den <= 1e-12:
        return G
    return G + np.outer(dx - G @ df_model, df_model) / den


def gain_fit(P: np.ndarray, X: np.ndarray, F: np.ndarray, p_c: np.ndarray,
             x_c: np.ndarray, f_c: np.ndarray, G0: np.ndarray, bandwidth_kpa: float,
             mu: float) -> np.ndarray:
    """The output-space gain refitted from the measured equilibria near ``p_c`` (docs/
    reach.md, Eq. R5): the weighted least-squares fit of every measured displacement to the
    model's predicted one, shrunk towards the secant-updated gain ``G0`` (Eq. R4),

        G = argmin_G  sum_k w_k ||dx_k - G df_k||^2 + mu ||G - G0||_F^2
          = (mu G0 + sum_k w_k dx_k df_k^T) (mu I + sum_k w_k df_k df_k^T)^-1,

    dx_k = x_k - x_c (measured), df_k = f(p_k) - f(p_c) (the model's prediction, ``F`` and
    ``f_c``), w_k = exp(-||p_k - p_c||^2 / (2 h^2)), h = ``bandwidth_kpa``; ``mu`` (mm^2):
    a predicted displacement of ``sqrt(mu)`` mm counts as much as the prior. Three
    independent steps fix the nine numbers of G, whatever the number of inputs. Points
    within 1 kPa of ``p_c`` carry no slope and are left out."""
    P = np.asarray(P, dtype=float).reshape(-1, len(p_c))
    dX = np.asarray(X, dtype=float).reshape(len(P), -1) - x_c
    dF = np.asarray(F, dtype=float).reshape(len(P), -1) - f_c
    d2 = np.einsum("ij,ij->i", P - p_c, P - p_c)
    keep = d2 >= 1.0
    w = np.exp(-0.5 * d2[keep] / float(bandwidth_kpa) ** 2)[:, None]
    dX, dF = dX[keep], dF[keep]
    A = mu * np.eye(len(x_c)) + (dF * w).T @ dF
    B = mu * G0 + (dX * w).T @ dF
    return np.linalg.solve(A.T, B.T).T


def secant_jacobian(model: Any, p: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    h: float) -> np.ndarray:
    """dx/dp of the model as central differences of ``model.predict`` over +-h (kPa), kept
    inside the bounds (one-sided at a bound).

    A basis model's Jacobian is exactly zero below its identified threshold and jumps at
    it; the plant's threshold differs by tens of kPa, so the point Jacobian can call a muscle
    dead that is not. Differences over the width of that uncertainty bridge the kink; an
    affine model's Jacobian is returned exactly. Uses only ``predict`` (any model kind)."""
    if model.is_affine:
        return np.array(model.gain, dtype=float)
    n = len(p)
    up = np.minimum(p + h, hi)
    dn = np.maximum(p - h, lo)
    width = up - dn
    P = np.repeat(p[None], 2 * n, axis=0)
    idx = np.arange(n)
    P[idx, idx] = up
    P[n + idx, idx] = dn
    X = np.asarray(model.predict(P), dtype=float)
    J = (X[:n] - X[n:]).T / np.where(width > 0, width, 1.0)
    J[:, width <= 0] = 0.0
    return J


def model_step(model: Any, p_best: np.ndarray, x_best: np.ndarray, D: np.ndarray,
               x_star: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, lo: np.ndarray,
               hi: np.ndarray, h: float, damping: float, inner: int, linear: bool = False,
               gain: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """The Gauss-Newton step on the corrected model

        g(p) = x_best + G (f(p) - f(p_best)) + D (p - p_best)

    (``x_best`` measured at ``p_best``): the model's predicted displacement from the
    measured point, mapped by the learnt output-space gain G (``gain``, Eq. R4, R5; the
    identity when None) and tilted by the learnt Jacobian correction D. ``inner``
    Gauss-Newton iterations on g (model evaluations only, no rig time), each a
    :func:`box_step` (Eq. R3) with the Jacobian G :func:`secant_jacobian` + D, follow the
    model's curvature inside the box ``box_lo <= dp <= box_hi``. Returns the step and the
    error g predicts after it (with ``linear``, the error its linearisation at p_best
    predicts: the local fit's own model, which a wiggle of the model between the points
    cannot call blocked)."""
    G = np.eye(len(x_best)) if gain is None else gain
    f0 = np.asarray(model.predict(p_best), dtype=float)

    def g(dp: np.ndarray) -> np.ndarray:
        return x_best + G @ (np.asarray(model.predict(p_best + dp), dtype=float) - f0) + D @ dp

    dp = np.zeros_like(p_best)
    J0 = None
    for _ in range(max(int(inner), 1)):
        r = x_star - g(dp)
        Jk = G @ secant_jacobian(model, p_best + dp, lo, hi, h) + D
        J0 = Jk if J0 is None else J0
        ddp = box_step(Jk, r, box_lo - dp, box_hi - dp, damping)
        dp = np.clip(dp + ddp, box_lo, box_hi)
        if float(np.max(np.abs(ddp))) < 1e-2:
            break
    if linear:
        return dp, float(np.linalg.norm(x_star - x_best - J0 @ dp))
    return dp, float(np.linalg.norm(x_star - g(dp)))


def local_fit(P: np.ndarray, R: np.ndarray, p_c: np.ndarray, r_c: np.ndarray,
              bandwidth_kpa: float, mu: float) -> np.ndarray:
    """The Jacobian correction D refitted from the measured equilibria near ``p_c``: the
    locally weighted, ridge-regularised least-squares fit (docs/reach.md, Eq. R1)

        D = argmin_D  sum_k w_k ||dr_k - D dp_k||^2 + mu ||D||_F^2
          = (sum_k w_k dr_k dp_k^T) (mu I + sum_k w_k dp_k dp_k^T)^-1,

    dp_k = p_k - p_c, dr_k = r_k - r_c, r = x_measured - f(p) (the model's residual at a
    measured point), w_k = exp(-||dp_k||^2 / (2 h^2)) with h = ``bandwidth_kpa``. The
    corrected Jacobian at p_c is J = J_f(p_c) + D: a local linear regression of the
    measured map (Cleveland & Devlin 1988, locally weighted regression) on the model's
    residual, shrunk towards the model's own Jacobian in the directions the points do not
    span (mu, in kPa^2, is the prior's weight: one point ``sqrt(mu)`` kPa away counts as
    much). With one point this is Broyden's rank-one secant update from D = 0 (damped by
    mu); with many it honours all of them at once, weighted by how near they are.

    P: (N, n) measured set-points; R: (N, m) their residuals. Points within 1 kPa of p_c
    (the centre itself, a repeat) carry no slope and are left out."""
    n = len(p_c)
    dP = np.asarray(P, dtype=float).reshape(-1, n) - p_c
    dR = np.asarray(R, dtype=float).reshape(len(dP), len(r_c)) - r_c
    d2 = np.einsum("ij,ij->i", dP, dP)
    keep = d2 >= 1.0
    w = np.exp(-0.5 * d2[keep] / float(bandwidth_kpa) ** 2)
    dP, dR = dP[keep], dR[keep]
    A = mu * np.eye(n) + (dP * w[:, None]).T @ dP
    B = (dR * w[:, None]).T @ dP
    return np.linalg.solve(A, B.T).T
