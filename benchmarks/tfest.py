"""Speed and accuracy of scp.identify.tfest on a sweep-sized synthetic problem.

3 outputs x 6 inputs, a few hundred step segments of ~200 samples at 100 Hz, a plant like the
simulated rig: regulator dead time 44 ms and lag 50 ms, structural lag 0.15-0.3 s (what the
fit finds on `scp sweep`'s simulated transients; records settle within them), tracker noise
0.3 mm. Sweep-like excitation: monotone passes (each step raises a random subset
of the pressures), vented to zero between passes. Order chosen per output on alternate
(held-out) segments, input delay estimated.

    .venv/bin/python benchmarks/tfest.py [--segments 300] [--samples 200] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import control
import numpy as np

from scp.identify.tfest import Segment, select_order, split_alternate

DT = 0.01
DEAD = 0.044


def plant(rng: np.random.Generator, n_out: int, n_in: int) -> list[list[control.TransferFunction]]:
    gains = rng.uniform(-0.15, 0.15, (n_out, n_in))  # mm per kPa
    tau_struct = rng.uniform(0.15, 0.3, n_in)
    return [[control.tf([gains[i, j]], [0.05, 1.0]) * control.tf([1.0], [tau_struct[j], 1.0])
             for j in range(n_in)] for i in range(n_out)]


def sweep(systems, n_seg: int, n_samples: int, noise: float, rng: np.random.Generator):
    n_out, n_in = len(systems), len(systems[0])
    t = np.arange(n_samples) * DT
    steps = np.zeros((n_out, n_in, n_samples))
    on = t >= DEAD - 1e-12
    for i in range(n_out):
        for j in range(n_in):
            tt = t[on] - t[on][0]
            steps[i, j, on] = np.asarray(
                control.forced_response(systems[i][j], tt, np.ones(tt.size)).outputs).ravel()
    segs: list[list[Segment]] = [[] for _ in range(n_out)]
    u = np.zeros(n_in)
    for s in range(n_seg):
        if s % 8 == 7:
            new = np.zeros(n_in)  # vent between passes
        else:
            new = np.minimum(u + rng.uniform(20, 80, n_in) * (rng.random(n_in) < 0.5), 500.0)
            if np.all(new == u):
                new[s % n_in] = min(u[s % n_in] + 50.0, 500.0) if u[s % n_in] < 500 else 0.0
        du = new - u
        for i in range(n_out):
            y0 = 20.0 * i + rng.normal()
            y = y0 + du @ steps[i] + noise * rng.standard_normal(n_samples)
            segs[i].append(Segment(t=t, u=np.tile(new, (n_samples, 1)), y=y, u0=u, y0=y0,
                                   name=f"seg{s}"))
        u = new
    return segs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--segments", type=int, default=300)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=0.3)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    systems = plant(rng, 3, 6)
    segs = sweep(systems, args.segments, args.samples, args.noise, rng)
    total = 0.0
    for i, name in enumerate(["x", "y", "z"]):
        train, val = split_alternate(segs[i])
        t0 = time.perf_counter()
        model, scores = select_order(train, val, delay="estimate", output_name=name)
        dt = time.perf_counter() - t0
        total += dt
        true_dc = np.array([control.dcgain(g) for g in systems[i]])
        err = np.max(np.abs(model.dc_gains - true_dc))
        print(f"{name}: {dt:5.2f} s  orders 1-3 val fit "
              + " ".join(f"{o}:{f:.2f}%" for o, f in scores.items())
              + f"  chosen {model.order}, delay {model.delay * 1e3:.1f} ms,"
              f" max |DC - K| {err:.4f} mm/kPa (|K| <= 0.15), shared={model.shared_denominator}")
        true_p = np.sort(np.real(control.poles(systems[i][0])))
        print(f"   G_{name}1 poles {np.round(np.sort_complex(model.poles()[0]), 2)}"
              f" (plant {np.round(true_p, 2)} and a {DEAD * 1e3:.0f} ms dead time)")
    print(f"total {total:.2f} s for 3 outputs x 6 inputs x orders 1-3, "
          f"{args.segments} segments x {args.samples} samples")


if __name__ == "__main__":
    main()
