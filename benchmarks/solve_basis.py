"""Solving non-affine models: scp's GaussNewtonLSQ against BasisLSQ and scipy multistart,
measured in the same run (issue 13's figures).

Models (committed under benchmarks/models/, identified on the simulated rig by hand):

    scp calibrate --rig configs/rigs/sim.yaml --seed 1 -o out/demo/calibration.yaml
    scp sweep --rig configs/rigs/sim.yaml --calibration out/demo/calibration.yaml \\
        --plan configs/sweeps/demo.yaml --seed 1 -o out/demo/dataset.parquet
    scp identify out/demo/dataset.parquet --basis auto -o demo-quadratic.yaml
    (the same with --plan configs/sweeps/lhs.yaml for lhs-cubic.yaml)

Targets: ``--targets`` (default 10,000), 80 % reachable (the model's images of uniform
random pressures), 20 % perturbed by 60 mm per axis (mostly unreachable). BLAS is held to
one thread (threadpoolctl). Solvers:

* scp GaussNewtonLSQ, batched, on every target;
* scp BasisLSQ (scipy least squares + SLSQP from fixed starts), on a subsample
  (``--sample``, default 200: it takes ~20 ms or more a target);
* scipy ``least_squares`` (trf, bounds, analytic Jacobian) from the box centre and 10
  random starts (``--scipy-starts``), the best kept, on the first ``--scipy-sample``
  (default 50) targets of the subsample (seconds a target on a busy machine).

"Best known" residual of a target = the minimum over every solver run on it (and, for a
reachable target, the residual of the pressures that made it). Printed per model: time
per target (wall and CPU) and the ratio to GaussNewtonLSQ; the share of reachable targets
within best + 1e-6 mm and of unreachable ones within best + 0.01 mm (all targets for the
reachable figure; the subsample for the unreachable one, where the peers ran); the share
of targets whose ||p|| is within 1.001 of BasisLSQ's least-norm answer (among the targets
where both reach the same residual); the warm-start table's build time beside loading it
from a cache file; and, once, `scp solve --target` start-up against
`python -c "import numpy"` (``--startup-runs`` each, interleaved, medians; scp
byte-compiled first, as an installed package is).

    .venv/bin/python benchmarks/solve_basis.py [--targets 10000] [--sample 200] [--seed 0]
"""

from __future__ import annotations

import argparse
import hashlib
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

from scp.model import load_model
from scp.solve.gauss_newton import GaussNewtonLSQ
from scp.solve.nonlinear import BasisLSQ

ROOT = Path(__file__).resolve().parents[1]
MODELS = {"demo quadratic": ROOT / "benchmarks" / "models" / "demo-quadratic.yaml",
          "LHS cubic": ROOT / "benchmarks" / "models" / "lhs-cubic.yaml"}


def clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def since(t0: tuple[float, float]) -> tuple[float, float]:
    w, c = clock()
    return w - t0[0], c - t0[1]


def scipy_multistart(model, t, starts, lo, hi) -> np.ndarray:
    best, best_c = None, np.inf
    for x0 in starts:
        res = least_squares(lambda p: model.predict(p) - t, x0,
                            jac=lambda p: model.jacobian(p), bounds=(lo, hi),
                            method="trf", ftol=1e-12, xtol=1e-12, gtol=1e-12)
        c = float(np.sum(res.fun ** 2))
        if c < best_c:
            best, best_c = np.clip(res.x, lo, hi), c
    return best


def pct(ok: np.ndarray) -> str:
    return f"{100 * ok.mean():.2f} % (of {ok.size})" if ok.size else "n/a (no targets)"


def residuals(model, P, T) -> np.ndarray:
    return np.linalg.norm(model.predict(P) - T, axis=1)


