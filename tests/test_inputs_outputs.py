"""Inputs and outputs (issue 11, items 8-11): the plain-YAML loader, strict numbers, unknown
keys, one-line messages, no output over an input, validate with unreachable targets, and a
resume command that is never word-wrapped. In-process through scp.cli.main unless a real
process is the point."""

from __future__ import annotations

import shutil
import signal
import subprocess
from pathlib import Path

import pytest
import yaml

from scp.artefacts import parse_yaml_text, read_parquet, write_parquet
from scp.cli import main as cli_main
from scp.errors import InputError
from tests.conftest import hang_guard, interruptible, wait_until_ready

ROOT = Path(__file__).resolve().parents[1]
SCP = str(ROOT / ".venv" / "bin" / "scp")
SIM = ROOT / "configs" / "rigs" / "sim.yaml"
SMALL = ROOT / "configs" / "sweeps" / "small.yaml"
MODEL = ROOT / "configs" / "models" / "example-affine.yaml"
TARGETS = ROOT / "configs" / "targets" / "demo.yaml"


def run_cli(argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        cli_main([str(a) for a in argv])
    _, err = capsys.readouterr()
    return int(exc.value.code or 0), err


def one_error(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("scp: error: "), err
    assert "Traceback" not in err and "internal error" not in err
    return lines[0]


# ---------------------------------------------------------------- 8. the plain loader
BOMB = ("a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
        "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c]\n"
        "e: &e [*d, *d, *d, *d, *d, *d, *d, *d, *d]\nf: &f [*e, *e, *e, *e, *e, *e, *e, *e, *e]\n"
        "g: [*f, *f, *f, *f, *f, *f, *f, *f, *f]\n")


@pytest.mark.parametrize("text, message", [
    (BOMB, "aliases expand the document"),
    ("a: &r [1, *r]\n", "recursive alias"),
    ("a: !!set {x, y}\n", "tag '!!set' is not plain YAML"),
    ("a: !!binary aGVsbG8=\n", "tag '!!binary'"),
    ("a: !!timestamp 2001-12-14\n", "tag '!!timestamp'"),
    ("a: !!python/object/apply:os.system [ls]\n", "is not plain YAML"),
    ("a: !mine 3\n", "tag '!mine'"),
    ("a: 1\nb:\n  c: 2\n  c: 3\n", "line 4: key 'c' appears twice (first at line 3)"),
    ("? [1, 2]\n: x\n", "a mapping key must be a string or a number"),
    ("a: " + "9" * 5000 + "\n", "not valid YAML"),
    ("[" * 20000 + "]" * 20000, "not valid YAML"),
])
def test_the_plain_loader_refuses_what_is_not_plain_data_in_one_line(text, message):
    with hang_guard("the plain loader"), pytest.raises(InputError, match="^f.yaml: ") as exc:
        parse_yaml_text(text, "f.yaml")
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_the_plain_loader_reads_dates_as_text_and_yaml_1_2_floats_as_numbers():
    doc = parse_yaml_text("created: 2025-01-01\nk: 2.5e6\nm: 1e-3\n<<: x\n")
    assert doc == {"created": "2025-01-01", "k": 2.5e6, "m": 1e-3, "<<": "x"}


def test_an_alias_bomb_model_is_refused_by_solve_without_a_hang(tmp_path, capsys):
    f = tmp_path / "bomb.yaml"                     # a 416-byte bomb at the end of a model
    f.write_text(MODEL.read_text() + "".join(f"bomb_{ln}\n" for ln in BOMB.splitlines()))
    import tracemalloc

    tracemalloc.start()        # memory is what a bomb costs, and it does not vary with load
    try:
        with hang_guard("solve of an alias bomb"):
            code, err = run_cli(["solve", "--model", f, "--target", "30,20,-25"], capsys)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert code == 2 and "aliases expand" in one_error(err)
    assert peak < 100e6, peak  # refused before it expands (before: 950 MB and > 30 s)


@pytest.mark.parametrize("meta", [b"[]", b"null", b"3", b'"x"', b"{"])
def test_parquet_scp_metadata_that_is_not_a_mapping_is_exit_2(meta, tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.parquet as pq

    f = tmp_path / "d.parquet"
    pq.write_table(pa.table({"a": [1.0]}).replace_schema_metadata({b"scp": meta}), f)
    for argv in (["describe", f], ["identify", f, "-o", tmp_path / "m.yaml"]):
        code, err = run_cli(argv, capsys)
        assert code == 2 and "scp metadata" in one_error(err)


def test_pyarrows_multi_line_messages_are_one_line(tmp_path, capsys):
    f = tmp_path / "bad.parquet"
    f.write_bytes(b"PAR1" + b"\x15\x04" * 500 + b"PAR1")
    code, err = run_cli(["identify", f, "-o", tmp_path / "m.yaml"], capsys)
    assert code == 2 and str(f) in one_error(err)


# ---------------------------------------------------------------- 11. smaller ones
def _rig(tmp_path: Path, edit) -> Path:
    doc = yaml.safe_load(SIM.read_text())
    edit(doc)
    f = tmp_path / "rig.yaml"
    f.write_text(yaml.safe_dump(doc, sort_keys=False))
    return f


def _dry_sweep(rig: Path, tmp_path: Path, capsys) -> tuple[int, str]:
    return run_cli(["sweep", "--rig", rig, "--plan", SMALL, "-o", tmp_path / "ds.parquet",
                    "--dry-run"], capsys)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["actuators"].update(minkpa=0), "field 'actuators.minkpa' is unknown "
                                                "(did you mean 'actuators.min_kpa'?)"),
    (lambda d: d.update(sensor=["a"]), "field 'sensor' is unknown (did you mean 'sensors'?)"),
    (lambda d: d["actuators"].update(max_kpa=True), "'actuators.max_kpa' must be a number"),
    (lambda d: d["actuators"].update(max_kpa="550"), "'actuators.max_kpa' must be a number, "
                                                     "got '550'"),
    (lambda d: d.update(kind=["sim"]), "field 'kind' is ['sim']"),
    (lambda d: d["actuators"].update(max_kpa=int("9" * 400)), "an integer of 400 digits"),
])
def test_rig_config_mistakes_are_named(edit, message, tmp_path, capsys):
    code, err = _dry_sweep(_rig(tmp_path, edit), tmp_path, capsys)
    assert code == 2 and message in one_error(err)


