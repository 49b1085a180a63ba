"""Model kinds: one module per kind, found through a lazy registry (like the rig kinds).

``kinds()`` lists the registered names: the built-in kinds of :data:`BUILTIN` and those
installed packages add through the entry-point group ``scp.model_kinds`` (docs/plugins.md).
A kind is imported on first use only (``scp solve`` of an affine model imports the affine
kind's module, never scikit-learn). The protocol a kind implements is in
scp/models/protocol.py.
"""

from __future__ import annotations

import importlib
from typing import Any

from scp.errors import InputError

#: built-in kinds: name -> (module exporting ``KIND``, the top-level fields its files have;
#: known here so that reading an affine file imports no other kind)
BUILTIN = {
    "affine": ("scp.models.affine", ("gain", "offset", "uncertainty")),
    "basis": ("scp.models.basis", ("basis", "gain", "offset", "uncertainty")),
    "pcc": ("scp.models.pcc", ("pcc",)),
    "gp": ("scp.models.gp", ("basis", "gain", "offset", "uncertainty", "mean", "gp")),
}
#: the kind of a model file without ``kind:``, and of ``scp identify`` without options
DEFAULT = "affine"
#: the entry-point group of plug-in model kinds
ENTRY_POINT_GROUP = "scp.model_kinds"

_loaded: dict[str, Any] = {}
_plugins: dict[str, Any] | None = None


def _entry_points() -> dict[str, Any]:
    """Plug-in kinds by name (entry points, loaded lazily; a built-in name wins)."""
    global _plugins
    if _plugins is None:
        from scp.plugins import entry_points

        _plugins = entry_points(ENTRY_POINT_GROUP, BUILTIN)
    return _plugins


def refresh() -> None:
    """Forget the plug-ins found so far (after installing one into a running process)."""
    global _plugins
    _plugins = None
    for name in [n for n in _loaded if n not in BUILTIN]:
        del _loaded[name]


def kinds() -> list[str]:
    """The registered model kinds: built-in first (simplest first), then plug-ins."""
    return [*BUILTIN, *sorted(_entry_points())]


def get(name: str, *, what: str = "kind") -> Any:
    """The kind object ``name`` (its module's ``KIND``, or a plug-in's entry point)."""
    if isinstance(name, str) and name in _loaded:
        return _loaded[name]
    if isinstance(name, str) and name in BUILTIN:
        kind = importlib.import_module(BUILTIN[name][0]).KIND
    elif isinstance(name, str) and name in _entry_points():
        ep = _entry_points()[name]
        try:
            obj = ep.load()
        except Exception as exc:  # a broken plug-in: one line, not a traceback
            raise InputError(f"model kind plug-in {name!r} ({ep.value}) does not load: "
                             f"{type(exc).__name__}: {exc}") from None
        kind = getattr(obj, "KIND", obj)
        if getattr(kind, "name", None) != name:
            raise InputError(f"model kind plug-in {name!r}: its KIND is named "
                             f"{getattr(kind, 'name', None)!r}")
    else:
        names = kinds()
        raise InputError(f"{what} is {name!r}; this scp reads "
                         f"{', '.join(repr(k) for k in names[:-1])} and {names[-1]!r} models")
    _loaded[name] = kind
    return kind


def reading(key: str) -> list[str]:
    """The built-in kinds whose files have the top-level field ``key``."""
    return [n for n, (_, keys) in BUILTIN.items() if key in keys]


def all_doc_keys() -> set[str]:
    """Every top-level field a built-in kind reads (scp.model checks unknown fields)."""
    return {k for _, keys in BUILTIN.values() for k in keys}


__all__ = ["BUILTIN", "DEFAULT", "ENTRY_POINT_GROUP", "get", "kinds", "refresh"]
