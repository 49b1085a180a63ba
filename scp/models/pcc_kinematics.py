"""Piecewise-constant-curvature kinematics: the arcs of the ``pcc`` kind chained base to tip.

A continuum arm of S segments chained base to tip (Webster & Jones, "Design and kinematic
modeling of constant curvature continuum robots: a review", IJRR 29(13), 2010). Segment s is
an arc of length L_s bent by the angle theta_s in the plane at angle phi_s; we write its
configuration as the *bend vector* u_s = theta_s (cos phi_s, sin phi_s), which is smooth through
the straight arm (no singular phi at theta = 0). Its homogeneous transform
T(u, L) = Rz(phi) [Ry(theta), arc] Rz(-phi) is, with s = theta^2 = |u|^2,

    f1(s) = (1 - cos theta) / theta^2,   f2(s) = sin theta / theta      (series near 0)
    W = [w]x,  w = (-u_y, u_x, 0)        (the rotation axis times theta)
    R(u)    = I + f2 W + f1 W^2                                   (Rodrigues)
    p(u, L) = L (f1 u_x, f1 u_y, f2)                              (the arc's chord)

and the tip in the tracker frame is

    x = R_b (p_1 + R_1 (p_2 + ... R_{S-1} (p_S + R_S d))) + t_b,

with an unknown base rotation R_b = R_init R(u_b) (two tilt parameters u_b: the twist about the
base axis is absorbed by the actuation maps, since R_z(a) T(u, L) R_z(-a) = T(R_z(a) u, L)),
base translation t_b and tip offset d (in the last segment's frame).

The configuration of each segment comes from its actuators (scp/models/pcc_actuation.py).
NumPy only.
"""

from __future__ import annotations

import numpy as np

#: below this bend angle (rad) f1, f2 and their derivatives come from their Taylor series
_SERIES_BELOW = 0.1


def arc_functions(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """f1, f2 and their derivatives with respect to s = theta^2, element-wise.

    f1 = (1 - cos t) / t^2, f2 = sin t / t; exact away from zero, series below 0.1 rad (where
    the exact forms cancel): f1 = 1/2 - s/24 + s^2/720 - s^3/40320, f2 = 1 - s/6 + s^2/120 -
    s^3/5040."""
    s = np.asarray(s, dtype=float)
    t = np.sqrt(s)
    small = t < _SERIES_BELOW
    ts = np.where(small, 1.0, t)          # a safe theta for the exact branch
    c, sn = np.cos(ts), np.sin(ts)
    f1 = np.where(small, 0.5 - s / 24 + s**2 / 720 - s**3 / 40320, (1 - c) / ts**2)
    f2 = np.where(small, 1 - s / 6 + s**2 / 120 - s**3 / 5040, sn / ts)
    d1 = np.where(small, -1 / 24 + s / 360 - s**2 / 13440,
                  (ts * sn - 2 * (1 - c)) / (2 * ts**4))
    d2 = np.where(small, -1 / 6 + s / 60 - s**2 / 1680, (ts * c - sn) / (2 * ts**3))
    return f1, f2, d1, d2


# the constant derivatives of W = [w]x with w = (-u_y, u_x, 0) with respect to u_x and u_y
def _skew(w: np.ndarray) -> np.ndarray:
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = np.zeros_like(x)
    return np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1),
                     np.stack([-y, x, o], -1)], -2)


_DW = np.stack([_skew(np.array([0.0, 1.0, 0.0])), _skew(np.array([-1.0, 0.0, 0.0]))])


def arc_transform(u: np.ndarray, L: np.ndarray, derivatives: bool = False):
    """R (N, 3, 3) and p (N, 3) of segments with bend vectors u (N, 2) and lengths L (N,);
    with ``derivatives`` also dR/du (N, 2, 3, 3), dp/du (N, 2, 3) and dp/dL (N, 3)."""
    ux, uy = u[:, 0], u[:, 1]
    s = ux * ux + uy * uy
    f1, f2, d1, d2 = arc_functions(s)
    w = np.stack([-uy, ux, np.zeros_like(ux)], -1)
    W = _skew(w)
    W2 = np.einsum("nij,njk->nik", W, W)
    eye = np.eye(3)
    R = eye + f2[:, None, None] * W + f1[:, None, None] * W2
    dpdL = np.stack([f1 * ux, f1 * uy, f2], -1)
    p = L[:, None] * dpdL
    if not derivatives:
        return R, p
    dR = np.empty((u.shape[0], 2, 3, 3))
    dp = np.empty((u.shape[0], 2, 3))
    for k in range(2):
        ds = 2 * u[:, k]                                   # d s / d u_k
        Wk = _DW[k]
        dR[:, k] = ((d2 * ds)[:, None, None] * W + f2[:, None, None] * Wk
                    + (d1 * ds)[:, None, None] * W2
                    + f1[:, None, None] * (Wk @ W + W @ Wk))
        df1 = d1 * ds
        dp[:, k, 0] = L * (df1 * ux + (f1 if k == 0 else 0.0))
        dp[:, k, 1] = L * (df1 * uy + (f1 if k == 1 else 0.0))
        dp[:, k, 2] = L * d2 * ds
    return R, p, dR, dp, dpdL


def chain(u: np.ndarray, L: np.ndarray, base_u: np.ndarray, base_R: np.ndarray,
          base_t: np.ndarray, tip: np.ndarray, derivatives: bool = False):
    """The tip x (N, 3) of S chained arcs (bend vectors u (N, S, 2), lengths L (N, S)).

    With ``derivatives`` also dx/du (N, S, 3, 2), dx/dL (N, S, 3), dx/d base_u (N, 3, 2) and
    dx/d tip (N, 3, 3) (dx/d base_t is the identity)."""
    N, S = L.shape
    Rb0, _, dRb0, _, _ = arc_transform(np.broadcast_to(base_u, (1, 2)).copy(), np.zeros(1),
                                       derivatives=True)
    Rb = base_R @ Rb0[0]
    parts = [arc_transform(u[:, s], L[:, s], derivatives) for s in range(S)]
    # v_s = p_s + R_s v_{s+1}, v_{S+1} = d: the tip seen from segment s's base frame
    v = [None] * (S + 1)
    v[S] = np.broadcast_to(tip, (N, 3))
    for s in range(S - 1, -1, -1):
        R, p = parts[s][0], parts[s][1]
        v[s] = p + np.einsum("nij,nj->ni", R, v[s + 1])
    x = np.einsum("ij,nj->ni", Rb, v[0]) + base_t
    if not derivatives:
        return x
    # Q_s = R_b R_1 ... R_{s-1}: the frame of segment s's base in the tracker frame
    Q = np.empty((S + 1, N, 3, 3))
    Q[0] = Rb
    for s in range(S):
        Q[s + 1] = np.einsum("nij,njk->nik", Q[s], parts[s][0])
    dxdu = np.empty((N, S, 3, 2))
    dxdL = np.empty((N, S, 3))
    for s in range(S):
        _, _, dR, dp, dpdL = parts[s]
        local = dp + np.einsum("nkij,nj->nki", dR, v[s + 1])          # (N, 2, 3)
        dxdu[:, s] = np.einsum("nij,nkj->nik", Q[s], local)
        dxdL[:, s] = np.einsum("nij,nj->ni", Q[s], dpdL)
    dbase = np.einsum("ij,kjl,nl->nik", base_R, dRb0[0], v[0])        # (N, 3, 2)
    return x, dxdu, dxdL, dbase, Q[S]
