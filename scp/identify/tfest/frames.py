"""The pandas adapter: step segments from an ``scp.transients/1`` table.

pandas is not imported here: the frame is passed in (``scp.artefacts.read_parquet``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from scp.errors import InputError
from scp.identify.tfest.segments import Segment

__all__ = ["segments_from_transients"]


def segments_from_transients(
    frame: Any,
    output_column: str,
    input_columns: Sequence[str],
    *,
    where: str = "transients",
    baseline_s: float = 0.0,
) -> list[Segment]:
    """Build one :class:`Segment` per trial step from a ``scp.transients/1`` table.

    Rows are grouped by the step keys present among ``trial_id, pass_id, step`` and sorted by
    ``t_s``; ``u`` is the commanded set-point columns ``input_columns`` (e.g. ``p1_kpa``),
    ``u0`` the previous set-point ``<column>_prev`` of the first row, ``y`` the output column.
    ``t_s`` is the time since the step's command, so the step happens at ``t_step = 0`` (the
    first tracker sample normally comes one period later). Samples before the command
    (``t_s < 0``), if any, are given the previous set-point. The rest output ``y0`` is the
    first sample, or the mean of the samples with ``t_s <= baseline_s`` (choose it below the
    dead time to average out tracker noise). Angle outputs (``*_deg``) are unwrapped along
    each step, so a crossing of +/-180 deg is not a jump.
    """
    if not math.isfinite(baseline_s):
        raise InputError(f"{where}: field 'baseline_s' must be finite, got {baseline_s}")
    cols = list(frame.columns)
    need = ["t_s", output_column, *input_columns, *[f"{c}_prev" for c in input_columns]]
    for c in need:
        if c not in cols:
            raise InputError(f"{where}: missing column '{c}'")
    if not input_columns:
        raise InputError(f"{where}: no input columns given")
    keys = [k for k in ("trial_id", "pass_id", "step") if k in cols]
    if not keys:
        raise InputError(f"{where}: missing column 'trial_id' (no step key to group by)")
    t_all = _column(frame, "t_s", where)
    y_all = _column(frame, output_column, where)
    u_all = np.column_stack([_column(frame, c, where) for c in input_columns])
    u0_all = np.column_stack([_column(frame, f"{c}_prev", where) for c in input_columns])
    key_all = [frame[k].to_numpy() for k in keys]
    # one sort by (keys..., t_s) and a split at key changes (a groupby without pandas'
    # per-group cost); rows with a missing key are left out, as groupby does
    known = np.ones(t_all.size, bool)
    for k in key_all:
        known &= ~_isnan(k)
    rows = np.flatnonzero(known)
    rows = rows[np.lexsort([t_all[rows], *[k[rows] for k in key_all[::-1]]])]
    change = np.zeros(rows.size, bool)
    change[:1] = True
    for k in key_all:
        change[1:] |= k[rows][1:] != k[rows][:-1]
    starts = np.flatnonzero(change)
    segs: list[Segment] = []
    for a, b in zip(starts, [*starts[1:], rows.size][:starts.size], strict=True):
        if b - a < 2:
            continue
        r = rows[a:b]
        label = ", ".join(f"{k}={v[r[0]]}" for k, v in zip(keys, key_all, strict=True))
        segs.append(_step_segment(t_all[r], u_all[r], u0_all[r[0]], y_all[r],
                                  f"{where} ({label})", output_column.endswith("_deg"),
                                  baseline_s))
    if not segs:
        raise InputError(f"{where}: no step with at least 2 samples")
    return segs


def _column(frame: Any, name: str, where: str) -> np.ndarray:
    try:
        return frame[name].to_numpy(dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: column '{name}' is not numeric") from None


def _isnan(values: np.ndarray) -> np.ndarray:
    if values.dtype.kind == "f":
        return np.isnan(values)
    if values.dtype.kind == "O":
        return np.array([v is None or (isinstance(v, float) and math.isnan(v)) for v in values])
    return np.zeros(values.shape, bool)


def _step_segment(t: np.ndarray, u: np.ndarray, u0: np.ndarray, y: np.ndarray, name: str,
                  angle: bool, baseline_s: float) -> Segment:
    """One step's rows (sorted by time) as a Segment: an angle unwrapped, the samples before
    the command at the previous set-point, the rest output from the first samples."""
    if angle and np.all(np.isfinite(y)):
        y = np.unwrap(y, period=360.0)  # an angle crossing +/-180 within the step
    u[t < 0] = u0
    early = t <= max(baseline_s, t[0])
    y0 = float(np.mean(y[early])) if np.all(np.isfinite(y[early])) else None
    return Segment(t=t, u=u, y=y, u0=u0, y0=y0, name=name, t_step=0.0 if t[0] >= 0 else None)
