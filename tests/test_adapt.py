"""``make adapt`` (scripts/adapt.sh): a space-filling start, then rounds of ``scp plan
--from`` / ``scp sweep`` / ``scp identify`` until a CV figure, a rig-time budget or a number
of rounds (README, "Fewest rig hours"); and ``benchmarks/acquisition.py`` runs its strategies."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from scp.artefacts import load_yaml_file
from tests.conftest import ROOT, SIM_YAML


def _adapt(out, **env):
    base = {"SCP": f"{sys.executable} -m scp.cli", "PY": sys.executable, "OUT": str(out),
            "RIG": str(SIM_YAML), "KIND": "affine", "SEED": "1", "N0": "12", "N": "6",
            "ROUNDS": "2", "CV_MM": "0.001", "BUDGET_H": "10", "REPEATS": "1"}
    base.update(env)
    # SCP is one word in the script: a wrapper that runs this interpreter's scp
    wrapper = out.parent / f"scp-{out.name}"
    wrapper.write_text(f'#!/bin/sh\nexec {sys.executable} -m scp.cli "$@"\n')
    wrapper.chmod(0o755)
    base["SCP"] = str(wrapper)
    r = subprocess.run(["bash", str(ROOT / "scripts" / "adapt.sh")], cwd=ROOT,
                       env={**os.environ, **base}, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    return r.stdout


@pytest.mark.slow
def test_adapt_runs_rounds_until_the_rounds_or_the_budget(tmp_path):
    out = tmp_path / "a"
    text = _adapt(out)
    rounds = re.findall(r"adapt round (\d): (\d+) configurations, rig time ([\d.]+) h", text)
    assert [(r, int(n)) for r, n, _ in rounds] == [("0", 12), ("1", 18), ("2", 24)]
    assert "2 rounds ran" in text
    model = load_yaml_file(out / "model.yaml")      # the last round's: all three datasets
    assert [model["made_from"][k]["path"] for k in model["made_from"]] == [
        str(out / f"d{k}.parquet") for k in range(3)]
    plan = load_yaml_file(out / "plan2.yaml")
    assert set(plan["made_from"]) == {"rig", "model", "dataset", "dataset_2"}
    assert all(r.startswith("workspace:") for r in plan["design"]["reasons"])   # the default
    # again with a budget the spent rig time already passes: the datasets are reused (no
    # sweep), and no new round is planned
    spent = float(rounds[2][2])   # rounded down or up by 0.005 h: less than a round
    text = _adapt(out, ROUNDS="4", BUDGET_H=str(spent))
    assert "would pass the budget" in text and not (out / "plan3.yaml").exists()
    assert "adapt round 2: 24 configurations" in text


@pytest.mark.slow
def test_acquisition_benchmark_prints_a_row_per_strategy():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "acquisition.py"),
                        "--kind", "affine", "--n0", "12", "--n1", "6", "--lhs", "18",
                        "--targets", "5", "--repeats", "1"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    rows = {m.group(1): m.groups() for m in re.finditer(
        r"^\s*(lhs 18|grid|adaptive|adaptive-box|task-aware)\s+(\d+)\s+([\d:]+)\s+([\d.]+)",
        r.stdout, re.MULTILINE)}
    assert set(rows) == {"lhs 18", "grid", "adaptive", "adaptive-box", "task-aware"}, r.stdout
    assert rows["adaptive"][1] == rows["adaptive-box"][1] == rows["task-aware"][1] == "18"
    assert rows["grid"][1] == "243"
