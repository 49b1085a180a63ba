"""The `make demo` pipeline, stage by stage: wall and CPU time of each command, as run.

    .venv/bin/python benchmarks/pipeline.py [--out DIR] [--venv]

Runs exactly the commands of the Makefile's demo (calibrate, sweep with transients,
identify --basis auto with the transfer-function fit and the report, solve, validate on 40
random targets, the closing describe) in a fresh folder, and prints per stage the command,
its wall time, its CPU time (user + system of the child: it does not depend on what else
the machine runs) and the load average, then the pipeline's total. With ``--venv`` it
first builds a fresh virtual environment in a temporary folder the way `make setup` does
(`python -m venv`, `pip install -e '.[dev,bench]'`) and times that separately (it needs
network access to PyPI).

The machine is shared: compare CPU times, and wall times only at a similar load.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load() -> str:
    return "load {:.1f} {:.1f} {:.1f}".format(*os.getloadavg())


def _run(cmd: list[str], env: dict[str, str] | None = None) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - w0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        sys.exit(f"failed ({r.returncode}): {' '.join(cmd)}\n{r.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def stages(out: Path, scp: str) -> list[tuple[str, list[str]]]:
    o = str(out)
    rig = "configs/rigs/sim.yaml"
    return [
        ("calibrate", [scp, "calibrate", "--rig", rig, "--seed", "1",
                       "-o", f"{o}/calibration.yaml"]),
        ("sweep", [scp, "sweep", "--rig", rig, "--calibration", f"{o}/calibration.yaml", "--plan",
                   "configs/sweeps/demo.yaml", "--seed", "1", "--transients",
                   f"{o}/transients.parquet", "-o", f"{o}/dataset.parquet"]),
        ("identify", [scp, "identify", f"{o}/dataset.parquet", "--basis", "auto", "--transients",
                      f"{o}/transients.parquet", "--report", f"{o}/fit.png",
                      "-o", f"{o}/model.yaml"]),
        ("solve", [scp, "solve", "--model", f"{o}/model.yaml", "--target", "120,-30,55",
                   "-o", f"{o}/solution.yaml"]),
        ("validate", [scp, "validate", "--rig", rig, "--calibration", f"{o}/calibration.yaml",
                      "--model", f"{o}/model.yaml", "--random", "40", "--seed", "1",
                      "-o", f"{o}/validation.parquet"]),
        ("summary", [scp, "describe", f"{o}/validation.parquet"]),
    ]


def bench_venv() -> None:
    with tempfile.TemporaryDirectory() as d:
        venv = Path(d) / "venv"
        w0 = time.perf_counter()
        _run([sys.executable, "-m", "venv", str(venv)])
        pip = str(venv / "bin" / "python")
        _run([pip, "-m", "pip", "install", "--quiet", "--upgrade", "pip"])
        _run([pip, "-m", "pip", "install", "--quiet", "-e", ".[dev,bench]",
              "--config-settings", "editable_mode=compat"])
        print(f"venv build (make setup): wall {time.perf_counter() - w0:.1f} s ({_load()})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="artefact folder (default: a temporary one)")
    ap.add_argument("--venv", action="store_true", help="also time a fresh venv build")
    args = ap.parse_args()
    if args.venv:
        bench_venv()
    tmp = None
    if args.out is None:
        tmp = tempfile.mkdtemp(prefix="scp-pipeline-")
        out = Path(tmp)
    else:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
    scp = str(Path(sys.executable).parent / "scp")
    total_w = total_c = 0.0
    print(f"make demo pipeline, stage by stage ({_load()} at the start)")
    for name, cmd in stages(out, scp):
        wall, cpu = _run(cmd)
        total_w += wall
        total_c += cpu
        print(f"  {name:<9} wall {wall:6.1f} s  CPU {cpu:6.1f} s  ({_load()})")
        print(f"            {' '.join(cmd)}")
    print(f"  pipeline  wall {total_w:6.1f} s  CPU {total_c:6.1f} s")
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
