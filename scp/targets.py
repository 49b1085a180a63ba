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
from collections.abc import Iterator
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


def _csv_header(path: Path, outputs: list[Channel]) -> tuple[str, list[str]]:
    """(separator, stripped header) of a CSV of targets; refuses a Parquet file, an
    unreadable or empty file."""
    from scp.artefacts import sniff

    if sniff(path) == "parquet":
        raise InputError(f"{path}: is a Parquet file, expected CSV targets (text)")
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            first = fh.readline()
            fh.seek(0)
            header = next(csv.reader(fh, delimiter=_delimiter(first)), None)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read CSV: {exc}") from None
    if not header:
        raise InputError(f"{path}: empty CSV (a header row with {outputs[0].column}, ... is "
                         "needed)")
    return _delimiter(first), [h.strip() for h in header]


def _check_csv_rows(path: Path, outputs: list[Channel]) -> None:
    """Read the CSV's targets row by row with Python's csv module and raise for the first
    bad one, naming its line (the header is line 1; blank rows are skipped) and field:
    the reference reading, run when the batched reader met a problem."""
    sep, header = _csv_header(path, outputs)
    cols = [header.index(_column_for(header, ch, path)) for ch in outputs]
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh, delimiter=sep)
            next(reader)
            for r in reader:
                if not any(s.strip() for s in r):
                    continue
                if len(r) != len(header):
                    raise InputError(f"{path}: line {reader.line_num} has {len(r)} fields, "
                                     f"header has {len(header)}")
                _finite_matrix([[r[c].strip() for c in cols]], path, outputs, "line",
                               text=True, line_numbers=[reader.line_num])
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read CSV: {exc}") from None


def _checked_block(values: list[Any]) -> np.ndarray | None:
    """A batch's output columns (numeric Arrow arrays) as an (N, m) float array, or None
    when a value is missing, not finite or out of range (the caller then names it)."""
    from scp.artefacts import MAX_MAGNITUDE

    try:
        out = np.column_stack([np.asarray(v.to_numpy(zero_copy_only=False), dtype=float)
                               for v in values])
    except (TypeError, ValueError):
        return None
    if not (np.all(np.isfinite(out)) and np.all(np.abs(out) <= MAX_MAGNITUDE)):
        return None
    return out


def _csv_batches(path: Path, outputs: list[Channel], batch_rows: int
                 ) -> Iterator[tuple[np.ndarray, list[str]]]:
    """The CSV read in record batches by ``pyarrow.csv.open_csv`` (the cells as text,
    converted per batch); on any problem the reference reader (:func:`_csv_rows`) finds
    and names the first bad line."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.csv as pacsv

    sep, header = _csv_header(path, outputs)
    cols = [header.index(_column_for(header, ch, path)) for ch in outputs]
    name_col = header.index("name") if "name" in header else None
    keys = [f"c{i}" for i in range(len(header))]
    # ~64 bytes a row: blocks of about batch_rows rows
    read = pacsv.ReadOptions(column_names=keys, skip_rows=1,
                             block_size=max(1 << 16, min(64 * batch_rows, 1 << 28)))
    parse = pacsv.ParseOptions(delimiter=sep, newlines_in_values=True)
    convert = pacsv.ConvertOptions(column_types={k: pa.string() for k in keys},
                                   strings_can_be_null=False, quoted_strings_can_be_null=False)

    def reference_error(detail: str) -> InputError:
        _check_csv_rows(path, outputs)
        return InputError(f"{path}: cannot read CSV: {detail}")

    n = 0
    try:
        reader = pacsv.open_csv(path, read_options=read, parse_options=parse,
                                convert_options=convert)
        for batch in reader:
            text = [pc.utf8_trim_whitespace(batch.column(i)) for i in range(len(keys))]
            blank = None
            for t in text:
                b = pc.equal(t, "")
                blank = b if blank is None else pc.and_(blank, b)
            if blank is not None and pc.any(blank).as_py():
                keep = pc.invert(blank)
                text = [pc.filter(t, keep) for t in text]
            rows = len(text[0]) if text else 0
            if rows == 0:
                continue
            try:
                values = [pc.cast(text[c], pa.float64()) for c in cols]
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
                raise reference_error(str(exc).splitlines()[0]) from None
            T = _checked_block(values)
            if T is None:
                raise reference_error("a value is not finite or out of range")
            names = (text[name_col].to_pylist() if name_col is not None
                     else [f"t{n + i + 1}" for i in range(rows)])
            n += rows
            for s in range(0, rows, batch_rows):
                yield T[s:s + batch_rows], names[s:s + batch_rows]
    except pa.ArrowInvalid as exc:   # a parse error (fields per line, quoting)
        raise reference_error(str(exc).splitlines()[0]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read CSV: {exc}") from None
    if n == 0:
        raise InputError(f"{path}: no targets (only a header)")


def _parquet_file(path: Path, outputs: list[Channel]) -> tuple[Any, list[str]]:
    """(the open ``pyarrow.parquet.ParquetFile``, the output columns) of targets in
    Parquet: a plain table or ``scp.targets/1``, never another scp artefact."""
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
        pf = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 20)
    except Exception as exc:
        raise InputError(f"{path}: not a readable Parquet file ({type(exc).__name__})") from None
    cols = [_column_for(list(pf.schema_arrow.names), ch, path) for ch in outputs]
    if pf.metadata.num_rows == 0:
        raise InputError(f"{path}: no targets (empty table)")
    return pf, cols


def _parquet_batches(path: Path, outputs: list[Channel], batch_rows: int
                     ) -> Iterator[tuple[np.ndarray, list[str]]]:
    """Targets in Parquet read by ``ParquetFile.iter_batches``; a value that is not a
    finite number is named by its row (1-based) and field."""
    pf, cols = _parquet_file(path, outputs)
    has_name = "name" in pf.schema_arrow.names
    n = 0
    try:
        for batch in pf.iter_batches(batch_size=batch_rows,
                                     columns=cols + (["name"] if has_name else [])):
            values = [batch.column(j) for j in range(len(cols))]
            T = _checked_block(values)
            if T is None:   # name the first bad cell
                rows = list(zip(*[v.to_pylist() for v in values], strict=True))
                _finite_matrix([list(r) for r in rows], path, outputs, "row",
                               line_numbers=list(range(n + 1, n + len(rows) + 1)))
                raise InputError(f"{path}: rows {n + 1}-{n + len(rows)}: not numbers")
            rows = len(T)
            names = ([str(v) for v in batch.column(len(cols)).to_pylist()] if has_name
                     else [f"t{n + i + 1}" for i in range(rows)])
            n += rows
            yield T, names
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{path}: not a readable Parquet file ({type(exc).__name__})") from None


def count_targets(path: str | os.PathLike) -> int | None:
    """How many targets a file holds, cheaply (a Parquet file's metadata; a CSV's line
    count less its header, blank lines included: an upper bound), for a progress bar; None
    when unknown (YAML, an unreadable file)."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            return int(pq.ParquetFile(path).metadata.num_rows)
        if suffix == ".csv":
            lines, last = 0, b"\n"
            with open(path, "rb") as fh:
                while chunk := fh.read(1 << 24):
                    lines += chunk.count(b"\n")
                    last = chunk[-1:]
            return max(lines + (last != b"\n") - 1, 0)
    except Exception:
        return None
    return None


