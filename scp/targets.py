"""Targets: points the tip should reach, from the command line or a file.

Accepted forms, for a model whose outputs are e.g. x, y, z in mm:

- command line: ``--target 10,-5,790`` (one value per output, in the model's units);
- YAML: ``targets: [[10, -5, 790], ...]`` or ``targets: [{x: 10, y: -5, z: 790}, ...]``,
  optionally with ``schema: scp.targets/1`` and ``unit: mm``;
- CSV or Parquet: one column per output, named ``x`` or with its unit ``x_mm``; an
  optional ``name`` column labels the targets.

A column or unit that does not match the model is refused (``x_cm`` for a model in mm),
never silently converted.

And targets made from the model (validate and reach): :class:`RandomTargets` (its image of
uniform random pressures, :func:`random_reachable_targets`) and :class:`GridTargets` (a
grid over a plane of its workspace, :func:`plane_grid_targets`).
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scp.artefacts import check_schema, load_yaml_file
from scp.errors import InputError
from scp.model import Channel

#: The most targets one run takes (``--random N``, a grid's N x N points). Each is a rig
#: measurement of seconds (10^5 are days of rig time); ``scp reach --random 100000000``
#: grew until the kernel killed it, before the first target ran.
MAX_TARGETS = 100_000


def check_target_count(n: int, what: str, argument: str | None = None) -> None:
    """InputError naming ``what`` (e.g. ``random 100000000``) unless 1 <= n <= MAX_TARGETS."""
    if n < 1:
        raise InputError(f"{what}: need at least one target", argument=argument)
    if n > MAX_TARGETS:
        raise InputError(f"{what}: at most {MAX_TARGETS} targets can run in one go",
                         argument=argument)


def parse_target(text: str, outputs: list[Channel]) -> np.ndarray:
    """Parse ``x,y,z`` (one number per output) from the command line."""
    parts = [s.strip() for s in text.replace(";", ",").split(",")]
    names = ",".join(c.name for c in outputs)
    if len(parts) != len(outputs):
        raise InputError(f"target {text!r}: expected {len(outputs)} values ({names}), "
                         f"got {len(parts)}", argument="target")
    values = []
    for c, s in zip(outputs, parts, strict=True):
        try:
            v = float(s)
        except ValueError:
            raise InputError(f"target {text!r}: {c.name} = {s!r} is not a number",
                             argument="target") from None
        if not math.isfinite(v):
            raise InputError(f"target {text!r}: {c.name} = {s!r} is not finite",
                             argument="target")
        values.append(v)
    return np.array(values)


def _column_for(columns: list[str], ch: Channel, path: Path) -> str:
    wanted = [ch.name, ch.column]
    for col in columns:
        if col in wanted or col.lower() in [w.lower() for w in wanted]:
            return col
    for col in columns:  # the right name with another unit: refuse clearly
        if col.lower().startswith(ch.name.lower() + "_"):
            raise InputError(f"{path}: column '{col}' is in the wrong unit: the model's output "
                             f"'{ch.name}' is in {ch.unit or 'no unit'} (expected '{ch.column}')")
    raise InputError(f"{path}: column '{ch.column}' (or '{ch.name}') is missing")


def _finite_matrix(rows: list[list[Any]], path: Path, outputs: list[Channel],
                   label: str = "row", text: bool = False,
                   line_numbers: list[int] | None = None) -> np.ndarray:
    """The targets as floats. Only CSV cells (``text``) may be strings; a boolean, a
    string in YAML or Parquet, a number too large for a float, or a non-finite value is
    refused naming the row (``line_numbers``: what to call each row in messages, a CSV's
    line numbers; default 1..) and field."""
    import numbers

    from scp.artefacts import MAX_MAGNITUDE

    out = np.empty((len(rows), len(outputs)))
    for i, row in enumerate(rows):
        n = line_numbers[i] if line_numbers is not None else i + 1
        for j, (ch, v) in enumerate(zip(outputs, row, strict=True)):
            where = f"{path}: {label} {n}, field '{ch.name}'"
            shown = repr(v) if len(repr(v)) <= 40 else repr(v)[:37] + "..."
            if isinstance(v, bool) or not (isinstance(v, numbers.Real)
                                           or (text and isinstance(v, str))):
                raise InputError(f"{where}: {shown} is not a number")
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise InputError(f"{where}: {shown} is not a number") from None
            except OverflowError:
                raise InputError(f"{where}: {shown} is out of range") from None
            if not math.isfinite(f):
                raise InputError(f"{where}: {shown} is not finite")
            if abs(f) > MAX_MAGNITUDE:
                raise InputError(f"{where}: {shown} is out of range")
            out[i, j] = f
    return out


def _from_yaml(path: Path, outputs: list[Channel]) -> tuple[np.ndarray, list[str]]:
    doc = load_yaml_file(path, "scp.targets/1")
    if isinstance(doc, dict):
        if "schema" in doc:
            check_schema(path, doc["schema"], "targets")
        unit = doc.get("unit")
        if unit is not None:
            wrong = [c for c in outputs if c.unit and c.unit != unit]
            if wrong:
                raise InputError(f"{path}: field 'unit' is {unit!r} but the model's output "
                                 f"'{wrong[0].name}' is in {wrong[0].unit}")
        items = doc.get("targets")
    else:
        items = doc
    if not isinstance(items, list) or not items:
        raise InputError(f"{path}: field 'targets' must be a non-empty list")
    rows, names = [], []
    for i, item in enumerate(items):
        if isinstance(item, dict):
            extra = [k for k in item if k not in ("name", *[c.name for c in outputs])]
            for k in extra:
                if any(k.startswith(c.name + "_") for c in outputs):
                    raise InputError(f"{path}: targets[{i}] field '{k}' is in the wrong unit "
                                     "(give plain output names in the model's units)")
            missing = [c.name for c in outputs if c.name not in item]
            if missing:
                raise InputError(f"{path}: targets[{i}] field '{missing[0]}' is missing")
            rows.append([item[c.name] for c in outputs])
            names.append(str(item.get("name", f"t{i + 1}")))
        elif isinstance(item, list):
            if len(item) != len(outputs):
                raise InputError(f"{path}: targets[{i}] has {len(item)} values, expected "
                                 f"{len(outputs)} ({','.join(c.name for c in outputs)})")
            rows.append(item)
            names.append(f"t{i + 1}")
        else:
            raise InputError(f"{path}: targets[{i}] must be a list or a mapping")
    return _finite_matrix(rows, path, outputs, "target"), names


def _delimiter(header_line: str) -> str:
    """The CSV's separator: ',' unless the header has none and ';' or a tab instead (a
    spreadsheet's "CSV" in a locale with a decimal comma)."""
    counts = {d: header_line.count(d) for d in (",", ";", "\t")}
    best = max(counts, key=lambda d: counts[d])
    return best if counts[best] and counts[","] == 0 else ","


