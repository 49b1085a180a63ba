"""A sweep over `scp serve --speed fast` on loopback, on a busy machine, against the direct sim.

    .venv/bin/python benchmarks/served_sweep.py [--runs 5] [--busy 2] [--plan PLAN]

The user-level check of issue 20: what a lab rehearsing over loopback on a busy laptop does,
with the README's own pieces. ``--busy N`` starts N processes spinning ``while True: pass``
beside it for the whole run (and ends them, by pid, at the end). Then:

1. the direct reference: ``scp calibrate`` and ``scp sweep --plan P`` on configs/rigs/sim.yaml;
2. ``--runs`` times: ``scp serve --rig configs/rigs/sim.yaml --listen 127.0.0.1:0 --speed fast``
   in its own process, a copy of configs/rigs/udp-loopback.yaml pointed at the port it prints
   (nothing else changed), ``scp calibrate`` and ``scp sweep --plan P`` over it, each a
   separate process, as a user types them.

A run completes when both commands exit 0 with every configuration settled. Its dataset is
compared with the direct one configuration by configuration: the largest difference of the
tip's mean position (mm) and orientation (deg). The two simulators draw different tracker
noise (the served one's samples depend on its block boundaries), so "equal within tracker
noise" means within 0.5 mm and 0.2 deg here: the window mean of sim.yaml's 0.2 mm / 0.05 deg
white noise over ~100 samples has a std of ~0.02 mm, and its slow drift and the hysteresis of
a slightly different settle point make up the rest (the same bound as
tests/test_udp_pipeline.py). Exit status 0 when every run completes within it, else 1.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCP = [sys.executable, "-m", "scp.cli"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
POSE = ["x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg"]
TOL_MM, TOL_DEG = 0.5, 0.2


def scp(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([*SCP, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=ENV)


def calibrate_and_sweep(rig: Path, out: Path, plan: Path) -> tuple[bool, str]:
    for args in (("calibrate", "--rig", str(rig), "-o", str(out / "cal.yaml")),
                 ("sweep", "--rig", str(rig), "--calibration", str(out / "cal.yaml"),
                  "--plan", str(plan), "-o", str(out / "ds.parquet"))):
        res = scp(*args)
        if res.returncode != 0:
            last = (res.stderr.strip().splitlines() or ["(no output)"])[-1]
            return False, f"scp {args[0]} exit {res.returncode}: {last}"
    return True, ""


def served_run(out: Path, plan: Path) -> tuple[bool, str]:
    import yaml

    proc = subprocess.Popen([*SCP, "serve", "--rig", str(ROOT / "configs/rigs/sim.yaml"),
                             "--listen", "127.0.0.1:0", "--speed", "fast"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=ENV)
    try:
        line = proc.stderr.readline()
        if "listening on " not in line:
            return False, f"scp serve did not start: {line.strip()}"
        addr = line.split("listening on ")[1].split(",")[0]
        doc = yaml.safe_load((ROOT / "configs/rigs/udp-loopback.yaml").read_text())
        doc["udp"].update(listen="127.0.0.1:0", gateway=addr, tracker_source=addr)
        rig = out / "udp-loopback.yaml"
        rig.write_text(yaml.safe_dump(doc, sort_keys=False))
        return calibrate_and_sweep(rig, out, plan)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def compare(direct: Path, served: Path) -> tuple[float, float, bool]:
    import pandas as pd

    a = pd.read_parquet(direct / "ds.parquet").sort_values("config_id")
    b = pd.read_parquet(served / "ds.parquet").sort_values("config_id")
    if list(a["config_id"]) != list(b["config_id"]):
        return np.inf, np.inf, False
    pcols = [c for c in a.columns if c.startswith("p") and c.endswith("_kpa")]
    same_p = bool(np.array_equal(a[pcols].to_numpy(), b[pcols].to_numpy()))
    d = np.abs(a[POSE].to_numpy() - b[POSE].to_numpy())
    return float(d[:, :3].max()), float(d[:, 3:].max()), same_p


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--busy", type=int, default=2, help="busy processes beside the run")
    ap.add_argument("--plan", type=Path, default=ROOT / "configs/sweeps/small.yaml")
    args = ap.parse_args()
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.busy)]
    ok = 0
    try:
        with tempfile.TemporaryDirectory(prefix="scp-served-") as tmp:
            direct = Path(tmp) / "direct"
            direct.mkdir()
            done, why = calibrate_and_sweep(ROOT / "configs/rigs/sim.yaml", direct, args.plan)
            if not done:
                print(f"direct sim: {why}")
                return 1
            for k in range(args.runs):
                out = Path(tmp) / f"served{k}"
                out.mkdir()
                t0 = time.monotonic()
                done, why = served_run(out, args.plan)
                wall = time.monotonic() - t0
                load = os.getloadavg()[0]
                if not done:
                    print(f"run {k + 1}: FAILED after {wall:.0f} s (load {load:.1f}): {why}")
                    continue
                mm, deg, same_p = compare(direct, out)
                within = mm < TOL_MM and deg < TOL_DEG and same_p
                ok += within
                print(f"run {k + 1}: complete in {wall:.0f} s (load {load:.1f}); vs direct sim: "
                      f"max |d position| {mm:.3f} mm, max |d angle| {deg:.3f} deg, "
                      f"pressures {'equal' if same_p else 'DIFFER'}"
                      f"{'' if within else ' -- OUTSIDE tracker noise'}")
    finally:
        for p in busy:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
            p.wait()
    print(f"{ok} of {args.runs} served sweeps complete and equal to the direct sim's dataset "
          f"within {TOL_MM} mm / {TOL_DEG} deg, with {args.busy} busy processes beside them")
    return 0 if ok == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
