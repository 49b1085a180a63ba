"""``scp reach`` and :func:`scp.reach.reach` on the simulated rig: convergence, unreachable
targets, the step limit, a tracker jump during a measurement, the bounds, hold, bad input.

The models are fitted here to the simulator's noise-free equilibria (an affine Eq. 5 model
and a quadratic basis model with a deliberately wrong threshold, as identify's are), so the
tests do not depend on a sweep; the loop runs on the real simulated rig through the guard.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from scp.basis import Basis
from scp.calibration import Calibration
from scp.model import load_model, save_model
from scp.reach import STATUSES, hold, reach
from scp.rig.base import Samples, ground_truth
from scp.rig.config import load_rig_config, open_rig
from scp.rig.guard import GuardedRig
from scp.rig.sim import SimRig
from scp.rig.udp import UdpRig
from tests.conftest import interruptible, run_cli

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "configs" / "rigs" / "sim.yaml"
SEED = 5


def scp(*args, check=True):
    """``scp ARGS`` as a separate process: the command's end-to-end test."""
    r = subprocess.run([sys.executable, "-m", "scp.cli", *map(str, args)], capture_output=True,
                       text=True, cwd=ROOT)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def cli(*args, check=True):
    """``scp ARGS`` in-process (policy: exit statuses, refusals, the calibration)."""
    return run_cli(*args, cwd=ROOT, check=0 if check else None)


def _model_doc(kind: str, gain: np.ndarray, offset: np.ndarray, basis: Basis | None) -> dict:
    doc = {"schema": "scp.model/1", "kind": kind,
           "inputs": [{"name": f"p{i + 1}", "unit": "kPa", "min": 0.0, "max": 500.0}
                      for i in range(6)],
           "outputs": [{"name": n, "unit": "mm"} for n in "xyz"],
           "gain": gain.tolist(), "offset": offset.tolist()}
    if basis is not None:
        doc["basis"] = basis.to_doc()
    return doc


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A calibration of the sim rig, and two models fitted to its noise-free map."""
    from scp.model import model_from_doc

    d = tmp_path_factory.mktemp("reach")
    cli("calibrate", "--rig", SIM, "--seed", SEED, "-o", d / "cal.yaml")
    sim = SimRig.from_config(load_rig_config(SIM))
    P = np.random.default_rng(0).uniform(0, 500, size=(300, 6))
    X = sim.equilibrium(P)[:, -1, :3] - sim.equilibrium(np.zeros(6))[-1, :3]
    A = np.hstack([P, np.ones((len(P), 1))])
    coef, *_ = np.linalg.lstsq(A, X, rcond=None)
    affine = model_from_doc(_model_doc("affine", coef[:6].T, coef[6], None))
    save_model(d / "affine.yaml", affine)
    # threshold 80 kPa where the arm's muscles start at 55: the model calls live muscles dead
    basis = Basis(tuple(f"p{i + 1}" for i in range(6)), 2, (80.0,) * 6, (420.0,) * 6)
    F = np.hstack([basis.features(P), np.ones((len(P), 1))])
    coef, *_ = np.linalg.lstsq(F, X, rcond=None)
    quad = model_from_doc(_model_doc("basis", coef[:-1].T, coef[-1], basis))
    save_model(d / "quad.yaml", quad)
    return d, Calibration.load(d / "cal.yaml"), load_model(d / "quad.yaml"), \
        load_model(d / "affine.yaml"), sim


def reachable(sim: SimRig, n: int, seed: int, lo: float = 60, hi: float = 440) -> np.ndarray:
    P = np.random.default_rng(seed).uniform(lo, hi, size=(n, 6))
    return sim.equilibrium(P)[:, -1, :3] - sim.equilibrium(np.zeros(6))[-1, :3]


class Recorder:
    """Wraps a rig; records every command it receives; optionally adds tracker spikes to the
    tip's samples after the ``spike_after``-th non-zero command."""

    def __init__(self, rig, spike_after: int | None = None, spike_mm: float = 8.0,
                 spike_for_s: float = 4.0, square: bool = False):
        self.inner = rig
        self.actuators, self.sensors, self.identity = rig.actuators, rig.sensors, rig.identity
        self.ground_truth = ground_truth(rig)
        self.commands: list[np.ndarray] = []
        self.spike_after, self.spike_mm, self.spike_for_s = spike_after, spike_mm, spike_for_s
        self.square = square
        self._t_spike: float | None = None
        self.spiked = 0

    def now(self):
        return self.inner.now()

    def command(self, p):
        self.commands.append(np.array(p, dtype=float))
        self.inner.command(p)
        if self.spike_after is not None and np.any(p):
            if sum(bool(np.any(c)) for c in self.commands) == self.spike_after:
                self._t_spike = self.inner.now()

    def vent(self):
        self.command(np.zeros(len(self.actuators)))

    def read(self, duration):
        s = self.inner.read(duration)
        if self._t_spike is None or not len(s):
            return s
        pose = s.pose.copy()
        rel = s.t - self._t_spike
        # from 1 s after the command for spike_for_s: a one-sample spike every 0.25 s, or
        # (square) the reading off by spike_mm every other 0.5 s: no level holds a majority
        pattern = (np.floor(rel * 2).astype(int) % 2 == 0) if self.square else \
            (np.round(rel * 100).astype(int) % 25 == 0)
        hit = (rel > 1.0) & (rel < 1.0 + self.spike_for_s) & pattern
        pose[hit, -1, 0] += self.spike_mm
        self.spiked += int(hit.sum())
        return Samples(s.t, pose)

    def close(self):
        self.inner.close()


