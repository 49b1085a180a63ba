"""The sweep runner, journal, aggregation (with a fake rig) and `scp sweep` end to end
(with the simulated rig): monotonic passes, unsettled trials, outliers, crash-safe resume,
refusals before anything moves."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from scp.acquire.aggregate import aggregate_trials, dataset_frame, transients_frame
from scp.acquire.journal import Journal
from scp.acquire.plan import OutlierSpec, SettleSpec, order_passes, schedule
from scp.acquire.runner import SweepRunner
from scp.artefacts import read_parquet
from scp.rig.base import POSE_FIELDS, Samples
from scp.rig.guard import GuardedRig
from tests.conftest import interruptible, run_cli, wait_until_ready

ROOT = Path(__file__).resolve().parents[1]
SCP = str(ROOT / ".venv" / "bin" / "scp")
SIM = str(ROOT / "configs" / "rigs" / "sim.yaml")
SMALL = str(ROOT / "configs" / "sweeps" / "small.yaml")
ACT = [f"p{i}" for i in range(1, 4)]
GAIN = np.array([[0.05, -0.02, 0.0], [0.0, 0.04, -0.01], [-0.03, -0.03, -0.03]])


class FakeRig:
    """A 3-actuator rig: first-order response to each command (tau), a linear static map
    (GAIN, mm per kPa; angles a tenth of it in deg), white tracker noise, and optional
    faults: configurations that never settle, and trials whose readings jump."""

    def __init__(self, tau=0.3, noise=0.02, rate=100.0, seed=0, sway=(), jump_trials=()):
        self.actuators = list(ACT)
        self.sensors = ["tip1", "tip2"]
        self.identity = {"name": "fake", "kind": "fake"}
        self.tau, self.noise, self.rate = tau, noise, rate
        self.rng = np.random.default_rng(seed)
        self.k = 0
        self.p_from = np.zeros(3)
        self.p_to = np.zeros(3)
        self.t_cmd = 0.0
        self.history: list[tuple[str, np.ndarray]] = []
        self.sway = {tuple(s) for s in sway}
        self.jump_trials = set(jump_trials)
        self.n_commands = 0
        self.offset = np.zeros(3)

    def now(self):
        return self.k / self.rate

    def _p(self, t):
        a = np.exp(-(t - self.t_cmd) / self.tau)[:, None]
        return self.p_to + (self.p_from - self.p_to) * a

    def command(self, p):
        p = np.asarray(p, float)
        t = np.array([self.now()])
        self.p_from = self._p(t)[0]
        self.p_to = p.copy()
        self.t_cmd = self.now()
        self.history.append(("command", p.copy()))
        self.offset = np.zeros(3)
        if self.n_commands in self.jump_trials:
            self.offset = np.array([6.0, -3.0, 2.0])       # the whole reading is displaced
        self.n_commands += 1

    def vent(self):
        t = np.array([self.now()])
        self.p_from = self._p(t)[0]
        self.p_to = np.zeros(3)
        self.t_cmd = self.now()
        self.history.append(("vent", np.zeros(3)))
        self.offset = np.zeros(3)

    def true_pose(self, p):
        x = p @ GAIN.T
        return np.stack([np.concatenate([0.5 * x, 0.05 * x]), np.concatenate([x, 0.1 * x])])

    def read(self, duration):
        n = int(round(duration * self.rate))
        ks = np.arange(self.k + 1, self.k + n + 1)
        self.k += n
        t = ks / self.rate
        p = self._p(t)
        x = p @ GAIN.T                                       # (n, 3)
        pose = np.zeros((n, 2, 6))
        pose[:, 1, :3] = x + self.offset
        pose[:, 1, 3:] = 0.1 * x
        pose[:, 0, :3] = 0.5 * x
        pose[:, 0, 3:] = 0.05 * x
        if tuple(self.p_to) in self.sway:
            pose[:, 1, 0] += 3.0 * np.sin(2 * np.pi * 0.7 * t)
        pose[..., :3] += self.rng.normal(0, self.noise, pose[..., :3].shape)
        pose[..., 3:] += self.rng.normal(0, self.noise / 10, pose[..., 3:].shape)
        return Samples(t, pose + np.array([100.0, 0, 500.0, 0, 0, 0]))

    def close(self):
        pass


def zero(pose):
    return pose - np.array([100.0, 0, 500.0, 0, 0, 0])


SPEC = SettleSpec(timeout_s=6.0, derivative_window_s=0.5, vent_timeout_s=4.0, chunk_s=0.1)
CONFIGS = np.array([[a, b, c] for a in (0, 200) for b in (0, 100, 300) for c in (0, 250)],
                   float)


def run(tmp_path, rig, repeats=3, seed=1, stop_after=None, journal=None, spec=SPEC):
    passes = order_passes(CONFIGS)
    sched = schedule(passes, repeats, seed)
    jdir = tmp_path / "ds.parquet.journal"
    if journal is None:
        journal = (Journal.open_existing(jdir) if (jdir / "header.json").exists()
                   else Journal.create(jdir, {"configs": CONFIGS.tolist()}))
    count = {"n": 0}

    def on_trial(rec, st):
        count["n"] += 1
        if stop_after is not None and count["n"] >= stop_after:
            raise KeyboardInterrupt

    guarded = GuardedRig(rig, np.zeros(3), np.full(3, 500.0), np.full(3, 600.0))
    try:
        with guarded:
            runner = SweepRunner(guarded, zero, spec, CONFIGS, journal, run=journal.n_runs(),
                                 on_trial=on_trial)
            runner.run_schedule(sched, journal.done_ids())
    finally:
        journal.close()
    return sched, jdir


def passes_of(history):
    """Split the rig's command history at vents."""
    out, cur = [], None
    for kind, p in history:
        if kind == "vent":
            if cur:
                out.append(cur)
            cur = []
        else:
            cur.append(p)
    if cur:
        out.append(cur)
    return out


