"""``scp describe FILE``: what an artefact is, where it came from, what it holds."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from scp.errors import InputError


def describe(path: str) -> dict[str, Any]:
    """Header, provenance and a short content summary of any scp artefact."""
    from scp.artefacts import load_yaml_file, read_parquet_meta

    p = Path(path)
    if not p.exists():
        raise InputError(f"{path}: no such file")
    if p.suffix.lower() == ".parquet":
        import pyarrow.parquet as pq

        meta = read_parquet_meta(p)
        pf = pq.ParquetFile(p)
        info = {k: meta.get(k) for k in ("schema", "scp_version", "created", "made_from")}
        info["rows"] = pf.metadata.num_rows
        info["columns"] = pf.schema_arrow.names
        extra = {k: v for k, v in meta.items() if k not in info}
        if extra:
            info["metadata"] = extra
        return info
    doc = load_yaml_file(p)
    if not isinstance(doc, dict) or "schema" not in doc:
        raise InputError(f"{path}: field 'schema' is missing (not an scp artefact)")
    info = {k: doc.get(k) for k in ("schema", "scp_version", "created", "made_from")}
    info["fields"] = [k for k in doc if k not in info]
    return info


@click.command("describe")
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print JSON on stdout.")
def command(path: str, as_json: bool) -> None:
    """Describe any scp artefact: schema, provenance (input hashes), contents."""
    info = describe(path)
    if as_json:
        from scp.console import emit_json

        emit_json(_json_safe(info))
        return
    from scp.console import console

    con = console()
    con.print(f"[bold]{path}[/bold]: {info.get('schema')} (scp {info.get('scp_version')}, "
              f"created {info.get('created')})")
    made_from = info.get("made_from") or {}
    for role, src in (made_from.items() if isinstance(made_from, dict) else []):
        src = src if isinstance(src, dict) else {"path": src}
        con.print(f"  made from {role}: {src.get('path')} (sha256 {str(src.get('sha256'))[:12]}…)")
    if "rows" in info:
        con.print(f"  {info['rows']} rows; columns: {', '.join(info['columns'])}")
    else:
        con.print(f"  fields: {', '.join(info['fields'])}")


def _json_safe(obj: Any) -> Any:
    """Metadata as strict JSON: a non-finite number (JSON metadata may hold one) as text."""
    import math

    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj
