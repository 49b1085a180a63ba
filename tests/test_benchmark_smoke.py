"""The solver benchmark runs and prints its three ratios (no timing is asserted: these
machines are noisy; the figures are read from the printed ratios)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_solver_benchmark_prints_the_three_ratios():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "solve.py"), "--quick",
                        "--n", "20000"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert re.search(r"ratio loop / batch: \d+x", out)
    assert re.search(r"scp / daqp: [\d.]+x", out) or "qpsolvers+daqp unavailable" in out
    assert re.search(r"\(c\) process: .* ratio [\d.]+x", out)
    stat = float(re.search(r"max KKT stationarity ([\d.e+-]+)", out).group(1))
    assert stat < 1e-8


def test_basis_solver_benchmark_prints_its_ratios():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "solve_basis.py"),
                        "--targets", "3"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert re.search(r"model: degree \d, threshold [\d.]+ kPa", r.stdout)
    assert len(re.findall(r"ratio least_squares .* / scp: time [\d.]+x", r.stdout)) == 2
    assert re.search(r"scp BasisLSQ \(least-norm\) .* solved 100.0 %", r.stdout)
