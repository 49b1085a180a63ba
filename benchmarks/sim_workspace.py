"""Workspace, nonlinearity and speed of the default simulated rig.

    .venv/bin/python benchmarks/sim_workspace.py [--rig configs/rigs/sim.yaml] [--samples 20000]

Prints, for the noise-free quasi-static map of the sim rig over the whole pressure box
(0-500 kPa on all six muscles; ``--samples`` uniform random pressure vectors plus the 64
corners):

* the workspace of each tip: x/y/z extents (mm, tracker frame, absolute);
* the RMS and max error of the best affine least-squares fit x = K p + c (the paper's Eq. 5)
  to that map, per axis and as 3-D distance; the sim is meant to be visibly nonlinear over
  large bends (DESIGN.md section 5), so these are several millimetres or more;
* equilibria per second of scp.rig.physics.equilibrium_poses (cold start from the straight
  arm, and warm-started from a nearby solution as the simulator does during a transient);
* the cost of simulated time: a sweep-like step (command + 1.5 s of 100 Hz samples) and
  rig seconds per wall second while idle.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scp.rig import physics  # noqa: E402
from scp.rig.config import load_rig_config  # noqa: E402
from scp.rig.sim import SimParams, SimRig  # noqa: E402


def affine_errors(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Per-axis RMS and max, 3-D RMS and max of the least-squares affine fit X ~ [P 1]."""
    A = np.hstack([P, np.ones((P.shape[0], 1))])
    coef, *_ = np.linalg.lstsq(A, X, rcond=None)
    r = X - A @ coef
    d = np.linalg.norm(r, axis=1)
    return (np.sqrt((r ** 2).mean(axis=0)), np.abs(r).max(axis=0),
            float(np.sqrt((d ** 2).mean())), float(d.max()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default=str(ROOT / "configs" / "rigs" / "sim.yaml"))
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    cfg = load_rig_config(args.rig)
    params = SimParams.from_section(cfg.section, cfg.path)
    arm = params.arm
    lo, hi = cfg.p_min, cfg.p_max
    rng = np.random.default_rng(args.seed)
    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))), float)
    P = np.vstack([lo + (hi - lo) * rng.random((args.samples, 6)), corners])

    t0 = time.perf_counter()
    q, info = physics.equilibrium_configs(P, arm)
    cold = time.perf_counter() - t0
    poses = physics.poses_from_configs(q, arm)
    print(f"rig {cfg.name}: {len(P)} configurations over the box "
          f"[{lo.min():g}, {hi.max():g}] kPa; equilibrium converged: {info.converged} "
          f"({info.iterations} Newton iterations)")
    rest = physics.equilibrium_poses(np.zeros((1, 6)), arm)[0]
    bend = np.rad2deg(np.linalg.norm(q[..., 1:], axis=-1) * q[..., 0])
    print(f"largest segment bend: {bend[:, 0].max():.1f} deg (segment 1), "
          f"{bend[:, 1].max():.1f} deg (segment 2)")
    for s, name in enumerate(["tip1", "tip2"]):
        X = poses[:, s, :3]
        ext_lo, ext_hi = X.min(axis=0), X.max(axis=0)
        print(f"\n{name} workspace (mm, tracker frame; vented rest at "
              f"{', '.join(f'{v:.1f}' for v in rest[s, :3])}):")
        for i, ax in enumerate("xyz"):
            print(f"  {ax}: {ext_lo[i]:8.1f} .. {ext_hi[i]:8.1f}"
                  f"   (extent {ext_hi[i] - ext_lo[i]:6.1f})")
        rms, mx, rms3, max3 = affine_errors(P, X)
        print(f"  best affine fit (Eq. 5) over the box: RMS x/y/z "
              f"{rms[0]:.2f} / {rms[1]:.2f} / {rms[2]:.2f} mm, 3-D RMS {rms3:.2f} mm, "
              f"max 3-D {max3:.1f} mm")

    # speed: cold (from the straight arm) and warm (from a solution 5 kPa away)
    n = 4096
    Pn = P[:n]
    t0 = time.perf_counter()
    qn, _ = physics.equilibrium_configs(Pn, arm)
    cold_n = time.perf_counter() - t0
    t0 = time.perf_counter()
    physics.equilibrium_configs(np.clip(Pn + 5.0, lo, hi), arm, q0=qn)
    warm_n = time.perf_counter() - t0
    print(f"\nequilibria per second: {len(P) / cold:,.0f} (batch of {len(P)}, cold), "
          f"{n / cold_n:,.0f} (batch of {n}, cold), {n / warm_n:,.0f} (batch of {n}, warm)")

    rig = SimRig.from_config(cfg)
    steps = 200
    t0 = time.perf_counter()
    for _ in range(steps):
        rig.command(lo + (hi - lo) * rng.random(6))
        rig.read(1.5)
    step_s = (time.perf_counter() - t0) / steps
    t0 = time.perf_counter()
    rig.read(600.0)
    idle = 600.0 / (time.perf_counter() - t0)
    print(f"sim rig: {step_s * 1e3:.1f} ms wall per step (command + 1.5 s at "
          f"{rig.rate_hz:g} Hz); idle {idle:,.0f} rig seconds per wall second")


if __name__ == "__main__":
    main()
