"""Closed-loop reach: put the tip at a target by correcting from the tracker.

The paper's method is open loop (Eq. 7-16: solve the model for the pressures, command them);
closing the loop is its stated future work. For each target:

1. **Start** from the model's open-loop solution (``scp.solve.solver_for(model)``, any model
   kind), by default with every pressure at least ``restart_floor`` of its range
   (``start_floor``: no muscle in its dead zone, where the model's Jacobian is zero or
   wrong; docs/reach.md has the measurements), reached hysteresis-safely (vent, wait
   until still, one monotone step up from zero: :func:`scp.acquire.measure.approach`),
   settled with the sweep's detector and averaged.
2. **Correct** from the measured error e = x* - x_measured, by one of three methods:

   - ``broyden`` (default): a Gauss-Newton step in pressure space,
     min ||J dp - e||^2 + lambda^2 ||dp||^2 subject to the pressure bounds and the trust
     region |dp_i| <= r (scipy ``lsq_linear``), with J = dx/dp of the model at the current
     pressures (central differences over +-``jacobian_kpa``: :func:`secant_jacobian`)
     plus a correction D learnt from the measured steps by a secant (Broyden) update:
     after a step dp that moved the tip by dx while the model
     predicted f(p + dp) - f(p), D <- D + (dx - (f(p + dp) - f(p)) - D dp) dp^T / dp^T dp,
     so that J at the new point reproduces the measured step. The model keeps its curvature;
     D absorbs its bias. Beside D the loop learns an output-space gain G (3 x 3: the
     corrected model maps the model's predicted displacement through G, Eq. R4, refitted
     from the target's measured points, Eq. R5) and steps on whichever of the two predicted
     the measured steps better: the affine model's Jacobian has the arm's row space but
     the wrong gain and direction, which G corrects in every input direction at once.
   - ``local``: the same step with D refitted, before every step, from every equilibrium
     measured so far (this target's, earlier targets', ``points``) by the locally weighted
     least-squares fit of :func:`local_fit` (docs/reach.md, Eq. R1), around the measured
     point nearest the target, which the loop goes on (and restarts) from.
   - ``shift``: the model solved for a shifted target, x_cmd <- x_cmd + (x* - x_measured),
     the step to its solution clipped to the trust region.

   A step that does not reduce the measured error is rejected: the loop continues from the
   best point so far with the trust region half that step. After an accepted step the
   trust region is three times the step the achieved gain (mm of error removed per kPa)
   needs for the remaining error, so a Jacobian gone near-singular cannot ask for a wild
   move, and at most twice the step when it achieved less than half of the reduction its
   linear model predicted. Both methods learn from a rejected step. The corrections keep
   every pressure at or above the start's floor (``keep_floor``) until the loop would stop
   there (blocked, or no progress); then the floor is released.
3. **Approach** each corrected set-point hysteresis-safely. ``approach="monotone"`` (default)
   moves straight to it when no pressure decreases from the current set-point (the arm then
   stays on the loading branch: the play operator's output equals the pressure while it
   rises) and vents and re-approaches from zero otherwise; ``approach="vent"`` vents before
   every iteration. With ``monotone``, the Gauss-Newton step is first sought among the
   monotone ones (dp >= current set-point - p); it is taken when it predicts an error within
   half the tolerance of the unrestricted step and is not itself predicted to be of no
   help, which saves the vent. docs/reach.md has the
   simulator measurements behind these choices.
4. **Measure** with :func:`scp.acquire.measure.settle_and_measure`; a window that is
   unsettled or has a tracker jump in its still phase is measured again (up to
   ``remeasure`` times) and never used to update.
5. **Stop** when the measured error is within ``tol_mm``, when the loop makes no progress
   (``patience``, 3, steps in a row that reduce the error by less than 5 % or 0.02 mm, or no step in
   the bounds predicted to help), or after ``max_iter`` corrections. Before giving up the
   loop restarts once (``restarts``) from the other start (the plain solution after a
   floored one). A target that is not converged is classified ``unreachable``
   when the bound-constrained step (no trust region) from the best point predicts no useful
   reduction with a pressure at a bound (the best point is the closest reachable one),
   else ``stalled`` or ``max-iter``; ``unmeasurable`` when no clean window could be had.

On Ctrl-C, SIGTERM or a rig fault the rig is vented and the exception carries the
finished targets as ``exc.reach_partial`` (a :class:`ReachResult`, ``interrupted`` in its
summary), which ``scp reach`` writes before it exits.

Safety: every command passes the GuardedRig (limits), every set-point is inside the
model's and the rig's bounds (the solver's bounds, the step's box), every step is inside the
trust region of at most ``step_kpa``; the rig is vented at the end (unless ``hold``) and on
any exception (the guard's context manager, Ctrl-C and SIGTERM included).

The package, by concept: :mod:`scp.reach.result` (what a run returns and its artefacts,
:meth:`ReachResult.save`), :mod:`scp.reach.options` (the arguments, checked once, before a
rig moves), :mod:`scp.reach.steps` (the box step, the secant updates, the refits, as
functions citing their equations in docs/reach.md), :mod:`scp.reach.loop` (the loop).
numpy only at module level (scipy inside the step solver); no click, no rich: progress goes
through the ``on_progress`` callback.
"""


from scp._stage import make_stage_module
from scp.reach.loop import hold, reach
from scp.reach.options import APPROACHES, METHODS, ReachOptions
from scp.reach.result import (
    STATUSES,
    ReachIteration,
    ReachProgress,
    ReachResult,
    TargetReach,
    artefact_paths,
)
from scp.reach.steps import (
    box_step,
    broyden_update,
    gain_fit,
    gain_update,
    local_fit,
    model_step,
    secant_jacobian,
)

__all__ = ["METHODS", "APPROACHES", "STATUSES", "ReachOptions", "ReachIteration", "TargetReach",
           "ReachResult", "ReachProgress", "reach", "hold", "artefact_paths", "box_step",
           "broyden_update", "gain_fit", "gain_update", "local_fit", "model_step",
           "secant_jacobian"]

# ``scp.reach(rig, calibration, model, targets, ...)`` is this package's reach (scp/_stage.py)
make_stage_module(__name__, "scp.reach.loop:reach")
