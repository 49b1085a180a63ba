"""Malformed input files (issue 11, items 8 and 11): every artefact kind scp reads is fuzzed
through the command line, in-process (scp.cli.main), from a valid file of that kind. Each
case replaces, deletes or duplicates one field of the document (or, for Parquet, of its
``scp`` metadata) with a hostile value: numbers too large for a float, non-finite numbers,
booleans and strings where numbers go, empty or nested containers, tags (!!binary, !!set,
!!timestamp, application tags), alias bombs, recursive aliases, duplicate keys, near-miss
key names. Every case must end as a success (the value was harmless there) or as exit 2
with one line naming the file, never a traceback or an internal error, and within a few
seconds (a SIGALRM turns a hang into a failure). Structural hostility (a tag, an alias
bomb, a recursive alias, a duplicate key) must always be exit 2.

``SCP_FUZZ_CASES`` sets the cases per kind (default 40); ``SCP_FUZZ_REPORT=path`` writes
the per-kind counts as JSON (the figures of the issue's closing note).
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import time
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from scp.artefacts import read_parquet, write_parquet, write_yaml
from scp.cli import main as cli_main
from tests.conftest import hang_guard

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "configs" / "rigs" / "sim.yaml"
SMALL = ROOT / "configs" / "sweeps" / "small.yaml"
MODEL = ROOT / "configs" / "models" / "example-affine.yaml"
TARGETS = ROOT / "configs" / "targets" / "demo.yaml"
N_CASES = int(os.environ.get("SCP_FUZZ_CASES", "40"))

BOMB = ("[&a [x, x, x, x, x, x, x, x, x], &b [*a, *a, *a, *a, *a, *a, *a, *a, *a], "
        "&c [*b, *b, *b, *b, *b, *b, *b, *b, *b], &d [*c, *c, *c, *c, *c, *c, *c, *c, *c], "
        "&e [*d, *d, *d, *d, *d, *d, *d, *d, *d], &f [*e, *e, *e, *e, *e, *e, *e, *e, *e], "
        "[*f, *f, *f, *f, *f, *f, *f, *f, *f]]")
#: raw YAML put where a value was; the second element says it is never plain data
YAML_VALUES = [
    ("9" * 400, False), ("-" + "9" * 400, False), ("1e400", False), (".nan", False),
    (".inf", False), ("-.inf", False), ("'550'", False), ("true", False), ("null", False),
    ("[]", False), ("{}", False), ("[[1, 2], [3]]", False), ("-1", False), ("1e300", False),
    ("1e11", False), ("0", False), ("'" + "x" * 5000 + "'", False), ("[sim]", False),
    ("{a: 1}", False), ("2025-01-01", False), ("2001-12-14 21:59:43.10 -5", False),
    ("!!binary aGVsbG8=", True), ("!!set {a, b}", True), ("!!timestamp 2001-12-14", True),
    ("!!python/tuple [1, 2]", True), ("!custom 3", True), ("!!omap [{a: 1}]", True),
    (BOMB, True), ("&r [1, *r]", True),
]
#: JSON put where a metadata value was
JSON_VALUES = [
    int("9" * 400), -(10 ** 400), float("inf"), float("nan"), "550", True, None, [], {},
    [[1, 2], [3]], -1, 1e300, 0, "x" * 5000, ["sim"], {"a": 1}, "2025-01-01", 1.5,
]

COUNTS: dict[str, dict[str, int]] = {}


def _paths(doc, prefix=()):
    """Every path (tuple of keys and indices) into a document, the root's children first."""
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append((*prefix, k))
            out.extend(_paths(v, (*prefix, k)))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append((*prefix, i))
            out.extend(_paths(v, (*prefix, i)))
    return out


def _parent(doc, path):
    node = doc
    for k in path[:-1]:
        node = node[k]
    return node


MARK = "@@HOSTILE@@"


