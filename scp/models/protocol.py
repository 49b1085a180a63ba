"""The model-kind protocol: what a kind implements to be identified, saved, solved, described.

A *model kind* is one module (or an installed plug-in, entry-point group
``scp.model_kinds``, see docs/plugins.md) that exports ``KIND``, an object with:

``name: str``
    The registry name, written as ``kind:`` in the model file and given to
    ``scp identify --kind``.
``label: str``
    A human label for tables (``scp identify``'s kind comparison, describe).
``simplicity: int``
    Order of simplicity for ``auto``: among the kinds within 2 % of the best CV RMS, the
    lowest ``simplicity`` is kept (affine 0, basis 10, gp 30; pick a number in between).
``options: tuple[KindOption, ...]``
    The ``scp identify`` options the kind reads (``--NAME VALUE``, parsed by
    ``KindOption.parse``); the command builds its options from the registry. An option
    given for a kind that is not fitted is an error naming both. ``KindOption.default`` is
    the value when the option is not given. The Python API takes them as
    ``scp.identify(..., options={"name": value})`` (``basis`` and ``threshold`` also as
    keywords).
``implied_by(given: dict) -> bool``
    Whether options given without ``--kind`` ask for this kind (the basis kind: ``--basis
    quadratic``); the default kind is :data:`scp.models.DEFAULT`.
``uses: tuple[str, ...]``
    Other kinds whose candidates this kind builds on (the gp kind's means); their options
    are accepted with this kind.
``applicable(ctx: FitContext) -> str | None``
    None, or a one-line reason the kind cannot be fitted to this data (a pcc kind without
    segments). ``--kind NAME`` then fails with the reason (exit 2); ``auto`` leaves the kind
    out and records the reason under ``identification.selection.left_out``.
``candidates(ctx: FitContext) -> list[Candidate]``
    Fit the kind's variants and cross-validate each on the GIVEN folds ``ctx.folds``
    (refit on the other folds, predict the held-out one): ``Candidate.cv`` (N, m).
    ``ctx.data`` is the dataset (``.P``, ``.Y``, ``.inputs``, ``.outputs``, ``.meta``: the
    dataset's metadata, e.g. rig-declared segments), ``ctx.options`` this kind's options,
    ``ctx.candidates_of(name)`` another kind's candidates on the same folds (cached: a
    composed kind, e.g. gp on a mean, reuses them). A candidate that may serve as another
    kind's mean sets ``Candidate.refit(train) -> predict(rows)`` (fit on the training
    rows, predict rows; both a boolean mask, an index array or ``slice(None)`` for all).
``build(ctx: FitContext, cand: Candidate) -> Built``
    The final model of the chosen candidate fitted on all data: the model object, its
    in-sample predictions, the CV predictions its metrics report, and its part of the
    ``identification`` section (``method``, ...). Metrics are computed by the stage for
    every kind from (measured, predicted, CV).
``from_doc(doc: dict, inputs: list[Channel], outputs: list[Channel], path) -> ModelBase``
    Read the kind's part of a model file (errors: one line naming the file and field);
    ``doc_keys`` lists the top-level fields it reads.
``describe(doc: dict) -> dict`` / ``describe_line(contents: dict) -> str``
    What ``scp describe`` shows of the kind (from the file, not a loaded model: describe
    also reads files that do not load): ``describe`` adds to the JSON contents,
    ``describe_line`` ends the "model kind" line, and an optional
    ``describe_lines(contents) -> list[str]`` adds lines of its own (a physical model's
    fitted segment lengths); ``describe_candidate(row: dict) -> str`` one line for the
    kind's row in the selection table.

The model object a kind builds is a :class:`ModelBase`: ``predict(P)`` (N, m),
``jacobian(P)`` (N, m, n), ``predict_std(P)`` (N, m), ``doc_body()`` (its fields of the
file), ``label`` and ``summary_lines(unit)`` (describe/report/identify), ``affine_part()``
((K, c) for the exact QP solver when the model is Eq. 5 itself, else None: any other model
is solved by scp.solve.gauss_newton.GaussNewtonLSQ through ``predict``/``jacobian`` only),
``linear_part()`` (the x = K phi(p) + c model it is or contains, for the transfer
functions; None if none), ``coefficient_std(P)`` (the mean's own parameter std when the
model is a mean, or None). The solvers, describe and report ask these, never the name.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from scp.model import Channel
    from scp.uncertainty import DataRegion


@dataclass(frozen=True)
class KindOption:
    """An ``scp identify --NAME VALUE`` option of one kind (``name`` with underscores)."""

    name: str
    help: str
    default: Any = None
    metavar: str = "VALUE"
    choices: tuple[str, ...] | None = None
    parse: Callable[[str], Any] | None = None   # text -> value (InputError when bad)

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")


@dataclass
class Candidate:
    """One variant of a kind, cross-validated on the given folds."""

    kind: str
    cv: np.ndarray                       # (N, m) out-of-fold predictions
    cv_std: np.ndarray | None = None     # (N, m) out-of-fold predicted std, if the kind has one
    row: dict[str, Any] = field(default_factory=dict)   # its extra keys in the selection table
    state: Any = None                    # what the kind needs to build it
    refit: Callable[[np.ndarray], Callable[[np.ndarray], np.ndarray]] | None = None
    scores: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0


@dataclass
class Built:
    """What a kind's ``build`` returns: the model on all data and how it was fitted."""

    model: ModelBase
    predictions: np.ndarray                    # (N, m) in-sample
    cv: np.ndarray | None                      # (N, m) out-of-fold, for the metrics
    identification: dict[str, Any]             # method, [condition...], residual_dof, folds
    stderr: list[tuple[list[float], float]] | None = None   # per output (gain, offset) SE
    #: keys of ``identification`` written after the selection section (the gp kind's ``gp``)
    after_selection: tuple[str, ...] = ()


