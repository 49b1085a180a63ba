"""The closed loop itself (the package docstring, scp/reach/__init__.py, describes it):
:func:`reach` runs every target's loop (:class:`_Target`: start, correct, restart,
classify) on what the run shares (:class:`_Run`: bounds, solvers, settle spec, the log of
measured set-points), with the steps of scp/reach/steps.py; :func:`hold` keeps a set-point.

numpy only at module level; no click, no rich: progress goes through ``on_progress``."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.errors import RigFault
from scp.reach.options import ReachOptions, check_points, check_targets
from scp.reach.result import ReachIteration, ReachProgress, ReachResult, TargetReach
from scp.reach.steps import (
    box_step,
    broyden_update,
    gain_fit,
    gain_update,
    local_fit,
    model_step,
    secant_jacobian,
)


@dataclass
class _Loop:
    """The state of one target's loop."""

    p_best: np.ndarray
    x_best: np.ndarray
    e_best: float
    p_cur: np.ndarray                # the set-point the rig holds now
    D: np.ndarray                    # Broyden correction of the model's Jacobian (Eq. R2)
    x_cmd: np.ndarray                # the shifted target (method "shift")
    trust: float
    G: np.ndarray                    # output-space gain learnt from the steps (Eq. R4)
    floor: bool                      # corrections keep every pressure at the start's floor
    # squared errors with which the input-space correction (D) and the output-space gain
    # (G) predicted the measured steps before they were updated from them
    sse: np.ndarray