def _from_csv(path: Path, outputs: list[Channel]) -> tuple[np.ndarray, list[str]]:
    from scp.artefacts import sniff

    if sniff(path) == "parquet":
        raise InputError(f"{path}: is a Parquet file, expected CSV targets (text)")
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            first = fh.readline()
            fh.seek(0)
            reader = csv.reader(fh, delimiter=_delimiter(first))
            header = next(reader, None)
            body = []  # (the file's line number, fields): the header is line 1
            for r in reader:
                if any(s.strip() for s in r):
                    body.append((reader.line_num, r))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read CSV: {exc}") from None
    if not header:
        raise InputError(f"{path}: empty CSV (a header row with {outputs[0].column}, ... is "
                         "needed)")
    header = [h.strip() for h in header]
    cols = [header.index(_column_for(header, ch, path)) for ch in outputs]
    name_col = header.index("name") if "name" in header else None
    rows, names, lines = [], [], []
    for line, r in body:
        if len(r) != len(header):
            raise InputError(f"{path}: line {line} has {len(r)} fields, header has "
                             f"{len(header)}")
        rows.append([r[c].strip() for c in cols])
        names.append(r[name_col].strip() if name_col is not None else f"t{len(rows)}")
        lines.append(line)
    if not rows:
        raise InputError(f"{path}: no targets (only a header)")
    return _finite_matrix(rows, path, outputs, "line", text=True, line_numbers=lines), names