class ModelBase:
    """What every model kind's model is: channels, the data region, the sections
    ``scp identify`` adds (``extra``), and the evaluation the solvers use."""

    inputs: list[Channel]
    outputs: list[Channel]
    extra: dict[str, Any]
    region: DataRegion | None
    kind: str = ""
    label: str = ""
    #: the regressors' name in the identify console's condition line
    regressors: str = "phi(P)"

    # -------------------------------------------------------- to implement
    def predict(self, pressures: np.ndarray) -> np.ndarray:  # pragma: no cover - protocol
        raise NotImplementedError

    def jacobian(self, pressures: np.ndarray) -> np.ndarray:  # pragma: no cover - protocol
        raise NotImplementedError

    def doc_body(self) -> dict[str, Any]:  # pragma: no cover - protocol
        """The kind's fields of the model file (after ``outputs``)."""
        raise NotImplementedError

    # -------------------------------------------------------- optional
    def predict_std(self, pressures: np.ndarray) -> np.ndarray:
        """Predictive std of a measurement per output, (N, m) ((m,) for a vector); NaN when
        the kind has none."""
        p = np.asarray(pressures, dtype=float)
        out = np.full((np.atleast_2d(p).shape[0], len(self.outputs)), np.nan)
        return out[0] if p.ndim == 1 else out

    def coefficient_std(self, P: np.ndarray) -> np.ndarray | None:
        return None

    def affine_part(self) -> tuple[np.ndarray, np.ndarray] | None:
        return None

    def linear_part(self) -> Any:
        return None

    def summary_lines(self, unit: str) -> list[str]:
        """Kind-specific lines for the identify console (e.g. a basis's thresholds)."""
        return []

    def json_keys(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """The kind's fields ``scp identify --json`` shows: (before inputs, after outputs)."""
        return (), tuple(self.doc_body())

    # -------------------------------------------------------- shared
    @property
    def is_affine(self) -> bool:
        """True when the model is Eq. 5 itself (solved exactly by the QP solver)."""
        return self.affine_part() is not None

    @property
    def p_min(self) -> np.ndarray:
        return np.array([c.min for c in self.inputs])

    @property
    def p_max(self) -> np.ndarray:
        return np.array([c.max for c in self.inputs])

    @property
    def input_names(self) -> list[str]:
        return [c.name for c in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [c.name for c in self.outputs]

    def extrapolating(self, pressures: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flags (N,), distance (N,)): outside the measured input box or far from every
        measured configuration (scp.uncertainty.DataRegion); all False and NaN distance for
        a model without a ``data_region``."""
        P = np.atleast_2d(np.asarray(pressures, dtype=float))
        if self.region is None:
            return np.zeros(P.shape[0], dtype=bool), np.full(P.shape[0], np.nan)
        return self.region.extrapolating(P)

    def save(self, path: str | os.PathLike,
             made_from: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write the ``scp.model/1`` artefact atomically (:func:`scp.model.save_model`)."""
        from scp.model import save_model

        return save_model(path, self, inputs=made_from)

    def layout(self, head: dict[str, Any], body: dict[str, Any], tail: dict[str, Any],
               after: dict[str, Any] | None = None) -> dict[str, Any]:
        """The file's field order: kind, head, inputs, outputs, body, the identify sections,
        tail, data_region, after."""
        doc: dict[str, Any] = {"kind": self.kind, **head,
                               "inputs": [c.to_doc(True) for c in self.inputs],
                               "outputs": [c.to_doc(False) for c in self.outputs], **body}
        doc.update(self.extra)
        doc.update(tail)
        if self.region is not None:
            doc["data_region"] = self.region.to_doc()
        doc.update(after or {})
        return doc

    def to_doc(self) -> dict[str, Any]:
        return self.layout({}, self.doc_body(), {})
