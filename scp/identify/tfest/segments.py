"""Step segments: the data of a transfer-function fit, and their train/validation splits.

A :class:`Segment` is one step transient (the data of Eq. 6's MISO model, see
:mod:`scp.identify.tfest`): samples of a piecewise-constant commanded input and of one output,
starting at rest. Only numpy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.errors import InputError

__all__ = ["Segment", "as_array", "check_segments", "split_alternate", "split_by_step"]


@dataclass(frozen=True)
class Segment:
    """One step transient: samples ``t`` (k,), commanded input ``u`` (k, n_inputs), output ``y``.

    ``u[i]`` is held from ``t[i]`` to ``t[i+1]`` (piecewise constant, zero-order hold). Before
    the first sample the input was ``u0`` (default ``u[0]``: no initial step) and the system
    was at rest with output ``y0`` (default ``y[0]``). The initial change ``u[0] - u0`` happens
    at ``t_step`` (default ``t[0]``; it may be earlier, e.g. ``0`` for a transient whose first
    tracker sample comes one period after the command). Times in seconds; ``t`` strictly
    increasing.
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    u0: np.ndarray | None = None
    y0: float | None = None
    name: str = "segment"
    t_step: float | None = None

    def __post_init__(self) -> None:
        name = self.name
        t = as_array(self.t, f"{name}: field 't'", ndim=1)
        y = as_array(self.y, f"{name}: field 'y'", ndim=1)
        u = as_array(self.u, f"{name}: field 'u'", ndim=None)
        if u.ndim == 1:
            u = u[:, None]
        if u.ndim != 2:
            raise InputError(f"{name}: field 'u' must be (k, n_inputs), got shape {u.shape}")
        k = t.shape[0]
        if k < 2:
            raise InputError(f"{name}: field 't' needs at least 2 samples, got {k}")
        if y.shape[0] != k or u.shape[0] != k:
            raise InputError(
                f"{name}: mismatched lengths: t has {k} samples, u {u.shape[0]}, y {y.shape[0]}"
            )
        if u.shape[1] < 1:
            raise InputError(f"{name}: field 'u' has no input columns")
        if np.any(np.diff(t) <= 0):
            raise InputError(f"{name}: field 't' must be strictly increasing")
        u0 = u[0].copy() if self.u0 is None else as_array(self.u0, f"{name}: field 'u0'", 1)
        if u0.shape != (u.shape[1],):
            raise InputError(
                f"{name}: field 'u0' has {u0.size} values for {u.shape[1]} input columns"
            )
        y0 = float(y[0]) if self.y0 is None else float(self.y0)
        if not math.isfinite(y0):
            raise InputError(f"{name}: field 'y0' is not finite: {y0}")
        t_step = float(t[0]) if self.t_step is None else float(self.t_step)
        if not math.isfinite(t_step) or t_step > t[0]:
            raise InputError(f"{name}: field 't_step' must be finite and <= t[0], got {t_step}")
        object.__setattr__(self, "t_step", t_step)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "u0", u0)
        object.__setattr__(self, "y0", y0)

    @property
    def n_inputs(self) -> int:
        return int(self.u.shape[1])

    def increments(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the samples at which the input changes, and the changes (m, n_inputs).

        Index 0 is the initial step ``u[0] - u0`` (at ``t_step``); index i > 0 a change at
        ``t[i]``.
        """
        du = np.vstack([self.u[:1] - self.u0[None, :], np.diff(self.u, axis=0)])
        idx = np.flatnonzero(np.any(du != 0.0, axis=1))
        return idx, du[idx]

    def increment_times(self) -> np.ndarray:
        """The times of :meth:`increments` (``t_step`` for the initial step)."""
        idx, _ = self.increments()
        times = self.t[idx].copy()
        if idx.size and idx[0] == 0:
            times[0] = self.t_step
        return times

    def grid(self) -> tuple[float, int] | None:
        """(dt, lag of t[0] after t_step) if uniformly sampled with t_step on the grid, else None.

        Timing differences up to 1e-3 dt are treated as on-grid (e.g. float32 time stamps).
        """
        k = self.t.size
        dt = float(f"{(self.t[-1] - self.t[0]) / (k - 1):.6g}")
        if np.max(np.abs(self.t - self.t[0] - dt * np.arange(k))) > 1e-3 * dt:
            return None
        lead = (self.t[0] - self.t_step) / dt
        m0 = int(round(lead))
        return (dt, m0) if abs(lead - m0) <= 1e-3 else None


def as_array(value: Any, what: str, ndim: int | None) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what} is not numeric: {exc}") from None
    if ndim is not None and arr.ndim != ndim:
        raise InputError(f"{what} must be {ndim}-D, got shape {arr.shape}")
    if arr.size == 0:
        raise InputError(f"{what} is empty")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr.ravel()))[0])
        raise InputError(f"{what} has a non-finite value (NaN or inf) at flat index {bad}")
    return arr


def split_alternate(segments: Sequence[Segment]) -> tuple[list[Segment], list[Segment]]:
    """Alternate segments into (train, validation): even positions train, odd validate."""
    segs = list(segments)
    return segs[0::2], segs[1::2]


def split_by_step(segments: Sequence[Segment]) -> tuple[list[Segment], list[Segment]]:
    """Split into (train, validation) by distinct step: segments with the same step (same
    set-point before, ``u0``, and after, the last ``u``) are repeats of one experiment and
    all go to the same side, so no validation step was seen in training. Distinct steps
    alternate in order of first appearance (both halves span the whole sweep)."""
    segs = list(segments)
    side: dict[bytes, int] = {}
    train: list[Segment] = []
    val: list[Segment] = []
    for sg in segs:
        key = np.concatenate([sg.u0, sg.u[-1]]).tobytes()
        if key not in side:
            side[key] = len(side) % 2
        (val if side[key] else train).append(sg)
    return train, val


def check_segments(segments: Any, what: str) -> list[Segment]:
    if segments is None:
        raise InputError(f"{what}: no segments")
    segs = list(segments)
    if not segs:
        raise InputError(f"{what}: no segments (empty list)")
    for s in segs:
        if not isinstance(s, Segment):
            raise InputError(f"{what}: expected Segment objects, got {type(s).__name__}")
    n_in = segs[0].n_inputs
    for s in segs:
        if s.n_inputs != n_in:
            raise InputError(
                f"{what}: {s.name} has {s.n_inputs} input columns, {segs[0].name} has {n_in}"
            )
    return segs
