"""A sweep's outputs are checked before the first trial, and a dataset and its transients
are paired by the sweep that made them (issue 20, part 3). Before: a second sweep with
another ``-o`` but the same ``--transients`` overwrote the first's transients;
``scp identify D --transients T`` took a pair from different plans; ``--transients
afile/tr.parquet`` under a regular file failed only after the whole sweep and left a
journal that blocked a plain rerun."""

from __future__ import annotations

import pytest

from scp.artefacts import sha256_file
from tests.conftest import SIM_YAML, SMALL_PLAN, run_cli


@pytest.fixture(scope="module")
def one_repeat(tmp_path_factory, sim_small):
    """A second sweep (the small plan at one repeat: another plan) with its transients."""
    d = tmp_path_factory.mktemp("one_repeat")
    plan = d / "plan.yaml"
    text = SMALL_PLAN.read_text()
    assert "\nrepeats: 3\n" in text
    plan.write_text(text.replace("\nrepeats: 3\n", "\nrepeats: 1\n"))
    run_cli("sweep", "--rig", SIM_YAML, "--calibration", sim_small.calibration, "--plan", plan,
            "--transients", d / "tr.parquet", "-o", d / "ds.parquet", check=0)
    return d


def _sweep(cal, plan, out, transients, *extra):
    return run_cli("sweep", "--rig", SIM_YAML, "--calibration", cal, "--plan", plan,
                   "--transients", transients, "-o", out, *extra)


def _one_line(r, needle: str) -> None:
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_a_second_sweep_may_not_overwrite_the_first_ones_transients(tmp_path, one_repeat,
                                                                    sim_small):
    tr = one_repeat / "tr.parquet"
    before = sha256_file(tr)
    r = _sweep(sim_small.calibration, one_repeat / "plan.yaml", tmp_path / "ds2.parquet", tr)
    _one_line(r, f"{tr}: holds the transients of another sweep")
    assert sha256_file(tr) == before
    assert list(tmp_path.iterdir()) == []  # no dataset, no journal


def test_identify_refuses_transients_of_another_sweep(tmp_path, one_repeat, sim_small):
    r = run_cli("identify", sim_small.dataset, "--transients", one_repeat / "tr.parquet",
                "-o", tmp_path / "m.yaml")
    _one_line(r, f"{one_repeat / 'tr.parquet'}: not the transients of the sweep that made "
                 f"{sim_small.dataset}: they are from different sweeps")
    assert list(tmp_path.iterdir()) == []
    r = run_cli("identify", one_repeat / "ds.parquet", "--transients", sim_small.transients,
                "-o", tmp_path / "m.yaml")
    _one_line(r, "not the transients of the sweep that made")


def test_identify_refuses_a_pair_from_different_plans_by_provenance(tmp_path, one_repeat,
                                                                    sim_small):
    """Artefacts without a sweep id (written before ids) are paired by made_from."""
    import json

    import pyarrow.parquet as pq

    def without_id(src, dst):
        table = pq.read_table(src)
        meta = dict(table.schema.metadata)
        doc = json.loads(meta[b"scp"])
        doc.get("sweep", {}).pop("id", None)
        meta[b"scp"] = json.dumps(doc).encode()
        pq.write_table(table.replace_schema_metadata(meta), dst)

    without_id(sim_small.dataset, tmp_path / "ds.parquet")
    without_id(one_repeat / "tr.parquet", tmp_path / "tr.parquet")
    r = run_cli("identify", tmp_path / "ds.parquet", "--transients", tmp_path / "tr.parquet",
                "-o", tmp_path / "m.yaml")
    _one_line(r, "they were made from different plans")
    without_id(sim_small.transients, tmp_path / "own.parquet")
    r = run_cli("identify", tmp_path / "ds.parquet", "--transients", tmp_path / "own.parquet",
                "-o", tmp_path / "m.yaml")
    assert r.returncode == 0, r.stderr


def test_the_pair_of_one_sweep_is_accepted(tmp_path, sim_small):
    r = run_cli("identify", sim_small.dataset, "--transients", sim_small.transients,
                "-o", tmp_path / "m.yaml")
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("where", ["transients", "output"])
def test_an_output_under_a_regular_file_is_refused_before_the_first_trial(tmp_path, where,
                                                                          sim_small):
    (tmp_path / "afile").write_text("")
    bad = tmp_path / "afile" / "x.parquet"
    out, tr = (tmp_path / "ds.parquet", bad) if where == "transients" else \
        (bad, tmp_path / "tr.parquet")
    r = _sweep(sim_small.calibration, SMALL_PLAN, out, tr)
    _one_line(r, f"{bad}: {tmp_path / 'afile'} is a file, not a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]  # no journal: a plain
    # rerun with a good path is not blocked


def test_the_transients_may_not_be_the_dataset_itself(tmp_path, sim_small):
    """(The command line refuses it as a usage error; the API names the file.)"""
    import scp

    out = tmp_path / "ds.parquet"
    with pytest.raises(scp.InputError, match="is also the dataset's path"):
        scp.sweep(SIM_YAML, sim_small.calibration, SMALL_PLAN, out, transients=out)
    assert list(tmp_path.iterdir()) == []


def test_a_rerun_over_its_own_pair_and_a_resume_may_replace_the_transients(tmp_path,
                                                                           one_repeat,
                                                                           sim_small):
    import shutil

    for name in ("ds.parquet", "tr.parquet"):
        shutil.copy(one_repeat / name, tmp_path / name)
    shutil.copytree(one_repeat / "ds.parquet.journal", tmp_path / "ds.parquet.journal")
    plan = one_repeat / "plan.yaml"
    args = (sim_small.calibration, plan, tmp_path / "ds.parquet", tmp_path / "tr.parquet")
    assert _sweep(*args, "--resume").returncode == 0        # the sweep that wrote them
    shutil.rmtree(tmp_path / "ds.parquet.journal")
    r = _sweep(*args)                                        # a new sweep over its pair
    assert r.returncode == 0, r.stderr
    r = run_cli("identify", tmp_path / "ds.parquet", "--transients", tmp_path / "tr.parquet",
                "-o", tmp_path / "m.yaml")
    assert r.returncode == 0, r.stderr