def test_runner_commands_only_monotonic_passes_and_measures_the_truth(tmp_path):
    rig = FakeRig()
    sched, jdir = run(tmp_path, rig)
    for seq in passes_of(rig.history):
        seq = np.array(seq)
        assert np.all(np.diff(np.vstack([np.zeros(3), seq]), axis=0) >= 0)
    assert rig.history[-1][0] == "vent"                 # vented at the end
    j = Journal.open_existing(jdir)
    trials = j.trials()
    assert sorted(r["trial_id"] for r in trials) == list(range(len(CONFIGS) * 3))
    assert all(r["settled"] for r in trials)
    agg = aggregate_trials(CONFIGS, trials, 2, OutlierSpec())
    truth = np.array([rig.true_pose(p) for p in CONFIGS])
    assert np.abs(agg.mean[..., :3] - truth[..., :3]).max() < 0.05
    assert np.all(agg.n_kept == 3) and np.all(agg.n_dropped == 0)
    st = np.array([r["settle_time_s"] for r in trials])
    assert np.all((st > 0.5) & (st < 4.0))
    frame = dataset_frame(agg, ACT, ["tip1", "tip2"])
    assert list(frame.columns[:4]) == ["config_id", "p1_kpa", "p2_kpa", "p3_kpa"]
    for c in list(POSE_FIELDS) + [f"{f}_std" for f in POSE_FIELDS] + [
            f"tip1_{f}" for f in POSE_FIELDS] + ["n_kept", "n_dropped", "settle_time_s",
                                                "settled"]:
        assert c in frame.columns
    assert np.allclose(frame["x_mm"], truth[:, 1, 0], atol=0.05)
    # transients: every sample from the command to the end of the averaging window
    tf = transients_frame(j, ACT)
    assert set(tf["trial_id"]) == set(range(len(trials)))
    first = tf[tf.trial_id == 0]
    assert first["t_s"].iloc[0] > 0 and np.all(np.diff(first["t_s"]) > 0)
    rec0 = next(r for r in trials if r["trial_id"] == 0)
    assert len(first) == rec0["tr_rows"]
    assert first["t_s"].iloc[-1] == pytest.approx(rec0["settle_time_s"] + SPEC.window_s, abs=0.02)
    assert np.allclose(first[["p1_kpa_prev", "p2_kpa_prev", "p3_kpa_prev"]].iloc[0], 0)
    j.close()


