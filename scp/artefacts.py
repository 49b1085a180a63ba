"""The artefact contract shared by every command.

Every artefact states ``schema: scp.<kind>/<version>``, the scp version, the creation
time and the SHA-256 of each input artefact it was made from (``made_from:
{role: {path, sha256}}``). YAML artefacts carry this
as top-level keys; Parquet artefacts carry it as JSON under the ``scp`` key of the Arrow
schema metadata. Writes are atomic (temporary file in the same folder, then rename), so
an interrupted command never leaves a half-written artefact. Readers check schema and
version and raise :class:`~scp.errors.InputError` with one line naming file and field.

Only PyYAML is imported at module load (start-up time matters for ``scp solve``); hashlib,
tempfile, pandas and pyarrow are imported by the functions that use them.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from scp import __version__
from scp.errors import InputError

if TYPE_CHECKING:
    import numpy as np

#: the largest magnitude of any number read from a file (far beyond any physical quantity
#: scp reads in its units: kPa, mm, s, Hz; keeps arithmetic away from overflow)
MAX_MAGNITUDE = 1e12

#: Current version of every artefact kind scp writes.
SCHEMA_VERSIONS: dict[str, int] = {
    "model": 1,
    "calibration": 1,
    "dataset": 1,
    "journal": 1,
    "transients": 1,
    "solutions": 1,
    "solution": 1,
    "validation": 1,
    "validation-summary": 1,
    "reach": 1,
    "reach-summary": 1,
    "rig": 1,
    "plan": 1,
    "targets": 1,
    "import-map": 1,
    "workspace": 1,
    "workspace-summary": 1,
}

try:  # the C loader is several times faster; fall back to pure Python
    _Loader: Any = yaml.CSafeLoader
    _Dumper: Any = yaml.CSafeDumper
except AttributeError:  # pragma: no cover - depends on the PyYAML build
    _Loader = yaml.SafeLoader
    _Dumper = yaml.SafeDumper


# ---------------------------------------------------------------- plain YAML
#: aliases (``*name``) a YAML file may use; scp never writes one, a hand-written file may
ALIAS_BUDGET = 64
#: nodes that aliases may add to a document when expanded (a "billion laughs" stops here)
EXPANSION_BUDGET = 100_000

_CORE_TAGS = frozenset(f"tag:yaml.org,2002:{t}"
                       for t in ("null", "bool", "int", "float", "str", "seq", "map"))
#: YAML 1.1 resolvers that are not plain data: timestamps (read as the string written),
#: merge keys ``<<`` and the ``=`` value key (read as plain string keys)
_DROPPED_RESOLVERS = frozenset(f"tag:yaml.org,2002:{t}" for t in ("timestamp", "merge", "value"))


class PlainYAMLError(yaml.constructor.ConstructorError):
    """A YAML construct scp does not read (a tag, a duplicate key, an alias bomb)."""


class PlainLoader(_Loader):
    """The one YAML loader of every scp reader: ``yaml.SafeLoader`` (its C build when
    available) restricted to plain data.

    Refused: any tag outside the core schema (``!!binary``, ``!!set``, ``!!timestamp``,
    ``!!omap``, ``!!pairs``, application tags), duplicate mapping keys, keys that are not
    strings, numbers, booleans or null, recursive aliases, more than :data:`ALIAS_BUDGET`
    aliases or aliases that expand the document by more than :data:`EXPANSION_BUDGET` nodes.
    Unquoted dates and times are read as strings, ``<<`` as an ordinary key.
    """

    yaml_implicit_resolvers = {
        first: [(tag, rx) for tag, rx in resolvers if tag not in _DROPPED_RESOLVERS]
        for first, resolvers in _Loader.yaml_implicit_resolvers.items()
    }


    def construct_document(self, node: Any) -> Any:
        _check_expansion(node)
        return super().construct_document(node)

    def construct_object(self, node: Any, deep: bool = False) -> Any:
        if node.tag not in _CORE_TAGS:
            tag = node.tag.replace("tag:yaml.org,2002:", "!!")
            raise PlainYAMLError(None, None, f"tag {tag!r} is not plain YAML "
                                 "(scp reads strings, numbers, booleans, null, lists "
                                 "and mappings)", node.start_mark)
        return super().construct_object(node, deep=deep)

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if not isinstance(key, (str, int, float, bool)) and key is not None:
                raise PlainYAMLError(None, None, f"a mapping key must be a string or a "
                                     f"number, got a {type(key).__name__}",
                                     key_node.start_mark)
            if key in seen:
                raise PlainYAMLError(None, None, f"key {key!r} appears twice (first at line "
                                     f"{seen[key] + 1})", key_node.start_mark)
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


# YAML 1.2 floats as well as YAML 1.1's: PyYAML reads ``2.5e6`` and ``1e-3`` (no dot, or
# no exponent sign) as strings, which a reader of numbers would then refuse
_FLOAT_12 = re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$")
for _first in "-+0123456789.":
    PlainLoader.yaml_implicit_resolvers.setdefault(_first, []).insert(
        0, ("tag:yaml.org,2002:float", _FLOAT_12))


def _check_expansion(root: Any) -> None:
    """Refuse recursive aliases and alias expansion past the budgets (iteratively: a deep
    document cannot exhaust the stack here)."""
    size: dict[int, int] = {}
    reached: set[int] = set()
    aliases = 0
    stack: list[tuple[Any, bool]] = [(root, False)]
    on_path: set[int] = set()
    literal = 0
    while stack:
        node, done = stack.pop()
        key = id(node)
        kids = _children(node)
        if done:
            on_path.discard(key)
            size[key] = 1 + sum(size[id(k)] for k in kids)
            continue
        if key in reached:
            if key in on_path:
                raise PlainYAMLError(None, None, "a recursive alias is not plain YAML",
                                     node.start_mark)
            aliases += 1
            if aliases > ALIAS_BUDGET:
                raise PlainYAMLError(None, None, f"more than {ALIAS_BUDGET} aliases",
                                     node.start_mark)
            continue
        reached.add(key)
        literal += 1
        on_path.add(key)
        stack.append((node, True))
        stack.extend((k, False) for k in reversed(kids))
    # expanded size of the tree (a shared node counts each time it is reached)
    expanded = size[id(root)]
    if expanded - literal > EXPANSION_BUDGET:
        raise PlainYAMLError(None, None, f"aliases expand the document to {expanded} nodes "
                             f"(more than {EXPANSION_BUDGET} beyond the {literal} written)",
                             root.start_mark)


def _children(node: Any) -> list[Any]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def schema_tag(kind: str, version: int | None = None) -> str:
    return f"scp.{kind}/{SCHEMA_VERSIONS[kind] if version is None else version}"


def sha256_file(path: str | os.PathLike) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def now_iso() -> str:
    import datetime as _dt

    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def provenance(inputs: Mapping[str, str | os.PathLike] | None = None) -> dict[str, Any]:
    """Return ``{role: {path, sha256}}`` for the input artefacts of a command."""
    out: dict[str, Any] = {}
    for role, path in (inputs or {}).items():
        if path is None:
            continue
        out[role] = {"path": str(path), "sha256": sha256_file(path)}
    return out


def header(kind: str, inputs: Mapping[str, str | os.PathLike] | None = None) -> dict[str, Any]:
    """The header every artefact starts with."""
    return {
        "schema": schema_tag(kind),
        "scp_version": __version__,
        "created": now_iso(),
        "made_from": provenance(inputs),
    }


#: renames deferred by :func:`written_together` (None when no group is open)
_GROUP: list[tuple[Path, Path, Any]] | None = None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path ``.NAME.*.tmp`` beside ``path``; rename it over ``path`` only
    on success (inside :func:`written_together`, when the whole group has succeeded).

    The temporary file is flock'ed while it exists, so orphans that a killed writer left
    (their lock died with it) are removed by the next write of ``path`` and a live
    writer's file never is."""
    path = Path(path)
    parent = check_output_folder(path)
    clean_orphans(path)
    tmp_path, lock = _locked_temp(path, parent)
    try:
        yield tmp_path
        if _GROUP is not None:
            _GROUP.append((tmp_path, path, lock))
            return
        os.replace(tmp_path, path)
        lock.close()
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        lock.close()
        raise