def yaml_case(doc: dict, rng: np.random.Generator) -> tuple[str, bool, str]:
    """One mutated YAML text: (text, structural, what)."""
    doc = copy.deepcopy(doc)
    paths = _paths(doc)
    path = paths[int(rng.integers(len(paths)))]
    parent = _parent(doc, path)
    op = rng.choice(["replace"] * 6 + ["delete", "duplicate", "rename"])
    raw, structural = YAML_VALUES[int(rng.integers(len(YAML_VALUES)))]
    what = f"{op} {'.'.join(map(str, path))}"
    if op == "delete":
        del parent[path[-1]]
        return yaml.safe_dump(doc, sort_keys=False), False, what
    if op == "rename" and isinstance(parent, dict):
        key = str(path[-1])
        new = key[:-1] if len(key) > 2 else key + "x"
        items = [(new if k == path[-1] else k, v) for k, v in parent.items()]
        parent.clear()
        parent.update(items)
        return yaml.safe_dump(doc, sort_keys=False), False, what + f" -> {new}"
    if op == "duplicate" and isinstance(parent, dict):
        # the parent mapping in flow style, with its key given again at the end
        flow = yaml.safe_dump(parent, default_flow_style=True, width=10 ** 9).strip()
        dup = yaml.safe_dump({path[-1]: 590}, default_flow_style=True).strip()[1:-1]
        text_parent = flow[:-1] + ", " + dup + "}"
        if len(path) == 1:
            text = yaml.safe_dump(doc, sort_keys=False) + dup + "\n"
        else:
            _parent(doc, path[:-1])[path[-2]] = MARK
            text = yaml.safe_dump(doc, sort_keys=False).replace(f"'{MARK}'", text_parent)
        return text, True, what
    parent[path[-1]] = MARK
    text = yaml.safe_dump(doc, sort_keys=False, width=10 ** 9).replace(f"'{MARK}'", raw)
    return text, structural, what + f" = {raw[:30]}"


def json_case(meta: dict, rng: np.random.Generator) -> tuple[object, str]:
    meta = copy.deepcopy(meta)
    if rng.random() < 0.08:
        whole = [[], None, "x", 3, [meta]][int(rng.integers(5))]
        return whole, f"whole metadata = {str(whole)[:30]}"
    paths = _paths(meta)
    path = paths[int(rng.integers(len(paths)))]
    parent = _parent(meta, path)
    if rng.random() < 0.15:
        del parent[path[-1]]
        return meta, f"delete {'.'.join(map(str, path))}"
    value = JSON_VALUES[int(rng.integers(len(JSON_VALUES)))]
    parent[path[-1]] = value
    return meta, f"replace {'.'.join(map(str, path))} = {str(value)[:30]}"


def write_meta(src: Path, dst: Path, meta: object) -> None:
    import pyarrow.parquet as pq

    table = pq.read_table(src)
    md = dict(table.schema.metadata or {})
    md[b"scp"] = json.dumps(meta).encode()
    pq.write_table(table.replace_schema_metadata(md), dst)


def run(argv: list[str], capsys) -> tuple[int, str, float]:
    """``scp ARGV`` in-process under the hang guard (a case that runs HANG_S fails the test
    as hung); its exit status, stderr and wall seconds (reported, never asserted)."""
    t0 = time.perf_counter()
    with hang_guard(f"scp {argv[0]}"), pytest.raises(SystemExit) as exc:
        cli_main(argv)
    _, err = capsys.readouterr()
    return int(exc.value.code or 0), err, time.perf_counter() - t0


