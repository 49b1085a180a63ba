"""Closed-loop reach on the simulated rig: the figures of issue 15.

    .venv/bin/python benchmarks/reach.py [--n 100] [--seed 1] [--compare 30] [--udp 20]
        [--model out/demo/model.yaml] [--affine out/demo/model-affine.yaml]
        [--calibration out/demo/calibration.yaml] [--only demo,affine,methods,...]

Needs the demo artefacts (``make identify`` and ``scp identify ... --basis affine``; see
docs/reach.md). Targets are **reachable by the arm**: the simulator's noise-free loading-
branch tip position (``SimRig.equilibrium``) for ``--n`` uniform random pressure vectors in
the rig's limits, relative to the noise-free zero pose (seeded by ``--seed``). Every run goes
through the library API (:func:`scp.reach.reach` on a GuardedRig from ``open_rig``), seeded.
Sections (``--only``):

* ``hysteresis``: what a direct downward move costs on the simulator (the decision between
  venting and moving monotonically, docs/reach.md);
* ``demo`` / ``affine``: the acceptance figures for the demo basis model and the affine
  Eq. 5 model (measured error median/max, noise-free truth RMS, median corrections, rig
  seconds per target, the targets that did not converge and why);
* ``distortion``: the demo run again with the tracker's field distortion set to zero, which
  separates the distortion from the rest of the truth error;
* ``methods``: broyden against shift, and monotone against vent, on ``--compare`` targets
  (rig seconds per target, converged);
* ``udp``: ``--udp`` targets through ``scp reach`` over the UDP loopback rig (``scp serve``
  in a subprocess) against the same command on the direct simulator;
* ``learning``: the figures of issue 23 part 3 for ``--method broyden`` and ``--method
  local`` (the Jacobian refitted from the measured points, docs/reach.md Eq. R1), for the
  affine and the basis model (``--affine``, ``--basis-model``) and the ``make demo`` model
  (``--model``): the exact command ``scp reach --random N --seed 1 --tol 0.2`` (targets the
  *model* reaches; for each target that does not converge, how close the simulated arm can
  come to it at all), and ``--n`` targets the *arm* reaches, through the library.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scp.calibration import Calibration  # noqa: E402
from scp.model import load_model  # noqa: E402
from scp.reach import reach  # noqa: E402
from scp.rig.config import load_rig_config, open_rig  # noqa: E402
from scp.rig.sim import SimRig  # noqa: E402

SIM = ROOT / "configs" / "rigs" / "sim.yaml"
LOOPBACK = ROOT / "configs" / "rigs" / "udp-loopback.yaml"
RIG_SEED = 11


def reachable_targets(n: int, seed: int) -> np.ndarray:
    """Tip positions the simulated arm truly reaches (noise-free, relative to zero)."""
    cfg = load_rig_config(SIM)
    sim = SimRig.from_config(cfg)
    P = np.random.default_rng(seed).uniform(cfg.p_min, cfg.p_max, size=(n, len(cfg.p_min)))
    return sim.equilibrium(P)[:, -1, :3] - sim.equilibrium(np.zeros(len(cfg.p_min)))[-1, :3]


def run(model_path: Path, cal: Calibration, T: np.ndarray, **kw) -> tuple[dict, object, float]:
    overrides = kw.pop("overrides", {})
    model = load_model(model_path)
    t0 = time.perf_counter()
    with open_rig(SIM, seed=RIG_SEED, **overrides) as rig:
        res = reach(rig, cal, model, T, **kw)
    return res.summary(), res, time.perf_counter() - t0


def show(label: str, s: dict, wall: float, res) -> None:
    def f(v, fmt=".3f"):
        return "-" if v is None else format(v, fmt)

    print(f"{label}: {s['targets']} targets, {s['converged']} converged, "
          f"{s['unreachable']} unreachable; measured error median {f(s['median_mm'])} mm, "
          f"max {f(s['max_mm'])} mm, RMS {f(s['rms_mm'])} mm; truth RMS "
          f"{f(s['truth_rms_mm'])} mm (max {f(s['truth_max_mm'])}); median corrections "
          f"{f(s['median_iterations'], 'g')} (max {s['max_iterations']}); rig s per target "
          f"{f(s['rig_seconds_per_target'], '.1f')}; vents {s['vents']}; windows "
          f"re-measured {s['windows_remeasured']}; open-loop RMS {f(s['open_loop_rms_mm'])}"
          f" mm; wall {wall:.0f} s")
    print("  per-iteration RMS [mm]: " + ", ".join(f"{v:.3f}" for v in
                                                      s["per_iteration_rms_mm"]))
    conv = [t for t in res.targets if t.converged]
    if conv and res.has_truth:
        tr = np.array([t.truth for t in conv])
        me = np.array([t.measured for t in conv])
        tg = np.array([t.target for t in conv])
        print(f"  converged targets: truth RMS {np.sqrt(np.mean(np.sum((tr - tg) ** 2, 1))):.3f}"
              f" mm, tracker (measured - truth) RMS "
              f"{np.sqrt(np.mean(np.sum((me - tr) ** 2, 1))):.3f} mm")
    for t in s["not_converged"]:
        e = "-" if t["error_mm"] is None else f"{t['error_mm']:.3f} mm"
        print(f"  not converged: {t['name']} {t['status']} at {e}: {t['reason']}")


def hysteresis() -> None:
    """Truth error of a direct move to p_b against the loading-branch equilibrium at p_b,
    after reaching p_a from a vent: downward moves (unloading) and upward (loading)."""
    cfg = load_rig_config(SIM)
    sim = SimRig.from_config(cfg, seed=RIG_SEED)
    rng = np.random.default_rng(3)
    out = {"down": [], "up": []}
    for _ in range(12):
        pa = rng.uniform(100, 400, 6)
        for kind, sign in (("down", -1), ("up", 1)):
            dp = np.zeros(6)
            dp[rng.integers(6)] = sign * rng.uniform(5, 20)
            sim.command(np.zeros(6))
            sim.read(6.0)
            sim.command(pa)
            sim.read(6.0)
            sim.command(pa + dp)
            sim.read(6.0)
            err = np.linalg.norm(sim.true_pose()[-1, :3] - sim.equilibrium(pa + dp)[-1, :3])
            out[kind].append(err)
    for kind in ("down", "up"):
        a = np.array(out[kind])
        print(f"hysteresis: a direct {kind}ward move of 5-20 kPa on one muscle lands "
              f"{np.median(a):.3f} mm (median; max {a.max():.3f}) from the loading-branch "
              "equilibrium")


def udp(model_path: Path, T: np.ndarray, cal: Path, work: Path) -> None:
    """The same targets through ``scp reach`` on the direct sim and over UDP loopback."""
    import yaml

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    tfile = work / "targets.yaml"
    tfile.write_text(yaml.safe_dump({"schema": "scp.targets/1", "unit": "mm",
                                     "targets": [[float(v) for v in t] for t in T]}))

    def scp(*args: str) -> dict:
        r = subprocess.run([sys.executable, "-m", "scp.cli", *args], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=3600)
        if r.returncode not in (0, 3):
            raise SystemExit(f"scp {' '.join(args)} -> {r.returncode}: {r.stderr}")
        return json.loads(r.stdout.strip().splitlines()[-1]) if "--json" in args else {}

    t0 = time.perf_counter()
    direct = scp("reach", "--rig", str(SIM), "--calibration", str(cal), "--model",
                 str(model_path), "--targets", str(tfile), "-o", str(work / "direct.parquet"),
                 "--no-plot", "--json", "--seed", str(RIG_SEED))
    wall_d = time.perf_counter() - t0
    proc = subprocess.Popen([sys.executable, "-m", "scp.cli", "serve", "--rig", str(SIM),
                             "--listen", "127.0.0.1:0", "--speed",
                             os.environ.get("SCP_BENCH_SERVE_SPEED", "fast")], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stderr.readline()
        addr = line.split("listening on ")[1].split(",")[0]
        doc = yaml.safe_load(LOOPBACK.read_text())
        # wall-clock timeouts relaxed for a shared, loaded machine (the lab config's are for
        # a dedicated one); the protocol and the commands are unchanged
        doc["udp"].update(listen="127.0.0.1:0", gateway=addr, tracker_source=addr,
                          ack_timeout_s=1.0, retries=6, watchdog_s=5.0)
        rig = work / "udp-loopback.yaml"
        rig.write_text(yaml.safe_dump(doc, sort_keys=False))
        scp("calibrate", "--rig", str(rig), "-o", str(work / "udp-cal.yaml"))
        t0 = time.perf_counter()
        over = scp("reach", "--rig", str(rig), "--calibration", str(work / "udp-cal.yaml"),
                   "--model", str(model_path), "--targets", str(tfile),
                   "-o", str(work / "udp.parquet"), "--no-plot", "--json")
        wall_u = time.perf_counter() - t0
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
    for label, s, w in (("direct sim", direct, wall_d), ("udp loopback", over, wall_u)):
        print(f"udp check, {label}: {s['targets']} targets, {s['converged']} converged; "
              f"measured median {s['median_mm']:.3f} mm, max {s['max_mm']:.3f} mm; median "
              f"corrections {s['median_iterations']:g}; rig s per target "
              f"{s['rig_seconds_per_target']:.1f}; truth RMS {s['truth_rms_mm']}; wall {w:.0f} s")


def arm_closest(T: np.ndarray) -> np.ndarray:
    """How close the simulated arm's noise-free tip can come to each target (mm): the best
    of a bounded Gauss-Newton (batched forward differences, ``lsq_linear`` steps of at most
    50 kPa) from the 4 nearest of 20,000 random equilibria."""
    from scipy.optimize import lsq_linear

    cfg = load_rig_config(SIM)
    sim = SimRig.from_config(cfg)
    lo, hi = np.asarray(cfg.p_min, dtype=float), np.asarray(cfg.p_max, dtype=float)
    z0 = sim.equilibrium(np.zeros(len(lo)))[-1, :3]

    def f(P: np.ndarray) -> np.ndarray:
        return sim.equilibrium(P)[..., -1, :3] - z0

    P0 = np.random.default_rng(0).uniform(lo, hi, size=(20000, len(lo)))
    X0 = f(P0)
    out = []
    for x in T:
        best = np.inf
        for p in P0[np.argsort(np.linalg.norm(X0 - x, axis=1))[:4]]:
            for _ in range(40):
                h = np.where(p + 0.5 <= hi, 0.5, -0.5)
                X = f(np.vstack([p, p + np.diag(h)]))
                J = ((X[1:] - X[0]) / h[:, None]).T
                dp = lsq_linear(J, x - X[0], bounds=(np.maximum(lo - p, -50),
                                                     np.minimum(hi - p, 50))).x
                p = np.clip(p + dp, lo, hi)
                if np.max(np.abs(dp)) < 1e-3:
                    break
            best = min(best, float(np.linalg.norm(f(p) - x)))
        out.append(best)
    return np.array(out)


def learning(a: argparse.Namespace, cal: Calibration, T: np.ndarray) -> None:
    """Issue 23 part 3: broyden against local on the exact command and on arm targets."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with tempfile.TemporaryDirectory() as d:
        for label, path, n in (("affine Eq. 5", a.affine, a.random),
                               ("basis", a.basis_model, a.random),
                               ("make demo", a.model, a.demo_random)):
            if not path.exists():
                print(f"learning: {path} missing, skipped")
                continue
            for method in ("broyden", "local"):
                cmd = ["reach", "--rig", str(SIM), "--calibration", str(a.calibration),
                       "--model", str(path), "--random", str(n), "--seed", "1", "--tol", "0.2",
                       "--method", method, "-o", str(Path(d) / "r.parquet"), "--no-plot",
                       "--json"]
                r = subprocess.run([sys.executable, "-m", "scp.cli", *cmd], cwd=ROOT, env=env,
                                   capture_output=True, text=True, timeout=7200)
                if r.returncode not in (0, 3):
                    raise SystemExit(f"scp {' '.join(cmd)} -> {r.returncode}: {r.stderr}")
                s = json.loads(r.stdout)
                print(f"learning, {label}, scp {' '.join(cmd[:1] + cmd[7:-4])}: "
                      f"{s['converged']}/{s['targets']} converged, RMS {s['rms_mm']:.3f} mm, "
                      f"median {s['median_mm']:.3f} mm, median corrections "
                      f"{s['median_iterations']:g}, rig s per target "
                      f"{s['rig_seconds_per_target']:.1f}")
                bad = s["not_converged"]
                if bad:
                    import pandas as pd

                    df = pd.read_parquet(Path(d) / "r.parquet")
                    tg = df.groupby("name").first()
                    names = [t["name"] for t in bad]
                    Tb = tg.loc[names, ["target_x_mm", "target_y_mm", "target_z_mm"]].to_numpy()
                    arm = arm_closest(Tb)
                    for t, dist in zip(bad, arm, strict=True):
                        e = "-" if t["error_mm"] is None else f"{t['error_mm']:.2f} mm"
                        print(f"  {t['name']}: {t['status']} at {e}; the arm's closest "
                              f"point is {dist:.2f} mm away")
                    print(f"  not converged: {len(bad)}, of which the arm cannot come within "
                          f"the tolerance of {int(np.sum(arm > 0.2))}")
        Tn = T[: a.n]
        for label, path in (("affine Eq. 5", a.affine), ("basis", a.basis_model)):
            if not path.exists():
                continue
            for method in ("broyden", "local"):
                s, res, w = run(path, cal, Tn, method=method)
                show(f"learning, {label}, {len(Tn)} targets the arm reaches, {method}",
                     s, w, res)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--compare", type=int, default=30)
    ap.add_argument("--udp", type=int, default=20)
    ap.add_argument("--model", type=Path, default=ROOT / "out" / "demo" / "model.yaml")
    ap.add_argument("--affine", type=Path, default=ROOT / "out" / "demo" / "model-affine.yaml")
    ap.add_argument("--calibration", type=Path,
                    default=ROOT / "out" / "demo" / "calibration.yaml")
    ap.add_argument("--basis-model", type=Path,
                    default=ROOT / "out" / "demo" / "model-basis.yaml")
    ap.add_argument("--random", type=int, default=30, help="learning: scp reach --random N")
    ap.add_argument("--demo-random", type=int, default=5, help="learning: make demo's N_REACH")
    ap.add_argument("--only", default="hysteresis,demo,affine,distortion,methods,udp")
    a = ap.parse_args()
    for p in (a.model, a.calibration):
        if not p.exists():
            raise SystemExit(f"{p}: missing; build the demo artefacts first (docs/reach.md)")
    only = set(a.only.split(","))
    cal = Calibration.load(a.calibration)
    T = reachable_targets(a.n, a.seed)
    print(f"{a.n} targets the simulated arm reaches (seed {a.seed}); rig seed {RIG_SEED}; "
          f"model {a.model}, affine {a.affine}")
    if "hysteresis" in only:
        hysteresis()
    if "demo" in only:
        s, res, w = run(a.model, cal, T)
        show("demo basis model (broyden, monotone)", s, w, res)
    if "affine" in only and a.affine.exists():
        s, res, w = run(a.affine, cal, T)
        show("affine Eq. 5 model (broyden, monotone)", s, w, res)
    if "distortion" in only:
        s, res, w = run(a.model, cal, T, overrides={"tracker": {"distortion_mm": 0.0}})
        show("demo model, tracker distortion 0 (separates the 0.6 mm field distortion)",
             s, w, res)
    if "methods" in only:
        Tc = T[: a.compare]
        for method, approach in (("broyden", "monotone"), ("shift", "monotone"),
                                 ("broyden", "vent")):
            s, res, w = run(a.model, cal, Tc, method=method, approach=approach)
            show(f"compare: demo model, {method}, {approach}", s, w, res)
    if "learning" in only:
        learning(a, cal, T)
    if "udp" in only and a.udp:
        with tempfile.TemporaryDirectory() as d:
            udp(a.model, T[: a.udp], a.calibration, Path(d))


if __name__ == "__main__":
    main()
