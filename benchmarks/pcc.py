"""The pcc kind against the other kinds, by configurations: a learning curve on the simulator.

    python benchmarks/pcc.py [DATASET CALIBRATION] [--sizes 50,100,200,1024]
                             [--kinds pcc,gp,basis] [--segments 'p1,p2,p3;p4,p5,p6']

A kind may carry identify options after colons, ``NAME=VALUE`` as ``scp identify --NAME
VALUE`` takes them (underscores for dashes): ``--kinds
pcc,pcc:correction=2:correction_knots=9,gp+pcc:correction=2:correction_knots=9``.

DATASET is a sweep of the simulated rig (e.g. ``make sweep PLAN=configs/sweeps/lhs.yaml``),
CALIBRATION its calibration (default: out/lhs/, which `make sweep OUT=out/lhs
PLAN=configs/sweeps/lhs.yaml` makes). For each size N the first N configurations are identified with
each kind through ``scp.identify`` (the same code ``scp identify --kind K`` runs), and the
model is compared with the simulator's noise-free equilibrium (zeroed by the calibration, as
``scp validate``'s "truth" is) at 2,000 uniform random pressure vectors over the input box:
the forward 3-D RMS and median error in mm, the CV median the model reports, and the CPU
seconds identify took. The forward error is the model's own; ``scp validate`` measures the
open loop through the solver (see docs/pcc.md for both, measured).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import scp  # noqa: E402
from scp.identify.dataset import dataset_from_frame, load_dataset  # noqa: E402


def truth_error(model, rig, zero: np.ndarray, lo, hi, n: int = 2000) -> np.ndarray:
    P = np.random.default_rng(5).uniform(lo, hi, (n, len(lo)))
    truth = rig.equilibrium(P)[:, -1, :3] - zero
    return np.linalg.norm(model.predict(P) - truth, axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", default=str(ROOT / "out/lhs/dataset.parquet"))
    ap.add_argument("calibration", nargs="?", default=str(ROOT / "out/lhs/calibration.yaml"))
    ap.add_argument("--rig", default=str(ROOT / "configs/rigs/sim.yaml"))
    ap.add_argument("--sizes", default="50,100,200,1024")
    ap.add_argument("--kinds", default="pcc,gp,basis")
    ap.add_argument("--segments", default="p1,p2,p3;p4,p5,p6")
    args = ap.parse_args()
    if not Path(args.dataset).exists() or not Path(args.calibration).exists():
        print(f"benchmarks/pcc.py: no sweep at {args.dataset}; make one with "
              "`make sweep OUT=out/lhs PLAN=configs/sweeps/lhs.yaml` (about 3 min of CPU)")
        return
    from scp.calibration import load_calibration
    from scp.rig.config import load_rig_config
    from scp.rig.sim import SimRig

    ds = load_dataset(args.dataset)
    cal = load_calibration(args.calibration)
    rig = SimRig.from_config(load_rig_config(args.rig))
    zero = np.asarray(cal.mean)[cal.sensor_index(ds.meta["tip_sensor"]), :3]
    lo = np.array([c.min for c in ds.inputs])
    hi = np.array([c.max for c in ds.inputs])
    print(f"{'N':>5} {'kind':>8} {'fwd RMS':>8} {'fwd med':>8} {'CV med':>8} {'CPU s':>7}")
    kinds = [spec.split(":") for spec in args.kinds.split(",")]
    for n in (int(s) for s in args.sizes.split(",")):
        sub = dataset_from_frame(ds.frame.iloc[:n].reset_index(drop=True), ds.meta,
                                 f"{args.dataset}[:{n}]")
        for kind, *given in kinds:
            label = ":".join([kind, *given])
            opts = {"segments": args.segments} if kind in ("pcc", "gp+pcc") else {}
            opts.update(o.split("=", 1) for o in given)
            name = kind
            if kind == "gp+pcc":
                name, opts = "gp", {**opts, "gp_mean": "pcc"}
            t0 = time.process_time()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    fit = scp.identify(sub, kind=name, options=opts)
                except scp.InputError as exc:
                    print(f"{n:>5} {label:>8}  not fitted: {exc}")
                    continue
            cpu = time.process_time() - t0
            err = truth_error(fit.model, rig, zero, lo, hi)
            cv = fit.model.extra.get("position_error", {}).get("cross_validated", {})
            print(f"{n:>5} {label:>8} {np.sqrt(np.mean(err**2)):8.2f} {np.median(err):8.2f} "
                  f"{cv.get('median', float('nan')):8.2f} {cpu:7.1f}", flush=True)


if __name__ == "__main__":
    main()
