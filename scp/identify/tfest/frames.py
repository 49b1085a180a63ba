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
    segs: list[Segment] = []
    for key, grp in frame.groupby(keys, sort=True):
        grp = grp.sort_values("t_s")
        label = ", ".join(f"{k}={v}" for k, v in zip(keys, np.atleast_1d(key), strict=True))
        name = f"{where} ({label})"
        if len(grp) < 2:
            continue
        t = grp["t_s"].to_numpy(dtype=float)
        y = grp[output_column].to_numpy(dtype=float, copy=True)
        if output_column.endswith("_deg") and np.all(np.isfinite(y)):
            y = np.unwrap(y, period=360.0)  # an angle crossing +/-180 within the step
        u = grp[list(input_columns)].to_numpy(dtype=float, copy=True)
        u0 = grp[[f"{c}_prev" for c in input_columns]].to_numpy(dtype=float)[0]
        before = t < 0
        u[before] = u0
        early = t <= max(baseline_s, t[0])
        y0 = float(np.mean(y[early])) if np.all(np.isfinite(y[early])) else None
        segs.append(Segment(t=t, u=u, y=y, u0=u0, y0=y0, name=name,
                            t_step=0.0 if t[0] >= 0 else None))
    if not segs:
        raise InputError(f"{where}: no step with at least 2 samples")
    return segs
