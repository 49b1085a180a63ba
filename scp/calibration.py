"""The calibration artefact (``scp.calibration/1``): the zero reference of a vented rig.

Paper section 2.2: with the manipulator unloaded and vented, the pose is recorded for 5 s
and each of the six values averaged; every later pose is a displacement from that
reference. :func:`calibrate_rig` records it (and refuses implausible noise or drift, or a
silent tracker); :class:`Calibration` reads it back, checks that a rig is the one it was
made on, and zeroes poses. Layout (docs/ARCHITECTURE.md)::

    schema: scp.calibration/1
    scp_version, created, made_from: {rig: {path, sha256}}
    rig: {name, kind, actuators: [...], sensors: [...]}
    duration_s: 5.0
    rate_hz: 100.0
    sensors:
      tip1: {mean: [6 floats], std: [6 floats], drift_per_s: [6 floats], samples: 500}
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scp.artefacts import as_float, read_yaml, write_yaml
from scp.artefacts import field as field_
from scp.errors import InputError, RigFault
from scp.rig.base import POSE_FIELDS, Samples

#: defaults for refusing a calibration. The Viper's position error is < 0.8 mm RMS, its
#: angular resolution < 0.1 deg (paper 2.1); a vented arm at rest should not drift
#: measurably within seconds.
MAX_STD_MM = 1.0
MAX_STD_DEG = 0.5
MAX_DRIFT_MM_PER_S = 0.05
MAX_DRIFT_DEG_PER_S = 0.05
#: below this std (mm or deg) in all six values the reading is taken as frozen
FROZEN_STD = 1e-6


def wrap_deg(a: Any) -> np.ndarray:
    """Wrap angles (deg) to [-180, 180)."""
    return (np.asarray(a, dtype=float) + 180.0) % 360.0 - 180.0


@dataclass
class Calibration:
    """A zero reference: per sensor the mean (and std, drift) of the six pose values."""

    rig: dict[str, Any]
    sensors: list[str]
    mean: np.ndarray  # (n_sensors, 6)
    std: np.ndarray  # (n_sensors, 6)
    drift_per_s: np.ndarray  # (n_sensors, 6)
    samples: np.ndarray  # (n_sensors,) int
    duration_s: float
    rate_hz: float
    path: Path | None = None
    doc: dict[str, Any] = field(default_factory=dict)
    #: role -> path of the artefacts it was made from (the rig config), for :meth:`save`
    made_from: dict[str, Any] = field(default_factory=dict)

    # ------------------------------------------------------------ reading
    @classmethod
    def load(cls, path: str | os.PathLike) -> Calibration:
        path = Path(path)
        doc = read_yaml(path, "calibration")
        rig = field_(doc, "rig", path)
        if not isinstance(rig, dict) or not isinstance(rig.get("name"), str):
            raise InputError(f"{path}: field 'rig' must be a mapping with the rig's 'name'")
        sensors_doc = field_(doc, "sensors", path)
        if not isinstance(sensors_doc, dict) or not sensors_doc:
            raise InputError(f"{path}: field 'sensors' must map each sensor to its reference")
        names, mean, std, drift, count = [], [], [], [], []
        for name, entry in sensors_doc.items():
            where = f"sensors.{name}"
            if not isinstance(entry, dict):
                raise InputError(f"{path}: field '{where}' must be a mapping")
            vecs = []
            for key in ("mean", "std", "drift_per_s"):
                value = entry.get(key)
                if key == "drift_per_s" and value is None:
                    value = [0.0] * 6
                if not isinstance(value, list) or len(value) != 6:
                    raise InputError(f"{path}: field '{where}.{key}' must be a list of 6 numbers")
                vecs.append([as_float(v, path, f"{where}.{key}[{i}]",
                                      lo=0.0 if key == "std" else None)
                             for i, v in enumerate(value)])
            n = entry.get("samples")
            if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n < 10 ** 12:
                raise InputError(f"{path}: field '{where}.samples' must be a positive integer")
            names.append(str(name))
            mean.append(vecs[0])
            std.append(vecs[1])
            drift.append(vecs[2])
            count.append(n)
        duration = as_float(doc.get("duration_s", math.nan), path, "duration_s", lo=0.0)
        rate = as_float(doc.get("rate_hz", math.nan), path, "rate_hz", lo=0.0)
        if rate <= 0:
            raise InputError(f"{path}: field 'rate_hz' must be positive, got {rate:g}")
        return cls(rig=dict(rig), sensors=names, mean=np.array(mean), std=np.array(std),
                   drift_per_s=np.array(drift), samples=np.array(count), duration_s=duration,
                   rate_hz=rate, path=path, doc=doc)

    @classmethod
    def from_body(cls, body: dict[str, Any], path: str | os.PathLike | None = None
                  ) -> Calibration:
        """A Calibration from the dict :func:`calibrate_rig` returns (not yet written)."""
        names = list(body["sensors"])
        entries = [body["sensors"][n] for n in names]
        return cls(rig=dict(body["rig"]), sensors=names,
                   mean=np.array([e["mean"] for e in entries], float),
                   std=np.array([e["std"] for e in entries], float),
                   drift_per_s=np.array([e["drift_per_s"] for e in entries], float),
                   samples=np.array([e["samples"] for e in entries], int),
                   duration_s=float(body["duration_s"]), rate_hz=float(body["rate_hz"]),
                   path=Path(path) if path is not None else None, doc=dict(body))

    def body(self) -> dict[str, Any]:
        """The artefact's body (what :func:`calibrate_rig` returns; no header)."""
        return {"rig": dict(self.rig), "duration_s": float(self.duration_s),
                "rate_hz": float(self.rate_hz),
                "sensors": {n: {"mean": [float(v) for v in self.mean[s]],
                                "std": [float(v) for v in self.std[s]],
                                "drift_per_s": [float(v) for v in self.drift_per_s[s]],
                                "samples": int(self.samples[s])}
                            for s, n in enumerate(self.sensors)}}

    def save(self, path: str | os.PathLike) -> dict[str, Any]:
        """Write the ``scp.calibration/1`` artefact atomically; returns the document."""
        doc = write_yaml(path, "calibration", self.body(), inputs=self.made_from or None)
        self.path = Path(path)
        return doc

    # ------------------------------------------------------------ use
    def check_rig(self, rig_or_config: Any) -> None:
        """Raise InputError naming this file if the rig (or rig config) is not the one the
        calibration was recorded on (its identity: name, kind, actuators, sensors)."""
        identity = getattr(rig_or_config, "identity", rig_or_config)
        if not isinstance(identity, dict):
            raise TypeError("check_rig needs a rig, a RigConfig or an identity mapping")
        where = self.path if self.path is not None else "calibration"
        for key in ("name", "kind", "actuators", "sensors"):  # not annotations (segments)
            mine, theirs = self.rig.get(key), identity.get(key)
            if mine != theirs:
                raise InputError(
                    f"{where}: field 'rig.{key}' is {mine!r} but the rig has {theirs!r}; "
                    "this calibration was recorded on another rig (run scp calibrate)")

    def sensor_index(self, sensor: str) -> int:
        try:
            return self.sensors.index(sensor)
        except ValueError:
            where = self.path if self.path is not None else "calibration"
            raise InputError(f"{where}: has no sensor {sensor!r} "
                             f"(has {', '.join(self.sensors)})") from None

    def zero(self, pose: Any, sensor: str | None = None) -> np.ndarray:
        """Displacements from the reference (paper 2.2).

        ``pose`` is (..., n_sensors, 6) absolute, sensors in the calibration's order; or,
        with ``sensor`` given, (..., 6) for that one sensor. Positions are subtracted,
        angle differences are wrapped to [-180, 180).
        """
        pose = np.asarray(pose, dtype=float)
        if sensor is not None:
            ref = self.mean[self.sensor_index(sensor)]
        else:
            ref = self.mean
            if pose.shape[-2:] != ref.shape:
                raise InputError(f"pose of shape {pose.shape} does not match the calibration's "
                                 f"{len(self.sensors)} sensors x 6 values")
        if pose.shape[-1] != 6:
            raise InputError(f"pose of shape {pose.shape}: need 6 values per sensor")
        out = pose - ref
        out[..., 3:] = wrap_deg(out[..., 3:])
        return out


