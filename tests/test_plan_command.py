"""``scp plan``: space-filling, uncertainty and task-aware plans that ``scp sweep`` runs
(scp/acquire/design.py, scp/commands/plan.py; issue 23)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scp.acquire import design as dz
from scp.acquire.plan import is_monotone_pass, load_plan, order_passes
from scp.artefacts import load_yaml_file
from tests.conftest import ROOT, SIM_YAML, run_cli

ACT = [f"p{i}" for i in range(1, 7)]
TARGETS = ROOT / "configs" / "targets" / "demo.csv"


def _configs(path) -> np.ndarray:
    return load_plan(path).configurations(ACT, np.zeros(6), np.full(6, 500.0))


def test_space_filling_plan_is_read_and_dry_run_by_sweep(tmp_path):
    out = tmp_path / "p0.yaml"
    run_cli("plan", "--rig", SIM_YAML, "--space-filling", 24, "--seed", 4, "-o", out, check=0)
    doc = load_yaml_file(out)
    assert doc["schema"] == "scp.plan/1" and doc["made_from"]["rig"]["sha256"]
    design = doc["design"]
    assert len(design["configs"]) == len(design["reasons"]) == 24
    assert all(r.startswith("space-filling: scrambled Sobol") for r in design["reasons"])
    P = _configs(out)
    assert P.shape == (24, 6) and P.min() >= 0 and P.max() <= 500
    assert np.all(P == np.round(P))                        # --round-kpa 1
    # the file lists the configurations in the sweep's pass order: each pass monotone
    passes = order_passes(P)
    assert [k for p in passes for k in p] == list(range(24))
    assert all(is_monotone_pass(P, p) for p in passes)
    dry = run_cli("sweep", "--rig", SIM_YAML, "--plan", out, "--dry-run", "--json", "-o",
                  tmp_path / "x.parquet", check=0)
    import json

    summary = json.loads(dry.stdout)
    assert summary["configurations"] == 24 and summary["passes_per_repeat"] == len(passes)
    # seeded: the same seed gives the same plan, another seed another one
    again = tmp_path / "again.yaml"
    run_cli("plan", "--rig", SIM_YAML, "--space-filling", 24, "--seed", 4, "-o", again, check=0)
    assert np.array_equal(_configs(again), P)
    other = tmp_path / "other.yaml"
    run_cli("plan", "--rig", SIM_YAML, "--space-filling", 24, "--seed", 5, "-o", other, check=0)
    assert not np.array_equal(_configs(other), P)


def test_maximin_lhs_spreads_better_than_one_draw():
    lo, hi = np.zeros(3), np.full(3, 100.0)
    des = dz.space_filling(lo, hi, 20, seed=1, method="lhs", round_kpa=None)
    from scipy.stats import qmc

    one = qmc.LatinHypercube(d=3, seed=np.random.default_rng(1)).random(20)
    assert dz._min_distance(des.configs / 100) >= dz._min_distance(one)
    for j in range(3):   # still a Latin hypercube: one point in each of the 20 strata
        assert sorted(np.floor(des.configs[:, j] / 5).astype(int)) == list(range(20))


def test_a_planned_sweep_runs_and_keeps_the_reasons_out_of_the_way(tmp_path, sim_small):
    plan = tmp_path / "p.yaml"
    run_cli("plan", "--rig", SIM_YAML, "--space-filling", 8, "--repeats", 1, "--template",
            sim_small.plan, "-o", plan, check=0)
    doc = load_yaml_file(plan)
    assert doc["settle"] == load_yaml_file(sim_small.plan)["settle"]   # from --template
    run_cli("sweep", "--rig", SIM_YAML, "--calibration", sim_small.calibration, "--plan",
            plan, "-o", tmp_path / "d.parquet", check=0)
    from scp.identify.dataset import load_dataset

    data = load_dataset(tmp_path / "d.parquet")
    assert np.array_equal(np.unique(data.P, axis=0), np.unique(_configs(plan), axis=0))


def _uncertain_plan(tmp_path, sim_small, n=12, *extra):
    out = tmp_path / "u.yaml"
    run_cli("plan", "--rig", SIM_YAML, "--from", sim_small.model, "--dataset",
            sim_small.dataset, "--n", n, "--pool", 1024, *extra, "-o", out, check=0)
    return out


def test_uncertainty_plan_picks_where_the_model_is_unsure_and_spreads(tmp_path, sim_small):
    from scp.model import load_model

    model = load_model(sim_small.model)
    out = _uncertain_plan(tmp_path, sim_small)
    doc = load_yaml_file(out)
    assert set(doc["made_from"]) == {"rig", "model", "dataset"}
    P = _configs(out)
    assert len(P) == 12 and P.min() >= 0 and P.max() <= 500
    std, _ = dz.position_std(model, P)
    pool = 500 * dz.unit_points(1024, 6, 0)
    pool_std, _ = dz.position_std(model, pool)
    assert np.median(std) > np.percentile(pool_std, 75)    # where the model is least sure
    assert all(r.startswith("uncertain: predicted std") for r in doc["design"]["reasons"])


class _Peaked:
    """A model whose std peaks at the box's centre (one output, in mm)."""

    kind = "test"

    def __init__(self):
        from scp.model import Channel

        self.outputs = [Channel("x", "mm")]

    def predict_std(self, P):
        return np.exp(-np.sum((np.asarray(P) - 0.5) ** 2, axis=1, keepdims=True) / 0.1)


