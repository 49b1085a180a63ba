"""`scp solve` through the real command line: JSON, files in and out, every error path."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.artefacts import read_parquet, read_yaml
from tests.conftest import run_cli as scp
from tests.conftest import run_scp

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "configs" / "models" / "example-affine.yaml"




def model_doc():
    return yaml.safe_load(MODEL.read_text())


def test_one_target_json_has_the_documented_keys_and_reproduces_the_target():
    r = run_scp("solve", "--model", MODEL, "--target", "30,20,-25", "--json")  # end to end
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in ("pressures", "predicted", "residual_mm", "reachable", "active"):
        assert key in out
    assert set(out["pressures"]) == {f"p{i}" for i in range(1, 7)}
    assert out["reachable"] is True and out["residual_mm"] < 1e-6
    doc = model_doc()
    p = np.array([out["pressures"][f"p{i}"] for i in range(1, 7)])
    np.testing.assert_allclose(np.array(doc["gain"]) @ p + doc["offset"], [30, 20, -25],
                               atol=1e-6)


def test_table_output_goes_to_stdout_and_names_the_inputs():
    """The solution is the command's result: stdout (issue 20; it was on stderr, so
    ``scp solve ... | grep p1`` found nothing). Nothing on stderr."""
    r = scp("solve", "--model", MODEL, "--target", "30,20,-25")
    assert r.returncode == 0
    assert r.stderr == ""
    assert "p1" in r.stdout and "residual" in r.stdout


def test_unreachable_target_reports_closest_point_and_strict_exits_3():
    r = scp("solve", "--model", MODEL, "--target", "400,0,0", "--json")
    assert r.returncode == 0
    out = json.loads(r.stdout)
    assert out["reachable"] is False and out["residual_mm"] > 1
    r = scp("solve", "--model", MODEL, "--target", "400,0,0")
    assert "unreachable" in r.stdout and "closest reachable point" in r.stdout
    r = scp("solve", "--model", MODEL, "--target", "400,0,0", "--strict")
    assert r.returncode == 3
    assert "unreachable" in r.stderr


def test_sparse_mode_energises_at_most_three(tmp_path):
    r = scp("solve", "--model", MODEL, "--target", "30,20,-25", "--json", "--mode", "sparse")
    out = json.loads(r.stdout)
    assert out["reachable"]
    assert sum(v > 1e-9 for v in out["pressures"].values()) <= 3


def test_tightened_bounds_apply_and_loosening_is_refused():
    r = scp("solve", "--model", MODEL, "--target", "30,20,-25", "--json", "--max", "90")
    out = json.loads(r.stdout)
    assert max(out["pressures"].values()) <= 90 + 1e-9
    r = scp("solve", "--model", MODEL, "--target", "30,20,-25", "--max", "p1=600")
    assert r.returncode == 2 and "loosen" in r.stderr
    r = scp("solve", "--model", MODEL, "--target", "30,20,-25", "--min", "p9=1")
    assert r.returncode == 2 and "p9" in r.stderr


def test_one_solution_yaml_artefact_records_the_model_hash(tmp_path):
    out = tmp_path / "sol.yaml"
    r = scp("solve", "--model", MODEL, "--target", "30,20,-25", "-o", out)
    assert r.returncode == 0, r.stderr
    doc = read_yaml(out, "solution")
    import hashlib

    assert doc["made_from"]["model"]["sha256"] == hashlib.sha256(MODEL.read_bytes()).hexdigest()
    assert doc["pressures"]["p1"] >= 0


@pytest.mark.parametrize("fmt", ["yaml", "csv", "parquet"])
def test_many_targets_from_each_file_format_to_parquet(tmp_path, fmt):
    rng = np.random.default_rng(0)
    doc = model_doc()
    K = np.array(doc["gain"])
    T = rng.uniform(0, 500, size=(25, 6)) @ K.T
    src = tmp_path / f"targets.{fmt}"
    if fmt == "yaml":
        src.write_text(yaml.safe_dump({"schema": "scp.targets/1", "unit": "mm",
                                       "targets": T.tolist()}))
    elif fmt == "csv":
        src.write_text("name,x_mm,y_mm,z_mm\n"
                       + "".join(f"t{i},{a},{b},{c}\n" for i, (a, b, c) in enumerate(T)))
    else:
        import pandas as pd

        pd.DataFrame({"x": T[:, 0], "y": T[:, 1], "z": T[:, 2]}).to_parquet(src)
    out = tmp_path / "solutions.parquet"
    r = scp("solve", "--model", MODEL, "--targets", src, "-o", out, "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["targets"] == 25 and summary["reachable"] == 25
    frame, meta = read_parquet(out, "solutions")
    assert len(frame) == 25
    assert meta["made_from"]["targets"]["path"] == str(src)
    P = frame[[f"p{i}_kpa" for i in range(1, 7)]].to_numpy()
    np.testing.assert_allclose(P @ K.T, T, atol=1e-6)


@pytest.mark.parametrize("args,needle", [
    (["--target", "1,2"], "expected 3 values"),
    (["--target", "1,2,x"], "is not a number"),
    (["--target", "1,inf,3"], "not finite"),
    ([], "exactly one of"),
    (["--target", "1,2,3", "--targets", "t.csv"], "exactly one of"),
    (["--target", "1,2,3", "-o", "out.parquet"], ".yaml"),
    (["--target", "1,2,3", "--weights", "x=-1"], "positive"),
])
def test_bad_usage_is_one_line_exit_2(tmp_path, args, needle):
    r = scp("solve", "--model", MODEL, *args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert "Traceback" not in r.stderr


BROKEN_MODELS = {
    "not yaml": ("gain: [1, 2\n", "not valid YAML"),
    "wrong schema": ("schema: scp.dataset/1\n", "scp.dataset/1"),
    "no schema": ("kind: affine\n", "'schema' is missing"),
    "gain shape": (None, "gain"),
    "nan gain": (None, "not finite"),
    "min above max": (None, "min"),
}


@pytest.mark.parametrize("case", sorted(BROKEN_MODELS))
def test_broken_model_files_are_one_line_exit_2(tmp_path, case):
    text, needle = BROKEN_MODELS[case]
    if text is None:
        doc = model_doc()
        if case == "gain shape":
            doc["gain"] = doc["gain"][:2]
        elif case == "nan gain":
            doc["gain"][0][0] = float("nan")
        else:
            doc["inputs"][0]["min"] = 900
        text = yaml.safe_dump(doc)
    path = tmp_path / "model.yaml"
    path.write_text(text)
    r = scp("solve", "--model", path, "--target", "1,2,3")
    assert r.returncode == 2, r.stderr
    assert str(path) in r.stderr and needle in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_missing_model_file_and_bad_targets_file(tmp_path):
    r = scp("solve", "--model", tmp_path / "nope.yaml", "--target", "1,2,3")
    assert r.returncode == 2 and "no such file" in r.stderr
    bad = tmp_path / "t.csv"
    bad.write_text("x_cm,y_cm,z_cm\n1,2,3\n")
    out = tmp_path / "s.parquet"
    r = scp("solve", "--model", MODEL, "--targets", bad, "-o", out)
    assert r.returncode == 2 and "wrong unit" in r.stderr
    assert not out.exists()  # no half-written artefact
    bad.write_text("x,y,z\n1,2,nan\n")
    r = scp("solve", "--model", MODEL, "--targets", bad, "-o", out)
    # the file's line (the header is line 1)
    assert r.returncode == 2 and "line 2" in r.stderr and "'z'" in r.stderr
    assert not out.exists()


def test_scp_solve_does_not_import_heavy_packages():
    code = ("import sys\nfrom scp.cli import main\n"
            f"try:\n    main(['solve','--model',{str(MODEL)!r},'--target','30,20,-25','--json'])\n"
            "except SystemExit:\n    pass\n"
            "heavy=[m for m in ('scipy','pandas','control','matplotlib','pyarrow') "
            "if m in sys.modules]\nprint('HEAVY', heavy, file=sys.stderr)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "HEAVY []" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-c", "import sys\nfrom scp.cli import main\ntry:\n"
                        "    main(['--help'])\nexcept SystemExit:\n    pass\n"
                        "print([m for m in ('scipy','pandas','control','matplotlib','rich') "
                        "if m in sys.modules], file=sys.stderr)"], capture_output=True, text=True)
    assert r.stderr.strip().endswith("[]"), r.stderr


@settings(max_examples=60, deadline=None)
@given(st.text(alphabet="0123456789.,-eEnaif x;", max_size=20))
def test_property_any_target_text_is_solved_or_refused_cleanly(text):
    from click.testing import CliRunner

    from scp.cli import cli

    res = CliRunner().invoke(cli, ["solve", "--model", str(MODEL), "--target", text, "--json"])
    if res.exit_code == 0:
        out = json.loads(res.stdout)
        assert all(np.isfinite(v) for v in out["pressures"].values())
    else:
        from scp.errors import InputError

        assert isinstance(res.exception, InputError) or res.exit_code == 2, res.exception