def test_a_trial_that_never_settles_is_recorded_not_averaged(tmp_path):
    sway = [CONFIGS[5]]
    rig = FakeRig(sway=sway)
    _, jdir = run(tmp_path, rig, repeats=1)
    j = Journal.open_existing(jdir)
    trials = {r["config_id"]: r for r in j.trials()}
    bad = trials[5]
    assert bad["settled"] is False and bad["mean"] is None and bad["settle_time_s"] is None
    assert bad["duration_s"] >= SPEC.timeout_s
    agg = aggregate_trials(CONFIGS, j.trials(), 2, OutlierSpec())
    frame = dataset_frame(agg, ACT, ["tip1", "tip2"])
    row = frame.iloc[5]
    assert not row["settled"] and row["n_kept"] == 0 and row["n_unsettled"] == 1
    assert np.isnan(row["x_mm"])
    assert frame["settled"].sum() == len(CONFIGS) - 1
    j.close()


def test_jumped_trials_are_dropped(tmp_path):
    # commands are numbered from 0 in run order (trials only; vents are separate)
    rig = FakeRig(jump_trials={2, 9, 20})
    _, jdir = run(tmp_path, rig, repeats=3)
    j = Journal.open_existing(jdir)
    trials = sorted(j.trials(), key=lambda r: r["trial_id"])
    agg = aggregate_trials(CONFIGS, trials, 2, OutlierSpec())
    jumped_cfg = [trials[i]["config_id"] for i in (2, 9, 20)]
    for c in range(len(CONFIGS)):
        expect = jumped_cfg.count(c)
        assert agg.n_dropped[c] == expect
    truth = np.array([rig.true_pose(p) for p in CONFIGS])
    assert np.abs(agg.mean[..., :3] - truth[..., :3]).max() < 0.05
    j.close()


def test_interrupted_run_resumes_with_every_trial_exactly_once(tmp_path):
    rig = FakeRig(seed=1)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, rig, stop_after=13)
    assert rig.history[-1][0] == "vent"                 # the guard vented on the interrupt
    jdir = tmp_path / "ds.parquet.journal"
    assert len(Journal.open_existing(jdir).done_ids()) == 13
    # a crash mid-write leaves a torn line and stray transient bytes: both are discarded
    with open(jdir / "trials.jsonl", "ab") as fh:
        fh.write(b'{"type": "trial", "trial_id": 13, "conf')
    with open(jdir / "transients.bin", "ab") as fh:
        fh.write(b"\0" * 100)
    rig2 = FakeRig(seed=2)
    sched, _ = run(tmp_path, rig2)
    j = Journal.open_existing(jdir)
    ids = [r["trial_id"] for r in j.records if r.get("type") == "trial"]
    assert sorted(ids) == list(range(len(CONFIGS) * 3))
    # the resumed pass restarted from a vent and stayed monotonic
    for seq in passes_of(rig2.history):
        seq = np.array(seq)
        assert np.all(np.diff(np.vstack([np.zeros(3), seq]), axis=0) >= 0)
    tf = transients_frame(j, ACT)
    assert sorted(set(tf["trial_id"])) == list(range(len(CONFIGS) * 3))
    j.close()


# ---------------------------------------------------------------- the command line
# Policy (refusals, exit statuses, what is written) runs in-process (tests.conftest.run_cli);
# the signal tests (SIGKILL, Ctrl-C) run `scp sweep` as a real process.
def scp(*args, cwd, check=None):
    """``scp ARGS`` in-process, in ``cwd``."""
    return run_cli(*args, cwd=cwd, check=check)


@pytest.fixture(scope="module")
def cal(tmp_path_factory):
    """A calibration of a private copy of the sim rig config (its sibling rig.yaml), so the
    tests do not depend on edits to configs/rigs/sim.yaml while they run."""
    d = tmp_path_factory.mktemp("cal")
    shutil.copy(SIM, d / "rig.yaml")
    scp("calibrate", "--rig", str(d / "rig.yaml"), "-o", "cal.yaml", cwd=d, check=0)
    return d / "cal.yaml"


def sweep_args(cal, out="ds.parquet", plan=SMALL, extra=()):
    return ["sweep", "--rig", str(cal.parent / "rig.yaml"), "--calibration", str(cal),
            "--plan", plan, "-o", out, *extra]


