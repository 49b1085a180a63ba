"""The model artefact (``scp.model/1``): the quasi-static map from inputs to outputs.

The affine kind is the paper's Eq. 5, x_i = sum_j K_ij p_j + c_i, for any number of
inputs and outputs. The basis kind is linear in the features phi(p) of a
:class:`scp.basis.Basis` instead (effective pressures above a threshold, and their products
up to degree 3): x_i = sum_k K_ik phi_k(p) + c_i. An affine model can be written by hand::

    schema: scp.model/1
    kind: affine
    inputs:  [{name: p1, unit: kPa, min: 0, max: 500}, ...]
    outputs: [{name: x, unit: mm}, ...]
    gain:   [[...], ...]     # rows = outputs, columns = inputs
    offset: [...]

A basis model adds ``kind: basis`` and ``basis: {degree, threshold, scale, features}``; its
``gain`` has one column per feature. A gp model (``kind: gp``) is such a mean model (affine
or basis, in ``gain``/``offset``/``basis``) plus a Gaussian process on its residuals
(``gp:``, see scp/gp.py). Every kind may carry ``uncertainty:`` (the least-squares
prediction std, scp/uncertainty.py; the gp kind's std comes from its GP) and
``data_region:`` (the measured input box and the data points for the extrapolation flag).

``scp identify`` adds ``metrics``, ``transfer_functions`` and ``data`` sections; they are
kept verbatim in :attr:`Model.extra` and written back unchanged.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scp.artefacts import as_float, as_numbers, check_keys, near_miss, read_yaml, write_yaml
from scp.artefacts import field as field_
from scp.basis import Basis
from scp.errors import InputError

if TYPE_CHECKING:   # read only from files that have them (import cost off `scp solve`)
    from scp.gp import ResidualGP
    from scp.uncertainty import DataRegion, LinearStd

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class Channel:
    """One model input (an actuator) or output (a pose coordinate)."""

    name: str
    unit: str = ""
    min: float = -math.inf
    max: float = math.inf

    @property
    def column(self) -> str:
        """The column name scp uses for this channel, unit included: ``p1_kpa``, ``x_mm``."""
        return f"{self.name}_{self.unit.lower()}" if self.unit else self.name

    def to_doc(self, bounds: bool) -> dict[str, Any]:
        doc: dict[str, Any] = {"name": self.name, "unit": self.unit}
        if bounds:
            doc["min"] = self.min
            doc["max"] = self.max
        return doc


@dataclass
class Model:
    """x = K phi(p) + c with per-input bounds p_min <= p <= p_max (Eq. 8).

    With the identity basis (the default) phi(p) = p and this is the paper's Eq. 5."""

    inputs: list[Channel]
    outputs: list[Channel]
    gain: np.ndarray
    offset: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)
    basis: Basis | None = None
    gp: ResidualGP | None = None            # kind gp: the GP on the mean model's residuals
    uncertainty: LinearStd | None = None    # affine/basis: the least-squares prediction std
    region: DataRegion | None = None        # the data's input region (extrapolation flags)

    def __post_init__(self) -> None:
        if self.basis is None:
            self.basis = Basis(tuple(c.name for c in self.inputs))
        self.gain = np.asarray(self.gain, dtype=float).reshape(len(self.outputs),
                                                               self.basis.n_features)
        self.offset = np.asarray(self.offset, dtype=float).reshape(len(self.outputs))

    @property
    def kind(self) -> str:
        if self.gp is not None:
            return "gp"
        return "affine" if self.basis.is_identity else "basis"

    @property
    def is_affine(self) -> bool:
        """True when the model is Eq. 5 itself (``gain`` is K, one column per input)."""
        return self.basis.is_identity and self.gp is None

    @property
    def mean_kind(self) -> str:
        """The kind of the least-squares part: affine or basis (a gp model's mean)."""
        return "affine" if self.basis.is_identity else "basis"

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

    @property
    def feature_names(self) -> list[str]:
        return self.basis.names

    def predict(self, pressures: np.ndarray) -> np.ndarray:
        """x = K phi(p) + c (Eq. 5 for the identity basis), for a (n_inputs,) vector or an
        (N, n_inputs) batch. Row by row: a point's value does not depend on the batch it is
        evaluated in (no BLAS kernel choice by batch size), which the solvers' batch
        invariance relies on."""
        p = np.asarray(pressures, dtype=float)
        if self.is_affine:
            out = np.einsum("Nn,mn->Nm", np.atleast_2d(p), self.gain) + self.offset
        else:
            out = np.einsum("Nf,mf->Nm", self.basis.features(p), self.gain) + self.offset
        if self.gp is not None:
            out = out + self.gp.predict(np.atleast_2d(p))
        return out[0] if p.ndim == 1 else out

    def jacobian(self, pressures: np.ndarray) -> np.ndarray:
        """dx/dp: (N, n_outputs, n_inputs) for an (N, n_inputs) batch ((m, n) for a vector).

        dx_i/dp_j = sum_f K_if d phi_f/d e_j * de_j/dp_j, with d phi_f / d e_j a constant or a
        lower-degree feature (:meth:`Basis.derivative_terms`): one contraction of the
        lower features with a (lower, outputs, inputs) coefficient array, row by row."""
        p = np.asarray(pressures, dtype=float)
        P = np.atleast_2d(p)
        m, n = len(self.outputs), len(self.inputs)
        if self.is_affine:
            J = np.broadcast_to(self.gain, (P.shape[0], m, n)).copy()
        else:
            e, de = self.basis.effective(P)
            low = self.basis.lower_features(self.basis._monomials(e))
            df, dj, dl, dk = self.basis.derivative_terms()
            D = np.zeros((low.shape[1], m, n))
            np.add.at(D, (dl, slice(None), dj), (self.gain[:, df] * dk).T)
            J = np.einsum("Nl,lk->Nk", low, D.reshape(low.shape[1], m * n)).reshape(-1, m, n)
            J *= de[:, None, :]
        if self.gp is not None:
            J = J + self.gp.jacobian(P)
        return J[0] if p.ndim == 1 else J

    def predict_std(self, pressures: np.ndarray) -> np.ndarray:
        """Predictive standard deviation of a measurement per output, (N, m) ((m,) for a
        vector): the least-squares prediction interval's (affine, basis), or for kind gp the
        GP's combined with the mean's coefficient std (so it grows away from the data where
        the GP's own prior saturates); NaN for a model without either (written by hand)."""
        p = np.asarray(pressures, dtype=float)
        P = np.atleast_2d(p)
        if self.gp is not None:
            out = self.gp.predict_std(P)
            if self.uncertainty is not None:  # and the mean's own coefficient uncertainty
                F = P if self.basis.is_identity else self.basis.features(P)
                out = np.hypot(out, self.uncertainty.parameter_std(F))
        elif self.uncertainty is not None:
            F = P if self.is_affine else self.basis.features(P)
            out = self.uncertainty.predict_std(F)
        else:
            out = np.full((P.shape[0], len(self.outputs)), np.nan)
        return out[0] if p.ndim == 1 else out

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
        """Write the ``scp.model/1`` artefact atomically (:func:`save_model`)."""
        return save_model(path, self, inputs=made_from)

    def to_doc(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"kind": self.kind}
        if not self.basis.is_identity:
            doc["basis"] = self.basis.to_doc()
        doc.update({
            "inputs": [c.to_doc(True) for c in self.inputs],
            "outputs": [c.to_doc(False) for c in self.outputs],
            "gain": self.gain.tolist(),
            "offset": self.offset.tolist(),
        })
        doc.update(self.extra)
        if self.uncertainty is not None:
            doc["uncertainty"] = self.uncertainty.to_doc()
        if self.region is not None:
            doc["data_region"] = self.region.to_doc()
        if self.gp is not None:
            doc["gp"] = self.gp.to_doc()
        return doc


