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