def test_cli_dry_run_reports_passes_trials_and_rig_time(tmp_path, cal):
    p = scp(*sweep_args(cal, extra=["--dry-run", "--json"]), cwd=tmp_path, check=0)
    s = json.loads(p.stdout)
    assert s["configurations"] == 11 and s["repeats"] == 3 and s["trials"] == 33
    assert s["passes_per_repeat"] == 5 and s["passes"] == 15
    assert s["estimated_rig_time_s"] > 33 * 0.7
    assert not (tmp_path / "ds.parquet.journal").exists()
    p = scp(*sweep_args(cal, extra=["--dry-run"]), cwd=tmp_path, check=0)
    assert "passes" in p.stdout and "estimated rig time" in p.stdout  # the result: stdout
    assert "estimated rig time" not in p.stderr


def test_cli_plan_beyond_limits_is_refused_before_anything_moves(tmp_path, cal):
    plan = tmp_path / "hot.yaml"
    plan.write_text("schema: scp.plan/1\ndesign: {kind: list, configs: "
                    "[[0, 0, 0, 0, 0, 100], [0, 0, 0, 0, 0, 550]]}\nrepeats: 1\n")
    p = scp(*sweep_args(cal, plan=str(plan)), cwd=tmp_path)
    assert p.returncode == 2
    assert "p6 = 550 kPa is above the rig's limit 500" in p.stderr
    assert not (tmp_path / "ds.parquet.journal").exists() and not (tmp_path / "ds.parquet").exists()


def test_refusals_happen_before_the_rig_is_opened(tmp_path, cal, monkeypatch):
    import scp.rig.config as config
    from scp.acquire.session import sweep as run_sweep
    from scp.errors import InputError

    def no_rig(*a, **k):
        raise AssertionError("the rig was opened")

    monkeypatch.setattr(config, "open_rig", no_rig)
    plan = tmp_path / "hot.yaml"
    plan.write_text("schema: scp.plan/1\ndesign: {kind: factorial, levels: [0, 501]}\n")
    with pytest.raises(InputError, match="above the rig's limit"):
        run_sweep(str(cal.parent / "rig.yaml"), str(cal), str(plan), str(tmp_path / "o.parquet"))
    with pytest.raises(InputError, match="output folder"):
        run_sweep(str(cal.parent / "rig.yaml"), str(cal), SMALL,
                  str(tmp_path / "nope" / "o.parquet"))


def test_cli_calibration_from_another_rig_is_refused(tmp_path, cal):
    rig = cal.parent / "rig.yaml"
    other = tmp_path / "other.yaml"
    text = rig.read_text()
    assert "name: sim-default" in text
    other.write_text(text.replace("name: sim-default", "name: sim-bench-2"))
    scp("calibrate", "--rig", str(other), "-o", "cal2.yaml", cwd=tmp_path, check=0)
    args = sweep_args(cal)
    args[args.index("--calibration") + 1] = str(tmp_path / "cal2.yaml")
    p = scp(*args, cwd=tmp_path)
    assert p.returncode == 2 and "cal2.yaml" in p.stderr, p.stderr
    assert not (tmp_path / "ds.parquet.journal").exists()


def read_journal_ids(jdir):
    ids = []
    if not (jdir / "trials.jsonl").exists():
        return ids
    for line in (jdir / "trials.jsonl").read_bytes().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("type") == "trial":
            ids.append(rec["trial_id"])
    return ids


