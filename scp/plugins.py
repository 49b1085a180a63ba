"""Plug-ins by entry point (docs/plugins.md): the one lookup the model-kind registry
(scp/models/, group ``scp.model_kinds``) and the rig kinds (scp/rig/config.py, group
``scp.rigs``) share."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any


def entry_points(group: str, builtin: Iterable[str]) -> dict[str, Any]:
    """The installed entry points of ``group`` by name, but those a built-in name shadows
    (read when called: callers cache it)."""
    from importlib.metadata import entry_points as installed

    shadowed = set(builtin)
    return {ep.name: ep for ep in installed(group=group) if ep.name not in shadowed}
