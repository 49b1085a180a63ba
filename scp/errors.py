"""Exceptions that map to the command line's exit statuses, and scp's warning categories.

0 success, 1 a run-time fault (rig, tracker), 2 bad usage or bad input,
3 an unreachable target under ``--strict``, 130 interrupted (Ctrl-C, SIGTERM). Every
message is one line that names the file, field or value at fault. The core names its own
arguments and fields, never a command-line flag: ``InputError(..., argument="duration")``
marks a message about a function argument, and the command layer, which knows which flag
sets it, says so (:func:`scp.commands.flags`).

Warnings (something the user should know, not a failure) are issued with
:func:`warnings.warn` in a subclass of :class:`ScpWarning`; the CLI collects them and
prints them as its notes (and the identification stage records them in the model).
"""

from __future__ import annotations


class ScpError(Exception):
    """Base class: a failure the CLI reports as one line, no traceback."""

    exit_code = 1


class InputError(ScpError, ValueError):
    """Bad usage or bad input (a file, a field, a value): exit status 2.

    ``argument``: the name (or names) of the function argument(s) the message is about, as
    the message spells them (``name`` or ``name=True``), so a command line can name its
    flag instead (:func:`scp.commands.flags`)."""

    exit_code = 2

    def __init__(self, message: str, *, argument: str | tuple[str, ...] | None = None) -> None:
        super().__init__(message)
        self.argument = argument


class RigFault(ScpError):
    """A run-time fault of the rig or tracker (timeout, refused command): exit status 1."""

    exit_code = 1


class SafetyError(RigFault):
    """A pressure command refused by the safety guard."""


class Unreachable(ScpError):
    """A target the model cannot reach (reported as a fault only under --strict)."""

    exit_code = 3


class Interrupted(ScpError):
    """Ctrl-C or SIGTERM stopped a run that leaves no partial artefact; the message says
    what was done and how to rerun (exit 130, the shell's code for SIGINT)."""

    exit_code = 130


class ScpWarning(UserWarning):
    """Base class of scp's warnings (issued with :func:`warnings.warn`)."""


class DataWarning(ScpWarning):
    """Something in the data limits what can be identified from it (left-out rows,
    poorly excited inputs, an ill-conditioned regression)."""


class FitWarning(ScpWarning):
    """A fit that converged poorly or chose a limit (e.g. transfer-function estimation)."""


class StorageError(ScpError):
    """An output could not be written (a full disk, a permission): exit status 1."""

    exit_code = 1
