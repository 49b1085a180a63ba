"""The sweep journal under abuse (issue 11, items 5-7): two sweeps at once, a corrupted
journal, --dry-run, a full disk, orphans of a killed run. Real processes where the point
is concurrency; otherwise scp.cli.main in-process on the simulated rig."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scp.artefacts import read_parquet
from scp.cli import main as cli_main
from tests.conftest import run_cli as conftest_run_cli
from tests.conftest import wait_until_ready

ROOT = Path(__file__).resolve().parents[1]
SCP = str(ROOT / ".venv" / "bin" / "scp")
SIM = ROOT / "configs" / "rigs" / "sim.yaml"
SMALL = ROOT / "configs" / "sweeps" / "small.yaml"
N_TRIALS = 33  # small.yaml: 11 configurations x 3 repeats


def run_cli(argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        cli_main([str(a) for a in argv])
    _, err = capsys.readouterr()
    return int(exc.value.code or 0), err


def sweep_args(d: Path, *extra: str) -> list[str]:
    return ["sweep", "--rig", str(d / "rig.yaml"), "--calibration", str(d / "cal.yaml"),
            "--plan", str(SMALL), "-o", str(d / "ds.parquet"), "--transients",
            str(d / "tr.parquet"), *extra]


def trial_ids(jdir: Path) -> list[int]:
    path = jdir / "trials.jsonl"
    if not path.exists():
        return []
    ids = []
    for line in path.read_bytes().split(b"\n"):
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("type") == "trial":
            ids.append(rec["trial_id"])
    return ids


def digest(folder: Path) -> dict[str, str]:
    """sha256 of every file of a journal (to prove a refused command touched nothing) but
    its lock, which records the pid of the last process that held it."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.is_file() and p.name != "lock"}


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A calibration of a private sim rig copy and one complete small sweep's journal."""
    d = tmp_path_factory.mktemp("base")
    shutil.copy(SIM, d / "rig.yaml")
    # in-process: the lock tests below run their sweeps as processes
    conftest_run_cli("calibrate", "--rig", d / "rig.yaml", "-o", d / "cal.yaml", check=0)
    conftest_run_cli(*sweep_args(d), check=0)
    return d


def copy_world(base: Path, dst: Path, journal: bool = True) -> Path:
    for name in ("rig.yaml", "cal.yaml"):
        shutil.copy(base / name, dst / name)
    if journal:
        shutil.copytree(base / "ds.parquet.journal", dst / "ds.parquet.journal")
    return dst


