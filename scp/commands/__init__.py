"""The sub-commands of ``scp`` (one module each, exposing ``command``; see scp/cli.py).

Each parses its options, loads, calls the core's stage function, renders and writes. The
core's errors name its own arguments (``InputError(..., argument="duration_s")``);
:func:`flags` re-words them to name the command's flag instead, and
:func:`collect_warnings` turns the core's warnings into the command's notes.
"""

from __future__ import annotations

import contextlib
import re
import warnings
from collections.abc import Iterator
from typing import Any

from scp.errors import InputError, ScpWarning


@contextlib.contextmanager
def flags(**names: str) -> Iterator[None]:
    """Inside, an InputError about a core argument in ``names`` (argument name -> how the
    command line spells it, e.g. ``duration_s="--duration"``) names the flag instead: the
    argument's first mention in the message (``name`` or ``name=True``, not part of a path)
    is replaced."""
    try:
        yield
    except InputError as exc:
        args = exc.argument if isinstance(exc.argument, tuple) else (exc.argument,)
        message = str(exc)
        for arg in args:
            if arg in names:
                message = re.sub(rf"(?<![\w/.-]){re.escape(arg)}(=True)?(?![\w/.-])",
                                 lambda _m, a=arg: names[a], message, count=1)
        if message != str(exc):
            exc.args = (message,)
        raise


@contextlib.contextmanager
def collect_warnings() -> Iterator[list[str]]:
    """Record scp's warnings (:class:`scp.errors.ScpWarning`) issued inside, once each, as
    the list of their messages the command prints as notes; other warnings pass through."""
    notes: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ScpWarning)
        try:
            yield notes
        finally:
            for w in caught:
                if issubclass(w.category, ScpWarning):
                    if str(w.message) not in notes:
                        notes.append(str(w.message))
                else:
                    warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)


# ---------------------------------------------------------------- shared option types
def output_path(*suffixes: str, what: str) -> Any:
    """A click path type for ``-o`` and other outputs that refuses a name whose extension
    is not one of ``suffixes`` before anything runs: ``sweep -o x.csv`` would otherwise
    write Parquet under a CSV name. ``what`` names the artefact in the message.

    In a command scp.cli guards (every command it lists), the check runs in the guard,
    after the never-over-an-input check (``-o rig.yaml`` is "the rig this command reads",
    not a wrong extension); elsewhere it runs when the value is converted."""
    import click

    class _Output(click.Path):
        name = "output"
        scp_suffixes = tuple(suffixes)
        scp_what = what

        def convert(self, value: Any, param: Any, ctx: Any) -> Any:
            value = super().convert(value, param, ctx)
            if ctx is None or not getattr(ctx.command, "_scp_guarded", False):
                message = extension_problem(self, value)
                if message:
                    self.fail(message, param, ctx)
            return value

    return _Output(dir_okay=False, path_type=str)


def extension_problem(param_type: Any, value: Any) -> str | None:
    """The message :func:`output_path` refuses ``value`` with, or None (also None when the
    type is not an output_path type)."""
    suffixes = getattr(param_type, "scp_suffixes", None)
    if not suffixes or str(value).lower().endswith(suffixes):
        return None
    return f"{value}: {param_type.scp_what} is written as {' or '.join(suffixes)}"


def rig_option(required: bool = True) -> Any:
    """``--rig``, spelt and documented the same in every command that talks to a rig."""
    import click

    return click.option("--rig", "rig", required=required, type=click.Path(dir_okay=False),
                        help="Rig config YAML (configs/rigs/sim.yaml: the simulator; "
                             "udp-*.yaml: a real rig over UDP).")


def epilog(*examples: str) -> str:
    """A ``--help`` epilog listing examples (kept verbatim by click: ``\\b``)."""
    return "\b\nExamples:\n" + "\n".join(f"  {e}" for e in examples)


@contextlib.contextmanager
def sigterm_as_interrupt():
    """SIGTERM raises KeyboardInterrupt while the block runs (so a killed run unwinds and
    removes its temporary output as Ctrl-C does); the previous handler after."""
    import signal

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
