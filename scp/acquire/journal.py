"""The sweep's crash-safe, exclusive trial journal (``<output>.journal/``, ``scp.journal/1``).

- ``header.json`` -- written once (atomically): plan, rig config and calibration
  (path, sha256), seed, repeats, the configurations, the schedule hash, whether
  transients are recorded.
- ``trials.jsonl`` -- one JSON object per line, appended as things happen:
  ``{"type": "run", ...}`` at every start or resume, ``{"type": "vent", ...}`` per vent,
  ``{"type": "trial", "trial_id", "config_id", "pass_id", "repeat", "step", "run",
  "p", "p_prev", "t_command", "settled", "settle_time_s", "duration_s", "n_window",
  "mean", "wstd", "tr_offset", "tr_rows", "tracker_fault"}`` per trial (``mean``/``wstd``:
  per sensor the six window values relative to the calibration; null when unsettled;
  ``tracker_fault``: the trial timed out starved of poses, see
  :data:`scp.acquire.runner.MIN_POSE_COVERAGE`; such a record is kept but not done, the
  sweep stops with a RigFault and resume re-runs it).
- ``transients.bin`` -- float32 rows ``(t_s, x, y, z, roll, pitch, yaw)`` of the tip
  sensor, appended per trial before its line; the line's ``tr_offset``/``tr_rows`` say
  where its rows are.
- ``lock`` -- the pid of the process using the journal, which holds an exclusive
  ``flock`` on it for as long as it runs (the kernel releases it when the process dies,
  SIGKILL included). A second process is refused, naming that pid, before it reads or
  writes anything.

A trial's line is its commit record: it is written with one ``write`` call after the
transient bytes, so a SIGKILL either leaves the trial complete or absent. On opening, only
a torn *last* line (no newline: a write cut short) is discarded, and said so; any other
line that is not a valid record (not JSON, a trial id or configuration outside the plan, a
pressure that is not the configuration's, wrong shapes, strings for numbers, a trial twice
that a tracker fault did not send back to be re-run)
is an error naming the line. Transient bytes past the last committed trial are cut off.
What ``write`` has handed to the kernel survives the death of the process; against power
loss the files are fsync'd every :data:`FSYNC_EVERY_S` seconds and on exit. Opened
``read_only`` (``--dry-run``) a journal is read, never locked, repaired or written.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from scp import __version__
from scp.acquire.measure import TR_COLS
from scp.acquire.plan import ScheduledTrial
from scp.artefacts import now_iso
from scp.errors import InputError, ScpWarning

JOURNAL_SCHEMA = "scp.journal/1"
FSYNC_EVERY_S = 5.0
LOCK_NAME = "lock"


class JournalWarning(ScpWarning):
    """Something the journal repaired on opening (a torn last line)."""


def journal_dir(output: str | os.PathLike) -> Path:
    output = Path(output)
    return output.with_name(output.name + ".journal")


def schedule_hash(configs: np.ndarray, sched: list[list[ScheduledTrial]]) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.asarray(configs, dtype=float)).tobytes())
    ids = np.array([(t.trial_id, t.config_id, t.pass_id, t.repeat, t.step)
                    for p in sched for t in p], dtype=np.int64)
    h.update(ids.tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------- the lock
def _lock(folder: Path, create: bool) -> Any:
    """Take the journal's exclusive lock; return its open file (the lock lives as long as
    the file is open). Refuses, naming the holder's pid, when another process has it."""
    import fcntl

    path = folder / LOCK_NAME
    if create:
        # a new journal's lock file appears under its name already locked: another sweep's
        # clean_orphans, seeing it free between the open and the flock, would take the
        # half-built journal for a killed sweep's and remove it
        fresh = folder / (LOCK_NAME + ".new")
        fh = open(fresh, "a+")  # noqa: SIM115 - held for the run
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        os.rename(fresh, path)
        return fh
    try:
        fh = open(path, "r+")  # noqa: SIM115 - held for the run
    except FileNotFoundError:
        # a journal from before the lock existed: make its lock file (the only write
        # before the lock is held; two such openers then race for the same inode)
        fh = open(path, "a+")  # noqa: SIM115
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        holder = fh.read().strip() or "unknown"
        fh.close()
        raise InputError(f"{folder}: in use by another scp sweep (pid {holder}); wait for it "
                         "to finish or stop it, then resume") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh


