"""Where GaussNewtonLSQ's least norm misses BasisLSQ's: which targets, and why.

For each benchmark model (benchmarks/models/, as benchmarks/solve_basis.py), ``--targets``
targets drawn as there (80 % reachable, 20 % perturbed by 60 mm per axis; seed ``--seed``)
are solved by both solvers. A miss is a target where both reach the same residual
(1e-6 mm, 0.01 mm when unreachable) and GaussNewtonLSQ's ||p|| is over 1.001x BasisLSQ's.
Printed per model: the misses (reachable / unreachable), how many energise another set of
inputs than BasisLSQ's answer (or a superset of it); the norm stage 2 reaches when started
at BasisLSQ's answer (1.0000: the answer is a fixed point of stage 2, so a miss is a basin
the starts do not reach, not a stage-2 defect); and, for the first ``--basins`` reachable
misses, stages 1 and 2 from each of the ``--near`` table entries nearest the target: how
many end at BasisLSQ's norm (within 1e-4), and the ranks of the first of them by output
distance and by norm among those entries (the solver's own starts are the nearest entry
and the least-norm ones within 2 and 6 table spacings).

    .venv/bin/python benchmarks/norm_misses.py [--targets 600] [--seed 1] [--basins 8]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from scp.model import load_model
from scp.solve.gauss_newton import GaussNewtonLSQ
from scp.solve.nonlinear import BasisLSQ

ROOT = Path(__file__).resolve().parents[1]
MODELS = {"demo quadratic": ROOT / "benchmarks" / "models" / "demo-quadratic.yaml",
          "LHS cubic": ROOT / "benchmarks" / "models" / "lhs-cubic.yaml"}


def targets(model, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    T = model.predict(rng.uniform(model.p_min, model.p_max, (count, len(model.inputs))))
    unreach = rng.random(count) < 0.2
    T[unreach] += rng.normal(0.0, 60.0, (int(unreach.sum()), len(model.outputs)))
    return T, unreach


def basins(solver: GaussNewtonLSQ, t: np.ndarray, ref_norm: float, near: int
           ) -> tuple[int, np.ndarray, np.ndarray]:
    """Stages 1 and 2 from the ``near`` table entries nearest t: how many end at ref_norm,
    their ranks by output distance and by norm among those entries."""
    tw = t * solver.sqrt_w
    d = np.sqrt(((solver.table_y - tw) ** 2).sum(axis=1))
    order = np.argsort(d, kind="stable")[:near]
    n = order.size
    fixed = np.broadcast_to(solver.fixed, (n, solver.n))
    P1, f1, _ = solver._lm(np.tile(tw, (n, 1)), solver.table_p[order], fixed)
    ok = np.flatnonzero(f1 <= 1e-10)
    T1 = np.tile(tw, (ok.size, 1))
    P2, _, _ = solver._least_norm(T1, T1, P1[ok], fixed[ok], np.full(ok.size, 1e-10))
    good = ok[np.linalg.norm(P2, axis=1) <= ref_norm * (1 + 1e-4)]
    norm_rank = np.argsort(np.argsort(np.linalg.norm(solver.table_p[order], axis=1),
                                      kind="stable"), kind="stable")
    return good.size, good, norm_rank[good]


def bench_model(name: str, path: Path, args) -> None:
    model = load_model(path)
    lo, hi = model.p_min, model.p_max
    T, unreach = targets(model, args.targets, args.seed)
    solver = GaussNewtonLSQ(model, lo, hi)
    ours = solver.solve(T)
    ref = BasisLSQ(model, lo, hi).solve(T)
    tol = np.where(unreach, 0.01, 1e-6)
    same = np.abs(ours.residual - ref.residual) <= tol
    n_ours = np.linalg.norm(ours.pressures, axis=1)
    n_ref = np.linalg.norm(ref.pressures, axis=1)
    miss = same & (n_ours > 1.001 * n_ref)
    print(f"== {name}: {args.targets} targets (seed {args.seed}); norm within 1.001x BasisLSQ's "
          f"on {100 * np.mean(~miss[same]):.2f} % of the {same.sum()} where both reach the "
          f"same residual; misses {miss.sum()} ({int((miss & ~unreach).sum())} reachable, "
          f"{int((miss & unreach).sum())} unreachable)")
    on_ours, on_ref = ours.pressures > lo, ref.pressures > lo
    other = (on_ours != on_ref).any(axis=1)
    subset = (on_ref <= on_ours).all(axis=1) & other
    print(f"   another set of energised inputs than BasisLSQ's: {int((miss & other).sum())} "
          f"(BasisLSQ's a subset of ours: {int((miss & subset).sum())})")
    idx = np.flatnonzero(miss & ~unreach)
    if idx.size == 0:
        return
    tw = T[idx] * solver.sqrt_w
    fixed = np.broadcast_to(solver.fixed, (idx.size, solver.n))
    P2, _, _ = solver._least_norm(tw, tw, ref.pressures[idx], fixed, np.full(idx.size, 1e-10))
    ratio = np.linalg.norm(P2, axis=1) / n_ref[idx]
    print(f"   stage 2 started at BasisLSQ's answer (reachable misses): norm / BasisLSQ's "
          f"{ratio.min():.4f} .. {ratio.max():.4f}")
    for i in idx[:args.basins]:
        count, dist_rank, norm_rank = basins(solver, T[i], n_ref[i], args.near)
        print(f"   target {i}: ours {n_ours[i] / n_ref[i]:.4f}x; {count} of the {args.near} "
              f"nearest entries end at BasisLSQ's norm; by distance ranks "
              f"{dist_rank[:6].tolist()}, by norm {norm_rank[:6].tolist()}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=600)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--basins", type=int, default=8, help="reachable misses to trace")
    ap.add_argument("--near", type=int, default=300, help="table entries tried per miss")
    ap.add_argument("--models", default="all", help="'all', 'demo' or 'lhs'")
    args = ap.parse_args()
    with threadpool_limits(1), np.errstate(all="ignore"):
        for name, path in MODELS.items():
            if args.models in ("all", name.split()[0].lower()):
                bench_model(name, path, args)


if __name__ == "__main__":
    main()