# ---------------------------------------------------------------- recording
def summarise_samples(samples: Samples) -> dict[str, np.ndarray]:
    """Mean, std, linear drift (per s, least squares) and count per sensor and value.

    Angles are unwrapped around the first valid sample so a reference near +-180 deg
    averages correctly. Rows with any non-finite value are left out (per sensor).
    """
    t = np.asarray(samples.t, float)
    pose = np.asarray(samples.pose, float)
    ns = pose.shape[1]
    mean = np.full((ns, 6), np.nan)
    std = np.full((ns, 6), np.nan)
    drift = np.full((ns, 6), np.nan)
    slope_se = np.full((ns, 6), np.nan)
    count = np.zeros(ns, int)
    for s in range(ns):
        ok = np.all(np.isfinite(pose[:, s]), axis=1) & np.isfinite(t)
        n = int(ok.sum())
        count[s] = n
        if n == 0:
            continue
        v = pose[ok, s].copy()
        v[:, 3:] = v[0, 3:] + wrap_deg(v[:, 3:] - v[0, 3:])
        m = v.mean(axis=0)
        mean[s] = m
        mean[s, 3:] = wrap_deg(m[3:])
        std[s] = v.std(axis=0, ddof=1) if n > 1 else 0.0
        tt = t[ok] - t[ok].mean()
        sxx = float((tt * tt).sum())
        if n > 2 and sxx > 0:
            b = (tt[:, None] * (v - m)).sum(axis=0) / sxx
            resid = v - m - tt[:, None] * b
            s2 = (resid * resid).sum(axis=0) / (n - 2)
            drift[s] = b
            slope_se[s] = np.sqrt(s2 / sxx)
        else:
            drift[s] = 0.0
            slope_se[s] = np.inf
    return {"mean": mean, "std": std, "drift_per_s": drift, "drift_se": slope_se,
            "samples": count}