def check(kind: str, code: int, err: str, dt: float, structural: bool, what: str) -> None:
    c = COUNTS.setdefault(kind, {"cases": 0, "exit_0": 0, "exit_2": 0, "one_line": 0,
                                 "no_hang": 0, "max_s": 0.0})
    c["cases"] += 1
    c["exit_0"] += code == 0
    c["exit_2"] += code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("scp: ")]
    c["one_line"] += code == 0 or (len(errors) == 1 and errors == lines[-1:])
    c["no_hang"] += 1      # it returned under the hang guard (a hang fails its test)
    c["max_s"] = max(c["max_s"], round(dt, 3))
    assert "Traceback" not in err and "internal error" not in err, f"{kind}: {what}: {err}"
    assert code in (0, 2), f"{kind}: {what}: exit {code}: {err}"
    if code == 2:
        assert len(errors) == 1 and "\n" not in errors[0].strip(), f"{kind}: {what}: {err}"
    if structural:
        assert code == 2, f"{kind}: {what}: a structural mutation was accepted"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Valid files of every kind: the repo's configs, a calibration and a small sweep's
    dataset and transients on a private copy of the sim rig."""
    d = tmp_path_factory.mktemp("world")
    shutil.copy(SIM, d / "rig.yaml")
    with pytest.raises(SystemExit) as exc:
        cli_main(["calibrate", "--rig", str(d / "rig.yaml"), "--duration", "1", "--settle",
                  "0.5", "--seed", "3", "-o", str(d / "cal.yaml")])
    assert exc.value.code in (0, None)
    # a dataset and transients written by hand (the sweep's schema, a 3-input rig)
    rng = np.random.default_rng(0)
    P = rng.uniform(0, 400, (12, 3))
    frame = pd.DataFrame({"config_id": np.arange(12)} | {f"p{i+1}_kpa": P[:, i] for i in range(3)}
                         | {c: P @ rng.normal(0, 0.1, 3) for c in
                            ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg")}
                         | {"n_kept": np.full(12, 3), "n_dropped": np.zeros(12, int),
                            "settled": np.ones(12, bool)})
    meta = {"inputs": [{"name": f"p{i+1}", "unit": "kPa", "min": 0.0, "max": 500.0}
                       for i in range(3)],
            "outputs": [{"name": n, "unit": u} for n, u in
                        (("x", "mm"), ("y", "mm"), ("z", "mm"))],
            "tip_sensor": "tip2", "rig": {"name": "x", "kind": "sim"},
            "sweep": {"plan": "p", "repeats": 3, "seed": 1}}
    write_parquet(d / "ds.parquet", "dataset", frame, meta=meta)
    # four step transients of the same 3-input rig, first-order responses
    t = np.arange(1, 31) / 10.0
    rows = []
    for k in range(4):
        p0, p1 = P[k], P[k + 1]
        for tt in t:
            rows.append({"trial_id": k, "config_id": k + 1, "pass_id": 0, "repeat": 0,
                         "step": k, "t_s": tt}
                        | {f"p{i+1}_kpa": p1[i] for i in range(3)}
                        | {f"p{i+1}_kpa_prev": p0[i] for i in range(3)}
                        | {c: float((p0 + (p1 - p0) * (1 - np.exp(-tt / 0.4))) @ [0.05, 0.02,
                                                                                -0.01])
                           for c in ("x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg",
                                     "yaw_deg")}
                        | {"settled": True})
    write_parquet(d / "tr.parquet", "transients", pd.DataFrame(rows),
                  meta={"inputs": meta["inputs"], "tip_sensor": "tip2", "rig": meta["rig"]})
    csv = d / "data.csv"
    pd.DataFrame({"a": rng.uniform(0, 1, 10), "b": rng.uniform(0, 1, 10),
                  "x": rng.normal(size=10)}).to_csv(csv, index=False)
    write_yaml(d / "map.yaml", "import-map", {
        "inputs": [{"column": "a", "name": "u1", "unit": "pct", "scale": 100, "min": 0,
                    "max": 100}, {"column": "b", "name": "u2", "unit": "pct"}],
        "outputs": [{"column": "x", "name": "x", "unit": "mm", "scale": 1000, "offset": 5}],
        "tip_sensor": "tip", "rig": {"name": "bench"}})
    return d


def yaml_kinds(d: Path) -> dict[str, tuple[Path, list[str]]]:
    """kind -> (valid file, argv with FILE where the mutated file goes)."""
    out = str(d / "out")
    return {
        "model": (MODEL, ["solve", "--model", "FILE", "--target", "30,20,-25"]),
        "targets": (TARGETS, ["solve", "--model", str(MODEL), "--targets", "FILE"]),
        "plan": (SMALL, ["sweep", "--rig", str(SIM), "--plan", "FILE", "-o", out + ".parquet",
                         "--dry-run"]),
        "rig": (SIM, ["calibrate", "--rig", "FILE", "--duration", "0.2", "--settle", "0",
                      "-o", out + ".yaml", "--force"]),
        "calibration": (d / "cal.yaml", ["sweep", "--rig", str(d / "rig.yaml"), "--plan",
                                         str(SMALL), "--calibration", "FILE", "-o",
                                         out + ".parquet", "--dry-run"]),
        "import-map": (d / "map.yaml", ["import-csv", str(d / "data.csv"), "--map", "FILE",
                                        "-o", out + ".parquet", "--force"]),
    }


@pytest.mark.parametrize("kind", ["model", "targets", "plan", "rig", "calibration",
                                  "import-map"])
def test_fuzzed_yaml_artefacts_are_refused_in_one_line(kind, world, capsys):
    src, argv = yaml_kinds(world)[kind]
    doc = yaml.safe_load(src.read_text())
    rng = np.random.default_rng(zlib.crc32(kind.encode()))
    f = world / f"fuzz-{kind}.yaml"
    for _ in range(N_CASES):
        text, structural, what = yaml_case(doc, rng)
        f.write_text(text)
        code, err, dt = run([str(f) if a == "FILE" else a for a in argv], capsys)
        check(kind, code, err, dt, structural, what)


def test_fuzzed_dataset_metadata_is_refused_in_one_line(world, capsys):
    src = world / "ds.parquet"
    _, meta = read_parquet(src, "dataset")
    rng = np.random.default_rng(zlib.crc32(b"dataset"))
    f = world / "fuzz-dataset.parquet"
    argv = ["identify", str(f), "--basis", "affine", "-o", str(world / "m.yaml"), "--force"]
    for _ in range(N_CASES):
        mutated, what = json_case(meta, rng)
        write_meta(src, f, mutated)
        code, err, dt = run(argv, capsys)
        check("dataset", code, err, dt, False, what)


def read_transients(path: Path) -> None:
    """What ``scp identify --transients`` reads of a transients file before it fits: the
    artefact, and each output's step segments (scp.identify.tfest)."""
    from scp.identify.tfest import segments_from_transients

    frame, _ = read_parquet(path, "transients")
    for out in ("x_mm", "y_mm", "z_mm"):
        segments_from_transients(frame, out, ["p1_kpa", "p2_kpa", "p3_kpa"], where=str(path))