# ---------------------------------------------------------------- 5. the lock
def test_a_second_sweep_on_a_running_journal_exits_2_naming_the_pid(base, tmp_path):
    d = copy_world(base, tmp_path, journal=False)
    jdir = d / "ds.parquet.journal"
    first = subprocess.Popen([SCP, *sweep_args(d)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    wait_until_ready(first, lambda: len(trial_ids(jdir)) >= 2)
    # the first sweep is stopped (SIGSTOP) with its journal locked while the second ones
    # run: which of two processes is faster on a busy machine decides nothing
    first.send_signal(signal.SIGSTOP)
    try:
        refused = []
        for extra in (["--resume"], ["--resume", "--dry-run"], ["--resume"]):
            # it runs in this process (another process than the first's: the lock is
            # between the two)
            refused.append((extra, conftest_run_cli(*sweep_args(d, *extra))))
    finally:
        first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    for extra, second in refused:
        if "--dry-run" in extra:   # a dry run only reads: it may look while it runs
            assert second.returncode == 0, second.stderr
            continue
        assert second.returncode == 2, second.stderr
        assert f"in use by another scp sweep (pid {first.pid})" in second.stderr
        assert len(second.stderr.strip().splitlines()) == 1
    assert sorted(trial_ids(jdir)) == list(range(N_TRIALS)), "every trial exactly once"
    tr, _ = read_parquet(d / "tr.parquet", "transients")
    assert sorted(set(tr["trial_id"])) == list(range(N_TRIALS))
    ds, _ = read_parquet(d / "ds.parquet", "dataset")
    assert (ds["n_kept"] + ds["n_dropped"] == 3).all()


def test_two_sweeps_started_at_once_one_runs_the_other_is_refused(base, tmp_path):
    d = copy_world(base, tmp_path, journal=False)
    procs = [subprocess.Popen([SCP, *sweep_args(d)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    loser = next(err for rc, err in results if rc == 2)
    assert ("in use by another scp sweep" in loser or "at the same time" in loser
            or "already exists" in loser), loser
    jdir = d / "ds.parquet.journal"
    assert sorted(trial_ids(jdir)) == list(range(N_TRIALS))
    assert not list(d.glob(".ds.parquet.journal.*.tmp"))


def test_a_journal_being_created_is_never_taken_for_an_orphan(tmp_path, monkeypatch):
    """The race behind an exit 1 of the test above on a busy machine: the other sweep's
    clean_orphans ran between this one's opening its new lock file and locking it, found
    the lock free, and removed the half-built journal. Replayed here: the other sweep's
    clean-up runs just before this one takes its lock."""
    import fcntl

    from scp.acquire import journal as jn

    folder = tmp_path / "ds.parquet.journal"
    real = fcntl.flock
    raced = []

    def flock(fd, op):
        if op & fcntl.LOCK_EX and not raced:
            raced.append(jn.clean_orphans(folder))        # the other sweep, right now
        return real(fd, op)

    monkeypatch.setattr(fcntl, "flock", flock)
    with jn.Journal.create(folder, {"sweep": "x"}) as j:
        assert j.folder == folder and (folder / jn.LOCK_NAME).exists()
        assert jn.lock_holder(folder) == os.getpid()
    assert raced == [[]]
    assert not list(tmp_path.glob(".ds.parquet.journal.*.tmp"))


def test_the_lock_dies_with_a_killed_sweep(base, tmp_path):
    d = copy_world(base, tmp_path, journal=False)
    jdir = d / "ds.parquet.journal"
    first = subprocess.Popen([SCP, *sweep_args(d)], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    wait_until_ready(first, lambda: len(trial_ids(jdir)) >= 3)   # running, lock held
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=300)
    assert first.returncode == -signal.SIGKILL     # killed while it held the lock
    # the resume only has to take the dead process's lock: in-process is enough
    p = conftest_run_cli(*sweep_args(d, "--resume"))
    assert p.returncode == 0, p.stderr
    assert sorted(trial_ids(jdir)) == list(range(N_TRIALS))


# ---------------------------------------------------------------- 6. corruption
def _lines(jdir: Path) -> list[bytes]:
    return (jdir / "trials.jsonl").read_bytes().split(b"\n")[:-1]


def _write_lines(jdir: Path, lines: list[bytes], tail: bytes = b"") -> None:
    (jdir / "trials.jsonl").write_bytes(b"".join(ln + b"\n" for ln in lines) + tail)


def _trial_line(lines: list[bytes], k: int = 0) -> int:
    """Index of the k-th trial record."""
    idx = [i for i, ln in enumerate(lines) if b'"type":"trial"' in ln]
    return idx[k]


def _tamper(field: str, value):
    def edit(lines):
        i = _trial_line(lines, 5)
        rec = json.loads(lines[i])
        if callable(value):
            value(rec)
        else:
            rec[field] = value
        lines[i] = json.dumps(rec, separators=(",", ":")).encode()
        return lines, i + 1
    return edit


def _flip(lines):
    i = 6  # line 7
    b = bytearray(lines[i])
    b[len(b) // 2] ^= 0x5A
    lines[i] = bytes(b)
    return lines, i + 1


def _dup(lines):
    i = _trial_line(lines, 3)
    lines.insert(i + 1, lines[i])
    return lines, i + 2


def _blank(lines):
    lines.insert(4, b"")
    return lines, 5


def _p_above(rec):
    rec["p"][0] = 900.0


def _mean_shape(rec):
    rec["mean"] = [row[:5] for row in rec["mean"]]


#: corruption -> (edit of the lines: (lines, line number expected in the error), message)
CORRUPTIONS = {
    "flipped byte in line 7": (_flip, "the journal is damaged"),
    "config_id -1": (_tamper("config_id", -1), "config_id"),
    "config_id out of range": (_tamper("config_id", 99), "beyond the plan's 11"),
    "trial_id out of range": (_tamper("trial_id", 500), "beyond the plan's 33"),
    "p above the rig limit": (_tamper("p", _p_above), "is not configuration"),
    "mean of wrong shape": (_tamper("mean", _mean_shape), "6 finite numbers"),
    "string for a number": (_tamper("duration_s", "1.5"), "finite number"),
    "boolean for an integer": (_tamper("step", True), "must be an integer"),
    "settled without a mean": (_tamper("mean", None), "is null"),
    "a trial twice": (_dup, "recorded twice"),
    "an empty line": (_blank, "not a valid journal record"),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_a_corrupt_journal_line_is_an_error_naming_it_and_nothing_is_touched(
        name, base, tmp_path, capsys):
    d = copy_world(base, tmp_path)
    jdir = d / "ds.parquet.journal"
    edit, message = CORRUPTIONS[name]
    lines, lineno = edit(_lines(jdir))
    _write_lines(jdir, lines)
    before = digest(jdir)
    for extra in (["--resume"], ["--resume", "--dry-run"]):
        code, err = run_cli(sweep_args(d, *extra), capsys)
        assert code == 2, (name, err)
        assert f"trials.jsonl: line {lineno}" in err and message in err, (name, err)
        assert len(err.strip().splitlines()) == 1
        assert digest(jdir) == before, "a refused resume wrote to the journal"
    assert not (d / "ds.parquet").exists()


def test_only_a_torn_last_line_is_discarded_and_said_so(base, tmp_path, capsys):
    d = copy_world(base, tmp_path)
    jdir = d / "ds.parquet.journal"
    lines = _lines(jdir)
    last = _trial_line(lines, -1)
    torn_id = json.loads(lines[last])["trial_id"]
    # the last trial's line cut short mid-write, its transient rows written before it
    _write_lines(jdir, lines[:last], lines[last][:40])
    with open(jdir / "transients.bin", "ab") as fh:
        fh.write(b"\0" * 280)
    before = digest(jdir)
    code, err = run_cli(sweep_args(d, "--resume", "--dry-run", "--json"), capsys)
    assert code == 0, err
    assert "cut short" in err and "discarded" in err
    assert digest(jdir) == before, "--dry-run wrote to the journal"
    code, err = run_cli(sweep_args(d, "--resume", "--json"), capsys)
    assert code == 0, err
    assert "cut short" in err
    ids = trial_ids(jdir)
    assert sorted(ids) == list(range(N_TRIALS)) and ids[-1] == torn_id   # run again, once


def test_dry_run_never_writes_even_with_a_garbled_tail(base, tmp_path, capsys):
    d = copy_world(base, tmp_path)
    jdir = d / "ds.parquet.journal"
    with open(jdir / "trials.jsonl", "ab") as fh:
        fh.write(b'{"type": "tri\xff\xfe')
    with open(jdir / "transients.bin", "ab") as fh:
        fh.write(b"\1" * 100)
    before = digest(jdir)
    code, _ = run_cli(sweep_args(d, "--resume", "--dry-run"), capsys)
    assert code == 0
    assert digest(jdir) == before


def test_missing_header_or_truncated_transients_is_an_error(base, tmp_path, capsys):
    d = copy_world(base, tmp_path)
    jdir = d / "ds.parquet.journal"
    with open(jdir / "transients.bin", "r+b") as fh:
        fh.truncate(1000)
    code, err = run_cli(sweep_args(d, "--resume"), capsys)
    assert code == 2 and "transients.bin" in err and "damaged" in err, err
    (jdir / "header.json").unlink()
    code, err = run_cli(sweep_args(d, "--resume"), capsys)
    assert code == 2 and "not a sweep journal" in err, err


# ---------------------------------------------------------------- 7. outputs together
def test_a_full_disk_writing_the_transients_leaves_neither_output(base, tmp_path, capsys,
                                                                   monkeypatch):
    import pyarrow.parquet as pq

    d = copy_world(base, tmp_path)
    real = pq.write_table

    def full(table, where, *a, **k):
        if ".tr.parquet." in str(where):
            raise OSError(errno.ENOSPC, "No space left on device", str(where))
        return real(table, where, *a, **k)

    monkeypatch.setattr(pq, "write_table", full)
    code, err = run_cli(sweep_args(d, "--resume"), capsys)
    assert code == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "no space left on device" in lines[0]
    assert ".tr.parquet." in lines[0] and "--resume" in lines[0] and "scp sweep" in lines[0]
    assert not (d / "ds.parquet").exists() and not (d / "tr.parquet").exists()
    assert not list(d.glob(".*.tmp")), "temporary files left behind"
    monkeypatch.setattr(pq, "write_table", real)
    code, err = run_cli(sweep_args(d, "--resume"), capsys)
    assert code == 0, err
    assert (d / "ds.parquet").exists() and (d / "tr.parquet").exists()


def test_a_full_disk_in_the_journal_is_one_line_with_the_resume_command(base, tmp_path, capsys,
                                                                         monkeypatch):
    from scp.acquire import journal as jmod

    d = copy_world(base, tmp_path, journal=False)
    real = jmod._write_all
    calls = {"n": 0}

    def full(fd, data, name=None):
        calls["n"] += 1
        if calls["n"] > 12:
            raise OSError(errno.ENOSPC, "No space left on device", str(name))
        return real(fd, data, name)

    monkeypatch.setattr(jmod, "_write_all", full)
    code, err = run_cli(sweep_args(d), capsys)
    assert code == 1, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("scp: error: ") and "ds.parquet.journal/" in line
    assert "no space left on device" in line and "--resume" in line
    monkeypatch.setattr(jmod, "_write_all", real)
    code, err = run_cli(sweep_args(d, "--resume"), capsys)
    assert code == 0, err
    assert sorted(trial_ids(d / "ds.parquet.journal")) == list(range(N_TRIALS))


def test_orphans_of_a_killed_run_are_cleaned_but_a_live_writers_file_is_not(base, tmp_path,
                                                                            capsys):
    d = copy_world(base, tmp_path)
    orphans = [d / ".ds.parquet.k3j4h5.tmp", d / ".tr.parquet.a1b2c3.tmp"]
    for o in orphans:
        o.write_bytes(b"half a parquet file")
    half_journal = d / ".ds.parquet.journal.x9y8.tmp"
    half_journal.mkdir()
    (half_journal / "header.json").write_text("{")
    from scp.acquire.journal import UNLOCKED_ORPHAN_AGE_S
    old = time.time() - 2 * UNLOCKED_ORPHAN_AGE_S   # killed before it made its lock
    os.utime(half_journal, (old, old))
    in_progress = d / ".ds.parquet.journal.n0w1.tmp"    # another sweep's, being created
    in_progress.mkdir()
    live = d / ".ds.parquet.live01.tmp"
    live.write_bytes(b"")
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'rb'); "
         "fcntl.flock(f, fcntl.LOCK_EX); print('locked', flush=True); sys.stdin.read()",
         str(live)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        code, err = run_cli(sweep_args(d, "--resume"), capsys)
        assert code == 0, err
        assert not any(o.exists() for o in orphans)
        assert live.exists(), "a live writer's temporary file was removed"
    finally:
        holder.kill()
        holder.wait()
    # a new sweep (no journal yet) cleans half-built journal folders of a killed creation
    os.remove(d / "ds.parquet")
    shutil.rmtree(d / "ds.parquet.journal")
    code, err = run_cli(sweep_args(d), capsys)
    assert code == 0, err
    assert not half_journal.exists()
    assert in_progress.exists(), "another sweep's journal being created was removed"

