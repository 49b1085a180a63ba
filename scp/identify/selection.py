"""Model selection over the registry of model kinds (scp/models/), on one set of folds.

One set of k folds (:func:`scp.models.lsq.kfold_indices`, seeded) serves every kind, so their
cross-validated errors are comparable. Each kind fits its own variants and cross-validates
them on those folds (its ``candidates``); a composed kind (gp on a mean) reuses the other
kinds' candidates through :meth:`FitContext.candidates_of`.

``auto`` evaluates every registered kind that is applicable to the data (a kind that is not
says why, and the reason is recorded) and keeps the candidate with the smallest
cross-validated RMS of the 3-D tip error (when the outputs include x, y, z in one unit;
otherwise of the error norm over outputs), or the simplest one (by the kinds'
``simplicity``: affine, then basis, then gp) within :data:`SIMPLER_WITHIN` of it. A single
kind keeps the best of its own candidates by the same rule. Every candidate's CV RMS and
median are returned for ``identification.selection``. Selections made on the same folds
(a basis's degree and thresholds, a GP's hyperparameters) make those kinds' CV errors
slightly optimistic; affine's is not.

Options: each kind declares its own (scp/models/protocol.py); :func:`resolve` gives every
kind to be fitted its options and refuses an option of a kind that is not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scp import models
from scp.errors import InputError
from scp.models.lsq import cv_scores, kfold_indices, position_index, single_threaded_blas
from scp.models.protocol import Candidate

#: ``--kind auto``: every applicable kind, the best by CV kept
AUTO = "auto"
#: A simpler kind is kept when its CV RMS is within this fraction of the best one's.
SIMPLER_WITHIN = 0.02


def choices() -> list[str]:
    """What ``--kind`` accepts: the registered kinds and ``auto``."""
    return [*models.kinds(), AUTO]


def _uses(name: str, seen: set[str]) -> set[str]:
    if name not in seen:
        seen.add(name)
        for other in models.get(name).uses:
            _uses(other, seen)
    return seen


def _owners() -> dict[str, str]:
    """Option name -> the kind declaring it (the first, in registry order)."""
    owners: dict[str, str] = {}
    for name in models.kinds():
        for opt in models.get(name).options:
            owners.setdefault(opt.name, name)
    return owners


def resolve(kind: str | None, given: dict[str, Any]) -> tuple[str, dict[str, dict[str, Any]]]:
    """The kind to fit (``auto`` included) and the options of every kind it evaluates.

    Without ``kind``: the first kind the given options ask for (``implied_by``), else
    :data:`scp.models.DEFAULT` (options that ask for nothing, e.g. ``--basis affine``, then
    mean Eq. 5 itself and are dropped). An option of a kind that is not evaluated is an
    error naming both."""
    owners = _owners()
    unknown = sorted(set(given) - set(owners))
    if unknown:
        raise InputError(f"option {unknown[0]!r} is not an option of any model kind "
                         f"({', '.join(sorted(owners))})")
    if kind is None:
        implied = [n for n in models.kinds() if models.get(n).implied_by(given)]
        kind = implied[0] if implied else models.DEFAULT
        given = given if implied else {}
    if kind not in choices():
        raise InputError(f"kind: {kind!r} is not one of {', '.join(choices())}",
                         argument="kind")
    evaluated = set(models.kinds()) if kind == AUTO else _uses(kind, set())
    for key in given:
        if owners[key] not in evaluated:
            flag = next(o.flag for o in models.get(owners[key]).options if o.name == key)
            raise InputError(f"option '{flag}' is an option of kind {owners[key]}; "
                             f"--kind {kind} does not read it (use --kind {owners[key]} "
                             f"or leave it out)")
    return kind, {name: _options(name, given) for name in evaluated}


def _options(name: str, given: dict[str, Any]) -> dict[str, Any]:
    """Kind ``name``'s options: the given ones parsed, the others their defaults."""
    out = {}
    for opt in models.get(name).options:
        value = given.get(opt.name, opt.default)
        out[opt.name] = opt.parse(value) if opt.name in given and opt.parse else value
    return out


