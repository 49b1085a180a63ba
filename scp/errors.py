"""Exceptions that map to the command line's exit statuses.

0 success, 1 a run-time fault (rig, tracker), 2 bad usage or bad input,
3 an unreachable target under ``--strict``. Every message is one line that names
the file, field or value at fault.
"""


class ScpError(Exception):
    """Base class: a failure the CLI reports as one line, no traceback."""

    exit_code = 1


class InputError(ScpError):
    """Bad usage or bad input (a file, a field, a value): exit status 2."""

    exit_code = 2


class RigFault(ScpError):
    """A run-time fault of the rig or tracker (timeout, refused command): exit status 1."""

    exit_code = 1


class SafetyError(RigFault):
    """A pressure command refused by the safety guard."""


class Unreachable(ScpError):
    """A target the model cannot reach (reported as a fault only under --strict)."""

    exit_code = 3


class StorageError(ScpError):
    """An output could not be written (a full disk, a permission): exit status 1."""

    exit_code = 1