def bench_model(name: str, path: Path, args) -> None:
    model = load_model(path)
    lo, hi = model.p_min, model.p_max
    n = len(model.inputs)
    rng = np.random.default_rng(args.seed)
    P_true = rng.uniform(lo, hi, (args.targets, n))
    T = model.predict(P_true)
    unreach = rng.random(args.targets) < 0.2
    T[unreach] += rng.normal(0.0, 60.0, (int(unreach.sum()), len(model.outputs)))
    b = model.basis
    print(f"== {name} ({path.relative_to(ROOT)}): degree {b.degree}, threshold "
          f"{b.threshold[0]:g} kPa, {b.n_features} features; {args.targets} targets "
          f"({int((~unreach).sum())} reachable by construction), subsample {args.sample}")

    # the warm-start table: built on load, against loading it from a cache beside the model
    t0 = clock()
    solver = GaussNewtonLSQ(model, lo, hi)
    build = since(t0)
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "table.npz"
        np.savez(cache, p=solver.table_p, y=solver.table_y, dead=solver.dead,
                 live=solver.live)
        t0 = clock()
        key = hashlib.sha256(path.read_bytes()).hexdigest()
        with np.load(cache) as z:
            _ = (key, z["p"], z["y"], z["dead"], z["live"])
        load = since(t0)
    print(f"table ({solver.table_p.shape[0]} entries): built on load in "
          f"{1e3 * build[0]:.1f} ms wall / {1e3 * build[1]:.1f} ms CPU; from a cache file "
          f"(hash the model, np.load) {1e3 * load[0]:.1f} ms wall / {1e3 * load[1]:.1f} ms CPU")

    t0 = clock()
    ours = solver.solve(T)
    w_ours, c_ours = since(t0)
    r_ours = ours.residual
    print(f"scp GaussNewtonLSQ (batched, all {args.targets}): {1e6 * w_ours / args.targets:8.1f}"
          f" us/target wall, {1e6 * c_ours / args.targets:8.1f} us/target CPU; "
          f"{ours.iterations.mean():.1f} model evaluations/target")

    S = min(args.sample, args.targets)
    idx = np.sort(rng.choice(args.targets, S, replace=False))
    basis = BasisLSQ(model, lo, hi)
    basis.solve(T[idx[0]])  # scipy imported before timing
    t0 = clock()
    ref = basis.solve(T[idx])
    w_ref, c_ref = since(t0)
    starts = np.vstack([0.5 * (lo + hi), rng.uniform(lo, hi, (args.scipy_starts, n))])
    S2 = min(args.scipy_sample, S)  # the first S2 of the subsample
    t0 = clock()
    P_sc = np.array([scipy_multistart(model, T[i], starts, lo, hi) for i in idx[:S2]])
    w_sc, c_sc = since(t0)
    r_ref = ref.residual
    r_sc = np.full(S, np.inf)
    r_sc[:S2] = residuals(model, P_sc, T[idx[:S2]])
    per = {"BasisLSQ": (w_ref / S, c_ref / S),
           f"scipy multistart ({len(starts)} starts, {S2})": (w_sc / S2, c_sc / S2)}
    for k, (w, c) in per.items():
        print(f"{k:32s}: {1e3 * w:8.2f} ms/target wall, {1e3 * c:8.2f} ms CPU;"
              f" ratio to GaussNewtonLSQ: {w / (w_ours / args.targets):.0f}x wall, "
              f"{c / (c_ours / args.targets):.0f}x CPU")

    # accuracy: best known residual per target
    best_all = np.minimum(r_ours, np.where(unreach, np.inf, residuals(model, P_true, T)))
    best_sub = np.minimum.reduce([best_all[idx], r_ref, r_sc])
    reach_all = ~unreach
    ok_reach = r_ours[reach_all] <= best_all[reach_all] + 1e-6
    un_sub = unreach[idx]
    ok_un = r_ours[idx][un_sub] <= best_sub[un_sub] + 0.01
    ok_un_ref = r_ref[un_sub] <= best_sub[un_sub] + 0.01
    ran = un_sub & (np.arange(S) < S2)
    ok_un_sc = r_sc[ran] <= best_sub[ran] + 0.01
    ok_reach_ref = r_ref[~un_sub] <= best_sub[~un_sub] + 1e-6
    print(f"reachable within best + 1e-6 mm: GaussNewtonLSQ {100 * ok_reach.mean():.2f} % "
          f"(of {reach_all.sum()}); BasisLSQ {100 * ok_reach_ref.mean():.2f} % (of "
          f"{(~un_sub).sum()}); ratio {ok_reach.mean() / max(ok_reach_ref.mean(), 1e-9):.3f}x")
    print(f"unreachable within best + 0.01 mm (subsample, {un_sub.sum()} targets): "
          f"GaussNewtonLSQ {pct(ok_un)}, BasisLSQ {pct(ok_un_ref)}, "
          f"scipy multistart {pct(ok_un_sc)}")
    # least norm against BasisLSQ, where both reach the same residual
    tol = np.where(un_sub, 0.01, 1e-6)
    same = np.abs(r_ours[idx] - r_ref) <= tol
    ratio = np.linalg.norm(ours.pressures[idx], axis=1) / np.maximum(
        np.linalg.norm(ref.pressures, axis=1), 1e-12)
    print(f"||p|| / BasisLSQ's <= 1.001: {100 * np.mean(ratio[same] <= 1.001):.2f} % of the "
          f"{same.sum()} targets where both reach the same residual (median ratio "
          f"{np.median(ratio[same]):.6f}, worst {ratio[same].max():.4f}); "
          f"{(~same).sum()} targets differ in residual (GaussNewtonLSQ better on "
          f"{int(np.sum(r_ours[idx] < r_ref - tol))})")


