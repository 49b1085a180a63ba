"""The simulated rig: a two-segment pneumatic arm with regulators, structure and tracker.

:class:`SimRig` implements the :class:`scp.rig.base.Rig` protocol on a virtual clock, so
hours of rig time run in seconds, and it is seeded, so the same seed and the same commands
give the same samples. Everything it does is set in the ``sim:`` section of the rig config
(``configs/rigs/sim.yaml`` documents every parameter and its source); see
:func:`SimParams.from_section`.

Signal chain (docs/simulator.md), per muscle and per sample:

1. regulator: the set-point takes effect after a dead time (about 44 ms), then the muscle
   pressure follows it as a first-order lag (about 50 ms inflating, slower deflating),
   evaluated in closed form between events;
2. hysteresis: a play operator of width ``w`` (about 20 kPa): the effective pressure ``y``
   stays within ``[p, p + w]``, so it equals ``p`` on the loading branch and lags by up to
   ``w`` on unloading;
3. quasi-static target: the equilibrium configuration for ``y``
   (:func:`scp.rig.physics.equilibrium_configs`), solved at the samples where ``y`` moved by
   more than ``equilibrium_tol_kpa`` (and where motion starts and ends) and interpolated in
   between; the pressure path is deterministic until the next command, so a whole transient
   is solved in one batch (look-ahead), whatever the size of the reads;
4. structure: the configuration follows that target through a fast first-order settling
   (``tau_fast_s``) plus a slow creep (``creep_fraction`` of the motion, ``tau_creep_s``);
5. tracker: the pose of each segment tip in the tracker frame, plus a smooth static
   distortion (< 1 mm), a jump zone near the field's symmetry axis (readings jump by several
   mm in episodes), a random-walk zero drift (and an optional linear drift), and Gaussian
   noise on positions and angles.

Ground truth for tests: :meth:`SimRig.true_pose` (noise-free pose now) and
:meth:`SimRig.equilibrium` (noise-free quasi-static pose on the loading branch).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scp.artefacts import as_float
from scp.errors import InputError, RigFault
from scp.rig import physics
from scp.rig.base import Samples
from scp.rig.physics import ArmParams, ForceMap


# ---------------------------------------------------------------- parameters
@dataclass(frozen=True)
class RegulatorParams:
    """Proportional pressure regulators (FESTO VEAB class, < 20 ms response; the pneumatic
    line and muscle volume add a dead time and lag: docs/simulator.md)."""

    dead_time_s: float = 0.044
    tau_inflate_s: float = 0.05
    tau_deflate_s: float = 0.12


@dataclass(frozen=True)
class StructureParams:
    """Structural settling, creep and hysteresis of the arm."""

    tau_fast_s: float = 0.185
    tau_creep_s: float = 0.7
    creep_fraction: float = 0.03
    hysteresis_width_kpa: float = 25.0
    equilibrium_tol_kpa: float = 0.5


@dataclass(frozen=True)
class TrackerParams:
    """Electromagnetic tracker (Polhemus Viper class)."""

    rate_hz: float = 100.0
    noise_mm: float = 0.2
    noise_deg: float = 0.05
    distortion_mm: float = 0.6
    distortion_wavelength_mm: float = 600.0
    distortion_seed: int = 7
    jump_axis_xy_mm: tuple[float, float] = (0.0, 0.0)
    jump_zone_radius_mm: float = 40.0
    jump_rate_hz: float = 0.5
    jump_duration_s: float = 0.4
    jump_mm: float = 6.0
    drift_mm_per_sqrt_s: float = 0.002
    drift_deg_per_sqrt_s: float = 0.0005
    drift_rate_mm_per_s: float = 0.0
    drift_rate_deg_per_s: float = 0.0
    silent: bool = False


@dataclass(frozen=True)
class SimParams:
    arm: ArmParams = field(default_factory=ArmParams)
    regulator: RegulatorParams = field(default_factory=RegulatorParams)
    structure: StructureParams = field(default_factory=StructureParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    seed: int = 0

    @classmethod
    def from_section(cls, section: dict[str, Any] | None, path: str | Path = "<sim>") -> SimParams:
        """Build the parameters from a rig config's ``sim:`` mapping (missing keys take the
        defaults). Unknown keys and bad values raise InputError naming file and field."""
        section = dict(section or {})
        known = {"seed", "arm", "muscle", "regulator", "structure", "tracker"}
        for key in section:
            if key not in known:
                raise InputError(f"{path}: field 'sim.{key}' is unknown "
                                 f"(known: {', '.join(sorted(known))})")
        muscle = _mapping(section.get("muscle"), path, "sim.muscle")
        table = _mapping(muscle.pop("table", None), path, "sim.muscle.table")
        arm_doc = _mapping(section.get("arm"), path, "sim.arm")
        arm = _build(ArmParams, arm_doc, path, "sim.arm", skip={"force_map"})
        fm_doc = dict(muscle)
        for key in ("pressures_kpa", "contraction_pct", "force_n", "free_contraction_pct"):
            if key in table:
                fm_doc[key] = table[key]
        fm = _build_force_map(fm_doc, path, arm.muscle_rest_length_mm)
        arm = dataclasses.replace(arm, force_map=fm)
        reg = _build(RegulatorParams, _mapping(section.get("regulator"), path, "sim.regulator"),
                     path, "sim.regulator")
        st = _build(StructureParams, _mapping(section.get("structure"), path, "sim.structure"),
                    path, "sim.structure")
        tr = _build(TrackerParams, _mapping(section.get("tracker"), path, "sim.tracker"),
                    path, "sim.tracker")
        seed = section.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(f"{path}: field 'sim.seed' must be a non-negative integer, "
                             f"got {seed!r}")
        return cls(arm=arm, regulator=reg, structure=st, tracker=tr, seed=seed)


_POSITIVE = {
    "segment_length_mm", "muscle_radius_mm", "muscle_rest_length_mm", "bending_stiffness_nmm2",
    "axial_stiffness_n_per_mm", "tau_inflate_s", "tau_deflate_s", "tau_fast_s", "tau_creep_s",
    "rate_hz", "distortion_wavelength_mm", "jump_duration_s", "equilibrium_tol_kpa",
}
_CHOICES = {"mounting": ("hanging", "upright")}
_FRACTION = {"creep_fraction"}
_NONNEG_LISTS = {"plate_mass_kg"}


def _mapping(value: Any, path: str | Path, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise InputError(f"{path}: field '{where}' must be a mapping")
    return dict(value)


def _build(cls: Any, doc: dict[str, Any], path: str | Path, where: str,
           skip: set[str] | None = None) -> Any:
    """Instantiate dataclass ``cls`` from ``doc``, converting by the defaults' types."""
    defaults = cls()
    names = {f.name for f in dataclasses.fields(cls)} - (skip or set())
    kwargs: dict[str, Any] = {}
    for key, value in doc.items():
        name = f"{where}.{key}"
        if key not in names:
            raise InputError(f"{path}: field '{name}' is unknown")
        default = getattr(defaults, key)
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise InputError(f"{path}: field '{name}' must be true or false, got {value!r}")
            kwargs[key] = value
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise InputError(f"{path}: field '{name}' must be a non-negative integer, "
                                 f"got {value!r}")
            kwargs[key] = value
        elif isinstance(default, float):
            v = as_float(value, path, name)
            if key in _POSITIVE and v <= 0:
                raise InputError(f"{path}: field '{name}' must be positive, got {value!r}")
            if key not in _POSITIVE and v < 0 and not key.startswith("drift_rate"):
                raise InputError(f"{path}: field '{name}' must not be negative, got {value!r}")
            if key in _FRACTION and v > 1:
                raise InputError(f"{path}: field '{name}' must be between 0 and 1, got {value!r}")
            kwargs[key] = v
        elif isinstance(default, tuple):
            if not isinstance(value, list) or len(value) != len(default):
                raise InputError(f"{path}: field '{name}' must be a list of {len(default)} "
                                 "numbers")
            kwargs[key] = tuple(as_float(v, path, f"{name}[{i}]") for i, v in enumerate(value))
            if key in _NONNEG_LISTS and min(kwargs[key]) < 0:
                raise InputError(f"{path}: field '{name}' must not be negative")
        elif isinstance(default, str):
            if key in _CHOICES and value not in _CHOICES[key]:
                raise InputError(f"{path}: field '{name}' is {value!r}; one of "
                                 f"{', '.join(_CHOICES[key])}")
            kwargs[key] = str(value)
    return cls(**kwargs)