def _locked_temp(path: Path, parent: Path) -> tuple[Path, Any]:
    import fcntl
    import tempfile

    while True:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
        lock = os.fdopen(fd, "rb")
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        if os.fstat(lock.fileno()).st_nlink:  # not removed as an orphan before the lock
            break
        lock.close()
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; artefacts are ordinary files
    return Path(tmp), lock


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def clean_orphans(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files ``.NAME.*.tmp`` a killed writer of ``path`` left behind
    (those no live writer holds locked); return them."""
    import fcntl

    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    removed = []
    for tmp in parent.glob(f".{path.name}.*.tmp"):
        if not tmp.is_file():
            continue
        try:
            fh = open(tmp, "rb")  # noqa: SIM115
        except OSError:
            continue
        with fh:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue  # a live writer's
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
                removed.append(tmp)
    return removed


@contextlib.contextmanager
def written_together() -> Iterator[None]:
    """Make the artefacts written inside appear together: each is written to its temporary
    file as usual, and only when all have been written are they renamed into place (the
    first written last, so it is there only if the others are). If any write fails (a full
    disk) none appears; a kill can only fall between two renames."""
    global _GROUP
    if _GROUP is not None:  # nested: the outer group renames
        yield
        return
    _GROUP = group = []
    try:
        yield
    except BaseException:
        _GROUP = None
        for tmp, _, lock in group:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            lock.close()
        raise
    _GROUP = None
    try:
        for tmp, path, _ in reversed(group):
            os.replace(tmp, path)
    finally:
        for tmp, _, lock in group:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            lock.close()


def _plain(obj: Any) -> Any:
    """Convert numpy scalars/arrays and tuples to plain YAML-safe Python values."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):
        return _plain(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else obj
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dump_yaml_text(doc: Mapping[str, Any]) -> str:
    return yaml.dump(_plain(doc), Dumper=_Dumper, sort_keys=False, default_flow_style=None,
                     width=100)


def write_yaml(
    path: str | os.PathLike,
    kind: str,
    body: Mapping[str, Any],
    inputs: Mapping[str, str | os.PathLike] | None = None,
) -> dict[str, Any]:
    """Write a YAML artefact atomically; return the document written."""
    check_output(path, kind, inputs)
    doc = header(kind, inputs)
    doc.update(body)
    text = dump_yaml_text(doc)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return doc


PARQUET_MAGIC = b"PAR1"


def sniff(path: str | os.PathLike) -> str:
    """``'parquet'`` when the file starts with the Parquet magic bytes, else ``'yaml'``
    (text: YAML or CSV). Readers decide by content, not by the file name."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return "parquet" if head == PARQUET_MAGIC else "yaml"


def load_yaml_file(path: str | os.PathLike, expected: str | None = None) -> Any:
    """Parse a YAML file; any problem is one line naming the file. ``expected`` names what
    the caller wanted (e.g. ``'scp.model/1'``) when the file turns out to be Parquet."""
    path = Path(path)
    if sniff(path) == "parquet":
        what = f"'{expected}'" if expected else "YAML"
        hint = ""
        try:
            found = read_parquet_meta(path).get("schema")
            hint = f" (a '{found}' artefact)" if found else ""
        except InputError:
            pass
        raise InputError(f"{path}: is a Parquet file{hint}, expected {what} (YAML text)")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None
    return parse_yaml_text(text, path)


def parse_yaml_text(text: str, path: str | os.PathLike = "<yaml>") -> Any:
    """Parse plain YAML (:class:`PlainLoader`); any problem is one line naming ``path``."""
    try:
        return yaml.load(text, Loader=PlainLoader)
    except PlainYAMLError as exc:
        mark = exc.problem_mark
        where = f"line {mark.line + 1}: " if mark is not None else ""
        raise InputError(f"{path}: {where}{exc.problem}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = " ".join(str(getattr(exc, "problem", None) or "invalid YAML").split())
        raise InputError(f"{path}: not valid YAML{where}: {problem}") from None
    except (ValueError, OverflowError) as exc:  # e.g. an integer past Python's digit limit
        raise InputError(f"{path}: not valid YAML: {_one_line(exc)}") from None
    except RecursionError:
        raise InputError(f"{path}: not valid YAML: nested too deeply") from None


def _one_line(exc: BaseException, limit: int = 200) -> str:
    """An exception's message on one line (pyarrow's run to dozens), cut at ``limit``."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_schema(path: str | os.PathLike, found: Any, kind: str) -> int:
    """Check a ``schema`` value against ``kind``; return its version."""
    expected = schema_tag(kind)
    if found is None:
        raise InputError(f"{path}: field 'schema' is missing (expected '{expected}')")
    if not isinstance(found, str) or "/" not in found:
        raise InputError(f"{path}: field 'schema' is {found!r}, expected '{expected}'")
    name, _, ver = found.partition("/")
    if name != f"scp.{kind}":
        raise InputError(f"{path}: is a '{found}' artefact, expected '{expected}'")
    try:
        version = int(ver)
    except ValueError:
        raise InputError(f"{path}: field 'schema' has a bad version {ver!r}") from None
    if version > SCHEMA_VERSIONS[kind] or version < 1:
        raise InputError(
            f"{path}: schema version {version} is not supported by scp {__version__} "
            f"(supports up to {SCHEMA_VERSIONS[kind]})"
        )
    return version


def read_yaml(path: str | os.PathLike, kind: str) -> dict[str, Any]:
    """Read a YAML artefact of ``kind`` and check its schema header."""
    doc = load_yaml_file(path, schema_tag(kind))
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a mapping with 'schema: {schema_tag(kind)}'")
    check_schema(path, doc.get("schema"), kind)
    return doc


# ---------------------------------------------------------------- field helpers
def closest(key: str, candidates: Iterable[Any], cutoff: float = 0.6) -> str | None:
    """The candidate nearest ``key`` (difflib), or None: the one did-you-mean mechanism of
    every reader (a missing key's near miss, an unknown key's nearest known key)."""
    import difflib

    close = difflib.get_close_matches(str(key), [str(k) for k in candidates if k != key],
                                      n=1, cutoff=cutoff)
    return close[0] if close else None


def near_miss(key: str, present: Any) -> str:
    """' (found 'gian': misspelt?)' when a present key is a near miss of ``key``, else ''."""
    close = closest(key, present, cutoff=0.7) if isinstance(present, Mapping) else None
    return f" (found '{close}': misspelt?)" if close else ""


def field(doc: Mapping[str, Any], key: str, path: str | os.PathLike, where: str = "") -> Any:
    """Return ``doc[key]`` or fail naming the file and field: "field 'gain' is missing",
    with the near miss when there is one ("(found 'gian': misspelt?)")."""
    if not isinstance(doc, Mapping) or key not in doc:
        hint = near_miss(key, doc) if isinstance(doc, Mapping) else ""
        raise InputError(f"{path}: field '{where}{key}' is missing{hint}")
    return doc[key]


def as_float(value: Any, path: str | os.PathLike, name: str, *, finite: bool = True,
             lo: float | None = None, hi: float | None = None) -> float:
    """A number from a file: an int or float (not a boolean, not a string such as
    ``'550'``), finite unless ``finite=False``, within ``[lo, hi]`` when given and never
    beyond :data:`MAX_MAGNITUDE` (a 400-digit integer is refused, not an OverflowError)."""
    import numbers

    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"{path}: field '{name}' must be a number, got {_short(value)}")
    try:
        out = float(value)
    except (OverflowError, ValueError):
        raise InputError(f"{path}: field '{name}' is out of range, got {_short(value)}") from None
    if math.isnan(out) or (finite and not math.isfinite(out)):
        raise InputError(f"{path}: field '{name}' is not finite, got {_short(value)}")
    if math.isfinite(out) and abs(out) > MAX_MAGNITUDE:
        raise InputError(f"{path}: field '{name}' is out of range (|value| above "
                         f"{MAX_MAGNITUDE:g}), got {_short(value)}")
    if (lo is not None and out < lo) or (hi is not None and out > hi):
        raise InputError(f"{path}: field '{name}' must be within {_interval(lo, hi)}, "
                         f"got {_short(value)}")
    return out


