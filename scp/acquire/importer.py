"""Convert a CSV of measured equilibria into an ``scp.dataset/1`` artefact.

A column mapping (``scp.import-map/1``, YAML, written by the user) says which CSV columns
are the inputs and the tip outputs, their units and scaling, the input limits, and
optionally which rows to average together::

    schema: scp.import-map/1
    inputs:                               # the actuators, in order
      - {column: u1, name: u1, unit: pct, scale: 100, min: -100, max: 100}
      - {column: u2, name: u2, unit: pct, scale: 100}     # min/max taken from the data
    outputs:                              # the tip pose coordinates
      - {column: x3, name: x, unit: mm, scale: 1000}      # metres -> millimetres
    sensors:                              # optional: other sensors, <sensor>_<name>_<unit>
      disk1: [{column: x1, name: x, unit: mm, scale: 1000}]
    keep: {set: source_set}               # optional: CSV columns copied (grouped: first row)
    group: {decimals: 6}                  # optional: average rows sharing an input vector
    on_missing: error                     # or 'drop': rows with an empty used cell
    tip_sensor: disk3                     # optional, recorded in the metadata
    rig: {name: asl-trunk}                # optional, recorded in the metadata
    csv: {delimiter: ","}                 # optional

Each value becomes ``raw * scale + offset`` (``scale`` 1 and ``offset`` 0 by default). The
dataset has ``config_id``, the input columns ``<name>_<unit>`` (unit lower-cased), the output
columns, the sensors' columns, ``n_kept``/``n_dropped`` (rows averaged per configuration;
with grouping also ``<output>_std``) and the kept columns; its metadata holds ``inputs:
[{name, unit, min, max}]``, ``outputs: [{name, unit}]`` and the mapping used
(docs/ARCHITECTURE.md, dataset schema).
"""

from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scp.artefacts import as_float, read_yaml, sha256_file, write_parquet
from scp.errors import DataWarning, InputError

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_UNIT = re.compile(r"^[A-Za-z0-9]*$")
_RESERVED = {"config_id", "n_kept", "n_dropped"}


@dataclass(frozen=True)
class ColumnMap:
    """One CSV column mapped to an scp channel: value = raw * scale + offset."""

    column: str
    name: str
    unit: str
    scale: float = 1.0
    offset: float = 0.0
    min: float | None = None
    max: float | None = None

    @property
    def target(self) -> str:
        return f"{self.name}_{self.unit.lower()}" if self.unit else self.name


@dataclass
class ImportMap:
    path: Path
    inputs: list[ColumnMap]
    outputs: list[ColumnMap]
    sensors: dict[str, list[ColumnMap]] = field(default_factory=dict)
    keep: dict[str, str] = field(default_factory=dict)
    group: bool = False
    group_decimals: int | None = None
    on_missing: str = "error"
    tip_sensor: str | None = None
    rig: dict[str, Any] | None = None
    delimiter: str = ","
    doc: dict[str, Any] = field(default_factory=dict)


@dataclass
class ImportResult:
    frame: Any
    meta: dict[str, Any]
    rows_read: int
    rows_dropped: int


def _column_map(item: Any, path: Path, where: str, bounds: bool) -> ColumnMap:
    if not isinstance(item, dict):
        raise InputError(f"{path}: field '{where}' must be a mapping with 'column' and 'name'")
    allowed = {"column", "name", "unit", "scale", "offset"} | ({"min", "max"} if bounds else set())
    extra = sorted(set(item) - allowed)
    if extra:
        raise InputError(f"{path}: field '{where}.{extra[0]}' is not a known field "
                         f"(known: {', '.join(sorted(allowed))})")
    column = item.get("column")
    if not isinstance(column, str) or not column:
        raise InputError(f"{path}: field '{where}.column' must name a CSV column")
    name = item.get("name", column)
    if not isinstance(name, str) or not _NAME.match(name):
        raise InputError(f"{path}: field '{where}.name' must be an identifier, got {name!r}")
    unit = item.get("unit", "")
    if not isinstance(unit, str) or not _UNIT.match(unit):
        raise InputError(f"{path}: field '{where}.unit' must be letters and digits "
                         f"(e.g. kPa, mm, deg, pct), got {unit!r}")
    scale = as_float(item.get("scale", 1.0), path, f"{where}.scale")
    if scale == 0:
        raise InputError(f"{path}: field '{where}.scale' must not be zero")
    offset = as_float(item.get("offset", 0.0), path, f"{where}.offset")
    lo = hi = None
    if bounds:
        if item.get("min") is not None:
            lo = as_float(item["min"], path, f"{where}.min")
        if item.get("max") is not None:
            hi = as_float(item["max"], path, f"{where}.max")
        if lo is not None and hi is not None and lo > hi:
            raise InputError(f"{path}: field '{where}': min {lo:g} is above max {hi:g}")
    return ColumnMap(column, name, unit, scale, offset, lo, hi)


