"""One set of conventions across the commands (issue 16): help examples, --json, -o
extensions, --rig, CSV/TSV output, target files, missing fields, no wrapping, progress.

The conventions are policy and run in-process (:func:`tests.conftest.run_cli`); what is
about a separate program's stdio (JSON alone on stdout with stderr quiet, no wrapping on a
piped stderr) runs ``scp`` as a subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scp.cli import COMMANDS
from tests.conftest import HANG_S, run_cli

ROOT = Path(__file__).resolve().parents[1]
ASL = ROOT / "datasets" / "asl-trunk" / "dataset.parquet"
SIM = ROOT / "configs" / "rigs" / "sim.yaml"
AFFINE = ROOT / "configs" / "models" / "example-affine.yaml"


def scp(*args, cwd=None):
    """``scp ARGS`` as a separate process (stdio of its own)."""
    return subprocess.run([sys.executable, "-m", "scp.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd or ROOT)


def cli(*args, cwd=None):
    """``scp ARGS`` in-process, from the repository root (relative config paths)."""
    return run_cli(*args, cwd=cwd or ROOT)


@pytest.fixture(autouse=True)
def _help_width(monkeypatch):
    """click wraps help to the terminal (at most 80 columns): pin it to what a process with
    a piped stdout sees, whatever terminal pytest runs in."""
    monkeypatch.setenv("COLUMNS", "80")


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_help_has_an_example(name):
    r = cli(name, "--help")
    assert r.returncode == 0
    assert "Examples:" in r.stdout and f"scp {name}" in r.stdout.split("Examples:")[1]


@pytest.mark.parametrize("args", [
    ["sweep", "--rig", SIM, "--plan", "configs/sweeps/small.yaml", "-o", "{t}/x.csv"],
    ["sweep", "--rig", SIM, "--plan", "configs/sweeps/small.yaml", "-o", "{t}/x.parquet",
     "--transients", "{t}/tr.csv"],
    ["import-csv", "a.csv", "--map", "datasets/asl-trunk/map.yaml", "-o", "{t}/x.yaml"],
    ["calibrate", "--rig", SIM, "-o", "{t}/cal.parquet"],
    ["identify", ASL, "-o", "{t}/m.parquet"],
    ["identify", ASL, "-o", "{t}/m.yaml", "--report", "{t}/fit.jpg"],
    ["validate", "--model", AFFINE, "--dataset", ASL, "-o", "{t}/v.csv"],
    ["solve", "--model", AFFINE, "--target", "1,2,3", "-o", "{t}/s.parquet"],
])
def test_outputs_with_the_wrong_extension_are_refused_before_anything_runs(tmp_path, args):
    r = cli(*[str(a).format(t=tmp_path) for a in args])
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_rig_is_required_alike(tmp_path):
    for args in (["calibrate", "-o", tmp_path / "c.yaml"],
                 ["sweep", "--plan", "configs/sweeps/small.yaml", "-o", tmp_path / "d.parquet"],
                 ["serve", "--duration", "1"]):
        r = cli(*args)
        assert r.returncode == 2 and "--rig" in r.stderr, (args, r.stderr)
    helps = {n: cli(n, "--help").stdout for n in ("calibrate", "sweep", "validate", "serve")}
    texts = {h.split("--rig")[1].split("--")[0].split()[1] for h in helps.values()}
    assert len(texts) == 1  # one wording
    assert "Which minimiser" in cli("validate", "--help").stdout  # --mode is described


def _json_only(r):
    assert r.returncode == 0, r.stderr
    assert r.stderr == "", r.stderr
    return json.loads(r.stdout)


def test_json_is_stdout_only_with_stderr_quiet(tmp_path):
    doc = _json_only(scp("calibrate", "--rig", SIM, "--duration", "1", "-o", tmp_path / "c.yaml",
                         "--json"))
    assert doc["calibration"].endswith("c.yaml")
    doc = _json_only(scp("identify", ASL, "-o", tmp_path / "m.yaml", "--json"))
    assert "metrics" in doc
    doc = _json_only(scp("validate", "--model", tmp_path / "m.yaml", "--dataset", ASL,
                         "-o", tmp_path / "v.parquet", "--json"))
    assert doc["kind"] == "model-only"
    doc = _json_only(scp("sweep", "--rig", SIM, "--plan", "configs/sweeps/small.yaml",
                         "--dry-run", "-o", tmp_path / "d.parquet", "--json"))
    assert doc["configurations"] == 11
    doc = _json_only(scp("solve", "--model", AFFINE, "--targets", "configs/targets/demo.csv",
                         "--json"))
    # multi-target JSON names each solution after its target
    names = [s["name"] for s in doc["solutions"]]
    assert names[:3] == ["ahead", "left", "right"]


@pytest.mark.parametrize("fmt,sep", [("csv", ","), ("tsv", "\t")])
def test_solve_format_prints_one_row_per_target_on_stdout(fmt, sep):
    r = cli("solve", "--model", AFFINE, "--targets", "configs/targets/demo.csv", "--format", fmt)
    assert r.returncode == 0 and r.stderr == ""
    rows = [line.split(sep) for line in r.stdout.strip().splitlines()]
    assert rows[0][:2] == ["name", "p1_kpa"] and rows[0][-2:] == ["residual_mm", "reachable"]
    targets = (ROOT / "configs" / "targets" / "demo.csv").read_text().strip().splitlines()
    assert len(rows) == len(targets)  # header + one per target
    assert all(len(r_) == len(rows[0]) for r_ in rows)
    assert all(0 <= float(v) <= 500 for r_ in rows[1:] for v in r_[1:7])
    one = cli("solve", "--model", AFFINE, "--target", "30,20,-25", "--format", fmt)
    assert len(one.stdout.strip().splitlines()) == 2
    assert cli("solve", "--model", AFFINE, "--target", "1,2,3", "--format", fmt,
               "--json").returncode == 2


_FORMULA = ("=", "+", "-", "@", "\t", "\r")


@settings(max_examples=80, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(names=st.lists(st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
                      | st.sampled_from(["=1+2", "+cmd|' /C calc'!A0", "-2", "@SUM(A1)",
                                         "a,b", 'say "hi"', "two\nlines", "cr\rlf\n",
                                         "\tx", "x\ty", "", "\r", "a\rb", "a\r\nb"]),
                      min_size=1, max_size=4),
       fmt=st.sampled_from(["csv", "tsv"]))
def test_solve_format_quotes_any_name_and_neutralises_formulas(tmp_path, names, fmt):
    """Before (issue 20): a name with a newline was written raw (the row split), a comma became
    ``_`` and a leading ``=`` passed (spreadsheet formula injection). Now every name survives
    csv.reader, with a ``'`` before one that starts like a formula."""
    import csv
    import io

    import pandas as pd

    targets = tmp_path / "t.parquet"
    pd.DataFrame({"name": names, "x_mm": [30.0] * len(names), "y_mm": [20.0] * len(names),
                  "z_mm": [-25.0] * len(names)}).to_parquet(targets)
    r = cli("solve", "--model", AFFINE, "--targets", targets, "--format", fmt)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    rows = list(csv.reader(io.StringIO(r.stdout, newline=""),
                           delimiter={"csv": ",", "tsv": "\t"}[fmt]))
    assert len(rows) == 1 + len(names) and all(len(row) == len(rows[0]) for row in rows)
    assert [row[0] for row in rows[1:]] == [("'" + n) if n.startswith(_FORMULA) else n
                                            for n in names]
    assert all(not row[0].startswith(_FORMULA) for row in rows[1:])