def as_numbers(value: Any, path: str | os.PathLike, name: str, *, finite: bool = True) -> Any:
    """A (nested) list of numbers from a file as a float array, each element checked as
    :func:`as_float` checks one (so ``true``, ``'550'`` and a 400-digit integer are refused,
    naming the element); a ragged nesting is refused too."""
    import numpy as np

    def conv(v: Any, where: str) -> Any:
        if isinstance(v, list):
            return [conv(x, f"{where}[{i}]") for i, x in enumerate(v)]
        return as_float(v, path, where, finite=finite)

    data = conv(value, name)
    try:
        return np.array(data, dtype=float)
    except ValueError:
        raise InputError(f"{path}: field '{name}' is a ragged list (rows of different "
                         "lengths)") from None


def as_int(value: Any, path: str | os.PathLike, name: str, *, lo: int | None = None,
           hi: int | None = None) -> int:
    """An integer from a file (not a boolean, a float or a string), within ``[lo, hi]``."""
    import numbers

    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InputError(f"{path}: field '{name}' must be an integer, got {_short(value)}")
    out = int(value)
    if (lo is not None and out < lo) or (hi is not None and out > hi):
        raise InputError(f"{path}: field '{name}' must be within {_interval(lo, hi)}, "
                         f"got {_short(value)}")
    return out


