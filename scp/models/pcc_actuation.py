"""Actuation as springs in configuration space: each segment's configuration is the
equilibrium of its actuators' springs against its backbone (the ``pcc`` kind's actuation map).

A segment's configuration q = (u_x, u_y, L) is its bend vector and arc length (see
scp/models/pcc_core.py). Under constant curvature an actuator i routed at a fixed offset from
the backbone has a length that is linear in q (Webster & Jones 2010, Sec. 3.1.1: the
actuator-space to configuration-space map l_i = L - d_i (u . n_i)):

    l_i(q) = a_i . q,     a_i = (c_i, 1),  c_i = -d_i n_i  (fitted 2-vector)

A muscle or tendon acts as a spring of stiffness k_i(p_i) > 0 toward a rest length
ell_i(p_i) set by its input (a muscle's free contraction grows with pressure; a motor winds a
tendon in or out), in parallel with the backbone (stiffness K = diag(1, 1, k_a), the gauge,
toward the straight rest configuration q0 = (b_x, b_y, L0)) and a load that the distal segments'
inputs change (tendons routed through, the distal weight: linear in their drives, C_s g_d).
The quasi-static configuration minimises the potential energy

    E(q) = 1/2 (q - q0)' K (q - q0) + sum_i 1/2 k_i (a_i . q - ell_i)^2 - q' C_s g_d

so it solves the 3 x 3 linear system

    M q = K q0 + sum_i k_i ell_i a_i + C_s g_d,     M = K + sum_i k_i a_i a_i'.

Stiffness and rest length are small monotone functions of the input's drive g_i (a hinge over
a fitted threshold for a one-sided input, the signed command for a signed one):
k_i = exp(s0_i + s1_i psi + s2_i psi^2), psi = g (one-sided) or g^2 (signed): positive, and
free to fall as well as rise with the drive (a muscle stiffens at first, then softens as it
contracts); ell_i = l0_i + m1_i g_i + m2_i g_i^2 + m3_i g_i^3. Nothing here is any
particular actuator's force map: the functions are fitted, per actuator. Derivatives by
implicit differentiation, dq = M^-1 (db - dM q).

Optionally each segment's equilibrium gets an additive configuration-space correction that
is linear in its parameters,

    q_s = q_s^spring(g) + W_s phi_s(g),

phi_s the monomials of degree 1..D (``SpringStructure.correction``) of the segment's own
drives and those of degree 1..min(D, 2) of its own and distal drives that hold a distal drive
(the distal load's dependence on the distal drives beyond linear, and on the segment's own
pose), then K hinges (g_i - k)_+ of each own drive at K knots spread evenly over the drive's
range (``SpringStructure.correction_knots``: a piecewise-linear law of each actuator beside
the spring's smooth one), smoothed as the drive's own hinge is; W_s (3 x F_s) is fitted under a
weak Gaussian prior (:func:`prior`). NumPy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations_with_replacement

import numpy as np

from scp.models.pcc_kinematics import chain

#: the stiffness laws a model file may name (SpringStructure.stiffness)
STIFFNESS_LAWS = ("exp", "sum")
#: the largest log-stiffness (the "sum" law's bound on each of its terms)
LOG_STIFFNESS_MAX = float(np.log(1e6))

#: the hinge's smoothing width as a share of the input's range
HINGE_WIDTH = 0.02

#: the largest degree, and knots a drive, of the configuration-space correction
CORRECTION_MAX = 4
KNOTS_MAX = 30
#: the correction's prior scales: its bend rows in rad a unit of feature, its length row as a
#: share of a segment's length
CORRECTION_BEND_SCALE = 0.3
CORRECTION_LENGTH_SHARE = 0.1

#: parameters per actuator: c (2), s0, s1, l0, m1, m2
_PER_ACTUATOR = ("cx", "cy", "s0", "s1", "l0", "m1", "m2", "m3", "s2")


@dataclass(frozen=True)
class SpringStructure:
    """Segments (input indices, base first), per-input drive ranges and kinds, coupling."""

    segments: tuple[tuple[int, ...], ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    one_sided: tuple[bool, ...]
    coupling: bool = True
    slack_width: float = 0.0   # > 0: tension-only actuators, smoothed over this length
    #: how an actuator's stiffness depends on its drive: "exp", exp(s0 + s1 psi + s2 psi^2)
    #: (positive, any shape: a muscle's stiffness can fall as it contracts further); "sum",
    #: exp(s0) + exp(s1) psi + exp(s2) psi^2 (rising only; model files before the "exp" law)
    stiffness: str = "sum"
    #: the configuration-space correction W_s phi_s(g) (module doc): its monomials' degree
    #: and its hinges' knots a drive (both 0: none)
    correction: int = 0
    correction_knots: int = 0

    @property
    def n_inputs(self) -> int:
        return len(self.lo)

    @property
    def n_segments(self) -> int:
        return len(self.segments)

    def distal(self, s: int) -> tuple[int, ...]:
        return tuple(j for t in self.segments[s + 1:] for j in t) if self.coupling else ()

    def correction_terms(self, s: int) -> tuple[tuple[int, ...], ...]:
        """The monomials of segment s's correction features, each the input indices it
        multiplies (repeated for a power): its own drives' of degree 1..D, then those of
        degree 1..min(D, 2) of its own and distal drives that hold a distal drive."""
        own, dist = self.segments[s], self.distal(s)
        terms = [t for k in range(1, self.correction + 1)
                 for t in combinations_with_replacement(own, k)]
        terms += [t for k in range(1, min(self.correction, 2) + 1)
                  for t in combinations_with_replacement(own + dist, k)
                  if any(j in dist for j in t)]
        return tuple(terms)

    def correction_hinges(self, s: int) -> tuple[tuple[int, float, float], ...]:
        """(input, knot, smoothing width) of segment s's hinge features, in drive units: K
        knots spread evenly over each own drive's range ([0, 1] one-sided, [-1, 1] signed)."""
        K = self.correction_knots
        out = []
        for j in self.segments[s]:
            low = 0.0 if self.one_sided[j] else -1.0
            out += [(j, low + (1.0 - low) * i / (K + 1), HINGE_WIDTH * (1.0 - low))
                    for i in range(1, K + 1)]
        return tuple(out)

    def n_correction_features(self, s: int) -> int:
        if not (self.correction or self.correction_knots):
            return 0
        return len(self.correction_terms(s)) + len(self.correction_hinges(s))

    def drives(self, U: np.ndarray, tau: np.ndarray):
        """g (N, n), dg/dU (N, n) and dg/dtau (N, n) (zero for signed inputs)."""
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        one = np.asarray(self.one_sided)
        r = np.where(hi > lo, hi - lo, 1.0)
        w = HINGE_WIDTH * r
        z = (U - tau) / w
        hinge = w * np.logaddexp(0.0, z) / r
        slope = 1.0 / (1.0 + np.exp(-np.clip(z, -700, 700))) / r
        mid, half = (lo + hi) / 2, r / 2
        g = np.where(one, hinge, (U - mid) / half)
        dg = np.where(one, slope, 1.0 / half)
        dtau = np.where(one, -slope, 0.0)
        return g, np.broadcast_to(dg, g.shape), np.broadcast_to(dtau, g.shape)


