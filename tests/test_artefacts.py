"""The artefact contract: headers, provenance, atomic writes, validating readers."""

from __future__ import annotations

import hashlib
import os

import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scp import __version__
from scp.artefacts import (
    artefact_kind,
    atomic_path,
    load_yaml_file,
    read_parquet,
    read_yaml,
    write_parquet,
    write_yaml,
)
from scp.errors import InputError
from scp.model import load_model


def test_yaml_round_trip_with_header_and_provenance(tmp_path):
    src = tmp_path / "src.txt"
    src.write_text("input")
    out = tmp_path / "a.yaml"
    write_yaml(out, "calibration", {"value": 1.5}, inputs={"rig": src})
    doc = read_yaml(out, "calibration")
    assert doc["schema"] == "scp.calibration/1"
    assert doc["scp_version"] == __version__
    assert doc["created"]
    assert doc["made_from"]["rig"]["sha256"] == hashlib.sha256(b"input").hexdigest()
    assert doc["value"] == 1.5
    assert oct(os.stat(out).st_mode & 0o777) != oct(0o600)


def test_parquet_round_trip_keeps_metadata(tmp_path):
    out = tmp_path / "d.parquet"
    write_parquet(out, "dataset", pd.DataFrame({"p1_kpa": [1.0, 2.0]}), meta={"tip": "tip2"})
    frame, meta = read_parquet(out, "dataset")
    assert list(frame["p1_kpa"]) == [1.0, 2.0]
    assert meta["schema"] == "scp.dataset/1" and meta["tip"] == "tip2"
    assert artefact_kind(out) == "scp.dataset/1"


def test_wrong_kind_and_future_version_are_refused_naming_the_file(tmp_path):
    out = tmp_path / "a.yaml"
    write_yaml(out, "calibration", {})
    with pytest.raises(InputError, match="expected 'scp.model/1'"):
        read_yaml(out, "model")
    out.write_text("schema: scp.model/99\n")
    with pytest.raises(InputError, match="version 99 is not supported"):
        load_model(out)
    out.write_text("schema: 12\n")
    with pytest.raises(InputError, match=str(out)):
        read_yaml(out, "model")
    pq = tmp_path / "x.parquet"
    pd.DataFrame({"a": [1]}).to_parquet(pq)
    with pytest.raises(InputError, match="no scp metadata"):
        read_parquet(pq, "dataset")
    pq.write_bytes(b"not parquet at all")
    with pytest.raises(InputError, match="not Parquet; expected 'scp.dataset/1'"):
        read_parquet(pq, "dataset")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    out = tmp_path / "keep.yaml"
    out.write_text("old\n")
    with pytest.raises(RuntimeError), atomic_path(out) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert out.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.yaml"]
    with pytest.raises(InputError, match="does not exist"), atomic_path(tmp_path / "no" / "x"):
        pass


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_property_any_text_is_parsed_or_refused_with_input_error(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("y") / "f.yaml"
    path.write_text(text, encoding="utf-8")
    try:
        load_model(path)
    except InputError as exc:
        assert str(path) in str(exc) and "\n" not in str(exc)
    try:
        load_yaml_file(path)
    except InputError:
        pass
