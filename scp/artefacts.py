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
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import yaml

from scp import __version__
from scp.errors import InputError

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
}

try:  # the C loader is several times faster; fall back to pure Python
    _Loader: Any = yaml.CSafeLoader
    _Dumper: Any = yaml.CSafeDumper
except AttributeError:  # pragma: no cover - depends on the PyYAML build
    _Loader = yaml.SafeLoader
    _Dumper = yaml.SafeDumper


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


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` only on success."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise InputError(f"{path}: output folder {parent} does not exist")
    if not parent.is_dir():
        raise InputError(f"{path}: {parent} is a file, not a folder")
    import tempfile

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    os.close(fd)
    tmp_path = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600; artefacts are ordinary files
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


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
    doc = header(kind, inputs)
    doc.update(body)
    text = dump_yaml_text(doc)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return doc


def load_yaml_file(path: str | os.PathLike) -> Any:
    """Parse a YAML file; any problem is one line naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from None
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise InputError(f"{path}: not valid YAML{where}: {problem}") from None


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
    doc = load_yaml_file(path)
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a mapping with 'schema: {schema_tag(kind)}'")
    check_schema(path, doc.get("schema"), kind)
    return doc


# ---------------------------------------------------------------- field helpers
def field(doc: Mapping[str, Any], key: str, path: str | os.PathLike, where: str = "") -> Any:
    """Return ``doc[key]`` or fail naming the file and field."""
    if not isinstance(doc, Mapping) or key not in doc:
        raise InputError(f"{path}: field '{where}{key}' is missing")
    return doc[key]


def as_float(value: Any, path: str | os.PathLike, name: str, *, finite: bool = True) -> float:
    if isinstance(value, bool):
        raise InputError(f"{path}: field '{name}' must be a number, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{path}: field '{name}' must be a number, got {value!r}") from None
    if finite and not math.isfinite(out):
        raise InputError(f"{path}: field '{name}' must be finite, got {value!r}")
    return out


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


def read_parquet_meta(path: str | os.PathLike) -> dict[str, Any]:
    import json

    import pyarrow.parquet as pq

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    try:
        schema = pq.read_schema(path)
    except Exception as exc:  # pyarrow raises several types for a bad file
        raise InputError(f"{path}: not a readable Parquet file ({type(exc).__name__})") from None
    raw = (schema.metadata or {}).get(b"scp")
    if raw is None:
        raise InputError(f"{path}: Parquet file has no scp metadata (field 'schema' missing)")
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        raise InputError(f"{path}: scp metadata is not valid JSON") from None


def read_parquet(path: str | os.PathLike, kind: str) -> tuple[Any, dict[str, Any]]:
    """Read a Parquet artefact of ``kind``: (DataFrame, header metadata)."""
    import pyarrow.parquet as pq

    meta = read_parquet_meta(path)
    check_schema(path, meta.get("schema"), kind)
    try:
        frame = pq.read_table(path).to_pandas()
    except Exception as exc:
        raise InputError(f"{path}: cannot read table ({type(exc).__name__}: {exc})") from None
    return frame, meta


def require_columns(frame: Any, columns: list[str], path: str | os.PathLike) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise InputError(f"{path}: column '{missing[0]}' is missing"
                         + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))


def artefact_kind(path: str | os.PathLike) -> str:
    """Return the ``schema`` tag of any scp artefact (YAML or Parquet)."""
    path = Path(path)
    if path.suffix.lower() == ".parquet":
        return str(read_parquet_meta(path).get("schema"))
    doc = load_yaml_file(path)
    if not isinstance(doc, dict) or "schema" not in doc:
        raise InputError(f"{path}: field 'schema' is missing")
    return str(doc["schema"])