@dataclass(frozen=True)
class SpringLayout:
    structure: SpringStructure

    @property
    def sizes(self) -> dict[str, int]:
        st = self.structure
        out = {"tau": st.n_inputs}
        for s, own in enumerate(st.segments):
            out[f"act{s}"] = len(_PER_ACTUATOR) * len(own)
            out[f"bb{s}"] = 4                      # log k_a, b_x, b_y, L0
            out[f"C{s}"] = 3 * len(st.distal(s))
        out.update({"base_u": 2, "base_t": 3, "tip": 3})
        for s in range(st.n_segments):            # last: a file without them keeps its layout
            out[f"W{s}"] = 3 * st.n_correction_features(s)
        return out

    @property
    def slices(self) -> dict[str, slice]:
        out, i = {}, 0
        for key, n in self.sizes.items():
            out[key] = slice(i, i + n)
            i += n
        return out

    @property
    def size(self) -> int:
        return sum(self.sizes.values())

    @property
    def spring_size(self) -> int:
        """The parameters before the correction's (which are last)."""
        return self.slices["W0"].start

    def unpack(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        st = self.structure
        sl = self.slices
        out = {k: theta[sl[k]] for k in ("tau", "base_u", "base_t", "tip")}
        for s, own in enumerate(st.segments):
            out[f"act{s}"] = theta[sl[f"act{s}"]].reshape(len(own), len(_PER_ACTUATOR))
            out[f"bb{s}"] = theta[sl[f"bb{s}"]]
            out[f"C{s}"] = theta[sl[f"C{s}"]].reshape(3, len(st.distal(s)))
            out[f"W{s}"] = theta[sl[f"W{s}"]].reshape(3, -1)
        return out


def _segment(st: SpringStructure, s: int, prm: dict, g: np.ndarray, one: np.ndarray,
             derivatives: bool):
    """q (N, 3) of segment s; with derivatives, dq/d(its parameters) (N, 3, P_s) in the
    order act, bb, C, and dq/dg (N, 3, n)."""
    own = st.segments[s]
    A = prm[f"act{s}"]
    lka, bx, by, L0 = prm[f"bb{s}"]
    C = prm[f"C{s}"]
    dist = st.distal(s)
    N = g.shape[0]
    gi = g[:, list(own)]                                   # (N, a)
    signed = ~one[list(own)]
    psi = np.where(signed, gi * gi, gi)
    dpsi = np.where(signed, 2 * gi, 1.0)
    if st.stiffness == "exp":
        z = A[:, 2] + A[:, 3] * psi + A[:, 8] * psi * psi          # (N, a)
        # capped smoothly at LOG_STIFFNESS_MAX (as the "sum" law's bounds cap it), so no
        # trial step of the fit makes the system singular
        k = np.exp(LOG_STIFFNESS_MAX - np.logaddexp(0.0, LOG_STIFFNESS_MAX - z))
        kz = k / (1.0 + np.exp(np.minimum(z - LOG_STIFFNESS_MAX, 700.0)))   # dk/dz
        dk_ds = (kz, kz * psi, kz * psi * psi)             # dk/d(s0, s1, s2)
        dk_dpsi = kz * (A[:, 3] + 2 * A[:, 8] * psi)
    else:
        e0, e1, e2 = np.exp(A[:, 2]), np.exp(A[:, 3]), np.exp(A[:, 8])
        k = e0 + e1 * psi + e2 * psi * psi
        dk_ds = (e0 + 0 * psi, e1 * psi, e2 * psi * psi)
        dk_dpsi = e1 + 2 * e2 * psi
    ell = A[:, 4] + A[:, 5] * gi + A[:, 6] * gi**2 + A[:, 7] * gi**3  # (N, a)
    avec = np.concatenate([A[:, :2], np.ones((len(own), 1))], axis=1)   # (a, 3)
    ka = np.exp(lka)
    Kd = np.array([1.0, 1.0, ka])
    q0 = np.array([bx, by, L0])
    force = Kd * q0 + (np.einsum("nd,id->ni", g[:, list(dist)], C) if dist else 0.0)
    q = _equilibrium(Kd, force, k, ell, avec, st.slack_width)
    if not derivatives:
        return q
    # at the minimum: grad E = K (q - q0) + sum k_i T(e_i) a_i - C g = 0, e_i = a_i.q - ell_i,
    # T the smooth tension-only law; d q = -H^-1 d(grad E), H = K + sum k_i T'(e_i) a_i a_i'
    e = _lengths(q, avec) - ell
    T, dT = _tension(e, st.slack_width)
    Hinv = _inv3(_spd(Kd, k * dT, _outer_rows(avec)))
    cols = []                                              # -d(grad E)/d(param) (N, 3)
    for i in range(len(own)):
        ai = avec[i]
        for c in range(2):                                 # c_i: a_i[c] varies
            ec = np.zeros(3)
            ec[c] = 1.0
            cols.append(-k[:, i, None] * (dT[:, i, None] * q[:, c, None] * ai
                                          + T[:, i, None] * ec))
        cols.append(-(dk_ds[0][:, i] * T[:, i])[:, None] * ai)          # s0
        cols.append(-(dk_ds[1][:, i] * T[:, i])[:, None] * ai)          # s1
        kd = (k[:, i] * dT[:, i])[:, None] * ai
        cols.append(kd)                                                 # l0
        cols.append(kd * gi[:, i, None])                                # m1
        cols.append(kd * gi[:, i, None] ** 2)                           # m2
        cols.append(kd * gi[:, i, None] ** 3)                           # m3
        cols.append(-(dk_ds[2][:, i] * T[:, i])[:, None] * ai)          # s2
    ez = np.zeros((N, 3))
    ez[:, 2] = -ka * (q[:, 2] - L0)
    cols.append(ez)                                                     # log k_a
    for c, kdiag in enumerate(Kd):                                      # b_x, b_y, L0
        v = np.zeros((N, 3))
        v[:, c] = kdiag
        cols.append(v)
    for row in range(3):                                                # C
        for j in dist:
            v = np.zeros((N, 3))
            v[:, row] = g[:, j]
            cols.append(v)
    V = np.stack(cols, axis=-1)                                         # (N, 3, P_s)
    dq = Hinv @ V
    # d q / d g_j: through k_i, ell_i of its own actuator, and the coupling column
    Vg = np.zeros((N, 3, g.shape[1]))
    dk = dk_dpsi * dpsi
    dell = A[:, 5] + 2 * A[:, 6] * gi + 3 * A[:, 7] * gi**2
    for i, j in enumerate(own):
        Vg[:, :, j] = (-dk[:, i] * T[:, i] + k[:, i] * dT[:, i] * dell[:, i])[:, None] * avec[i]
    for jj, j in enumerate(dist):
        Vg[:, :, j] += C[:, jj]
    dqdg = Hinv @ Vg
    return q, dq, dqdg


def _features(st: SpringStructure, s: int, g: np.ndarray, derivatives: bool):
    """phi (N, F) of segment s's correction features of the drives g (N, n): its monomials,
    then its hinges; with derivatives also dphi/dg (N, F, n)."""
    terms, hinges = st.correction_terms(s), st.correction_hinges(s)
    N, n = g.shape
    F = len(terms) + len(hinges)
    phi = np.ones((N, F))
    for f, t in enumerate(terms):
        for j in t:
            phi[:, f] *= g[:, j]
    for f, (j, knot, w) in enumerate(hinges, len(terms)):
        phi[:, f] = w * np.logaddexp(0.0, (g[:, j] - knot) / w)
    if not derivatives:
        return phi
    dphi = np.zeros((N, F, n))
    for f, t in enumerate(terms):
        for pos, j in enumerate(t):
            d = np.ones(N)
            for other in t[:pos] + t[pos + 1:]:
                d = d * g[:, other]
            dphi[:, f, j] += d
    for f, (j, knot, w) in enumerate(hinges, len(terms)):
        dphi[:, f, j] = 1.0 / (1.0 + np.exp(-np.clip((g[:, j] - knot) / w, -700, 700)))
    return phi, dphi


def _tension(e: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Actuator tension per unit stiffness for elongation e and its slope: e itself for a
    linear spring (width 0), else width softplus(e / width), a spring that cannot push
    (slack when shorter than its rest length), smooth over ``width``."""
    if width <= 0:
        return e, np.ones_like(e)
    z = e / width
    return width * np.logaddexp(0.0, z), 1.0 / (1.0 + np.exp(-np.clip(z, -700, 700)))


# The small contractions below are einsum, not BLAS: a BLAS product may round a row
# differently with the batch's size, and a point's prediction must not depend on its batch.
def _lengths(q: np.ndarray, avec: np.ndarray) -> np.ndarray:
    """a_i . q for every point and actuator: (N, a)."""
    return np.einsum("ni,ai->na", q, avec)


def _along(w: np.ndarray, avec: np.ndarray) -> np.ndarray:
    """sum_i w_i a_i for every point: (N, 3)."""
    return np.einsum("na,ai->ni", w, avec)


def _outer_rows(avec: np.ndarray) -> np.ndarray:
    """(a, 9): row i is a_i a_i' flattened, so sum_i w_i a_i a_i' is one matrix product."""
    return (avec[:, :, None] * avec[:, None, :]).reshape(len(avec), 9)


def _spd(Kd: np.ndarray, w: np.ndarray, outer: np.ndarray) -> np.ndarray:
    """diag(Kd) + sum_i w_i a_i a_i' for every row of w (N, a): (N, 3, 3)."""
    M = np.einsum("na,ak->nk", w, outer).reshape(-1, 3, 3)
    M[:, [0, 1, 2], [0, 1, 2]] += Kd
    return M


def _inv3(M: np.ndarray) -> np.ndarray:
    """The inverses of symmetric 3 x 3 matrices (N, 3, 3) by their adjugates: one vectorised
    pass instead of a LAPACK call per matrix (the fit solves millions of them)."""
    a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
    d, e, f = M[:, 1, 1], M[:, 1, 2], M[:, 2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * A + b * B + c * C
    adj = np.stack([A, B, C, B, D, E, C, E, F], axis=-1).reshape(-1, 3, 3)
    return adj / det[:, None, None]


def _solve3(M: np.ndarray, r: np.ndarray) -> np.ndarray:
    """M^-1 r for symmetric 3 x 3 matrices M (N, 3, 3) and right-hand sides r (N, 3)."""
    return np.einsum("nij,nj->ni", _inv3(M), r)


def _equilibrium(Kd, force, k, ell, avec, width, iterations: int = 12) -> np.ndarray:
    """argmin_q 1/2 q'Kq - force'q + sum_i k_i P(a_i.q - ell_i) (P' = tension): the linear
    springs' solution, then Newton steps (the energy is convex and smooth), at most
    ``iterations``. A point stops moving once its step is below 1e-13 of its configuration
    and the loop ends when every point has: each point's iterates are its own, so its value
    does not depend on the batch it is in."""
    if k.shape[0] == 0:
        return np.zeros((0, 3))
    outer = _outer_rows(avec)
    q = _solve3(_spd(Kd, k, outer), force + _along(k * ell, avec))
    if width <= 0:
        return q
    moving = np.ones((k.shape[0], 1))
    for _ in range(iterations):
        T, dT = _tension(_lengths(q, avec) - ell, width)
        grad = Kd * q - force + _along(k * T, avec)
        step = _solve3(_spd(Kd, k * dT, outer), grad)
        q = q - moving * step
        moving *= np.max(np.abs(step), 1, keepdims=True) > 1e-13 * np.max(np.abs(q), 1,
                                                                         keepdims=True)
        if not moving.any():
            break
    return q


def configurations(layout: SpringLayout, theta: np.ndarray, U: np.ndarray,
                   derivatives: bool = False):
    """q (N, S, 3); with derivatives also dq/dtheta (N, S, 3, P0) over the parameters before
    the correction's (the layout's first P0 = ``layout.spring_size``), dq/dU (N, S, 3, n) and
    each segment's correction features phi_s (N, F_s) (dq_s/dW_s: phi_s on each row)."""
    st = layout.structure
    prm = layout.unpack(theta)
    g, dg, dtau = st.drives(U, prm["tau"])
    one = np.asarray(st.one_sided)
    N, S = U.shape[0], st.n_segments
    q = np.empty((N, S, 3))
    if not derivatives:
        for s in range(S):
            q[:, s] = _segment(st, s, prm, g, one, False)
            if st.n_correction_features(s):
                q[:, s] += np.einsum("nf,rf->nr", _features(st, s, g, False), prm[f"W{s}"])
        return q
    sl = layout.slices
    dq = np.zeros((N, S, 3, layout.spring_size))
    dqdU = np.zeros((N, S, 3, st.n_inputs))
    phis = []
    for s in range(S):
        q[:, s], dps, dqdg = _segment(st, s, prm, g, one, True)
        start = sl[f"act{s}"].start
        dq[:, s, :, start:start + dps.shape[2]] = dps
        phi = np.zeros((N, 0))
        if st.n_correction_features(s):     # q += W phi(g), so dq/dg += W dphi/dg
            W = prm[f"W{s}"]
            phi, dphi = _features(st, s, g, True)
            q[:, s] += np.einsum("nf,rf->nr", phi, W)
            dqdg = dqdg + np.einsum("rf,nfj->nrj", W, dphi)
        phis.append(phi)
        dq[:, s, :, sl["tau"]] = dqdg * dtau[:, None, :]
        dqdU[:, s] = dqdg * dg[:, None, :]
    return q, dq, dqdU, phis


def predict(layout: SpringLayout, theta: np.ndarray, U: np.ndarray, base_R: np.ndarray
            ) -> np.ndarray:
    prm = layout.unpack(theta)
    q = configurations(layout, theta, U)
    return chain(q[:, :, :2], q[:, :, 2], prm["base_u"], base_R, prm["base_t"], prm["tip"])


def _dxdq(layout, theta, U, base_R):
    prm = layout.unpack(theta)
    q, dq, dqdU, phis = configurations(layout, theta, U, derivatives=True)
    x, dxdu, dxdL, dbase, Qtip = chain(q[:, :, :2], q[:, :, 2], prm["base_u"], base_R,
                                       prm["base_t"], prm["tip"], True)
    dxdq = np.concatenate([dxdu, dxdL[..., None]], axis=-1)            # (N, S, 3, 3)
    return x, dxdq, dq, dqdU, dbase, Qtip, phis


def _sum_segments(dxdq: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """sum_s dx/dq_s dq_s/d(.) (N, 3, P) by the chain rule, a batched product per segment."""
    out = dxdq[:, 0] @ dq[:, 0]
    for s in range(1, dxdq.shape[1]):
        out += dxdq[:, s] @ dq[:, s]
    return out


def input_jacobian(layout: SpringLayout, theta: np.ndarray, U: np.ndarray,
                   base_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, dxdq, _, dqdU, _, _, _ = _dxdq(layout, theta, U, base_R)
    return x, _sum_segments(dxdq, dqdU)


def parameter_jacobian(layout: SpringLayout, theta: np.ndarray, U: np.ndarray,
                       base_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sl = layout.slices
    x, dxdq, dq, _, dbase, Qtip, phis = _dxdq(layout, theta, U, base_R)
    J = np.empty((U.shape[0], 3, layout.size))
    J[:, :, :layout.spring_size] = _sum_segments(dxdq, dq)
    for s, phi in enumerate(phis):          # dx/dW_s[r, f] = dx/dq_s[:, r] phi_f
        J[:, :, sl[f"W{s}"]] = np.einsum("nir,nf->nirf", dxdq[:, s], phi).reshape(
            U.shape[0], 3, -1)
    J[:, :, sl["base_u"]] = dbase
    J[:, :, sl["base_t"]] = np.eye(3)
    J[:, :, sl["tip"]] = Qtip
    return x, J


def initial_theta(layout: SpringLayout, rest: np.ndarray, length: float, base_R: np.ndarray,
                  turn: float = 0.0) -> np.ndarray:
    """Actuators spread evenly round each segment at a radius of length/30, a little
    stiffness vented and more driven, shortening by up to a tenth of the segment; the straight
    arm's tip at the rest point."""
    st = layout.structure
    sl = layout.slices
    theta = np.zeros(layout.size)
    lo, hi = np.asarray(st.lo), np.asarray(st.hi)
    one = np.asarray(st.one_sided)
    theta[sl["tau"]] = np.where(one, lo + 0.05 * (hi - lo), 0.0)
    Ls = length / st.n_segments
    d = length / 30.0
    for s, own in enumerate(st.segments):
        A = np.zeros((len(own), len(_PER_ACTUATOR)))
        ang = turn + 2 * np.pi * np.arange(len(own)) / len(own) + 0.7 * s
        A[:, 0], A[:, 1] = -d * np.cos(ang), -d * np.sin(ang)
        if st.stiffness == "exp":     # the same stiffness at every drive, to start
            A[:, 2] = np.log(2.05 / d**2)
        else:
            A[:, 2] = np.log(0.05 / d**2)
            A[:, 3] = np.log(2.0 / d**2)
            A[:, 8] = np.log(0.5 / d**2)
        A[:, 4] = Ls
        A[:, 5] = np.where(one[list(own)], -0.1 * Ls, -0.05 * Ls)
        theta[sl[f"act{s}"]] = A.reshape(-1)
        theta[sl[f"bb{s}"]] = [np.log(1.0 / d**2), 0.0, 0.0, Ls]
    theta[sl["base_t"]] = rest - base_R @ np.array([0.0, 0.0, length])
    return theta


def bounds(layout: SpringLayout, length: float) -> tuple[np.ndarray, np.ndarray]:
    st = layout.structure
    sl = layout.slices
    lb = np.full(layout.size, -np.inf)
    ub = np.full(layout.size, np.inf)
    lo, hi = np.asarray(st.lo), np.asarray(st.hi)
    r = hi - lo
    one = np.asarray(st.one_sided)
    lb[sl["tau"]] = np.where(one, lo - 0.1 * r, -1.0)
    ub[sl["tau"]] = np.where(one, lo + 0.6 * r, 1.0)
    for s, own in enumerate(st.segments):
        a = len(_PER_ACTUATOR)
        i0 = sl[f"act{s}"].start
        for i in range(len(own)):
            for col in (2, 3, 8):
                lb[i0 + a * i + col] = np.log(1e-9)
                ub[i0 + a * i + col] = np.log(1e6)
            if st.stiffness == "exp":      # s1, s2: log-stiffness slopes over the drive
                for col in (3, 8):
                    lb[i0 + a * i + col], ub[i0 + a * i + col] = -30.0, 30.0
        b0 = sl[f"bb{s}"].start
        lb[b0], ub[b0] = np.log(1e-9), np.log(1e6)
        lb[b0 + 3], ub[b0 + 3] = 0.02 * length, 5.0 * length
    lb[sl["base_u"]] = -np.pi / 2
    ub[sl["base_u"]] = np.pi / 2
    return lb, ub


def prior(layout: SpringLayout, length: float, weight: float):
    """(index, centre, scale / weight) of the weak prior residuals."""
    st = layout.structure
    sl = layout.slices
    idx, centre, scale = [], [], []
    a = len(_PER_ACTUATOR)
    for s, own in enumerate(st.segments):
        i0 = sl[f"act{s}"].start
        for i in range(len(own)):
            for col, sc in ((0, length / 10), (1, length / 10), (5, length / 4), (6, length / 4),
                            (7, length / 4)):
                idx.append(i0 + a * i + col)
                centre.append(0.0)
                scale.append(sc)
        for j in range(sl[f"C{s}"].start, sl[f"C{s}"].stop):
            idx.append(j)
            centre.append(0.0)
            scale.append(1.0)
    for s in range(st.n_segments):          # the correction W_s, rows (u_x, u_y, L)
        w = sl[f"W{s}"]
        F = (w.stop - w.start) // 3
        for j in range(w.start, w.stop):
            idx.append(j)
            centre.append(0.0)
            scale.append(CORRECTION_BEND_SCALE if j < w.start + 2 * F else
                         CORRECTION_LENGTH_SHARE * length / st.n_segments)
    for key, sc in (("tip", 0.3 * length), ("base_u", 0.5)):
        for j in range(sl[key].start, sl[key].stop):
            idx.append(j)
            centre.append(0.0)
            scale.append(sc)
    return np.array(idx, dtype=int), np.array(centre), np.array(scale) / weight
