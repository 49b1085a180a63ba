"""A small stand-in rig for the UDP tests: first-order pose response on a virtual clock.

Used to test scp.rig.udp and scp.rig.serve independently of the simulator: the pose of
each sensor is ``base + gain @ p_filtered`` with a 0.2 s time constant, sampled at 100 Hz.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scp.rig.base import Samples
from scp.rig.config import RigConfig
from scp.rig.guard import GuardedRig

ACTUATORS = [f"p{i}" for i in range(1, 7)]
SENSORS = ["tip1", "tip2"]


class FakeRig:
    def __init__(self, rate_hz: float = 100.0, tau_s: float = 0.2, noise: float = 0.0,
                 seed: int = 0):
        self.actuators = list(ACTUATORS)
        self.sensors = list(SENSORS)
        self.identity = {"name": "fake", "kind": "fake"}
        self.rate_hz = rate_hz
        self.tau_s = tau_s
        self.noise = noise
        self._rng = np.random.default_rng(seed)
        self._k = 0                       # samples produced: t = k / rate
        self.setpoint = np.zeros(6)
        self.state = np.zeros(6)          # filtered pressures
        self.gain = np.zeros((2, 6, 6))
        self.gain[0, :3, :] = np.array([[0.05, -0.02, -0.03, 0, 0, 0],
                                        [0.0, 0.04, -0.04, 0, 0, 0],
                                        [-0.01, -0.01, -0.01, 0, 0, 0]])
        self.gain[1, :3, :] = np.array([[0.08, -0.04, -0.04, 0.06, -0.03, -0.03],
                                        [0.0, 0.07, -0.07, 0.0, 0.05, -0.05],
                                        [-0.02, -0.02, -0.02, -0.02, -0.02, -0.02]])
        self.gain[1, 3:, :3] = 0.01
        self.base = np.array([[0, 0, 200.0, 0, 0, 0], [0, 0, 400.0, 0, 0, 0]])
        self.commands: list[np.ndarray] = []

    def now(self) -> float:
        return self._k / self.rate_hz

    def command(self, p: np.ndarray) -> None:
        self.setpoint = np.array(p, dtype=float)
        self.commands.append(self.setpoint.copy())

    def vent(self) -> None:
        self.command(np.zeros(6))

    def true_pose(self, p: np.ndarray) -> np.ndarray:
        return self.base + np.einsum("sij,j->si", self.gain, p)

    def read(self, duration_s: float) -> Samples:
        end = int(np.floor((self.now() + duration_s) * self.rate_hz + 1e-9))
        ts, poses = [], []
        a = np.exp(-1.0 / (self.rate_hz * self.tau_s))
        while self._k < end:
            self._k += 1
            self.state = a * self.state + (1 - a) * self.setpoint
            pose = self.true_pose(self.state)
            if self.noise:
                pose = pose + self._rng.normal(0, self.noise, pose.shape)
            ts.append(self.now())
            poses.append(pose)
        if not ts:
            return Samples.empty(2)
        return Samples(np.array(ts), np.array(poses))

    def close(self) -> None:
        pass


def guarded_fake(**kw) -> GuardedRig:
    return GuardedRig(FakeRig(**kw), np.zeros(6), np.full(6, 500.0), np.full(6, 600.0))


def udp_config(section: dict | None = None, path: str = "udp-test.yaml") -> RigConfig:
    """A udp RigConfig for tests (no file needed)."""
    return RigConfig(path=Path(path), name="udp-test", kind="udp", actuators=list(ACTUATORS),
                     p_min=np.zeros(6), p_max=np.full(6, 500.0),
                     hardware_max=np.full(6, 600.0), sensors=list(SENSORS),
                     section=dict(section or {}))
