"""The simulated manipulator's numerical core: kinematics, muscle forces, quasi-static equilibrium.

Pure functions on numpy arrays, vectorised over a batch of configurations; no files, no
clock, no noise (those live in :mod:`scp.rig.sim`).

Model (docs/simulator.md):

* Piecewise constant curvature kinematics (Webster & Jones 2010). A segment's configuration
  is ``q = (l, ux, uy)``: the backbone arc length ``l`` (mm) and the curvature vector
  ``u = kappa (cos phi, sin phi)`` (1/mm). Its tip transform is ``Rz(phi) Ry(kappa l)
  Rz(-phi)`` with the arc translation ``((1-cos kl)/k cos phi, (1-cos kl)/k sin phi,
  sin(kl)/k)``, written here through the even functions ``sin(t)/t`` and ``(1-cos t)/t^2``
  of the bend angle ``t = kappa l`` so that it is smooth through ``kappa = 0`` (series used
  for small ``t``). A muscle at radius ``d`` and angle ``theta_i`` has length
  ``l_i = l (1 - d kappa cos(theta_i - phi))``; the inverse map (:func:`pcc_from_lengths`)
  is docs/simulator.md's ``phi = atan2(-Ss, -Sc)``, ``kappa = 2 sqrt(Sc^2+Ss^2) / (3 l d)``.
  Segments chain by matrix product; segment 2's muscles mount on segment 1's tip plate.
* Muscle force: the measured DMSP-10 force map of Martens & Boblan (2017, Actuators 6(4):33),
  force (N) against contraction at five pressures, interpolated (see :class:`ForceMap`).
  No force below the threshold pressure (about 55 kPa); a muscle shorter than its free
  contraction is slack and pulls nothing; a muscle cannot push.
* Quasi-static pose: the minimum of the total potential energy over the six generalised
  coordinates of the two segments,
  ``U = sum_seg [ 1/2 k_a (l - L0)^2 + 1/2 EI L0 |u|^2 + sum_i V_i(l_i) ] - sum_plates m g.x``
  with ``dV_i/dl_i = F_i`` (a tension does work when the muscle shortens). Its stationarity
  is the balance of muscle forces against backbone axial and bending stiffness and gravity
  on the distal masses. Solved by a batched Newton iteration with the analytic Hessian of
  the elastic and muscle terms and the gravity gradient by central differences (gravity's
  small Hessian is left out, so the iteration converges linearly at a rate of order
  ``m g L / (EI / L)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# ---------------------------------------------------------------- DMSP-10 force map
#: Martens & Boblan 2017 (Actuators 6(4):33), DMSP-10: force (N) at contraction
#: 0 / 6.4 / 12.4 / 18.4 / 20.8 % for the pressures below (docs/simulator.md).
DMSP10_PRESSURES_KPA = (260.0, 360.0, 441.0, 529.0, 650.0)
DMSP10_CONTRACTION_PCT = (0.0, 6.4, 12.4, 18.4, 20.8)
DMSP10_FORCE_N = (
    (196.0, 0.0, 0.0, 0.0, 0.0),
    (284.0, 71.0, 0.0, 0.0, 0.0),
    (359.0, 132.0, 46.0, 0.0, 0.0),
    (434.0, 194.0, 92.0, 0.0, 0.0),
    (542.0, 283.0, 159.0, 46.0, 0.0),
)
#: free contraction (force reaches zero), %, at the same pressures (same source: about 5 % at
#: 260 kPa, 10 % at 360, 16 % at 441, 18 % at 530; 20.8 % at 650 where the table ends)
DMSP10_FREE_CONTRACTION_PCT = (5.0, 10.0, 16.0, 18.0, 20.8)
#: no force below this pressure (about 50-65 kPa in the source)
DMSP10_THRESHOLD_KPA = 55.0


@dataclass(frozen=True)
class ForceMap:
    """Muscle tension F(p, c) >= 0 (N) for pressure p (kPa) and contraction c (fraction).

    Each measured pressure row is a piecewise-linear curve through the table's points up to
    its free contraction ``c_free(p)`` (force 0 there and beyond: slack). Rows are blended
    linearly in pressure on the normalised contraction ``s = c / c_free(p)``, with
    ``c_free(p)`` itself interpolated, so the free contraction moves smoothly with pressure.
    Between the threshold pressure (a row of zeros, ``c_free = 0``) and the first measured
    row the force grows linearly in pressure. Stretching beyond the nominal length (c < 0)
    extends each row's initial slope, and every muscle, pressurised or not, adds a passive
    stretch stiffness.
    """

    pressures_kpa: tuple[float, ...] = DMSP10_PRESSURES_KPA
    contraction_pct: tuple[float, ...] = DMSP10_CONTRACTION_PCT
    force_n: tuple[tuple[float, ...], ...] = DMSP10_FORCE_N
    free_contraction_pct: tuple[float, ...] = DMSP10_FREE_CONTRACTION_PCT
    threshold_kpa: float = DMSP10_THRESHOLD_KPA
    passive_stretch_n_per_mm: float = 10.0
    rest_length_mm: float = 400.0

    def __post_init__(self) -> None:
        p = np.asarray(self.pressures_kpa, float)
        c = np.asarray(self.contraction_pct, float) / 100.0
        f = np.asarray(self.force_n, float)
        cf = np.asarray(self.free_contraction_pct, float) / 100.0
        if f.shape != (p.size, c.size) or cf.shape != p.shape:
            raise ValueError("force map: table shape does not match pressures/contractions")
        if np.any(np.diff(p) <= 0) or p[0] <= self.threshold_kpa:
            raise ValueError("force map: pressures must increase and exceed the threshold")
        # a common grid of normalised contraction s = c / c_free holding every row's knots,
        # so resampling the piecewise-linear rows on it is exact
        knots = [c[c < cf[j]] / cf[j] for j in range(p.size)]
        s = np.unique(np.concatenate([np.linspace(0.0, 1.0, 5), *knots, [1.0]]))
        rows = [np.zeros(s.size)]
        for j in range(p.size):
            # the measured points of this row below its free contraction, then (c_free, 0)
            keep = c < cf[j]
            cj = np.concatenate([c[keep], [cf[j]]])
            fj = np.concatenate([f[j, keep], [0.0]])
            rows.append(np.interp(s * cf[j], cj, fj))
        object.__setattr__(self, "_p", np.concatenate([[self.threshold_kpa], p]))
        object.__setattr__(self, "_cf", np.concatenate([[0.0], cf]))
        object.__setattr__(self, "_s", s)
        object.__setattr__(self, "_table", np.array(rows))

    def __call__(self, p_kpa: np.ndarray, contraction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (F, dF/dc): tension (N) and its derivative with respect to contraction."""
        p = np.asarray(p_kpa, float)
        c = np.asarray(contraction, float)
        P, CF, T, S = self._p, self._cf, self._table, self._s  # type: ignore[attr-defined]
        pc = np.minimum(np.maximum(p, P[0]), P[-1])  # np.clip's values, without its overhead
        j = np.minimum(np.maximum(np.searchsorted(P, pc, side="right") - 1, 0), P.size - 2)
        w = (pc - P[j]) / (P[j + 1] - P[j])
        cfree = (1.0 - w) * CF[j] + w * CF[j + 1]
        cfree_safe = np.maximum(cfree, 1e-6)
        s = c / cfree_safe
        k = np.minimum(np.maximum(np.searchsorted(S, s, side="right") - 1, 0), S.size - 2)
        ds = S[k + 1] - S[k]
        t = (s - S[k]) / ds  # t < 0 for a stretched muscle: extends the first cell's slope
        f0 = (1.0 - w) * T[j, k] + w * T[j + 1, k]
        f1 = (1.0 - w) * T[j, k + 1] + w * T[j + 1, k + 1]
        force = f0 + t * (f1 - f0)
        dforce = (f1 - f0) / (ds * cfree_safe)
        active = (p > P[0]) & (s < 1.0)
        force = np.where(active, force, 0.0)
        dforce = np.where(active, dforce, 0.0)
        # passive stretch of the braided sleeve (pressurised or not), never a push
        stretched = c < 0.0
        kp = self.passive_stretch_n_per_mm * self.rest_length_mm
        force = force + np.where(stretched, -kp * c, 0.0)
        dforce = dforce + np.where(stretched, -kp, 0.0)
        neg = force < 0.0
        force = np.where(neg, 0.0, force)
        dforce = np.where(neg, 0.0, dforce)
        return force, dforce

    def free_contraction(self, p_kpa: np.ndarray) -> np.ndarray:
        """Contraction (fraction) at which the tension of an unloaded muscle reaches zero."""
        P, CF = self._p, self._cf  # type: ignore[attr-defined]
        return np.where(np.asarray(p_kpa) > P[0], np.interp(p_kpa, P, CF), 0.0)


