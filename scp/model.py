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
``gain`` has one column per feature.

``scp identify`` adds ``metrics``, ``transfer_functions`` and ``data`` sections; they are
kept verbatim in :attr:`Model.extra` and written back unchanged.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scp.artefacts import as_float, read_yaml, write_yaml
from scp.basis import Basis
from scp.errors import InputError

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

    def __post_init__(self) -> None:
        if self.basis is None:
            self.basis = Basis(tuple(c.name for c in self.inputs))
        self.gain = np.asarray(self.gain, dtype=float).reshape(len(self.outputs),
                                                               self.basis.n_features)
        self.offset = np.asarray(self.offset, dtype=float).reshape(len(self.outputs))

    @property
    def kind(self) -> str:
        return "affine" if self.basis.is_identity else "basis"

    @property
    def is_affine(self) -> bool:
        """True when the model is Eq. 5 itself (``gain`` is K, one column per input)."""
        return self.basis.is_identity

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
        (N, n_inputs) batch."""
        p = np.asarray(pressures, dtype=float)
        if self.is_affine:
            return p @ self.gain.T + self.offset
        out = self.basis.features(p) @ self.gain.T + self.offset
        return out[0] if p.ndim == 1 else out

    def jacobian(self, pressures: np.ndarray) -> np.ndarray:
        """dx/dp: (N, n_outputs, n_inputs) for an (N, n_inputs) batch ((m, n) for a vector)."""
        p = np.asarray(pressures, dtype=float)
        J = np.einsum("mf,Nfn->Nmn", self.gain, self.basis.jacobian(p))
        return J[0] if p.ndim == 1 else J

    def save(self, path: str | os.PathLike,
             made_from: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write the ``scp.model/1`` artefact atomically (:func:`save_model`)."""
        return save_model(path, self, inputs=made_from)

    def to_doc(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"kind": self.kind}
        if not self.is_affine:
            doc["basis"] = self.basis.to_doc()
        doc.update({
            "inputs": [c.to_doc(True) for c in self.inputs],
            "outputs": [c.to_doc(False) for c in self.outputs],
            "gain": self.gain.tolist(),
            "offset": self.offset.tolist(),
        })
        doc.update(self.extra)
        return doc


_CORE_KEYS = {"schema", "scp_version", "created", "made_from", "inputs", "outputs", "gain",
              "offset", "kind", "basis"}
KINDS = ("affine", "basis")


def parse_channels(doc: Any, path: str | os.PathLike, key: str, bounds: bool,
                   label: str = "field") -> list[Channel]:
    """The channel list ``doc[key]`` of a model file (label 'field') or of a dataset's
    metadata (label 'metadata field'): names, units and, with ``bounds``, min and max."""
    items = doc.get(key)
    if items is None:
        raise InputError(f"{path}: {label} '{key}' is missing")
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
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{path}: field '{key}' must be numbers") from None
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
    kind = doc.get("kind", "affine")
    if kind not in KINDS:
        raise InputError(f"{path}: field 'kind' is {kind!r}; this scp reads "
                         f"{' and '.join(repr(k) for k in KINDS)} models")
    inputs = parse_channels(doc, path, "inputs", True)
    outputs = parse_channels(doc, path, "outputs", False)
    basis = None
    if kind == "basis":
        if "basis" not in doc:
            raise InputError(f"{path}: field 'basis' is missing (kind: basis)")
        basis = Basis.from_doc(doc["basis"], [c.name for c in inputs], path)
    elif "basis" in doc:
        raise InputError(f"{path}: field 'basis' is only read with kind: basis")
    n_cols = len(inputs) if basis is None else basis.n_features
    gain = _matrix(doc.get("gain"), (len(outputs), n_cols), path, "gain")
    offset = _matrix(doc.get("offset"), (len(outputs),), path, "offset")
    extra = {k: v for k, v in doc.items() if k not in _CORE_KEYS}
    return Model(inputs, outputs, gain, offset, extra, basis)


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