def guarded(rec: Recorder, p_max: float = 500.0) -> GuardedRig:
    cfg = load_rig_config(SIM)
    return GuardedRig(rec, cfg.p_min, np.full(6, p_max), cfg.hardware_max)


def sim_rig(seed: int = SEED) -> SimRig:
    return SimRig.from_config(load_rig_config(SIM), seed=seed)


def best_before(res, target: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(set-point, best set-point before it) for every correction of a target, rebuilt from
    the rows' pressures and acceptance flags."""
    rows = sorted((r for r in res.iterations if r.target == target), key=lambda r: r.iteration)
    out, best = [], rows[0].pressures
    for r in rows[1:]:
        out.append((r.pressures, best))
        if r.accepted:
            best = r.pressures
    return out


# ---------------------------------------------------------------- convergence
def test_converges_on_a_handful_of_reachable_targets(setup):
    d, cal, quad, _, sim = setup
    T = reachable(sim, 4, seed=1)
    with open_rig(SIM, seed=SEED) as rig:
        res = reach(rig, cal, quad, T, tol_mm=0.2, max_iter=8)
    s = res.summary()
    assert s["converged"] == 4, s["not_converged"]
    for t in res.targets:
        assert t.error_mm <= 0.2
        # the measured error is within tol; the noise-free truth within the tracker's
        # distortion (0.6 mm) and noise of it
        assert t.truth_error_mm < 1.5
        assert t.open_loop_error_mm > t.error_mm
    assert s["median_iterations"] <= 6
    assert s["per_iteration_rms_mm"][0] > s["per_iteration_rms_mm"][-1]
    # every row used to update had a clean window; the first row of each target vented
    assert all(r.clean for r in res.iterations if r.accepted)
    assert all(r.vented for r in res.iterations if r.iteration == 0)


def test_affine_model_converges_too(setup):
    d, cal, _, affine, sim = setup
    T = reachable(sim, 3, seed=2, lo=100, hi=400)
    with open_rig(SIM, seed=SEED) as rig:
        res = reach(rig, cal, affine, T, tol_mm=0.2, max_iter=10)
    # the affine start is far off (its Jacobian ignores the dead zone and the bend's
    # curvature): the loop removes most of the error on every target, and converges on most
    assert res.summary()["converged"] >= 2, res.summary()["not_converged"]
    for t in res.targets:
        assert t.open_loop_error_mm > 2.0
        assert t.error_mm < 0.2 * t.open_loop_error_mm


def test_shift_method_and_vent_approach_run_and_improve(setup):
    d, cal, quad, _, sim = setup
    T = reachable(sim, 2, seed=3)
    for kw in ({"method": "shift"}, {"approach": "vent"}):
        with open_rig(SIM, seed=SEED) as rig:
            res = reach(rig, cal, quad, T, max_iter=6, **kw)
        # the best point is kept, so never worse than the open loop; the shifted target is
        # the weaker method (docs/reach.md) and may stall, but it corrects
        for t in res.targets:
            assert t.error_mm <= t.open_loop_error_mm
        assert min(t.error_mm / t.open_loop_error_mm for t in res.targets) < 0.5
        if kw.get("approach") == "vent":
            assert all(r.vented for r in res.iterations)


# ---------------------------------------------------------------- safety
def test_step_limit_holds_for_every_correction(setup):
    d, cal, _, affine, sim = setup
    T = reachable(sim, 2, seed=4)
    rec = Recorder(sim_rig())
    with guarded(rec) as rig:
        res = reach(rig, cal, affine, T, step_kpa=15.0, max_iter=5, restarts=0)
    n_steps = 0
    for i in range(len(T)):
        for p, best in best_before(res, i):
            assert np.max(np.abs(p - best)) <= 15.0 + 1e-9
            n_steps += 1
    assert n_steps >= 4
    # the affine start is tens of mm off: 15 kPa steps cannot get there in 5 corrections,
    # and the loop says so rather than moving further
    assert any(r.step_kpa == pytest.approx(15.0) for r in res.iterations)
    # every non-vent command the rig saw is a row of the table, in order
    sent = [c for c in rec.commands if np.any(c)]
    rows = [r.pressures for r in res.iterations]
    assert len(sent) == len(rows)
    for c, r in zip(sent, rows, strict=True):
        np.testing.assert_allclose(c, r)
    assert not np.any(rec.commands[-1])          # vented at the end


def test_no_command_outside_the_bounds_and_unreachable_reported(setup, tmp_path):
    d, cal, quad, _, sim = setup
    # targets the arm reaches only with pressures above 300 kPa, on a rig limited to 300
    T = reachable(sim, 2, seed=6, lo=380, hi=500)
    T[:, 0] += np.array([60.0, -60.0])
    rec = Recorder(sim_rig())
    with guarded(rec, p_max=300.0) as rig:
        res = reach(rig, cal, quad, T, max_iter=6)
    C = np.array(rec.commands)
    assert len(C) > 4
    assert C.min() >= 0.0 and C.max() <= 300.0
    assert all(t.status == "unreachable" for t in res.targets), \
        [(t.status, t.reason) for t in res.targets]
    for t in res.targets:
        assert "closest reachable point" in t.reason
        assert t.error_mm < t.open_loop_error_mm + 1e-9
        assert np.all(t.pressures <= 300.0)
    assert res.summary()["unreachable"] == 2


def test_tracker_spikes_are_left_out_of_the_window_mean(setup):
    d, cal, quad, _, sim = setup
    T = reachable(sim, 1, seed=7)
    # spikes during the measurement of the first correction (the 2nd non-zero command)
    rec = Recorder(sim_rig(), spike_after=2, spike_mm=8.0, spike_for_s=3.0)
    with guarded(rec) as rig:
        res = reach(rig, cal, quad, T, max_iter=6)
    assert rec.spiked > 0
    row = next(r for r in res.iterations if r.iteration == 1)
    assert row.clean and row.remeasured == 0
    # the value used is the baseline's: within the tracker's distortion of the truth, not
    # pulled towards the 8 mm spikes
    assert np.linalg.norm(row.measured - row.truth) < 1.5
    assert res.targets[0].converged


def test_a_window_without_a_clear_baseline_is_remeasured_not_used(setup):
    d, cal, quad, _, sim = setup
    T = reachable(sim, 1, seed=7)
    rec = Recorder(sim_rig(), spike_after=2, spike_mm=8.0, spike_for_s=3.0, square=True)
    with guarded(rec) as rig:
        res = reach(rig, cal, quad, T, max_iter=6)
    assert rec.spiked > 0
    row = next(r for r in res.iterations if r.iteration == 1)
    assert row.remeasured >= 1
    assert row.clean
    assert np.linalg.norm(row.measured - row.truth) < 1.5
    assert res.targets[0].converged


def test_a_target_in_the_trackers_jump_zone_is_measured_and_reached(setup):
    """Near the field's axis the simulated tracker jumps by ~6 mm for ~0.4 s about every 2 s
    (scp/rig/sim.py), so most windows there hold a jump; the loop averages each window's
    baseline and reaches the target. (When any jump made a window unclean, a quarter of the
    windows there were: the demo basis model's target r12 ended unmeasurable, no clean
    window in 11.)"""
    d, cal, quad, _, sim = setup
    p = np.array([162.6, 184.1, 187.5, 100.0, 500.0, 100.0])
    tip = sim.equilibrium(p)[-1, :3]
    assert np.hypot(*tip[:2]) < 20.0                     # inside the 40 mm jump zone
    T = (tip - sim.equilibrium(np.zeros(6))[-1, :3])[None, :]
    with guarded(Recorder(sim_rig(seed=3))) as rig:
        res = reach(rig, cal, quad, T, max_iter=8)
    t = res.targets[0]
    assert t.status == "converged", t.reason
    for r in res.iterations:
        if r.clean:
            assert np.linalg.norm(r.measured - r.truth) < 1.5


def test_hold_keeps_the_pressures_then_vents(setup):
    rec = Recorder(sim_rig())
    p = np.array([100.0, 0, 0, 50, 0, 0])
    reads = []
    with guarded(rec) as rig:
        hold(rig, p, stop=lambda: len(reads.append(1) or reads) > 3, poll_s=0.01)
        assert not np.any(rec.commands[-1])
    np.testing.assert_allclose(rec.commands[0], p)

    class Interrupting(Recorder):
        n = 0

        def read(self, duration):
            self.n += 1
            if self.n == 3:
                raise KeyboardInterrupt
            return super().read(duration)

    rec2 = Interrupting(sim_rig())
    with pytest.raises(KeyboardInterrupt), guarded(rec2) as rig:
        hold(rig, p, poll_s=0.01)
    assert not np.any(rec2.commands[-1])
    assert not np.any(rec2.commands[-2])   # hold vented before the guard did


def test_ground_truth_is_an_optional_rig_capability():
    rig = sim_rig()
    assert ground_truth(rig) is rig
    cfg = load_rig_config(SIM)
    g = GuardedRig(rig, cfg.p_min, cfg.p_max, cfg.hardware_max)
    assert g.ground_truth is rig
    assert UdpRig.ground_truth is None

    class Bare:
        pass

    assert ground_truth(Bare()) is None


# ---------------------------------------------------------------- the command
def test_command_writes_table_summary_figure_and_json(setup, tmp_path):
    d, cal, quad, _, sim = setup
    T = reachable(sim, 2, seed=8)
    tf = tmp_path / "targets.yaml"
    tf.write_text(yaml.safe_dump({"schema": "scp.targets/1", "unit": "mm",
                                  "targets": T.round(3).tolist()}))
    out = tmp_path / "reach.parquet"
    r = scp("reach", "--rig", SIM, "--calibration", d / "cal.yaml", "--model", d / "quad.yaml",
            "--targets", tf, "--seed", SEED, "--max-iter", 3, "-o", out, "--json")
    s = json.loads(r.stdout)
    for key in ("targets", "converged", "unreachable", "rms_mm", "max_mm",
                "median_iterations", "truth_rms_mm", "rig_seconds_per_target",
                "per_iteration_rms_mm"):
        assert key in s
    assert s["targets"] == 2 and s["truth_rms_mm"] is not None
    import pandas as pd

    from scp.artefacts import read_parquet_meta

    df = pd.read_parquet(out)
    assert len(df) == sum(1 + t for t in [int(v) for v in
                                          df.groupby("name")["iteration"].max()])
    for col in ("p1_kpa", "measured_x_mm", "error_3d_mm", "truth_x_mm", "truth_error_3d_mm",
                "rig_s", "vented", "remeasured", "accepted", "status"):
        assert col in df.columns
    assert read_parquet_meta(out)["schema"] == "scp.reach/1"
    summ = yaml.safe_load(out.with_suffix(".yaml").read_text())
    assert summ["schema"] == "scp.reach-summary/1"
    assert summ["summary"]["converged"] == s["converged"]
    assert out.with_suffix(".png").stat().st_size > 10_000


def test_command_strict_exits_3_on_an_unreachable_target(setup, tmp_path):
    d, *_ = setup
    out = tmp_path / "far.parquet"
    r = cli("reach", "--rig", SIM, "--calibration", d / "cal.yaml", "--model", d / "quad.yaml",
            "--target", "0,0,-400", "--seed", SEED, "--max-iter", "3", "-o", out, "--no-plot",
            "--strict", check=False)
    assert r.returncode == 3, r.stderr
    assert "unreachable" in r.stderr
    assert out.exists()


@pytest.mark.parametrize("args, needle", [
    (["--random", "2", "--hold"], "--hold keeps one target"),
    (["--target", "1,2"], "target"),
    ([], "exactly one of"),
    (["--random", "2", "--tol", "0"], "--tol"),
])
def test_command_refuses_bad_input_before_the_rig_moves(setup, tmp_path, args, needle):
    d, *_ = setup
    out = tmp_path / "bad.parquet"
    r = cli("reach", "--rig", SIM, "--calibration", d / "cal.yaml", "--model", d / "quad.yaml",
            *args, "-o", out, check=False)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_command_refuses_a_non_parquet_output(setup, tmp_path):
    d, *_ = setup
    r = cli("reach", "--rig", SIM, "--calibration", d / "cal.yaml", "--model", d / "quad.yaml",
            "--random", "1", "-o", tmp_path / "x.csv", check=False)
    assert r.returncode == 2 and ".parquet" in r.stderr


# ---------------------------------------------------------------- interrupts
def _start_reach(d, out, *args):
    """``scp reach`` in a child process with stderr piped (its lines are read as they come)."""
    cmd = ["reach", "--rig", SIM, "--calibration", d / "cal.yaml", "--model", d / "quad.yaml",
           "--seed", SEED, "-o", out, "--no-plot", *args]
    return subprocess.Popen([sys.executable, "-m", "scp.cli", *map(str, cmd)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, preexec_fn=interruptible)


def _rest_of_stderr(proc) -> str:
    """The child's remaining stderr once it has exited; a child that never exits (a signal
    it does not act on) is killed and the test fails, instead of hanging the suite."""
    try:
        return proc.communicate(timeout=600)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("the child did not exit after the signal") from None


def _wait_for_line(proc, needle):
    """Read the child's stderr until a line containing ``needle`` (its ready signal);
    returns the lines read. No clock: the child either says it or exits."""
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if needle in line:
            return lines
    raise AssertionError(f"the child exited ({proc.wait()}) without saying {needle!r}: "
                         f"{''.join(lines)}")


@pytest.mark.parametrize("sig, status, says", [
    (signal.SIGINT, 130, "scp: interrupted"),
    (signal.SIGTERM, 1, "terminated by SIGTERM; the rig was vented"),
])
def test_a_signal_during_reach_vents_and_keeps_every_finished_target(setup, tmp_path, sig,
                                                                      status, says):
    """Ctrl-C or SIGTERM after the first target is finished: the rig is vented, the finished
    targets' table, summary (``interrupted``) are written together, and the message says so."""
    import pandas as pd

    d, *_ = setup
    out = tmp_path / "reach.parquet"
    proc = _start_reach(d, out, "--random", 20)
    _wait_for_line(proc, "(1 of 20)")
    proc.send_signal(sig)
    err = _rest_of_stderr(proc)
    assert proc.returncode == status, err
    assert says in err
    m = re.search(r"stopped after (\d+) of 20 targets; the rig was vented; the finished "
                  r"targets are in (\S+),", err)
    assert m, err
    n = int(m.group(1))
    assert 1 <= n < 20 and m.group(2) == str(out)
    df = pd.read_parquet(out)
    assert df["name"].nunique() == n == df["target_index"].max() + 1
    assert set(df["status"]) <= set(STATUSES)        # finished targets only
    summ = yaml.safe_load(out.with_suffix(".yaml").read_text())["summary"]
    assert summ["interrupted"] is True and summ["targets_requested"] == 20
    assert summ["targets"] == n


@pytest.mark.parametrize("sig, why", [(signal.SIGINT, "Ctrl-C"), (signal.SIGTERM, "SIGTERM")])
def test_hold_ends_on_its_documented_signal_with_exit_0(setup, tmp_path, sig, why):
    """``--hold`` is ended by Ctrl-C (or SIGTERM from a process manager): that is the
    documented end, not an error: exit 0, the rig vented, the outputs already written."""
    d, *_, sim = setup
    T = reachable(sim, 1, seed=9)[0]
    out = tmp_path / "hold.parquet"
    proc = _start_reach(d, out, "--target", ",".join(f"{v:.3f}" for v in T), "--hold",
                        "--max-iter", 2)
    _wait_for_line(proc, "Ctrl-C vents and exits")
    proc.send_signal(sig)
    err = _rest_of_stderr(proc)
    assert proc.returncode == 0, err
    assert f"on {why}: the rig was vented" in err
    assert "interrupted" not in err and "scp: error" not in err
    assert out.exists() and out.with_suffix(".yaml").exists()
