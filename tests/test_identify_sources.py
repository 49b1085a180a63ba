"""Every measurement is data: ``scp identify`` over several datasets, validation and reach
tables of one rig (scp/identify/sources.py; issue 23)."""

from __future__ import annotations

import numpy as np
import pytest

from scp.artefacts import load_yaml_file
from tests.conftest import ROOT, SIM_YAML, run_cli


@pytest.fixture(scope="module")
def measured(sim_small, tmp_path_factory):
    """Beside sim_small's dataset: a second sweep (a planned one), a validation and a reach
    table, all with sim_small's calibration."""
    d = tmp_path_factory.mktemp("sources")
    cal, model = sim_small.calibration, sim_small.model
    run_cli("plan", "--rig", SIM_YAML, "--space-filling", 8, "--repeats", 1, "-o",
            d / "p.yaml", check=0)
    run_cli("sweep", "--rig", SIM_YAML, "--calibration", cal, "--plan", d / "p.yaml", "-o",
            d / "d1.parquet", check=0)
    run_cli("validate", "--rig", SIM_YAML, "--calibration", cal, "--model", model,
            "--random", 4, "-o", d / "v.parquet", check=0)
    run_cli("reach", "--rig", SIM_YAML, "--calibration", cal, "--model", model,
            "--random", 1, "--max-iter", 2, "-o", d / "r.parquet", check=0)
    return d


def _rows(path, kind):
    from scp.artefacts import read_parquet

    frame, _ = read_parquet(path, kind)
    return frame


def test_identify_fits_every_file_and_records_each(tmp_path, sim_small, measured):
    files = [sim_small.dataset, measured / "d1.parquet", measured / "v.parquet",
             measured / "r.parquet"]
    out = tmp_path / "m.yaml"
    run_cli("identify", *files, "--kind", "basis", "-o", out, check=0)
    doc = load_yaml_file(out)
    assert list(doc["made_from"]) == ["dataset", "dataset_2", "dataset_3", "dataset_4"]
    assert [doc["made_from"][r]["path"] for r in doc["made_from"]] == [str(f) for f in files]
    sources = doc["data"]["sources"]
    assert [s["kind"] for s in sources] == ["dataset", "dataset", "validation table",
                                           "reach table"]
    v, r = _rows(files[2], "validation"), _rows(files[3], "reach")
    expect = [len(_rows(files[0], "dataset")), 8, int(v["settled"].sum()),
              int(r["clean"].sum())]
    assert [s["rows"] for s in sources] == expect
    assert doc["data"]["n_configurations"] == sum(expect)
    # describe checks every input it was made from
    res = run_cli("describe", out, "--check")
    assert res.returncode == 0, res.stdout + res.stderr


def test_the_tables_rows_are_their_measured_equilibria(sim_small, measured):
    import scp

    data = scp.identify([sim_small.dataset, measured / "v.parquet", measured / "r.parquet"],
                        kind="affine").data
    v, r = _rows(measured / "v.parquet", "validation"), _rows(measured / "r.parquet", "reach")
    n0 = len(_rows(sim_small.dataset, "dataset"))
    cols = ["p1_kpa", "p2_kpa", "p3_kpa", "p4_kpa", "p5_kpa", "p6_kpa"]
    vs = v.loc[v["settled"]]
    assert np.array_equal(data.P[n0:n0 + len(vs)], vs[cols].to_numpy())
    assert np.array_equal(data.Y[n0:n0 + len(vs)],
                          vs[["measured_x_mm", "measured_y_mm", "measured_z_mm"]].to_numpy())
    rc = r.loc[r["clean"]]
    assert np.array_equal(data.Y[n0 + len(vs):], rc[["tip_x_mm", "tip_y_mm",
                                                      "tip_z_mm"]].to_numpy())


def test_only_settled_rows_are_used(tmp_path, sim_small, measured):
    import pyarrow.parquet as pq

    import scp

    table = pq.read_table(measured / "v.parquet")
    settled = table.column("settled").to_pylist()
    settled[0] = False
    import pyarrow as pa

    table = table.set_column(table.schema.get_field_index("settled"), "settled",
                             pa.array(settled))
    pq.write_table(table, tmp_path / "v.parquet")       # the scp metadata is kept
    with pytest.warns(scp.ScpWarning, match="1 rows not settled"):
        data = scp.identify([sim_small.dataset, tmp_path / "v.parquet"], kind="affine").data
    assert data.sources[1]["rows"] == sum(settled) and data.sources[1]["left_out"] == 1


