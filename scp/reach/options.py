"""The closed loop's arguments, each checked once, here, before a rig moves: the tuning
(:class:`ReachOptions`, the keyword arguments of :func:`scp.reach.reach`; ``scp reach``
checks its flags through it), the targets and the prior equilibria (``points``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.errors import InputError

METHODS = ("broyden", "local", "shift")
APPROACHES = ("monotone", "vent")


@dataclass(frozen=True)
class ReachOptions:
    """The loop's tuning (the keyword arguments of :func:`reach`, module docstring)."""

    tol_mm: float = 0.2              # converged when the measured 3-D error is within this
    max_iter: int = 8                # at most this many corrections per target
    mode: str = "least-norm"         # which open-loop solution (scp.solve) to start from
    method: str = "broyden"          # one of METHODS
    approach: str = "monotone"       # one of APPROACHES
    step_kpa: float = 250.0          # the trust region's largest radius (kPa)
    min_step_kpa: float = 1.0        # ... and its smallest
    damping: float = 1e-3            # Levenberg-Marquardt damping of the step (relative to J)
    jacobian_kpa: float = 10.0       # half-width of the model's central differences
    remeasure: int = 10              # windows measured again when unsettled or jumpy
    restarts: int = 1                # restarts from the other start before giving up
    restart_floor: float = 0.2       # the floored start: this fraction of each range
    inner: int = 1                   # Gauss-Newton iterations on the corrected model per step
    start_floor: bool = True         # start from the floored solution (else the plain one)
    keep_floor: bool = True          # ... and keep the corrections above that floor until
                                     #     the loop would stop at it (then release it)
    patience: int = 3                # steps in a row without progress before a restart
    fit_kpa: float = 60.0            # method "local": the fit's bandwidth h (kPa, Eq. R1)
    fit_mu: float = 2500.0           # ... and its prior weight mu (kPa^2)
    gain_kpa: float = 120.0          # method "broyden": the gain fit's bandwidth (Eq. R5)
    gain_mu: float = 25.0            # ... and its prior weight mu (mm^2)
    hold: bool = False               # leave the rig at the last target's best pressures

    def check(self) -> None:
        """Raise InputError, naming the argument, for a value the loop cannot use."""
        if self.method not in METHODS:
            raise InputError(f"method {self.method!r}: one of {', '.join(METHODS)}",
                             argument="method")
        if self.approach not in APPROACHES:
            raise InputError(f"approach {self.approach!r}: one of {', '.join(APPROACHES)}",
                             argument="approach")
        for label in ("tol_mm", "step_kpa", "min_step_kpa", "fit_kpa", "fit_mu", "gain_kpa",
                      "gain_mu"):
            v = getattr(self, label)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InputError(f"{label} {_shown(v)}: must be a positive number",
                                 argument=label)
        for label, least in (("max_iter", 0), ("remeasure", 0), ("patience", 1)):
            v = getattr(self, label)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                kind = "a non-negative" if least == 0 else "a positive"
                raise InputError(f"{label} {_shown(v)}: must be {kind} integer",
                                 argument=label)


def _shown(v: Any) -> str:
    """A value as a message shows it: a number as typed (``0``, ``-1.5``), else its repr."""
    return format(v, "g") if isinstance(v, int | float) and not isinstance(v, bool) else repr(v)


def check_targets(model: Any, targets: Any, names: list[str] | None
                   ) -> tuple[np.ndarray, list[str]]:
    """The targets as an (N, m) array in the model's outputs, and their names."""
    T = np.atleast_2d(np.asarray(targets, dtype=float))
    m = len(model.outputs)
    if T.ndim != 2 or T.shape[1] != m:
        raise InputError(f"targets: need {m} values each ({', '.join(model.output_names)}), "
                         f"got shape {T.shape}", argument="targets")
    if not np.all(np.isfinite(T)):
        raise InputError("targets: values must be finite", argument="targets")
    names = list(names) if names is not None else [f"t{i + 1}" for i in range(len(T))]
    if len(names) != len(T):
        raise InputError(f"names: {len(names)} names for {len(T)} targets")
    return T, names


def check_points(points: Any, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """``reach(points=(P, X))`` as finite (K, n) and (K, m) arrays (K may be 0)."""
    if points is None:
        return np.zeros((0, n)), np.zeros((0, m))
    try:
        P, X = (np.asarray(a, dtype=float) for a in points)
    except (TypeError, ValueError):
        raise InputError("points: need (P, X), two arrays of numbers",
                         argument="points") from None
    if P.ndim != 2 or X.ndim != 2 or P.shape[1] != n or X.shape[1] != m or len(P) != len(X):
        raise InputError(f"points: need P (K, {n}) and X (K, {m}); got {P.shape} and "
                         f"{X.shape}", argument="points")
    keep = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(X), axis=1)
    return P[keep], X[keep]