@pytest.mark.slow
def test_cli_sigkill_at_random_points_then_resume_gives_every_trial_once(tmp_path, cal):
    rng = np.random.default_rng(11)   # the kill points vary with the machine, the draw not
    args = sweep_args(cal, extra=["--transients", "tr.parquet"])
    jdir = tmp_path / "ds.parquet.journal"
    kills = 0
    for attempt in range(6):
        extra = ["--resume"] if attempt else []
        proc = subprocess.Popen([SCP, *args, *extra], cwd=tmp_path,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        before = len(read_journal_ids(jdir))
        target = before + int(rng.integers(2, 10))
        # kill once some new trials have been journaled (a random number of them), a random
        # moment later: wherever that lands, the resume must give every trial once
        hung = time.monotonic() + 300          # a hang bound, not a margin
        while proc.poll() is None and len(read_journal_ids(jdir)) < target:
            assert time.monotonic() < hung, "the sweep hung"
            time.sleep(0.005)                  # polls the journal
        if proc.poll() is None:
            time.sleep(float(rng.uniform(0, 0.05)))
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait(timeout=300)                 # a hang bound
        if proc.returncode == 0:
            break
        assert proc.returncode == -signal.SIGKILL
    assert kills >= 1
    if proc.returncode != 0:
        scp(*args, "--resume", cwd=tmp_path, check=0)
    ids = read_journal_ids(jdir)
    assert sorted(ids) == list(range(33)), "every planned trial exactly once"
    ds, meta = read_parquet(tmp_path / "ds.parquet", "dataset")
    assert len(ds) == 11 and ds["settled"].all()
    assert (ds["n_kept"] + ds["n_dropped"] == 3).all()
    assert meta["sweep"]["runs"] >= 2
    assert set(meta["made_from"]) == {"plan", "rig", "calibration"}
    tr, _ = read_parquet(tmp_path / "tr.parquet", "transients")
    assert sorted(set(tr["trial_id"])) == list(range(33))


def _signal_mid_sweep(tmp_path, args, sig: signal.Signals) -> tuple[int, str]:
    """``scp sweep ARGS`` in a child, ``sig`` once it is ready: it has journaled trials (its
    rig is open, the guard's SIGTERM handler and Python's SIGINT one are installed). SIGINT
    at its default in the child: a suite started in the background passes it on ignored.
    Its exit status and stderr."""
    proc = subprocess.Popen([SCP, *args], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, preexec_fn=interruptible)
    jdir = tmp_path / "ds.parquet.journal"
    wait_until_ready(proc, lambda: len(read_journal_ids(jdir)) >= 3)
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=300)     # a hang bound, not a margin
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("the sweep did not exit after the signal") from None
    return proc.returncode, err


def test_cli_ctrl_c_vents_and_says_how_to_resume(tmp_path, cal):
    args = sweep_args(cal)
    jdir = tmp_path / "ds.parquet.journal"
    code, err = _signal_mid_sweep(tmp_path, args, signal.SIGINT)
    assert code == 130, err
    assert "the rig was vented" in err and "--resume" in err
    # running again without --resume is refused; with it, the sweep completes
    p = scp(*args, cwd=tmp_path)
    assert p.returncode == 2 and "--resume" in p.stderr
    p = scp(*args, "--resume", "--json", cwd=tmp_path, check=0)
    s = json.loads(p.stdout)
    assert s["trials_done"] == 33 and s["runs"] == 2
    assert sorted(read_journal_ids(jdir)) == list(range(33))
    # a resume with another seed is a different schedule: refused
    p = scp(*args, "--resume", "--seed", "5", cwd=tmp_path)
    assert p.returncode == 2 and "different" in p.stderr


def test_cli_sigterm_vents_and_says_how_to_resume(tmp_path, cal):
    """SIGTERM (a process manager, a batch system's kill) mid-sweep: as Ctrl-C, the rig
    vented, every finished trial kept, the resume command printed; exit 1 with the reason."""
    args = sweep_args(cal)
    jdir = tmp_path / "ds.parquet.journal"
    code, err = _signal_mid_sweep(tmp_path, args, signal.SIGTERM)
    assert code == 1, err
    assert "scp: error: terminated by SIGTERM; the rig was vented" in err
    assert "--resume" in err and "Traceback" not in err
    done = read_journal_ids(jdir)
    assert 3 <= len(done) < 33 and len(set(done)) == len(done)
    p = scp(*args, "--resume", "--json", cwd=tmp_path, check=0)
    assert json.loads(p.stdout)["trials_done"] == 33
    assert sorted(read_journal_ids(jdir)) == list(range(33))


