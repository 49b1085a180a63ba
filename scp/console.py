"""Output for people (rich, on stderr) and for scripts (JSON, on stdout).

rich is imported on first use. Progress bars are turned off when stderr is not a
terminal, so logs and CI output stay clean.
"""

from __future__ import annotations

import json
import sys
from typing import Any

_console = None


def console() -> Any:
    """The rich Console writing to stderr.

    When stderr is not a terminal (a pipe, a log file, make's output) nothing is
    word-wrapped: a line is one line whatever its length (``soft_wrap``), and tables are
    laid out for a wide page instead of 80 columns, so a logged ``--resume`` command or
    a summary can be copied and grepped whole."""
    global _console
    if _console is None:
        from rich.console import Console

        con = Console(stderr=True, highlight=False)
        if not con.is_terminal:
            con = Console(stderr=True, highlight=False, soft_wrap=True, width=200)
        _console = con
    return _console


def info(message: str) -> None:
    console().print(message)


def warn(message: str) -> None:
    console().print(f"[yellow]warning:[/yellow] {message}")


def emit_json(obj: Any) -> None:
    """Write one JSON document to stdout."""
    sys.stdout.write(json.dumps(obj, indent=None, allow_nan=False) + "\n")
    sys.stdout.flush()


def progress(enabled: bool | None = None, transient: bool = False) -> Any:
    """A rich Progress with bar, counts and ETA; disabled when stderr is not a terminal."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    con = console()
    if enabled is None:
        enabled = con.is_terminal
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[status]}"), TimeRemainingColumn(),
                    console=con, disable=not enabled, transient=transient)
