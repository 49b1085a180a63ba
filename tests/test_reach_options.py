"""``scp.reach.ReachOptions``: the tuning of the closed loop, one field per keyword of
:func:`scp.reach.reach`, with the same defaults; its checks name the argument."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

from scp.errors import InputError
from scp.reach import ReachOptions, reach


def test_options_are_reach_keywords_with_the_same_defaults():
    """Every field of ReachOptions is a keyword of reach() with the same default, so the
    keyword form and ``options=ReachOptions(...)`` cannot drift apart."""
    params = inspect.signature(reach).parameters
    for f in dataclasses.fields(ReachOptions):
        assert f.name in params, f.name
        assert params[f.name].default == f.default, f.name


@pytest.mark.parametrize("kw, argument", [
    ({"method": "newton"}, "method"), ({"approach": "jump"}, "approach"),
    ({"tol_mm": 0.0}, "tol_mm"), ({"step_kpa": float("nan")}, "step_kpa"),
    ({"min_step_kpa": -1.0}, "min_step_kpa"), ({"max_iter": -1}, "max_iter"),
    ({"max_iter": True}, "max_iter"), ({"remeasure": 1.5}, "remeasure"),
    ({"patience": 0}, "patience"), ({"gain_mu": 0.0}, "gain_mu"),
    ({"gain_kpa": float("inf")}, "gain_kpa"),
])
def test_check_names_the_argument(kw, argument):
    """A value the loop cannot use is refused naming the argument (the CLI adds the flag)."""
    with pytest.raises(InputError) as exc:
        ReachOptions(**kw).check()
    assert exc.value.argument == argument
    assert str(exc.value).startswith(argument)


def test_defaults_pass():
    ReachOptions().check()