def _from_parquet(path: Path, outputs: list[Channel]) -> tuple[np.ndarray, list[str]]:
    import pyarrow.parquet as pq

    from scp.artefacts import read_parquet_meta

    try:
        found = read_parquet_meta(path, "targets").get("schema")
    except InputError as exc:
        if "no scp metadata" not in str(exc):
            raise
        found = None  # a plain Parquet table of targets
    if found is not None and not str(found).startswith("scp.targets/"):
        raise InputError(f"{path}: is a '{found}' artefact, not targets (give a table with "
                         f"columns {', '.join(c.column for c in outputs)}, or scp.targets/1)")
    try:
        frame = pq.read_table(path).to_pandas()
    except Exception as exc:
        raise InputError(f"{path}: not a readable Parquet file ({type(exc).__name__})") from None
    cols = [_column_for(list(frame.columns), ch, path) for ch in outputs]
    if len(frame) == 0:
        raise InputError(f"{path}: no targets (empty table)")
    names = ([str(v) for v in frame["name"]] if "name" in frame.columns
             else [f"t{i + 1}" for i in range(len(frame))])
    return _finite_matrix(frame[cols].to_numpy(dtype=object).tolist(), path, outputs,
                          "row"), names


def load_targets(path: str | os.PathLike, outputs: list[Channel]) -> tuple[np.ndarray, list[str]]:
    """Read targets for a model with these outputs: (N, m) array and N names."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        return _from_yaml(path, outputs)
    if suffix == ".csv":
        return _from_csv(path, outputs)
    if suffix == ".parquet":
        return _from_parquet(path, outputs)
    raise InputError(f"{path}: unknown targets format {suffix!r} (use .yaml, .csv or .parquet)")


PLANES = {"xy": (0, 1, 2), "xz": (0, 2, 1), "yz": (1, 2, 0)}


# ---------------------------------------------------------------- generated targets
def random_reachable_targets(model: Any, lo: np.ndarray, hi: np.ndarray, n: int,
                             seed: int = 0) -> tuple[np.ndarray, list[str]]:
    """N targets the model says are reachable: the model's image of uniform random
    pressures in the box (so each has an exact solution)."""
    check_target_count(n, f"random {n}", argument="random")
    rng = np.random.default_rng(seed)
    P = rng.uniform(lo, hi, size=(n, len(lo)))
    return model.predict(P), [f"r{i + 1}" for i in range(n)]


def plane_grid_targets(model: Any, lo: np.ndarray, hi: np.ndarray, plane: str,
                       n_side: int, at: float | None, solver: Any,
                       seed: int = 0) -> tuple[np.ndarray, list[str], int]:
    """A grid of targets over a plane of the model's workspace, reachable ones only.

    The grid spans the workspace's extent in the plane's two coordinates; the third is
    fixed at ``at`` (default: the workspace's mean). Returns targets, names and the number
    of grid points dropped as unreachable."""
    if plane not in PLANES:
        raise InputError(f"grid {plane!r}: plane must be one of {', '.join(PLANES)}",
                         argument="grid")
    names = [ch.name for ch in model.outputs]
    if names[:3] != ["x", "y", "z"]:
        raise InputError("grid needs a model whose outputs are x, y, z", argument="grid")
    if n_side < 2:
        raise InputError(f"grid_size {n_side}: need at least 2 points per side",
                         argument="grid_size")
    check_target_count(n_side * n_side, f"grid_size {n_side} ({n_side} x {n_side} points)",
                       argument="grid_size")
    a, b, c = PLANES[plane]
    rng = np.random.default_rng(seed)
    cloud = model.predict(rng.uniform(lo, hi, size=(4000, len(lo))))
    ga = np.linspace(cloud[:, a].min(), cloud[:, a].max(), n_side)
    gb = np.linspace(cloud[:, b].min(), cloud[:, b].max(), n_side)
    A, B = np.meshgrid(ga, gb, indexing="ij")
    T = np.zeros((A.size, 3))
    T[:, a], T[:, b] = A.ravel(), B.ravel()
    T[:, c] = float(cloud[:, c].mean()) if at is None else float(at)
    sol = solver.solve(T)
    keep = sol.reachable
    T = T[keep]
    if len(T) == 0:
        raise InputError(f"grid {plane}: no reachable grid point (try another at)",
                         argument=("grid", "at"))
    return T, [f"g{i + 1}" for i in range(len(T))], int((~keep).sum())


# ---------------------------------------------------------------- the run


@dataclass
class RandomTargets:
    """``n`` random targets the model can reach (its image of uniform random pressures)."""

    n: int
    seed: int = 0


@dataclass
class GridTargets:
    """A grid of ``n_side`` x ``n_side`` targets over a plane (xy, xz, yz) of the model's
    workspace at ``at`` (default: its mean); the unreachable points are dropped."""

    plane: str
    n_side: int = 7
    at: float | None = None
    seed: int = 0
