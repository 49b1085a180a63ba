"""The Python API: the README's example run as written, and what ``import scp`` promises."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## From Python"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_example_runs_as_written(tmp_path, monkeypatch):
    for d in ("configs", "datasets"):
        (tmp_path / d).symlink_to(ROOT / d)
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(readme_example(), "README.md", "exec"), ns)
    import scp

    fit, sol, m, cal, data, report = (ns[k] for k in ("fit", "sol", "m", "cal", "data",
                                                      "report"))
    assert isinstance(fit, scp.Identification) and fit.selection is None
    assert fit.transfer_functions is None
    assert set(fit.metrics) == {"x", "y", "z"} and fit.metrics["x"]["fit_percent"] > 50
    # the solution is what the model's own solver says, and the saved model is the same model
    assert sol.pressures.shape == (1, 6) and sol.predicted.shape == (1, 3)
    np.testing.assert_allclose(m.gain, fit.model.gain)
    np.testing.assert_allclose(fit.model.predict(sol.pressures), sol.predicted, atol=1e-9)
    assert (Path(tmp_path) / "m.yaml").exists()
    assert isinstance(cal, scp.Calibration) and cal.sensors == ["tip1", "tip2"]
    assert isinstance(data, scp.Sweep) and len(data.frame) == data.summary["configurations"]
    assert data.summary["trials_done"] == data.summary["trials"] and data.path is None
    assert isinstance(report, scp.Validation) and len(report.frame) == 5
    assert report.summary["targets"] == 5 and report.summary["error"]["count"] > 0
    # the simulator's arm is not affine: validated errors are millimetres, not zero
    assert 0.1 < report.summary["error"]["3d"]["rms"] < 200


def test_import_scp_is_lazy_and_lists_its_api():
    code = ("import sys, scp; heavy = [m for m in ('numpy', 'pandas', 'scipy', 'matplotlib', "
            "'control', 'pyarrow', 'click', 'rich', 'sklearn') if m in sys.modules]; "
            "print(heavy); print(scp.__all__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout.splitlines()
    assert out[0] == "[]"
    import scp

    names = ast.literal_eval(out[1])
    assert names == scp.__all__ and {"identify", "solve", "sweep", "calibrate", "validate",
                                     "load_dataset", "load_model", "open_rig",
                                     "load_plan"} <= set(names)
    for name in names:  # every exported name resolves
        assert getattr(scp, name) is not None
    with pytest.raises(AttributeError):
        scp.no_such_name  # noqa: B018


def test_stage_modules_stay_modules_and_call_their_stage():
    """scp.solve / scp.identify / scp.validate are the packages (whatever was imported first)
    and calling them runs the stage."""
    import inspect

    import scp
    import scp.solve.boxlsq  # noqa: F401
    from scp.solve import BoxLSQ

    assert scp.solve.BoxLSQ is BoxLSQ
    assert "targets" in inspect.signature(scp.solve).parameters
    assert "basis" in inspect.signature(scp.identify).parameters
    model = scp.load_model(ROOT / "configs" / "models" / "example-affine.yaml")
    a = scp.solve(model, [30, 20, -25])
    b = scp.solve.solve(model, np.array([[30.0, 20.0, -25.0]]))
    np.testing.assert_array_equal(a.pressures, b.pressures)


def test_input_error_is_a_value_error_naming_the_argument():
    import scp

    assert issubclass(scp.InputError, ValueError)
    model = scp.load_model(ROOT / "configs" / "models" / "example-affine.yaml")
    with pytest.raises(ValueError, match="targets"):
        scp.solve(model, [[1.0, 2.0]])
    with pytest.raises(scp.InputError, match="^basis: 'linear' is not one of"):
        scp.identify(ROOT / "datasets" / "asl-trunk" / "dataset.parquet", basis="linear")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scp.solve(model, [[30, 20, -25]])  # no warning on a plain solve


def test_the_core_imports_no_cli_layer():
    """Nothing outside scp/cli.py, scp/console.py and scp/commands/ imports click, rich or
    scp.commands (the core reports progress through callbacks)."""
    cli_layer = {ROOT / "scp" / "cli.py", ROOT / "scp" / "console.py"}
    bad = []
    for path in sorted((ROOT / "scp").rglob("*.py")):
        if path in cli_layer or "commands" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
            for n in names:
                if n.split(".")[0] in ("click", "rich") or n.startswith("scp.commands") \
                        or n in ("scp.console",):
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno} {n}")
    assert not bad, bad