# ---------------------------------------------------------------- arm parameters
@dataclass(frozen=True)
class ArmParams:
    """Geometry, stiffness and mass of the two-segment arm (defaults: the paper's hardware).

    Two 400 mm segments, three DMSP-10-400N muscles each at ``muscle_radius_mm`` and 120
    degrees apart; segment 2's muscles are rotated by ``segment2_twist_deg`` about the axis.
    ``mounting`` 'hanging' means the arm hangs from its base (gravity along the arm, tracker z
    up); 'upright' means it stands on its base. ``base_mm`` is the base in the tracker frame.
    """

    segment_length_mm: float = 400.0
    muscle_radius_mm: float = 25.0
    muscle_angles_deg: tuple[float, float, float] = (0.0, 120.0, 240.0)
    segment2_twist_deg: float = 60.0
    muscle_rest_length_mm: float = 400.0
    bending_stiffness_nmm2: float = 2.5e6
    axial_stiffness_n_per_mm: float = 20.0
    plate_mass_kg: tuple[float, float] = (0.25, 0.25)
    gravity_m_s2: float = 9.81
    mounting: str = "hanging"
    base_mm: tuple[float, float, float] = (120.0, 0.0, 950.0)
    force_map: ForceMap = field(default_factory=ForceMap)

    def muscle_unit_vectors(self) -> np.ndarray:
        """(2, 3, 2): the in-plane unit vectors e_i of each segment's three muscles."""
        th = np.deg2rad(np.asarray(self.muscle_angles_deg, float))
        out = np.empty((2, 3, 2))
        for s, off in enumerate((0.0, np.deg2rad(self.segment2_twist_deg))):
            out[s, :, 0] = np.cos(th + off)
            out[s, :, 1] = np.sin(th + off)
        return out

    def base_rotation(self) -> np.ndarray:
        """Rotation from the arm's base frame (z along the unbent arm) to the tracker frame."""
        if self.mounting == "hanging":
            return np.diag([1.0, -1.0, -1.0])  # Rx(180 deg): the arm points down
        return np.eye(3)

    def gravity_in_base(self) -> np.ndarray:
        """Gravitational acceleration (m/s^2) in the base frame; tracker z is up."""
        return self.base_rotation().T @ np.array([0.0, 0.0, -self.gravity_m_s2])


