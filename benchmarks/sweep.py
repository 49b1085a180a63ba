"""Simulated sweep throughput, the demo plan's wall time, and the 4096 x 20 full factorial.

    .venv/bin/python benchmarks/sweep.py [--fraction 0.05] [--skip-demo]

1. Calibrates a private copy of configs/rigs/sim.yaml, then runs configs/sweeps/demo.yaml
   exactly as ``scp sweep --transients`` does (journal, progress off, dataset and transients
   written) and prints its wall and CPU time, trials per wall-second and rig time.
2. configs/sweeps/full4.yaml (4096 configurations x 20 repeats): prints the pass cover and
   the time to compute it, then runs a random sample (``--fraction`` of the passes, seeded)
   of the real schedule on the simulator through the same runner and journal, and
   extrapolates the whole sweep's wall time as mean wall per pass x number of passes (the
   passes are sampled uniformly, so this is unbiased). The sample is from repeat 0, which
   records transients, so the figure is conservative for repeats 1-19, which do not.
   Aggregation is measured for real on a journal of the full 81920 trials, built by
   replicating the sample's trial records over every configuration and repeat.

The machine is shared: the load average is printed beside the wall times, and CPU time
(process time) is printed too, since it does not depend on other processes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scp.acquire.aggregate import aggregate_trials, dataset_frame  # noqa: E402
from scp.acquire.journal import Journal  # noqa: E402
from scp.acquire.plan import format_duration, load_plan, order_passes, schedule  # noqa: E402
from scp.acquire.runner import SweepRunner, resolve_settle  # noqa: E402
from scp.acquire.session import sweep  # noqa: E402
from scp.calibration import Calibration  # noqa: E402
from scp.rig.config import load_rig_config, open_rig  # noqa: E402


def load() -> str:
    a, b, c = os.getloadavg()
    return f"load average {a:.1f} {b:.1f} {c:.1f}"


def calibrate(tmp: Path) -> tuple[Path, Path]:
    rig = tmp / "rig.yaml"
    shutil.copy(ROOT / "configs" / "rigs" / "sim.yaml", rig)
    subprocess.run([str(ROOT / ".venv" / "bin" / "scp"), "calibrate", "--rig", str(rig), "-o",
                    str(tmp / "cal.yaml")], check=True, capture_output=True)
    return rig, tmp / "cal.yaml"


def bench_demo(tmp: Path, rig: Path, cal: Path) -> None:
    plan = ROOT / "configs" / "sweeps" / "demo.yaml"
    w0, c0 = time.perf_counter(), time.process_time()
    s = sweep(str(rig), str(cal), str(plan), str(tmp / "demo.parquet"),
                  transients=str(tmp / "demo-transients.parquet")).summary
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    print(f"demo plan ({plan.name}): {s['configurations']} configurations x {s['repeats']} "
          f"repeats = {s['trials']} trials in {s['passes']} passes")
    print(f"  wall {wall:.1f} s, CPU {cpu:.1f} s ({load()})")
    print(f"  throughput {s['trials'] / wall:.1f} trials per wall-second "
          f"({s['trials'] / cpu:.1f} per CPU-second)")
    print(f"  rig time {format_duration(s['rig_time_s'])} ({s['rig_time_s'] / wall:.0f} rig-s "
          f"per wall-s); {s['trials_unsettled']} unsettled, {s['trials_dropped']} dropped, "
          f"{s['configurations_settled']}/{s['configurations']} configurations measured")


def bench_full4(tmp: Path, rig: Path, cal_path: Path, fraction: float, seed: int) -> None:
    plan = load_plan(ROOT / "configs" / "sweeps" / "full4.yaml")
    cfg = load_rig_config(rig)
    cal = Calibration.load(cal_path)
    configs = plan.configurations(cfg.actuators, cfg.p_min, cfg.p_max)
    t0 = time.perf_counter()
    passes = order_passes(configs, plan.order_method)
    t_order = time.perf_counter() - t0
    sched = schedule(passes, plan.repeats, plan.seed, plan.shuffle)
    n_trials = sum(len(p) for p in sched)
    print(f"full4: {len(configs)} configurations x {plan.repeats} repeats = {n_trials} trials; "
          f"minimum cover {len(passes)} passes per repeat (computed in {t_order:.2f} s), "
          f"{len(sched)} passes in all")
    rng = np.random.default_rng(seed)
    first = sched[: len(passes)]                      # repeat 0 (records transients)
    k = max(1, int(round(fraction * len(first))))
    sample = [first[i] for i in sorted(rng.choice(len(first), size=k, replace=False))]
    settle = resolve_settle(plan.settle, cal.std, cal.rate_hz)
    jdir = tmp / "full4.parquet.journal"
    journal = Journal.create(jdir, {"configs": configs.tolist()})
    w0, c0 = time.perf_counter(), time.process_time()
    with open_rig(cfg, seed=seed) as grig:
        runner = SweepRunner(grig, cal.zero, settle, configs, journal)
        runner.run_schedule(sample, set())
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    journal.close()
    st = runner.stats
    n_s = st.trials_done
    per_pass_wall = wall / k
    per_pass_cpu = cpu / k
    rig_per_pass = (st.trial_rig_s + st.vent_rig_s) / k
    print(f"  measured: {k} of {len(first)} passes of repeat 0 ({n_s} trials, "
          f"{100 * k / len(first):.1f} % of a repeat), wall {wall:.1f} s, CPU {cpu:.1f} s "
          f"({load()}); {n_s / wall:.1f} trials per wall-second")
    est_wall = per_pass_wall * len(sched)
    est_cpu = per_pass_cpu * len(sched)
    est_rig = rig_per_pass * len(sched)
    # aggregation of the full sweep for real: replicate the sample's records
    trials = Journal.open_existing(jdir).trials()
    lines = []
    for r in range(plan.repeats):
        for c in range(len(configs)):
            rec = dict(trials[(c + r) % len(trials)])
            rec.update(trial_id=r * len(configs) + c, config_id=c, repeat=r,
                       tr_offset=None, tr_rows=0)
            lines.append(json.dumps(rec, separators=(",", ":")))
    big = tmp / "big.journal"
    big.mkdir()
    shutil.copy(jdir / "header.json", big / "header.json")
    (big / "trials.jsonl").write_text("\n".join(lines) + "\n")
    (big / "transients.bin").write_bytes(b"")
    a0 = time.perf_counter()
    j = Journal.open_existing(big)
    agg = aggregate_trials(configs, j.trials(), len(cfg.sensors), plan.outliers)
    dataset_frame(agg, cfg.actuators, cfg.sensors)
    t_agg = time.perf_counter() - a0
    j.close()
    print(f"  aggregation of {len(lines)} journaled trials into the dataset: {t_agg:.1f} s")
    print(f"  extrapolated whole sweep: wall {format_duration(est_wall + t_agg)} "
          f"(CPU {format_duration(est_cpu + t_agg)}) for rig time {format_duration(est_rig)} "
          f"({est_rig / 3600:.0f} h on a real rig); dry-run estimate "
          f"{format_duration(_dry(plan, n_trials, len(sched)))}")


def _dry(plan, n_trials: int, n_passes: int) -> float:
    from scp.acquire.plan import estimate_rig_time

    return estimate_rig_time(n_trials, n_passes, plan)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fraction", type=float, default=0.05,
                    help="share of full4's passes (of one repeat) to run (default 0.05)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-demo", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rig, cal = calibrate(tmp)
        if not args.skip_demo:
            bench_demo(tmp, rig, cal)
        bench_full4(tmp, rig, cal, args.fraction, args.seed)


if __name__ == "__main__":
    main()
