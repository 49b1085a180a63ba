"""Shared fixtures and helpers of the test suite.

- ``ROOT``, ``SIM_YAML``, ``SMALL_PLAN``, ``DEMO_PLAN``: the repository and its configs.
- :func:`run_scp` / fixture ``scp_proc``: ``python -m scp.cli ARGS`` in a subprocess, for the
  few end-to-end tests that need a real process (exit status through the interpreter, signals,
  start-up cost, stdio of a separate program).
- :func:`run_cli` / fixture ``cli``: the same command line in-process (``scp.cli.main``), with
  stdout and stderr captured; the result has ``returncode``, ``stdout`` and ``stderr`` like a
  ``subprocess.CompletedProcess``, so policy tests run without an interpreter start-up.
- ``sim_small``: calibration, dataset, transients and model of the simulated rig on the
  small plan (``configs/sweeps/small.yaml``).
- ``sim_demo``: the same on the demo plan's design (``configs/sweeps/demo.yaml``, 243
  configurations, here 1 repeat each, no transients) with the affine and the CV-chosen basis
  model.
- Both are built once per test run, shared by the xdist workers (:func:`built_once`).

The UDP helpers are in :mod:`tests.udp_helpers` (``tests`` is a package, so test modules
import shared helpers by name, no ``sys.path`` edits).
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIM_YAML = ROOT / "configs" / "rigs" / "sim.yaml"
SMALL_PLAN = ROOT / "configs" / "sweeps" / "small.yaml"
DEMO_PLAN = ROOT / "configs" / "sweeps" / "demo.yaml"
SCP = [sys.executable, "-m", "scp.cli"]


def run_scp(*args: Any, cwd: Path | str | None = None, timeout: float = 300,
            check: int | None = None) -> subprocess.CompletedProcess:
    """Run ``scp ARGS`` as a separate process (text stdout/stderr captured).

    ``check``: the exit status expected (asserted, with stderr in the message)."""
    proc = subprocess.run([*SCP, *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)
    if check is not None:
        assert proc.returncode == check, proc.stderr
    return proc


@dataclass(frozen=True)
class CliResult:
    """What an in-process ``scp`` run returned (the fields of a CompletedProcess)."""

    returncode: int
    stdout: str
    stderr: str


def interruptible() -> None:
    """``preexec_fn`` of a child a test will send SIGINT: SIGINT at its default action. A
    suite started in the background by a non-interactive shell (``make test &``, a CI
    step) inherits SIGINT ignored, and so does every child; Python then installs no
    KeyboardInterrupt handler and the child never sees the Ctrl-C."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def wait_until_ready(proc: subprocess.Popen, ready: Callable[[], bool]) -> None:
    """Poll until the child says it is ready (``ready()``: something it wrote, such as
    journal lines). A child that exits first fails the test with its stderr; the 300 s
    bound only keeps a hung child from hanging the suite, it is not a timing margin."""
    import time

    end = time.monotonic() + HANG_S
    while not ready():
        if proc.poll() is not None or time.monotonic() > end:
            err = proc.stderr.read() if proc.stderr else ""
            pytest.fail(f"the child exited ({proc.returncode}) or hung before it was ready; "
                        f"stderr: {err}")
        time.sleep(0.01)


#: wall seconds after which a step of a test counts as hung (far above any plausible run,
#: on any machine, at any load): a hang guard that reports a hang, never a speed bound
HANG_S = 300


@contextlib.contextmanager
def hang_guard(what: str, seconds: int = HANG_S) -> Iterator[None]:
    """Fail the test with "hung" if the block runs ``seconds`` (SIGALRM; main thread)."""
    import signal

    def hung(signum: int, frame: Any) -> None:
        pytest.fail(f"{what} hung: still running after {seconds} s", pytrace=False)

    old = signal.signal(signal.SIGALRM, hung)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def run_cli(*args: Any, cwd: Path | str | None = None, check: int | None = None) -> CliResult:
    """Run ``scp ARGS`` in this process through :func:`scp.cli.main`.

    stdout and stderr are captured (rich's console is created afresh on the captured stream,
    as in a process whose stderr is not a terminal); ``cwd`` is entered for the run only.
    ``check``: the exit status expected (asserted, with stderr in the message)."""
    from scp import console
    from scp.cli import main

    out, err = io.StringIO(), io.StringIO()
    saved = console._console
    console._console = None
    here = os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main([str(a) for a in args])
                code: Any = 0
            except SystemExit as exc:
                code = exc.code
    finally:
        os.chdir(here)
        console._console = saved
    if code is None:
        code = 0
    elif not isinstance(code, int):  # sys.exit("message"): printed, status 1
        err.write(f"{code}\n")
        code = 1
    result = CliResult(code, out.getvalue(), err.getvalue())
    if check is not None:
        assert result.returncode == check, result.stderr
    return result