# ---------------------------------------------------------------- kinematics
def _shape_functions(t2: np.ndarray):
    """f1 = sin(t)/t, f2 = (1-cos t)/t^2 of the bend angle t (given t^2) and their
    derivatives with respect to t^2; Taylor series below t = 1e-2 (exact to ~1e-16).

    Only the branch a batch needs is evaluated (the values are those of the element-wise
    choice either way): all series (a vented arm), all closed form (a bent one) or mixed."""
    t = np.sqrt(t2)
    small = t < 1e-2
    n_small = int(np.count_nonzero(small))
    if n_small == small.size:
        t4 = t2 * t2
        return (1.0 - t2 / 6.0 + t4 / 120.0, 0.5 - t2 / 24.0 + t4 / 720.0,
                -1.0 / 6.0 + t2 / 60.0 - t4 / 1680.0, -1.0 / 24.0 + t2 / 360.0 - t4 / 13440.0)
    half = 0.5 * t
    sh, ch = np.sin(half), np.cos(half)
    shsh2 = 2.0 * sh * sh
    if n_small == 0:
        f1 = 2.0 * sh * ch / t
        f2 = shsh2 / t2
        tt = 2.0 * t2
        return f1, f2, (1.0 - shsh2 - f1) / tt, (f1 - 2.0 * f2) / tt
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, 2.0 * sh * ch / t)
        f2 = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, shsh2 / t2)
        d1 = np.where(small, -1.0 / 6.0 + t2 / 60.0 - t2 * t2 / 1680.0,
                      (1.0 - shsh2 - f1) / (2.0 * t2))
        d2 = np.where(small, -1.0 / 24.0 + t2 / 360.0 - t2 * t2 / 13440.0,
                      (f1 - 2.0 * f2) / (2.0 * t2))
    return f1, f2, d1, d2


