"""Solving targets in batches: constant memory, serially or on a Dask cluster.

:func:`solve_batches` takes targets as an iterator of batches (``scp.targets.
iter_target_batches`` streams a CSV or Parquet file), solves each with the same solver
(:func:`solve_batch`, a pure function of the solver, the model and the arrays) and hands
each :class:`~scp.solve.result.SolveResult` to a sink in the targets' order: a Parquet
table written batch by batch (``scp.artefacts.parquet_stream``: a temporary file renamed
at the end, removed on any exception or Ctrl-C), and the caller's ``on_batch`` (rows on
stdout, the first records for JSON). The summary is summed over the batches. Memory is a
few batches, whatever the number of targets.

With ``scheduler`` (:func:`open_scheduler`: ``local:N``, a ``LocalCluster`` of N worker
processes, or a scheduler address ``tcp://host:8786``) the batches are solved by
``dask.distributed`` workers, at most two per worker in flight, and written in order; the
solver is a pure function over arrays and every batch is solved alone, so the output is
the serial run's row for row (the solvers are batch invariant: tests/test_solve_stream.py).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.errors import InputError
from scp.solve.result import SolveResult

#: how to get the optional Dask engine (one line, the --scheduler error)
DASK_HINT = "install the Dask extra: pip install 'scp[dask]'"

#: a local cluster's housekeeping, slowed or off: the worker's statistical profiler (a
#: stack sample every 10 ms), the event-loop tick (every 20 ms in every process), the
#: system and memory monitors, work stealing (batches are handed out two per worker in
#: order, there is nothing to steal). Beside two busy workers Dask's own CPU fell from 70
#: to 13 ms a second of wall (benchmarks/solve_scale.py --housekeeping; README.md)
QUIET = {"distributed.worker.profile.enabled": False,
         "distributed.admin.tick.interval": "1s",
         "distributed.admin.system-monitor.interval": "5s",
         "distributed.worker.memory.monitor-interval": "1s",
         "distributed.scheduler.work-stealing": False}


def solve_batch(solver: Any, model: Any, targets: np.ndarray, names: list[str],
                mode: str) -> SolveResult:
    """One batch: the solutions with their table's columns computed (so a Dask worker
    returns them ready to write)."""
    res = SolveResult.of(solver.solve(targets, mode), model, targets, names)
    res.columns()
    return res


@contextlib.contextmanager
def open_scheduler(spec: str) -> Iterator[Any]:
    """A ``dask.distributed.Client`` for ``spec``: ``local:N`` starts a LocalCluster of N
    single-threaded worker processes on this machine (closed on exit), anything else is a
    scheduler's address (``tcp://host:8786``). InputError naming ``scheduler`` when Dask
    is not installed or ``spec`` is malformed."""
    spec = str(spec).strip()
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InputError(f"scheduler {spec}: Dask is not installed; {DASK_HINT}",
                         argument="scheduler") from None
    if spec.startswith("local:"):
        try:
            n = int(spec[len("local:"):])
        except ValueError:
            n = 0
        if not 1 <= n <= 1024:
            raise InputError(f"scheduler {spec!r}: expected local:N with N workers (1 to "
                             "1024) or a scheduler address such as tcp://host:8786",
                             argument="scheduler")
        import dask

        # one BLAS thread a worker, and glibc's own malloc trimming: dask's default
        # MALLOC_TRIM_THRESHOLD_=65536 returns every large temporary array to the kernel,
        # and the solver's page faults then cost as much system time as it computes
        environ = {k: v for k, v in
                   dask.config.get("distributed.nanny.pre-spawn-environ", {}).items()
                   if k != "MALLOC_TRIM_THRESHOLD_"}
        with dask.config.set({"distributed.nanny.pre-spawn-environ": environ, **QUIET}), \
                LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                             dashboard_address=None) as cluster, Client(cluster) as client:
            yield client
        return
    if "://" not in spec and ":" not in spec:
        raise InputError(f"scheduler {spec!r}: expected local:N or a scheduler address such "
                         "as tcp://host:8786", argument="scheduler")
    try:
        client = Client(spec, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"scheduler {spec}: cannot connect ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})",
                         argument="scheduler") from None
    with client:
        yield client


def limited_blas(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` with BLAS held to one thread (a worker process per core, not threads)."""
    def run(*args: Any) -> Any:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1):
            return fn(*args)
    return run


def in_order(client: Any, fn: Callable[..., Any], calls: Iterable[tuple]) -> Iterator[Any]:
    """``fn(*args)`` for each ``args`` of ``calls`` on the cluster, yielded in the calls'
    order, with at most two calls per worker in flight (so a stream of batches stays a few
    batches in memory); pending calls are cancelled if the consumer stops."""
    from collections import deque

    workers = max(len(client.scheduler_info().get("workers", {})), 1)
    pending: deque[Any] = deque()
    try:
        for args in calls:
            pending.append(client.submit(fn, *args, pure=False))
            if len(pending) >= 2 * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for f in pending:
            f.cancel()


