"""The solver benchmark runs and prints its three ratios (no timing is asserted: these
machines are noisy; the figures are read from the printed ratios).

The sizes are the smallest that print every line: the point is that the scripts run and
report, not the figures (a sample of 100 targets, one process run each, one target for
scipy multistart from two starts)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_solver_benchmark_prints_the_three_ratios():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "solve.py"), "--quick",
                        "--n", "20000", "--sample", "100", "--process-runs", "1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert re.search(r"ratio loop / batch: \d+x", out)
    assert re.search(r"scp / daqp: [\d.]+x", out) or "qpsolvers+daqp unavailable" in out
    assert re.search(r"\(c\) process: .* ratio [\d.]+x", out)
    stat = float(re.search(r"max KKT stationarity ([\d.e+-]+)", out).group(1))
    assert stat < 1e-8


@pytest.mark.slow
def test_basis_solver_benchmark_prints_its_ratios():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "solve_basis.py"),
                        "--targets", "20", "--sample", "2", "--scipy-sample", "1",
                        "--scipy-starts", "1", "--startup-runs", "1", "--models", "demo"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert re.search(r"degree \d, threshold [\d.]+ kPa", out)
    assert re.search(r"BasisLSQ .* ratio to GaussNewtonLSQ: \d+x wall", out)
    assert re.search(r"scipy multistart .* ratio to GaussNewtonLSQ: \d+x wall", out)
    assert re.search(r"reachable within best \+ 1e-6 mm: GaussNewtonLSQ 100.00 %", out)
    assert re.search(r"start-up .* ratio [\d.]+x wall", out)


@pytest.mark.slow
def test_norm_misses_benchmark_traces_a_miss():
    """benchmarks/norm_misses.py on 80 demo targets (seed 1: 8 misses, the first two traced
    through 100 table entries each): its counts, and stage 2 from BasisLSQ's answer ending
    at (or under) BasisLSQ's norm."""
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "norm_misses.py"),
                        "--targets", "80", "--basins", "2", "--near", "100", "--models",
                        "demo"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert re.search(r"norm within 1.001x BasisLSQ's on [\d.]+ % of the \d+ .* misses \d+", out)
    assert re.search(r"another set of energised inputs than BasisLSQ's: \d+", out)
    top = float(re.search(r"norm / BasisLSQ's [\d.]+ \.\. ([\d.]+)", out).group(1))
    assert top <= 1.0001
    assert len(re.findall(r"target \d+: ours [\d.]+x; \d+ of the 100 nearest", out)) == 2


@pytest.mark.slow
def test_model_files_benchmark_runs_without_arguments_on_its_defaults(tmp_path, capsys):
    """``make bench`` runs benchmarks/model_files.py with no arguments: its old tree (git
    archive of main) and its dataset (a simulator sweep) are made, and a case compares the
    two trees' files (here one case, to keep it short)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("model_files",
                                                  ROOT / "benchmarks" / "model_files.py")
    mf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mf)
    old = mf.old_tree(tmp_path)
    assert (old / "scp" / "__init__.py").is_file()
    dataset = mf.sim_dataset(tmp_path)
    assert mf.main([str(old), str(dataset), "--kind affine"]) == 0
    assert re.search(r"--kind affine +file identical; old file solved by both",
                     capsys.readouterr().out)


@pytest.mark.slow
def test_scale_benchmark_prints_its_ratios():
    pytest.importorskip("dask.distributed")
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "solve_scale.py"),
                        "--small", "300", "--large", "3000", "--samples", "5000"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert re.search(r"max RSS 3000 / 300 targets: [\d.]+x for 10x the targets", out)
    assert re.search(r"workspace local:2 +5000 samples: wall .*\n  serial / local:2: wall "
                     r"[\d.]+x; tables identical: True", out)
    assert re.search(r"solve local:2 +300 targets: wall .*\[load [\d.]+ -> [\d.]+\]\n"
                     r"  serial / local:2: wall [\d.]+x, CPU [\d.]+x the serial run's; "
                     r"tables identical row for row: True", out)


@pytest.mark.slow
def test_levmar_benchmark_prints_its_ratios():
    """benchmarks/levmar.py on the synthetic tendon arm (no dataset), 20 evaluations each."""
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "levmar.py"), "--nfev",
                        "20"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "synthetic tendon arm (300): 398 parameters" in out
    assert re.search(r"trf +[\d.]+ CPU s +\d+ evaluations", out)
    assert re.search(r"LM / trf: CPU [\d.]+ x, cost [\d.]+ x", out)