def _other_rig(tmp_path):
    rig = tmp_path / "other.yaml"
    rig.write_text(SIM_YAML.read_text().replace("name: sim-default", "name: sim-other"))
    run_cli("calibrate", "--rig", rig, "-o", tmp_path / "c.yaml", check=0)
    run_cli("plan", "--rig", rig, "--space-filling", 8, "--repeats", 1, "-o",
            tmp_path / "p.yaml", check=0)
    run_cli("sweep", "--rig", rig, "--calibration", tmp_path / "c.yaml", "--plan",
            tmp_path / "p.yaml", "-o", tmp_path / "d.parquet", check=0)
    return tmp_path / "d.parquet"


ASL = ROOT / "datasets/asl-trunk/dataset.parquet"


def _inputs_reversed(tmp_path):
    """The ASL dataset with its inputs declared in the reverse order."""
    import json

    import pyarrow.parquet as pq

    table = pq.read_table(ASL)
    meta = json.loads(table.schema.metadata[b"scp"])
    meta["inputs"] = meta["inputs"][::-1]
    table = table.replace_schema_metadata({**table.schema.metadata,
                                           b"scp": json.dumps(meta).encode()})
    pq.write_table(table, tmp_path / "reversed.parquet")
    return tmp_path / "reversed.parquet"


def _other_calibration(tmp_path, sim_small):
    run_cli("calibrate", "--rig", SIM_YAML, "--seed", 9, "-o", tmp_path / "c2.yaml", check=0)
    run_cli("validate", "--rig", SIM_YAML, "--calibration", tmp_path / "c2.yaml", "--model",
            sim_small.model, "--random", 2, "-o", tmp_path / "v2.parquet", check=0)
    return tmp_path / "v2.parquet"


@pytest.mark.parametrize("case, message", [
    ("rig", "made on rig 'sim-other' (sim), not the rig 'sim-default'"),
    ("calibration", "(made_from calibration SHA-256 differs)"),
    ("table first", "the first file must be a dataset"),
    ("twice", "(given twice)"),
    ("model", "is a text file"),
    ("output", "output 'roll' (roll_deg) is not in this validation table"),
    ("import of another rig", "made on rig 'asl-trunk' (tendon-driven soft trunk), not "),
    ("inputs", "are not those of"),
])
def test_files_that_do_not_belong_together_are_refused(tmp_path, sim_small, measured, case,
                                                        message):
    ds, v = sim_small.dataset, measured / "v.parquet"
    args = {"rig": [ds, _other_rig(tmp_path)] if case == "rig" else None,
            "calibration": [ds, _other_calibration(tmp_path, sim_small)]
            if case == "calibration" else None,
            "table first": [v, ds], "twice": [ds, measured / "d1.parquet", ds],
            "model": [ds, sim_small.model], "output": [ds, v, "--outputs", "x,y,z,roll"],
            "import of another rig": [ds, ASL],
            "inputs": [ASL, _inputs_reversed(tmp_path)] if case == "inputs" else None}[case]
    out = tmp_path / "m.yaml"
    res = run_cli("identify", *args, "-o", out)
    assert res.returncode == 2, res.stderr
    line = res.stderr.strip()
    assert "\n" not in line and message in line, line
    assert not out.exists()


def test_one_dataset_is_what_it_was(tmp_path, sim_small):
    run_cli("identify", sim_small.dataset, "-o", tmp_path / "m.yaml", check=0)
    doc = load_yaml_file(tmp_path / "m.yaml")
    assert list(doc["made_from"]) == ["dataset"] and "sources" not in doc["data"]


def test_no_output_over_any_of_the_inputs(tmp_path, sim_small, measured):
    import shutil

    copy = tmp_path / "m.yaml"
    shutil.copy(sim_small.model, copy)
    before = copy.read_bytes()
    res = run_cli("identify", sim_small.dataset, measured / "v.parquet", copy, "-o", copy)
    assert res.returncode == 2 and "this command reads" in res.stderr, res.stderr
    assert copy.read_bytes() == before
