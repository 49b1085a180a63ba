"""Read and check an ``scp.dataset/1`` Parquet artefact for identification.

A dataset (docs/ARCHITECTURE.md) has one row per quasi-static configuration, input columns
``<name>_<unit>`` listed in the metadata ``inputs: [{name, unit, min, max}]`` and output
columns (``x_mm`` ... ``yaw_deg``) listed in ``outputs: [{name, unit}]``. This module turns
it into the arrays the fit needs and says, in one line naming the file and the column or
row, what is wrong when it cannot.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scp.artefacts import read_parquet, sha256_file
from scp.errors import DataWarning, InputError
from scp.identify.affine import min_configurations
from scp.model import Channel, parse_channels

#: Outputs identified when none are asked for (the paper's Eq. 2: position only).
DEFAULT_OUTPUTS = ("x", "y", "z")


@dataclass
class IdentificationData:
    """The arrays of one dataset, ready for :func:`scp.identify.affine.fit_affine`."""

    path: Path
    sha256: str
    frame: Any                    # the full pandas DataFrame
    meta: dict[str, Any]
    inputs: list[Channel]         # with min/max from the metadata
    outputs: list[Channel]        # the outputs selected for identification
    P: np.ndarray                 # (N, n)
    Y: np.ndarray                 # (N, m)
    available_outputs: list[Channel] = field(default_factory=list)
    excluded: int = 0             # configurations left out (no kept trial)
    #: the files it was read from when several (scp/identify/sources.py): per file its
    #: path, sha256, kind, rows used and rows left out; empty for one dataset
    sources: list[dict[str, Any]] = field(default_factory=list)

    @property
    def n_configurations(self) -> int:
        return int(self.P.shape[0])

    def with_outputs(self, outputs: list[str]) -> IdentificationData:
        """The same dataset with other outputs selected for identification."""
        inputs, selected, available, P, Y = frame_arrays(self.frame, self.meta, self.path,
                                                         outputs, self.excluded)
        return IdentificationData(path=self.path, sha256=self.sha256, frame=self.frame,
                                  meta=self.meta, inputs=inputs, outputs=selected, P=P, Y=Y,
                                  available_outputs=available, excluded=self.excluded,
                                  sources=self.sources)

    def input_ranges(self) -> list[dict[str, Any]]:
        """Per input: the limits declared in the metadata and the range the data covers."""
        out = []
        for j, ch in enumerate(self.inputs):
            col = self.P[:, j]
            out.append({"name": ch.name, "unit": ch.unit, "min": ch.min, "max": ch.max,
                        "data_min": float(col.min()), "data_max": float(col.max()),
                        "distinct_values": int(np.unique(col).size)})
        return out


def select_outputs(available: list[Channel], names: list[str] | None,
                   path: str | os.PathLike) -> list[Channel]:
    """The outputs to identify: ``names`` in order. By default x, y, z (the paper's Eq. 2),
    those of them the dataset has; a dataset with none of them gets all its outputs."""
    by_name = {c.name: c for c in available}
    if names:
        wanted = list(names)
    else:
        wanted = [n for n in DEFAULT_OUTPUTS if n in by_name] or list(by_name)
    if len(set(wanted)) != len(wanted):
        raise InputError(f"outputs: names an output twice ({','.join(wanted)})",
                         argument="outputs")
    missing = [n for n in wanted if n not in by_name]
    if missing:
        raise InputError(f"{path}: output '{missing[0]}' is not in the dataset (it has "
                         f"{', '.join(by_name) or 'none'})")
    return [by_name[n] for n in wanted]


def _numeric_matrix(frame: Any, columns: list[str], path: Path) -> np.ndarray:
    import pandas as pd

    for col in columns:
        if not (pd.api.types.is_numeric_dtype(frame[col])
                and not pd.api.types.is_bool_dtype(frame[col])):
            raise InputError(f"{path}: column '{col}' is not numeric "
                             f"(dtype {frame[col].dtype})")
    arr = frame[columns].to_numpy(dtype=float)
    bad = ~np.isfinite(arr)
    if bad.any():
        r, j = map(int, np.argwhere(bad)[0])
        what = "NaN" if np.isnan(arr[r, j]) else "not finite"
        ident = ""
        if "config_id" in frame.columns:
            ident = f" (config_id {frame['config_id'].iloc[r]})"
        n_bad = int(bad[:, j].sum())
        more = f"; {n_bad} rows in all" if n_bad > 1 else ""
        row = frame.index[r]
        raise InputError(f"{path}: column '{columns[j]}' is {what} at row {row}{ident}{more}")
    return arr


_Arrays = tuple[list[Channel], list[Channel], list[Channel], np.ndarray, np.ndarray]


def frame_arrays(frame: Any, meta: dict[str, Any], path: str | os.PathLike,
                 outputs: list[str] | None = None, excluded: int = 0) -> _Arrays:
    """Check a dataset frame and its metadata; return (inputs, selected outputs, available
    outputs, P, Y). Every problem is one line naming ``path`` and the column or row."""
    path = Path(path)
    inputs = parse_channels(meta, path, "inputs", True, "metadata field")
    available = parse_channels(meta, path, "outputs", False, "metadata field")
    selected = select_outputs(available, outputs, path)
    cols_in = [c.column for c in inputs]
    cols_out = [c.column for c in selected]
    for col in cols_in + cols_out:
        if col not in frame.columns:
            raise InputError(f"{path}: column '{col}' is missing")
    n = len(inputs)
    N = len(frame)
    need = min_configurations(n)
    if N < need:
        left_out = f" ({excluded} more had no kept trial)" if excluded else ""
        raise InputError(f"{path}: too few configurations: {N} rows for {n} inputs; "
                         f"need at least {need}{left_out}")
    P = _numeric_matrix(frame, cols_in, path)
    Y = _numeric_matrix(frame, cols_out, path)
    distinct = np.unique(P, axis=0).shape[0]
    if distinct < need:
        raise InputError(f"{path}: too few configurations: {distinct} distinct input "
                         f"configurations for {n} inputs; need at least {need}")
    return inputs, selected, available, P, Y


def load_dataset(path: str | os.PathLike, outputs: list[str] | None = None
                 ) -> IdentificationData:
    """Read an ``scp.dataset/1`` Parquet file and check it for identification.

    Configurations with ``n_kept == 0`` or ``settled == false`` (every trial dropped by the
    sweep) are left out with a warning; any other NaN in a used column is an error naming
    the column and row."""
    path = Path(path)
    frame, meta = read_parquet(path, "dataset")
    return dataset_from_frame(frame, meta, path, outputs, sha256_file(path))


def unsettled_rows(frame: Any) -> np.ndarray:
    """Rows of a dataset frame with no kept trial (bool (N,)): scp sweep writes a row for
    every planned configuration, and one whose trials were all dropped (n_kept = 0,
    settled = false) has NaN poses; it is left out rather than fitted."""
    empty = np.zeros(len(frame), dtype=bool)
    if "n_kept" in frame.columns:
        empty |= np.asarray(frame["n_kept"].to_numpy() == 0, dtype=bool)
    if "settled" in frame.columns:
        empty |= ~frame["settled"].astype("boolean").fillna(False).to_numpy(dtype=bool)
    return empty


def dataset_from_frame(frame: Any, meta: dict[str, Any], path: str | os.PathLike,
                       outputs: list[str] | None = None, sha256: str = ""
                       ) -> IdentificationData:
    """A dataset frame and its metadata (as :func:`load_dataset` reads them, or from
    :func:`scp.sweep`), checked for identification; ``path`` names it in messages."""
    path = Path(path)
    excluded = 0
    empty = unsettled_rows(frame)
    if empty.any():
        excluded = int(empty.sum())
        warnings.warn(f"{excluded} of {len(frame)} configurations have no kept trial "
                      f"(n_kept = 0 / settled = false) and are left out of the fit",
                      DataWarning, stacklevel=2)
        frame = frame.loc[~empty]
    inputs, selected, available, P, Y = frame_arrays(frame, meta, path, outputs, excluded)
    return IdentificationData(path=path, sha256=sha256, frame=frame, meta=meta,
                              inputs=inputs, outputs=selected, P=P, Y=Y,
                              available_outputs=available, excluded=excluded)
