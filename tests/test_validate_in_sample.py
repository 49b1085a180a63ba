"""``scp validate --dataset D`` on the model's own training data says so (issue 20): the
figures are in-sample, and a user reading "validation" must not take them as held-out."""

from __future__ import annotations

import pandas as pd

from scp.artefacts import read_parquet_meta, write_parquet
from tests.conftest import run_cli


def test_validating_on_the_training_data_warns_in_one_line(sim_small, tmp_path):
    out = tmp_path / "v.parquet"
    r = run_cli("validate", "--model", sim_small.model, "--dataset", sim_small.dataset,
                "-o", out, "--no-plot", check=0)
    warn = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warn) == 1, r.stderr
    assert "in-sample, not held-out" in warn[0] and str(sim_small.dataset) in warn[0]
    assert out.exists()


def test_a_dataset_the_model_was_not_fitted_to_gives_no_warning(sim_small, tmp_path):
    # the same measurements in a new file (other bytes): not what the model was fitted to
    frame = pd.read_parquet(sim_small.dataset)
    other = tmp_path / "other.parquet"
    meta = read_parquet_meta(sim_small.dataset)
    write_parquet(other, "dataset", frame.iloc[1:].reset_index(drop=True),
                  meta={k: v for k, v in meta.items()
                        if k not in ("schema", "scp_version", "created", "made_from")})
    r = run_cli("validate", "--model", sim_small.model, "--dataset", other, "-o",
                tmp_path / "v.parquet", "--no-plot", check=0)
    assert "warning:" not in r.stderr, r.stderr


def test_help_does_not_promise_held_out():
    r = run_cli("validate", "--help", check=0)
    text = " ".join(r.stdout.split())
    assert "held out only if the model was not fitted to it" in text
    assert "on a held-out dataset (no rig)" not in text


def test_with_json_the_note_is_in_the_json_and_stderr_stays_quiet(sim_small, tmp_path):
    import json

    r = run_cli("validate", "--model", sim_small.model, "--dataset", sim_small.dataset,
                "-o", tmp_path / "v.parquet", "--no-plot", "--json", check=0)
    assert r.stderr == ""
    notes = json.loads(r.stdout)["warnings"]
    assert len(notes) == 1 and "in-sample, not held-out" in notes[0]