def _column_list(doc: dict[str, Any], key: str, path: Path, bounds: bool,
                 required: bool = True) -> list[ColumnMap]:
    items = doc.get(key)
    if items is None and not required:
        return []
    if not isinstance(items, list) or not items:
        raise InputError(f"{path}: field '{key}' must be a non-empty list of columns")
    out = [_column_map(it, path, f"{key}[{i}]", bounds) for i, it in enumerate(items)]
    names = [c.name for c in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"{path}: field '{key}' names '{dup[0]}' twice")
    return out


def parse_import_map(doc: dict[str, Any], path: str | os.PathLike = "<map>") -> ImportMap:
    """Check an ``scp.import-map/1`` document (already schema-checked)."""
    path = Path(path)
    known = {"schema", "scp_version", "created", "made_from", "inputs", "outputs", "sensors",
             "keep", "group", "on_missing", "tip_sensor", "rig", "csv", "description"}
    extra = sorted(set(doc) - known)
    if extra:
        raise InputError(f"{path}: field '{extra[0]}' is not a known field of an import map")
    inputs = _column_list(doc, "inputs", path, True)
    outputs = _column_list(doc, "outputs", path, False)
    sensors: dict[str, list[ColumnMap]] = {}
    raw_sensors = doc.get("sensors") or {}
    if not isinstance(raw_sensors, dict):
        raise InputError(f"{path}: field 'sensors' must map a sensor name to a list of columns")
    for sname, items in raw_sensors.items():
        if not isinstance(sname, str) or not _NAME.match(sname):
            raise InputError(f"{path}: field 'sensors': sensor name {sname!r} must be an "
                             f"identifier")
        key = f"sensors.{sname}"
        sensors[sname] = _column_list({key: items}, key, path, False)
    keep_raw = doc.get("keep") or {}
    if isinstance(keep_raw, list):
        keep_raw = {c: c for c in keep_raw}
    if not isinstance(keep_raw, dict) or not all(
            isinstance(k, str) and isinstance(v, str) and _NAME.match(v)
            for k, v in keep_raw.items()):
        raise InputError(f"{path}: field 'keep' must map CSV columns to identifier names")
    group_raw = doc.get("group", False)
    decimals = None
    if isinstance(group_raw, dict):
        group = True
        if group_raw.get("decimals") is not None:
            d = group_raw["decimals"]
            if isinstance(d, bool) or not isinstance(d, int) or d < 0:
                raise InputError(f"{path}: field 'group.decimals' must be a whole number >= 0")
            decimals = d
    elif isinstance(group_raw, bool):
        group = group_raw
    else:
        raise InputError(f"{path}: field 'group' must be true/false or {{decimals: N}}")
    on_missing = doc.get("on_missing", "error")
    if on_missing not in ("error", "drop"):
        raise InputError(f"{path}: field 'on_missing' must be 'error' or 'drop', "
                         f"got {on_missing!r}")
    tip = doc.get("tip_sensor")
    if tip is not None and not isinstance(tip, str):
        raise InputError(f"{path}: field 'tip_sensor' must be a string")
    rig = doc.get("rig")
    if rig is not None and not isinstance(rig, dict):
        raise InputError(f"{path}: field 'rig' must be a mapping")
    csv_opts = doc.get("csv") or {}
    if not isinstance(csv_opts, dict):
        raise InputError(f"{path}: field 'csv' must be a mapping")
    delimiter = csv_opts.get("delimiter", ",")
    if not isinstance(delimiter, str) or len(delimiter) != 1:
        raise InputError(f"{path}: field 'csv.delimiter' must be one character")

    targets = [c.target for c in inputs + outputs]
    targets += [f"{s}_{c.target}" for s, cols in sensors.items() for c in cols]
    targets += list(keep_raw.values())
    if group:
        targets += [f"{c.target}_std" for c in outputs]
    clash = sorted({t for t in targets if targets.count(t) > 1} | (set(targets) & _RESERVED))
    if clash:
        raise InputError(f"{path}: two mapped columns would both be named '{clash[0]}' in "
                         f"the dataset")
    body = {k: v for k, v in doc.items() if k not in ("scp_version", "created", "made_from")}
    return ImportMap(path=path, inputs=inputs, outputs=outputs, sensors=sensors,
                     keep=dict(keep_raw), group=group, group_decimals=decimals,
                     on_missing=on_missing, tip_sensor=tip, rig=rig, delimiter=delimiter,
                     doc=body)