def test_a_duplicate_key_in_a_rig_config_is_refused_not_the_later_one_winning(tmp_path, capsys):
    text = SIM.read_text().replace("  max_kpa: 500", "  max_kpa: 500\n  max_kpa: 590", 1)
    assert "max_kpa: 590" in text
    f = tmp_path / "rig.yaml"
    f.write_text(text)
    code, err = _dry_sweep(f, tmp_path, capsys)
    assert code == 2 and "key 'max_kpa' appears twice" in one_error(err)


def test_model_mistakes_are_named(tmp_path, capsys):
    doc = yaml.safe_load(MODEL.read_text())
    cases = [
        (dict(doc, ofset=[0, 0, 0]), "field 'ofset' is unknown (did you mean 'offset'?)"),
        (dict(doc, gain=[[True] + row[1:] for row in doc["gain"]]), "'gain[0][0]' must be a "
                                                                     "number, got True"),
        (dict(doc, offset=["550", 0, 0]), "'offset[0]' must be a number, got '550'"),
    ]
    for body, message in cases:
        f = tmp_path / "m.yaml"
        f.write_text(yaml.safe_dump(body, sort_keys=False))
        code, err = run_cli(["solve", "--model", f, "--target", "30,20,-25"], capsys)
        assert code == 2 and message in one_error(err), err


def test_a_negative_std_in_a_calibration_is_refused(tmp_path, capsys):
    shutil.copy(SIM, tmp_path / "rig.yaml")
    code, err = run_cli(["calibrate", "--rig", tmp_path / "rig.yaml", "--duration", "0.5",
                         "--settle", "0", "-o", tmp_path / "cal.yaml"], capsys)
    assert code == 0, err
    doc = yaml.safe_load((tmp_path / "cal.yaml").read_text())
    doc["sensors"]["tip1"]["std"][2] = -0.2
    (tmp_path / "cal.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    code, err = run_cli(["sweep", "--rig", tmp_path / "rig.yaml", "--calibration",
                         tmp_path / "cal.yaml", "--plan", SMALL, "-o", tmp_path / "d.parquet",
                         "--dry-run"], capsys)
    assert code == 2 and "field 'sensors.tip1.std[2]' must be within [0, inf]" in one_error(err)


# ---------------------------------------------------------------- 9. -o over an input
def test_no_command_writes_over_its_own_input(tmp_path, capsys):
    m = tmp_path / "m.yaml"
    shutil.copy(MODEL, m)
    before = m.read_bytes()
    (tmp_path / "link.yaml").symlink_to(m)
    for out in (m, tmp_path / "link.yaml", tmp_path / "sub" / ".." / "m.yaml"):
        (tmp_path / "sub").mkdir(exist_ok=True)
        code, err = run_cli(["solve", "--model", m, "--target", "30,20,-25", "-o", out], capsys)
        assert code == 2 and "is also the model this command reads" in one_error(err)
    assert m.read_bytes() == before
    # validate: the summary written beside -o would be the model (m.parquet -> m.yaml)
    shutil.copy(SIM, tmp_path / "rig.yaml")
    code, err = run_cli(["validate", "--model", m, "--dataset",
                         ROOT / "datasets" / "asl-trunk" / "dataset.parquet",
                         "-o", tmp_path / "m.parquet"], capsys)
    assert code == 2 and "m.yaml: is also the model" in one_error(err)
    assert m.read_bytes() == before
    # sweep: the rig config as the dataset, or the dataset as its transients
    rig = tmp_path / "rig.yaml"
    code, err = run_cli(["sweep", "--rig", rig, "--plan", SMALL, "--calibration", m,
                         "-o", rig], capsys)
    assert code == 2 and "rig.yaml: is also the rig" in one_error(err)
    code, err = run_cli(["sweep", "--rig", rig, "--plan", SMALL, "--calibration", m,
                         "-o", tmp_path / "d.parquet", "--transients", tmp_path / "d.parquet"],
                        capsys)
    assert code == 2 and "the same file" in err