def test_the_batch_spreads_instead_of_piling_up_at_the_peak():
    model = _Peaked()
    des = dz.most_uncertain(model, np.zeros(2), np.ones(2), 8, seed=1, pool=2048,
                            round_kpa=None)
    pool = dz.unit_points(2048, 2, 1)
    top = pool[np.argsort(-model.predict_std(pool)[:, 0])[:8]]   # the 8 largest std alone
    assert dz._min_distance(des.configs) > 3 * dz._min_distance(top)
    assert np.max(np.abs(des.configs - 0.5)) < 0.5      # still about the peak, not the edges
    # the first pick is where one measurement teaches most: at the peak
    assert np.sum((des.configs[0] - 0.5) ** 2) < 0.01


def test_the_batch_stays_inside_where_the_box_corners_are_most_uncertain():
    # a least-squares-like std, growing to the corners (leverage); what the box needs is
    # inside: the integrated reduction keeps the batch off the corners the largest std
    # would pick
    class Leverage(_Peaked):
        def predict_std(self, P):
            return 1 + np.sum((np.asarray(P) - 0.5) ** 2, axis=1, keepdims=True)

    model = Leverage()
    des = dz.most_uncertain(model, np.zeros(6), np.ones(6), 20, seed=2, pool=2048,
                            round_kpa=None)
    pool = dz.unit_points(2048, 6, 2)
    top = pool[np.argsort(-model.predict_std(pool)[:, 0])[:20]]
    dist = np.sqrt(np.sum((des.configs - 0.5) ** 2, axis=1))
    assert np.median(dist) < np.median(np.sqrt(np.sum((top - 0.5) ** 2, axis=1)))


def test_known_configurations_push_the_batch_away():
    # a flat score: only the known points and the picks themselves decide
    C = np.linspace(0, 1, 101)[:, None]
    known = np.array([[0.0], [0.5], [1.0]])
    idx, *_ = dz.greedy_variance_reduction(C, np.ones(101), 2, np.array([0.1]), known)
    assert sorted(np.round(C[idx, 0], 2)) == [0.25, 0.75]


def test_task_aware_plan_sits_at_the_targets_solutions(tmp_path, sim_small):
    import scp
    from scp.model import load_model
    from scp.targets import load_targets

    out = tmp_path / "t.yaml"
    run_cli("plan", "--rig", SIM_YAML, "--from", sim_small.model, "--targets", TARGETS,
            "--n", 10, "-o", out, check=0)
    doc = load_yaml_file(out)
    assert "targets" in doc["made_from"]
    model = load_model(sim_small.model)
    T, names = load_targets(TARGETS, model.outputs)
    sol = np.round(scp.solve(model, T).pressures)
    width = dz.DEFAULT_SPREAD * 500
    P = np.array(doc["design"]["configs"], dtype=float)
    for p, reason in zip(P, doc["design"]["reasons"], strict=True):
        name = reason.split(":")[0].removeprefix("target ")
        assert name in names
        assert np.max(np.abs(p - sol[names.index(name)])) <= 1.6 * width
    # every target is served before any gets a second point: its solution
    served = [r.split(":")[0] for r in doc["design"]["reasons"]
              if r.split(": ")[1].startswith("its solution")]
    assert sorted(served) == sorted(f"target {n}" for n in names)