def _interval(lo: float | None, hi: float | None) -> str:
    return f"[{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}]"


def _short(value: Any, limit: int = 40) -> str:
    """``repr`` of a value from a file, cut short (a 400-digit number stays one short line)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10 ** 30:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_keys(doc: Mapping[str, Any], known: Iterable[str], path: str | os.PathLike,
               where: str = "", required: Iterable[str] = ()) -> None:
    """Refuse a key of ``doc`` not in ``known``, naming the nearest known key; when that
    nearest key is a ``required`` one the file lacks, the required key is what is wrong:
    "field 'gain' is missing (found 'gian': misspelt?)" (as :func:`field` says it)."""
    known = list(known)
    required = [k for k in required if k not in doc]
    for key in required:
        hint = near_miss(key, doc)
        if hint:
            raise InputError(f"{path}: field '{where}{key}' is missing{hint}")
    for key in doc:
        if key not in known:
            close = closest(str(key), known)
            hint = f" (did you mean '{where}{close}'?)" if close else (
                f" (known: {', '.join(known)})" if len(known) <= 12 else "")
            raise InputError(f"{path}: field '{where}{key}' is unknown{hint}")


# ---------------------------------------------------------------- Parquet
def write_parquet(
    path: str | os.PathLike,
    kind: str,
    frame: Any,
    inputs: Mapping[str, str | os.PathLike] | None = None,
    meta: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write a pandas DataFrame as a Parquet artefact with the header in the Arrow metadata."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    check_output(path, kind, inputs)
    doc = header(kind, inputs)
    if meta:
        doc.update(_plain(dict(meta)))
    table = pa.Table.from_pandas(frame, preserve_index=False)
    existing = dict(table.schema.metadata or {})
    existing[b"scp"] = json.dumps(_plain(doc)).encode()
    table = table.replace_schema_metadata(existing)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return doc


@contextlib.contextmanager
def parquet_stream(path: str | os.PathLike, kind: str,
                   inputs: Mapping[str, str | os.PathLike] | None = None,
                   meta: Mapping[str, Any] | None = None) -> Iterator[Any]:
    """Write a Parquet artefact batch by batch: yields ``write(columns)`` (a mapping of
    column name to array or list, or a pyarrow Table), each call one or more row groups of
    a ``pyarrow.parquet.ParquetWriter`` on the temporary file of :func:`atomic_path`,
    renamed over ``path`` when the block ends without an exception (any exception, Ctrl-C
    included, removes it: no half-written artefact). The header is in the Arrow metadata
    as :func:`write_parquet` puts it; memory is one batch, whatever the number of rows."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    check_output(path, kind, inputs)
    doc = header(kind, inputs)
    if meta:
        doc.update(_plain(dict(meta)))
    metadata = {b"scp": json.dumps(_plain(doc)).encode()}
    with atomic_path(path) as tmp:
        writer = None

        def write(columns: Any) -> None:
            nonlocal writer
            table = columns if isinstance(columns, pa.Table) else pa.table(dict(columns))
            if writer is None:
                # no dictionary for floating-point columns: measured values rarely repeat,
                # and trying a dictionary first tripled the time of a float table's write
                writer = pq.ParquetWriter(
                    tmp, table.schema.with_metadata(metadata),
                    use_dictionary=[f.name for f in table.schema
                                    if not pa.types.is_floating(f.type)])
            writer.write_table(table.replace_schema_metadata(metadata))

        try:
            yield write
        finally:
            if writer is not None:
                writer.close()
        if writer is None:
            raise InputError(f"{path}: no rows to write", argument="output")


