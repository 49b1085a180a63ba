"""The pcc correction's joint fit: Levenberg-Marquardt on the normal equations against scipy's
trust-region reflective, from the same start with the same evaluation budget.

    python benchmarks/levmar.py [DATASET] [--n 1024] [--nfev 150] [--segments 'p1,p2,p3;...']

Without DATASET (or if it is missing) the data are the synthetic three-segment tendon arm of
tests/test_pcc.py (300 configurations). The spring model is fitted once (scipy, as
``scp identify`` does, under the correction's prior weight ``CORRECTION_PRIOR``); from it,
with the correction's parameters zero (degree 2, 9 knots), each solver minimises the same
penalised cost of scp/models/pcc.py for at most ``--nfev`` residual evaluations. Printed:
each solver's CPU seconds, evaluations, final cost and fit RMS, and the ratios LM / trf (CPU
and cost) measured in this run. The machine is shared and
noisy: compare the ratios, not the seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from scp.models import levmar, pcc  # noqa: E402
from scp.models import pcc_actuation as act  # noqa: E402


def data(args: argparse.Namespace):
    if args.dataset and Path(args.dataset).exists():
        from scp.identify.dataset import load_dataset

        ds = load_dataset(args.dataset)
        names = [c.name for c in ds.inputs]
        seg = pcc.segment_indices(pcc.parse_segments(args.segments), names, "--segments")
        P, Y = np.asarray(ds.P)[:args.n], np.asarray(ds.Y)[:args.n]
        lo = np.array([c.min for c in ds.inputs])
        hi = np.array([c.max for c in ds.inputs])
        return f"{args.dataset}[:{len(P)}]", P, Y, seg, lo, hi
    from test_pcc import _synthetic_tendon_arm

    U, Y = _synthetic_tendon_arm(300, 4, np.array([3.0, 0, 0]))
    return ("synthetic tendon arm (300)", U, Y, ((0, 1), (2, 3), (4, 5)),
            np.full(6, -100.0), np.full(6, 100.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--nfev", type=int, default=pcc.CORRECTION_NFEV)
    ap.add_argument("--segments", default="p1,p2,p3;p4,p5,p6")
    args = ap.parse_args()
    from scipy.optimize import least_squares

    from scp.models.lsq import single_threaded_blas

    name, P, Y, seg, lo, hi = data(args)
    spring = pcc.fit(P, Y, seg, lo, hi, prior=pcc.CORRECTION_PRIOR)
    geometry = pcc.initial_geometry(spring.structure, P, Y)
    layout = act.SpringLayout(pcc.structure_for(seg, lo, hi, geometry[2],
                                                correction=pcc.DEFAULT_CORRECTION))
    cost = pcc.PenalisedCost(layout, P, Y, spring.base_R, geometry[2], pcc.CORRECTION_PRIOR)
    theta0 = cost.inside(np.concatenate([spring.theta,
                                         np.zeros(layout.size - spring.theta.size)]))
    lb, ub, residuals, jac = cost.lb, cost.ub, cost.residuals, cost.jacobian
    print(f"{name}: {layout.size} parameters, {cost.yr.size + len(cost.pi)} residuals, "
          f"at most {args.nfev} evaluations from the spring fit (cost "
          f"{0.5 * float(residuals(theta0) @ residuals(theta0)):.1f})")
    rows = {}
    with single_threaded_blas(), np.errstate(over="ignore", invalid="ignore"):
        for solver in ("trf", "lm"):
            t0 = time.process_time()
            if solver == "trf":
                sol = least_squares(residuals, theta0, jac=jac, bounds=(lb, ub),
                                    x_scale="jac", max_nfev=args.nfev, method="trf")
            else:
                sol = levmar.levenberg_marquardt(residuals, jac, theta0, lb, ub,
                                                 max_nfev=args.nfev)
            cpu = time.process_time() - t0
            fit_rms = float(np.sqrt(np.mean(np.sum(
                (act.predict(layout, sol.x, P, spring.base_R) - Y) ** 2, axis=1))))
            rows[solver] = (cpu, float(sol.cost))
            print(f"  {solver:4s} {cpu:7.1f} CPU s  {sol.nfev:4d} evaluations  cost "
                  f"{sol.cost:10.1f}  fit RMS {fit_rms:.3f} mm")
    print(f"  LM / trf: CPU {rows['lm'][0] / rows['trf'][0]:.2f} x, "
          f"cost {rows['lm'][1] / rows['trf'][1]:.2f} x")


if __name__ == "__main__":
    main()
