"""Output for people (rich, on stderr) and for scripts (JSON, on stdout).

A command's result goes to stdout: JSON, or, when the report IS the result (``scp
describe``, ``scp solve`` without ``-o``, ``scp sweep --dry-run``), the report itself
(:func:`report_console`), so ``scp describe X | grep`` works. Everything about the run
(progress, "wrote X", warnings, errors) goes to stderr (:func:`console`).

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


def report_console() -> Any:
    """A rich Console writing to stdout, for a report that is the command's result.

    Made afresh on each call (it follows ``sys.stdout`` as it is now); when stdout is not a
    terminal nothing is word-wrapped, as :func:`console` does for stderr."""
    from rich.console import Console

    con = Console(file=sys.stdout, highlight=False)
    if not con.is_terminal:
        con = Console(file=sys.stdout, highlight=False, soft_wrap=True, width=200)
    return con


def info(message: str) -> None:
    console().print(message)


def warn(message: str) -> None:
    """A warning; never word-wrapped (a command in it must stay pasteable), whatever the
    width rich assumes when stderr is not a terminal."""
    console().print(f"[yellow]warning:[/yellow] {message}", soft_wrap=True)


def emit_json(obj: Any) -> None:
    """Write one JSON document to stdout."""
    sys.stdout.write(json.dumps(obj, indent=None, allow_nan=False) + "\n")
    sys.stdout.flush()


#: seconds between the plain progress lines written when stderr is not a terminal
PLAIN_INTERVAL_S = 10.0


def progress(enabled: bool | None = None, transient: bool = False) -> Any:
    """A progress display with the rich Progress interface (``add_task``, ``update``,
    ``advance``, a context manager).

    ``enabled=None`` (the default): a rich bar with counts and ETA when stderr is a
    terminal, otherwise :class:`PlainProgress`, one plain line every ``PLAIN_INTERVAL_S``
    (so a log shows that a long command is alive and when it will end). ``True``: the rich
    bar. ``False``: nothing at all (``--json``, benchmarks)."""
    con = console()
    if enabled is None:
        if not con.is_terminal:
            return PlainProgress(con)
        enabled = True
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[status]}"), TimeRemainingColumn(),
                    console=con, disable=not enabled, transient=transient)


def _clock(seconds: float) -> str:
    s = int(round(max(seconds, 0.0)))
    if s >= 3600:
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
    return f"{s // 60}:{s % 60:02d}"


def _count(v: float) -> str:
    """A count as written: 3276800, not 3.2768e+06 (a fraction as %g)."""
    return str(int(v)) if float(v).is_integer() else f"{v:g}"


class PlainProgress:
    """The rich Progress interface as plain lines on stderr, at most one every
    ``interval`` seconds per task: ``sweep demo: 120/729 (16 %), 0:31 elapsed, ETA 2:38;
    status``. A heartbeat thread prints too when no update comes for ``interval`` (one
    long step, e.g. a transfer-function fit, still shows it is alive). Once a task has
    printed, its final state is printed on exit."""

    def __init__(self, con: Any = None, interval: float | None = None,
                 clock: Any = None) -> None:
        import time

        self.console = con if con is not None else console()
        self.interval = PLAIN_INTERVAL_S if interval is None else float(interval)
        self._now = clock or time.monotonic
        self._tasks: dict[int, dict[str, Any]] = {}
        self._stop: Any = None

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.interval):
            for tid, t in list(self._tasks.items()):
                if self._now() - t["last"] >= self.interval:
                    self._line(tid)

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def start(self) -> None:
        """(rich's interface; nothing to start)"""

    def stop(self) -> None:
        """Print the final state of every task that has printed a line."""
        if self._stop is not None:
            self._stop.set()
        for tid, t in self._tasks.items():
            if t["printed"] and t["last_line"] != t["done"]:
                self._line(tid, final=True)

    def add_task(self, description: str, total: float | None = None, completed: float = 0,
                 **fields: Any) -> int:
        tid = len(self._tasks)
        now = self._now()
        if self._stop is None and self.interval > 0:
            import threading

            self._stop = threading.Event()
            threading.Thread(target=self._heartbeat, daemon=True).start()
        self._tasks[tid] = {"description": description, "total": total, "done": completed,
                            "start_done": completed, "start": now, "last": now,
                            "printed": False, "last_line": None, "fields": dict(fields)}
        return tid

    def update(self, task_id: int, *, advance: float | None = None,
               completed: float | None = None, total: float | None = None,
               description: str | None = None, **fields: Any) -> None:
        t = self._tasks[task_id]
        if total is not None:
            t["total"] = total
        if completed is not None:
            t["done"] = completed
        if advance:
            t["done"] += advance
        if description is not None:
            t["description"] = description
        t["fields"].update(fields)
        if self._now() - t["last"] >= self.interval:
            self._line(task_id)

    def advance(self, task_id: int, advance: float = 1) -> None:
        self.update(task_id, advance=advance)

    def _line(self, task_id: int, final: bool = False) -> None:
        t = self._tasks[task_id]
        now = self._now()
        t["last"], t["printed"], t["last_line"] = now, True, t["done"]
        elapsed = now - t["start"]
        done, total = t["done"], t["total"]
        parts = [f"{t['description']}: {_count(done)}" + (f"/{_count(total)}" if total else "")]
        if total:
            parts[0] += f" ({100.0 * done / total:.0f} %)"
        parts.append(f"{_clock(elapsed)} elapsed")
        rate_done = done - t["start_done"]
        if total and not final and rate_done > 0:
            parts.append(f"ETA {_clock(elapsed / rate_done * (total - done))}")
        line = ", ".join(parts)
        status = str(t["fields"].get("status") or "")
        self.console.print(line + (f"; {status}" if status else ""), markup=False,
                           highlight=False)


@contextlib.contextmanager
def progress_callback(description: str, enabled: bool | None = None,
                      transient: bool = True) -> Iterator[Callable[[int, int, str], None]]:
    """A ``progress(done, total, what)`` callback for the core's stage functions, drawn as a
    rich progress bar (started on the first call, so nothing shows when it is never called;
    a plain line every ``PLAIN_INTERVAL_S`` when stderr is not a terminal; see progress)."""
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
