"""What every solver returns: :class:`Solutions` for N targets, with its certificate.

The pressures, the model's prediction there, the residual to the target, which bounds are
active (:data:`FREE` / :data:`LOWER` / :data:`UPPER`), the KKT stationarity and
complementarity residuals and whether the target is reachable, one row per target; and
:func:`checked_targets`, the one check of a target array. Shared by the exact affine solver
(scp/solve/boxlsq.py), the Gauss-Newton solver (scp/solve/gauss_newton.py) and the older
basis solver (scp/solve/nonlinear.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FREE, LOWER, UPPER = 0, 1, 2
ACTIVE_NAMES = ("free", "lower", "upper")
#: Which minimiser a solve returns when several exist: the least-norm one, the one that
#: energises the fewest inputs, or the one nearest the middle of the input box
#: (scp.solve.solver_for).
MODES = ("least-norm", "sparse", "centred")
#: The modes each solver implements itself (``centred`` is least-norm in shifted pressures).
SOLVER_MODES = ("least-norm", "sparse")


@dataclass
class Solutions:
    """Solutions for N targets (arrays with a leading axis of N)."""

    pressures: np.ndarray        # (N, n)
    predicted: np.ndarray        # (N, m)  K p + c
    residual: np.ndarray         # (N,)    ||K p + c - x*|| (unweighted, output units)
    active: np.ndarray           # (N, n)  FREE / LOWER / UPPER
    stationarity: np.ndarray     # (N,)    ||p - clip(p - grad, lo, hi)||_inf, 0 iff KKT
    complementarity: np.ndarray  # (N,)    max_i lambda_i * (distance of p_i to its bound)
    reachable: np.ndarray        # (N,)    residual <= reach_tol
    iterations: np.ndarray       # (N,)    active-set iterations used
    mode: str = "least-norm"
    reach_tol: float = 1e-6
    notes: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.pressures.shape[0])

    @classmethod
    def concat(cls, parts: list[Solutions]) -> Solutions:
        """The solutions of consecutive batches as one (integer notes are summed)."""
        merged = cls(*(np.concatenate([getattr(q, f) for q in parts]) for f in
                       ("pressures", "predicted", "residual", "active", "stationarity",
                        "complementarity", "reachable", "iterations")),
                     mode=parts[0].mode, reach_tol=parts[0].reach_tol)
        for q in parts:
            for k, v in q.notes.items():
                if isinstance(v, int) and not isinstance(v, bool):
                    merged.notes[k] = merged.notes.get(k, 0) + v
        return merged


def checked_targets(t: np.ndarray, m: int) -> np.ndarray:
    """Targets as an (N, m) array; ValueError for a wrong shape or a non-finite value."""
    if t.ndim not in (1, 2):
        raise ValueError(f"targets must be (m,) or (N, m), got shape {t.shape}")
    t = np.atleast_2d(t)
    if t.shape[1] != m:
        raise ValueError(f"targets must have {m} coordinates, got {t.shape[1]}")
    if not np.all(np.isfinite(t)):
        raise ValueError("targets must be finite")
    return t