def read_parquet_meta(path: str | os.PathLike, expected: str | None = None) -> dict[str, Any]:
    import json

    import pyarrow.parquet as pq

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if sniff(path) != "parquet":
        what = f"'{expected}'" if expected else "a Parquet artefact"
        raise InputError(f"{path}: is a text file (YAML or CSV), not Parquet; expected {what}")
    try:
        schema = pq.read_schema(path)
    except Exception as exc:  # pyarrow raises several types for a bad file
        raise InputError(f"{path}: not a readable Parquet file ({type(exc).__name__}: "
                         f"{_one_line(exc)})") from None
    raw = (schema.metadata or {}).get(b"scp")
    if raw is None:
        raise InputError(f"{path}: Parquet file has no scp metadata (field 'schema' missing)")
    try:
        meta = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError, ValueError):
        raise InputError(f"{path}: scp metadata is not valid JSON") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: scp metadata must be a mapping with 'schema', got "
                         f"{type(meta).__name__ if meta is not None else 'null'}")
    return meta


def read_parquet(path: str | os.PathLike, kind: str) -> tuple[Any, dict[str, Any]]:
    """Read a Parquet artefact of ``kind``: (DataFrame, header metadata)."""
    import pyarrow.parquet as pq

    meta = read_parquet_meta(path, schema_tag(kind))
    check_schema(path, meta.get("schema"), kind)
    try:
        frame = pq.read_table(path).to_pandas()
    except Exception as exc:
        raise InputError(f"{path}: cannot read table ({type(exc).__name__}: "
                         f"{_one_line(exc)})") from None
    if kind in _NUMERIC_TABLES:
        check_numeric_columns(frame, path, skip=_NUMERIC_TABLES[kind])
    return frame, meta


