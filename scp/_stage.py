"""Modules that are also a stage function: ``scp.solve(...)``, ``scp.identify(...)``,
``scp.validate(...)``.

Three of the pipeline's stages share their name with the core module that implements them
(the ``scp.solve`` and ``scp.identify`` packages, the ``scp.validate`` module). An attribute
of ``scp`` cannot be both, and Python sets ``scp.solve`` to the package whenever anything
imports it, so such a module calls its stage function when called: ``scp.solve(model,
targets)`` is ``scp.solve.solve(model, targets)``, and ``from scp.solve import BoxLSQ``
keeps working. (Assigning ``__class__`` of a module is supported since Python 3.5;
https://docs.python.org/3/reference/datamodel.html#customizing-module-attribute-access.)
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import Any


class StageModule(types.ModuleType):
    """A module whose call is its ``__stage__`` function (``"module:function"``)."""

    __stage__: str

    def _stage(self) -> Any:
        module, _, name = self.__stage__.partition(":")
        return getattr(importlib.import_module(module), name)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self._stage()(*args, **kwargs)

    @property
    def __signature__(self) -> Any:
        import inspect

        return inspect.signature(self._stage())


def make_stage_module(module_name: str, stage: str) -> None:
    """Make ``sys.modules[module_name]`` callable as ``stage`` (``"module:function"``)."""
    module = sys.modules[module_name]
    module.__class__ = StageModule
    module.__stage__ = stage  # type: ignore[attr-defined]
