"""`scp solve --targets` streamed (issue 24 part 2) and on Dask (part 3): record batches
in, Parquet batch by batch out, the same answers whatever the batching, no half-written
output when interrupted, Dask's output the serial run's row for row."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import scp
from scp.artefacts import read_parquet
from scp.model import load_model
from scp.targets import MAX_TARGETS, iter_target_batches, load_targets
from tests.conftest import SCP, interruptible, wait_until_ready
from tests.conftest import run_cli as cli

ROOT = Path(__file__).resolve().parents[1]
AFFINE = ROOT / "configs" / "models" / "example-affine.yaml"
BASIS = ROOT / "benchmarks" / "models" / "demo-quadratic.yaml"


def targets_of(model_path: Path, n: int, seed: int = 0, far: int = 5) -> np.ndarray:
    """n targets: the model's images of random pressures, every ``far``-th moved 60 mm
    (mostly unreachable)."""
    m = load_model(model_path)
    rng = np.random.default_rng(seed)
    T = m.predict(rng.uniform(m.p_min, m.p_max, size=(n, len(m.inputs))))
    T[::far] += 60.0
    return T


def write_csv(path: Path, T: np.ndarray, blank_every: int = 0) -> Path:
    lines = ["name,x_mm,y_mm,z_mm"]
    for i, (a, b, c) in enumerate(T.tolist()):
        if blank_every and i % blank_every == 0:
            lines.append("")
        lines.append(f"n{i},{a!r},{b!r},{c!r}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_more_targets_than_the_in_memory_limit_stream_to_parquet(tmp_path):
    """A CSV of MAX_TARGETS + 20,000 targets (the limit that protects the in-memory paths)
    is solved in record batches: every row, in order, with its name, and each row the
    answer scp.solve gives for that target in memory."""
    n = MAX_TARGETS + 20_000
    T = targets_of(AFFINE, n)
    src = write_csv(tmp_path / "t.csv", T)
    out = tmp_path / "s.parquet"
    r = cli("solve", "--model", AFFINE, "--targets", src, "-o", out)
    assert r.returncode == 0, r.stderr
    assert f"solved {n} targets" in r.stdout
    frame, meta = read_parquet(out, "solutions")
    assert len(frame) == n and frame["name"].iloc[-1] == f"n{n - 1}"
    np.testing.assert_array_equal(frame[["target_x_mm", "target_y_mm", "target_z_mm"]], T)
    pick = np.r_[0:5, 70_000:70_005, n - 5:n]
    ref = scp.solve(load_model(AFFINE), T[pick])
    np.testing.assert_array_equal(frame[[f"p{i}_kpa" for i in range(1, 7)]].to_numpy()[pick],
                                  ref.pressures)
    assert meta["made_from"]["targets"]["path"] == str(src)
    assert not list(tmp_path.glob(".s.parquet.*"))


def test_csv_and_parquet_batches_give_load_targets_rows_and_names(tmp_path):
    T = targets_of(AFFINE, 1000)
    src = write_csv(tmp_path / "t.csv", T, blank_every=97)
    pd.DataFrame({"name": [f"q{i}" for i in range(1000)], "x": T[:, 0], "y": T[:, 1],
                  "z": T[:, 2]}).to_parquet(tmp_path / "t.parquet", row_group_size=300)
    outputs = load_model(AFFINE).outputs
    for path, prefix in ((src, "n"), (tmp_path / "t.parquet", "q")):
        parts = list(iter_target_batches(path, outputs, batch_rows=64))
        assert max(len(t) for t, _ in parts) <= 64
        got = np.concatenate([t for t, _ in parts])
        np.testing.assert_array_equal(got, T)
        assert [nm for _, names in parts for nm in names] == [f"{prefix}{i}" for i in range(1000)]
        np.testing.assert_array_equal(load_targets(path, outputs)[0], T)


@pytest.mark.parametrize("bad,needle", [
    ("abc", "line {line}, field 'y': 'abc' is not a number"),
    ("inf", "line {line}, field 'y': 'inf' is not finite"),
    ("1e400", "line {line}, field 'y'"),
])
def test_a_bad_cell_deep_in_a_streamed_csv_is_named_by_its_line(tmp_path, bad, needle):
    """The batched reader hands a problem to the reference reader, which names the file's
    line (blank lines counted, the header is line 1) and field; nothing is written."""
    T = targets_of(AFFINE, 3000)
    src = write_csv(tmp_path / "t.csv", T, blank_every=500)
    lines = src.read_text().splitlines()
    k = 2900 + 1 + 6   # the 2900th target's line: header + 6 blank lines before it
    assert lines[k - 1].startswith("n2899,")
    cells = lines[k - 1].split(",")
    cells[2] = bad
    lines[k - 1] = ",".join(cells)
    src.write_text("\n".join(lines) + "\n")
    out = tmp_path / "s.parquet"
    r = cli("solve", "--model", AFFINE, "--targets", src, "-o", out)
    assert r.returncode == 2, r.stderr
    assert needle.format(line=k) in r.stderr and str(src) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob(".s.parquet.*"))


def test_short_line_and_text_in_parquet_are_named(tmp_path):
    src = tmp_path / "t.csv"
    src.write_text("x,y,z\n1,2,3\n4,5\n")
    r = cli("solve", "--model", AFFINE, "--targets", src, "-o", tmp_path / "s.parquet")
    assert r.returncode == 2 and "line 3 has 2 fields, header has 3" in r.stderr
    pq_src = tmp_path / "t.parquet"
    pd.DataFrame({"x": [1.0, 2.0], "y": ["3", "oops"], "z": [1.0, 1.0]}).to_parquet(pq_src)
    r = cli("solve", "--model", AFFINE, "--targets", pq_src, "-o", tmp_path / "s.parquet")
    assert r.returncode == 2 and "row 1, field 'y': '3' is not a number" in r.stderr
    assert not (tmp_path / "s.parquet").exists()


@settings(max_examples=15, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=6))
def test_basis_answers_do_not_depend_on_the_batching(sizes):
    """The same target, alone or in batches of any sizes, gets the same pressures to the
    last bit (GaussNewtonLSQ is batch invariant; the streamed run relies on it)."""
    from scp.solve import solver_for
    from scp.solve.stream import array_batches, solve_batch

    T = TARGETS_BASIS
    model = load_model(BASIS)
    solver = solver_for(model)
    whole = solver.solve(T)
    cuts = np.cumsum(sizes)
    cuts = cuts[cuts < len(T)]
    parts = [solve_batch(solver, model, t, ["x"] * len(t), "least-norm")
             for t in np.split(T, cuts)]
    got = np.concatenate([p.pressures for p in parts])
    np.testing.assert_array_equal(got, whole.pressures)
    alone = solver.solve(T[3:4])
    np.testing.assert_array_equal(alone.pressures[0], whole.pressures[3])
    assert sum(len(t) for t, _ in array_batches(T, ["x"] * len(T), 7)) == len(T)


TARGETS_BASIS = targets_of(BASIS, 60, seed=3, far=4)


def test_csv_rows_on_stdout_stream_over_batches(tmp_path):
    T = targets_of(AFFINE, 40_000)
    src = write_csv(tmp_path / "t.csv", T)
    r = cli("solve", "--model", AFFINE, "--targets", src, "--format", "csv")
    assert r.returncode == 0, r.stderr
    rows = r.stdout.splitlines()
    assert len(rows) == 40_001 and rows[0].startswith("name,p1_kpa")
    assert rows[-1].startswith("n39999,") and r.stderr == ""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_streamed_run_leaves_no_output(tmp_path, sig):
    """Ctrl-C or SIGTERM while batches are being written: exit 130, the temporary file
    removed, no output, and the message says how to rerun."""
    src = write_csv(tmp_path / "t.csv", targets_of(BASIS, 200_000))
    out = tmp_path / "s.parquet"
    proc = subprocess.Popen([*SCP, "solve", "--model", str(BASIS), "--targets", str(src),
                             "-o", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=interruptible)
    # the temporary file has data once the first batch is written
    wait_until_ready(proc, lambda: any(p.stat().st_size > 0
                                       for p in tmp_path.glob(".s.parquet.*.tmp")))
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "interrupted after" in err and "run the same command again" in err, err
    assert "of 200000 targets" in err
    assert not out.exists() and not list(tmp_path.glob(".s.parquet.*"))


def test_scheduler_without_dask_says_how_to_get_it(tmp_path, monkeypatch):
    src = write_csv(tmp_path / "t.csv", targets_of(AFFINE, 10))
    monkeypatch.setitem(sys.modules, "dask", None)
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    r = cli("solve", "--model", AFFINE, "--targets", src, "-o", tmp_path / "s.parquet",
            "--scheduler", "local:2")
    assert r.returncode == 2
    assert r.stderr.strip() == ("scp: error: --scheduler local:2: Dask is not installed; "
                                "install the Dask extra: pip install 'scp[dask]'")
    assert not (tmp_path / "s.parquet").exists()


@pytest.mark.parametrize("spec", ["local:0", "local:x", "nonsense"])
def test_a_malformed_scheduler_is_one_line(tmp_path, spec):
    pytest.importorskip("dask.distributed")
    src = write_csv(tmp_path / "t.csv", targets_of(AFFINE, 10))
    r = cli("solve", "--model", AFFINE, "--targets", src, "--scheduler", spec)
    assert r.returncode == 2 and "--scheduler" in r.stderr and "local:N" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_dask_local_cluster_output_is_the_serial_runs_row_for_row(tmp_path):
    """--scheduler local:2 (one batch) and the stage on a local cluster in batches of 500
    (several per worker): the serial run's table row for row (NaN-aware: the basis model
    has no predicted std) and its summary."""
    pytest.importorskip("dask.distributed")
    import json

    src = write_csv(tmp_path / "t.csv", targets_of(BASIS, 3000, seed=5))
    runs = {k: tmp_path / f"{k}.parquet" for k in ("serial", "cli", "batches")}
    a = cli("solve", "--model", BASIS, "--targets", src, "-o", runs["serial"], "--json")
    b = cli("solve", "--model", BASIS, "--targets", src, "-o", runs["cli"], "--json",
            "--scheduler", "local:2")
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    res = scp.solve.solve_file(load_model(BASIS), src, runs["batches"], batch_rows=500,
                               made_from={"model": str(BASIS)}, scheduler="local:2")
    fa, _ = read_parquet(runs["serial"], "solutions")
    for k in ("cli", "batches"):
        pd.testing.assert_frame_equal(fa, read_parquet(runs[k], "solutions")[0],
                                      check_exact=True)
    sa, sb = json.loads(a.stdout), json.loads(b.stdout)
    assert sa | {"output": None} == sb | {"output": None} == res.summary | {"output": None}


@pytest.mark.slow
def test_a_scheduler_address_is_used_as_given(tmp_path):
    """--scheduler tcp://...: a cluster started elsewhere (here, in the test) does the work."""
    distributed = pytest.importorskip("dask.distributed")
    src = write_csv(tmp_path / "t.csv", targets_of(AFFINE, 2000))
    serial, remote = tmp_path / "serial.parquet", tmp_path / "remote.parquet"
    cli("solve", "--model", AFFINE, "--targets", src, "-o", serial, check=0)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://")
        r = cli("solve", "--model", AFFINE, "--targets", src, "-o", remote,
                "--scheduler", cluster.scheduler_address)
    assert r.returncode == 0, r.stderr
    pd.testing.assert_frame_equal(read_parquet(serial, "solutions")[0],
                                  read_parquet(remote, "solutions")[0], check_exact=True)
    r = cli("solve", "--model", AFFINE, "--targets", src, "--scheduler", "tcp://127.0.0.1:9")
    assert r.returncode == 2 and "cannot connect" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_plain_progress_writes_large_counts_as_counts():
    """A streamed run's plain progress line: 3276800/10000000, not 3.2768e+06/1e+07."""
    import io

    from rich.console import Console

    from scp.console import PlainProgress

    buf = io.StringIO()
    now = [0.0]
    bar = PlainProgress(Console(file=buf, width=200), interval=10.0, clock=lambda: now[0])
    bar._stop = type("Never", (), {"set": lambda self: None})()  # no heartbeat thread here
    task = bar.add_task("solving", total=10_000_000, status="")
    now[0] = 20.0
    bar.update(task, completed=3_276_800)
    assert buf.getvalue().startswith("solving: 3276800/10000000 (33 %), 0:20 elapsed, ETA")


def test_reading_a_parquet_file_in_batches_holds_arrow_memory_flat(tmp_path):
    """Arrow's allocations while a Parquet file of several large row groups is read in
    batches stay what the first row group needed (pyarrow's default pre-buffering kept the
    row groups read: +32 MiB per million targets, 463 MiB RSS at 10^7 targets)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    T = np.tile(targets_of(AFFINE, 500_000), (6, 1))
    src = tmp_path / "t.parquet"
    pq.write_table(pa.table({"x_mm": T[:, 0], "y_mm": T[:, 1], "z_mm": T[:, 2]}), src,
                   row_group_size=500_000)
    del T
    pool = [pa.total_allocated_bytes()
            for _ in iter_target_batches(src, load_model(AFFINE).outputs)]
    assert len(pool) > 180
    first = max(pool[:len(pool) // 6])        # the first row group
    assert max(pool) <= first + (4 << 20), (first >> 20, max(pool) >> 20)
