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
    out = _uncertain_plan(tmp_path, sim_small, 12, "--pool-from", "box")   # the old pool
    doc = load_yaml_file(out)
    assert set(doc["made_from"]) == {"rig", "model", "dataset"}
    P = _configs(out)
    assert len(P) == 12 and P.min() >= 0 and P.max() <= 500
    std, _ = dz.position_std(model, P)
    pool = 500 * dz.unit_points(1024, 6, 0)
    pool_std, _ = dz.position_std(model, pool)
    assert np.median(std) > np.percentile(pool_std, 75)    # where the model is least sure
    assert all(r.startswith("uncertain: predicted std") for r in doc["design"]["reasons"])


def _solver_set(model, seed: int = 5, n: int = 400) -> np.ndarray:
    """Where the model's solver goes (scp.solve, as scp solve does) for n targets of its
    workspace (its tip at uniform random pressures): another draw than any plan's."""
    import scp

    T = model.predict(np.random.default_rng(seed).uniform(0, 500, (n, 6)))
    return scp.solve(model, T).pressures


def _distance_to(P: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Each row of P's distance (kPa) to the nearest row of S."""
    return np.sqrt(((P[:, None, :] - S[None, :, :]) ** 2).sum(-1)).min(1)


def test_the_default_pool_is_where_the_solver_goes_and_says_so(tmp_path, sim_small):
    # the plan's configurations lie where the solver sends the arm for workspace targets
    # (antagonists vented, bounds active), not spread over the box; on the old pool (a
    # Sobol box) their distance to the solver's pressures is that of random box points
    model = _model(sim_small)
    out = _uncertain_plan(tmp_path, sim_small, 16)
    doc = load_yaml_file(out)
    P = _configs(out)
    assert len(P) == 16 and P.min() >= 0 and P.max() <= 500
    S = _solver_set(model)
    near = np.median(_distance_to(P, S))
    box = np.median(_distance_to(np.random.default_rng(6).uniform(0, 500, (200, 6)), S))
    assert near < 0.5 * box, (near, box)
    reasons = doc["design"]["reasons"]
    assert len(reasons) == 16
    assert all(r.startswith("workspace: ") and "where the solver goes for workspace target w"
               in r and "predicted std" in r for r in reasons), reasons[:2]
    assert "where the solver goes for the model's workspace targets" in doc["description"]
    # the box pool stays reachable and says so
    old = _uncertain_plan(tmp_path, sim_small, 16, "--pool-from", "box")
    assert all(r.startswith("uncertain: ") for r in load_yaml_file(old)["design"]["reasons"])
    assert np.median(_distance_to(_configs(old), S)) > near


def test_a_workspace_plan_keeps_to_a_narrower_rigs_limits(tmp_path, sim_small):
    # the rig's limits (tighter than the model's inputs) bound the targets' solutions and
    # their jittered copies: nothing outside reaches the plan
    text = SIM_YAML.read_text()
    assert "  min_kpa: 0\n" in text and "  max_kpa: 500 " in text
    rig = tmp_path / "narrow.yaml"
    rig.write_text(text.replace("  min_kpa: 0\n", "  min_kpa: 40\n")
                   .replace("  max_kpa: 500 ", "  max_kpa: 330 "))
    out = tmp_path / "w.yaml"
    run_cli("plan", "--rig", rig, "--from", sim_small.model, "--n", 30, "--pool", 512,
            "--round-kpa", 5, "--box-share", 0.2, "-o", out, check=0)
    P = np.array(load_yaml_file(out)["design"]["configs"], dtype=float)
    assert len(P) == 30 and P.min() >= 40 and P.max() <= 330
    assert (P == 40).sum() > 0.2 * P.size   # where the solver vents an antagonist: at 40


def test_equally_unsure_the_solvers_pressures_win_over_the_box(sim_small):
    # a model exactly as unsure everywhere: the box pool spreads over the box, the
    # workspace pool picks the pressures the solver needs (two or more inputs vented)
    import copy

    model = copy.copy(_model(sim_small))
    model.predict_std = lambda P: np.ones((len(P), 3))
    lo, hi = np.zeros(6), np.full(6, 500.0)
    S = _solver_set(model)
    assert np.all((S <= 1e-6).sum(1) >= 2)           # what the solver does on this arm
    got = {}
    for pool_from in dz.POOLS:
        des = dz.most_uncertain(model, lo, hi, 20, seed=3, pool=1024, pool_from=pool_from)
        got[pool_from] = np.median(_distance_to(des.configs, S))
        assert np.all(des.configs >= lo) and np.all(des.configs <= hi)
    assert got["workspace"] < 0.3 * got["box"], got
    # a box share mixes the two: that share of the picks from the box, given the others
    mixed = dz.most_uncertain(model, lo, hi, 20, seed=3, pool=1024, pool_from="workspace",
                              box_share=0.25)
    heads = [r.split(":")[0] for r in mixed.reasons]
    assert heads == ["workspace"] * 15 + ["uncertain"] * 5
    assert mixed.info["picked_from_workspace"] == 15
    assert np.median(_distance_to(mixed.configs[:15], S)) < 0.3 * got["box"]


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
                            pool_from="box", round_kpa=None)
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
                            pool_from="box", round_kpa=None)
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
    (("--space-filling", 5, "--pool-from", "box"), "--pool-from is for --from MODEL"),
    (("--from", "MODEL", "--targets", "T.csv", "--pool-from", "box"),
     "--pool-from is for --from MODEL --n N, not --targets"),
    (("--from", "MODEL", "--targets", "T.csv", "--box-share", 0.5),
     "--box-share is for --from MODEL --n N, not --targets"),
    (("--from", "MODEL", "--n", 3, "--pool-from", "box", "--box-share", 0.5),
     "--box-share is for --pool-from workspace"),
    (("--from", "MODEL", "--n", 3, "--pool-from", "corners"),
     "Invalid value for '--pool-from': 'corners' is not one of 'workspace', 'box'"),
    (("--from", "MODEL", "--n", 3, "--box-share", 1.5), "Invalid value for '--box-share'"),
    (("--from", "MODEL", "--n", 3, "--box-share", "half"), "Invalid value for '--box-share'"),
])
def test_bad_input_is_one_line_exit_2_and_no_file(tmp_path, sim_small, args, message):
    asl = tmp_path / "asl.yaml"
    if "ASL" in args:
        run_cli("identify", ROOT / "datasets/asl-trunk/dataset.parquet", "-o", asl, check=0)
    subs = {"MODEL": str(sim_small.model), "ASL": str(asl), "T.csv": str(TARGETS)}
    args = [subs.get(a, a) if isinstance(a, str) else a for a in args]
    out = tmp_path / "plan.yaml"
    res = run_cli("plan", "--rig", SIM_YAML, *args, "-o", out, cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    # one line says what is wrong (click's own usage errors add its usage lines around it)
    line = res.stderr.strip().splitlines()[-1]
    assert "Traceback" not in res.stderr and message in line, res.stderr
    if not line.startswith("Error: "):
        assert "\n" not in res.stderr.strip(), res.stderr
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
       round_kpa=st.one_of(st.none(), st.floats(0.5, 50)),
       how=st.sampled_from(["task", *dz.POOLS]), box_share=st.floats(0, 1))
def test_property_model_plans_are_inside_the_limits(sim_small, lo, span, n, seed, spread,
                                                    round_kpa, how, box_share):
    from scp.model import load_model

    model = _model(sim_small)
    lo = np.array(lo)
    hi = lo + np.array(span)
    if how == "task":
        T = model.predict(np.random.default_rng(seed).uniform(0, 500, (3, 6)))
        des = dz.task_aware(model, T, lo, hi, n, seed, spread=spread, round_kpa=round_kpa,
                            per_target=8)
    else:   # a workspace pool: the model's tip over this box, solved within it, jittered
        des = dz.most_uncertain(model, lo, hi, n, seed, pool=64, spread=spread,
                                round_kpa=round_kpa, pool_from=how,
                                box_share=box_share if how == "workspace" else 0.0)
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
