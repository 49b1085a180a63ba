"""`scp describe` of an artefact whose ``made_from`` is malformed, for every artefact kind
(issue 20, part 3): before, a ``made_from`` that is a timestamp, or an entry without a path
or sha256, was printed as if fine (exit 0, ``--check`` too). Now describe names the field and
``--check`` exits 2; the report itself is on stdout (``scp describe X | grep`` finds it)."""

from __future__ import annotations

import json
import subprocess
import sys

import pyarrow.parquet as pq
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import ROOT, SIM_YAML, run_cli

TARGETS = ROOT / "configs" / "targets" / "demo.csv"


@pytest.fixture(scope="module")
def kinds(sim_small, tmp_path_factory):
    """One artefact of every kind scp writes, by kind."""
    d = tmp_path_factory.mktemp("kinds")
    m, cal = sim_small.model, sim_small.calibration
    run_cli("solve", "--model", m, "--target", "0,0,200", "-o", d / "solution.yaml", check=0)
    run_cli("solve", "--model", m, "--targets", TARGETS, "-o", d / "solutions.parquet", check=0)
    run_cli("validate", "--model", m, "--dataset", sim_small.dataset, "--no-plot",
            "-o", d / "validation.parquet", check=0)
    run_cli("reach", "--rig", SIM_YAML, "--calibration", cal, "--model", m, "--random", 1,
            "--max-iter", 1, "--no-plot", "-o", d / "reach.parquet", check=0)
    out = {"calibration": cal, "dataset": sim_small.dataset, "transients": sim_small.transients,
           "model": m, "solution": d / "solution.yaml", "solutions": d / "solutions.parquet",
           "validation": d / "validation.parquet", "validation-summary": d / "validation.yaml",
           "reach": d / "reach.parquet", "reach-summary": d / "reach.yaml"}
    for kind, path in out.items():   # each is well-formed to begin with
        info = json.loads(run_cli("describe", path, "--json", check=0).stdout)
        assert info["kind"] == kind and info["provenance"], kind
        assert all(s["status"] == "ok" for s in info["provenance"]), (kind, info["provenance"])
    return out


def _with_made_from(src, dst, made_from):
    """A copy of artefact ``src`` at ``dst`` whose ``made_from`` is ``made_from``."""
    if src.suffix == ".parquet":
        table = pq.read_table(src)
        meta = dict(table.schema.metadata)
        doc = json.loads(meta[b"scp"])
        doc["made_from"] = made_from
        meta[b"scp"] = json.dumps(doc).encode()
        pq.write_table(table.replace_schema_metadata(meta), dst)
    else:
        doc = yaml.safe_load(src.read_text())
        doc["made_from"] = made_from
        dst.write_text(yaml.safe_dump(doc, sort_keys=False))


_SCALAR = st.one_of(st.text(max_size=20), st.integers(), st.booleans(), st.none(),
                    st.floats(allow_nan=False, allow_infinity=False),
                    st.just("2026-12-20T10:00:00Z"))
_GOOD_SHA = "0" * 64
_BAD_ENTRY = st.one_of(
    _SCALAR.filter(lambda v: not isinstance(v, dict)),
    st.lists(_SCALAR, max_size=3),
    st.just({}),
    st.fixed_dictionaries({"sha256": st.just(_GOOD_SHA)}),                    # no path
    st.fixed_dictionaries({"path": st.text(min_size=1, max_size=10)}),        # no sha256
    st.fixed_dictionaries({"path": st.one_of(st.just(""), st.integers(), st.none(),
                                             st.lists(st.text(max_size=3), max_size=2)),
                           "sha256": st.just(_GOOD_SHA)}),
    st.fixed_dictionaries({"path": st.just("rig.yaml"),
                           "sha256": st.one_of(st.text(max_size=70), st.integers(), st.none(),
                                               st.just("A" * 64), st.just("0" * 63))}),
)
#: a made_from that is not a mapping, or a mapping with at least one malformed entry
MALFORMED = st.one_of(
    _SCALAR.filter(lambda v: v is not None),
    st.lists(st.one_of(_SCALAR, st.fixed_dictionaries({"path": st.just("x"),
                                                       "sha256": st.just(_GOOD_SHA)})),
             max_size=3),
    st.dictionaries(st.sampled_from(["rig", "plan", "calibration", "model", "dataset"]),
                    _BAD_ENTRY, min_size=1, max_size=3),
)
KINDS = ["calibration", "dataset", "transients", "model", "solution", "solutions",
         "validation", "validation-summary", "reach", "reach-summary"]


@settings(max_examples=120, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(KINDS), made_from=MALFORMED)
def test_a_malformed_made_from_is_reported_for_every_kind(kinds, tmp_path, kind, made_from):
    src = kinds[kind]
    bad = tmp_path / f"bad{src.suffix}"
    _with_made_from(src, bad, made_from)
    r = run_cli("describe", bad)
    assert r.returncode == 0, r.stderr
    assert "malformed: made_from" in r.stdout and r.stderr == ""
    r = run_cli("describe", bad, "--check")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith(f"scp: error: {bad}: made_from") and "Traceback" not in r.stderr
    r = run_cli("describe", bad, "--json")
    assert r.returncode == 0 and r.stderr == ""
    info = json.loads(r.stdout)
    assert any(s["status"] == "malformed" and s["problem"].startswith("made_from")
               for s in info["provenance"])


def test_the_timestamp_of_the_report_names_the_field(kinds, tmp_path):
    bad = tmp_path / "cal.yaml"
    text = kinds["calibration"].read_text()
    head, _, rest = text.partition("made_from:\n")
    body = rest.split("\n", 1)[1]   # drop the one entry (rig)
    bad.write_text(head + "made_from: 2026-12-20T10:00:00Z\n" + body)
    r = run_cli("describe", bad, "--check")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == (
        f"scp: error: {bad}: made_from is a str ('2026-12-20T10:00:00Z'), not a mapping of "
        "role: {path, sha256}")


def test_no_made_from_at_all_is_not_malformed(tmp_path):
    """A hand-written file (the example model) records no inputs: nothing to check."""
    r = run_cli("describe", ROOT / "configs" / "models" / "example-affine.yaml", "--check")
    assert r.returncode == 0 and "malformed" not in r.stdout


def test_the_report_is_on_stdout_for_a_pipe(kinds):
    """Before (issue 20): the report was on stderr, so ``scp describe X | grep`` found
    nothing."""
    cmd = (f"{sys.executable} -m scp.cli describe {kinds['model']} | grep -c 'made from'")
    r = subprocess.run(["sh", "-c", cmd], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and int(r.stdout) >= 1, r.stderr
    assert "made from" not in r.stderr