def lock_holder(folder: Path) -> int | None:
    """The pid holding ``folder``'s lock, or None when it is free (or there is none)."""
    import fcntl

    try:
        fh = open(folder / LOCK_NAME)  # noqa: SIM115
    except OSError:
        return None
    with fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            text = fh.read().strip()
            return int(text) if text.isdigit() else -1
        return None


#: a half-built journal folder with no lock file yet is another sweep's creation in
#: progress (it makes the folder, then its lock, within milliseconds); only one older than
#: this was left by a kill in that gap
UNLOCKED_ORPHAN_AGE_S = 600.0


def _orphaned(tmp: Path) -> bool:
    """Whether ``tmp`` can be an orphan: it has its lock file (free or not is checked
    after), or it has none and is older than :data:`UNLOCKED_ORPHAN_AGE_S`."""
    if (tmp / LOCK_NAME).exists():
        return True
    try:
        return time.time() - tmp.stat().st_mtime > UNLOCKED_ORPHAN_AGE_S
    except OSError:
        return False


def clean_orphans(folder: Path) -> list[Path]:
    """Remove what a killed sweep left beside ``folder`` (its journal): half-built journal
    folders ``.<name>.*.tmp`` whose creator is gone (their lock is free)."""
    import shutil

    removed = []
    parent = folder.parent if str(folder.parent) else Path(".")
    for tmp in parent.glob(f".{folder.name}.*.tmp"):
        if not tmp.is_dir() or not _orphaned(tmp):
            continue
        if lock_holder(tmp) is None:
            shutil.rmtree(tmp, ignore_errors=True)
            removed.append(tmp)
    return removed


