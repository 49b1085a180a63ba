"""Solving a basis model (x = K phi(p) + c): scp's BasisLSQ against plain scipy, same run.

The model is identified the way ``scp identify --basis auto`` does it, from the simulated
arm's noise-free equilibria at 1024 Latin-hypercube pressure vectors (degree and threshold
chosen by cross-validation). Targets: the model's image of uniform random pressures (all
reachable). Peers, timed on the same targets:

* ``least_squares`` (trf, bounds, analytic Jacobian) from the box centre: one start;
* the same from 10 random starts, keeping the best.

Printed per solver: median and 90th-percentile time per target, the share of targets solved
to a residual below 1e-6 mm, the median ||p|| of the answers (scp returns the least-norm
minimiser; the peers return whichever minimiser they reach), and the time ratio to scp.

    .venv/bin/python benchmarks/solve_basis.py [--targets 200] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import qmc

from scp.identify.affine import fit_basis, select_basis
from scp.model import Channel, Model
from scp.rig import physics
from scp.solve.nonlinear import BasisLSQ

NAMES = [f"p{i}" for i in range(1, 7)]


def identified_model() -> Model:
    P = np.round(qmc.LatinHypercube(d=6, seed=np.random.default_rng(0)).random(1024) * 100) * 5
    Y = physics.equilibrium_poses(P)[:, 1, :3]
    basis, _ = select_basis(P, Y, NAMES, 0.0, 500.0)
    fit = fit_basis(P, Y, basis)
    inputs = [Channel(n, "kPa", 0.0, 500.0) for n in NAMES]
    outputs = [Channel(n, "mm") for n in ("x", "y", "z")]
    return Model(inputs, outputs, fit.gain, fit.offset, basis=basis)


def peer(model: Model, t: np.ndarray, starts: np.ndarray) -> np.ndarray:
    best, best_c = None, np.inf
    for x0 in starts:
        res = least_squares(lambda p: model.predict(p) - t, x0,
                            jac=lambda p: model.jacobian(p), bounds=(0.0, 500.0),
                            method="trf", ftol=1e-12, xtol=1e-12, gtol=1e-12)
        c = float(np.sum(res.fun ** 2))
        if c < best_c:
            best, best_c = res.x, c
    return best


def run(name: str, fn, model: Model, targets: np.ndarray) -> dict:
    times, ok, norms = [], [], []
    for t in targets:
        t0 = time.perf_counter()
        p = fn(t)
        times.append(time.perf_counter() - t0)
        ok.append(np.linalg.norm(model.predict(p) - t) < 1e-6)
        norms.append(np.linalg.norm(p))
    out = {"name": name, "median_ms": 1e3 * np.median(times), "p90_ms": 1e3 * np.percentile(
        times, 90), "solved": float(np.mean(ok)), "median_norm": float(np.median(norms))}
    print(f"{name:34s} {out['median_ms']:8.2f} ms  p90 {out['p90_ms']:8.2f} ms  "
          f"solved {100 * out['solved']:5.1f} %  median ||p|| {out['median_norm']:7.1f} kPa")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    model = identified_model()
    b = model.basis
    print(f"model: degree {b.degree}, threshold {b.threshold[0]:g} kPa, {b.n_features} "
          f"features; {args.targets} reachable targets")
    rng = np.random.default_rng(args.seed)
    targets = model.predict(rng.uniform(0, 500, (args.targets, 6)))
    solver = BasisLSQ(model, model.p_min, model.p_max)
    solver.solve(targets[0])  # scipy imported before timing
    centre = np.full((1, 6), 250.0)
    randoms = rng.uniform(0, 500, (10, 6))
    scp = run("scp BasisLSQ (least-norm)", lambda t: solver.solve(t).pressures, model, targets)
    one = run("least_squares trf, centre start", lambda t: peer(model, t, centre), model,
              targets)
    ten = run("least_squares trf, 10 random starts", lambda t: peer(model, t, randoms), model,
              targets)
    for o in (one, ten):
        print(f"ratio {o['name']} / scp: time {o['median_ms'] / scp['median_ms']:.2f}x, "
              f"solved {o['solved'] / max(scp['solved'], 1e-9):.2f}x, "
              f"||p|| {o['median_norm'] / scp['median_norm']:.2f}x")


if __name__ == "__main__":
    main()
