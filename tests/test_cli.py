"""The command line as a whole: help, unknown commands, `scp describe`."""

from __future__ import annotations

import json

import pandas as pd

from scp.artefacts import sha256_file, write_parquet, write_yaml
from tests.conftest import ROOT
from tests.conftest import run_cli as scp


def test_help_lists_every_stage_and_bad_commands_exit_2(scp_proc):
    r = scp_proc("--help")  # end to end: the interpreter's exit status and stdout
    assert r.returncode == 0
    assert "calibrate" in r.stdout
    r = scp("--help")
    assert r.returncode == 0
    for name in ("calibrate", "sweep", "identify", "solve", "validate", "reach", "import-csv",
                 "serve", "describe"):
        assert name in r.stdout
    r = scp("no-such-command")
    assert r.returncode == 2 and "No such command" in r.stderr
    r = scp("solve", "--no-such-option")
    assert r.returncode == 2


def test_describe_reports_schema_and_provenance_of_yaml_and_parquet(tmp_path):
    src = tmp_path / "rig.yaml"
    src.write_text("x: 1\n")
    y = tmp_path / "cal.yaml"
    write_yaml(y, "calibration", {"value": 1}, inputs={"rig": src})
    r = scp("describe", y, "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["schema"] == "scp.calibration/1"
    assert info["made_from"]["rig"]["sha256"] == sha256_file(src)
    assert "value" in info["fields"]
    p = tmp_path / "d.parquet"
    write_parquet(p, "dataset", pd.DataFrame({"p1_kpa": [1.0, 2.0, 3.0]}))
    info = json.loads(scp("describe", p, "--json").stdout)
    assert info["rows"] == 3 and info["columns"] == ["p1_kpa"]
    r = scp("describe", p)
    assert "scp.dataset/1" in r.stdout and "3 rows" in r.stdout and r.stderr == ""


def test_describe_refuses_files_that_are_not_artefacts(tmp_path):
    plain = tmp_path / "plain.yaml"
    plain.write_text("a: 1\n")
    r = scp("describe", plain)
    assert r.returncode == 2 and "'schema' is missing" in r.stderr
    r = scp("describe", tmp_path / "missing.parquet")
    assert r.returncode == 2 and "no such file" in r.stderr


def test_an_os_error_is_one_line_naming_the_file(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = scp("solve", "--model", ROOT / "configs" / "models" / "example-affine.yaml",
            "--target", "1,2,-3", "-o", blocker / "out.yaml")
    assert r.returncode in (1, 2)
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert str(blocker) in r.stderr
