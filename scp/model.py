"""The model artefact (``scp.model/1``): the quasi-static map from inputs to outputs.

What the file holds besides its channels is its kind's (``kind:``, one module per kind in
scp/models/, or a plug-in: docs/plugins.md): this module reads the channels, the data region
and the sections ``scp identify`` adds, and hands the rest to the kind. The affine kind is
the paper's Eq. 5, x_i = sum_j K_ij p_j + c_i, for any number of inputs and outputs. The
basis kind is linear in the features phi(p) of a :class:`scp.basis.Basis` instead
(effective pressures above a threshold, and their products up to degree 3):
x_i = sum_k K_ik phi_k(p) + c_i. An affine model can be written by hand::

    schema: scp.model/1
    kind: affine
    inputs:  [{name: p1, unit: kPa, min: 0, max: 500}, ...]
    outputs: [{name: x, unit: mm}, ...]
    gain:   [[...], ...]     # rows = outputs, columns = inputs
    offset: [...]

A basis model adds ``kind: basis`` and ``basis: {degree, threshold, scale, features}``; its
``gain`` has one column per feature. A gp model (``kind: gp``) is such a mean model (affine
or basis, in ``gain``/``offset``/``basis``) plus a Gaussian process on its residuals
(``gp:``, see scp/models/gp.py). Every kind may carry ``uncertainty:`` (the least-squares
prediction std, scp/uncertainty.py; the gp kind's std comes from its GP) and
``data_region:`` (the measured input box and the data points for the extrapolation flag).

``scp identify`` adds ``metrics``, ``transfer_functions`` and ``data`` sections; they are
kept verbatim in :attr:`Model.extra` and written back unchanged.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scp.artefacts import as_float, as_numbers, check_keys, near_miss, read_yaml, write_yaml
from scp.errors import InputError

if TYPE_CHECKING:
    from scp.models.protocol import ModelBase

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


#: the fields every model file may have (its kind's are the kind's ``doc_keys``)
_COMMON_KEYS = {"schema", "scp_version", "created", "made_from", "inputs", "outputs", "kind",
                "data_region"}
#: the sections ``scp identify`` adds (kept verbatim in Model.extra), and a free-text note
MODEL_SECTIONS = ("identification", "metrics", "position_error", "data", "warnings",
                  "transfer_functions", "note")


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


def matrix(value: Any, shape: tuple[int, ...], path: Path, key: str) -> np.ndarray:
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


def model_from_doc(doc: dict[str, Any], path: str | os.PathLike = "<model>") -> ModelBase:
    """The model of a file's document: channels, data region and identify sections here,
    the rest by its kind (scp/models/)."""
    from scp import models

    path = Path(path)
    kind = doc.get("kind", models.DEFAULT)
    spec = models.get(kind, what=f"{path}: field 'kind'")
    own = set(spec.doc_keys)
    foreign = sorted((set(doc) & models.all_doc_keys()) - own)
    if foreign:
        readers = models.reading(foreign[0])
        raise InputError(f"{path}: field '{foreign[0]}' is only read with kind: "
                         f"{' or '.join(readers)}")
    check_keys(doc, [*sorted(_COMMON_KEYS | models.all_doc_keys() | own), *MODEL_SECTIONS], path,
               required=("inputs", "outputs", *getattr(spec, "required_keys", ())))
    inputs = parse_channels(doc, path, "inputs", True)
    outputs = parse_channels(doc, path, "outputs", False)
    model = spec.from_doc(doc, inputs, outputs, path)
    if doc.get("data_region") is not None:
        from scp.uncertainty import DataRegion

        model.region = DataRegion.from_doc(doc["data_region"], len(inputs), path)
    model.extra = {k: v for k, v in doc.items() if k not in _COMMON_KEYS | own}
    return model


def kind_from_doc(doc: dict[str, Any], inputs: list[Channel], outputs: list[Channel],
                  path: Path, where: str = "") -> ModelBase:
    """A nested model section (a GP's ``mean:``): its own ``kind`` and fields."""
    from scp import models

    spec = models.get(doc.get("kind"), what=f"{path}: field '{where}kind'")
    unknown = sorted(set(doc) - set(spec.doc_keys) - {"kind"})
    if unknown:
        raise InputError(f"{path}: unknown field '{where}{unknown[0]}'")
    return spec.from_doc(doc, inputs, outputs, path)


def load_model(path: str | os.PathLike) -> ModelBase:
    """Read and validate a model artefact; errors are one line naming the file and field."""
    doc = read_yaml(path, "model")
    model = model_from_doc(doc, path)
    return model


def save_model(path: str | os.PathLike, model: ModelBase,
               inputs: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write a model artefact atomically. ``inputs`` maps role -> path of the artefacts it
    was made from (recorded with their SHA-256 under ``made_from``)."""
    body = model.to_doc()
    body.pop("_provenance", None)
    body.pop("made_from", None)
    return write_yaml(path, "model", body, inputs=inputs)


def __getattr__(name: str) -> Any:
    """``scp.model.Model``: the affine/basis kinds' model (scp/models/linear.py)."""
    if name == "Model":
        from scp.models.linear import Model

        return Model
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
