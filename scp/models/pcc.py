"""The pcc kind: constant-curvature segments chained base to tip, actuated by fitted springs.

The arm is S segments, each an arc whose configuration (bend vector and length) is the
equilibrium of its actuators against its backbone (scp/models/pcc_actuation.py), chained by
the arcs' transforms to the tip (scp/models/pcc_kinematics.py, Webster & Jones 2010), with a
fitted base pose and tip offset. The user states the segments (``scp identify --kind pcc
--segments "p1,p2,p3;p4,p5,p6"``, base first, inputs by name), or the dataset's rig metadata
declares them (``rig.segments``: the simulated rig does); without segments the kind is not
applicable (``auto`` leaves it out and says why).

Fitted by bounded nonlinear least squares with the analytic Jacobian (the spring model by
scipy ``least_squares``, trust-region reflective; with the configuration-space correction,
on by default, by Levenberg-Marquardt on the normal equations, scp/models/levmar.py) with
weak priors that keep a fit from few configurations a sane arm, from a few starts;
cross-validated on the given folds, each refitted from the full fit.
The predictive std is the linearised one, s_m sqrt(1 + j' Cov j) per output (j the
prediction's gradient in the parameters), scaled by a factor calibrated on the held-out
residuals (scp/uncertainty.py). Prediction and Jacobian are NumPy only, so the
Gauss-Newton solver, validate and reach use the model unchanged. See docs/pcc.md.

The file's fields::

    kind: pcc
    inputs, outputs              # three position outputs in one length unit
    pcc:
      segments: [[p1, p2, p3], [p4, p5, p6]]
      one_sided: [true, ...]     # per input: a hinge over a fitted threshold (else signed)
      coupling: true             # distal drives load each segment
      slack_width: 1.6           # tension-only actuators, smoothed over this length
      stiffness: exp             # actuator stiffness law (absent: "sum", files before it)
      correction: 2              # the configuration-space correction's monomial degree and
      correction_knots: 9        # hinge knots a drive (absent: 0, files before it)
      base_rotation: [[...], [...], [...]]   # the fixed part of the base rotation
      parameters: [...]          # the flat parameter vector (layout in pcc_actuation.py)
      residual_std: [...]        # per output
      std_scale: [...]           # per output, calibrated by cross-validation
      covariance: {encoded}      # of the parameters, for the predictive std
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scp.errors import InputError
from scp.models import pcc_actuation as act
from scp.models.protocol import Built, Candidate, KindOption, ModelBase

if TYPE_CHECKING:
    from scp.model import Channel
    from scp.uncertainty import DataRegion

#: starts of the fit: (total length as a multiple of the data's estimate, turn of the
#: actuators' initial directions, rad)
STARTS = ((1.0, 0.0), (1.0, np.pi / 3), (0.7, 0.0), (0.5, 0.0))
#: function evaluations per start when screening several, and how many are then run on
SCREEN_NFEV = 60
KEEP = 2
MAX_NFEV = 200
#: function evaluations of a cross-validation fold's fit (from the full fit's parameters)
FOLD_NFEV = 100
#: function evaluations of the joint fit with a configuration-space correction, from the
#: spring model's fit with the correction zero, and of a fold's fit with it (from the full
#: fit's; each evaluation costs several times the spring model's: docs/pcc.md)
CORRECTION_NFEV = 150
CORRECTION_FOLD_NFEV = 50
#: evaluations of the correction fitted alone (the spring arm held) before the joint fit: a
#: joint fit straight from W = 0 can stall where the arm's parameters are ill-conditioned
CORRECTION_ALONE_NFEV = 30
#: the configuration-space correction's default degree and knots a drive (scp identify
#: --correction, --correction-knots; 0 and 0: the spring model alone); from few
#: configurations the spring model alone is fitted too and cross-validation chooses
#: (:func:`corrections_for`, docs/pcc.md)
DEFAULT_CORRECTION = (2, 9)
#: the weight of every weak prior in a fit with the correction (its scales divided by it):
#: the correction's hundreds of parameters need the spring model's held closer to their
#: priors. Measured against 1 on three arms (docs/pcc.md): validated 1.63 -> 1.51 mm (LHS
#: 1,024) and 3.88 -> 3.61 (its first 100) on the simulator, held out 2.97 / 3.73 -> 2.03 /
#: 2.69 mm on the synthetic tendon arm (160 / 300 fitted), CV median 24.4 -> 24.2 mm on the
#: ASL trunk; 3 was worse on the tendon arm, 4 and 10 from 100 configurations
CORRECTION_PRIOR = 2.0
#: the actuators' slack smoothing width as a share of the arm's estimated length
SLACK_SHARE = 0.002
#: the fewest configurations, and distinct values per input, the kind is fitted to: an
#: actuator's stiffness and rest-length curves (with its threshold, six numbers) are not
#: identified by fewer levels (a 3-level grid fits them at the levels, and between them
#: the model is free)
MIN_CONFIGURATIONS = 20
MIN_LEVELS = 6


def parse_segments(value: Any) -> list[list[str]]:
    """``"p1,p2,p3;p4,p5,p6"`` -> [["p1", "p2", "p3"], ["p4", "p5", "p6"]] (base first)."""
    if isinstance(value, list | tuple):
        groups = [list(map(str, g)) for g in value]
    else:
        groups = [[n.strip() for n in part.split(",") if n.strip()]
                  for part in str(value).split(";")]
    if not groups or any(not g for g in groups):
        raise InputError(f"segments: {value!r} has an empty segment; write the inputs of "
                         f"each segment base first, e.g. 'p1,p2,p3;p4,p5,p6'",
                         argument="segments")
    return groups


def segment_indices(groups: list[list[str]], names: list[str], where: str
                    ) -> tuple[tuple[int, ...], ...]:
    """The input indices of each segment; every input in exactly one segment."""
    seen: set[str] = set()
    out = []
    for g in groups:
        idx = []
        for n in g:
            if n not in names:
                raise InputError(f"{where}: input {n!r} is not one of the data's inputs "
                                 f"({', '.join(names)})", argument="segments")
            if n in seen:
                raise InputError(f"{where}: input {n!r} is in two segments",
                                 argument="segments")
            seen.add(n)
            idx.append(names.index(n))
        out.append(tuple(idx))
    missing = [n for n in names if n not in seen]
    if missing:
        raise InputError(f"{where}: input {missing[0]!r} is in no segment",
                         argument="segments")
    return tuple(out)


def _declared_segments(meta: dict[str, Any]) -> Any:
    rig = meta.get("rig") if isinstance(meta, dict) else None
    return rig.get("segments") if isinstance(rig, dict) else None


# ---------------------------------------------------------------- the model
@dataclass
class PCCModel(ModelBase):
    """Tip position = chain of fitted constant-curvature segments (module docstring)."""

    inputs: list[Channel]
    outputs: list[Channel]
    structure: act.SpringStructure
    theta: np.ndarray
    base_R: np.ndarray
    residual_std: np.ndarray | None = None
    std_scale: np.ndarray | None = None
    covariance: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    region: DataRegion | None = None
    kind = "pcc"
    regressors = "the segments' configurations"

    def __post_init__(self) -> None:
        self.arm = act.SpringLayout(self.structure)

    @property
    def label(self) -> str:  # type: ignore[override]
        return f"pcc, {self.structure.n_segments} segments"

    @property
    def fit_title(self) -> str:
        return "constant-curvature segments, nonlinear least squares"

    def predict(self, pressures: np.ndarray) -> np.ndarray:
        p = np.asarray(pressures, dtype=float)
        out = act.predict(self.arm, self.theta, np.atleast_2d(p), self.base_R)
        return out[0] if p.ndim == 1 else out

    def jacobian(self, pressures: np.ndarray) -> np.ndarray:
        p = np.asarray(pressures, dtype=float)
        _, J = act.input_jacobian(self.arm, self.theta, np.atleast_2d(p), self.base_R)
        return J[0] if p.ndim == 1 else J

    def coefficient_std(self, P: np.ndarray) -> np.ndarray | None:
        """The std of the prediction from the parameters' uncertainty alone, (N, m)."""
        if self.covariance is None:
            return None
        _, J = act.parameter_jacobian(self.arm, self.theta, np.atleast_2d(P), self.base_R)
        var = np.einsum("nmp,pq,nmq->nm", J, self.covariance, J)
        return np.sqrt(np.maximum(var, 0.0)) * self.std_scale

    def predict_std(self, pressures: np.ndarray) -> np.ndarray:
        """s_m sqrt(1 + j' Cov j) q_m per output (the module docstring); NaN without one."""
        if self.covariance is None or self.residual_std is None:
            return super().predict_std(pressures)
        p = np.asarray(pressures, dtype=float)
        par = self.coefficient_std(np.atleast_2d(p))
        out = np.hypot(self.residual_std * self.std_scale, par)
        return out[0] if p.ndim == 1 else out

    def backbone(self, pressures: np.ndarray, per_segment: int = 12) -> np.ndarray:
        """Points along the fitted arm at each configuration, (N, S * per_segment + 2, 3):
        the base, then per segment the ends of ``per_segment`` equal sub-arcs (a fraction f
        of an arc is the arc of bend f u and length f L), then the tip (the chain's end plus
        the tip offset, which is :meth:`predict`). For the identify report's picture."""
        from scp.models.pcc_kinematics import arc_transform

        P = np.atleast_2d(np.asarray(pressures, dtype=float))
        prm = self.arm.unpack(self.theta)
        q = act.configurations(self.arm, self.theta, P)
        N, S = q.shape[0], q.shape[1]
        Rb0, _ = arc_transform(np.asarray(prm["base_u"], dtype=float)[None], np.zeros(1))
        R = np.broadcast_to(self.base_R @ Rb0[0], (N, 3, 3)).copy()
        o = np.broadcast_to(prm["base_t"], (N, 3)).copy()
        pts = [o.copy()]
        for s in range(S):
            for f in np.linspace(1.0 / per_segment, 1.0, per_segment):
                _, p = arc_transform(f * q[:, s, :2], f * q[:, s, 2])
                pts.append(o + np.einsum("nij,nj->ni", R, p))
            Rs, p = arc_transform(q[:, s, :2], q[:, s, 2])
            o = o + np.einsum("nij,nj->ni", R, p)
            R = np.einsum("nij,njk->nik", R, Rs)
        pts.append(o + np.einsum("nij,j->ni", R, prm["tip"]))
        return np.stack(pts, axis=1)

    # ------------------------------------------------------------ describe
    def parameters(self) -> dict[str, Any]:
        """The fitted arm in words: per segment its inputs, rest length and thresholds;
        the base position and axis; the tip offset."""
        return summarise(self.structure, self.theta, self.base_R,
                         [c.name for c in self.inputs])

    def summary_lines(self, unit: str) -> list[str]:
        s = self.parameters()
        out = []
        for i, seg in enumerate(s["segments"]):
            th = ", ".join(f"{k} {v:g}" for k, v in seg["threshold"].items())
            out.append(f"segment {i + 1} ({', '.join(seg['inputs'])}): rest length "
                       f"{seg['rest_length']:.1f} {s['length_unit']}"
                       + (f", threshold {th} {unit}" if th else ""))
        cor = s["correction"]
        if cor.get("terms"):
            out.append(f"configuration correction of degree {cor['degree']}, "
                       f"{cor['knots']} knots a drive: "
                       f"{'/'.join(map(str, cor['terms']))} terms a segment, largest "
                       f"coefficients {'/'.join(f'{v:g}' for v in cor['largest_bend_rad'])} "
                       f"rad, {'/'.join(f'{v:g}' for v in cor['largest_length_mm'])} "
                       f"{s['length_unit']}")
        out.append(f"base at {_fmt(s['base_position'])} {s['length_unit']}, axis "
                   f"{_fmt(s['base_axis'], 3)}; tip offset {_fmt(s['tip_offset'])} "
                   f"{s['length_unit']}")
        return out

    # ------------------------------------------------------------ files
    def doc_body(self) -> dict[str, Any]:
        from scp.artefacts import encode_array

        st = self.structure
        names = [c.name for c in self.inputs]
        body: dict[str, Any] = {
            "segments": [[names[j] for j in seg] for seg in st.segments],
            "one_sided": [bool(v) for v in st.one_sided],
            "coupling": bool(st.coupling),
            "slack_width": float(st.slack_width),
            "stiffness": st.stiffness,
            "correction": int(st.correction),
            "correction_knots": int(st.correction_knots),
            "base_rotation": self.base_R.tolist(),
            "parameters": [float(v) for v in self.theta],
        }
        if self.covariance is not None:
            body["residual_std"] = [float(v) for v in self.residual_std]
            body["std_scale"] = [float(v) for v in self.std_scale]
            body["covariance"] = encode_array(self.covariance)
        body["summary"] = _plain(self.parameters())
        return {"pcc": body}

    def json_keys(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return (), ("pcc",)


def _fmt(v: Any, nd: int = 1) -> str:
    return "(" + ", ".join(f"{x:.{nd}f}" for x in v) + ")"


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def summarise(st: act.SpringStructure, theta: np.ndarray, base_R: np.ndarray,
              names: list[str]) -> dict[str, Any]:
    layout = act.SpringLayout(st)
    prm = layout.unpack(theta)
    from scp.models.pcc_kinematics import arc_transform

    Rb0, _ = arc_transform(np.asarray(prm["base_u"], dtype=float)[None], np.zeros(1))
    Rb = base_R @ Rb0[0]
    segs = []
    for s, own in enumerate(st.segments):
        segs.append({
            "inputs": [names[j] for j in own],
            "rest_length": float(prm[f"bb{s}"][3]),
            "threshold": {names[j]: round(float(prm["tau"][j]), 3) for j in own
                          if st.one_sided[j]},
        })
    correction = {"degree": int(st.correction), "knots": int(st.correction_knots)}
    if st.n_correction_features(0):     # its size: features and largest coefficients
        correction["terms"] = [st.n_correction_features(s) for s in range(st.n_segments)]
        correction["largest_bend_rad"] = [round(float(np.abs(prm[f"W{s}"][:2]).max()), 4)
                                          for s in range(st.n_segments)]
        correction["largest_length_mm"] = [round(float(np.abs(prm[f"W{s}"][2]).max()), 3)
                                           for s in range(st.n_segments)]
    return {"length_unit": "mm", "segments": segs, "correction": correction,
            "base_position": [float(v) for v in prm["base_t"]],
            "base_axis": [float(v) for v in Rb[:, 2]],
            "tip_offset": [float(v) for v in prm["tip"]],
            "n_parameters": int(layout.size)}


# ---------------------------------------------------------------- fitting
def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 0 else np.array([0.0, 0.0, 1.0])


def rotation_to(axis: np.ndarray) -> np.ndarray:
    """A rotation taking e_z to ``axis`` (its twist about the axis is absorbed)."""
    z = _unit(axis)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = _unit(ref - z * (ref @ z))
    return np.stack([x, np.cross(z, x), z], axis=1)


def initial_geometry(st: act.SpringStructure, U: np.ndarray, Y: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, float]:
    """(rest tip, arm axis, total length) estimated from the data.

    The rest tip is a full quadratic fit in the inputs evaluated at the neutral inputs
    (one-sided at their minimum, signed at mid-range: a signed input bends the arm either
    way, so an affine fit there gives the data's mean, not the rest); bending moves the tip
    toward the base, so the axis (base to tip) points from the data's mean to the rest tip;
    for a small bend theta of an arc of length L the tip moves L theta / 2 sideways and
    L theta^2 / 6 toward the base, so axial ~ (2 / 3L) lateral^2 gives L."""
    lo, hi = np.asarray(st.lo), np.asarray(st.hi)
    neutral = np.where(np.asarray(st.one_sided), lo, (lo + hi) / 2)
    half = np.where(hi > lo, (hi - lo) / 2, 1.0)

    def quadratic(V: np.ndarray) -> np.ndarray:
        Z = (V - neutral) / half
        i, j = np.triu_indices(Z.shape[1])
        return np.hstack([np.ones((len(Z), 1)), Z, Z[:, i] * Z[:, j]])

    coef, *_ = np.linalg.lstsq(quadratic(U), Y, rcond=None)
    rest = quadratic(neutral[None])[0] @ coef
    d = Y - rest
    axis = _unit(-d.mean(axis=0))
    axial = -(d @ axis)
    lateral2 = np.sum(d * d, axis=1) - axial**2
    beta = np.sum(np.maximum(axial, 0) * lateral2) / max(np.sum(lateral2**2), 1e-300)
    spread = float(np.sqrt(np.mean(np.sum((Y - Y.mean(0)) ** 2, axis=1)))) + 1e-9
    length = 2.0 / (3.0 * beta) if beta > 0 else 4.0 * spread
    return rest, axis, float(np.clip(length, 0.5 * spread, 20.0 * spread))


@dataclass
class Fit:
    """One fitted arm: structure, parameters, base rotation, and the fit's by-products."""

    structure: act.SpringStructure
    theta: np.ndarray
    base_R: np.ndarray
    start: tuple[float, float]
    noise: float
    jac: np.ndarray            # (3N + priors, P) normalised, at the solution
    residuals: np.ndarray      # (N, 3) measured - predicted
    nfev: int

    def predict(self, U: np.ndarray) -> np.ndarray:
        return act.predict(act.SpringLayout(self.structure), self.theta, np.atleast_2d(U),
                           self.base_R)


def structure_for(segments: tuple[tuple[int, ...], ...], lo: np.ndarray, hi: np.ndarray,
                  length: float, coupling: bool = True, stiffness: str = "sum",
                  correction: tuple[int, int] = (0, 0)) -> act.SpringStructure:
    """One-sided inputs are those that never go below zero (a pressure, a tendon's pull);
    the others are signed (a motor winding an antagonistic pair)."""
    return act.SpringStructure(segments, tuple(float(v) for v in lo),
                               tuple(float(v) for v in hi),
                               tuple(bool(v) for v in (np.asarray(lo) >= 0)), coupling,
                               SLACK_SHARE * length, stiffness, *correction)


def _whole(name: str, largest: int, what: str):
    def parse(value: Any) -> int:
        text = str(value).strip()
        if isinstance(value, bool) or not text.isdigit() or int(text) > largest:
            raise InputError(f"{name}: {value!r} is not a whole number from "
                             f"0 to {largest} ({what}; 0: none)", argument=name)
        return int(text)
    return parse


def corrections_for(segments: tuple[tuple[int, ...], ...], lo: np.ndarray, hi: np.ndarray,
                    stiffness: str, n_configurations: int, degree: Any = "auto",
                    knots: Any = "auto") -> list[tuple[int, int]]:
    """The corrections (degree, knots) to fit: the one given; with either "auto" (or
    None), ``DEFAULT_CORRECTION``'s where the data's 3 N coordinates are at least twice the
    corrected arm's parameters, else both it and the spring model alone (0, 0), for the
    cross-validation to choose between (from few configurations the correction can fit
    worse than the springs alone: docs/pcc.md)."""
    auto = [v is None or v == "auto" for v in (degree, knots)]
    given = (DEFAULT_CORRECTION[0] if auto[0] else parse_correction(degree),
             DEFAULT_CORRECTION[1] if auto[1] else parse_knots(knots))
    if not any(auto) or not any(given):
        return [given]
    size = act.SpringLayout(structure_for(segments, lo, hi, 1.0, stiffness=stiffness,
                                          correction=given)).size
    return [given] if 3 * n_configurations >= 2 * size else [(0, 0), given]


#: the configuration-space correction's degree and knots, as kind options are given
parse_correction = _whole("correction", act.CORRECTION_MAX,
                          "the degree of the configuration-space correction's monomials")
parse_knots = _whole("correction_knots", act.KNOTS_MAX,
                     "the configuration-space correction's hinge knots a drive")


def fit(U: np.ndarray, Y: np.ndarray, segments: tuple[tuple[int, ...], ...],
        lo: np.ndarray, hi: np.ndarray, *, starts: tuple[tuple[float, float], ...] = STARTS,
        max_nfev: int = MAX_NFEV, prior: float | None = None, geometry: Any = None,
        keep: int = KEEP, screen_nfev: int = SCREEN_NFEV, stiffness: str = "sum",
        warm: np.ndarray | None = None, correction: tuple[int, int] = (0, 0),
        correction_nfev: int = CORRECTION_NFEV) -> Fit:
    """Fit the arm to inputs U (N, n) and tip positions Y (N, 3): the best of ``starts``
    by the penalised cost: each screened for ``screen_nfev`` evaluations, the ``keep`` best
    run to convergence, as are the parameters ``warm`` (a cross-validation fold starts from
    the full data's fit). With a ``correction`` (degree, knots; scp/models/pcc_actuation.py)
    and no ``warm`` start, the spring model is fitted so first, then jointly with the
    correction for ``correction_nfev`` evaluations, from W fitted alone (the arm held) for
    ``CORRECTION_ALONE_NFEV`` evaluations from W = 0; ``warm`` then holds the correction's
    parameters too. (The kind's default correction is ``DEFAULT_CORRECTION``; this
    function's is none, the spring model.)
    ``prior`` weighs every weak prior (the scales divided by it); by default 1 for the
    spring model and ``CORRECTION_PRIOR`` with a correction.
    ``geometry`` (rest, axis, length) fixes the data's estimates (a fold uses the full
    data's, so every fold starts alike)."""
    from scp.models.lsq import single_threaded_blas

    U = np.asarray(U, dtype=float)
    Y = np.asarray(Y, dtype=float)
    with single_threaded_blas():   # small dense problems: threads only contend
        geometry = geometry or initial_geometry(structure_for(segments, lo, hi, 1.0), U, Y)
        if prior is None:
            prior = CORRECTION_PRIOR if any(correction) else 1.0
        common = dict(prior=prior, geometry=geometry, stiffness=stiffness)
        if not (any(correction) and warm is None):
            return _fit_stage(U, Y, segments, lo, hi, starts=starts, max_nfev=max_nfev,
                              keep=keep, screen_nfev=screen_nfev, warm=warm,
                              correction=correction, **common)
        spring = _fit_stage(U, Y, segments, lo, hi, starts=starts, max_nfev=max_nfev,
                            keep=keep, screen_nfev=screen_nfev, **common)
        layout = act.SpringLayout(structure_for(segments, lo, hi, geometry[2],
                                                stiffness=stiffness, correction=correction))
        joint = _fit_stage(U, Y, segments, lo, hi, starts=(), max_nfev=correction_nfev,
                           correction=correction, correction_alone=CORRECTION_ALONE_NFEV,
                           warm=np.concatenate([spring.theta,
                                                np.zeros(layout.size - spring.theta.size)]),
                           **common)
        joint.start = spring.start
        return joint


class PenalisedCost:
    """What a pcc fit minimises: the tip residuals over the noise scale (1 % of the data's
    spread) and the weak priors' residuals (:func:`act.prior`, weighed by ``prior``), with
    their Jacobian, and the parameters' bounds (:func:`act.bounds`)."""

    def __init__(self, layout: act.SpringLayout, U: np.ndarray, Y: np.ndarray,
                 base_R: np.ndarray, length: float, prior: float) -> None:
        self.layout, self.U, self.base_R = layout, U, base_R
        self.yr = Y.reshape(-1)
        self.noise = 0.01 * float(np.sqrt(np.mean(np.sum((Y - Y.mean(0)) ** 2, axis=1)))) \
            + 1e-9
        self.pi, self.pc, self.ps = act.prior(layout, length, prior)
        self.lb, self.ub = act.bounds(layout, length)
        self.Jp = np.zeros((len(self.pi), layout.size))
        self.Jp[np.arange(len(self.pi)), self.pi] = 1.0 / self.ps

    def inside(self, theta: np.ndarray) -> np.ndarray:
        """``theta`` moved strictly inside the bounds."""
        pad = 1e-6 * (np.abs(np.where(np.isfinite(self.lb), self.lb, 0.0)) + 1.0)
        return np.clip(theta, self.lb + pad, self.ub - pad)

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        r = (act.predict(self.layout, theta, self.U, self.base_R).reshape(-1) - self.yr) \
            / self.noise
        return np.concatenate([r, (theta[self.pi] - self.pc) / self.ps])

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        _, J = act.parameter_jacobian(self.layout, theta, self.U, self.base_R)
        return np.vstack([J.reshape(self.yr.size, -1) / self.noise, self.Jp])


def _fit_stage(U: np.ndarray, Y: np.ndarray, segments: tuple[tuple[int, ...], ...],
               lo: np.ndarray, hi: np.ndarray, *, starts: tuple[tuple[float, float], ...],
               max_nfev: int, prior: float, geometry: Any, stiffness: str,
               keep: int = KEEP, screen_nfev: int = SCREEN_NFEV,
               warm: np.ndarray | None = None, correction: tuple[int, int] = (0, 0),
               correction_alone: int = 0) -> Fit:
    """One stage of :func:`fit`: from ``starts`` (screened, the ``keep`` best run on) and
    ``warm``, with the correction's parameters fitted alone first for
    ``correction_alone`` evaluations. The spring model's parameters are fitted by scipy's
    trust-region reflective method; a fit that holds a correction's (hundreds of
    parameters) by Levenberg-Marquardt on the normal equations (scp/models/levmar.py),
    which needs no SVD of the Jacobian an iteration (docs/pcc.md measures both)."""
    from scipy.optimize import least_squares

    from scp.models.levmar import levenberg_marquardt

    rest, axis, length = geometry
    st = structure_for(segments, lo, hi, length, stiffness=stiffness,
                       correction=correction)
    layout = act.SpringLayout(st)
    base_R = rotation_to(axis)
    cost = PenalisedCost(layout, U, Y, base_R, length, prior)
    lb, ub = cost.lb, cost.ub

    def solve(theta0: np.ndarray, nfev: int, free: slice = slice(None)) -> Any:
        """The fit over the parameters ``free`` (the others held at theta0's)."""
        theta0 = cost.inside(theta0)

        def full(z: np.ndarray) -> np.ndarray:
            theta = theta0.copy()
            theta[free] = z
            return theta

        def residuals(z: np.ndarray) -> np.ndarray:
            return cost.residuals(full(z))

        def jac(z: np.ndarray) -> np.ndarray:
            return cost.jacobian(full(z))[:, free]

        with np.errstate(over="ignore", invalid="ignore"):
            if layout.size > layout.spring_size:     # with a correction: docs/pcc.md
                sol = levenberg_marquardt(residuals, jac, theta0[free], lb[free],
                                          ub[free], max_nfev=nfev)
            else:
                sol = least_squares(residuals, theta0[free], jac=jac,
                                    bounds=(lb[free], ub[free]), x_scale="jac",
                                    max_nfev=nfev, method="trf")
        sol.x = full(sol.x)
        return sol

    # every start a few evaluations, then the most promising ones to convergence
    initial = [(act.initial_theta(layout, rest, length * s[0], base_R, s[1]), s)
               for s in starts]
    if len(initial) > keep:
        screened = sorted(((solve(t, screen_nfev), s) for t, s in initial),
                          key=lambda t: t[0].cost)
        initial = [(sol.x, s) for sol, s in screened[:keep]]
    if warm is not None:
        if correction_alone:     # the correction's own basin first, the arm held
            warm = solve(warm, correction_alone, slice(layout.spring_size, None)).x
        initial.append((warm, "warm"))
    best, best_start = min(((solve(t, max_nfev), s) for t, s in initial),
                           key=lambda t: t[0].cost)
    res = Y - act.predict(layout, best.x, U, base_R)
    return Fit(st, best.x, base_R, best_start, cost.noise, best.jac, res, int(best.nfev))


def covariance(f: Fit) -> np.ndarray:
    """The linearised parameter covariance at the solution, in parameter units:
    chi2_red (J'J)^+ with J the normalised residuals' Jacobian (priors included)."""
    n3 = f.residuals.size
    dof = max(n3 - f.theta.size, 1)
    chi2 = float(np.sum((f.residuals / f.noise) ** 2)) / dof
    J = np.asarray(f.jac)
    return chi2 * np.linalg.pinv(J.T @ J, rcond=1e-12, hermitian=True)


# ---------------------------------------------------------------- the kind
class PCCKind:
    name = "pcc"
    label = "constant-curvature segments"
    simplicity = 20
    options = (
        KindOption("segments", "The arm's segments for --kind pcc, base first, each the "
                   "names of its inputs: 'p1,p2,p3;p4,p5,p6'. Default: the segments the "
                   "dataset's rig declares.", None, "'A,B,..;C,..'", None, parse_segments),
        KindOption("stiffness", "How an actuator's stiffness follows its drive for --kind "
                   "pcc: 'sum' (rising only; steadier from few configurations) or 'exp' (any "
                   "shape; measured better from 1,024, worse from 100: docs/pcc.md).",
                   "sum", "LAW", act.STIFFNESS_LAWS),
        KindOption("correction", "For --kind pcc: the degree (0-4) of an additive "
                   "correction of each segment's configuration, linear in its parameters, "
                   "in monomials of the segment's own drives (and its distal drives' to "
                   "degree 2), fitted jointly under a weak prior; 0 (with --correction-knots "
                   "0): the spring model alone; auto: 2 (with 9 knots), and where the data "
                   "hold fewer than twice as many coordinates as the corrected arm has "
                   "parameters the spring model alone too, cross-validation choosing "
                   "(docs/pcc.md measures both).", "auto", "DEGREE", None,
                   parse_correction),
        KindOption("correction_knots", "For --kind pcc: the knots a drive (0-30) of the "
                   "configuration-space correction's hinges (g - k)_+ of each segment's own "
                   "drives, spread evenly over the drive's range: a piecewise-linear "
                   "actuator law beside the spring's; 0: none; auto: as --correction.",
                   "auto", "K", None, parse_knots),
    )
    uses: tuple[str, ...] = ()
    required_keys = ("pcc",)
    doc_keys = ("pcc",)

    def implied_by(self, given: dict[str, Any]) -> bool:
        return given.get("segments") is not None

    def _segments(self, ctx: Any) -> tuple[tuple[int, ...], ...] | None:
        names = [c.name for c in ctx.data.inputs]
        given = ctx.options.get("segments")
        if given is not None:
            return segment_indices(given, names, "segments")
        declared = _declared_segments(ctx.data.meta)
        if declared is None:
            return None
        return segment_indices(parse_segments(declared), names,
                               f"{ctx.data.path}: metadata field 'rig.segments'")

    def applicable(self, ctx: Any) -> str | None:
        if len(ctx.data.outputs) != 3 or ctx.pos is None:
            return ("kind pcc models a tip position: it needs exactly the outputs x, y, z in "
                    "one length unit")
        if self._segments(ctx) is None:
            return ("kind pcc needs the arm's segments: give --segments 'p1,p2,p3;p4,p5,p6' "
                    "(base first), or a dataset whose rig declares them")
        if ctx.data.n_configurations < MIN_CONFIGURATIONS:
            return f"kind pcc needs at least {MIN_CONFIGURATIONS} configurations"
        P = np.asarray(ctx.data.P)
        for j, c in enumerate(ctx.data.inputs):
            levels = len(np.unique(P[:, j]))
            if levels < MIN_LEVELS:
                return (f"kind pcc: input {c.name} takes {levels} distinct values; its "
                        f"actuator curves need at least {MIN_LEVELS} (between the levels of "
                        f"a coarse grid they are not identified: use a space-filling plan, "
                        f"e.g. configs/sweeps/lhs.yaml)")
        return None

    def candidates(self, ctx: Any) -> list[Candidate]:
        reason = self.applicable(ctx)
        if reason is not None:
            raise InputError(reason, argument="segments")
        seg = self._segments(ctx)
        law = ctx.options.get("stiffness") or "sum"
        return [self._candidate(ctx, seg, law, degree)
                for degree in corrections_for(seg, ctx.lo, ctx.hi, law, len(ctx.data.P),
                                              ctx.options.get("correction"),
                                              ctx.options.get("correction_knots"))]

    def _candidate(self, ctx: Any, seg: tuple[tuple[int, ...], ...], law: str,
                   degree: tuple[int, int]) -> Candidate:
        t0 = time.perf_counter()
        P, Y = ctx.data.P, ctx.data.Y
        full = fit(P, Y, seg, ctx.lo, ctx.hi, stiffness=law, correction=degree)
        geometry = initial_geometry(full.structure, P, Y)
        fitted: dict[bytes, Fit] = {}

        def fit_on(train: Any) -> Fit:
            """The fit to the configurations ``train`` (a mask, indices or a slice): each
            fold's refitted from the full fit's parameters (the basin chosen on all data,
            as the GP's hyperparameters are: docs/pcc.md measures the optimism), once."""
            mask = np.zeros(len(P), dtype=bool)
            mask[train] = True
            if mask.all():
                return full
            key = mask.tobytes()
            if key not in fitted:
                fitted[key] = fit(P[mask], Y[mask], seg, ctx.lo, ctx.hi, starts=(),
                                  warm=full.theta, geometry=geometry,
                                  max_nfev=CORRECTION_FOLD_NFEV if any(degree) else FOLD_NFEV,
                                  stiffness=law, correction=degree)
            return fitted[key]

        cv = np.empty_like(Y)
        for test in ctx.folds:
            train = np.ones(len(P), dtype=bool)
            train[test] = False
            cv[test] = fit_on(train).predict(P[test])
        row = {"segments": [[ctx.data.inputs[j].name for j in s] for s in seg],
               "parameters": int(full.theta.size), "stiffness": law,
               "correction": {"degree": degree[0], "knots": degree[1]}}

        def refit(train: Any):
            f = fit_on(train)
            return lambda rows: f.predict(P[rows])

        c = Candidate(self.name, cv, None, row, full, refit)
        c.seconds = time.perf_counter() - t0
        return c

    def build(self, ctx: Any, cand: Candidate, mean: bool = False) -> Built:
        from scp.uncertainty import calibration_factor

        f: Fit = cand.state
        data = ctx.data
        cov = covariance(f)
        s = np.sqrt(np.mean(f.residuals**2, axis=0))
        model = PCCModel(data.inputs, data.outputs, f.structure, f.theta, f.base_R,
                         s, np.ones(3), cov)
        if cand.cv is not None and not mean:
            model.std_scale = calibration_factor(data.Y - cand.cv,
                                                 model.predict_std(data.P))
        predictions = model.predict(data.P)
        ident = {"method": "constant-curvature segments with spring actuation, bounded "
                           "nonlinear least squares (trust-region reflective, then "
                           "Levenberg-Marquardt with the correction: scp/models/levmar.py) "
                           "with weak priors",
                 "parameters": int(f.theta.size),
                 "function_evaluations": f.nfev,
                 "start": {"length_factor": float(f.start[0]), "turn_rad": float(f.start[1])},
                 "residual_dof": int(f.residuals.size - f.theta.size),
                 "folds": ctx.n_folds}
        return Built(model, predictions, cand.cv, ident)

    def from_doc(self, doc: dict[str, Any], inputs: list, outputs: list, path: Any
                 ) -> PCCModel:
        return model_from_section(doc.get("pcc"), inputs, outputs, Path(path))

    @staticmethod
    def describe(doc: dict[str, Any]) -> dict[str, Any]:
        sec = doc.get("pcc")
        summary = sec.get("summary") if isinstance(sec, dict) else None
        return {"pcc": summary} if isinstance(summary, dict) else {}

    @staticmethod
    def describe_line(contents: dict[str, Any]) -> str:
        s = contents.get("pcc")
        if not isinstance(s, dict) or not isinstance(s.get("segments"), list):
            return ""
        try:
            lengths = "/".join(f"{float(g['rest_length']):.0f}" for g in s["segments"])
        except (KeyError, TypeError, ValueError):
            return ""
        cor = s.get("correction")
        cor = cor if isinstance(cor, dict) and cor.get("terms") else None
        return (f", {len(s['segments'])} segments, rest lengths {lengths} mm"
                + (f", configuration correction of degree {cor.get('degree')} and "
                   f"{cor.get('knots')} knots" if cor else ""))

    @staticmethod
    def describe_candidate(row: dict[str, Any]) -> str:
        seg = row.get("segments") or []
        cor = row.get("correction") or {}
        return (f"{len(seg)} segments ({'; '.join(','.join(g) for g in seg)}), "
                f"{row.get('parameters', '?')} parameters"
                + (f", correction (degree {cor.get('degree')}, {cor.get('knots')} knots)"
                   if isinstance(cor, dict) and any(cor.values()) else ""))


def model_from_section(sec: Any, inputs: list, outputs: list, path: Path) -> PCCModel:
    """The model of a file's ``pcc:`` section (one-line errors naming the field)."""
    from scp.artefacts import decode_array
    from scp.model import matrix

    if not isinstance(sec, dict):
        raise InputError(f"{path}: field 'pcc' must be a mapping")
    names = [c.name for c in inputs]
    if len(outputs) != 3:
        raise InputError(f"{path}: field 'outputs': kind pcc has three position outputs")
    raw = sec.get("segments")
    if not isinstance(raw, list) or not all(isinstance(g, list) and g for g in raw):
        raise InputError(f"{path}: field 'pcc.segments' must be a list of lists of input "
                         "names")
    seg = segment_indices([[str(n) for n in g] for g in raw], names,
                          f"{path}: field 'pcc.segments'")
    one = sec.get("one_sided")
    if not isinstance(one, list) or len(one) != len(names) or \
            not all(isinstance(v, bool) for v in one):
        raise InputError(f"{path}: field 'pcc.one_sided' must be {len(names)} true/false")
    coupling = sec.get("coupling", True)
    if not isinstance(coupling, bool):
        raise InputError(f"{path}: field 'pcc.coupling' must be true or false")
    width = sec.get("slack_width")
    if isinstance(width, bool) or not isinstance(width, int | float) or \
            not np.isfinite(width) or width < 0:
        raise InputError(f"{path}: field 'pcc.slack_width' must be a non-negative number")
    law = sec.get("stiffness", "sum")          # files written before the "exp" law
    if law not in act.STIFFNESS_LAWS:
        raise InputError(f"{path}: field 'pcc.stiffness' must be one of "
                         f"{', '.join(act.STIFFNESS_LAWS)}, got {law!r}")
    degree = []
    for key, largest in (("correction", act.CORRECTION_MAX), ("correction_knots",
                                                               act.KNOTS_MAX)):
        v = sec.get(key, 0)                    # files written before the correction
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= largest:
            raise InputError(f"{path}: field 'pcc.{key}' must be a whole number from 0 to "
                             f"{largest}, got {v!r}")
        degree.append(v)
    lo = tuple(c.min for c in inputs)
    hi = tuple(c.max for c in inputs)
    if not all(np.isfinite(lo)) or not all(np.isfinite(hi)):
        raise InputError(f"{path}: field 'inputs': kind pcc needs finite input limits")
    st = act.SpringStructure(seg, lo, hi, tuple(one), coupling, float(width), law, *degree)
    layout = act.SpringLayout(st)
    base_R = matrix(sec.get("base_rotation"), (3, 3), path, "pcc.base_rotation")
    if not np.allclose(base_R.T @ base_R, np.eye(3), atol=1e-6) or \
            np.linalg.det(base_R) < 0:
        raise InputError(f"{path}: field 'pcc.base_rotation' is not a rotation matrix")
    theta = matrix(sec.get("parameters"), (layout.size,), path, "pcc.parameters")
    if np.any(np.abs(theta) > 1e12):
        raise InputError(f"{path}: field 'pcc.parameters' has a value beyond 1e12")
    sd = scale = cov = None
    if "covariance" in sec:
        sd = matrix(sec.get("residual_std"), (3,), path, "pcc.residual_std")
        scale = matrix(sec.get("std_scale"), (3,), path, "pcc.std_scale")
        if np.any(sd < 0) or np.any(scale <= 0):
            raise InputError(f"{path}: field 'pcc.residual_std' / 'pcc.std_scale' must be "
                             "non-negative / positive")
        cov = decode_array(sec.get("covariance"), path, "pcc.covariance",
                           (layout.size, layout.size))
        if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0):
            raise InputError(f"{path}: field 'pcc.covariance' is not a covariance matrix")
    unknown = sorted(set(sec) - {"segments", "one_sided", "coupling", "slack_width",
                                 "stiffness", "correction", "correction_knots",
                                 "base_rotation", "parameters",
                                 "residual_std", "std_scale", "covariance", "summary"})
    if unknown:
        raise InputError(f"{path}: unknown field 'pcc.{unknown[0]}'")
    return PCCModel(inputs, outputs, st, theta, base_R, sd, scale, cov)


KIND = PCCKind()