def _segment(q: np.ndarray, jacobian: bool = False):
    """R, p (and dp/dq, f1, f2, d1, d2 when ``jacobian``) of the PCC segment map."""
    l, ux, uy = q[..., 0], q[..., 1], q[..., 2]
    uu = ux * ux + uy * uy
    t2 = (l * l) * uu
    f1, f2, d1, d2 = _shape_functions(t2)
    wx, wy = -l * uy, l * ux
    ll = l * l
    p = np.empty(q.shape)
    llf2 = ll * f2
    p[..., 0] = llf2 * ux
    p[..., 1] = llf2 * uy
    p[..., 2] = l * f1
    # R = I + f1 [w]x + f2 [w]x^2 with w = (wx, wy, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    fxy = f2 * wx * wy
    R[..., 0, 0] = 1.0 - f2 * wy * wy
    R[..., 0, 1] = fxy
    R[..., 0, 2] = f1 * wy
    R[..., 1, 0] = fxy
    R[..., 1, 1] = 1.0 - f2 * wx * wx
    R[..., 1, 2] = -f1 * wx
    R[..., 2, 0] = -f1 * wy
    R[..., 2, 1] = f1 * wx
    R[..., 2, 2] = 1.0 - f2 * t2
    if not jacobian:
        return R, p
    # dp/dq for p = (l^2 f2 ux, l^2 f2 uy, l f1), t2 = l^2 |u|^2
    dt = np.empty(q.shape)
    dt[..., 0] = 2.0 * l * uu
    dt[..., 1] = 2.0 * ll * ux
    dt[..., 2] = 2.0 * ll * uy
    J = np.empty(q.shape[:-1] + (3, 3))
    J[..., 0, :] = (ll * ux * d2)[..., None] * dt
    J[..., 1, :] = (ll * uy * d2)[..., None] * dt
    J[..., 2, :] = (l * d1)[..., None] * dt
    J[..., 0, 0] += 2.0 * l * f2 * ux
    J[..., 1, 0] += 2.0 * l * f2 * uy
    J[..., 0, 1] += ll * f2
    J[..., 1, 2] += ll * f2
    J[..., 2, 0] += f1
    return R, p, J, (f1, f2, d1, d2)