@pytest.mark.parametrize("args, message", [
    ((), "give one of --space-filling N or --from MODEL"),
    (("--space-filling", 5, "--from", "M"), "give one of --space-filling N or --from MODEL"),
    (("--space-filling", 5, "--n", 3), "--n is for --from MODEL"),
    (("--from", "MODEL",), "--from MODEL needs --n N"),
    (("--from", "MODEL", "--n", 5, "--method", "lhs"), "--method is for --space-filling"),
    (("--from", "MODEL", "--n", 5000, "--pool", 100), "--pool: 100 candidates for 5000"),
    (("--from", "MODEL", "--targets", "nowhere.csv"), "nowhere.csv: no such file"),
    (("--from", "MODEL", "--n", 3, "--dataset", "nowhere.parquet"), "nowhere.parquet"),
    (("--from", "ASL", "--n", 3), "do not match the rig's actuators"),
    (("--space-filling", 5, "--template", "MODEL"), "expected 'scp.plan/1'"),
])
def test_bad_input_is_one_line_exit_2_and_no_file(tmp_path, sim_small, args, message):
    asl = tmp_path / "asl.yaml"
    if "ASL" in args:
        run_cli("identify", ROOT / "datasets/asl-trunk/dataset.parquet", "-o", asl, check=0)
    subs = {"MODEL": str(sim_small.model), "ASL": str(asl)}
    args = [subs.get(a, a) if isinstance(a, str) else a for a in args]
    out = tmp_path / "plan.yaml"
    res = run_cli("plan", "--rig", SIM_YAML, *args, "-o", out, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    line = res.stderr.strip()
    assert "\n" not in line and "Traceback" not in line and message in line, line
    assert not out.exists()
    assert not list(tmp_path.glob(".plan.yaml.*"))        # no temporary left either


def test_click_rejects_bad_numbers(tmp_path):
    for args in (("--space-filling", 0), ("--space-filling", 4, "--spread", 0),
                 ("--space-filling", 4, "--round-kpa", -1)):
        res = run_cli("plan", "--rig", SIM_YAML, *args, "-o", tmp_path / "p.yaml")
        assert res.returncode == 2 and not (tmp_path / "p.yaml").exists()


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["design"]["reasons"].pop(), "field 'design[0].reasons' must be a list of"),
    (lambda d: d["design"]["reasons"].__setitem__(0, 3), "design[0].reasons[0]' must be text"),
    (lambda d: d["design"]["inputs"].reverse(), "field 'design[0].inputs'"),
])
def test_sweep_checks_a_plans_reasons_and_inputs(tmp_path, edit, message):
    from scp.artefacts import dump_yaml_text

    out = tmp_path / "p.yaml"
    run_cli("plan", "--rig", SIM_YAML, "--space-filling", 4, "-o", out, check=0)
    doc = load_yaml_file(out)
    edit(doc)
    out.write_text(dump_yaml_text(doc))
    res = run_cli("sweep", "--rig", SIM_YAML, "--plan", out, "--dry-run", "-o",
                  tmp_path / "x.parquet")
    assert res.returncode == 2 and message in res.stderr, res.stderr


box = st.lists(st.tuples(st.floats(0, 600, allow_nan=False), st.floats(0, 600, allow_nan=False)),
               min_size=1, max_size=6).map(lambda r: (np.array([min(a, b) for a, b in r]),
                                                      np.array([max(a, b) for a, b in r])))


@settings(max_examples=40, deadline=None)
@given(box=box, n=st.integers(1, 40), seed=st.integers(0, 2**32 - 1),
       method=st.sampled_from(dz.SPACE_FILLING),
       round_kpa=st.one_of(st.none(), st.floats(0.01, 200)))
def test_property_space_filling_is_inside_the_limits(box, n, seed, method, round_kpa):
    lo, hi = box
    des = dz.space_filling(lo, hi, n, seed, method, round_kpa)
    assert 1 <= len(des) <= n and len(des.reasons) == len(des)
    assert np.all(des.configs >= lo) and np.all(des.configs <= hi)
    ordered, _ = dz.in_pass_order(des)
    assert np.all(ordered.configs >= lo) and np.all(ordered.configs <= hi)


@settings(max_examples=15, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lo=st.lists(st.floats(0, 250), min_size=6, max_size=6),
       span=st.lists(st.floats(0, 250), min_size=6, max_size=6),
       n=st.integers(1, 12), seed=st.integers(0, 1000), spread=st.floats(0.01, 2),
       round_kpa=st.one_of(st.none(), st.floats(0.5, 50)), task=st.booleans())
def test_property_model_plans_are_inside_the_limits(sim_small, lo, span, n, seed, spread,
                                                    round_kpa, task):
    from scp.model import load_model

    model = _model(sim_small)
    lo = np.array(lo)
    hi = lo + np.array(span)
    if task:
        T = model.predict(np.random.default_rng(seed).uniform(0, 500, (3, 6)))
        des = dz.task_aware(model, T, lo, hi, n, seed, spread=spread, round_kpa=round_kpa,
                            per_target=8)
    else:
        des = dz.most_uncertain(model, lo, hi, n, seed, pool=64, spread=spread,
                                round_kpa=round_kpa)
    assert len(des) == min(n, len(des)) and len(des.reasons) == len(des)
    assert np.all(des.configs >= lo) and np.all(des.configs <= hi)
    assert load_model  # the model loads through the public loader (cached below)


_MODELS: dict = {}


def _model(run):
    from scp.model import load_model

    if run.model not in _MODELS:
        _MODELS[run.model] = load_model(run.model)
    return _MODELS[run.model]


def test_fewer_distinct_configurations_than_asked_is_said(tmp_path):
    out = tmp_path / "p.yaml"
    res = run_cli("plan", "--rig", SIM_YAML, "--space-filling", 100, "--round-kpa", 250,
                  "-o", out, check=0)
    n = len(load_yaml_file(out)["design"]["configs"])
    assert n < 100 and n == len(np.unique(_configs(out), axis=0))   # 3 levels: at most 729
    assert f"gives {n} distinct configurations, fewer than the 100 asked for" in res.stderr
