"""Solver speed against its peers, measured in the same run, printed as ratios.

(a) batched solving of 1,000,000 targets vs a Python loop of lsq_linear(method='bvls')
    (the loop is timed on a subsample and scaled per target: 10^6 calls would take ~30 min);
(b) one target in-process: BoxLSQ.solve vs qpsolvers.solve_ls(solver='daqp') vs lsq_linear,
    each over the same targets, best of several interleaved rounds;
(c) the whole process `scp solve --model M --target x,y,z` vs `python -c "import numpy"`.

Targets are the rig's model image of uniform random pressures plus 5 mm noise, so nearly
all are reachable and some are just outside: what a user asks for.

    python benchmarks/solve.py [--n 1000000] [--quick] [--sample N] [--process-runs R]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scp.model import load_model  # noqa: E402
from scp.solve import solver_for  # noqa: E402

MODEL = ROOT / "configs" / "models" / "example-affine.yaml"


def targets(model, n, seed=0):
    rng = np.random.default_rng(seed)
    P = rng.uniform(model.p_min, model.p_max, size=(n, len(model.inputs)))
    return model.predict(P) + rng.normal(scale=5.0, size=(n, len(model.outputs)))


def per_call(fn, items, rounds=5):
    best = np.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        for x in items:
            fn(x)
        best = min(best, (time.perf_counter() - t0) / len(items))
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--quick", action="store_true", help="smaller samples (for CI smoke runs)")
    ap.add_argument("--sample", type=int, default=None,
                    help="targets of the loops in (a) and (b) (default 2000, --quick 300)")
    ap.add_argument("--process-runs", type=int, default=None,
                    help="runs of each process in (c) (default 15, --quick 5)")
    args = ap.parse_args()
    from scipy.optimize import lsq_linear

    model = load_model(MODEL)
    K, c, lo, hi = model.gain, model.offset, model.p_min, model.p_max
    solver = solver_for(model)
    sub = args.sample or (300 if args.quick else 2000)
    runs = args.process_runs or (5 if args.quick else 15)

    # (a) batch
    T = targets(model, args.n)
    solver.solve(T[:1000])  # build the reduced-system table once
    t0 = time.perf_counter()
    sol = solver.solve(T)
    t_batch = time.perf_counter() - t0
    loop_per = per_call(lambda t: lsq_linear(K, t - c, bounds=(lo, hi), method="bvls"),
                        T[:sub], rounds=1 if args.quick else 2)
    ratio_a = loop_per * args.n / t_batch
    per = t_batch / args.n * 1e6
    print(f"(a) batched {args.n:,} targets: {t_batch:.2f} s ({per:.2f} us/target,"
          f" max KKT stationarity {sol.stationarity.max():.1e}, "
          f"{100 * sol.reachable.mean():.1f} % reachable)")
    print(f"    lsq_linear(bvls) loop: {loop_per * 1e6:.1f} us/target (timed on {sub:,}), "
          f"{loop_per * args.n:.0f} s for {args.n:,}")
    print(f"    ratio loop / batch: {ratio_a:.0f}x   (target >= 50x)")

    # (b) one target in-process
    T1 = targets(model, sub, seed=1)
    for t in targets(model, 2000, seed=2):  # warm up: regions met on other targets
        solver.solve(t)
    ours = per_call(solver.solve, T1)
    line = f"(b) one target: scp {ours * 1e6:.1f} us"
    try:
        import qpsolvers

        daqp = per_call(lambda t: qpsolvers.solve_ls(K, t - c, lb=lo, ub=hi, solver="daqp"), T1)
        line += f", qpsolvers+daqp {daqp * 1e6:.1f} us"
    except Exception as exc:  # noqa: BLE001 - report what is missing, keep measuring
        daqp = None
        line += f", qpsolvers+daqp unavailable ({type(exc).__name__})"
    lsq = per_call(lambda t: lsq_linear(K, t - c, bounds=(lo, hi), method="bvls"), T1[:300], 2)
    line += f", lsq_linear {lsq * 1e6:.1f} us"
    print(line)
    cold = per_call(lambda t: solver_for(model).solve(t), T1[:300], 2)
    if daqp:
        print(f"    scp / daqp: {ours / daqp:.2f}x   (target <= 1.0x); scp / lsq_linear: "
              f"{ours / lsq:.2f}x; cold (new solver each call) / daqp: {cold / daqp:.2f}x")

    # (c) whole process
    scp_cmd = [sys.executable, "-m", "scp.cli", "solve", "--model", str(MODEL), "--target",
               "30,20,-25"]
    np_cmd = [sys.executable, "-c", "import numpy"]
    times = {"scp": [], "numpy": []}
    for _ in range(runs):
        for name, cmd in (("scp", scp_cmd), ("numpy", np_cmd)):
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            times[name].append(time.perf_counter() - t0)
    s, n = statistics.median(times["scp"]), statistics.median(times["numpy"])
    print(f"(c) process: scp solve {s * 1e3:.0f} ms, python -c 'import numpy' {n * 1e3:.0f} ms "
          f"(medians); ratio {s / n:.2f}x   (target <= 2.0x)")


if __name__ == "__main__":
    main()