def test_fuzzed_transients_are_refused_in_one_line(world, capsys):
    """The transients reader (the library call the command makes; a valid file would go on
    to a transfer-function fit, too slow to repeat here): metadata and columns fuzzed."""
    import pyarrow.parquet as pq

    from scp.errors import InputError

    src = world / "tr.parquet"
    frame, meta = read_parquet(src, "transients")
    rng = np.random.default_rng(zlib.crc32(b"transients"))
    f = world / "fuzz-transients.parquet"
    bad_columns = [["x"] * len(frame), np.full(len(frame), np.nan), np.full(len(frame), np.inf),
                   np.full(len(frame), 1e300), np.zeros(len(frame), bool), None]
    for _ in range(N_CASES):
        if rng.random() < 0.5:
            mutated, what = json_case(meta, rng)
            write_meta(src, f, mutated)
        else:
            col = str(rng.choice(frame.columns))
            value = bad_columns[int(rng.integers(len(bad_columns)))]
            bad = frame.drop(columns=[col]) if value is None else frame.assign(**{col: value})
            what = f"column {col} " + ("dropped" if value is None else f"= {value[0]!r}")
            table = pq.read_table(src)
            import pyarrow as pa

            pq.write_table(pa.Table.from_pandas(bad, preserve_index=False)
                           .replace_schema_metadata(table.schema.metadata), f)
        t0 = time.perf_counter()
        try:
            with hang_guard("read_transients"):
                read_transients(f)
            code, err = 0, ""
        except InputError as exc:
            code, err = 2, f"scp: error: {exc}\n"
        check("transients", code, err, time.perf_counter() - t0, False, what)


def test_zz_report_fuzz_counts():
    """Print (and with SCP_FUZZ_REPORT write) the per-kind counts of the fuzz tests."""
    for kind, c in sorted(COUNTS.items()):
        assert c["one_line"] == c["no_hang"] == c["cases"], (kind, c)
        print(kind, c)
    if os.environ.get("SCP_FUZZ_REPORT"):
        Path(os.environ["SCP_FUZZ_REPORT"]).write_text(json.dumps(COUNTS, indent=1))