def _build_force_map(doc: dict[str, Any], path: str | Path, rest_length_mm: float) -> ForceMap:
    known = {"threshold_kpa", "passive_stretch_n_per_mm", "pressures_kpa", "contraction_pct",
             "force_n", "free_contraction_pct"}
    kwargs: dict[str, Any] = {"rest_length_mm": rest_length_mm}
    for key, value in doc.items():
        name = f"sim.muscle.{key}" if key in ("threshold_kpa", "passive_stretch_n_per_mm") \
            else f"sim.muscle.table.{key}"
        if key not in known:
            raise InputError(f"{path}: field 'sim.muscle.{key}' is unknown")
        if key in ("threshold_kpa", "passive_stretch_n_per_mm"):
            v = as_float(value, path, name)
            if v < 0:
                raise InputError(f"{path}: field '{name}' must not be negative")
            kwargs[key] = v
        elif key == "force_n":
            if not isinstance(value, list) or not all(isinstance(r, list) for r in value):
                raise InputError(f"{path}: field '{name}' must be a list of rows")
            kwargs[key] = tuple(tuple(as_float(v, path, f"{name}[{i}][{j}]")
                                      for j, v in enumerate(r)) for i, r in enumerate(value))
        else:
            if not isinstance(value, list) or not value:
                raise InputError(f"{path}: field '{name}' must be a list of numbers")
            kwargs[key] = tuple(as_float(v, path, f"{name}[{i}]") for i, v in enumerate(value))
    try:
        return ForceMap(**kwargs)
    except ValueError as exc:
        raise InputError(f"{path}: field 'sim.muscle.table': {exc}") from None