def load_import_map(path: str | os.PathLike) -> ImportMap:
    """Read and check an ``scp.import-map/1`` YAML file."""
    return parse_import_map(read_yaml(path, "import-map"), path)


def _read_csv(path: Path, delimiter: str) -> Any:
    """The CSV as a frame of text cells, or InputError.

    Every row must have as many fields as the header (a row with one more would shift every
    column one place: pandas takes the extra first field as the index), and no column name
    may appear twice (pandas renames the second ``x.1`` and the first would be used
    silently); the error names the line or the column. Blank lines are skipped."""
    import csv

    import pandas as pd

    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a file")
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh, delimiter=delimiter, strict=True)
            header = next(reader, None)
            if header is None:
                raise InputError(f"{path}: the CSV file is empty")
            seen: dict[str, int] = {}
            for i, name in enumerate(header):
                if name and name in seen:
                    raise InputError(f"{path}: column '{name}' appears twice in the header "
                                     f"(fields {seen[name] + 1} and {i + 1}): which one is "
                                     "meant is ambiguous")
                seen.setdefault(name, i)
            rows = []
            for fields in reader:
                if len(fields) <= 1 and not "".join(fields).strip():
                    continue  # a blank line
                if len(fields) != len(header):
                    raise InputError(f"{path}: line {reader.line_num} has {len(fields)} "
                                     f"fields, the header has {len(header)} (a row's values "
                                     "would be taken for the wrong columns)")
                rows.append(fields)
    except (csv.Error, UnicodeDecodeError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path}: not a readable CSV file: {msg}") from None
    # Text cells: numbers are parsed per column below so a bad cell can be named.
    return pd.DataFrame(rows, columns=header, dtype=str)


_MISSING = {"", "nan", "NaN", "NA", "N/A", "null", "NULL", "None"}