#: rows per batch of a streamed targets file (scp solve --targets)
BATCH_ROWS = 16384


def iter_target_batches(path: str | os.PathLike, outputs: list[Channel],
                        batch_rows: int = BATCH_ROWS) -> Iterator[tuple[np.ndarray, list[str]]]:
    """Read targets in batches of at most ``batch_rows``: (T (k, m), k names) each, the
    same values and names :func:`load_targets` returns, in memory of one batch (CSV and
    Parquet are streamed; YAML, a small hand-written format, is read whole)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        yield from _csv_batches(path, outputs, batch_rows)
    elif suffix == ".parquet":
        yield from _parquet_batches(path, outputs, batch_rows)
    else:
        T, names = load_targets(path, outputs)
        for s in range(0, len(T), batch_rows):
            yield T[s:s + batch_rows], names[s:s + batch_rows]


def load_targets(path: str | os.PathLike, outputs: list[Channel]) -> tuple[np.ndarray, list[str]]:
    """Read targets for a model with these outputs: (N, m) array and N names."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        return _from_yaml(path, outputs)
    if suffix in (".csv", ".parquet"):
        parts = list(iter_target_batches(path, outputs))
        return (np.concatenate([t for t, _ in parts]),
                [nm for _, names in parts for nm in names])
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


def random_targets(model: Any, n: int, workspace: str | os.PathLike | None = None,
                   seed: int = 0) -> tuple[np.ndarray, list[str], dict[str, Any]]:
    """N random targets the model can reach, drawn from a ``scp workspace`` table when
    given (its rows at random: scp/workspace.py), else the model's image of uniform random
    pressures in its box; (targets, names, made_from)."""
    if workspace is None:
        T, names = random_reachable_targets(model, model.p_min, model.p_max, n, seed)
        return T, names, {}
    from scp.workspace import workspace_targets

    check_target_count(n, f"random {n}", argument="random")
    return workspace_targets(workspace, model, n, seed), [f"r{i + 1}" for i in range(n)], \
        {"workspace": workspace}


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
    """``n`` random targets the model can reach: its image of uniform random pressures, or
    rows drawn from a ``scp workspace`` table (``workspace``, scp/workspace.py)."""

    n: int
    seed: int = 0
    workspace: str | os.PathLike | None = None


@dataclass
class GridTargets:
    """A grid of ``n_side`` x ``n_side`` targets over a plane (xy, xz, yz) of the model's
    workspace at ``at`` (default: its mean); the unreachable points are dropped."""

    plane: str
    n_side: int = 7
    at: float | None = None
    seed: int = 0