def _deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


# ---------------------------------------------------------------- the rig
#: how far ahead (s) the simulator solves the equilibria of a pressure transient at once
LOOKAHEAD_S = 3.0

class SimRig:
    """A seeded simulated two-segment pneumatic arm on a virtual clock (Rig protocol)."""

    #: the seed of its noise may be given when it is opened (scp.rig.config.open_rig)
    accepts_seed = True

    n_actuators = 6

    @property
    def ground_truth(self) -> SimRig:
        """The simulator knows its noise-free state (the Rig protocol's optional
        capability, scp/rig/base.py): :meth:`equilibrium` and :meth:`true_pose`."""
        return self

    def __init__(self, params: SimParams | None = None, *, actuators: list[str] | None = None,
                 sensors: list[str] | None = None, identity: dict[str, Any] | None = None,
                 seed: int | None = None):
        self.params = params or SimParams()
        self.actuators = list(actuators or [f"p{i + 1}" for i in range(6)])
        self.sensors = list(sensors or ["tip1", "tip2"])
        if len(self.actuators) != 6:
            raise InputError(f"sim rig: needs 6 actuators (two segments of three muscles), "
                             f"got {len(self.actuators)}")
        if len(self.sensors) not in (1, 2):
            raise InputError("sim rig: needs 1 or 2 sensors (the tips of segments 1 and 2; "
                             "a single sensor is the manipulator tip)")
        # which of the two physical tips each sensor reads; the last sensor is the arm's tip
        self._sensor_tips = [1] if len(self.sensors) == 1 else [0, 1]
        self.identity = dict(identity or {"name": "sim", "kind": "sim",
                                          "actuators": self.actuators, "sensors": self.sensors})
        self.seed = self.params.seed if seed is None else int(seed)
        self._rng = np.random.default_rng(self.seed)
        tr = self.params.tracker
        self.rate_hz = float(tr.rate_hz)
        self._dt = 1.0 / self.rate_hz
        # distortion field: fixed by the environment (distortion_seed), not by the run seed
        drng = np.random.default_rng(tr.distortion_seed)
        self._dist_k = drng.normal(size=(3, 3))
        self._dist_k *= (2 * math.pi / tr.distortion_wavelength_mm) / np.linalg.norm(
            self._dist_k, axis=1, keepdims=True)
        self._dist_phase = drng.uniform(0, 2 * math.pi, 3)
        self._dist_kt = np.ascontiguousarray(self._dist_k.T)
        self._closed = False
        self._reset_state()

    # ------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, cfg: Any, seed: int | None = None, **overrides: Any) -> SimRig:
        """The rig a config describes (``RigConfig`` from scp.rig.config).

        ``overrides`` are merged into the ``sim:`` section before it is read, e.g.
        ``tracker={"noise_mm": 2.0}`` or ``structure={"tau_fast_s": 0.3}``; ``seed`` replaces
        ``sim.seed``.
        """
        section = cfg.section if isinstance(cfg.section, dict) else {}
        if overrides:
            section = _deep_merge(section, overrides)
        params = SimParams.from_section(section, cfg.path)
        return cls(params, actuators=list(cfg.actuators), sensors=list(cfg.sensors),
                   identity=cfg.identity, seed=seed)

    def _reset_state(self) -> None:
        arm = self.params.arm
        self._t = 0.0  # rig clock (s)
        self._k = 0  # index of the last sample emitted; samples sit at k / rate
        self._p = np.zeros(6)  # regulator (muscle) pressure at _t_state
        self._y = np.zeros(6)  # play-operator output at _t_state
        self._target = np.zeros(6)  # set-point the regulators follow now
        self._setpoint = np.zeros(6)  # last commanded set-point
        self._pending: list[tuple[float, np.ndarray]] = []  # (time effective, set-point)
        self._t_state = 0.0
        q0, _ = physics.equilibrium_configs(np.zeros((1, 6)), arm)
        self._q_eq = q0[0].copy()  # equilibrium for _y
        self._y_eq = self._y.copy()
        self._x_fast = self._q_eq.copy()
        self._x_creep = self._q_eq.copy()
        ns = len(self.sensors)
        self._drift = np.zeros((ns, 6))
        self._jump_end = np.full(ns, -np.inf)
        self._jump_offset = np.zeros((ns, 3))
        self._cache: tuple[int, np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------ Rig protocol
    def now(self) -> float:
        return self._t

    def command(self, pressures_kpa: np.ndarray) -> None:
        """Set the regulator set-points (kPa); they act after the regulator dead time."""
        p = np.asarray(pressures_kpa, dtype=float).reshape(-1)
        if p.shape != (6,) or not np.all(np.isfinite(p)) or np.any(p < 0):
            raise RigFault(f"sim rig: bad pressure command {p!r}")
        self._setpoint = p.copy()
        self._sync_anchor(self._k)  # the pressure path changes: drop the look-ahead
        self._cache = None
        self._pending.append((self._t + self.params.regulator.dead_time_s, p.copy()))

    def vent(self) -> None:
        self.command(np.zeros(6))

    def close(self) -> None:
        self._closed = True

    def read(self, duration_s: float) -> Samples:
        """Advance the virtual clock by ``duration_s`` and return the tracker samples of that
        interval (at ``rate_hz``). Raises RigFault if the tracker is configured silent."""
        duration_s = float(duration_s)
        if not math.isfinite(duration_s) or duration_s < 0:
            raise RigFault(f"sim rig: cannot read for {duration_s} s")
        t_end = self._t + duration_s
        k_end = int(math.floor(t_end * self.rate_hz + 1e-9))
        ks = np.arange(self._k + 1, k_end + 1)
        times = ks / self.rate_hz
        self._t = t_end
        self._k = max(self._k, k_end)
        if times.size == 0:
            self._advance_pressure(np.zeros(0), t_end)
            if self.params.tracker.silent:
                raise RigFault("sim rig: tracker is silent (no samples)")
            return Samples.empty(len(self.sensors))
        y = self._advance_pressure(times, t_end)
        q = self._structure(ks, y)
        R, x = physics.chain_poses(q, self.params.arm)
        R = R[:, self._sensor_tips]
        x = x[:, self._sensor_tips]
        if self.params.tracker.silent:
            raise RigFault("sim rig: tracker is silent (no samples in "
                           f"{duration_s:g} s from {', '.join(self.sensors)})")
        pose = self._tracker(times, x, physics.euler_zyx_deg(R))
        return Samples(times, pose)

    # ------------------------------------------------------------ ground truth
    def true_pose(self) -> np.ndarray:
        """Noise-free pose (n_sensors, 6) at the last sample: no tracker artefacts at all."""
        q = self._q_now()
        return physics.poses_from_configs(q[None], self.params.arm)[0][self._sensor_tips]

    def equilibrium(self, pressures_kpa: Any) -> np.ndarray:
        """Noise-free quasi-static pose on the loading branch: (n_sensors, 6) for one pressure
        vector, (N, n_sensors, 6) for N of them."""
        P = np.asarray(pressures_kpa, dtype=float)
        one = P.ndim == 1
        poses = physics.equilibrium_poses(np.atleast_2d(P), self.params.arm)
        poses = poses[:, self._sensor_tips]
        return poses[0] if one else poses

    def pressures(self) -> np.ndarray:
        """Muscle pressures (kPa) at the last processed time (after dead time and lag)."""
        return self._p.copy()

    @property
    def setpoint(self) -> np.ndarray:
        return self._setpoint.copy()

    def _q_now(self) -> np.ndarray:
        cf = self.params.structure.creep_fraction
        return (1.0 - cf) * self._x_fast + cf * self._x_creep

    # ------------------------------------------------------------ dynamics
    def _advance_pressure(self, times: np.ndarray, t_end: float) -> np.ndarray:
        """Play-operator output at ``times`` (k, 6); the regulator state moves to t_end."""
        out, state = self._pressure_path(times, t_end, self._pressure_state())
        self._t_state, self._p, self._y, self._target, self._pending = state
        return out

    def _pressure_state(self) -> tuple:
        return (self._t_state, self._p, self._y, self._target, list(self._pending))

    def _pressure_path(self, times: np.ndarray, t_end: float, state: tuple
                       ) -> tuple[np.ndarray, tuple]:
        """Regulator pressure -> play operator output at ``times`` from ``state`` (pure).

        Between set-point events each muscle's pressure relaxes exponentially (inflating or
        deflating time constant) and, being monotone there, the play operator's output is
        ``clip(y0, p, p + w)`` in closed form.
        """
        reg = self.params.regulator
        w = self.params.structure.hysteresis_width_kpa
        out = np.empty((times.size, 6))
        t0, p0, y0, target, pending = state
        pending = sorted(pending, key=lambda e: e[0])
        events = [e for e in pending if e[0] <= t_end]
        rest = [e for e in pending if e[0] > t_end]
        bounds = [ev[0] for ev in events] + [t_end]
        targets = [target] + [ev[1] for ev in events]
        start = 0
        last = len(bounds) - 1
        for n, (b, tgt) in enumerate(zip(bounds, targets, strict=True)):
            # the last piece takes every remaining sample (a sample time may exceed t_end
            # by rounding of the accumulated clock)
            stop = times.size if n == last else int(np.searchsorted(times, b, side="right"))
            tau = np.where(tgt >= p0, reg.tau_inflate_s, reg.tau_deflate_s)
            seg_t = times[start:stop]
            if seg_t.size:
                p = _lag(p0, tgt, seg_t[:, None] - t0, tau)
                out[start:stop] = np.minimum(np.maximum(y0, p), p + w)  # clip
            pb = _lag(p0, tgt, np.array([[b - t0]]), tau)[0]
            y0 = np.minimum(np.maximum(y0, pb), pb + w)
            p0, t0 = pb, b
            target = tgt
            start = stop
        return out, (t0, p0, y0, target, rest)

    def _sync_anchor(self, k: int) -> None:
        """Make the equilibrium anchor the one at sample ``k`` from the look-ahead cache."""
        if self._cache is None:
            return
        k0, ys, qs = self._cache
        i = k - k0
        if 0 <= i < len(ys):
            self._y_eq = ys[i].copy()
            self._q_eq = qs[i].copy()

    def _targets(self, ks: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Quasi-static target configurations (k, 2, 3) for the samples ``ks``.

        Equilibria are solved at the samples where the effective pressure has moved by
        ``equilibrium_tol_kpa`` since the last solved one and interpolated in between. The
        pressure path is deterministic until the next command, so the targets are solved
        for a look-ahead of ``LOOKAHEAD_S`` in one batch and cached; a command drops them.
        """
        c = self._cache
        if c is not None and ks[0] >= c[0] and ks[-1] < c[0] + len(c[1]):
            return c[2][ks - c[0]]
        self._sync_anchor(int(ks[0]) - 1)
        extra = np.arange(ks[-1] + 1, ks[-1] + 1 + int(math.ceil(LOOKAHEAD_S * self.rate_hz)))
        y_extra, _ = self._pressure_path(extra / self.rate_hz, extra[-1] / self.rate_hz,
                                         self._pressure_state())
        y_all = np.vstack([y, y_extra])
        n = y_all.shape[0]
        ya = np.vstack([self._y_eq[None], y_all])
        moved = np.abs(np.diff(ya, axis=0)).max(axis=1)
        path = np.concatenate([[0.0], np.cumsum(moved)])
        if path[-1] == 0.0:
            q_all = np.broadcast_to(self._q_eq, (n, 2, 3)).copy()
        else:
            bins = np.floor(path / self.params.structure.equilibrium_tol_kpa)
            sel = np.flatnonzero(np.diff(bins) != 0) + 1
            # also anchor the start and the end of every run of motion, so that nothing
            # moves before the pressure does (dead time) and every run ends exact
            moving = moved > 0
            before = np.concatenate([[False], moving[:-1]])
            after = np.concatenate([moving[1:], [False]])
            starts = np.flatnonzero(moving & ~before)  # the last still sample, in ya
            ends = np.flatnonzero(moving & ~after) + 1
            sel = np.union1d(sel, np.concatenate([starts[starts > 0], ends]))
            q_sel, _ = physics.equilibrium_configs(
                ya[sel], self.params.arm, q0=np.broadcast_to(self._q_eq, (sel.size, 2, 3)))
            anchors = np.concatenate([[0], sel])
            qa = np.concatenate([self._q_eq[None], q_sel]).reshape(anchors.size, 6)
            idx = np.arange(1, n + 1)
            q_all = np.empty((n, 6))
            for col in range(6):
                q_all[:, col] = np.interp(idx, anchors, qa[:, col])
            q_all = q_all.reshape(n, 2, 3)
        self._cache = (int(ks[0]), y_all, q_all)
        return q_all[: ks.size]

    def _structure(self, ks: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Configurations (k, 2, 3) at the samples: equilibrium targets for the effective
        pressures ``y`` (k, 6), then fast settling and slow creep."""
        st = self.params.structure
        k = y.shape[0]
        u = self._targets(ks, y)
        cf = st.creep_fraction
        flat_u = np.ascontiguousarray(u).reshape(k, 6)
        out = np.zeros((k, 6))
        for tau, attr, weight in ((st.tau_fast_s, "_x_fast", 1.0 - cf),
                                  (st.tau_creep_s, "_x_creep", cf)):
            xs = first_order_response(flat_u, getattr(self, attr).reshape(6),
                                      math.exp(-self._dt / tau))
            setattr(self, attr, xs[-1].reshape(2, 3).copy())
            out += weight * xs
        return out.reshape(k, 2, 3)

    # ------------------------------------------------------------ tracker
    def _tracker(self, times: np.ndarray, x: np.ndarray, ang: np.ndarray) -> np.ndarray:
        """Tracker readings (k, ns, 6) for true positions x (k, ns, 3) and angles (k, ns, 3)."""
        tr = self.params.tracker
        rng = self._rng
        k, ns = x.shape[0], x.shape[1]
        # smooth static distortion of the field: each axis a plane wave, |d| <= distortion_mm
        amp = tr.distortion_mm / math.sqrt(3.0)
        phase = (x.reshape(-1, 3) @ self._dist_kt).reshape(x.shape)  # x @ k.T, as one GEMM
        dist = amp * np.sin(phase + self._dist_phase)
        meas = np.concatenate([x + dist, ang], axis=-1)
        # jump zone near the field's symmetry axis: readings jump in episodes
        if tr.jump_rate_hz > 0 and tr.jump_mm > 0:
            axis = np.asarray(tr.jump_axis_xy_mm)
            r = np.hypot(x[..., 0] - axis[0], x[..., 1] - axis[1])
            in_zone = r < tr.jump_zone_radius_mm
            p_start = 1.0 - math.exp(-tr.jump_rate_hz * self._dt)
            starts = in_zone & (rng.random((k, ns)) < p_start)
            jumped = np.zeros((k, ns), bool)
            offsets = np.zeros((k, ns, 3))
            for s in range(ns):
                cont = times < self._jump_end[s]
                jumped[cont, s] = True
                offsets[cont, s] = self._jump_offset[s]
                for i in np.flatnonzero(starts[:, s]):
                    if jumped[i, s]:
                        continue
                    dur = rng.exponential(tr.jump_duration_s)
                    v = rng.normal(size=3)
                    v *= tr.jump_mm * rng.uniform(0.7, 1.3) / np.linalg.norm(v)
                    span = (times >= times[i]) & (times < times[i] + dur)
                    jumped[span, s] = True
                    offsets[span, s] = v
                    self._jump_end[s] = times[i] + dur
                    self._jump_offset[s] = v
            jumped &= in_zone
            meas[..., :3] += np.where(jumped[..., None], offsets, 0.0)
        # zero drift: random walk plus an optional linear drift
        sd = np.array([tr.drift_mm_per_sqrt_s] * 3 + [tr.drift_deg_per_sqrt_s] * 3)
        steps = rng.normal(size=(k, ns, 6)) * (sd * math.sqrt(self._dt))
        walk = self._drift + np.cumsum(steps, axis=0)
        self._drift = walk[-1].copy()
        rate = np.array([tr.drift_rate_mm_per_s] * 3 + [tr.drift_rate_deg_per_s] * 3)
        meas += walk + times[:, None, None] * rate
        # white measurement noise
        sigma = np.array([tr.noise_mm] * 3 + [tr.noise_deg] * 3)
        meas += rng.normal(size=(k, ns, 6)) * sigma
        meas[..., 3:] = (meas[..., 3:] + 180.0) % 360.0 - 180.0
        return meas


def first_order_response(u: np.ndarray, x0: np.ndarray, a: float) -> np.ndarray:
    """x_k = a x_{k-1} + (1 - a) u_k for k = 1..n (u: (n, m), x0: (m,)), vectorised.

    Closed form within chunks short enough that a^-j stays small:
    x_k = a^k (x0 + (1 - a) sum_{j<=k} a^-j u_j).
    """
    n = u.shape[0]
    out = np.empty_like(u, dtype=float)
    chunk = max(1, int(20.0 / max(-math.log(a), 1e-12))) if a > 0 else 1
    x = np.asarray(x0, float)
    for start in range(0, n, chunk):
        seg = u[start:start + chunk]
        j = np.arange(1, seg.shape[0] + 1)[:, None]
        if a > 0:
            apow = a ** j
            xs = apow * (x + (1.0 - a) * np.cumsum(seg / apow, axis=0))
        else:
            xs = seg.astype(float)
        out[start:start + chunk] = xs
        x = xs[-1]
    return out


def _lag(p0: np.ndarray, target: np.ndarray, dt: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """First-order approach of p0 to target after dt (closed form), snapped within 0.01 kPa."""
    p = target + (p0 - target) * np.exp(-np.maximum(dt, 0.0) / tau)
    return np.where(np.abs(p - target) < 0.01, target, p)
