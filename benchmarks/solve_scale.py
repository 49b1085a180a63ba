"""`scp solve --targets` and `scp workspace` at scale (issue 24 parts 2-4): wall time and
peak memory of the streamed solve at two sizes, `--scheduler local:N` against the serial
run, and the workspace of ``--samples`` samples serial and on local:N, in one run.

Targets: the demo basis model's images of uniform random pressures (benchmarks/models/
demo-quadratic.yaml), every fifth moved 60 mm (mostly unreachable: the slower case), as a
Parquet file made here. Each run is `/usr/bin/time -v scp solve --model M --targets T -o
S.parquet` in a fresh process; printed: wall (s), max RSS (MiB; for the Dask run, the
largest single process: GNU time reports the maximum over the waited-for process tree),
the ratios (memory of the large run over the small one; serial wall over Dask wall), and
whether the Dask table equals the serial one row for row.

    .venv/bin/python benchmarks/solve_scale.py [--small 10000] [--large 100000] \\
        [--workers 2] [--far 5] [--samples 1000000] [--skip-dask]

The closing figures of issue 24 used --small 1000000 --large 10000000 (see README.md,
"At scale").
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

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


def timed(args: list[str]) -> tuple[float, float]:
    """(wall s, max RSS MiB) of one command under /usr/bin/time -v."""
    r = subprocess.run(["/usr/bin/time", "-v", *args], capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"failed: {' '.join(args)}\n{r.stderr[-2000:]}")
    wall = re.search(r"Elapsed \(wall clock\) time.*: (?:(\d+):)?(\d+):([\d.]+)", r.stderr)
    h, m, s = (float(x) if x else 0.0 for x in wall.groups())
    rss = float(re.search(r"Maximum resident set size \(kbytes\): (\d+)", r.stderr).group(1))
    return 3600 * h + 60 * m + s, rss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", type=int, default=10_000)
    ap.add_argument("--large", type=int, default=100_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--far", type=int, default=5, help="every FAR-th target moved 60 mm")
    ap.add_argument("--samples", type=int, default=1_000_000, help="workspace samples")
    ap.add_argument("--skip-dask", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        rows = {}
        for n in (a.small, a.large):
            src = d / f"t{n}.parquet"
            make_targets(src, n, a.far)
            rows[n] = timed([str(SCP), "solve", "--model", str(MODEL), "--targets", str(src),
                             "-o", str(d / f"s{n}.parquet")])
            print(f"serial {n:>10} targets: wall {rows[n][0]:8.1f} s "
                  f"({1e6 * rows[n][0] / n:.0f} us a target), max RSS {rows[n][1]:7.1f} MiB",
                  flush=True)
        print(f"max RSS {a.large} / {a.small} targets: {rows[a.large][1] / rows[a.small][1]:.2f}x"
              f" for {a.large / a.small:.0f}x the targets")
        ws = [str(SCP), "workspace", "--model", str(MODEL), "--samples", str(a.samples),
              "--seed", "1", "--no-plot", "-o"]
        w_serial = timed([*ws, str(d / "ws.parquet")])
        print(f"workspace {a.samples} samples serial: wall {w_serial[0]:.1f} s, "
              f"max RSS {w_serial[1]:.1f} MiB", flush=True)
        if a.skip_dask:
            return
        w_dask = timed([*ws, str(d / "ws-dask.parquet"), "--scheduler", f"local:{a.workers}"])
        from scp.artefacts import read_parquet

        same = read_parquet(d / "ws.parquet", "workspace")[0].equals(
            read_parquet(d / "ws-dask.parquet", "workspace")[0])
        print(f"workspace local:{a.workers}: wall {w_dask[0]:.1f} s; serial / local:"
              f"{a.workers} {w_serial[0] / w_dask[0]:.2f}x; tables identical: {same}",
              flush=True)
        src = d / f"t{a.small}.parquet"
        out = d / "dask.parquet"
        wall, rss = timed([str(SCP), "solve", "--model", str(MODEL), "--targets", str(src),
                           "-o", str(out), "--scheduler", f"local:{a.workers}"])
        print(f"local:{a.workers} {a.small:>9} targets: wall {wall:8.1f} s, "
              f"max RSS {rss:7.1f} MiB (largest process)")
        same = read_parquet(out, "solutions")[0].equals(
            read_parquet(d / f"s{a.small}.parquet", "solutions")[0])
        print(f"serial / local:{a.workers} wall: {rows[a.small][0] / wall:.2f}x; "
              f"tables identical row for row: {same}")


if __name__ == "__main__":
    main()
