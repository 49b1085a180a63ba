"""``scp describe FILE``: what an artefact is, where it came from, what it holds.

The core is :func:`scp.describe.describe`, and :func:`scp.describe.sections` what of it is
shown; this module renders that on stdout (rich, or ``--json``); errors go to stderr. With
``--check`` the exit status is 2 when a ``made_from`` input is ``changed`` or ``missing``, or
``made_from`` is ``malformed`` (not a mapping of role: {path, sha256}).
"""

from __future__ import annotations

from typing import Any

import click

from scp.errors import InputError

EPILOG = """\b
Examples:
  scp describe out/demo/model.yaml
  scp describe out/demo/dataset.parquet --json | jq .contents.coverage
  scp describe out/demo/validation.parquet --check   # exit 2 if an input changed
"""


def describe(path: str) -> dict[str, Any]:
    """Kept for callers of the old location: see :func:`scp.describe.describe`."""
    from scp.describe import describe as core

    return core(path)


#: how the description's styles look (scp.describe.Line)
STYLES = {"path": "bold", "ok": "green", "changed": "red", "missing": "yellow",
          "malformed": "red", "warning": "yellow"}


def _render(info: dict[str, Any]) -> None:
    """Print :func:`scp.describe.sections` of ``info`` with rich on stdout (the report is the
    command's result: ``scp describe X | grep`` finds it)."""
    from scp.console import report_console
    from scp.describe import Line, sections

    con = report_console()
    for section in sections(info):
        con.print(_markup(section) if isinstance(section, Line) else _rich_table(section))


def _markup(line: Any) -> str:
    """rich markup of a Line; its text (paths, names, values from the file) is escaped."""
    from rich.markup import escape

    return "".join(escape(text) if style is None
                   else f"[{STYLES[style]}]{escape(text)}[/{STYLES[style]}]"
                   for text, style in line.parts)


def _rich_table(table: Any) -> Any:
    from rich.markup import escape
    from rich.table import Table

    tab = Table(title=escape(table.title), title_justify="left")
    for col, right in zip(table.columns, table.right, strict=True):
        tab.add_column(escape(col), justify="right" if right else "left")
    for row in table.rows:
        tab.add_row(*map(escape, row))
    return tab


@click.command("describe", epilog=EPILOG)
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True,
              help="Print JSON on stdout instead of the report (nothing on stderr).")
@click.option("--check", is_flag=True,
              help="Exit 2 when an input it was made from has changed or is missing, or the "
                   "made_from field is malformed.")
def command(path: str, as_json: bool, check: bool) -> None:
    """Describe any scp artefact: schema, provenance (each input's hash checked), contents.

    The report goes to stdout (scp describe FILE | grep ...); errors to stderr."""
    from scp.describe import describe as core

    info = core(path)
    if as_json:
        from scp.console import emit_json

        emit_json(_json_safe(info))
    else:
        _render(info)
    bad = [s for s in info["provenance"] if s["status"] != "ok"]
    if check and bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        first = bad[0]
        if first["status"] == "malformed":
            raise InputError(f"{path}: {first['problem']}{more}")
        raise InputError(f"{path}: made_from {first['role']} ({first['path']}) is "
                         f"{first['status']}{more}")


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