def test_cli_full_small_sweep_writes_dataset_with_provenance(tmp_path, cal):
    p = scp(*sweep_args(cal, extra=["--transients", "tr.parquet", "--json"]), cwd=tmp_path,
            check=0)
    s = json.loads(p.stdout)
    assert s["trials_done"] == 33
    ds, meta = read_parquet(tmp_path / "ds.parquet", "dataset")
    assert meta["schema"] == "scp.dataset/1"
    assert meta["made_from"]["plan"]["sha256"] and meta["made_from"]["calibration"]["sha256"]
    assert [i["name"] for i in meta["inputs"]] == [f"p{i}" for i in range(1, 7)]
    assert meta["tip_sensor"] == "tip2"
    assert ds["config_id"].tolist() == list(range(11))
    zero_row = ds[(ds[[f"p{i}_kpa" for i in range(1, 7)]] == 0).all(axis=1)]
    assert len(zero_row) == 1 and np.abs(zero_row[["x_mm", "y_mm", "z_mm"]].to_numpy()).max() < 1
    loaded = ds[ds.p1_kpa == 300]
    assert np.abs(loaded[["x_mm", "y_mm", "z_mm"]].to_numpy()).max() > 20   # it moved
    tr, tmeta = read_parquet(tmp_path / "tr.parquet", "transients")
    assert tmeta["schema"] == "scp.transients/1"
    for c in ["trial_id", "config_id", "pass_id", "step", "t_s", "p1_kpa", "p1_kpa_prev",
              *POSE_FIELDS]:
        assert c in tr.columns
    # resuming a finished sweep only re-aggregates
    p = scp(*sweep_args(cal, extra=["--transients", "tr.parquet", "--resume", "--json"]),
            cwd=tmp_path, check=0)
    assert json.loads(p.stdout)["runs"] == 1


def test_cli_rig_fault_exits_1_with_the_rig_vented_and_a_resume_hint(tmp_path, cal):
    rig = cal.parent / "rig.yaml"
    text = rig.read_text()
    assert "silent: false" in text
    bad = tmp_path / "silent.yaml"                      # same rig identity, tracker now silent
    bad.write_text(text.replace("silent: false", "silent: true"))
    args = sweep_args(cal)
    args[args.index("--rig") + 1] = str(bad)
    p = scp(*args, cwd=tmp_path)
    assert p.returncode == 1, p.stderr
    assert "silent" in p.stderr and "--resume" in p.stderr
    assert read_journal_ids(tmp_path / "ds.parquet.journal") == []


def test_sim_jump_zone_readings_are_caught(tmp_path, cal):
    """Configurations that put segment 1's tip in the tracker's jump zone: some trials are
    millimetres off, yet every configuration's kept mean is within the static distortion
    (< 1 mm) of the simulator's noise-free equilibrium."""
    from scp.acquire.session import sweep as run_sweep
    from scp.calibration import Calibration
    from scp.rig.config import open_rig

    plan = tmp_path / "zone.yaml"
    plan.write_text("""schema: scp.plan/1
design:
  kind: list
  configs:
    - [0, 500, 500, 0, 0, 500]
    - [0, 500, 500, 0, 500, 0]
    - [0, 500, 500, 250, 250, 0]
    - [0, 500, 500, 500, 250, 500]
repeats: 5
""")
    rig = str(cal.parent / "rig.yaml")
    out = tmp_path / "z.parquet"
    run_sweep(rig, str(cal), str(plan), str(out), seed=2)
    ds, _ = read_parquet(out, "dataset")
    trials = Journal.open_existing(tmp_path / "z.parquet.journal").trials()
    c = Calibration.load(cal)
    with open_rig(rig) as g:
        sim = g.inner
        truth = np.array([c.zero(np.asarray(sim.equilibrium(p))[None])[0]
                          for p in ds[[f"p{i}_kpa" for i in range(1, 7)]].to_numpy()])
    worst = max(np.linalg.norm(np.array(r["mean"])[0, :3] - truth[r["config_id"], 0, :3])
                for r in trials)
    assert worst > 2.0, "the plan should have hit the jump zone"
    assert sum(1 for r in trials if r["jumps"]) >= 3
    kept = ds[["tip1_x_mm", "tip1_y_mm", "tip1_z_mm"]].to_numpy()
    err = np.linalg.norm(kept - truth[:, 0, :3], axis=1)
    assert err.max() < 1.0, err
    assert (ds["n_dropped"] > 0).any()


def test_cli_resume_with_an_edited_plan_is_refused(tmp_path, cal):
    plan = tmp_path / "plan.yaml"
    plan.write_text("schema: scp.plan/1\ndesign: {kind: list, configs: "
                    "[[0, 0, 0, 0, 0, 100], [0, 0, 0, 0, 100, 100]]}\nrepeats: 1\n")
    scp(*sweep_args(cal, plan=str(plan)), cwd=tmp_path, check=0)
    plan.write_text(plan.read_text().replace("repeats: 1", "repeats: 2"))
    p = scp(*sweep_args(cal, plan=str(plan), extra=["--resume"]), cwd=tmp_path)
    assert p.returncode == 2 and "different plan" in p.stderr
