"""The model kinds against each other (issue 14's figures), measured in the same run.

    python benchmarks/models.py [--demo out/demo] [--lhs out/lhs] [--asl datasets/asl-trunk]
                                [--targets 100] [--quick]

For each simulator folder that holds ``dataset.parquet`` and ``calibration.yaml`` (made by
``scp calibrate`` and ``scp sweep`` with configs/sweeps/demo.yaml or lhs.yaml, see the
Makefile), it identifies the basis model (``--kind basis --basis auto``, the peer: what
``make demo`` wrote before) and ``--kind auto`` (affine, basis and gp compared on the same
folds), times both (wall and CPU seconds), validates both open loop on the simulated rig
(``--targets`` random reachable targets, seed 1, as ``scp validate --random 100 --seed 1``)
and prints the validated 3-D RMS, the ratio auto / basis, the share of errors within
2 predicted sigma and how many solutions extrapolate. For the ASL trunk it prints the 5-fold
CV median 3-D tip error of each kind from the ``identification.selection`` table. Goals
(issue 14): LHS <= 2.0 mm, demo <= 5.0 mm, ASL <= 24 mm, coverage 90-98 %, identify on LHS
< 60 s. ``--quick`` skips the rig validation. Folders that are missing are skipped with a note.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from scp.identify.stage import identify  # noqa: E402
from scp.validate import RandomTargets, validate  # noqa: E402


def timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def sim_row(folder: Path, n_targets: int, quick: bool) -> None:
    ds, cal = folder / "dataset.parquet", folder / "calibration.yaml"
    if not (ds.exists() and cal.exists()):
        print(f"{folder}: no dataset.parquet/calibration.yaml, skipped")
        return
    res = {}
    for label, kw in (("basis", {"basis": "auto", "kind": "basis"}), ("auto", {"kind": "auto"})):
        fit, wall, cpu = timed(lambda kw=kw: identify(ds, **kw))
        m = fit.model
        cv = m.extra["position_error"]["cross_validated"]
        line = (f"{folder.name:>5} {label:>5}: kind {m.kind:<6} CV RMS {cv['rms']:6.2f} mm, "
                f"median {cv['median']:6.2f} mm; identify {wall:6.1f} s wall, {cpu:5.1f} s CPU")
        if not quick:
            v = validate("configs/rigs/sim.yaml", cal, m, RandomTargets(n_targets, 1), seed=1)
            s = v.summary
            res[label] = s["error"]["3d"]["rms"]
            unc = s.get("uncertainty", {})
            line += (f"; validated RMS {res[label]:6.2f} mm, within 2 sigma "
                     f"{100 * unc.get('within_2sigma', float('nan')):5.1f} %, "
                     f"extrapolating {s.get('extrapolating', 0)}")
        print(line, flush=True)
    if len(res) == 2:
        ratio = res["auto"] / res["basis"]
        print(f"{folder.name:>5} ratio auto / basis validated RMS: {ratio:.2f}")


def asl_row(folder: Path) -> None:
    ds = folder / "dataset.parquet"
    if not ds.exists():
        print(f"{folder}: no dataset.parquet, skipped")
        return
    fit, wall, cpu = timed(lambda: identify(ds, kind="auto"))
    sel = fit.model.extra["identification"]["selection"]
    for c in sel["candidates"]:
        print(f"  asl {c['kind']:>6} {c.get('kernel') or '':>8}: CV RMS {c['cv_rms']:6.2f} mm, "
              f"median {c['cv_median']:6.2f} mm" + ("  <- chosen" if c["chosen"] else ""))
    aff = next(c for c in sel["candidates"] if c["kind"] == "affine")
    best = next(c for c in sel["candidates"] if c["chosen"])
    print(f"  asl chosen / Eq. 5 CV median: {best['cv_median'] / aff['cv_median']:.2f}; "
          f"identify {wall:.1f} s wall, {cpu:.1f} s CPU")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", default="out/demo")
    ap.add_argument("--lhs", default="out/lhs")
    ap.add_argument("--asl", default="datasets/asl-trunk")
    ap.add_argument("--targets", type=int, default=100)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    os.chdir(ROOT)
    asl_row(Path(a.asl))
    for folder in (a.demo, a.lhs):
        sim_row(Path(folder), a.targets, a.quick)


if __name__ == "__main__":
    main()
