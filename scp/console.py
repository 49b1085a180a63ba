"""Output for people (rich, on stderr) and for scripts (JSON, on stdout).

rich is imported on first use. Progress bars are turned off when stderr is not a
terminal, so logs and CI output stay clean.
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Callable, Iterator
from typing import Any

_console = None


def console() -> Any:
    """The rich Console writing to stderr."""
    global _console
    if _console is None:
        from rich.console import Console

        _console = Console(stderr=True, highlight=False)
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


@contextlib.contextmanager
def progress_callback(description: str, enabled: bool | None = None,
                      transient: bool = True) -> Iterator[Callable[[int, int, str], None]]:
    """A ``progress(done, total, what)`` callback for the core's stage functions, drawn as a
    rich progress bar (started on the first call, so nothing shows when it is never called;
    disabled when stderr is not a terminal)."""
    bar = None
    task = None

    def report(done: int, total: int, what: str = "") -> None:
        nonlocal bar, task
        if bar is None:
            bar = progress(enabled, transient)
            bar.start()
            task = bar.add_task(description, total=total, status="")
        bar.update(task, total=total, completed=done, **({"status": what} if what else {}))

    try:
        yield report
    finally:
        if bar is not None:
            bar.stop()
