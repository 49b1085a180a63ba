"""Aggregation of a sweep's journal into its artefacts: the dataset (one row per
configuration, outliers rejected) and the transients (one row per tracker sample of every
recorded step). Schemas in docs/ARCHITECTURE.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.acquire.journal import TR_COLS, Journal
from scp.acquire.outliers import kept_mean_std, outlier_mask
from scp.acquire.plan import OutlierSpec, Plan, ScheduledTrial
from scp.rig.base import POSE_FIELDS


@dataclass
class Aggregate:
    config_id: np.ndarray         # (c,)
    pressures: np.ndarray         # (c, n_act)
    mean: np.ndarray              # (c, n_sensors, 6)
    std: np.ndarray
    n_kept: np.ndarray
    n_dropped: np.ndarray
    n_unsettled: np.ndarray
    n_trials: np.ndarray
    settle_time_s: np.ndarray


def aggregate_trials(configs: np.ndarray, trials: list[dict[str, Any]], n_sensors: int,
                     outliers: OutlierSpec) -> Aggregate:
    """One row per configuration: outlier rejection over its settled trials
    (:func:`scp.acquire.outliers.outlier_mask`), mean and std of the kept ones, counts,
    and the median settle time of the kept trials. Trials with no tracker jump in their
    still phase (the regression window and hold before the settle point, and the averaging
    window) are the trusted ones: when there are any, the test is centred on them.
    A configuration's pressures are those its trials applied (``p_sent``, after a wire's
    quantisation) when the journal records them, else the planned ones."""
    configs = np.array(configs, dtype=float)
    c = len(configs)
    by_cfg: list[list[dict[str, Any]]] = [[] for _ in range(c)]
    for r in trials:
        by_cfg[int(r["config_id"])].append(r)
        if r.get("p_sent") is not None:
            configs[int(r["config_id"])] = r["p_sent"]
    mean = np.full((c, n_sensors, 6), np.nan)
    std = np.full((c, n_sensors, 6), np.nan)
    n_kept = np.zeros(c, int)
    n_dropped = np.zeros(c, int)
    n_unsettled = np.zeros(c, int)
    n_trials = np.zeros(c, int)
    settle = np.full(c, np.nan)
    for k, recs in enumerate(by_cfg):
        n_trials[k] = len(recs)
        ok = [r for r in recs if r["settled"] and r["mean"] is not None]
        n_unsettled[k] = len(recs) - len(ok)
        if not ok:
            n_dropped[k] = len(recs)
            continue
        vals = np.array([r["mean"] for r in ok], dtype=float).reshape(len(ok), n_sensors, 6)
        clean = np.array([not r.get("jumps") for r in ok])
        keep = outlier_mask(vals, outliers.k_mad, outliers.min_mm, outliers.min_deg,
                            trusted=clean)
        n_kept[k] = int(keep.sum())
        n_dropped[k] = len(recs) - n_kept[k]
        if n_kept[k]:
            mean[k], std[k] = kept_mean_std(vals, keep)
            settle[k] = float(np.median([r["settle_time_s"] for r, kp in zip(ok, keep, strict=True)
                                         if kp]))
    return Aggregate(np.arange(c), configs, mean, std, n_kept, n_dropped, n_unsettled,
                     n_trials, settle)


def dataset_frame(agg: Aggregate, actuators: list[str], sensors: list[str]) -> Any:
    """The ``scp.dataset/1`` table (docs/ARCHITECTURE.md)."""
    import pandas as pd

    cols: dict[str, Any] = {"config_id": agg.config_id.astype(np.int64)}
    for a, name in enumerate(actuators):
        cols[f"{name}_kpa"] = agg.pressures[:, a]
    tip = len(sensors) - 1
    for f, name in enumerate(POSE_FIELDS):
        cols[name] = agg.mean[:, tip, f]
    for f, name in enumerate(POSE_FIELDS):
        cols[f"{name}_std"] = agg.std[:, tip, f]
    for s, sname in enumerate(sensors):
        for f, name in enumerate(POSE_FIELDS):
            cols[f"{sname}_{name}"] = agg.mean[:, s, f]
    for s, sname in enumerate(sensors):
        for f, name in enumerate(POSE_FIELDS):
            cols[f"{sname}_{name}_std"] = agg.std[:, s, f]
    cols["n_kept"] = agg.n_kept.astype(np.int64)
    cols["n_dropped"] = agg.n_dropped.astype(np.int64)
    cols["n_unsettled"] = agg.n_unsettled.astype(np.int64)
    cols["settle_time_s"] = agg.settle_time_s
    cols["settled"] = agg.n_kept > 0
    return pd.DataFrame(cols)


def transients_frame(journal: Journal, actuators: list[str]) -> Any:
    """The ``scp.transients/1`` table: one row per tracker sample of every recorded step."""
    import pandas as pd

    recs = [r for r in journal.trials() if r.get("tr_offset") is not None and r["tr_rows"]]
    recs.sort(key=lambda r: r["trial_id"])
    rows = journal.transient_rows()
    n_act = len(actuators)
    if not recs:
        data = np.zeros((0, TR_COLS))
        counts = np.zeros(0, int)
        idx = np.zeros(0, int)
    else:
        counts = np.array([r["tr_rows"] for r in recs])
        idx = np.concatenate([np.arange(r["tr_offset"], r["tr_offset"] + r["tr_rows"])
                              for r in recs])
        data = rows[idx].astype(float)

    def rep(key: str, dtype: Any) -> np.ndarray:
        return np.repeat(np.array([r[key] for r in recs], dtype=dtype), counts)

    cols: dict[str, Any] = {
        "trial_id": rep("trial_id", np.int64), "config_id": rep("config_id", np.int64),
        "pass_id": rep("pass_id", np.int64), "repeat": rep("repeat", np.int64),
        "step": rep("step", np.int64), "t_s": data[:, 0],
    }
    p = np.repeat(np.array([r["p"] for r in recs], dtype=float).reshape(-1, n_act), counts, 0)
    pp = np.repeat(np.array([r["p_prev"] for r in recs], dtype=float).reshape(-1, n_act),
                   counts, 0)
    for a, name in enumerate(actuators):
        cols[f"{name}_kpa"] = p[:, a]
    for a, name in enumerate(actuators):
        cols[f"{name}_kpa_prev"] = pp[:, a]
    for f, name in enumerate(POSE_FIELDS):
        cols[name] = data[:, 1 + f]
    cols["settled"] = rep("settled", bool)
    return pd.DataFrame(cols)


def plan_summary(plan: Plan, configs: np.ndarray, passes: list[list[int]],
                 sched: list[list[ScheduledTrial]]) -> dict[str, Any]:
    from scp.acquire.plan import estimate_rig_time

    n_trials = sum(len(p) for p in sched)
    lengths = [len(p) for p in passes]
    return {
        "plan": str(plan.path), "name": plan.name, "configurations": int(len(configs)),
        "repeats": plan.repeats, "trials": n_trials, "passes_per_repeat": len(passes),
        "passes": len(sched), "pass_length_min": min(lengths) if lengths else 0,
        "pass_length_max": max(lengths) if lengths else 0,
        "estimated_rig_time_s": estimate_rig_time(n_trials, len(sched), plan),
    }