#: the longest calibration recording or settling wait (s): its samples are held in memory
#: (``--duration 100000000`` grew until killed)
MAX_DURATION_S = 3600.0


def check_arguments(duration_s: float, settle_s: float, max_std_mm: float = MAX_STD_MM,
                    max_std_deg: float = MAX_STD_DEG,
                    max_drift_mm_per_s: float = MAX_DRIFT_MM_PER_S,
                    max_drift_deg_per_s: float = MAX_DRIFT_DEG_PER_S) -> None:
    """The calibration's arguments, checked once, here (``scp calibrate`` calls it before the
    rig opens): InputError naming the argument unless 0 < duration_s <= MAX_DURATION_S,
    0 <= settle_s <= MAX_DURATION_S and every refusal threshold is positive."""
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise InputError(f"duration_s must be a positive number of seconds, got {duration_s}",
                         argument="duration_s")
    for name, value in (("duration_s", duration_s), ("settle_s", settle_s)):
        if not value >= 0:
            raise InputError(f"{name} {value:g}: must not be negative", argument=name)
        if value > MAX_DURATION_S:
            raise InputError(f"{name} {value:g}: at most {MAX_DURATION_S:g} s (the samples "
                             "are held in memory)", argument=name)
    for name, value in (("max_std_mm", max_std_mm), ("max_std_deg", max_std_deg),
                        ("max_drift_mm_per_s", max_drift_mm_per_s),
                        ("max_drift_deg_per_s", max_drift_deg_per_s)):
        if not value > 0:
            raise InputError(f"{name} {value:g}: must be positive", argument=name)


def _record(rig: Any, duration_s: float, settle_s: float, chunk_s: float,
            progress: Callable[[float, float], None] | None) -> tuple[Samples, float]:
    """Vent, wait ``settle_s`` (those samples discarded), record ``duration_s`` in chunks;
    the samples and the rig seconds the recording took (at least ``duration_s``)."""
    rig.vent()
    blocks: list[Samples] = []
    try:
        if settle_s > 0:
            rig.read(settle_s)  # the vented arm comes to rest; these samples are discarded
        t_start = rig.now()
        done = 0.0
        if progress:
            progress(0.0, duration_s)
        while done < duration_s - 1e-9:
            step = min(chunk_s, duration_s - done)
            blocks.append(rig.read(step))
            done += step
            if progress:
                progress(done, duration_s)
    except RigFault as exc:
        raise RigFault(f"calibration refused: {exc}") from None
    return Samples.concat(blocks, len(rig.sensors)), max(rig.now() - t_start, duration_s)


def _check_sensor(name: str, stats: dict[str, np.ndarray], s: int, n_samples: int,
                  duration_s: float, max_std: tuple[float, float],
                  max_drift: tuple[float, float]) -> None:
    """RigFault unless sensor ``s`` gave enough samples, is not frozen, and its noise and
    significant drift are within ``max_std``/``max_drift`` (position, angle)."""
    n = int(stats["samples"][s])
    if n < 3 or n < 0.5 * n_samples:
        raise RigFault(f"calibration refused: sensor {name} gave {n} valid samples of "
                       f"{n_samples} in {duration_s:g} s")
    std = stats["std"][s]
    if np.all(std < FROZEN_STD):
        raise RigFault(f"calibration refused: sensor {name} reads a constant value "
                       "(zero noise): the tracker looks frozen")
    for i, fld in enumerate(POSE_FIELDS):
        limit, unit = (max_std[0], "mm") if i < 3 else (max_std[1], "deg")
        if std[i] > limit:
            raise RigFault(f"calibration refused: sensor {name} {fld} noise std "
                           f"{std[i]:.3g} {unit} exceeds {limit:g} {unit} (is the arm "
                           "at rest, the tracker undisturbed?)")
    for i, fld in enumerate(POSE_FIELDS):
        limit, unit = (max_drift[0], "mm/s") if i < 3 else (max_drift[1], "deg/s")
        rate = abs(stats["drift_per_s"][s, i])
        if rate > limit and rate > 4.0 * stats["drift_se"][s, i]:
            raise RigFault(f"calibration refused: sensor {name} {fld} drifts "
                           f"{stats['drift_per_s'][s, i]:+.3g} {unit}, above {limit:g} "
                           f"{unit}")


