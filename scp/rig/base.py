"""The rig interface and the pose sample type.

A rig commands N pressures, streams timestamped 6-DoF poses from each tracker sensor,
vents, and keeps a clock (virtual for the simulator, real for hardware). A simulator also
offers its noise-free ground truth (``Rig.ground_truth``, :class:`GroundTruth`), which
validation and ``scp reach`` record beside the measurements. Commands never
talk to a rig directly: they get a :class:`scp.rig.guard.GuardedRig` from
:func:`scp.rig.config.open_rig`, which checks every pressure command.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

#: The six pose components, in this order, with units in the column names scp writes.
POSE_FIELDS = ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")


@dataclass(frozen=True)
class Samples:
    """A block of tracker samples.

    t: (k,) sample times in seconds on the rig clock.
    pose: (k, n_sensors, 6) x, y, z (mm), roll, pitch, yaw (deg), absolute (not zeroed).
    """

    t: np.ndarray
    pose: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @staticmethod
    def empty(n_sensors: int) -> Samples:
        return Samples(np.zeros(0), np.zeros((0, n_sensors, 6)))

    @staticmethod
    def concat(blocks: list[Samples], n_sensors: int) -> Samples:
        if not blocks:
            return Samples.empty(n_sensors)
        return Samples(np.concatenate([b.t for b in blocks]),
                       np.concatenate([b.pose for b in blocks], axis=0))


class Rig(Protocol):
    """What every rig kind implements. Only the guard calls ``command`` and ``vent``."""

    #: actuator names, e.g. ["p1", ..., "p6"]
    actuators: list[str]
    #: tracker sensor names, e.g. ["tip1", "tip2"]; the last one is the manipulator tip
    sensors: list[str]
    #: identity recorded in artefacts: {"kind", "name", "serial"...}; a calibration is
    #: only valid for a rig with the same identity
    identity: dict[str, Any]

    def now(self) -> float:
        """Current time on the rig clock, seconds."""
        ...

    def command(self, pressures_kpa: np.ndarray) -> None:
        """Set the regulator set-points (kPa). Called only by the guard."""
        ...

    def vent(self) -> None:
        """Command all regulators to zero pressure. Must be safe to call at any time."""
        ...

    def read(self, duration_s: float) -> Samples:
        """Collect the samples of the next ``duration_s`` seconds (the simulator advances
        its virtual clock; a real rig waits). Raises RigFault if the tracker is silent."""
        ...

    def close(self) -> None:
        ...

    #: optional capability: the noise-free truth a simulator knows (:class:`GroundTruth`);
    #: None, or absent, on hardware. Read it with :func:`ground_truth`, never by type.
    ground_truth: GroundTruth | None


class GroundTruth(Protocol):
    """What a rig that knows its own noise-free state offers (the simulator does)."""

    def equilibrium(self, pressures_kpa: Any) -> np.ndarray:
        """Noise-free quasi-static pose on the loading branch, absolute like the tracker's
        readings: (n_sensors, 6) for one pressure vector, (N, n_sensors, 6) for N."""
        ...

    def true_pose(self) -> np.ndarray:
        """Noise-free pose (n_sensors, 6) now."""
        ...


def ground_truth(rig: Any) -> GroundTruth | None:
    """The rig's ground truth, or None when it has none (hardware, or a rig kind that does
    not declare it)."""
    return getattr(rig, "ground_truth", None)
