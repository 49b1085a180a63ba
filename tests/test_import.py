"""CSV import (``scp import-csv``): column mapping, scaling, limits, grouping, clear errors,
and the shipped conversion of the ASL trunk data."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.acquire.importer import convert_csv, import_csv, load_import_map, parse_import_map
from scp.artefacts import read_parquet, sha256_file, write_yaml
from scp.cli import main as cli_main
from scp.errors import DataWarning, InputError
from scp.identify.dataset import load_dataset
from tests.conftest import run_cli as conftest_run_cli

REPO = Path(__file__).resolve().parents[1]

BASIC_MAP = {
    "inputs": [
        {"column": "cmd_a", "name": "u1", "unit": "pct", "scale": 100, "min": -100, "max": 100},
        {"column": "cmd_b", "name": "u2", "unit": "pct", "scale": 100},
    ],
    "outputs": [
        {"column": "tip_x", "name": "x", "unit": "mm", "scale": 1000},
        {"column": "tip_y", "name": "y", "unit": "mm", "scale": 1000},
        {"column": "tip_z", "name": "z", "unit": "mm", "scale": 1000, "offset": 5},
    ],
    "sensors": {"base": [{"column": "base_x", "name": "x", "unit": "mm", "scale": 1000}]},
    "keep": {"run": "source_run"},
    "tip_sensor": "tip",
    "rig": {"name": "bench"},
}


def write_map(path: Path, body: dict) -> Path:
    write_yaml(path, "import-map", body)
    return path


def make_csv(path: Path, n: int = 12, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    a = rng.uniform(-0.5, 0.5, n)
    b = rng.uniform(-0.3, 0.6, n)
    df = pd.DataFrame({
        "run": [f"r{i % 3}" for i in range(n)],
        "cmd_a": a, "cmd_b": b,
        "tip_x": 0.1 * a - 0.02 * b + 0.01,
        "tip_y": 0.05 * a + 0.03 * b - 0.3,
        "tip_z": -0.07 * a + 0.04 * b,
        "base_x": 0.001 * a,
        "unused": "text",
    })
    df.to_csv(path, index=False)
    return df


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        cli_main(argv)
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def test_import_scales_maps_and_writes_the_dataset_schema(tmp_path):
    src = make_csv(tmp_path / "data.csv")
    mp = write_map(tmp_path / "map.yaml", BASIC_MAP)
    out = tmp_path / "d.parquet"
    with pytest.warns(DataWarning) as caught:
        convert_csv(tmp_path / "data.csv", mp, out)
    frame, meta = read_parquet(out, "dataset")
    assert list(frame.columns) == ["config_id", "u1_pct", "u2_pct", "x_mm", "y_mm", "z_mm",
                                   "base_x_mm", "source_run", "n_kept", "n_dropped"]
    np.testing.assert_array_equal(frame["config_id"], np.arange(12))
    np.testing.assert_allclose(frame["u1_pct"], src["cmd_a"] * 100)
    np.testing.assert_allclose(frame["x_mm"], src["tip_x"] * 1000)
    np.testing.assert_allclose(frame["z_mm"], src["tip_z"] * 1000 + 5)
    np.testing.assert_allclose(frame["base_x_mm"], src["base_x"] * 1000)
    assert frame["source_run"].tolist() == src["run"].tolist()
    assert (frame["n_kept"] == 1).all() and (frame["n_dropped"] == 0).all()
    # limits: given for u1, taken from the data for u2 (with a warning)
    assert meta["inputs"][0] == {"name": "u1", "unit": "pct", "min": -100.0, "max": 100.0}
    assert meta["inputs"][1]["min"] == pytest.approx(src["cmd_b"].min() * 100)
    assert meta["inputs"][1]["max"] == pytest.approx(src["cmd_b"].max() * 100)
    assert any("'u2': limits taken from the data" in str(w.message) for w in caught)
    assert meta["outputs"] == [{"name": "x", "unit": "mm"}, {"name": "y", "unit": "mm"},
                               {"name": "z", "unit": "mm"}]
    assert meta["tip_sensor"] == "tip" and meta["rig"] == {"name": "bench"}
    assert meta["made_from"]["csv"]["sha256"] == sha256_file(tmp_path / "data.csv")
    assert meta["made_from"]["map"]["sha256"] == sha256_file(mp)
    assert meta["import"]["map"]["inputs"][0]["column"] == "cmd_a"
    # identify reads it directly, and the affine data are recovered exactly
    d = load_dataset(out)
    assert [c.column for c in d.inputs] == ["u1_pct", "u2_pct"]
    from scp.identify.affine import fit_affine
    fit = fit_affine(d.P, d.Y, folds=None)
    np.testing.assert_allclose(fit.gain[0], [0.1 * 1000 / 100, -0.02 * 1000 / 100], atol=1e-9)
    np.testing.assert_allclose(fit.offset, [10.0, -300.0, 5.0], atol=1e-8)


def test_grouping_averages_rows_sharing_an_input_configuration(tmp_path):
    df = pd.DataFrame({
        "p1": [0, 100, 0, 100, 200, 0.0000001],
        "p2": [0, 0, 0, 0, 50, 0],
        "x": [1.0, 5.0, 3.0, 7.0, 9.0, 2.0],
    })
    df.to_csv(tmp_path / "g.csv", index=False)
    body = {"inputs": [{"column": "p1", "unit": "kPa", "min": 0, "max": 500},
                       {"column": "p2", "unit": "kPa", "min": 0, "max": 500}],
            "outputs": [{"column": "x", "name": "x", "unit": "mm"}],
            "group": {"decimals": 3}}
    mp = write_map(tmp_path / "m.yaml", body)
    with pytest.warns(DataWarning, match="averaged 6 rows into 3"):
        result = import_csv(tmp_path / "g.csv", load_import_map(mp))
    f = result.frame
    # configurations in order of first appearance: (0,0) x3, (100,0) x2, (200,50) x1
    np.testing.assert_allclose(f["p1_kpa"], [0, 100, 200])
    np.testing.assert_allclose(f["x_mm"], [2.0, 6.0, 9.0])
    np.testing.assert_allclose(f["x_mm_std"][:2], [1.0, np.std([5.0, 7.0], ddof=1)])
    assert np.isnan(f["x_mm_std"][2])
    assert f["n_kept"].tolist() == [3, 2, 1]
    assert f["config_id"].tolist() == [0, 1, 2]
    # exact grouping keeps the 1e-7 row apart
    body["group"] = True
    result = import_csv(tmp_path / "g.csv", parse_import_map(body, "m.yaml"))
    assert len(result.frame) == 4


@pytest.mark.parametrize("mutate, message", [
    (lambda df: df.drop(columns=["tip_y"]),
     r"data\.csv: column 'tip_y' is missing \(named in .*map\.yaml"),
    (lambda df: df.assign(tip_x=df["tip_x"].where(df.index != 3)),
     r"data\.csv: column 'tip_x' line 5 is empty or NaN"),
    (lambda df: df.assign(cmd_b=df["cmd_b"].astype(object).where(df.index != 6, "1.2kPa")),
     r"data\.csv: column 'cmd_b' line 8: '1\.2kPa' is not a number"),
    (lambda df: df.assign(cmd_a=df["cmd_a"].where(df.index != 0, np.inf)),
     r"data\.csv: column 'cmd_a' line 2: value is not finite"),
])
def test_bad_csv_fails_in_one_line_via_api_and_cli(tmp_path, capsys, mutate, message):
    df = make_csv(tmp_path / "data.csv")
    mutate(df).to_csv(tmp_path / "data.csv", index=False)
    mp = write_map(tmp_path / "map.yaml", BASIC_MAP)
    with pytest.raises(InputError, match=message):
        convert_csv(tmp_path / "data.csv", mp, tmp_path / "d.parquet")
    rc, _, err = run_cli(["import-csv", str(tmp_path / "data.csv"), "--map", str(mp), "-o",
                          str(tmp_path / "d.parquet")], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("scp: error: ")
    assert not (tmp_path / "d.parquet").exists()


def test_on_missing_drop_skips_incomplete_rows(tmp_path):
    df = make_csv(tmp_path / "data.csv")
    df.loc[[2, 5], "tip_z"] = np.nan
    df.to_csv(tmp_path / "data.csv", index=False)
    with pytest.warns(DataWarning, match="dropped 2 of 12 rows"):
        result = import_csv(tmp_path / "data.csv",
                            parse_import_map({**BASIC_MAP, "on_missing": "drop"}, "map.yaml"))
    assert len(result.frame) == 10 and result.rows_dropped == 2
    assert result.frame["config_id"].tolist() == list(range(10))
    assert not result.frame[["x_mm", "y_mm", "z_mm"]].isna().any().any()


@pytest.mark.parametrize("body, message", [
    ({"outputs": BASIC_MAP["outputs"]}, "field 'inputs' must be a non-empty list"),
    ({**BASIC_MAP, "inputs": [{"column": "cmd_a", "name": "u 1"}]},
     r"field 'inputs\[0\]\.name' must be an identifier"),
    ({**BASIC_MAP, "inputs": [{"column": "cmd_a", "unit": "%"}]},
     r"field 'inputs\[0\]\.unit' must be letters and digits"),
    ({**BASIC_MAP, "inputs": [{"column": "cmd_a", "scale": 0}]},
     r"field 'inputs\[0\]\.scale' must not be zero"),
    ({**BASIC_MAP, "inputs": [{"column": "cmd_a", "min": 5, "max": 1}]},
     r"field 'inputs\[0\]': min 5 is above max 1"),
    ({**BASIC_MAP, "inputs": [{"column": "cmd_a", "scael": 2}]},
     r"field 'inputs\[0\]\.scael' is not a known field"),
    ({**BASIC_MAP, "outputs": [{"column": "tip_x", "name": "x", "unit": "mm"},
                               {"column": "tip_y", "name": "x", "unit": "mm"}]},
     "field 'outputs' names 'x' twice"),
    ({**BASIC_MAP, "keep": {"run": "x_mm"}}, "two mapped columns would both be named 'x_mm'"),
    ({**BASIC_MAP, "group": "yes"}, "field 'group' must be"),
    ({**BASIC_MAP, "on_missing": "skip"}, "field 'on_missing' must be 'error' or 'drop'"),
    ({**BASIC_MAP, "colums": []}, "field 'colums' is not a known field"),
])
def test_bad_maps_name_the_field(tmp_path, body, message):
    mp = write_map(tmp_path / "map.yaml", body)
    with pytest.raises(InputError, match=r"map\.yaml: " + message):
        load_import_map(mp)


def test_map_with_wrong_schema(tmp_path, capsys):
    make_csv(tmp_path / "data.csv")
    mp = tmp_path / "map.yaml"
    write_yaml(mp, "model", BASIC_MAP)
    rc, _, err = run_cli(["import-csv", str(tmp_path / "data.csv"), "--map", str(mp), "-o",
                          str(tmp_path / "d.parquet")], capsys)
    assert rc == 2 and "map.yaml: is a 'scp.model/1' artefact, expected 'scp.import-map/1'" in err
    rc, _, err = run_cli(["import-csv", str(tmp_path / "nope.csv"), "--map",
                          str(write_map(tmp_path / "ok.yaml", BASIC_MAP)), "-o",
                          str(tmp_path / "d.parquet")], capsys)
    assert rc == 2 and "nope.csv: no such file" in err


def test_import_then_identify_from_the_command_line(tmp_path):
    make_csv(tmp_path / "data.csv", n=30)
    mp = write_map(tmp_path / "map.yaml", BASIC_MAP)
    ds = tmp_path / "d.parquet"
    r = subprocess.run([sys.executable, "-m", "scp.cli", "import-csv", str(tmp_path / "data.csv"),
                        "--map", str(mp), "-o", str(ds), "--json"],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["configurations"] == 30 and summary["rows_read"] == 30
    # identify's own subprocess test is in test_identify.py: this step runs in-process
    r = conftest_run_cli("identify", ds, "-o", tmp_path / "m.yaml", "--json", cwd=REPO)
    assert r.returncode == 0, r.stderr
    model = json.loads(r.stdout)
    np.testing.assert_allclose(model["gain"][0], [1.0, -0.2], atol=1e-9)
    assert model["made_from"]["dataset"]["sha256"] == sha256_file(ds)


SRC = REPO.parent / "shared" / "datasets" / "asl-trunk" / "steady_state.csv"
SHIPPED = REPO / "datasets" / "asl-trunk"


def test_shipped_asl_dataset_is_the_documented_conversion(tmp_path):
    frame, meta = read_parquet(SHIPPED / "dataset.parquet", "dataset")
    assert len(frame) == 3489
    assert [c["name"] for c in meta["inputs"]] == [f"u{j}" for j in range(1, 7)]
    assert all(c["unit"] == "pct" and c["min"] == -100 and c["max"] == 100
               for c in meta["inputs"])
    assert meta["tip_sensor"] == "disk3"
    np.testing.assert_array_equal(frame["x_mm"], frame["disk3_x_mm"])
    assert (SHIPPED / "LICENSE").read_text().startswith("MIT License")
    assert meta["made_from"]["map"]["sha256"] == sha256_file(SHIPPED / "map.yaml")
    if not SRC.exists():
        pytest.skip("source CSV not available")
    assert meta["made_from"]["csv"]["sha256"] == sha256_file(SRC)
    again = import_csv(SRC, load_import_map(SHIPPED / "map.yaml")).frame
    pd.testing.assert_frame_equal(again.reset_index(drop=True), frame, check_dtype=False)
    raw = pd.read_csv(SRC)
    np.testing.assert_allclose(frame["u3_pct"], raw["u3"] * 100)
    np.testing.assert_allclose(frame["y_mm"], raw["y3"] * 1000)


# ---------------------------------------------------------------- issue 20, part 3
def _import_fails(tmp_path, text: str, message: str) -> None:
    """``scp import-csv`` of CSV ``text``: exit 2, one line matching ``message``, no dataset."""
    import re

    (tmp_path / "data.csv").write_text(text)
    mp = write_map(tmp_path / "map.yaml", BASIC_MAP)
    r = conftest_run_cli("import-csv", tmp_path / "data.csv", "--map", mp,
                         "-o", tmp_path / "d.parquet")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(message, lines[0]), r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.csv", "map.yaml"]


def test_a_row_with_one_field_more_than_the_header_is_refused(tmp_path):
    """Before (issue 20): every row one field longer than the header was imported with exit
    0, its columns shifted (pandas took the first field as the index: cmd_a got cmd_b's
    values ... the last column the extra field)."""
    make_csv(tmp_path / "data.csv")
    text = (tmp_path / "data.csv").read_text().splitlines()
    shifted = "\n".join([text[0]] + [line + ",9" for line in text[1:]]) + "\n"
    _import_fails(tmp_path, shifted, r"data\.csv: line 2 has 9 fields, the header has 8")


def test_a_column_named_twice_in_the_header_is_refused(tmp_path):
    """Before (issue 20): the first of two 'tip_x' columns was used silently."""
    df = make_csv(tmp_path / "data.csv")
    text = df.rename(columns={"unused": "tip_x"}).to_csv(index=False)
    _import_fails(tmp_path, text, r"data\.csv: column 'tip_x' appears twice in the header "
                                  r"\(fields 4 and 8\)")


@settings(max_examples=40, deadline=None)
@given(row=st.integers(0, 11), delta=st.sampled_from([-2, -1, 1, 3]))
def test_any_row_of_the_wrong_length_is_refused_naming_its_line(tmp_path_factory, row, delta):
    tmp_path = tmp_path_factory.mktemp("rows")
    make_csv(tmp_path / "data.csv")
    lines = (tmp_path / "data.csv").read_text().splitlines()
    fields = lines[1 + row].split(",")
    fields = fields[:delta] if delta < 0 else fields + ["1"] * delta
    lines[1 + row] = ",".join(fields)
    _import_fails(tmp_path, "\n".join(lines) + "\n",
                  rf"data\.csv: line {row + 2} has {8 + delta} fields, the header has 8")