def test_an_existing_output_of_another_kind_needs_force(tmp_path, capsys):
    out = tmp_path / "sol.yaml"
    shutil.copy(MODEL, out)                      # a model where a solution would go
    argv = ["solve", "--model", MODEL, "--target", "30,20,-25", "-o", out]
    code, err = run_cli(argv, capsys)
    assert code == 2 and "exists and is a scp.model artefact, not scp.solution; add --force" \
        in one_error(err)
    assert out.read_text() == MODEL.read_text()
    code, err = run_cli([*argv, "--force"], capsys)
    assert code == 0, err
    assert yaml.safe_load(out.read_text())["schema"] == "scp.solution/1"
    code, err = run_cli(argv, capsys)            # the same kind is replaced freely
    assert code == 0, err
    notes = tmp_path / "notes.yaml"
    notes.write_text("my notes\n")
    code, err = run_cli(["solve", "--model", MODEL, "--target", "30,20,-25", "-o", notes],
                        capsys)
    assert code == 2 and "not an scp artefact" in one_error(err)
    assert notes.read_text() == "my notes\n"


def test_the_writer_itself_refuses_an_input_as_output(tmp_path):
    import pandas as pd

    f = tmp_path / "d.parquet"
    write_parquet(f, "dataset", pd.DataFrame({"a": [1.0]}))
    with pytest.raises(InputError, match="is also the dataset"):
        write_parquet(f, "transients", pd.DataFrame({"a": [1.0]}), inputs={"dataset": f})
    assert read_parquet(f, "dataset")[1]["schema"] == "scp.dataset/1"


# ---------------------------------------------------------------- 10. validate, unreachable
@pytest.fixture(scope="module")
def cal(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    shutil.copy(SIM, d / "rig.yaml")
    with pytest.raises(SystemExit) as exc:
        cli_main(["calibrate", "--rig", str(d / "rig.yaml"), "--duration", "1", "--settle",
                  "0.5", "-o", str(d / "cal.yaml")])
    assert exc.value.code in (0, None)
    return d


def test_validate_with_no_reachable_target_moves_nothing(cal, tmp_path, capsys, monkeypatch):
    import scp.rig.config as rc

    def never(*a, **k):
        raise AssertionError("the rig was opened")

    monkeypatch.setattr(rc, "open_rig", never)
    code, err = run_cli(["validate", "--rig", cal / "rig.yaml", "--calibration",
                         cal / "cal.yaml", "--model", MODEL, "--targets", TARGETS, "-o",
                         tmp_path / "v.parquet"], capsys)
    line = one_error(err)
    assert code == 2 and "none of the 3 targets is reachable" in line and "--closest" in line
    assert not (tmp_path / "v.parquet").exists()


@pytest.mark.slow
def test_validate_closest_measures_unreachable_targets_apart(cal, tmp_path, capsys):
    code, err = run_cli(["validate", "--rig", cal / "rig.yaml", "--calibration",
                         cal / "cal.yaml", "--model", MODEL, "--targets", TARGETS, "-o",
                         tmp_path / "v.parquet", "--closest", "--no-plot"], capsys)
    assert code == 0, err
    summary = yaml.safe_load((tmp_path / "v.yaml").read_text())["summary"]
    assert summary["reachable"] == 0 and summary["unreachable"] == 3
    assert summary["unreachable_measured"] == 3
    assert summary["error"] == {"count": 0}
    assert summary["unreachable_error"]["count"] == 3


# ---------------------------------------------------------------- 11. the resume command
def test_the_resume_command_printed_on_ctrl_c_is_never_wrapped(tmp_path):
    deep = tmp_path / ("a-rather-long-folder-name-" * 3) / "and-another-long-one"
    deep.mkdir(parents=True)
    shutil.copy(SIM, deep / "rig.yaml")
    subprocess.run([SCP, "calibrate", "--rig", str(deep / "rig.yaml"), "--duration", "1",
                    "-o", str(deep / "cal.yaml")], check=True, capture_output=True)
    args = [SCP, "sweep", "--rig", str(deep / "rig.yaml"), "--calibration",
            str(deep / "cal.yaml"), "--plan", str(SMALL), "-o", str(deep / "ds.parquet")]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=interruptible)
    jdir = deep / "ds.parquet.journal"
    wait_until_ready(proc, lambda: (jdir / "trials.jsonl").exists() and (
        jdir / "trials.jsonl").read_bytes().count(b'"type":"trial"') >= 2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    resume = [ln.strip() for ln in err.splitlines() if ln.strip().startswith("scp sweep")]
    assert len(resume) == 1 and len(resume[0]) > 200, err
    assert resume[0].split() == ["scp", *args[1:], "--resume"]
