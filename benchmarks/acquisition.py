"""Validated accuracy against rig time for ways to choose a sweep, on the simulated arm.

    python benchmarks/acquisition.py [--kind auto] [--n0 100] [--n1 100] [--lhs 200]
                                     [--targets 100] [--repeats 3] [--reference 0] [--seed 1]

One run, in-process, on configs/rigs/sim.yaml (every stage through the scp API, the code the
commands run): one calibration, then per strategy its sweeps (``scp.sweep``, ``--repeats``
trials per configuration), ``scp.identify`` (``--kind``) of everything it measured, and
``scp.validate`` of the model on the same ``--targets`` targets (the simulator's noise-free
tip at uniform random pressures, zeroed by the calibration: reachable by construction):

- ``lhs``: one Latin hypercube of ``--lhs`` configurations (as configs/sweeps/lhs.yaml);
- ``grid``: the demo plan's grid (configs/sweeps/demo.yaml: 0/250/500 kPa, the regular 1/3
  fraction of 3^6, 243 configurations);
- ``adaptive``: ``--n0`` space-filling (scrambled Sobol, ``scp plan --space-filling``), a
  model, then ``--n1`` where that model is least sure where its solver goes for workspace
  targets (``scp plan --from M --dataset D --n``, its default pool), a model of both
  datasets (``scp identify d0 d1``); ``adaptive-box`` the same from a Sobol pool over the box
  (``--pool-from box``), ``adaptive-mix`` with a quarter of the ``--n1`` from the box
  (``--box-share 0.25``), ``adaptive-ws1`` / ``adaptive-ws2`` with 1 or 2 candidates per
  workspace target instead of 4 (the API's ``per_target``). They share the first stage (its
  sweep, model and CPU seconds) and the second sweep's simulator noise;
- ``task-aware``: ``--n0`` space-filling, then ``--n1`` around the pressures the first model
  needs for the validation targets themselves (``scp plan --from M --targets T``);
- ``lhs-<N>`` with ``--reference N``: a larger LHS for the accuracy it buys (the issue's
  1,024).

Printed per strategy: configurations, rig time (the sweeps' simulated seconds), the 3-D RMS
and median of the validated error over the targets the model reaches, how many it does not
(measured at their closest point) and the RMS over all the targets, the model's CV median,
and the CPU seconds of the strategy.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import scp  # noqa: E402
from scp.acquire import design as dz  # noqa: E402
from scp.artefacts import write_yaml  # noqa: E402

RIG = ROOT / "configs" / "rigs" / "sim.yaml"
GRID = ROOT / "configs" / "sweeps" / "demo.yaml"
#: the two-stage strategies: their second stage, ``scp plan --from --n`` (``most_uncertain``'s
#: options: ``adaptive`` is the command's default, the pool where the solver goes for
#: workspace targets) or ``scp plan --targets`` on the validation targets
SECOND_STAGE = {"adaptive": {},
                "adaptive-box": {"pool_from": "box"},
                "adaptive-mix": {"pool_from": "workspace", "box_share": 0.25},
                "adaptive-ws1": {"pool_from": "workspace", "per_target": 1},
                "adaptive-ws2": {"pool_from": "workspace", "per_target": 2},
                "task-aware": "targets"}


class Bench:
    def __init__(self, folder: Path, args: argparse.Namespace) -> None:
        from scp.rig.config import load_rig_config

        self.dir, self.args = folder, args
        self.cfg = load_rig_config(RIG)
        self.lo, self.hi = self.cfg.p_min, self.cfg.p_max
        self.cal_path = folder / "calibration.yaml"
        with scp.open_rig(RIG, seed=args.seed) as rig:
            scp.calibrate(rig).save(self.cal_path)
        self.cal = scp.load_calibration(self.cal_path)
        self.targets = self._targets(args.targets)
        self._first: dict = {}

    def _targets(self, n: int) -> np.ndarray:
        from scp.rig.sim import SimRig

        rig = SimRig.from_config(self.cfg)
        P = np.random.default_rng(12345).uniform(self.lo, self.hi, (n, len(self.lo)))
        zero = self.cal.mean[-1, :3]
        return rig.equilibrium(P)[:, -1, :3] - zero

    # ------------------------------------------------------------ stages
    def plan(self, des: dz.Design, name: str) -> Path:
        ordered, _ = dz.in_pass_order(des)
        body = dz.plan_document(ordered, self.cfg.actuators, name=name,
                                repeats=self.args.repeats, seed=self.args.seed)
        path = self.dir / f"{name}.yaml"
        write_yaml(path, "plan", body)
        return path

    def sweep(self, plan: Path, name: str, noise: str | None = None) -> tuple[Path, float]:
        import zlib

        out = self.dir / f"{name}.parquet"
        # the simulator's noise per sweep name (or ``noise``): a strategy measures the same
        # whichever others run beside it
        key = (noise or name).encode()
        res = scp.sweep(RIG, self.cal_path, scp.load_plan(plan), out,
                        seed=self.args.seed + zlib.crc32(key) % 100_000)
        return out, float(res.summary["rig_time_s"])

    def identify(self, datasets: list[Path]) -> tuple[object, float, int]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            opts = {"gp_mean": self.args.gp_mean} if self.args.gp_mean else {}
            opts.update(self.args.option)
            fit = scp.identify(datasets[0] if len(datasets) == 1 else datasets,
                               kind=self.args.kind, options=opts)
        cv = fit.model.extra.get("position_error", {}).get("cross_validated", {})
        return fit.model, float(cv.get("median", float("nan"))), fit.data.n_configurations

    def validate(self, model: object) -> dict:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # a target the model cannot reach is measured at its closest point: the RMS over
            # all of them does not flatter a model whose workspace shrank
            res = scp.validate(RIG, self.cal, model, self.targets, seed=self.args.seed,
                               closest=True)
        s = res.summary
        parts = [s[k] for k in ("error", "unreachable_error") if s.get(k, {}).get("count")]
        rms_all = math.sqrt(sum(p["count"] * p["3d"]["rms"] ** 2 for p in parts)
                            / sum(p["count"] for p in parts))
        return {"rms": s["error"]["3d"]["rms"], "median": s["error"]["3d"]["median"],
                "unreachable": s["unreachable"], "rms_all": rms_all}

    # ------------------------------------------------------------ strategies
    def fixed(self, name: str, plan: Path) -> dict:
        d, rig_s = self.sweep(plan, name)
        model, cv, n = self.identify([d])
        return {"configurations": n, "rig_s": rig_s, "cv_median": cv,
                "kind": model.kind, **self.validate(model)}

    def first_stage(self, name: str) -> tuple[Path, float, object, float]:
        """``--n0`` Sobol configurations and their model, swept once per name (the adaptive
        variants share theirs, so they differ only in the second stage)."""
        if name not in self._first:
            a, t0 = self.args, time.process_time()
            plan = self.plan(dz.space_filling(self.lo, self.hi, a.n0, a.seed), f"{name}-0")
            d0, r0 = self.sweep(plan, f"{name}-0")
            self._first[name] = (d0, r0, self.identify([d0])[0], time.process_time() - t0)
            return self._first[name][:3] + (0.0,)
        return self._first[name]   # its CPU seconds count for every strategy that uses it

    def two_stage(self, name: str, second: str | dict) -> dict:
        a = self.args
        first = "task" if second == "targets" else "adaptive"
        d0, r0, m0, cpu0 = self.first_stage(first)
        box = self._model_box(m0)
        known = scp.load_dataset(d0).P
        if second == "targets":
            des = dz.task_aware(m0, self.targets, *box, a.n1, a.seed, known=known)
        else:
            des = dz.most_uncertain(m0, *box, a.n1, a.seed, known=known, **second)
        # the simulator's noise of the second sweep is the first stage's (not the
        # strategy's): the variants compare on the same noise
        d1, r1 = self.sweep(self.plan(des, f"{name}-1"), f"{name}-1", noise=f"{first}-1")
        model, cv, n = self.identify([d0, d1])
        return {"configurations": n, "rig_s": r0 + r1, "cv_median": cv, "cpu_shared": cpu0,
                "kind": model.kind, **self.validate(model)}

    def _model_box(self, model: object) -> tuple[np.ndarray, np.ndarray]:
        from scp.validate import check_model_fits_rig

        return check_model_fits_rig(model, self.cfg.actuators, self.lo, self.hi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", default="auto")
    ap.add_argument("--gp-mean", default=None,
                    help="the GP's mean kinds (default: every kind that applies; the README's "
                         "gp column: affine,basis)")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    type=lambda kv: tuple(kv.split("=", 1)),
                    help="an identify option for every model, e.g. correction=2 "
                         "(repeatable)")
    ap.add_argument("--n0", type=int, default=100)
    ap.add_argument("--n1", type=int, default=100)
    ap.add_argument("--lhs", type=int, default=200)
    ap.add_argument("--targets", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reference", type=int, default=0,
                    help="also an LHS of this many configurations (0: none)")
    ap.add_argument("--strategies", default="lhs,grid,adaptive,adaptive-box,task-aware",
                    help=f"comma-separated: lhs, grid, {', '.join(SECOND_STAGE)}")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", default=None, help="keep the artefacts in this folder")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="scp-acquisition-") as tmp:
        folder = Path(args.keep) if args.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        bench = Bench(folder, args)
        print(f"simulated arm ({RIG.name}), kind {args.kind}, {args.repeats} repeats per "
              f"configuration, validated on {args.targets} targets (the same for every "
              f"strategy)")
        print(f"{'strategy':>16} {'configs':>7} {'rig time':>9} {'RMS mm':>7} {'median':>7} "
              f"{'unreach':>7} {'RMS all':>7} {'CV med':>7} {'kind':>6} {'CPU s':>6}")
        for name in args.strategies.split(","):
            t0 = time.process_time()
            if name == "lhs":
                des = dz.space_filling(bench.lo, bench.hi, args.lhs, args.seed, "lhs", 5.0)
                row = bench.fixed(f"lhs-{args.lhs}", bench.plan(des, f"lhs-{args.lhs}"))
            elif name == "grid":
                row = bench.fixed("grid", _grid_plan(folder, args.repeats))
            elif name in SECOND_STAGE:
                row = bench.two_stage(name, SECOND_STAGE[name])
            else:
                raise SystemExit(f"unknown strategy {name!r}")
            _print(name if name != "lhs" else f"lhs {args.lhs}", row,
                   time.process_time() - t0)
        if args.reference:
            t0 = time.process_time()
            des = dz.space_filling(bench.lo, bench.hi, args.reference, args.seed, "lhs", 5.0)
            name = f"lhs-{args.reference}"
            row = bench.fixed(name, bench.plan(des, name))
            _print(f"lhs {args.reference}", row, time.process_time() - t0)


def _grid_plan(folder: Path, repeats: int) -> Path:
    text = GRID.read_text()
    assert "\nrepeats: 3\n" in text
    path = folder / "grid.yaml"
    path.write_text(text.replace("\nrepeats: 3\n", f"\nrepeats: {repeats}\n"))
    return path


def _print(name: str, r: dict, cpu: float) -> None:
    from scp.acquire.plan import format_duration

    print(f"{name:>16} {r['configurations']:>7} {format_duration(r['rig_s']):>9} "
          f"{r['rms']:7.2f} {r['median']:7.2f} {r['unreachable']:>7} {r['rms_all']:7.2f} "
          f"{r['cv_median']:7.2f} "
          f"{r['kind']:>6} {cpu + r.get('cpu_shared', 0.0):6.0f}", flush=True)


if __name__ == "__main__":
    main()
