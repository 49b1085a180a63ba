"""Model order selection on held-out segments (orders 1..3 of Eq. 6)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

from scp.errors import InputError
from scp.identify.metrics import fit_percent
from scp.identify.tfest.fit import ORDERS, Designs, FitOptions, fit_with_options
from scp.identify.tfest.model import MisoTF, TfestWarning
from scp.identify.tfest.segments import Segment, check_segments
from scp.identify.tfest.simulate import Design, single_threaded_blas

__all__ = ["choose_order", "select_order"]


def select_order(
    segments_train: Sequence[Segment],
    segments_val: Sequence[Segment],
    orders: Sequence[int] = ORDERS,
    *,
    tolerance: float = 0.05,
    **fit_kwargs: Any,
) -> tuple[MisoTF, dict[int, float]]:
    """Fit each order on ``segments_train``, score it on ``segments_val`` (pooled fit percent).

    Returns the chosen model (fitted on the training segments) and ``{order: val_fit}``. The
    chosen order is the lowest whose validation misfit ``100 - fit`` is within a fraction
    ``tolerance`` of the best order's (parsimony: a higher order that only matches a lower one,
    or improves it by less than 5 % of the remaining error, is not preferred). A validation
    output that never moves has no fit percent (NaN, :func:`scp.identify.metrics.fit_percent`):
    orders without a finite score are not chosen, and if none has one the lowest order is.
    ``fit_kwargs`` go to :func:`~scp.identify.tfest.fit.fit_miso`.
    """
    train = check_segments(segments_train, "select_order (train)")
    val = check_segments(segments_val, "select_order (validation)")
    if train[0].n_inputs != val[0].n_inputs:
        raise InputError("select_order: training and validation segments differ in inputs")
    orders = list(orders)
    if not orders or any(o not in ORDERS for o in orders):
        raise InputError(f"select_order: field 'orders' must be a subset of 1, 2, 3: {orders}")
    if not (math.isfinite(tolerance) and tolerance >= 0):
        raise InputError(f"select_order: field 'tolerance' must be >= 0, got {tolerance!r}")
    models: dict[int, MisoTF] = {}
    scores: dict[int, float] = {}
    warn = bool(fit_kwargs.pop("warn", True))
    designs = val_design = None
    for o in sorted(set(orders)):
        opts = FitOptions.resolve(train, o, **fit_kwargs)
        with single_threaded_blas():  # the designs are built once for every order
            designs = designs or Designs(train)
            models[o] = fit_with_options(train, opts, designs)
            if val_design is None:
                for s in val:
                    models[o]._check_segment(s)
                val_design = Design(val, val[0].n_inputs, time_unit=1.0)
            scores[o] = fit_percent(val_design.y, models[o].deviations_on(val_design))
    model = models[choose_order(scores, tolerance)]
    if warn:  # only the chosen model's caveats
        for note in model.notes:
            warnings.warn(f"{model.output_name or 'output'}: {note}", TfestWarning, stacklevel=2)
    return model, scores


def choose_order(scores: dict[int, float], tolerance: float = 0.05) -> int:
    """The lowest order whose misfit ``100 - fit`` is within ``(1 + tolerance)`` of the best
    finite one's; the lowest order if no score is finite."""
    finite = {o: f for o, f in scores.items() if math.isfinite(f)}
    if not finite:
        return min(scores)
    best_misfit = 100.0 - max(finite.values())
    return min(o for o, f in finite.items()
               if 100.0 - f <= (1.0 + tolerance) * best_misfit + 1e-9)