@dataclass
class _Shared:
    folds: list[np.ndarray] | None = None
    cache: dict[str, list[Candidate]] = field(default_factory=dict)
    records: dict[str, Any] = field(default_factory=dict)


class FitContext:
    """What a kind's ``candidates`` and ``build`` get: the data, the folds, its options."""

    def __init__(self, data: Any, n_folds: int, seed: int, lo: np.ndarray, hi: np.ndarray,
                 options: dict[str, dict[str, Any]], kind: str = "",
                 shared: _Shared | None = None):
        self.data, self.n_folds, self.seed, self.lo, self.hi = data, n_folds, seed, lo, hi
        self.all_options, self.kind = options, kind
        self.pos = position_index([c.name for c in data.outputs],
                                  [c.unit for c in data.outputs])
        self._shared = shared if shared is not None else _Shared()

    @property
    def folds(self) -> list[np.ndarray]:
        """The k folds every kind is cross-validated on (index arrays)."""
        if self._shared.folds is None:
            self._shared.folds = kfold_indices(self.data.n_configurations, self.n_folds,
                                               self.seed)
        return self._shared.folds

    @property
    def options(self) -> dict[str, Any]:
        return self.all_options.get(self.kind, {})

    @property
    def records(self) -> dict[str, Any]:
        return self._shared.records

    def for_kind(self, name: str) -> FitContext:
        return FitContext(self.data, self.n_folds, self.seed, self.lo, self.hi,
                          self.all_options, name, self._shared)

    def record(self, key: str, value: Any) -> None:
        """An ``identification`` section of a kind that was evaluated (the basis kind's
        ``basis_selection``)."""
        self._shared.records[key] = value

    def candidates_of(self, name: str) -> list[Candidate]:
        """The candidates of kind ``name`` on these folds, scored (computed once)."""
        if name not in self._shared.cache:
            if name not in self.all_options:  # a kind used by another with defaults
                self.all_options[name] = _options(name, {})
            cands = models.get(name).candidates(self.for_kind(name))
            for c in cands:
                c.scores = cv_scores(self.data.Y, c.cv, self.pos)
            self._shared.cache[name] = cands
        return self._shared.cache[name]


@dataclass
class Selection:
    """The outcome of :func:`select`: the chosen candidate and the ones it was chosen from."""

    chosen: Candidate
    candidates: list[Candidate]
    criterion: str
    left_out: dict[str, str]

    def table(self) -> list[dict[str, Any]]:
        return [{"kind": c.kind, "cv_rms": c.scores["cv_rms"],
                 "cv_median": c.scores["cv_median"], "chosen": c is self.chosen,
                 "seconds": round(c.seconds, 2), **c.row} for c in self.candidates]


def select(ctx: FitContext, kind: str) -> Selection:
    """Every candidate of ``kind`` (of every applicable kind for ``auto``) on the context's
    folds; the simplest within :data:`SIMPLER_WITHIN` of the best CV RMS kept."""
    left_out: dict[str, str] = {}
    if kind == AUTO:
        names = sorted(models.kinds(), key=lambda n: models.get(n).simplicity)
    else:
        names = [kind]
    pool: list[Candidate] = []
    with single_threaded_blas():
        for name in names:
            reason = models.get(name).applicable(ctx.for_kind(name))
            if reason is not None:
                if kind != AUTO:
                    raise InputError(f"--kind {name}: {reason}")
                left_out[name] = reason
                continue
            pool.extend(ctx.candidates_of(name))
    # the simplest candidate within SIMPLER_WITHIN of the best CV RMS: a GP on the noise of
    # affine data does not win by luck of the folds
    best = min(c.scores["cv_rms"] for c in pool)
    chosen = next(c for c in pool if c.scores["cv_rms"] <= best * (1.0 + SIMPLER_WITHIN))
    crit = ("smallest cross-validated RMS of the 3-D tip error" if ctx.pos is not None else
            "smallest cross-validated RMS of the error norm over outputs")
    return Selection(chosen, pool, crit, left_out)


__all__ = ["AUTO", "SIMPLER_WITHIN", "FitContext", "Selection", "choices", "resolve", "select"]
