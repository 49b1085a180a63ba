"""Every measurement is data: several artefacts of one rig as one dataset for identification.

``scp identify a.parquet b.parquet ...`` fits one model to the equilibria of several
artefacts, each one of:

- a dataset (``scp.dataset/1``: ``scp sweep``, ``scp import-csv``): its settled
  configurations (as :func:`scp.identify.dataset.load_dataset` reads them);
- a validation table (``scp.validation/1``: ``scp validate`` on a rig): per target the
  commanded pressures and the measured tip (``measured_<output>``), the settled rows only;
- a reach table (``scp.reach/1``: ``scp reach``): every set-point it measured with a clean
  window (``clean``), the tip's zeroed pose (``tip_<pose field>``, or ``measured_<output>``).

The first must be a dataset: it defines the inputs (names, units, limits) and the outputs.
The others are checked to belong with it, each problem one line naming the file:

- the same rig: the rig identity (name, kind, actuators, sensors) a dataset records, or a
  table's calibration records (when its calibration file is still there, unchanged);
- the same zero: every artefact measured with the same calibration (its ``made_from``
  SHA-256), or none at all (imports), since positions are relative to a calibration's zero;
- the same inputs (names and units, in order) and every selected output.

A dataset's input limits widen to cover all datasets (one rig, so normally equal). The
model's ``data.sources`` and ``made_from`` record every file (scp/commands/identify.py).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from scp.errors import DataWarning, InputError

#: artefact schema prefix -> what the messages call it
KINDS = {"scp.dataset/": "dataset", "scp.validation/": "validation table",
         "scp.reach/": "reach table"}


def _kind(path: Path) -> str:
    from scp.artefacts import read_parquet_meta

    schema = str(read_parquet_meta(path).get("schema", ""))
    for prefix, kind in KINDS.items():
        if schema.startswith(prefix):
            return kind
    raise InputError(f"{path}: a dataset, validation table or reach table is needed, not "
                     f"{schema or 'an artefact without a schema'}")


def _calibration(meta: dict[str, Any]) -> dict[str, Any] | None:
    made = meta.get("made_from")
    entry = made.get("calibration") if isinstance(made, dict) else None
    return entry if isinstance(entry, dict) and entry.get("sha256") else None


def _rig_identity(kind: str, meta: dict[str, Any]) -> dict[str, Any] | None:
    """The rig identity an artefact records: a dataset's ``rig``; a table's calibration's
    (read from its file when it is there and unchanged), else None."""
    if kind == "dataset":
        rig = meta.get("rig")
        return rig if isinstance(rig, dict) else None
    cal = _calibration(meta)
    if cal is None or not Path(str(cal.get("path", ""))).is_file():
        return None
    from scp.artefacts import sha256_file
    from scp.calibration import Calibration

    if sha256_file(cal["path"]) != cal["sha256"]:
        return None
    try:
        return dict(Calibration.load(cal["path"]).rig)
    except InputError:
        return None


def _table_rows(kind: str, frame: Any, path: Path) -> tuple[Any, int]:
    """The settled rows of a validation or reach table, and how many were left out."""
    col = "settled" if kind == "validation table" else "clean"
    if col not in frame.columns:
        raise InputError(f"{path}: column '{col}' is missing")
    keep = frame[col].astype("boolean").fillna(False).to_numpy(dtype=bool)
    return frame.loc[keep], int((~keep).sum())


def _output_column(kind: str, frame: Any, column: str) -> str | None:
    """Where a table holds the measured output ``column`` (e.g. x_mm), or None."""
    names = [column] if kind == "dataset" else [f"tip_{column}", f"measured_{column}"]
    return next((c for c in names if c in frame.columns), None)


def load_sources(paths: list[str | os.PathLike], outputs: list[str] | None = None) -> Any:
    """One :class:`scp.identify.dataset.IdentificationData` of every artefact's settled
    equilibria (module docstring); one path is :func:`load_dataset` itself."""
    import pandas as pd

    from scp.artefacts import read_parquet, sha256_file
    from scp.identify.dataset import (
        dataset_from_frame,
        load_dataset,
        select_outputs,
        unsettled_rows,
    )
    from scp.model import parse_channels

    paths = [Path(p) for p in paths]
    if not paths:
        raise InputError("datasets: give at least one dataset", argument="datasets")
    if len(paths) == 1:
        return load_dataset(paths[0], outputs)
    first = paths[0]
    if _kind(first) != "dataset":
        raise InputError(f"{first}: the first file must be a dataset (scp sweep or "
                         "import-csv): it defines the inputs and outputs; give validation "
                         "and reach tables after it")
    seen: dict[str, Path] = {}
    frames, sources = [], []
    base_meta: dict[str, Any] = {}
    inputs: list[Any] = []
    out_channels: list[Any] = []
    wanted: list[Any] = []
    rig0: tuple[Path, dict[str, Any]] | None = None
    cal0: dict[str, Any] | None = None
    for k, path in enumerate(paths):
        sha = sha256_file(path)
        if sha in seen:
            raise InputError(f"{path}: the same data as {seen[sha]} (given twice)")
        seen[sha] = path
        kind = _kind(path)
        frame, meta = read_parquet(path, "dataset" if kind == "dataset" else
                                   ("validation" if kind == "validation table" else "reach"))
        rig = _rig_identity(kind, meta)
        cal = _calibration(meta)
        if rig is not None:
            if rig0 is None:
                rig0 = (path, rig)
            elif rig != rig0[1]:
                raise InputError(f"{path}: made on rig {rig.get('name')!r} "
                                 f"({rig.get('kind')}), not the rig {rig0[1].get('name')!r} "
                                 f"of {rig0[0]} (rig identity differs)")
        if k == 0:
            base_meta, cal0 = meta, cal
            inputs = parse_channels(meta, path, "inputs", True, "metadata field")
            out_channels = parse_channels(meta, path, "outputs", False, "metadata field")
        else:
            if (cal or {}).get("sha256") != (cal0 or {}).get("sha256"):
                raise InputError(
                    f"{path}: measured with calibration "
                    f"{(cal or {}).get('path', 'none')}, not {(cal0 or {}).get('path', 'none')} "
                    f"of {first} (made_from calibration SHA-256 differs): its positions are "
                    "relative to another zero")
        if kind == "dataset" and k > 0:
            theirs = parse_channels(meta, path, "inputs", True, "metadata field")
            if [(c.name, c.unit) for c in theirs] != [(c.name, c.unit) for c in inputs]:
                raise InputError(f"{path}: inputs {[c.column for c in theirs]} are not "
                                 f"those of {first} ({[c.column for c in inputs]})")
            for j, c in enumerate(theirs):   # one rig: the limits cover both
                inputs[j] = type(c)(c.name, c.unit, min(c.min, inputs[j].min),
                                    max(c.max, inputs[j].max))
        left_out = 0
        if kind == "dataset":
            empty = unsettled_rows(frame)
            left_out = int(empty.sum())
            frame = frame.loc[~empty]
        else:
            frame, left_out = _table_rows(kind, frame, path)
        in_cols = [c.column for c in inputs]
        missing = [c for c in in_cols if c not in frame.columns]
        if missing:
            raise InputError(f"{path}: column '{missing[0]}' is missing (an input of {first})")
        found = {ch.name: _output_column(kind, frame, ch.column) for ch in out_channels}
        if k == 0:
            wanted = select_outputs(out_channels, outputs, path)
        for ch in wanted:
            if found[ch.name] is None:
                raise InputError(f"{path}: output '{ch.name}' ({ch.column}) is not in this "
                                 f"{kind}; every file must have the outputs identified")
        out_channels = [ch for ch in out_channels if found[ch.name] is not None]
        part = pd.DataFrame({c: frame[c].to_numpy(dtype=float) for c in in_cols})
        for ch in out_channels:
            part[ch.column] = frame[found[ch.name]].to_numpy(dtype=float)
        part["source"] = k
        frames.append(part)
        sources.append({"path": str(path), "sha256": sha, "kind": kind,
                        "rows": int(len(part)), "left_out": left_out})
        if left_out:
            warnings.warn(f"{path}: {left_out} rows not settled (no kept trial or no clean "
                          "window) are left out", DataWarning, stacklevel=2)
    frame = pd.concat([f.reindex(columns=frames[-1].columns) for f in frames],
                      ignore_index=True)
    frame = frame.dropna(subset=[ch.column for ch in out_channels]).reset_index(drop=True)
    frame.insert(0, "config_id", np.arange(len(frame), dtype=np.int64))
    meta = dict(base_meta)
    meta["inputs"] = [c.to_doc(True) for c in inputs]
    meta["outputs"] = [c.to_doc(False) for c in out_channels]
    if rig0 is not None:
        meta["rig"] = rig0[1]
    data = dataset_from_frame(frame, meta, first, outputs, sources[0]["sha256"])
    data.sources = sources
    data.excluded = sum(s["left_out"] for s in sources)
    return data