@pytest.fixture(scope="session")
def scp_proc() -> Callable[..., subprocess.CompletedProcess]:
    """:func:`run_scp`: the command line in a subprocess."""
    return run_scp


@pytest.fixture(scope="session")
def cli() -> Callable[..., CliResult]:
    """:func:`run_cli`: the command line in-process."""
    return run_cli


@dataclass(frozen=True)
class SimRun:
    """Artefacts of one simulated-rig pipeline run, in ``folder``."""

    folder: Path
    rig: Path
    plan: Path
    calibration: Path
    dataset: Path
    transients: Path | None
    model: Path


def built_once(tmp_path_factory, name: str, build: Callable[[Path], None]) -> Path:
    """A folder of artefacts that ``build(folder)`` makes once per test run.

    Alone, that is once per session. Under pytest-xdist (``make test`` runs 2 workers) the
    workers share the run's base temporary folder: the first to ask builds under a file lock,
    the others wait and reuse it, so each simulated run is paid once, not once per worker.
    The folder is read-only for the tests: copy a file before changing it."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):   # not under xdist
        d = tmp_path_factory.mktemp(name)
        build(d)
        return d
    from filelock import FileLock

    root = tmp_path_factory.getbasetemp().parent
    d, done = root / name, root / f"{name}.done"
    with FileLock(str(root / f"{name}.lock")):
        if not done.exists():
            if d.exists():            # a worker died mid-build: start again
                import shutil

                shutil.rmtree(d)
            d.mkdir()
            build(d)
            done.touch()
    return d


def _build_sim_small(d: Path) -> None:
    run_cli("calibrate", "--rig", SIM_YAML, "--seed", 3, "-o", d / "calibration.yaml", check=0)
    run_cli("sweep", "--rig", SIM_YAML, "--calibration", d / "calibration.yaml", "--plan",
            SMALL_PLAN, "--seed", 3, "--transients", d / "transients.parquet", "-o",
            d / "dataset.parquet", check=0)
    run_cli("identify", d / "dataset.parquet", "-o", d / "model.yaml", check=0)


@pytest.fixture(scope="session")
def sim_small(tmp_path_factory) -> SimRun:
    """calibrate -> sweep (small plan, with transients) -> identify, once per run (seed 3).
    Read-only for the tests: copy a file before changing it."""
    d = built_once(tmp_path_factory, "sim_small", _build_sim_small)
    return SimRun(d, SIM_YAML, SMALL_PLAN, d / "calibration.yaml", d / "dataset.parquet",
                  d / "transients.parquet", d / "model.yaml")


def _build_sim_demo(d: Path) -> None:
    # one repeat of each configuration: repeats average ~0.2 mm of tracker noise, which no
    # test of this fixture resolves, and cost two thirds of the sweep
    plan = d / "demo-1-repeat.yaml"
    text = DEMO_PLAN.read_text()
    assert "\nrepeats: 3\n" in text
    plan.write_text(text.replace("\nrepeats: 3\n", "\nrepeats: 1\n"))
    run_cli("calibrate", "--rig", SIM_YAML, "--seed", 2, "-o", d / "cal.yaml", check=0)
    run_cli("sweep", "--rig", SIM_YAML, "--calibration", d / "cal.yaml", "--plan", plan,
            "--seed", 2, "-o", d / "ds.parquet", check=0)
    run_cli("identify", d / "ds.parquet", "-o", d / "affine.yaml", check=0)
    run_cli("identify", d / "ds.parquet", "--basis", "auto", "-o", d / "basis.yaml", check=0)


@pytest.fixture(scope="session")
def sim_demo(tmp_path_factory) -> SimRun:
    """calibrate -> sweep (the demo plan's 243 configurations, 1 repeat each, no
    transients) -> identify (affine ``model`` and the CV-chosen basis,
    ``folder / "basis.yaml"``), once per run (seed 2)."""
    d = built_once(tmp_path_factory, "sim_demo", _build_sim_demo)
    return SimRun(d, SIM_YAML, d / "demo-1-repeat.yaml", d / "cal.yaml", d / "ds.parquet", None,
                  d / "affine.yaml")


def pytest_collection_modifyitems(config, items) -> None:
    """Under ``--dist loadgroup`` (``make test``), the tests of a module that share a
    module-scoped fixture run on one xdist worker, so the fixture (a simulated sweep, a served
    pipeline) is built once; every other test is scheduled on its own."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        shared = any(d.scope == "module" for defs in info.name2fixturedefs.values()
                     for d in defs)
        if shared and not item.get_closest_marker("xdist_group"):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