def startup(args) -> None:
    """`scp solve --target` with the LHS cubic model against `python -c "import numpy"`.

    scp's modules are byte-compiled first (``compileall``), as pip does for an installed
    package and as numpy's are: with ``PYTHONDONTWRITEBYTECODE`` set (or an unwritable
    tree) every run would otherwise compile scp from source, which numpy never pays."""
    py = sys.executable
    subprocess.run([py, "-m", "compileall", "-q", str(ROOT / "scp")], check=True,
                   capture_output=True)
    scp_cmd = [py, "-m", "scp.cli", "solve", "--model", str(MODELS["LHS cubic"]),
               "--target", "120,-30,55"]
    np_cmd = [py, "-c", "import numpy"]
    times: dict[str, list] = {"numpy": [], "scp": []}
    for _ in range(args.startup_runs):
        for key, cmd in (("numpy", np_cmd), ("scp", scp_cmd)):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            wall = time.perf_counter() - t0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            times[key].append((wall, cpu))
    med = {k: np.median(np.array(v), axis=0) for k, v in times.items()}
    print(f"== start-up ({args.startup_runs} runs each, interleaved, medians, scp "
          "byte-compiled): "
          f"`scp solve --model lhs-cubic.yaml --target 120,-30,55` {1e3 * med['scp'][0]:.0f} ms"
          f" wall / {1e3 * med['scp'][1]:.0f} ms CPU; `python -c \"import numpy\"` "
          f"{1e3 * med['numpy'][0]:.0f} ms / {1e3 * med['numpy'][1]:.0f} ms; ratio "
          f"{med['scp'][0] / med['numpy'][0]:.2f}x wall, {med['scp'][1] / med['numpy'][1]:.2f}x"
          " CPU")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=10_000)
    ap.add_argument("--sample", type=int, default=200)
    ap.add_argument("--scipy-sample", type=int, default=50,
                    help="targets of the subsample scipy multistart solves (slow: seconds each)")
    ap.add_argument("--scipy-starts", type=int, default=10,
                    help="random starts of scipy multistart, besides the box centre")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--startup-runs", type=int, default=10)
    ap.add_argument("--models", default="all", help="'all', 'demo' or 'lhs'")
    args = ap.parse_args()
    with threadpool_limits(1):
        for name, path in MODELS.items():
            if args.models in ("all", name.split()[0].lower()):
                bench_model(name, path, args)
    if args.startup_runs > 0:
        startup(args)


if __name__ == "__main__":
    main()