def calibrate_rig(
    rig: Any,
    duration_s: float = 5.0,
    max_std_mm: float = MAX_STD_MM,
    max_std_deg: float = MAX_STD_DEG,
    max_drift_mm_per_s: float = MAX_DRIFT_MM_PER_S,
    max_drift_deg_per_s: float = MAX_DRIFT_DEG_PER_S,
    settle_s: float = 5.0,
    chunk_s: float = 0.25,
    progress: Callable[[float, float], None] | None = None,
) -> dict[str, Any]:
    """Vent the rig, let it come to rest (``settle_s``: deflation and creep take seconds),
    record the unloaded pose for ``duration_s`` and summarise it.

    ``rig`` is a GuardedRig (from open_rig). Returns the body of the calibration artefact
    (rig identity, duration, rate, per sensor mean/std/drift/samples). Refuses with RigFault
    (exit 1) when the tracker gives nothing, when a sensor's noise is above ``max_std_*``
    (or exactly zero: a frozen reading), or when its drift is significant and above
    ``max_drift_*``. ``progress(done_s, total_s)`` is called while recording.
    """
    check_arguments(duration_s, settle_s, max_std_mm, max_std_deg, max_drift_mm_per_s,
                    max_drift_deg_per_s)
    sensors = list(rig.sensors)
    samples, elapsed = _record(rig, duration_s, settle_s, chunk_s, progress)
    if len(samples) == 0:
        raise RigFault(f"calibration refused: the tracker gave no samples in {duration_s:g} s")
    stats = summarise_samples(samples)
    for s, name in enumerate(sensors):
        _check_sensor(name, stats, s, len(samples), duration_s,
                      (max_std_mm, max_std_deg), (max_drift_mm_per_s, max_drift_deg_per_s))
    rate_hz = (len(samples) - 1) / float(samples.t[-1] - samples.t[0]) \
        if len(samples) > 1 and samples.t[-1] > samples.t[0] else len(samples) / elapsed
    body: dict[str, Any] = {
        "rig": dict(rig.identity),
        "duration_s": float(duration_s),
        "rate_hz": round(float(rate_hz), 6),
        "sensors": {
            name: {
                "mean": [float(v) for v in stats["mean"][s]],
                "std": [float(v) for v in stats["std"][s]],
                "drift_per_s": [float(v) for v in stats["drift_per_s"][s]],
                "samples": int(stats["samples"][s]),
            }
            for s, name in enumerate(sensors)
        },
    }
    return body


def calibrate(rig: Any, duration_s: float = 5.0, settle_s: float = 5.0, *,
              max_std_mm: float = MAX_STD_MM, max_std_deg: float = MAX_STD_DEG,
              max_drift_mm_per_s: float = MAX_DRIFT_MM_PER_S,
              max_drift_deg_per_s: float = MAX_DRIFT_DEG_PER_S,
              progress: Callable[[float, float], None] | None = None) -> Calibration:
    """Record the zero reference of an open rig (paper section 2.2): the calibration stage.

    ``rig`` is a GuardedRig from :func:`scp.open_rig`. Vents it, waits ``settle_s``, records
    ``duration_s`` and returns the :class:`Calibration` (``.save(path)`` writes it). Refused
    (RigFault) as :func:`calibrate_rig` says."""
    body = calibrate_rig(rig, duration_s=duration_s, max_std_mm=max_std_mm,
                         max_std_deg=max_std_deg, max_drift_mm_per_s=max_drift_mm_per_s,
                         max_drift_deg_per_s=max_drift_deg_per_s, settle_s=settle_s,
                         progress=progress)
    cal = Calibration.from_body(body)
    config = getattr(rig, "config", None)
    if getattr(config, "path", None) is not None:
        cal.made_from = {"rig": config.path}
    return cal


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read and check a calibration artefact (``Calibration.load``)."""
    return Calibration.load(path)