# ---------------------------------------------------------------- the run
class _Run:
    """What every target's loop shares, resolved before the rig moves: the bounds, the
    solvers, the settle spec, the open-loop solutions; and the log of measured set-points."""

    def __init__(self, rig: Any, calibration: Any, model: Any, T: np.ndarray,
                 names: list[str], opts: ReachOptions, settle: Any, solutions: Any,
                 on_progress: Callable[[ReachProgress], None] | None) -> None:
        from scp.acquire.measure import TruthReference
        from scp.validate import check_model_fits_rig, output_pose_index

        self.rig, self.model, self.T, self.names, self.opts = rig, model, T, names, opts
        self.on_progress = on_progress
        calibration.check_rig(rig)
        self.out_idx = output_pose_index(model)
        self.lo, self.hi = check_model_fits_rig(model, rig.actuators, rig.p_min, rig.p_max)
        self.solver = self._solver(self.lo)
        self.settle = self._resolve_settle(settle, calibration)
        self.sol = solutions if solutions is not None else self.solver.solve(T, opts.mode)
        self.truth_ref = TruthReference(rig, self.out_idx)
        self.tip = len(rig.sensors) - 1
        self.zero = calibration.zero
        self.m, self.n = len(model.outputs), len(model.inputs)
        self.rows: list[ReachIteration] = []
        self.prior = (np.zeros((0, self.n)), np.zeros((0, self.m)))   # reach(points=...)
        self.floor_solver = None
        self.floor = self.lo + opts.restart_floor * (self.hi - self.lo)
        if opts.restarts or opts.start_floor:
            self.floor_solver = self._solver(self.floor)

    def _solver(self, lo: np.ndarray) -> Any:
        """The model's open-loop solver with lower bounds ``lo`` (upper: the rig's)."""
        from scp.solve import solver_for

        def by_name(v: np.ndarray) -> dict[str, float]:
            return {c.name: float(x) for c, x in zip(self.model.inputs, v, strict=True)}

        return solver_for(self.model, by_name(lo), by_name(self.hi))

    def _resolve_settle(self, settle: Any, calibration: Any) -> Any:
        from scp.acquire.plan import SettleSpec
        from scp.acquire.runner import resolve_settle

        if settle is None:
            settle = SettleSpec()
        tip_only = None if settle.sensors == "all" else np.array([len(self.rig.sensors) - 1])
        return resolve_settle(settle, calibration.std, calibration.rate_hz, tip_only)

    @property
    def other_solver(self) -> Any:
        """The solver a restart starts from: the other of the two."""
        other = self.solver if self.opts.start_floor else self.floor_solver
        assert other is not None
        return other

    def solve(self, solver: Any, x: np.ndarray) -> np.ndarray:
        """``solver``'s pressures for the target ``x``, inside the bounds."""
        p = solver.solve(x[None], self.opts.mode).pressures[0]
        return np.clip(np.asarray(p, dtype=float), self.lo, self.hi)

    def jacobian(self, p: np.ndarray, D: np.ndarray, G: np.ndarray | None = None
                 ) -> np.ndarray:
        """The model's Jacobian at ``p``, mapped by the output-space gain ``G`` (none: the
        identity), plus the learnt correction ``D``."""
        J = secant_jacobian(self.model, p, self.lo, self.hi, self.opts.jacobian_kpa)
        return (J if G is None else G @ J) + D

    def measure(self, i: int, it: int, p: np.ndarray, vent: bool, step: float, trust: float,
                predicted: float | None) -> ReachIteration:
        """Approach ``p``, settle, measure until clean; log and return the row."""
        from scp.acquire.measure import approach, measure_until_clean

        rig = self.rig
        m0, rig_s = approach(rig, self.zero, self.settle, p, vent=vent)
        t0 = rig.now()
        mm, dropped = measure_until_clean(rig, self.zero, self.settle, m0, self.opts.remeasure)
        rig_s += float(rig.now() - t0)
        x = mm.mean[self.tip][self.out_idx] if mm.clean else None
        err = float(np.linalg.norm(x - self.T[i])) if x is not None else math.nan
        sent = m0.sent if m0.sent is not None else p
        tr = self.truth_ref.at(sent)
        terr = None if tr is None else float(np.linalg.norm(tr - self.T[i]))
        row = ReachIteration(i, self.names[i], it, p.copy(), x, err, tr, terr, rig_s, vent,
                             dropped, mm.clean, False, step, trust, predicted,
                             mm.mean[self.tip].copy() if mm.clean else None,
                             mm.wstd[self.tip].copy() if mm.clean else None,
                             int(mm.n_window) if mm.clean else 0, float(rig.now()),
                             sent.copy())
        self.rows.append(row)
        return row

    def measured(self, target: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Every clean equilibrium measured in this run so far, for any target and with
        the prior ``points`` (``target``: that target's only): the set-points (N, n) and
        the tip positions (N, m) in the model's outputs."""
        rows = [r for r in self.rows if r.clean and target in (None, r.target)]
        P = np.array([r.applied for r in rows], dtype=float).reshape(-1, self.n)
        X = np.array([r.measured for r in rows], dtype=float).reshape(-1, self.m)
        if target is not None:
            return P, X
        return np.vstack([self.prior[0], P]), np.vstack([self.prior[1], X])

    def progress(self, i: int, it: int, err: float, done: bool,
                 status: str | None = None) -> None:
        if self.on_progress is not None:
            self.on_progress(ReachProgress(i, len(self.T), self.names[i], it, err, done,
                                           status))

    def result(self, outcomes: list[TargetReach], requested: int | None = None
               ) -> ReachResult:
        """The result of the finished targets ``outcomes``; ``requested``: the run was
        stopped with that many targets asked for (the rows of an unfinished target are
        left out, the summary says ``interrupted``)."""
        o = self.opts
        done = {t.index for t in outcomes}
        extra = {} if requested is None else {"interrupted": True,
                                              "targets_requested": int(requested)}
        return ReachResult(outcomes, [r for r in self.rows if r.target in done], o.method,
                           o.approach, float(o.tol_mm), int(o.max_iter), float(o.step_kpa),
                           [c.column for c in self.model.outputs],
                           [c.column for c in self.model.inputs], self.truth_ref.available,
                           extra)


@dataclass
class _Step:
    """A proposed set-point: the step to it from the best point and what it predicts."""

    p_new: np.ndarray
    step: float                      # max |p_new - p_best|
    predicted: float | None          # the error the step's model predicts (None: a restart)
    vent: bool                       # approach it from a vent
    x_cmd: np.ndarray                # the shifted target it was solved for (method shift)
    J: np.ndarray                    # the corrected Jacobian at the best point
    e: np.ndarray                    # the error at the best point, x* - x_best
    e_best: float                    # its norm as measured
    linear: float | None = None      # the error J's linear model predicts after the step

    @property
    def blocked(self) -> bool:
        """No step, or none that the model (through its curvature) nor the linear model of
        the corrected Jacobian at the best point expects to help: a step the bounds do not
        block for the linear model is measured (the rig's answer decides, and teaches)."""
        def hopeless(v: float | None) -> bool:
            return v is not None and v > _HOPELESS * self.e_best

        return self.step < 1e-3 or (hopeless(self.predicted)
                                    and (self.linear is None or hopeless(self.linear)))


_HOPELESS = 0.95     # a step predicted to leave more than this of the error does not help
_BLOCKED = "the step is blocked: no step within the bounds is predicted to reduce the error"
_NO_PROGRESS = ("no progress: {n} steps in a row did not reduce the measured error "
                "(by 5 % or 0.02 mm)")


class _Target:
    """One target's loop: start, correct, restart, classify (module docstring)."""

    first: ReachIteration            # the open-loop start's measurement
    best: ReachIteration             # the best measured point over all starts
    st: _Loop                        # the state of the current start's loop

    def __init__(self, run: _Run, i: int) -> None:
        self.run, self.i, self.opts = run, i, run.opts
        self.x_star = run.T[i]
        self.status, self.reason = self._max_iter()
        self.rejected = 0                # steps in a row without progress
        self.corrections = 0
        self.restarts_left = self.opts.restarts
        self.restart_next = False
        self.rig_s = 0.0

    def _max_iter(self) -> tuple[str, str]:
        return "max-iter", f"{self.opts.max_iter} corrections made"

    def reach(self) -> TargetReach:
        """The whole loop of this target; its outcome."""
        run, i = self.run, self.i
        p0 = np.clip(np.asarray(run.sol.pressures[i], dtype=float), run.lo, run.hi)
        if self.opts.start_floor and run.floor_solver is not None:
            p0 = run.solve(run.floor_solver, self.x_star)
        first = run.measure(i, 0, p0, True, 0.0, self.opts.step_kpa, None)
        run.progress(i, 0, first.error_mm, False)
        self.rig_s = first.rig_s
        if not first.clean:
            return self._unmeasurable(first, p0)
        first.accepted = True
        self.first = self.best = first
        self.st = self._fresh(p0, first, floored=self.opts.start_floor)
        self._rebase()
        while self.corrections < self.opts.max_iter and self.best.error_mm > self.opts.tol_mm:
            if not self._iteration():
                break
        return self._finish()

    def _fresh(self, p: np.ndarray, row: ReachIteration, floored: bool = True) -> _Loop:
        """A loop state starting at the measured point ``row`` (no learnt correction);
        ``floored``: it is the floored start, whose floor the corrections keep."""
        x, m, o = row.measured, self.run.m, self.opts
        return _Loop(p.copy(), x.copy(), row.error_mm, p.copy(),
                     np.zeros((m, self.run.n)), self.x_star.copy(), float(o.step_kpa),
                     np.eye(m), bool(o.keep_floor and floored), np.zeros(2))

    def _rebase(self) -> None:
        """Method ``local``: go on from the measured point nearest the target, whichever
        target's loop measured it (every clean window of the run is kept)."""
        if self.opts.method != "local":
            return
        P, X = self.run.measured()
        err = np.linalg.norm(X - self.x_star, axis=1)
        k = int(np.argmin(err))
        st = self.st
        if err[k] < st.e_best:
            st.p_best, st.x_best, st.e_best = P[k].copy(), X[k].copy(), float(err[k])

    def _unmeasurable(self, first: ReachIteration, p0: np.ndarray) -> TargetReach:
        run, i = self.run, self.i
        out = TargetReach(
            i, run.names[i], self.x_star, "unmeasurable",
            f"no clean window in {self.opts.remeasure + 1} tries at the open-loop pressures",
            p0, None, math.nan, first.truth, first.truth_error_mm, math.nan, 0, self.rig_s,
            bool(run.sol.reachable[i]))
        return out

    # ---------------------------------------------------------------- one iteration
    def _iteration(self) -> bool:
        """One correction: propose a step, measure it, learn from it. False: stop."""
        step = self._propose() if not self._base_within_tol() else self._to_base()
        if step.blocked and not self.restart_next and self.opts.method != "shift" \
                and self.st.trust < self.opts.step_kpa:
            # blocked inside a shrunken trust region: the box-constrained step with the
            # refitted Jacobian over the whole region (an active set the small box hid)
            self.st.trust = float(self.opts.step_kpa)
            step = self._propose()
        if step.blocked and not self.restart_next and self._release_floor():
            step = self._propose()
        if step.blocked and not self.restart_next:
            # the bounds (or the trust region at its floor) leave no step that the model
            # expects to help: measuring it would spend rig time on no progress
            self.status, self.reason = self._classify(step.J, step.e, _BLOCKED)
            return self._restart()
        row = self._measure(step)
        if self.restart_next:
            self._restarted(row, step.p_new)
            return True
        self._learn(row, step)
        if self.best.error_mm <= self.opts.tol_mm:
            return False
        if self.rejected >= self.opts.patience and self._release_floor():
            self.rejected = 0
        if self.rejected >= self.opts.patience:
            J = self._jacobian()
            self.status, self.reason = self._classify(J, self.x_star - self.st.x_best,
                                                      _NO_PROGRESS.format(n=self.opts.patience))
            if self._restart():
                self.status, self.reason = self._max_iter()
                return True
            return False
        return True

    def _release_floor(self) -> bool:
        """Let the corrections go below the start's floor (the loop would stop at it);
        False if they already may."""
        if not self.st.floor:
            return False
        self.st.floor = False
        self.st.trust = float(self.opts.step_kpa)
        return True

    def _secant(self) -> tuple[np.ndarray | None, np.ndarray]:
        """The learnt correction the step uses, as (G, D) of :func:`model_step`: method
        ``broyden`` keeps two secant models of the arm, the model corrected in the inputs
        (D, Eq. R2) and in the outputs (G, Eq. R4), and steps on the one that predicted the
        measured steps better; the others use D (``local``: refitted, Eq. R1)."""
        st = self.st
        if self.opts.method == "broyden" and st.sse[1] <= st.sse[0]:
            return self._gain(), np.zeros_like(st.D)
        return None, st.D

    def _gain(self) -> np.ndarray:
        """The output-space gain at the best point, refitted from this target's measured
        equilibria (:func:`gain_fit`, Eq. R5) around the secant-updated one (measured on
        the simulated arm: other targets' points, further off, make it worse)."""
        run, st, o = self.run, self.st, self.opts
        P, X = run.measured(target=self.i)
        F = np.asarray(run.model.predict(P), dtype=float).reshape(X.shape)
        f_c = np.asarray(run.model.predict(st.p_best), dtype=float)
        return gain_fit(P, X, F, st.p_best, st.x_best, f_c, st.G, o.gain_kpa, o.gain_mu)

    def _jacobian(self) -> np.ndarray:
        """The corrected Jacobian at the best point."""
        G, D = self._secant()
        return self.run.jacobian(self.st.p_best, D, G)

    def _propose(self) -> _Step:
        """The next set-point: a restart's start, or a correction from the best point."""
        run, st = self.run, self.st
        e = self.x_star - st.x_best
        if self.opts.method == "local":
            st.D = self._refit()
        J = self._jacobian()
        if self.restart_next:
            # a fresh start from a vent: the other of the model's two solutions (with and
            # without the pressure floor), the learnt correction dropped
            p_new = run.solve(run.other_solver, self.x_star)
            pred, vent, x_cmd = None, True, st.x_cmd
        else:
            dp, pred, vent, x_cmd = self._correction(e, J)
            p_new = np.clip(st.p_best + dp, run.lo, run.hi)
        step = float(np.max(np.abs(p_new - st.p_best))) if run.n else 0.0
        lin = None if pred is None else float(np.linalg.norm(e - J @ (p_new - st.p_best)))
        return _Step(p_new, step, pred, vent, x_cmd, J, e, st.e_best, lin)

    def _base_within_tol(self) -> bool:
        """Method ``local``: the measured point the loop goes on from (an earlier target's,
        ``points``) is already within the tolerance, though none of this target's is."""
        return (self.opts.method == "local" and not self.restart_next
                and self.st.e_best <= self.opts.tol_mm < self.best.error_mm)

    def _to_base(self) -> _Step:
        """The step to that point itself: measured again, it is this target's."""
        st = self.st
        J = self._jacobian()
        vent = bool(np.any(st.p_best < st.p_cur - 1e-9)) or self.opts.approach == "vent"
        step = float(np.max(np.abs(st.p_best - st.p_cur))) if self.run.n else 0.0
        return _Step(st.p_best.copy(), step, st.e_best, vent, st.x_cmd, J,
                     self.x_star - st.x_best, math.inf)

    def _refit(self) -> np.ndarray:
        """The Jacobian correction at the best point from every measured equilibrium of the
        run (:func:`local_fit`, Eq. R1)."""
        run, st, o = self.run, self.st, self.opts
        P, X = run.measured()
        R = X - np.asarray(run.model.predict(P), dtype=float).reshape(X.shape)
        r_c = st.x_best - np.asarray(run.model.predict(st.p_best), dtype=float)
        return local_fit(P, R, st.p_best, r_c, o.fit_kpa, o.fit_mu)

    def _correction(self, e: np.ndarray, J: np.ndarray
                    ) -> tuple[np.ndarray, float, bool, np.ndarray]:
        """The step dp inside the bounds and the trust region, its predicted error, whether
        it vents, and the target it was solved for."""
        run, st, o = self.run, self.st, self.opts
        # a pressure may go below the start's floor only once the floor is released (or
        # where the best point already is below it)
        lo = np.minimum(run.floor, st.p_best) if st.floor else run.lo
        box_lo = np.maximum(lo - st.p_best, -st.trust)
        box_hi = np.minimum(run.hi - st.p_best, st.trust)
        x_cmd = st.x_cmd
        if o.method in ("local", "broyden"):
            dp, pred, vent = self._broyden_step(box_lo, box_hi)
        else:
            x_cmd = st.x_cmd + e
            p_s = np.asarray(run.solver.solve(x_cmd[None], o.mode).pressures[0], dtype=float)
            dp = np.clip(p_s - st.p_best, box_lo, box_hi)
            pred = float(np.linalg.norm(e - J @ dp))
            vent = bool(np.any(st.p_best + dp < st.p_cur - 1e-9))
        if o.approach == "vent":
            vent = True
        return dp, pred, vent, x_cmd

    def _broyden_step(self, box_lo: np.ndarray, box_hi: np.ndarray
                      ) -> tuple[np.ndarray, float, bool]:
        """The Gauss-Newton step on the corrected model; with ``approach="monotone"`` the
        best monotone step instead when it predicts nearly as well (it saves the vent)."""
        st, o = self.st, self.opts
        dp, pred = self._model_step(box_lo, box_hi)
        vent = bool(np.any(st.p_best + dp < st.p_cur - 1e-9))
        if o.approach == "monotone" and vent:
            mono_lo = np.maximum(box_lo, st.p_cur - st.p_best)
            if np.all(mono_lo <= box_hi + 1e-12):
                dpm, pm = self._model_step(mono_lo, np.maximum(box_hi, mono_lo))
                if pm <= pred + 0.5 * o.tol_mm and not self._hopeless(dpm, pm):
                    dp, pred, vent = dpm, pm, False
        return dp, pred, vent

    def _hopeless(self, dp: np.ndarray, pred: float) -> bool:
        """Neither the model nor the linear model of the corrected Jacobian at the best
        point expects the step ``dp`` to reduce the error (:attr:`_Step.blocked`): a
        monotone step like that saves a vent but is not worth measuring."""
        lin = float(np.linalg.norm(self.x_star - self.st.x_best - self._jacobian() @ dp))
        return min(pred, lin) > _HOPELESS * self.st.e_best

    def _model_step(self, box_lo: np.ndarray, box_hi: np.ndarray
                    ) -> tuple[np.ndarray, float]:
        run, o = self.run, self.opts
        st = self.st
        G, D = self._secant()
        return model_step(run.model, st.p_best, st.x_best, D, self.x_star, box_lo, box_hi,
                          run.lo, run.hi, o.jacobian_kpa, o.damping, o.inner,
                          linear=o.method == "local", gain=G)

    def _measure(self, step: _Step) -> ReachIteration:
        """Command the step's set-point and measure it (one correction)."""
        it = self.corrections + 1
        row = self.run.measure(self.i, it, step.p_new, step.vent,
                               0.0 if self.restart_next else step.step, self.st.trust,
                               step.predicted)
        self.corrections += 1
        self.rig_s += row.rig_s
        self.st.p_cur = step.p_new.copy()
        self.run.progress(self.i, it, row.error_mm, False)
        return row

    # ---------------------------------------------------------------- learning
    def _learn(self, row: ReachIteration, step: _Step) -> None:
        """Update the trust region, the best point and the Jacobian correction from a
        measured correction (an unclean window only shrinks the trust region)."""
        st, o, model = self.st, self.opts, self.run.model
        if not row.clean:
            # never used to update; try again from the best point with a smaller step
            st.trust = max(st.trust * 0.5, o.min_step_kpa)
            self.rejected += 1
            return
        p_new = step.p_new
        dpa = p_new - st.p_best
        if o.method != "local" and float(dpa @ dpa) > 1.0:
            # (1 kPa)^2: a step the noise cannot swamp
            dx = row.measured - st.x_best
            dfm = np.asarray(model.predict(p_new) - model.predict(st.p_best), dtype=float)
            # how well each secant model predicted this step, before it learns from it
            st.sse += [float(np.sum((dx - dfm - st.D @ dpa) ** 2)),
                       float(np.sum((dx - st.G @ dfm) ** 2))]
            st.D = broyden_update(st.D, dpa, dx, dfm)           # Eq. R2
            st.G = gain_update(st.G, dfm, dx)                   # Eq. R4
        if row.error_mm < st.e_best:
            self._accept(row, step)
        else:
            st.trust = max(0.5 * step.step, o.min_step_kpa)
            self.rejected += 1
            self._offer_best(row)      # still this target's best, when its own are worse

    def _accept(self, row: ReachIteration, step: _Step) -> None:
        """The measured point is the loop's new best."""
        st, o = self.st, self.opts
        if o.method == "shift":
            st.x_cmd = step.x_cmd
        # the next step may be 3x what the achieved gain (mm per kPa) needs to remove the
        # remaining error: a Jacobian gone near-singular cannot ask for a wild move (an
        # adaptive Levenberg-Marquardt-like damping)
        gain = (st.e_best - row.error_mm) / max(step.step, 1e-9)
        trust = 3.0 * row.error_mm / max(gain, 1e-9)
        if step.linear is not None:
            # Levenberg-Marquardt's ratio of the measured to the predicted reduction: a
            # step that achieved less than half of what its linear model promised says the
            # Jacobian is poor at this scale; the next may be at most twice as long
            rho = (st.e_best - row.error_mm) / max(st.e_best - step.linear, 1e-9)
            if rho < 0.5:
                trust = min(trust, 2.0 * step.step)
        st.trust = float(np.clip(trust, o.min_step_kpa, o.step_kpa))
        # an improvement within the measurement noise is no progress
        small = st.e_best - row.error_mm < max(0.05 * st.e_best, 0.02)
        st.p_best, st.x_best, st.e_best = step.p_new.copy(), row.measured.copy(), row.error_mm
        self.rejected = self.rejected + 1 if small else 0
        self._offer_best(row)

    def _offer_best(self, row: ReachIteration) -> None:
        if row.error_mm < self.best.error_mm:
            self.best, row.accepted = row, True

    # ---------------------------------------------------------------- restarts, the end
    def _restart(self) -> bool:
        """Restart, if a restart is left: method ``local`` from the measured point nearest
        the target with the whole trust region again (the refitted Jacobian now knows the
        steps that failed); the others from the model's other start (a vent) next."""
        if not self.restarts_left:
            return False
        self.restarts_left -= 1
        if self.opts.method == "local":
            self.rejected = 0
            self.st.trust = float(self.opts.step_kpa)
            self._rebase()
        else:
            self.restart_next = True
        return True

    def _restarted(self, row: ReachIteration, p_new: np.ndarray) -> None:
        """A restart was measured: its point starts a fresh loop."""
        self.restart_next = False
        self.rejected = 0
        if row.clean:
            self.st = self._fresh(p_new, row, floored=not self.opts.start_floor)
            self._offer_best(row)
            self._rebase()

    def _classify(self, J: np.ndarray, e: np.ndarray, why: str,
                  keep: str = "stalled") -> tuple[str, str]:
        run, o = self.run, self.opts
        return _classify(J, e, self.st, run.lo, run.hi, o.damping, o.tol_mm, why, keep=keep)

    def _finish(self) -> TargetReach:
        """Classify how the loop ended; with ``hold`` re-approach the best point."""
        run, st, best, o = self.run, self.st, self.best, self.opts
        if best.error_mm <= o.tol_mm:
            self.status, self.reason = "converged", f"within {o.tol_mm:g} mm"
        elif self.status == "max-iter":
            J = self._jacobian()
            self.status, self.reason = self._classify(J, self.x_star - st.x_best,
                                                      self._max_iter()[1], keep="max-iter")
        last = self.i == len(run.T) - 1
        if o.hold and last and np.any(st.p_cur != best.pressures):
            # leave the rig at the best point: re-approach it (measured, logged)
            row = run.measure(self.i, self.corrections + 1, best.pressures.copy(), True, 0.0,
                              st.trust, None)
            self.rig_s += row.rig_s
        out = TargetReach(
            self.i, run.names[self.i], self.x_star, self.status, self.reason,
            best.pressures.copy(), best.measured.copy(), best.error_mm, best.truth,
            best.truth_error_mm, self.first.error_mm, self.corrections, self.rig_s,
            bool(run.sol.reachable[self.i]))
        return out


def reach(rig: Any, calibration: Any, model: Any, targets: Any, *,
          names: list[str] | None = None, tol_mm: float = 0.2, max_iter: int = 8,
          mode: str = "least-norm", method: str = "broyden", approach: str = "monotone",
          settle: Any = None, step_kpa: float = 250.0, min_step_kpa: float = 1.0,
          damping: float = 1e-3, jacobian_kpa: float = 10.0, remeasure: int = 10,
          restarts: int = 1, restart_floor: float = 0.2, inner: int = 1,
          start_floor: bool = True, keep_floor: bool = True, patience: int = 3,
          fit_kpa: float = 60.0, fit_mu: float = 2500.0, gain_kpa: float = 120.0,
          gain_mu: float = 25.0, hold: bool = False,
          solutions: Any = None, points: Any = None,
          on_progress: Callable[[ReachProgress], None] | None = None,
          options: ReachOptions | None = None) -> ReachResult:
    """Reach each target in turn by closed-loop correction (module docstring).

    rig: an open GuardedRig (``scp.rig.config.open_rig``); calibration: the rig's
    ``scp.calibration.Calibration``; model: any ``scp.model.Model``; targets: (N, m) in the
    model's outputs. settle: a SettleSpec (default: the sweep's, its derivative window from
    the calibration's noise). solutions: the open-loop ``Solutions`` when already solved.
    points: equilibria measured before on this rig with this calibration, ``(P, X)`` with
    P (K, n) set-points and X (K, m) tip positions in the model's outputs (a dataset's
    configurations, an earlier reach's clean rows): method ``local`` fits and restarts
    from them as from its own.
    hold: leave the rig at the best pressures of the (last) target instead of venting.
    The tuning keywords are the fields of :class:`ReachOptions`; ``options``, when given,
    replaces them all. Returns a :class:`ReachResult`; raises InputError for bad arguments
    before the rig moves.
    """
    opts = options if options is not None else ReachOptions(
        tol_mm=tol_mm, max_iter=max_iter, mode=mode, method=method, approach=approach,
        step_kpa=step_kpa, min_step_kpa=min_step_kpa, damping=damping,
        jacobian_kpa=jacobian_kpa, remeasure=remeasure, restarts=restarts,
        restart_floor=restart_floor, inner=inner, start_floor=start_floor,
        keep_floor=keep_floor, patience=patience, fit_kpa=fit_kpa, fit_mu=fit_mu,
        gain_kpa=gain_kpa, gain_mu=gain_mu, hold=hold)
    opts.check()
    T, names = check_targets(model, targets, names)
    run = _Run(rig, calibration, model, T, names, opts, settle, solutions, on_progress)
    run.prior = check_points(points, run.n, run.m)
    outcomes: list[TargetReach] = []
    try:
        for i in range(len(T)):
            outcomes.append(t := _Target(run, i).reach())
            # said once the outcome is kept: an interrupt after this keeps the target
            run.progress(i, t.iterations, t.error_mm, True, t.status)
    except (KeyboardInterrupt, RigFault) as exc:
        # Ctrl-C, SIGTERM (the guard's Terminated) or a rig fault: vent now, and hand the
        # caller what is finished, so the command can keep it (docs/reach.md)
        with contextlib.suppress(Exception):
            rig.vent()
        exc.reach_partial = run.result(outcomes, requested=len(T))  # type: ignore[union-attr]
        raise
    if not opts.hold:
        rig.vent()
    return run.result(outcomes)


def _classify(J: np.ndarray, e: np.ndarray, st: _Loop, lo: np.ndarray, hi: np.ndarray,
              damping: float, tol_mm: float, why: str, keep: str = "stalled"
              ) -> tuple[str, str]:
    """Unreachable when even an unlimited step (the bounds only) from the best point is
    predicted to leave most of the error, with a pressure at a bound; else ``keep``."""
    dp = box_step(J, e, lo - st.p_best, hi - st.p_best, damping)
    left = float(np.linalg.norm(e - J @ dp))
    at_bound = np.any((st.p_best + dp <= lo + 1e-6) | (st.p_best + dp >= hi - 1e-6))
    err = float(np.linalg.norm(e))
    if at_bound and left > max(tol_mm, 0.5 * err):
        return "unreachable", (f"closest reachable point: the pressure bounds leave "
                               f"{left:.2f} mm of the {err:.2f} mm error")
    return keep, why


def hold(rig: Any, pressures: np.ndarray, stop: Callable[[], bool] | None = None,
         poll_s: float = 0.2) -> None:
    """Keep ``pressures`` on the rig (commanded through the guard) until ``stop()`` is true
    or the process is interrupted (Ctrl-C, SIGTERM); then vent. The tracker is read all the
    while, so a rig that watches its link stays alive."""
    import time

    rig.command(np.asarray(pressures, dtype=float))
    try:
        while stop is None or not stop():
            t0 = time.perf_counter()
            rig.read(poll_s)
            # a simulator's read returns at once: pace the loop in wall time
            time.sleep(max(0.0, poll_s - (time.perf_counter() - t0)))
    finally:
        rig.vent()