def _distributed(client: Any, solver: Any, model: Any, batches: Iterable[Any], mode: str
                 ) -> Iterator[SolveResult]:
    """The batches solved on the cluster, in their order (:func:`in_order`)."""
    [solver_f] = client.scatter([solver], broadcast=True)
    [model_f] = client.scatter([model], broadcast=True)
    return in_order(client, limited_blas(solve_batch),
                    ((solver_f, model_f, T, names, mode) for T, names in batches))


def array_batches(targets: np.ndarray, names: list[str], batch_rows: int | None = None
                  ) -> Iterator[tuple[np.ndarray, list[str]]]:
    """Targets in memory as the batches :func:`solve_batches` takes."""
    from scp.targets import BATCH_ROWS

    step = batch_rows or BATCH_ROWS
    for s in range(0, len(targets), step):
        yield targets[s:s + step], names[s:s + step]


@dataclass
class StreamedSolve:
    """What :func:`solve_batches` returns: the summary summed over the batches."""

    summary: dict[str, Any]


def _merge(total: dict[str, Any] | None, part: dict[str, Any]) -> dict[str, Any]:
    if total is None:
        return dict(part)
    for k in ("targets", "reachable", "unreachable", "extrapolating"):
        total[k] += part[k]
    for k in ("max_residual_mm", "max_kkt_stationarity"):
        total[k] = max(total[k], part[k])
    return total


def solve_batches(model: Any, batches: Iterable[tuple[np.ndarray, list[str]]],
                  output: str | os.PathLike | None = None, mode: str = "least-norm", *,
                  p_min: dict[str, float] | None = None, p_max: dict[str, float] | None = None,
                  weights: dict[str, float] | None = None, reach_tol: float = 1e-6,
                  made_from: dict[str, Any] | None = None, scheduler: str | None = None,
                  total: int | None = None,
                  progress: Callable[[int, int, str], None] | None = None,
                  on_batch: Callable[[SolveResult], None] | None = None) -> StreamedSolve:
    """Solve ``batches`` of (targets (k, m), names) on ``model`` and write the
    ``scp.solutions/1`` table to ``output`` (Parquet) batch by batch, if given; call
    ``on_batch`` with each batch's :class:`SolveResult` in order and ``progress(done,
    total, "")`` after each (``total``: the expected number of targets, None if unknown).
    ``scheduler``: solve on Dask (:func:`open_scheduler`). Returns the summary."""
    from scp.solve import MODES, solver_for

    if mode not in MODES:
        raise InputError(f"mode {mode!r}: must be one of {', '.join(MODES)}", argument="mode")
    solver = solver_for(model, p_min, p_max, weights, reach_tol=reach_tol)
    made_from = dict(made_from or {})
    with contextlib.ExitStack() as stack:
        write = None
        if output is not None:
            from scp.artefacts import parquet_stream
            from scp.solve.result import table_meta

            write = stack.enter_context(parquet_stream(
                output, "solutions", inputs=made_from, meta=table_meta(model, mode, reach_tol)))
        if scheduler is not None:
            client = stack.enter_context(open_scheduler(scheduler))
            results: Iterable[SolveResult] = _distributed(client, solver, model, batches, mode)
        else:
            results = (solve_batch(solver, model, T, names, mode) for T, names in batches)
        summary: dict[str, Any] | None = None
        done = 0
        if progress is not None and total:
            progress(0, total, "")
        for res in results:
            if write is not None:
                write(res.columns())
            if on_batch is not None:
                on_batch(res)
            summary = _merge(summary, res.summary(output))
            done += len(res)
            if progress is not None:
                progress(done, max(total or 0, done), "")
        if summary is None:
            raise InputError("targets: no targets", argument="targets")
    return StreamedSolve(summary)


def solve_file(model: Any, targets: str | os.PathLike, output: str | os.PathLike | None = None,
               mode: str = "least-norm", *, made_from: dict[str, Any] | None = None,
               batch_rows: int | None = None, **options: Any) -> StreamedSolve:
    """:func:`solve_batches` over a targets file (CSV and Parquet read in record batches,
    ``scp.targets.iter_target_batches``); the file is recorded as ``targets`` in the
    table's ``made_from``. ``options``: those of :func:`solve_batches`."""
    from scp.targets import BATCH_ROWS, count_targets, iter_target_batches

    batches = iter_target_batches(targets, model.outputs, batch_rows or BATCH_ROWS)
    return solve_batches(model, batches, output, mode,
                         made_from={**(made_from or {}), "targets": targets},
                         total=count_targets(targets), **options)