# ---------------------------------------------------------------- journal
class Journal:
    """Append-only trial journal in a folder; see the module docstring for the format.

    Use as a context manager (or call :meth:`close`): closing syncs the files and releases
    the lock."""

    def __init__(self, folder: Path, header: dict[str, Any], records: list[dict[str, Any]],
                 lock: Any = None):
        self.folder = folder
        self.header = header
        self.records = records
        self._lock = lock
        self._fd_lines: int | None = None
        self._fd_tr: int | None = None
        self._tr_rows = 0
        self._last_sync = time.monotonic()
        self.discarded_tail = 0  # bytes of a torn last line cut off on opening

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------ open / create
    @classmethod
    def create(cls, folder: Path, header: dict[str, Any]) -> Journal:
        """Create the journal folder atomically: it is built (and locked) under a unique
        temporary name and renamed into place complete, so a kill during creation leaves
        no half journal, and of two sweeps creating it at once one is refused."""
        import shutil
        import tempfile

        folder = Path(folder)
        if folder.exists():
            raise InputError(f"{folder}: already exists")
        clean_orphans(folder)
        parent = folder.parent if str(folder.parent) else Path(".")
        tmpdir = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=parent))
        os.chmod(tmpdir, 0o777 & ~_umask())
        lock = _lock(tmpdir, create=True)
        try:
            doc = {"schema": JOURNAL_SCHEMA, "scp_version": __version__, "created": now_iso()}
            doc.update(header)
            with open(tmpdir / "header.json", "w", encoding="utf-8") as fh:
                json.dump(doc, fh)
                fh.flush()
                os.fsync(fh.fileno())
            for name in ("trials.jsonl", "transients.bin"):
                with open(tmpdir / name, "ab") as fh:
                    os.fsync(fh.fileno())
            _fsync_dir(tmpdir)
            try:
                os.rename(tmpdir, folder)
            except OSError:
                if folder.exists():
                    holder = lock_holder(folder)
                    raise InputError(
                        f"{folder}: another scp sweep created this journal at the same time"
                        + (f" (pid {holder})" if holder else "")) from None
                raise
        except BaseException:
            lock.close()
            shutil.rmtree(tmpdir, ignore_errors=True)
            raise
        _fsync_dir(parent)
        j = cls(folder, doc, [], lock)
        j._open()
        return j

    @classmethod
    def open_existing(cls, folder: Path, read_only: bool = False) -> Journal:
        """Open a journal to continue it (locked; a torn last line and stray transient bytes
        are cut off) or, ``read_only``, to look at it (nothing is locked or written)."""
        folder = Path(folder)
        lock = None if read_only else _lock(folder, create=False)
        try:
            header = _read_header(folder)
            records, good_end, size = _read_lines(folder / "trials.jsonl", header)
            j = cls(folder, header, records, lock)
            j.discarded_tail = size - good_end
            if j.discarded_tail:
                warnings.warn(f"{folder / 'trials.jsonl'}: the last line was cut short by an "
                              f"interrupted write ({j.discarded_tail} bytes); discarded, its "
                              "trial is run again", JournalWarning, stacklevel=2)
            j._check_transients()
            if not read_only:
                if good_end != size:
                    with open(folder / "trials.jsonl", "r+b") as fh:
                        fh.truncate(good_end)
                j._repair_transients()
                j._open()
        except BaseException:
            if lock is not None:
                lock.close()
            raise
        return j

    def _committed_rows(self) -> int:
        end = 0
        for r in self.records:
            if r.get("type") == "trial" and r.get("tr_offset") is not None:
                end = max(end, int(r["tr_offset"]) + int(r["tr_rows"]))
        return end

    def _check_transients(self) -> None:
        path = self.folder / "transients.bin"
        rows = (path.stat().st_size if path.exists() else 0) // (TR_COLS * 4)
        end = self._committed_rows()
        if end > rows:
            raise InputError(f"{path}: has {rows} transient rows but the trials in "
                             f"trials.jsonl need {end}; the journal is damaged")
        self._tr_rows = end

    def _repair_transients(self) -> None:
        path = self.folder / "transients.bin"
        end = self._committed_rows()
        size = path.stat().st_size if path.exists() else 0
        if size != end * TR_COLS * 4:
            with open(path, "ab") as fh:
                fh.truncate(end * TR_COLS * 4)
        self._tr_rows = end

    def _open(self) -> None:
        flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT
        self._fd_lines = os.open(self.folder / "trials.jsonl", flags, 0o644)
        self._fd_tr = os.open(self.folder / "transients.bin", flags, 0o644)
        self._tr_rows = max(self._tr_rows,
                            os.fstat(self._fd_tr).st_size // (TR_COLS * 4))

    # ------------------------------------------------------------ writing
    def append(self, record: dict[str, Any], transient: np.ndarray | None = None) -> None:
        if self._fd_lines is None or self._fd_tr is None:
            raise RuntimeError(f"{self.folder}: journal is not open for writing")
        if transient is not None:
            data = np.ascontiguousarray(transient, dtype=np.float32)
            record["tr_offset"] = self._tr_rows
            record["tr_rows"] = int(data.shape[0])
            _write_all(self._fd_tr, data.tobytes(), self.folder / "transients.bin")
            self._tr_rows += int(data.shape[0])
        line = (json.dumps(record, allow_nan=False, separators=(",", ":")) + "\n").encode()
        _write_all(self._fd_lines, line, self.folder / "trials.jsonl")
        self.records.append(record)
        if time.monotonic() - self._last_sync > FSYNC_EVERY_S:
            self.sync()

    def sync(self) -> None:
        for fd, name in ((self._fd_tr, "transients.bin"), (self._fd_lines, "trials.jsonl")):
            if fd is not None:
                try:
                    os.fsync(fd)
                except OSError as exc:
                    raise OSError(exc.errno, exc.strerror, str(self.folder / name)) from None
        self._last_sync = time.monotonic()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sync()
        for fd in (self._fd_tr, self._fd_lines):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._fd_lines = self._fd_tr = None
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    # ------------------------------------------------------------ reading
    def trials(self) -> list[dict[str, Any]]:
        """Committed trial records, each trial id once; a trial a tracker fault left without
        samples (``tracker_fault``) is not one: it is re-run on resume."""
        return [r for r in self.records if r.get("type") == "trial"
                and not r.get("tracker_fault")]

    def done_ids(self) -> set[int]:
        return {r["trial_id"] for r in self.trials()}

    def n_runs(self) -> int:
        return sum(1 for r in self.records if r.get("type") == "run")

    def transient_rows(self) -> np.ndarray:
        path = self.folder / "transients.bin"
        data = np.fromfile(path, dtype=np.float32)
        return data[: (len(data) // TR_COLS) * TR_COLS].reshape(-1, TR_COLS)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write_all(fd: int, data: bytes, name: Path | None = None) -> None:
    view = memoryview(data)
    while view:
        try:
            n = os.write(fd, view)
        except OSError as exc:  # a full disk names the file
            if name is None:
                raise
            raise OSError(exc.errno, exc.strerror, str(name)) from None
        view = view[n:]


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _read_header(folder: Path) -> dict[str, Any]:
    hpath = folder / "header.json"
    try:
        header = json.loads(hpath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{folder}: not a sweep journal (no header.json)") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{hpath}: unreadable journal header ({exc})") from None
    if not isinstance(header, dict):
        raise InputError(f"{hpath}: the journal header must be a JSON object")
    if header.get("schema") != JOURNAL_SCHEMA:
        raise InputError(f"{hpath}: field 'schema' is {header.get('schema')!r}, "
                         f"expected '{JOURNAL_SCHEMA}'")
    return header


def _read_lines(path: Path, header: dict[str, Any]
                ) -> tuple[list[dict[str, Any]], int, int]:
    """Parse and check the journal lines: (records, end of the last whole line, size).

    Only a last line without its newline (a write cut short) is left out; any other bad
    line is an InputError naming it."""
    if not path.exists():
        raise InputError(f"{path}: is missing; the journal is damaged")
    raw = path.read_bytes()
    check = _RecordCheck(header)
    out: list[dict[str, Any]] = []
    pos = 0
    lineno = 0
    while pos < len(raw):
        nl = raw.find(b"\n", pos)
        if nl < 0:
            break  # torn last line
        lineno += 1
        try:
            rec = json.loads(raw[pos:nl])
        except (ValueError, RecursionError):
            raise InputError(f"{path}: line {lineno} is not a valid journal record (not "
                             "JSON); the journal is damaged: restore it or delete it to "
                             "start again") from None
        problem = check(rec)
        if problem:
            raise InputError(f"{path}: line {lineno}: {problem}; the journal is damaged: "
                             "restore it or delete it to start again")
        out.append(rec)
        pos = nl + 1
    return out, pos, len(raw)


class _RecordCheck:
    """Validates journal records against the header (the plan's configurations, the
    number of trials and sensors): returns a problem or an empty string."""

    def __init__(self, header: dict[str, Any]):
        configs = header.get("configs")
        self.configs = None
        if isinstance(configs, list) and configs:
            with contextlib.suppress(TypeError, ValueError):
                arr = np.array(configs, dtype=float)
                if arr.ndim == 2:
                    self.configs = arr
        n = header.get("n_trials")
        self.n_trials = n if isinstance(n, int) and not isinstance(n, bool) else None
        sensors = header.get("sensors")
        self.n_sensors = len(sensors) if isinstance(sensors, list) else None
        self.seen: set[int] = set()

    def __call__(self, rec: Any) -> str:
        if not isinstance(rec, dict):
            return "not a JSON object"
        kind = rec.get("type")
        if kind == "run":
            return ""
        if kind == "vent":
            return (_num(rec, "duration_s", lo=0.0) or _flag(rec, "settled")
                    or _int(rec, "pass_id", lo=0))
        if kind != "trial":
            return f"unknown record type {_short(kind)}"
        for key in ("trial_id", "config_id", "pass_id", "repeat", "step", "n_window"):
            problem = _int(rec, key, lo=0)
            if problem:
                return problem
        tid, cid = rec["trial_id"], rec["config_id"]
        if self.n_trials is not None and tid >= self.n_trials:
            return f"trial_id {tid} is beyond the plan's {self.n_trials} trials"
        if tid in self.seen:
            return f"trial {tid} is recorded twice"
        fault = rec.get("tracker_fault", False)
        if not isinstance(fault, bool):
            return f"field 'tracker_fault' must be true or false, got {_short(fault)}"
        problem = (_flag(rec, "settled") or _num(rec, "duration_s", lo=0.0)
                   or _num(rec, "t_command") or _num(rec, "settle_time_s", lo=0.0,
                                                     null=not rec["settled"])
                   or _int(rec, "jumps", lo=0, null=True)
                   or _int(rec, "tr_rows", lo=0) or _int(rec, "tr_offset", lo=0, null=True))
        if problem:
            return problem
        n_act = None
        if self.configs is not None:
            if cid >= len(self.configs):
                return f"config_id {cid} is beyond the plan's {len(self.configs)} configurations"
            n_act = self.configs.shape[1]
        for key in ("p", "p_prev", "p_sent") if "p_sent" in rec else ("p", "p_prev"):
            problem = _vector(rec, key, n_act)
            if problem:
                return problem
        if self.configs is not None and not np.array_equal(np.array(rec["p"], float),
                                                           self.configs[cid]):
            return (f"trial {tid}: 'p' {rec['p']} is not configuration {cid} "
                    f"{self.configs[cid].tolist()}")
        for key in ("mean", "wstd"):
            value = rec.get(key)
            if value is None:
                if rec["settled"]:
                    return f"trial {tid} is settled but field '{key}' is null"
                continue
            problem = _matrix(value, key, self.n_sensors)
            if problem:
                return f"trial {tid}: {problem}"
        if not fault:   # a tracker-fault record is re-run: its trial may come again
            self.seen.add(tid)
        return ""


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    return abs(v) < 1e300 if isinstance(v, int) else math.isfinite(v)


def _bounded(rec: dict[str, Any], key: str, ok: Any, what: str, lo: float | None,
             null: bool) -> str:
    """'' when ``rec[key]`` passes ``ok`` (and is at least ``lo``; None too if ``null``),
    else the message naming the field."""
    v = rec.get(key)
    if v is None and null:
        return ""
    if not ok(v):
        return f"field '{key}' must be {what}, got {_short(v)}"
    if lo is not None and v < lo:
        return f"field '{key}' must be at least {lo:g}, got {v}"
    return ""


def _int(rec: dict[str, Any], key: str, lo: int | None = None, null: bool = False) -> str:
    return _bounded(rec, key, _is_int, "an integer", lo, null)


def _num(rec: dict[str, Any], key: str, lo: float | None = None, null: bool = False) -> str:
    return _bounded(rec, key, _is_num, "a finite number", lo, null)


def _flag(rec: dict[str, Any], key: str) -> str:
    v = rec.get(key)
    return "" if isinstance(v, bool) else f"field '{key}' must be true or false, got {_short(v)}"


def _vector(rec: dict[str, Any], key: str, n: int | None) -> str:
    v = rec.get(key)
    if not isinstance(v, list) or not all(_is_num(x) for x in v) or not v:
        return f"field '{key}' must be a list of finite numbers, got {_short(v)}"
    if n is not None and len(v) != n:
        return f"field '{key}' has {len(v)} values, the plan's configurations have {n}"
    return ""


def _matrix(v: Any, key: str, n_sensors: int | None) -> str:
    ok = (isinstance(v, list) and v and all(
        isinstance(row, list) and len(row) == 6 and all(_is_num(x) for x in row) for row in v))
    if not ok:
        return f"field '{key}' must be a list of 6 finite numbers per sensor"
    if n_sensors is not None and len(v) != n_sensors:
        return f"field '{key}' has {len(v)} sensors, the journal's rig has {n_sensors}"
    return ""