#: kinds whose every column is a number (but those named), checked on reading
_NUMERIC_TABLES: dict[str, tuple[str, ...]] = {"transients": ("settled",)}


def check_numeric_columns(frame: Any, path: str | os.PathLike,
                          skip: Iterable[str] = ()) -> None:
    """Every column (but ``skip``) holds numbers (not booleans or text) whose finite values
    are within :data:`MAX_MAGNITUDE`; else one line naming the column."""
    import numpy as np

    skip = set(skip)
    for col in frame.columns:
        if col in skip:
            continue
        kind = frame[col].dtype.kind
        if kind not in "iuf":
            what = {"b": "booleans", "O": "text", "U": "text", "S": "bytes"}.get(kind,
                                                                                 "others")
            raise InputError(f"{path}: column '{col}' must hold numbers, it holds {what}")
        vals = frame[col].to_numpy(dtype=float)
        big = np.isfinite(vals) & (np.abs(vals) > MAX_MAGNITUDE)
        if big.any():
            row = int(np.argmax(big))
            raise InputError(f"{path}: column '{col}' row {row + 1}: {vals[row]:g} is out of "
                             f"range (|value| above {MAX_MAGNITUDE:g})")


def require_columns(frame: Any, columns: list[str], path: str | os.PathLike) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise InputError(f"{path}: column '{missing[0]}' is missing"
                         + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))


def artefact_kind(path: str | os.PathLike) -> str:
    """Return the ``schema`` tag of any scp artefact (YAML or Parquet)."""
    path = Path(path)
    if sniff(path) == "parquet":
        return str(read_parquet_meta(path).get("schema"))
    doc = load_yaml_file(path)
    if not isinstance(doc, dict) or "schema" not in doc:
        raise InputError(f"{path}: field 'schema' is missing")
    return str(doc["schema"])


# ---------------------------------------------------------------- outputs
#: the write policy of the running command: its input files (never written over) and
#: whether ``--force`` allows replacing an existing file of another kind
_POLICY: dict[str, Any] = {"inputs": {}, "force": False}


def reset_write_policy(inputs: Mapping[str, Any] | None = None, force: bool = False) -> None:
    """Set the files the running command reads (``{role: path}``: no write may replace one)
    and whether an existing output of another kind may be replaced (the CLI's ``--force``).
    """
    _POLICY["inputs"] = {k: v for k, v in (inputs or {}).items() if v is not None}
    _POLICY["force"] = bool(force)


