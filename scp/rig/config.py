"""Rig configuration (configs/rigs/*.yaml) and the one way to open a rig.

    schema: scp.rig/1
    name: sim-default            # identity recorded in every artefact made on this rig
    kind: sim                    # sim | udp | a plug-in's (entry-point group scp.rigs)
    actuators:
      names: [p1, p2, p3, p4, p5, p6]
      min_kpa: 0                 # a number, or one per actuator
      max_kpa: 500               # the configured cap
      hardware_max_kpa: 600      # the regulators' full scale; max_kpa may never exceed it
    sensors: [tip1, tip2]        # tracker sensors; the last is the manipulator tip
    sim: {...}                   # kind-specific section (see scp.rig.sim / scp.rig.udp)
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scp.artefacts import as_float, check_keys, read_yaml, sha256_file
from scp.artefacts import field as field_
from scp.errors import InputError
from scp.rig.guard import GuardedRig

#: rig kind -> "module:factory"; the factory takes (RigConfig, **overrides) and returns a
#: Rig. A factory (or the class it is a method of) that declares ``accepts_seed = True``
#: takes ``seed`` (the simulator's noise); for any other kind a seed is refused here, once.
RIG_KINDS = {
    "sim": "scp.rig.sim:SimRig.from_config",
    "udp": "scp.rig.udp:UdpRig.from_config",
}
#: the entry-point group of plug-in rig kinds (docs/plugins.md): name -> "module:factory"
ENTRY_POINT_GROUP = "scp.rigs"
_plugins: dict[str, Any] | None = None


def rig_kinds() -> list[str]:
    """The rig kinds this scp opens: built-in, then installed plug-ins."""
    return [*RIG_KINDS, *sorted(_plugin_kinds())]


def _plugin_kinds() -> dict[str, Any]:
    global _plugins
    if _plugins is None:
        from scp.plugins import entry_points

        _plugins = entry_points(ENTRY_POINT_GROUP, RIG_KINDS)
    return _plugins


@dataclass
class RigConfig:
    path: Path
    name: str
    kind: str
    actuators: list[str]
    p_min: np.ndarray
    p_max: np.ndarray
    hardware_max: np.ndarray
    sensors: list[str]
    section: dict[str, Any] = field(default_factory=dict)  # the kind-specific section
    sha256: str = ""
    doc: dict[str, Any] = field(default_factory=dict)
    #: the arm's segments, base first, each the names of its actuators (optional: the pcc
    #: model kind reads them from the data's rig metadata)
    segments: list[list[str]] | None = None

    @property
    def identity(self) -> dict[str, Any]:
        out = {"name": self.name, "kind": self.kind, "actuators": list(self.actuators),
               "sensors": list(self.sensors)}
        if self.segments is not None:
            out["segments"] = [list(s) for s in self.segments]
        return out


def _per_actuator(value: Any, n: int, path: Path, name: str) -> np.ndarray:
    if isinstance(value, list):
        if len(value) != n:
            raise InputError(f"{path}: field '{name}' has {len(value)} values, need {n}")
        return np.array([as_float(v, path, f"{name}[{i}]") for i, v in enumerate(value)])
    return np.full(n, as_float(value, path, name))


def load_rig_config(path: str | os.PathLike) -> RigConfig:
    path = Path(path)
    doc = read_yaml(path, "rig")
    kind = doc.get("kind", "sim")
    sections = [*RIG_KINDS, kind] if isinstance(kind, str) and kind in rig_kinds() \
        else list(RIG_KINDS)
    check_keys(doc, ["schema", "scp_version", "created", "made_from", "name", "kind",
                     "actuators", "sensors", *sections], path,
               required=("name", "actuators"))
    name = field_(doc, "name", path)
    if not isinstance(name, str) or not name:
        raise InputError(f"{path}: field 'name' must be a non-empty string")
    if not isinstance(kind, str) or kind not in rig_kinds():
        raise InputError(f"{path}: field 'kind' is {kind!r}; known kinds: "
                         f"{', '.join(rig_kinds())}")
    act = field_(doc, "actuators", path)
    if not isinstance(act, dict):
        raise InputError(f"{path}: field 'actuators' must be a mapping with 'names'")
    check_keys(act, ["names", "min_kpa", "max_kpa", "hardware_max_kpa", "segments"], path,
               "actuators.", required=("names",))
    names = field_(act, "names", path, "actuators.")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise InputError(f"{path}: field 'actuators.names' must be a list of names")
    if len(set(names)) != len(names):
        raise InputError(f"{path}: field 'actuators.names' has duplicates")
    n = len(names)
    p_min = _per_actuator(act.get("min_kpa", 0.0), n, path, "actuators.min_kpa")
    hw = _per_actuator(act.get("hardware_max_kpa", 600.0), n, path, "actuators.hardware_max_kpa")
    p_max = _per_actuator(act.get("max_kpa", 500.0), n, path, "actuators.max_kpa")
    if np.any(p_min < 0):
        raise InputError(f"{path}: field 'actuators.min_kpa' must not be negative")
    if np.any(p_max <= p_min):
        raise InputError(f"{path}: field 'actuators.max_kpa' must be above 'min_kpa'")
    if np.any(p_max > hw):
        raise InputError(f"{path}: field 'actuators.max_kpa' ({p_max.max():g}) is above "
                         f"'hardware_max_kpa' ({hw.min():g})")
    segments = _segments(act.get("segments"), names, path)
    sensors = doc.get("sensors", ["tip1", "tip2"])
    if not isinstance(sensors, list) or not sensors or not all(isinstance(s, str) for s in sensors):
        raise InputError(f"{path}: field 'sensors' must be a list of names")
    if len(set(sensors)) != len(sensors):
        raise InputError(f"{path}: field 'sensors' has duplicates")
    section = doc.get(kind) or {}
    if not isinstance(section, dict):
        raise InputError(f"{path}: field '{kind}' must be a mapping")
    return RigConfig(path=path, name=name, kind=kind, actuators=list(names), p_min=p_min,
                     p_max=p_max, hardware_max=hw, sensors=list(sensors), section=section,
                     sha256=sha256_file(path), doc=doc, segments=segments)


def _segments(value: Any, names: list[str], path: Path) -> list[list[str]] | None:
    """``actuators.segments``: every actuator in exactly one segment, base first."""
    if value is None:
        return None
    where = f"{path}: field 'actuators.segments'"
    if not isinstance(value, list) or not value or not all(
            isinstance(g, list) and g and all(isinstance(n, str) for n in g) for g in value):
        raise InputError(f"{where} must be a list of lists of actuator names")
    flat = [n for g in value for n in g]
    for n in flat:
        if n not in names:
            raise InputError(f"{where} names {n!r}, which is not an actuator")
        if flat.count(n) > 1:
            raise InputError(f"{where} names {n!r} twice")
    if len(flat) != len(names):
        missing = next(n for n in names if n not in flat)
        raise InputError(f"{where} leaves actuator {missing!r} out")
    return [list(g) for g in value]


def _factory(kind: str) -> Any:
    if kind not in RIG_KINDS:
        return _plugin_kinds()[kind].load()
    module, _, attr = RIG_KINDS[kind].partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def accepts_seed(factory: Any) -> bool:
    """Whether a rig kind's factory declares that it takes a ``seed``."""
    owner = getattr(factory, "__self__", None)
    return bool(getattr(factory, "accepts_seed", getattr(owner, "accepts_seed", False)))


def open_rig(config: str | os.PathLike | RigConfig, **overrides: Any) -> GuardedRig:
    """Open the rig a config describes, wrapped in the safety guard.

    Use as a context manager so the rig is vented on every exit path::

        with open_rig("configs/rigs/sim.yaml") as rig:
            rig.command([100, 0, 0, 0, 0, 0])
    """
    cfg = config if isinstance(config, RigConfig) else load_rig_config(config)
    factory = _factory(cfg.kind)
    if overrides.get("seed") is not None and not accepts_seed(factory):
        raise InputError(f"seed applies to a simulated rig only; {cfg.path} is kind "
                         f"{cfg.kind!r}", argument="seed")
    rig = factory(cfg, **overrides)
    return GuardedRig(rig, cfg.p_min, cfg.p_max, cfg.hardware_max, cfg)