_CORE_KEYS = {"schema", "scp_version", "created", "made_from", "inputs", "outputs", "gain",
              "offset", "kind", "basis", "gp", "uncertainty", "data_region"}
#: the sections ``scp identify`` adds (kept verbatim in Model.extra), and a free-text note
MODEL_SECTIONS = ("identification", "metrics", "position_error", "data", "warnings",
                  "transfer_functions", "note")
KINDS = ("affine", "basis", "gp")


def parse_channels(doc: Any, path: str | os.PathLike, key: str, bounds: bool,
                   label: str = "field") -> list[Channel]:
    """The channel list ``doc[key]`` of a model file (label 'field') or of a dataset's
    metadata (label 'metadata field'): names, units and, with ``bounds``, min and max."""
    items = doc.get(key)
    if items is None:
        raise InputError(f"{path}: {label} '{key}' is missing{near_miss(key, doc)}")
    if not isinstance(items, list) or not items:
        raise InputError(f"{path}: {label} '{key}' must be a non-empty list")
    out: list[Channel] = []
    for i, item in enumerate(items):
        where = f"{key}[{i}]"
        if not isinstance(item, dict):
            raise InputError(f"{path}: {label} '{where}' must be a mapping with 'name'")
        name = item.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            raise InputError(f"{path}: {label} '{where}.name' must be an identifier, "
                             f"got {name!r}")
        unit = item.get("unit", "")
        if not isinstance(unit, str):
            raise InputError(f"{path}: {label} '{where}.unit' must be a string")
        lo, hi = -math.inf, math.inf
        if bounds:
            for b in ("min", "max"):
                if item.get(b) is None:
                    raise InputError(f"{path}: {label} '{where}.{b}' is missing")
            lo = as_float(item["min"], path, f"{where}.min")
            hi = as_float(item["max"], path, f"{where}.max")
            if lo > hi:
                raise InputError(f"{path}: {label} '{where}': min {lo:g} is above max {hi:g}")
        out.append(Channel(name, unit, lo, hi))
    names = [c.name for c in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"{path}: {label} '{key}' names '{dup[0]}' twice")
    return out