def set_force(force: bool) -> None:
    _POLICY["force"] = bool(force)


def _same_file(a: Path, b: str | os.PathLike) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (or cannot be stat'ed): not the same file
        return False


def existing_kind(path: str | os.PathLike) -> str | None:
    """``scp.<kind>`` of an existing file if it is an scp artefact, else None (cheap: the
    Parquet footer, or the first lines of a YAML file)."""
    import re

    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return None
    if head.startswith(b"PAR1"):
        try:
            found = read_parquet_meta(path).get("schema")
        except InputError:
            return None
    else:
        m = re.search(rb"^schema:\s*['\"]?(scp\.[A-Za-z0-9_.-]+)/", head, re.MULTILINE)
        found = m.group(1).decode() + "/" if m else None
    return str(found).partition("/")[0] if found else None


def check_output_folder(path: str | os.PathLike) -> Path:
    """The folder ``path`` is to be written in, or InputError: it must exist and be a
    folder (not a regular file: ``afile/out.parquet``)."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise InputError(f"{path}: output folder {parent} does not exist")
    if not parent.is_dir():
        raise InputError(f"{path}: {parent} is a file, not a folder")
    return parent


def check_output(path: str | os.PathLike, kind: str | None,
                 inputs: Mapping[str, Any] | None = None, force: bool | None = None,
                 flag: str = "--force") -> None:
    """Refuse to write ``path`` when it is one of the command's inputs (the same file,
    compared by inode, so links and ``./`` spellings are caught), and, unless ``force``,
    when it exists as something other than a ``kind`` artefact (another kind of artefact,
    or a file scp did not write). ``kind`` None checks the inputs only."""
    path = Path(path)
    roles = dict(_POLICY["inputs"])
    roles.update({k: v for k, v in (inputs or {}).items() if v is not None})
    for role, other in roles.items():
        if _same_file(path, other):
            raise InputError(f"{path}: is also the {role} this command reads; write the "
                             "output to another path")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a file")
    force = _POLICY["force"] if force is None else force
    if kind is None or force or not path.exists():
        return
    found = existing_kind(path)
    if found != f"scp.{kind}":
        what = f"a {found} artefact" if found else "a file that is not an scp artefact"
        raise InputError(f"{path}: exists and is {what}, not scp.{kind}; add {flag} to "
                         "replace it")


# ---------------------------------------------------------------- arrays in YAML
def encode_array(a: np.ndarray) -> dict[str, Any]:
    """A float array as ``{shape, base64}`` (little-endian float64): how a model file
    stores large arrays (a GP's training inputs and factors)."""
    import base64

    import numpy as np

    a = np.ascontiguousarray(np.asarray(a, dtype="<f8"))
    return {"shape": list(a.shape), "base64": base64.b64encode(a.tobytes()).decode("ascii")}


def decode_array(doc: Any, path: str | os.PathLike, key: str,
                 shape: tuple[int | None, ...] | None = None) -> np.ndarray:
    """The array of :func:`encode_array`; errors name the file and the field."""
    import base64

    import numpy as np

    if not isinstance(doc, dict) or "base64" not in doc or "shape" not in doc:
        raise InputError(f"{path}: field '{key}' must be a mapping with 'shape' and 'base64'")
    sh = doc["shape"]
    if not isinstance(sh, list) or not all(isinstance(v, int) and not isinstance(v, bool)
                                           and v >= 0 for v in sh):
        raise InputError(f"{path}: field '{key}.shape' must be a list of sizes")
    try:
        raw = base64.b64decode(str(doc["base64"]), validate=True)
    except (ValueError, TypeError):
        raise InputError(f"{path}: field '{key}.base64' is not base64") from None
    if len(raw) != 8 * int(np.prod(sh, dtype=np.int64)):
        raise InputError(f"{path}: field '{key}' holds {len(raw) // 8} values for shape {sh}")
    a = np.frombuffer(raw, dtype="<f8").reshape(sh).astype(float)
    if shape is not None and (len(shape) != a.ndim or any(
            s is not None and s != v for s, v in zip(shape, a.shape, strict=False))):
        want = ["*" if s is None else s for s in shape]
        raise InputError(f"{path}: field '{key}' has shape {list(a.shape)}, expected {want}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{path}: field '{key}' has a value that is not finite")
    return a
