"""`scp solve --targets` and `scp workspace` at scale (issue 24 parts 2-4): wall time and
peak memory of the streamed solve at two sizes, `--scheduler local:N` against the serial
run, and the workspace of ``--samples`` samples serial and on local:N, in one run.

Targets: the demo basis model's images of uniform random pressures (benchmarks/models/
demo-quadratic.yaml), every fifth moved 60 mm (mostly unreachable: the slower case), as a
Parquet file made here. Each run is `/usr/bin/time -v scp solve --model M --targets T -o
S.parquet` in a fresh process; printed: wall (s), CPU (user + system s of the process
tree, Dask's workers included), max RSS (MiB; for the Dask run, the largest single
process: GNU time reports the maximum over the waited-for process tree) and the load
average at its start and end (the machine is shared), the ratios (serial wall over Dask
wall and Dask CPU over serial CPU, measured back to back; memory of the large run over the
small one), and whether the Dask table equals the serial one row for row.

    .venv/bin/python benchmarks/solve_scale.py [--small 10000] [--large 100000] \\
        [--workers 2] [--far 5] [--samples 1000000] [--skip-dask]
    .venv/bin/python benchmarks/solve_scale.py --housekeeping   # Dask's own CPU, session share

The closing figures of issue 24 used --small 1000000 --large 10000000 (see README.md,
"At scale").
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "benchmarks" / "models" / "demo-quadratic.yaml"
SCP = Path(sys.executable).with_name("scp")


def make_targets(path: Path, n: int, far: int, seed: int = 24) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from scp.model import load_model

    m = load_model(MODEL)
    rng = np.random.default_rng(seed)
    schema = pa.schema([(c.column, pa.float64()) for c in m.outputs])
    with pq.ParquetWriter(path, schema) as w:
        for s in range(0, n, 10**6):
            T = m.predict(rng.uniform(m.p_min, m.p_max, (min(10**6, n - s), len(m.inputs))))
            if far:
                T[::far] += 60.0
            w.write_table(pa.table({c.column: T[:, j] for j, c in enumerate(m.outputs)},
                                   schema=schema))


def loadavg() -> str:
    """The 1-minute load average now (the machine is shared: every timing shows it)."""
    return Path("/proc/loadavg").read_text().split()[0]


def timed(args: list[str]) -> tuple[float, float, float, str]:
    """(wall s, max RSS MiB, CPU s (user + system, the process tree), load average at the
    start -> at the end) of one command under /usr/bin/time -v."""
    load = loadavg()
    r = subprocess.run(["/usr/bin/time", "-v", *args], capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"failed: {' '.join(args)}\n{r.stderr[-2000:]}")
    wall = re.search(r"Elapsed \(wall clock\) time.*: (?:(\d+):)?(\d+):([\d.]+)", r.stderr)
    h, m, s = (float(x) if x else 0.0 for x in wall.groups())
    rss = float(re.search(r"Maximum resident set size \(kbytes\): (\d+)", r.stderr).group(1))
    cpu = sum(float(re.search(rf"{k} time \(seconds\): ([\d.]+)", r.stderr).group(1))
              for k in ("User", "System"))
    return 3600 * h + 60 * m + s, rss / 1024, cpu, f"{load} -> {loadavg()}"


def line(what: str, run: tuple[float, float, float, str], n: int | None = None) -> None:
    wall, rss, cpu, load = run
    per = f" ({1e6 * cpu / n:.0f} us CPU a target)" if n else ""
    print(f"{what}: wall {wall:7.1f} s, CPU {cpu:7.1f} s{per}, max RSS {rss:6.1f} MiB "
          f"[load {load}]", flush=True)


def same_table(a: Path, b: Path, kind: str) -> bool:
    from scp.artefacts import read_parquet

    return read_parquet(a, kind)[0].equals(read_parquet(b, kind)[0])


def _busy(seconds: float) -> float:
    t = time.process_time()
    while time.process_time() - t < seconds:
        pass
    return seconds


def _spin(seconds: float, out: Any) -> None:
    t = time.perf_counter()
    while time.perf_counter() - t < seconds:
        pass
    out.put(time.process_time())


def cores_obtained(k: int, seconds: float = 8.0) -> float:
    """The cores ``k`` busy processes of this session obtain together: the kernel's
    autogroup scheduling shares the CPU between sessions, so on a busy machine two get what
    one gets (why --scheduler local:2 cannot beat serial there)."""
    import multiprocessing as mp

    out = mp.Queue()
    procs = [mp.Process(target=_spin, args=(seconds, out)) for _ in range(k)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    return sum(out.get() for _ in procs) / seconds


def housekeeping(workers: int, quiet: bool, tasks: int = 10) -> tuple[float, float]:
    """(Dask's own CPU s, wall s) beside ``tasks`` one-second busy tasks and 10 s idle on
    a LocalCluster of ``workers``: every process's CPU less the tasks', with Dask's default
    settings or scp's (scp.solve.stream.QUIET)."""
    import dask
    import psutil
    from dask.distributed import Client, LocalCluster

    from scp.solve.stream import QUIET

    with dask.config.set(QUIET if quiet else {}), \
            LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                         dashboard_address=None) as cluster, Client(cluster) as client:
        time.sleep(3)
        procs = [psutil.Process(), *psutil.Process().children(recursive=True)]
        before = sum(sum(p.cpu_times()[:2]) for p in procs)
        w0 = time.perf_counter()
        client.gather([client.submit(_busy, 1.0, pure=False) for _ in range(tasks)])
        time.sleep(10)
        wall = time.perf_counter() - w0
        return sum(sum(p.cpu_times()[:2]) for p in procs) - before - tasks, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", type=int, default=10_000)
    ap.add_argument("--large", type=int, default=100_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--far", type=int, default=5, help="every FAR-th target moved 60 mm")
    ap.add_argument("--samples", type=int, default=1_000_000, help="workspace samples")
    ap.add_argument("--skip-dask", action="store_true")
    ap.add_argument("--housekeeping", action="store_true",
                    help="only Dask's own CPU beside busy workers (default settings and scp's) "
                         "and the cores 1 and 2 busy processes of this session obtain")
    a = ap.parse_args()
    if a.housekeeping:
        for quiet in (False, True, False, True):
            load = loadavg()
            cpu, wall = housekeeping(a.workers, quiet)
            print(f"Dask's own CPU, {'scp' if quiet else 'default'} settings: {cpu:.2f} s in "
                  f"{wall:.1f} s wall ({1000 * cpu / wall:.0f} ms a second) [load {load}]",
                  flush=True)
        for k in (1, 2, 1, 2):
            load = loadavg()
            print(f"{k} busy process(es) of this session: {cores_obtained(k):.2f} cores "
                  f"obtained [load {load}]", flush=True)
        return
    solve = [str(SCP), "solve", "--model", str(MODEL), "--targets"]
    dask = ["--scheduler", f"local:{a.workers}"]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for n in (a.small, a.large):
            make_targets(d / f"t{n}.parquet", n, a.far)
        # the pairs to compare run back to back: the load of the shared machine drifts
        small = timed([*solve, str(d / f"t{a.small}.parquet"), "-o", str(d / "s.parquet")])
        line(f"solve serial  {a.small:>9} targets", small, a.small)
        if not a.skip_dask:
            dist = timed([*solve, str(d / f"t{a.small}.parquet"), "-o", str(d / "dask.parquet"),
                          *dask])
            line(f"solve local:{a.workers} {a.small:>9} targets", dist, a.small)
            print(f"  serial / local:{a.workers}: wall {small[0] / dist[0]:.2f}x, CPU "
                  f"{dist[2] / small[2]:.2f}x the serial run's; tables identical row for row: "
                  f"{same_table(d / 's.parquet', d / 'dask.parquet', 'solutions')}", flush=True)
        ws = [str(SCP), "workspace", "--model", str(MODEL), "--samples", str(a.samples),
              "--seed", "1", "-o"]
        w_serial = timed([*ws, str(d / "ws.parquet")])
        line(f"workspace serial  {a.samples} samples", w_serial)
        if not a.skip_dask:
            w_dask = timed([*ws, str(d / "ws-dask.parquet"), *dask])
            line(f"workspace local:{a.workers} {a.samples} samples", w_dask)
            print(f"  serial / local:{a.workers}: wall {w_serial[0] / w_dask[0]:.2f}x; tables "
                  f"identical: {same_table(d / 'ws.parquet', d / 'ws-dask.parquet', 'workspace')}",
                  flush=True)
        large = timed([*solve, str(d / f"t{a.large}.parquet"), "-o", str(d / "l.parquet")])
        line(f"solve serial  {a.large:>9} targets", large, a.large)
        print(f"  max RSS {a.large} / {a.small} targets: {large[1] / small[1]:.2f}x for "
              f"{a.large / a.small:.0f}x the targets")


if __name__ == "__main__":
    main()