def _matrix(value: Any, shape: tuple[int, ...], path: Path, key: str) -> np.ndarray:
    if not isinstance(value, list):
        raise InputError(f"{path}: field '{key}' must be a list of numbers, got "
                         f"{type(value).__name__ if value is not None else 'nothing'}")
    arr = as_numbers(value, path, key)
    if arr.shape != shape:
        raise InputError(f"{path}: field '{key}' has shape {list(arr.shape)}, "
                         f"expected {list(shape)} (outputs x inputs, or x features)"
                         if len(shape) == 2 else
                         f"{path}: field '{key}' has {arr.size} values, expected {shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{path}: field '{key}' has a value that is not finite")
    return arr


def model_from_doc(doc: dict[str, Any], path: str | os.PathLike = "<model>") -> Model:
    path = Path(path)
    check_keys(doc, [*sorted(_CORE_KEYS), *MODEL_SECTIONS], path,
               required=("inputs", "outputs", "gain", "offset"))
    kind = doc.get("kind", "affine")
    if kind not in KINDS:
        raise InputError(f"{path}: field 'kind' is {kind!r}; this scp reads "
                         f"{', '.join(repr(k) for k in KINDS[:-1])} and {KINDS[-1]!r} models")
    inputs = parse_channels(doc, path, "inputs", True)
    outputs = parse_channels(doc, path, "outputs", False)
    basis = None
    if kind == "basis" or (kind == "gp" and "basis" in doc):
        if "basis" not in doc:
            raise InputError(f"{path}: field 'basis' is missing (kind: basis)")
        basis = Basis.from_doc(doc["basis"], [c.name for c in inputs], path)
    elif "basis" in doc:
        raise InputError(f"{path}: field 'basis' is only read with kind: basis or gp")
    gp = None
    if kind == "gp":
        if "gp" not in doc:
            raise InputError(f"{path}: field 'gp' is missing (kind: gp)")
        from scp.gp import ResidualGP

        gp = ResidualGP.from_doc(doc["gp"], len(inputs), len(outputs), path)
    elif "gp" in doc:
        raise InputError(f"{path}: field 'gp' is only read with kind: gp")
    n_cols = len(inputs) if basis is None else basis.n_features
    gain = _matrix(field_(doc, "gain", path), (len(outputs), n_cols), path, "gain")
    offset = _matrix(field_(doc, "offset", path), (len(outputs),), path, "offset")
    unc = None
    if doc.get("uncertainty") is not None:
        from scp.uncertainty import LinearStd

        unc = LinearStd.from_doc(doc["uncertainty"], n_cols, len(outputs), path)
    region = None
    if doc.get("data_region") is not None:
        from scp.uncertainty import DataRegion

        region = DataRegion.from_doc(doc["data_region"], len(inputs), path)
    extra = {k: v for k, v in doc.items() if k not in _CORE_KEYS}
    return Model(inputs, outputs, gain, offset, extra, basis, gp, unc, region)


def load_model(path: str | os.PathLike) -> Model:
    """Read and validate a model artefact; errors are one line naming the file and field."""
    doc = read_yaml(path, "model")
    model = model_from_doc(doc, path)
    return model


def save_model(path: str | os.PathLike, model: Model,
               inputs: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write a model artefact atomically. ``inputs`` maps role -> path of the artefacts it
    was made from (recorded with their SHA-256 under ``made_from``)."""
    body = model.to_doc()
    body.pop("_provenance", None)
    body.pop("made_from", None)
    return write_yaml(path, "model", body, inputs=inputs)