def test_targets_must_be_targets_not_a_dataset():
    r = cli("solve", "--model", AFFINE, "--targets", ASL)
    assert r.returncode == 2 and "scp.dataset/1" in r.stderr and "not targets" in r.stderr


def test_semicolon_csv_is_read_and_errors_name_the_files_line(tmp_path):
    good = tmp_path / "t.csv"
    good.write_text("x_mm;y_mm;z_mm\n30;20;-25\n10;0;-5\n")
    r = cli("solve", "--model", AFFINE, "--targets", good, "--format", "csv")
    assert r.returncode == 0, r.stderr
    assert len(r.stdout.splitlines()) == 3
    bad = tmp_path / "bad.csv"
    bad.write_text("x_mm,y_mm,z_mm\n30,20,-25\n\n10,zero,-5\n")
    r = cli("solve", "--model", AFFINE, "--targets", bad)
    assert r.returncode == 2 and "line 4" in r.stderr  # the file's line, not the data row


def test_a_misspelt_required_key_is_missing_with_the_near_miss(tmp_path):
    m = tmp_path / "m.yaml"
    m.write_text(AFFINE.read_text().replace("\ngain:", "\ngian:"))
    r = cli("solve", "--model", m, "--target", "1,2,3")
    assert r.returncode == 2
    assert "field 'gain' is missing (found 'gian'" in r.stderr


def test_nothing_wraps_when_the_report_is_piped():
    r = scp("describe", ASL)
    assert r.returncode == 0
    assert max(len(line) for line in r.stdout.splitlines()) > 100
    assert "columns:" in r.stdout and "configurations" in r.stdout


def test_plain_progress_lines_carry_counts_and_eta():
    import io

    from rich.console import Console

    from scp.console import PlainProgress

    buf = io.StringIO()
    now = [0.0]
    bar = PlainProgress(Console(file=buf, width=200), interval=10.0, clock=lambda: now[0])
    bar._stop = type("Never", (), {"set": lambda self: None})()  # no heartbeat thread here
    with bar:
        task = bar.add_task("sweep demo", total=100, status="")
        for i in range(100):
            now[0] += 1.0
            bar.update(task, advance=1, status=f"trial {i}")
    lines = buf.getvalue().splitlines()
    assert len(lines) == 10  # one per 10 s of a 100 s run
    assert lines[0].startswith("sweep demo: 10/100 (10 %), 0:10 elapsed, ETA 1:30; trial 9")
    assert lines[-1].startswith("sweep demo: 100/100 (100 %)")


def test_plain_progress_heartbeat_prints_during_one_long_step():
    import io
    import time

    from rich.console import Console

    from scp.console import PlainProgress

    buf = io.StringIO()
    with PlainProgress(Console(file=buf, width=200), interval=0.05) as bar:
        bar.add_task("transfer functions", total=3, status="x")
        # no update at all: the heartbeat still says it is alive (waited for, not timed:
        # a loaded machine may run the heartbeat thread late)
        end = time.monotonic() + HANG_S   # a hang bound, not a margin
        while buf.getvalue().count("transfer functions: 0/3") < 2 and time.monotonic() < end:
            time.sleep(0.01)
    assert buf.getvalue().count("transfer functions: 0/3") >= 2
