"""What a closed-loop reach returns (scp/reach/loop.py): one row per measured set-point
(:class:`ReachIteration`), one outcome per target (:class:`TargetReach`), the whole run
(:class:`ReachResult`: its summary, its ``scp.reach/1`` table and :meth:`ReachResult.save`,
which writes the table, the summary and the figure together), and what the progress
callback receives (:class:`ReachProgress`)."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scp.errors import InputError

STATUSES = ("converged", "unreachable", "stalled", "max-iter", "unmeasurable")


@dataclass
class ReachIteration:
    """One measured set-point: iteration 0 is the open-loop solution, k >= 1 the corrections."""

    target: int
    name: str
    iteration: int
    pressures: np.ndarray            # the commanded set-point (kPa)
    measured: np.ndarray | None      # the clean window mean (model outputs); None if none
    error_mm: float                  # |measured - target| (NaN without a clean window)
    truth: np.ndarray | None         # noise-free loading-branch position (simulator only)
    truth_error_mm: float | None
    rig_s: float                     # rig seconds of this iteration (vent, move, settle)
    vented: bool                     # approached from a vent
    remeasured: int                  # windows set aside (unsettled or a tracker jump)
    clean: bool                      # a clean window was had (used to update)
    accepted: bool                   # the new best point
    step_kpa: float                  # max |p - p_best_before| (0 for the open-loop start)
    trust_kpa: float                 # the trust region this step was limited to
    predicted_mm: float | None       # the error the step's linear model predicted
    # the settled window as a dataset row needs it (scp.rig.base.POSE_FIELDS order):
    pose: np.ndarray | None = None   # the tip's full zeroed pose, window mean
    pose_std: np.ndarray | None = None   # ... the window's standard deviation
    n_window: int = 0                # samples averaged
    t_s: float = math.nan            # rig time at the end of the window
    sent: np.ndarray | None = None   # the pressures the rig was given (a wire rounds them)

    @property
    def applied(self) -> np.ndarray:
        """What the rig was given: ``sent``, else the set-point (a rig that rounds nothing)."""
        return self.pressures if self.sent is None else self.sent


@dataclass
class TargetReach:
    """The outcome of one target: the best measured point and how the loop ended."""

    index: int
    name: str
    target: np.ndarray
    status: str                      # one of STATUSES
    reason: str                      # one line: why the loop stopped
    pressures: np.ndarray            # the best set-point
    measured: np.ndarray | None
    error_mm: float
    truth: np.ndarray | None
    truth_error_mm: float | None
    open_loop_error_mm: float
    iterations: int                  # corrections made (0: the open loop was within tol)
    rig_s: float
    model_reachable: bool            # the model's own verdict on the target

    @property
    def converged(self) -> bool:
        return self.status == "converged"


@dataclass
class ReachProgress:
    """What the progress callback receives after every measured set-point."""

    target: int
    n_targets: int
    name: str
    iteration: int
    error_mm: float
    done: bool                       # the target is finished (status set)
    status: str | None = None


@dataclass
class ReachResult:
    """What :func:`scp.reach.reach` returns: every finished target and every measured
    set-point; :meth:`summary`, :meth:`frame` and :meth:`save` (its artefacts)."""

    targets: list[TargetReach]
    iterations: list[ReachIteration]
    method: str
    approach: str
    tol_mm: float
    max_iter: int
    step_kpa: float
    output_names: list[str]
    input_names: list[str]
    has_truth: bool
    extra: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The summary (also the ``--json`` output): counts, final error statistics over the
        targets that had a clean measurement, iterations, rig seconds, and the RMS error
        after each iteration (a finished target counts with its final error)."""
        fin = [t for t in self.targets if np.isfinite(t.error_mm)]
        err = np.array([t.error_mm for t in fin])
        its = np.array([t.iterations for t in self.targets])
        per_it = []
        n_it = max([r.iteration for r in self.iterations], default=0)
        by_target: dict[int, list[ReachIteration]] = {}
        for r in self.iterations:
            by_target.setdefault(r.target, []).append(r)
        for k in range(n_it + 1):
            vals = []
            for t in self.targets:
                best = math.inf
                for r in by_target.get(t.index, []):
                    if r.iteration <= k and r.clean:
                        best = min(best, r.error_mm)
                if np.isfinite(best):
                    vals.append(best)
            per_it.append(_rms(vals))
        truth = [t.truth_error_mm for t in fin if t.truth_error_mm is not None]
        status = {s: sum(t.status == s for t in self.targets) for s in STATUSES}
        out: dict[str, Any] = {
            "targets": len(self.targets),
            "converged": status["converged"],
            "unreachable": status["unreachable"],
            "status": status,
            "method": self.method,
            "approach": self.approach,
            "tol_mm": self.tol_mm,
            "max_iter": self.max_iter,
            "step_kpa": self.step_kpa,
            "rms_mm": _rms(err),
            "median_mm": _stat(np.median, err),
            "p95_mm": _stat(lambda a: np.percentile(a, 95), err),
            "max_mm": _stat(np.max, err),
            "open_loop_rms_mm": _rms([t.open_loop_error_mm for t in self.targets
                                      if np.isfinite(t.open_loop_error_mm)]),
            "median_iterations": float(np.median(its)) if len(its) else None,
            "max_iterations": int(its.max()) if len(its) else None,
            "truth_rms_mm": _rms(truth) if self.has_truth else None,
            "truth_max_mm": _stat(np.max, np.array(truth)) if self.has_truth else None,
            "rig_seconds_per_target": (float(np.mean([t.rig_s for t in self.targets]))
                                       if self.targets else None),
            "rig_seconds_total": float(sum(t.rig_s for t in self.targets)),
            "vents": int(sum(r.vented for r in self.iterations)),
            "windows_remeasured": int(sum(r.remeasured for r in self.iterations)),
            "per_iteration_rms_mm": per_it,
            "not_converged": [{"name": t.name, "status": t.status, "reason": t.reason,
                               "error_mm": _num(t.error_mm)}
                              for t in self.targets if not t.converged],
        }
        out.update(self.extra)
        return out

    def frame(self) -> Any:
        """The ``scp.reach/1`` table: one row per target per iteration (pandas)."""
        import pandas as pd

        m, n = len(self.output_names), len(self.input_names)
        fin = {t.index: t for t in self.targets}
        rows = self.iterations
        cols: dict[str, Any] = {
            "name": [r.name for r in rows],
            "target_index": np.array([r.target for r in rows], dtype=np.int64),
            "iteration": np.array([r.iteration for r in rows], dtype=np.int64),
        }
        tgt = np.array([fin[r.target].target for r in rows]).reshape(len(rows), m)
        P = np.array([r.applied for r in rows]).reshape(len(rows), n)
        meas = np.array([r.measured if r.measured is not None else np.full(m, np.nan)
                         for r in rows]).reshape(len(rows), m)
        for j, c in enumerate(self.output_names):
            cols[f"target_{c}"] = tgt[:, j]
        for j, c in enumerate(self.input_names):
            cols[c] = P[:, j]
        for j, c in enumerate(self.output_names):
            cols[f"measured_{c}"] = meas[:, j]
        for j, c in enumerate(self.output_names):
            cols[f"error_{c}"] = meas[:, j] - tgt[:, j]
        cols["error_3d_mm"] = np.array([r.error_mm for r in rows], dtype=float)
        if self.has_truth:
            tr = np.array([r.truth for r in rows]).reshape(len(rows), m)
            for j, c in enumerate(self.output_names):
                cols[f"truth_{c}"] = tr[:, j]
            cols["truth_error_3d_mm"] = np.array([r.truth_error_mm for r in rows], dtype=float)
        from scp.rig.base import POSE_FIELDS

        nan6 = np.full(len(POSE_FIELDS), np.nan)
        for key, label in (("pose", "tip_{}"), ("pose_std", "tip_{}_std")):
            V = np.array([getattr(r, key) if getattr(r, key) is not None else nan6
                          for r in rows]).reshape(len(rows), len(POSE_FIELDS))
            for j, f in enumerate(POSE_FIELDS):
                cols[label.format(f)] = V[:, j]
        cols["n_window"] = np.array([r.n_window for r in rows], dtype=np.int64)
        cols["t_s"] = np.array([r.t_s for r in rows], dtype=float)
        cols["rig_s"] = np.array([r.rig_s for r in rows], dtype=float)
        cols["vented"] = np.array([r.vented for r in rows], dtype=bool)
        cols["remeasured"] = np.array([r.remeasured for r in rows], dtype=np.int64)
        cols["clean"] = np.array([r.clean for r in rows], dtype=bool)
        cols["accepted"] = np.array([r.accepted for r in rows], dtype=bool)
        cols["step_kpa"] = np.array([r.step_kpa for r in rows], dtype=float)
        cols["trust_kpa"] = np.array([r.trust_kpa for r in rows], dtype=float)
        cols["predicted_error_mm"] = np.array([np.nan if r.predicted_mm is None
                                               else r.predicted_mm for r in rows], dtype=float)
        cols["status"] = [fin[r.target].status for r in rows]
        return pd.DataFrame(cols)

    def save(self, output: str | os.PathLike, inputs: dict[str, str],
             extra: dict[str, Any] | None = None, *, plot: bool = True,
             title: str = "") -> dict[str, Any]:
        """Write the artefacts together (docs/ARCHITECTURE.md, reach): the ``scp.reach/1``
        table at ``output``, the figure (.png beside it, unless ``plot`` is false) and the
        ``scp.reach-summary/1`` YAML (.yaml beside it); all or none appear. ``inputs``: the
        files it was made from (their ``made_from``); ``extra``: keys added to the summary
        (the rig, the wall time, ...). Returns the summary as written."""
        from scp.artefacts import write_parquet, write_yaml, written_together

        out, yaml_path, png_path = artefact_paths(output)
        summary = self.summary()
        summary.update(extra or {})
        with written_together():          # the table, summary and figure appear together
            write_parquet(out, "reach", self.frame(), inputs=inputs)
            if plot:
                from scp.report import reach_figure

                reach_figure(png_path, self, title)
                summary["report_png"] = str(png_path)
            summary["table"] = str(out)
            write_yaml(yaml_path, "reach-summary", {"summary": summary}, inputs=inputs)
        return summary


def artefact_paths(output: str | os.PathLike) -> tuple[Path, Path, Path]:
    """The table ``output`` (a .parquet in an existing folder) and the summary (.yaml) and
    figure (.png) beside it; InputError naming ``-o`` otherwise (checked before a rig
    moves)."""
    out = Path(output)
    if out.suffix.lower() != ".parquet":
        raise InputError(f"-o {output}: the reach table is a .parquet file")
    if not out.parent.exists():
        raise InputError(f"-o {output}: folder {out.parent} does not exist")
    return out, out.with_suffix(".yaml"), out.with_suffix(".png")


def _rms(v: Any) -> float | None:
    a = np.asarray(v, dtype=float)
    return float(np.sqrt(np.mean(a * a))) if a.size else None


def _stat(f: Callable[[np.ndarray], Any], a: np.ndarray) -> float | None:
    return float(f(a)) if len(a) else None


def _num(v: float | None) -> float | None:
    return None if v is None or not np.isfinite(v) else float(v)
