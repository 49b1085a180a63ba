"""The safety guard: the only path from scp to a rig.

Every pressure command is checked: it must have one finite value per actuator, each
within the configured limits, and the configured limits are never above the hardware
maximum. A refused command raises :class:`~scp.errors.SafetyError` and vents the rig.
The guard is a context manager: on leaving it, normally or by any exception (including
KeyboardInterrupt and SIGTERM, which it turns into an exception), the rig is vented.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any

import numpy as np

from scp.errors import InputError, RigFault, SafetyError
from scp.rig.base import GroundTruth, Rig, Samples, ground_truth


def _short(value: Any, limit: int = 60) -> str:
    try:
        text = " ".join(repr(value).split())
    except Exception:  # a hostile __repr__
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _as_pressures(value: Any, n: int) -> np.ndarray:
    """A fresh plain float64 vector of ``n`` values from a list/tuple of real numbers or a
    plain 1-D integer/float ndarray, or SafetyError.

    ndarray subclasses (a masked array, whose masked entries a comparison skips while the
    backend still reads their data; ``np.matrix``; anything with its own ufuncs) and object
    arrays are refused, not converted: what is checked is exactly what the rig is sent."""
    if isinstance(value, np.ndarray):
        if type(value) is not np.ndarray:
            raise SafetyError(f"refused pressure command: a {type(value).__name__} is not a "
                              f"plain array of {n} numbers")
        if value.ndim != 1:
            raise SafetyError(f"refused pressure command of shape {value.shape}: "
                              f"need {n} values")
        if value.dtype.kind not in "iuf":
            raise SafetyError(f"refused pressure command {_short(value)}: "
                              f"not a number array (dtype {value.dtype})")
        arr = np.array(value, dtype=np.float64, subok=False)
    elif isinstance(value, (list, tuple)):
        items = list(value)
        if len(items) != n:
            raise SafetyError(f"refused pressure command of {len(items)} values: need {n}")
        arr = np.empty(n, dtype=np.float64)
        for i, v in enumerate(items):
            if not _is_real(v):
                raise SafetyError(f"refused pressure command: value {i + 1} is "
                                  f"{_short(v)}, not a number")
            try:
                arr[i] = float(v)
            except (OverflowError, ValueError, TypeError):
                raise SafetyError(f"refused pressure command: value {i + 1} "
                                  f"({_short(v)}) is too large for a pressure") from None
    else:
        raise SafetyError(f"refused pressure command {_short(value)}: "
                          f"need a list of {n} numbers")
    if arr.shape != (n,):
        raise SafetyError(f"refused pressure command of shape {arr.shape}: need {n} values")
    return arr


def _is_real(v: Any) -> bool:
    """A Python int (not bool) or float, or a numpy integer or float scalar; not a subclass
    of int or float with its own conversions (bool, an IntEnum, a float that is not one)."""
    return type(v) in (int, float) or isinstance(v, (np.integer, np.floating))


class Terminated(RigFault):
    """The process received SIGTERM while the rig was open."""


class GuardedRig:
    """Wraps a rig; checks every command against limits; vents on any exit."""

    def __init__(self, rig: Rig, p_min: np.ndarray, p_max: np.ndarray, hardware_max: np.ndarray,
                 config: Any = None):
        p_min = np.asarray(p_min, dtype=float)
        p_max = np.asarray(p_max, dtype=float)
        hw = np.broadcast_to(np.asarray(hardware_max, dtype=float), p_max.shape)
        n = len(rig.actuators)
        if p_min.shape != (n,) or p_max.shape != (n,):
            raise InputError(f"rig: limits must have one value per actuator ({n})")
        if not (np.all(np.isfinite(p_min)) and np.all(np.isfinite(p_max))
                and np.all(np.isfinite(hw))):
            raise InputError("rig: pressure limits must be finite")
        if np.any(p_min < 0):
            raise InputError("rig: a minimum pressure is negative")
        if np.any(p_min > p_max):
            raise InputError("rig: a minimum pressure is above its maximum")
        if np.any(p_max > hw):
            i = int(np.argmax(p_max > hw))
            raise InputError(
                f"rig: limit max {p_max[i]:g} kPa for {rig.actuators[i]} is above the hardware "
                f"maximum {hw[i]:g} kPa"
            )
        self._rig = rig
        self.config = config  # the RigConfig it was opened from (scp.rig.config.open_rig)
        self.p_min = p_min
        self.p_max = p_max
        self.hardware_max = np.array(hw)
        self.last_command = np.zeros(n)
        self.commands_sent = 0
        self._old_sigterm: Any = None

    # ---------------------------------------------------------------- pass-through
    @property
    def actuators(self) -> list[str]:
        return self._rig.actuators

    @property
    def sensors(self) -> list[str]:
        return self._rig.sensors

    @property
    def identity(self) -> dict[str, Any]:
        return self._rig.identity

    @property
    def ground_truth(self) -> GroundTruth | None:
        """The wrapped rig's ground truth (read-only; None on hardware)."""
        return ground_truth(self._rig)

    @property
    def inner(self) -> Rig:
        """The wrapped rig, for read-only inspection (e.g. the simulator's ground truth)."""
        return self._rig

    def now(self) -> float:
        return self._rig.now()

    def read(self, duration_s: float) -> Samples:
        return self._rig.read(duration_s)

    # ---------------------------------------------------------------- guarded
    def check(self, pressures_kpa: Any) -> np.ndarray:
        """Return the command as a float array, or raise SafetyError. Sends nothing.

        A command is a list or tuple of exactly one real number per actuator (Python ``int``,
        not ``bool``, or ``float``, or a numpy integer or float scalar), or a plain 1-D
        integer or float ndarray of that length. Anything else (booleans, strings, nested
        lists, complex numbers, ints too large for a float, object arrays, masked arrays and
        other ndarray subclasses) is refused, never converted.
        """
        n = len(self.actuators)
        p = _as_pressures(pressures_kpa, n)
        bad = ~np.isfinite(p)
        if bad.any():
            i = int(np.argmax(bad))
            raise SafetyError(f"refused pressure command: {self.actuators[i]} = {p[i]} "
                              "is not finite")
        low = p < self.p_min
        high = p > self.p_max
        if low.any() or high.any():
            i = int(np.argmax(low | high))
            raise SafetyError(
                f"refused pressure command: {self.actuators[i]} = {p[i]:g} kPa is outside "
                f"[{self.p_min[i]:g}, {self.p_max[i]:g}] kPa"
            )
        return p

    def command(self, pressures_kpa: Any) -> None:
        """Check and send one command. Any exception on the way (a refused command, a rig
        fault, an interrupt) vents the rig before it propagates."""
        try:
            p = self.check(pressures_kpa)
            self._rig.command(p)
        except BaseException:
            with contextlib.suppress(Exception):
                self.vent()
            raise
        self.last_command = p.copy()
        self.commands_sent += 1

    def vent(self) -> None:
        self._rig.vent()
        self.last_command = np.zeros(len(self.actuators))

    # ---------------------------------------------------------------- lifetime
    def _on_sigterm(self, signum: int, frame: Any) -> None:
        raise Terminated("terminated by SIGTERM; the rig was vented")

    def __enter__(self) -> GuardedRig:
        if threading.current_thread() is threading.main_thread():
            self._old_sigterm = signal.signal(signal.SIGTERM, self._on_sigterm)
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            with contextlib.suppress(Exception):
                self.vent()
        finally:
            with contextlib.suppress(Exception):
                self._rig.close()
            if self._old_sigterm is not None:
                signal.signal(signal.SIGTERM, self._old_sigterm)
                self._old_sigterm = None
