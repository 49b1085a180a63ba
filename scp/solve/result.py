"""What the solve stage returns: :class:`SolveResult`, the solutions with what they answer.

:class:`scp.solve.solutions.Solutions` is the solver's own output (arrays only); a
``SolveResult`` is the same rows with the model, the targets and their names, so it can
say what it is (:meth:`SolveResult.record`, :meth:`SolveResult.columns`,
:meth:`SolveResult.summary`) and write itself (:meth:`SolveResult.save`: one target as a
``scp.solution/1`` YAML, many as a ``scp.solutions/1`` Parquet). The streamed run
(scp/solve/stream.py) makes one per batch and sums their summaries.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scp.errors import InputError
from scp.solve.solutions import Solutions


@dataclass
class SolveResult(Solutions):
    """:class:`Solutions` for ``targets`` (N, m) named ``names``, solved on ``model``."""

    model: Any = None
    targets: np.ndarray | None = None
    names: list[str] | None = None
    made_from: dict[str, Any] = field(default_factory=dict)
    _columns: dict[str, Any] | None = field(default=None, repr=False)

    @classmethod
    def of(cls, sol: Solutions, model: Any, targets: np.ndarray, names: list[str] | None = None,
           made_from: dict[str, Any] | None = None) -> SolveResult:
        """The solver's ``sol`` with the model, targets and names it answers."""
        fields = {f: getattr(sol, f) for f in
                  ("pressures", "predicted", "residual", "active", "stationarity",
                   "complementarity", "reachable", "iterations", "mode", "reach_tol", "notes")}
        return cls(**fields, model=model, targets=np.asarray(targets, dtype=float),
                   names=list(names) if names is not None
                   else [f"t{i + 1}" for i in range(len(sol))],
                   made_from=dict(made_from or {}))

    def record(self, i: int) -> dict[str, Any]:
        """Target ``i`` as a plain dict (the --json output, the YAML solution's body)."""
        from scp.solve import solution_record

        return solution_record(self.model, self, i, self.targets[i])

    def columns(self) -> dict[str, Any]:
        """The ``scp.solutions/1`` table's columns (computed once: predicted std and the
        extrapolation flags included)."""
        if self._columns is None:
            from scp.solve import solution_columns

            self._columns = solution_columns(self.model, self, self.targets, self.names)
        return self._columns

    def summary(self, output: str | os.PathLike | None = None) -> dict[str, Any]:
        """Counts and worst figures: targets, reachable, unreachable, extrapolating, the
        largest residual and KKT stationarity, the mode (and where the table went)."""
        n = len(self)
        n_unreach = int(np.sum(~self.reachable))
        return {"targets": n, "reachable": n - n_unreach, "unreachable": n_unreach,
                "extrapolating": int(np.sum(self.columns()["extrapolating"])),
                "max_residual_mm": float(self.residual.max()) if n else 0.0,
                "max_kkt_stationarity": float(self.stationarity.max()) if n else 0.0,
                "mode": self.mode, "output": None if output is None else str(output)}

    def table_meta(self) -> dict[str, Any]:
        """The ``scp.solutions/1`` metadata beside the header (:func:`table_meta`)."""
        return table_meta(self.model, self.mode, self.reach_tol)

    def save(self, path: str | os.PathLike) -> dict[str, Any]:
        """Write the solutions atomically: ``.yaml``/``.yml`` for one target (the
        ``scp.solution/1`` record), ``.parquet`` for any number (``scp.solutions/1``)."""
        suffix = Path(path).suffix.lower()
        if suffix in (".yaml", ".yml"):
            if len(self) != 1:
                raise InputError(f"{path}: a YAML solution holds one target, not {len(self)} "
                                 "(use a .parquet file)", argument="output")
            from scp.artefacts import write_yaml

            return write_yaml(path, "solution", self.record(0), inputs=self.made_from)
        if suffix != ".parquet":
            raise InputError(f"{path}: use a .yaml file for one target or .parquet for many",
                             argument="output")
        from scp.artefacts import parquet_stream

        with parquet_stream(path, "solutions", inputs=self.made_from,
                            meta=self.table_meta()) as write:
            write(self.columns())
        return {}


def table_meta(model: Any, mode: str, reach_tol: float) -> dict[str, Any]:
    """The ``scp.solutions/1`` metadata beside the header: mode, tolerance, channels."""
    return {"mode": mode, "reach_tol": reach_tol,
            "inputs": [ch.to_doc(True) for ch in model.inputs],
            "outputs": [ch.to_doc(False) for ch in model.outputs]}