def _numeric(raw: Any, path: Path, column: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse a text column: (values, missing mask). A non-number is an error naming the
    CSV line (header is line 1)."""
    import pandas as pd

    text = raw.astype(str).str.strip()
    missing = text.isin(_MISSING).to_numpy()
    values = pd.to_numeric(text.where(~missing, None), errors="coerce").to_numpy(dtype=float)
    bad = np.isnan(values) & ~missing
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise InputError(f"{path}: column '{column}' line {r + 2}: {text.iloc[r]!r} is not "
                         f"a number")
    inf = np.isinf(values)
    if inf.any():
        r = int(np.flatnonzero(inf)[0])
        raise InputError(f"{path}: column '{column}' line {r + 2}: value is not finite")
    return values, missing


def _warn(message: str) -> None:
    warnings.warn(message, DataWarning, stacklevel=3)


def import_csv(csv_path: str | os.PathLike, mapping: ImportMap) -> ImportResult:
    """Convert a CSV file with ``mapping``: the dataset frame and its metadata (caveats are
    issued as :class:`scp.errors.DataWarning`)."""
    import pandas as pd

    csv_path = Path(csv_path)
    raw = _read_csv(csv_path, mapping.delimiter)
    needed = [c.column for c in mapping.inputs + mapping.outputs]
    needed += [c.column for cols in mapping.sensors.values() for c in cols]
    needed += list(mapping.keep)
    for col in needed:
        if col not in raw.columns:
            have = ", ".join(map(str, raw.columns[:12]))
            raise InputError(f"{csv_path}: column '{col}' is missing (named in "
                             f"{mapping.path}; the CSV has {have})")
    rows_read = len(raw)
    if rows_read == 0:
        raise InputError(f"{csv_path}: the CSV file has no data rows")

    numeric_cols = list(dict.fromkeys(c.column for c in mapping.inputs + mapping.outputs))
    numeric_cols += [c.column for cols in mapping.sensors.values() for c in cols
                     if c.column not in numeric_cols]
    values: dict[str, np.ndarray] = {}
    any_missing = np.zeros(rows_read, dtype=bool)
    for col in numeric_cols:
        v, miss = _numeric(raw[col], csv_path, col)
        if miss.any() and mapping.on_missing == "error":
            r = int(np.flatnonzero(miss)[0])
            raise InputError(f"{csv_path}: column '{col}' line {r + 2} is empty or NaN "
                             f"({int(miss.sum())} rows in all; set 'on_missing: drop' in "
                             f"{mapping.path} to skip such rows)")
        values[col] = v
        any_missing |= miss
    keep_rows = ~any_missing
    dropped = int(any_missing.sum())
    if dropped:
        _warn(f"dropped {dropped} of {rows_read} rows with an empty or NaN cell")
    if not keep_rows.any():
        raise InputError(f"{csv_path}: no row has every mapped column filled")

    def scaled(c: Any) -> np.ndarray:
        return values[c.column][keep_rows] * c.scale + c.offset

    data: dict[str, Any] = {}
    for c in mapping.inputs:
        data[c.target] = scaled(c)
    for c in mapping.outputs:
        data[c.target] = scaled(c)
    for sname, cols in mapping.sensors.items():
        for c in cols:
            data[f"{sname}_{c.target}"] = scaled(c)
    for src, dst in mapping.keep.items():
        data[dst] = raw[src].to_numpy()[keep_rows]
    frame = pd.DataFrame(data)
    input_cols = [c.target for c in mapping.inputs]
    output_cols = [c.target for c in mapping.outputs]

    if mapping.group:
        keys = frame[input_cols].to_numpy(dtype=float)
        if mapping.group_decimals is not None:
            keys = np.round(keys, mapping.group_decimals)
        _, first, inverse, counts = np.unique(keys, axis=0, return_index=True,
                                              return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)
        # Configurations in order of first appearance in the CSV.
        order = np.argsort(first, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        gid = rank[inverse]
        frame["_g"] = gid
        numeric = [c for c in frame.columns if c not in mapping.keep.values() and c != "_g"]
        grouped = frame.groupby("_g", sort=True)
        mean = grouped[numeric].mean()
        if mapping.group_decimals is not None:
            # the configuration is the rounded input vector that defined the group
            mean[input_cols] = np.round(mean[input_cols].to_numpy(), mapping.group_decimals)
        std = grouped[output_cols].std(ddof=1)
        std.columns = [f"{c}_std" for c in output_cols]
        parts = [mean, std]
        if mapping.keep:
            parts.append(grouped[list(mapping.keep.values())].first())
        out = pd.concat(parts, axis=1).reset_index(drop=True)
        n_kept = counts[order]
        n_groups = len(out)
        if n_groups < rows_read - dropped:
            _warn(f"averaged {rows_read - dropped} rows into {n_groups} "
                            f"configurations")
    else:
        out = frame
        n_kept = np.ones(len(out), dtype=int)
    out.insert(0, "config_id", np.arange(len(out), dtype=np.int64))
    out["n_kept"] = np.asarray(n_kept, dtype=np.int64)
    out["n_dropped"] = np.zeros(len(out), dtype=np.int64)

    inputs_meta = []
    for c in mapping.inputs:
        col = out[c.target].to_numpy(dtype=float)
        lo = float(col.min()) if c.min is None else c.min
        hi = float(col.max()) if c.max is None else c.max
        if c.min is None or c.max is None:
            _warn(f"input '{c.name}': limits taken from the data "
                            f"[{lo:g}, {hi:g}] {c.unit}".rstrip())
        if lo > hi:
            raise InputError(f"{mapping.path}: input '{c.name}': min {lo:g} is above the "
                             f"data's max {hi:g}")
        outside = int(np.sum((col < lo) | (col > hi)))
        if outside:
            _warn(f"input '{c.name}': {outside} configurations lie outside the "
                            f"limits [{lo:g}, {hi:g}]")
        if math.isclose(float(col.min()), float(col.max())):
            _warn(f"input '{c.name}' never varies in the data")
        inputs_meta.append({"name": c.name, "unit": c.unit, "min": lo, "max": hi})
    meta: dict[str, Any] = {
        "inputs": inputs_meta,
        "outputs": [{"name": c.name, "unit": c.unit} for c in mapping.outputs],
        "sensors": {s: [{"name": c.name, "unit": c.unit} for c in cols]
                    for s, cols in mapping.sensors.items()},
        "tip_sensor": mapping.tip_sensor,
        "rig": mapping.rig,
        "import": {"source": str(csv_path), "rows_read": rows_read, "rows_dropped": dropped,
                   "configurations": len(out), "map": mapping.doc},
    }
    return ImportResult(frame=out, meta=meta, rows_read=rows_read,
                        rows_dropped=dropped)


def convert_csv(csv_path: str | os.PathLike, map_path: str | os.PathLike,
                out_path: str | os.PathLike) -> ImportResult:
    """Read ``csv_path`` with the mapping in ``map_path`` and write the ``scp.dataset/1``
    Parquet artefact ``out_path`` (atomically; made_from records both files' SHA-256)."""
    mapping = load_import_map(map_path)
    result = import_csv(csv_path, mapping)
    result.meta["import"]["map_sha256"] = sha256_file(map_path)
    write_parquet(out_path, "dataset", result.frame, inputs={"csv": csv_path, "map": map_path},
                  meta=result.meta)
    return result
