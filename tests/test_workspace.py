"""`scp workspace` (issue 24 part 4): the reachable set from a model, its volume, and
random targets drawn from it by `scp solve` and `scp validate`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.artefacts import read_parquet, read_yaml
from scp.model import load_model
from tests.conftest import run_cli as cli

ROOT = Path(__file__).resolve().parents[1]
BASIS = ROOT / "benchmarks" / "models" / "demo-quadratic.yaml"


def cube_model(tmp_path: Path) -> Path:
    """x, y, z = p1, p2, p3 (mm per kPa), each 0..100: its reachable set is a 100 mm cube,
    1000 cm^3, voxels of 5 mm aligned with it."""
    doc = {"schema": "scp.model/1", "kind": "affine",
           "inputs": [{"name": f"p{i}", "unit": "kPa", "min": 0.0, "max": 100.0}
                      for i in (1, 2, 3)],
           "outputs": [{"name": n, "unit": "mm"} for n in "xyz"],
           "gain": np.eye(3).tolist(), "offset": [0.0, 0.0, 0.0]}
    path = tmp_path / "cube.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_the_cube_models_workspace_is_the_cube(tmp_path):
    model = cube_model(tmp_path)
    out = tmp_path / "ws.parquet"
    r = cli("workspace", "--model", model, "--samples", 1 << 16, "--seed", 4, "--voxel", 5,
            "-o", out, "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["occupied_voxels"] == 20 ** 3 and s["volume_cm3"] == pytest.approx(1000.0)
    for lo, hi in s["bounding_box"].values():
        assert 0 <= lo < 0.5 and 99.5 < hi <= 100
    assert s["inside_data_region"] is None      # a hand-written model: no data region
    frame, meta = read_parquet(out, "workspace")
    assert len(frame) == 1 << 16 and meta["seed"] == 4
    np.testing.assert_array_equal(frame[["x_mm", "y_mm", "z_mm"]].to_numpy(),
                                  frame[["p1_kpa", "p2_kpa", "p3_kpa"]].to_numpy())
    summary = read_yaml(tmp_path / "ws.yaml", "workspace-summary")["summary"]
    assert summary["volume_cm3"] == s["volume_cm3"]
    assert (tmp_path / "ws.png").read_bytes()[:4] == b"\x89PNG"


def test_the_table_does_not_depend_on_the_block_size(tmp_path, monkeypatch):
    """Blocks are drawn by fast-forwarding one scrambled Sobol sequence: cut in blocks of
    1,000 or in one, the samples, the tips and the summary are the same."""
    import scp.workspace as w

    model = load_model(BASIS)
    a = w.workspace(model, 5000, tmp_path / "a.parquet", seed=7)
    monkeypatch.setattr(w, "BLOCK", 1000)
    b = w.workspace(model, 5000, tmp_path / "b.parquet", seed=7)
    fa, fb = (read_parquet(tmp_path / f"{k}.parquet", "workspace")[0] for k in "ab")
    pd.testing.assert_frame_equal(fa, fb, check_exact=True)
    assert a.summary | {"table": None} == b.summary | {"table": None}
    c = w.workspace(model, 5000, tmp_path / "c.parquet", seed=8)
    assert not np.array_equal(read_parquet(tmp_path / "c.parquet", "workspace")[0]["p1_kpa"],
                              fa["p1_kpa"])
    assert c.summary["samples"] == 5000


def test_a_measured_model_reports_the_share_inside_its_data_region(sim_small, tmp_path):
    out = tmp_path / "ws.parquet"
    r = cli("workspace", "--model", sim_small.model, "--samples", 4096, "-o", out, "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    frame, _ = read_parquet(out, "workspace")
    assert 0 < s["inside_data_region"] <= 1
    assert frame["extrapolating"].dtype == bool
    assert np.all(np.isfinite(frame.filter(like="predicted_std_").to_numpy()))


@settings(max_examples=20, deadline=None)
@given(st.sampled_from([["--samples", "0"], ["--samples", "-3"], ["--voxel", "0"],
                        ["--voxel", "-1"], ["--voxel", "nan"],
                        ["--scheduler", "local:0"]]))
def test_bad_options_are_one_line_and_write_nothing(tmp_path_factory, bad):
    tmp = tmp_path_factory.mktemp("bad")
    opts = {"--samples": "100", "--voxel": "5"}
    args = ["workspace", "--model", str(BASIS), "-o", str(tmp / "ws.parquet")]
    opts.update(dict([bad]))
    for k, v in opts.items():
        args += [k, v]
    r = cli(*args)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and bad[0] in r.stderr, r.stderr
    assert list(tmp.iterdir()) == []


def test_solve_draws_random_targets_from_a_workspace(tmp_path):
    ws = tmp_path / "ws.parquet"
    cli("workspace", "--model", BASIS, "--samples", 20_000, "--seed", 2, "-o", ws, check=0)
    frame, _ = read_parquet(ws, "workspace")
    out = tmp_path / "s.parquet"
    r = cli("solve", "--model", BASIS, "--workspace", ws, "--random", 300, "--seed", 5,
            "-o", out, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["reachable"] == 300     # workspace points are reachable
    sol, meta = read_parquet(out, "solutions")
    T = sol[["target_x_mm", "target_y_mm", "target_z_mm"]].to_numpy()
    rows = {tuple(t) for t in frame[["x_mm", "y_mm", "z_mm"]].to_numpy()}
    assert all(tuple(t) in rows for t in T) and len({tuple(t) for t in T}) == 300
    assert meta["made_from"]["workspace"]["path"] == str(ws)
    again = cli("solve", "--model", BASIS, "--workspace", ws, "--random", 300, "--seed", 5,
                "--format", "csv")
    assert again.stdout.splitlines()[1].split(",")[0] == "r1"
    r = cli("solve", "--model", BASIS, "--workspace", ws, "--random", 30_000)
    assert r.returncode == 2 and "has only 20000 samples" in r.stderr
    r = cli("solve", "--model", BASIS, "--workspace", ws, "--target", "1,2,3")
    assert r.returncode == 2 and "--random" in r.stderr


def test_validate_random_from_a_workspace(sim_small, tmp_path):
    ws = tmp_path / "ws.parquet"
    cli("workspace", "--model", sim_small.model, "--samples", 2048, "-o", ws, "--no-plot",
        check=0)
    out = tmp_path / "v.parquet"
    r = cli("validate", "--rig", sim_small.rig, "--calibration", sim_small.calibration,
            "--model", sim_small.model, "--random", 4, "--workspace", ws, "--seed", 1,
            "-o", out, "--no-plot", "--json")
    assert r.returncode == 0, r.stderr
    frame, _ = read_parquet(out, "validation")
    tips = read_parquet(ws, "workspace")[0][["x_mm", "y_mm", "z_mm"]].to_numpy()
    T = frame[["target_x_mm", "target_y_mm", "target_z_mm"]].to_numpy()
    assert len(T) == 4 and all((np.abs(tips - t).sum(axis=1) == 0).any() for t in T)


@pytest.mark.slow
def test_workspace_on_a_local_dask_cluster_is_the_serial_table(tmp_path, monkeypatch):
    pytest.importorskip("dask.distributed")
    import scp.workspace as w

    monkeypatch.setattr(w, "BLOCK", 2000)   # several blocks per worker
    model = load_model(BASIS)
    a = w.workspace(model, 9000, tmp_path / "a.parquet", seed=3)
    b = w.workspace(model, 9000, tmp_path / "b.parquet", seed=3, scheduler="local:2")
    fa, fb = (read_parquet(tmp_path / f"{k}.parquet", "workspace")[0] for k in "ab")
    pd.testing.assert_frame_equal(fa, fb, check_exact=True)
    assert a.summary | {"table": None} == b.summary | {"table": None}


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3000), st.floats(0.01, 50.0), st.integers(0, 2**32 - 1),
       st.integers(1, 5))
def test_voxel_counts_are_those_of_a_sort_whichever_way_and_however_merged(n, voxel, seed,
                                                                          parts):
    """count_voxels (a bincount over the tips' box, or a sort when the box is large for
    the tips) and Occupancy's lazy merging of blocks give np.unique's voxels and counts."""
    import scp.workspace as w

    rng = np.random.default_rng(seed)
    tips = rng.normal(0, 100, (n, 3)) * rng.uniform(0.01, 1, 3)
    inside = rng.random(n) < 0.7
    want, inverse, want_counts = np.unique(w.voxel_keys(tips, voxel), return_inverse=True,
                                           return_counts=True)
    keys, counts, inside_counts = w.count_voxels(tips, voxel, inside)
    np.testing.assert_array_equal(keys, want)
    np.testing.assert_array_equal(counts, want_counts)
    np.testing.assert_array_equal(inside_counts, np.bincount(inverse[inside],
                                                             minlength=len(want)))
    occ = w.Occupancy(voxel)
    for idx in np.array_split(np.arange(n), parts):
        if len(idx):
            k, c, i = w.count_voxels(tips[idx], voxel, inside[idx])
            occ.add(w.Block({}, k, c, i, tips[idx].min(axis=0), tips[idx].max(axis=0)))
    np.testing.assert_array_equal(occ.keys, want)
    np.testing.assert_array_equal(occ.counts, want_counts)
    np.testing.assert_array_equal(occ.inside, np.unique(w.voxel_keys(tips[inside], voxel)))
    np.testing.assert_array_equal(occ.lo, tips.min(axis=0))