def segment_transform(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PCC tip transform of one segment (docs/simulator.md, Webster & Jones 2010).

    q: (..., 3) = (l, ux, uy). Returns (R, p): (..., 3, 3) rotation Rz(phi) Ry(kappa l)
    Rz(-phi) and (..., 3) translation ((1-cos kl)/k cos phi, (1-cos kl)/k sin phi, sin(kl)/k).
    The rotation is the one by angle t = kappa l about (-sin phi, cos phi, 0), i.e. by the
    rotation vector w = l (-uy, ux, 0) (Rodrigues' formula); sin(t)/t and (1-cos t)/t^2
    use their series near kappa = 0.
    """
    return _segment(np.asarray(q, float))


def pcc_from_lengths(lengths: np.ndarray, d: float, angles_deg=(0.0, 120.0, 240.0)) -> np.ndarray:
    """Segment configuration from three muscle lengths (docs/simulator.md).

    l = (l1+l2+l3)/3, Sc = sum l_i cos theta_i, Ss = sum l_i sin theta_i,
    phi = atan2(-Ss, -Sc), kappa = 2 sqrt(Sc^2+Ss^2) / (3 l d). Returns (..., 3) = (l, ux, uy).
    """
    lengths = np.asarray(lengths, float)
    th = np.deg2rad(np.asarray(angles_deg, float))
    l = lengths.mean(axis=-1)
    sc = (lengths * np.cos(th)).sum(axis=-1)
    ss = (lengths * np.sin(th)).sum(axis=-1)
    phi = np.arctan2(-ss, -sc)
    kappa = 2.0 * np.hypot(sc, ss) / (3.0 * l * d)
    return np.stack([l, kappa * np.cos(phi), kappa * np.sin(phi)], axis=-1)


def muscle_lengths(q: np.ndarray, d: float, e: np.ndarray) -> np.ndarray:
    """l_i = l (1 - d u.e_i) for q (..., 3) and unit vectors e (3, 2): returns (..., 3)."""
    q = np.asarray(q, float)
    ue = q[..., 1:2] * e[:, 0] + q[..., 2:3] * e[:, 1]
    return q[..., 0:1] * (1.0 - d * ue)


def euler_zyx_deg(R: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) in degrees with R = Rz(yaw) Ry(pitch) Rx(roll) (the tracker's
    azimuth/elevation/roll convention)."""
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    return np.rad2deg(np.stack([roll, pitch, yaw], axis=-1))


def chain_poses(q: np.ndarray, params: ArmParams) -> tuple[np.ndarray, np.ndarray]:
    """Tip frames of both segments in the tracker frame for q (..., 2, 3).

    Returns (R, x): (..., 2, 3, 3) rotations and (..., 2, 3) positions (mm). A sensor is
    mounted so that it reads zero angles on the unbent arm: its rotation is the tip's
    rotation conjugated into the tracker frame.
    """
    q = np.asarray(q, float)
    Rs, ps = _segment(q)  # both segments in one batch (element-wise, the same values)
    R1, R2 = Rs[..., 0, :, :], Rs[..., 1, :, :]
    p1, p2 = ps[..., 0, :], ps[..., 1, :]
    Rb = params.base_rotation()
    base = np.asarray(params.base_mm, float)
    R = np.empty(Rs.shape)
    R[..., 0, :, :] = R1
    np.matmul(R1, R2, out=R[..., 1, :, :])
    x = np.empty(ps.shape)
    x[..., 0, :] = p1
    x[..., 1, :] = p1 + np.einsum("...ij,...j->...i", R1, p2)
    d = np.diag(Rb)
    if np.array_equal(Rb, np.diag(d)):
        # a diagonal base rotation (both mountings): the products with it are sign flips
        x = x * d + base
        R = R * np.outer(d, d)
    else:
        x = x @ Rb.T + base
        R = Rb @ R @ Rb.T
    return R, x


def poses_from_configs(q: np.ndarray, params: ArmParams) -> np.ndarray:
    """(..., 2, 6) poses x, y, z (mm), roll, pitch, yaw (deg) of both tips for q (..., 2, 3)."""
    R, x = chain_poses(q, params)
    return np.concatenate([x, euler_zyx_deg(R)], axis=-1)


def rest_configs(n: int, params: ArmParams) -> np.ndarray:
    """(n, 2, 3): straight segments at their nominal length."""
    q = np.zeros((n, 2, 3))
    q[..., 0] = params.segment_length_mm
    return q


# ---------------------------------------------------------------- equilibrium
@dataclass
class EquilibriumInfo:
    iterations: int
    max_step: float
    converged: bool


def _gravity_gradient(q: np.ndarray, params: ArmParams) -> np.ndarray:
    """dU_g/dq (N, 2, 3) in N mm per coordinate, analytic.

    U_g = -g.[(m1 + m2) p1 + m2 R1 p2] (kg * m/s^2 * mm = N mm) in the base frame: plate 1
    carries its own mass and segment 2's; plate 2's position moves with segment 1's pose.
    With R1 = I + f1 [w]x + f2 [w]x^2 and w = l1 (-u1y, u1x, 0) (Rodrigues),
    g.R1 v = g.v + f1 w.(v x g) + f2 ((g.w)(w.v) - (g.v)|w|^2), differentiated through w.
    """
    g = params.gravity_in_base()
    m1, m2 = params.plate_mass_kg
    q1 = q[:, 0, :]
    Rs, ps, Js, fs = _segment(q, jacobian=True)  # both segments in one batch
    R1, J1, J2, v = Rs[:, 0], Js[:, 0], Js[:, 1], ps[:, 1]
    f1, f2, d1, d2 = (f[:, 0] for f in fs)
    grad = np.empty(q.shape)
    # the contractions over three components written out (summed in einsum's order)
    g1 = R1[:, 0, :] * g[0] + R1[:, 1, :] * g[1] + R1[:, 2, :] * g[2]  # g in tip-1 frame
    grad[:, 1, :] = -m2 * (g1[:, 0, None] * J2[:, 0, :] + g1[:, 1, None] * J2[:, 1, :]
                           + g1[:, 2, None] * J2[:, 2, :])
    grad[:, 0, :] = -(m1 + m2) * (g[0] * J1[:, 0, :] + g[1] * J1[:, 1, :] + g[2] * J1[:, 2, :])
    l, ux, uy = q1[:, 0], q1[:, 1], q1[:, 2]
    w = np.stack([-l * uy, l * ux, np.zeros_like(l)], axis=-1)
    t2 = (w * w).sum(-1)
    vxg = np.stack([v[:, 1] * g[2] - v[:, 2] * g[1], v[:, 2] * g[0] - v[:, 0] * g[2],
                    v[:, 0] * g[1] - v[:, 1] * g[0]], axis=-1)
    a = (w * vxg).sum(-1)
    gw, wv, gv = w @ g, (w * v).sum(-1), v @ g
    b = gw * wv - gv * t2
    dF = (2.0 * d1 * a + 2.0 * d2 * b)[:, None] * w + f1[:, None] * vxg \
        + f2[:, None] * (wv[:, None] * g + gw[:, None] * v - 2.0 * gv[:, None] * w)
    # chain rule through w = (-l uy, l ux, 0)
    grad[:, 0, 0] -= m2 * (dF[:, 0] * -uy + dF[:, 1] * ux)
    grad[:, 0, 1] -= m2 * dF[:, 1] * l
    grad[:, 0, 2] -= m2 * dF[:, 0] * -l
    return grad


def _gravity_hessian_estimate(params: ArmParams) -> np.ndarray:
    """(6, 6) small-bend estimate of gravity's Hessian in the bending coordinates.

    For bend angles t1 = l u1, t2 = l u2 of a hanging chain, the plates rise by
    l t1^2/6 (plate 1) and l (2 t1^2/3 + t1.t2/2 + t2^2/6) (plate 2), so
    d2U/du1^2 = g l^3 (m1 + 4 m2)/3, d2U/du1du2 = g l^3 m2/2, d2U/du2^2 = g l^3 m2/3
    (negative when the arm stands upright). It only speeds up the Newton iteration: the
    gradient, hence the equilibrium, is exact.
    """
    l = params.segment_length_mm
    m1, m2 = params.plate_mass_kg
    g = params.gravity_m_s2 * (1.0 if params.mounting == "hanging" else -1.0)
    h11, h12, h22 = g * l**3 * (m1 + 4 * m2) / 3, g * l**3 * m2 / 2, g * l**3 * m2 / 3
    H = np.zeros((6, 6))
    for c in (1, 2):  # x and y bending components of each segment
        H[c, c], H[c, c + 3], H[c + 3, c], H[c + 3, c + 3] = h11, h12, h12, h22
    return H


def _local_terms(q: np.ndarray, P: np.ndarray, params: ArmParams, e: np.ndarray):
    """Gradient (N,2,3) and Hessian (N,2,3,3) of the elastic + muscle energy."""
    fm = params.force_map
    d = params.muscle_radius_mm
    L0 = params.segment_length_mm
    Lm = params.muscle_rest_length_mm
    ka = params.axial_stiffness_n_per_mm
    kb = params.bending_stiffness_nmm2 * L0
    l = q[..., 0:1]  # (N,2,1)
    ue = q[..., 1:2] * e[..., 0] + q[..., 2:3] * e[..., 1]  # (N,2,3)
    dl_dl = 1.0 - d * ue  # (N,2,3) dl_i/dl
    li = l * dl_dl
    c = 1.0 - li / Lm
    F, dFdc = fm(P.reshape(q.shape[0], 2, 3), c)
    dFdl = -dFdc / Lm  # >= 0: tension grows as the muscle lengthens
    # dl_i/du = -l d e_i  -> (N,2,3,2)
    dl_du = -(l * d)[..., None] * e
    grad = np.empty(q.shape)
    grad[..., 0] = ka * (q[..., 0] - L0) + (F * dl_dl).sum(-1)
    grad[..., 1:] = kb * q[..., 1:] + (F[..., None] * dl_du).sum(-2)
    H = np.zeros(q.shape + (3,))
    H[..., 0, 0] = ka + (dFdl * dl_dl * dl_dl).sum(-1)
    cross = (dFdl[..., None] * dl_dl[..., None] * dl_du).sum(-2) - d * (F[..., None] * e).sum(-2)
    H[..., 0, 1:] = cross
    H[..., 1:, 0] = cross
    # sum_i dF_i/dl_i (dl_i/du)(dl_i/du)^T, the three muscles summed in order (as einsum
    # "nsi,nsia,nsib->nsab" does, at a fraction of its cost on small batches)
    X = dFdl[..., None] * dl_du
    outer = X[..., 0, :, None] * dl_du[..., 0, None, :]
    outer += X[..., 1, :, None] * dl_du[..., 1, None, :]
    outer += X[..., 2, :, None] * dl_du[..., 2, None, :]
    H[..., 1:, 1:] = kb * np.eye(2) + outer
    return grad, H


def equilibrium_configs(
    P: np.ndarray,
    params: ArmParams | None = None,
    q0: np.ndarray | None = None,
    tol: float = 1e-7,
    max_iter: int = 60,
) -> tuple[np.ndarray, EquilibriumInfo]:
    """Quasi-static configurations (N, 2, 3) for muscle pressures P (N, 6) in kPa.

    Minimises the potential energy of the module docstring by Newton's method, batched over
    N: the step solves the analytic Hessian of each segment's elastic + muscle energy plus a
    small-bend estimate of gravity's (coupling the segments) against the full gradient
    (gravity by finite differences). Steps are limited to 10 mm of arc or muscle length.
    ``q0`` warm-starts the iteration (defaults to the straight arm). ``tol`` is on the
    largest step, in mm of arc length and mm of muscle-length change (``l d |du|``).
    """
    params = params or DEFAULT_ARM
    P = np.atleast_2d(np.asarray(P, float))
    if P.shape[-1] != 6:
        raise ValueError(f"need 6 pressures per configuration, got shape {P.shape}")
    n = P.shape[0]
    e = params.muscle_unit_vectors()
    q = rest_configs(n, params) if q0 is None else np.array(q0, float).reshape(n, 2, 3)
    scale = np.array([1.0, params.segment_length_mm * params.muscle_radius_mm,
                      params.segment_length_mm * params.muscle_radius_mm])
    max_step_mm = 10.0
    it = 0
    step_max = np.inf
    active = np.ones(n, bool)
    Hg = _gravity_hessian_estimate(params)
    for it in range(1, max_iter + 1):  # noqa: B007
        qa = q[active]
        na = qa.shape[0]
        grad, H = _local_terms(qa, P[active], params, e)
        grad = (grad + _gravity_gradient(qa, params)).reshape(na, 6)
        H6 = np.zeros((na, 6, 6))
        H6[:, :3, :3] = H[:, 0]
        H6[:, 3:, 3:] = H[:, 1]
        H6 += Hg
        dq = -np.linalg.solve(H6, grad[..., None])[..., 0].reshape(na, 2, 3)
        size = np.abs(dq) * scale  # mm of arc / muscle length
        big = size.max(axis=(-1, -2))
        shrink = np.minimum(1.0, max_step_mm / np.maximum(big, 1e-300))
        dq *= shrink[:, None, None]
        q[active] = qa + dq
        done = big < tol
        step_max = float(big.max()) if big.size else 0.0
        idx = np.flatnonzero(active)
        active[idx[done]] = False
        if not active.any():
            break
    return q, EquilibriumInfo(iterations=it, max_step=step_max, converged=not active.any())


def equilibrium_poses(
    P: np.ndarray, params: ArmParams | None = None, q0: np.ndarray | None = None
) -> np.ndarray:
    """Noise-free quasi-static poses (N, 2, 6) of both segment tips for pressures P (N, 6).

    Columns x, y, z (mm) in the tracker frame and roll, pitch, yaw (deg), absolute.
    """
    params = params or DEFAULT_ARM
    q, _ = equilibrium_configs(P, params, q0)
    return poses_from_configs(q, params)


DEFAULT_ARM = ArmParams()
