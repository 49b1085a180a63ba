"""Sweep plans chosen for what they will teach (``scp plan``; issue 23).

Three ways to choose the configurations of the next sweep, all inside an actuator box
``[lo, hi]`` (the rig's limits, tightened to the model's inputs when a model is given):

:func:`space_filling`
    a start before anything is known: scrambled Sobol points (``sobol``) or the maximin
    Latin hypercube of 32 seeded draws (``lhs``), scaled to the box;
:func:`most_uncertain`
    the configurations where the model is least sure: a large pool of candidates, each
    scored by the model's predictive std (``Model.predict_std``, every kind has one), chosen
    by greedy variance reduction (:func:`greedy_variance_reduction`). The pool is where the
    model's solver goes for targets across its workspace (``workspace``, the default:
    :func:`workspace_pool`; the variance summed over those solutions), optionally with a
    share of the picks from the box, or a scrambled-Sobol pool over the box (``box``);
:func:`task_aware`
    the configurations the user's targets need: the model's solution of each target
    (``scp.solve``) and copies jittered by the pressure change the predicted std stands
    for, chosen by the same greedy variance reduction: every target's solution first, then
    the copies.

Greedy variance reduction treats the score as the prior std of a Gaussian process with a
squared-exponential correlation of length ``spread`` (a fraction of the box per input):
each pick is the candidate whose measurement most reduces the variance summed over
reference points (a uniform subset of a box pool; for a workspace pool or targets, their
solutions) given the picks before it, so a batch spreads over where the uncertainty is,
inside the box, instead of piling up at its peak or in its corners (where the largest std of
a 6-input box sits).
Configurations already measured (``known``) count as picked before the batch starts (by
their nearest one: the prior std shrunk to ``s sqrt(1 - max_k rho(c, d_k)^2)``), so a model
whose std does not fall near its data (a least-squares kind) still looks elsewhere.

Every configuration carries the reason it was chosen (a line of text). :func:`in_pass_order`
puts a design in the order the sweep runs it (scp/acquire/plan.py ``order_passes``: the
fewest monotonic passes, so the fewest vents), and :func:`plan_document` writes the
``scp.plan/1`` body ``scp sweep`` reads (a ``list`` design with ``reasons``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scp.acquire.plan import MAX_CONFIGURATIONS
from scp.errors import InputError

#: candidates scored per batch when nothing says otherwise (a Sobol pool over the box)
DEFAULT_POOL = 4096
#: correlation length of the selection's kernel, as a fraction of the box per input
DEFAULT_SPREAD = 0.2
#: candidates per target of a task-aware plan (the solution and jittered copies of it)
PER_TARGET = 32
SPACE_FILLING = ("sobol", "lhs")


@dataclass
class Design:
    """Planned configurations (n, inputs), a reason per configuration, and what made them."""

    configs: np.ndarray
    reasons: list[str]
    method: str
    info: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.configs)

    def take(self, order: np.ndarray | list[int]) -> Design:
        order = np.asarray(order, dtype=int)
        return Design(self.configs[order], [self.reasons[i] for i in order], self.method,
                      dict(self.info))


# ---------------------------------------------------------------- checks
def check_box(lo: Any, hi: Any) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    if lo.ndim != 1 or lo.shape != hi.shape or lo.size == 0:
        raise InputError("lo, hi: need two vectors of one value per input", argument="lo")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise InputError("lo, hi: the actuator limits must be finite", argument="lo")
    if np.any(hi < lo):
        raise InputError("lo, hi: a lower limit is above its upper limit", argument="lo")
    return lo, hi


def check_count(n: Any, argument: str) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"{argument}: must be a positive integer, got {n!r}", argument=argument)
    if n > MAX_CONFIGURATIONS:
        raise InputError(f"{argument}: {n} configurations; at most {MAX_CONFIGURATIONS} can "
                         "run", argument=argument)
    return int(n)


def _check_fraction(v: float, argument: str) -> float:
    if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= 10):
        raise InputError(f"{argument}: must be a number in (0, 10], got {v!r}",
                         argument=argument)
    return float(v)


def snap(P: np.ndarray, lo: np.ndarray, hi: np.ndarray, round_kpa: float | None) -> np.ndarray:
    """Round to multiples of ``round_kpa`` (None: no rounding) and clip to the box, so every
    value is inside the limits whatever the rounding did."""
    P = np.asarray(P, dtype=float)
    if round_kpa is not None:
        if not (math.isfinite(round_kpa) and round_kpa > 0):
            raise InputError(f"round_kpa: must be positive, got {round_kpa!r}",
                             argument="round_kpa")
        P = np.round(P / round_kpa) * round_kpa
    return np.clip(P, lo, hi)


# ---------------------------------------------------------------- space filling
def unit_points(n: int, d: int, seed: int, method: str = "sobol") -> np.ndarray:
    """``n`` space-filling points in the unit cube [0, 1]^d, seeded."""
    from scipy.stats import qmc

    if method == "sobol":
        with warnings.catch_warnings():   # "balance properties" when n is not a power of 2
            warnings.simplefilter("ignore", UserWarning)
            return qmc.Sobol(d=d, scramble=True, seed=np.random.default_rng(seed)).random(n)
    if method == "lhs":  # maximin of 32 seeded draws: the largest nearest-neighbour distance
        rng = np.random.default_rng(seed)
        best, best_d = None, -1.0
        for _ in range(32):
            X = qmc.LatinHypercube(d=d, seed=rng).random(n)
            dmin = _min_distance(X)
            if dmin > best_d:
                best, best_d = X, dmin
        return best
    raise InputError(f"method: {method!r}; expected one of {', '.join(SPACE_FILLING)}",
                     argument="method")


def _min_distance(X: np.ndarray) -> float:
    if len(X) < 2:
        return math.inf
    sq = (X * X).sum(axis=1)
    D = sq[:, None] + sq[None, :] - 2 * X @ X.T
    np.fill_diagonal(D, np.inf)
    return float(np.sqrt(max(D.min(), 0.0)))


def space_filling(lo: Any, hi: Any, n: int, seed: int = 0, method: str = "sobol",
                  round_kpa: float | None = 1.0) -> Design:
    """``n`` space-filling configurations over the box (module docstring)."""
    lo, hi = check_box(lo, hi)
    n = check_count(n, "n")
    U = unit_points(n, lo.size, seed, method)
    P = snap(lo + U * (hi - lo), lo, hi, round_kpa)
    P, _ = _distinct(P)
    _warn_short(len(P), n, f"a {method} design")
    label = "scrambled Sobol" if method == "sobol" else "maximin Latin hypercube"
    reasons = [f"space-filling: {label} point {k + 1} of {n} (seed {seed})"
               for k in range(len(P))]
    return Design(P, reasons, f"space-filling ({label})",
                  {"design": method, "seed": seed, "requested": n})


def _distinct(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows of P in their first order (rounding can make two equal), and their
    indices."""
    _, first = np.unique(P, axis=0, return_index=True)
    keep = np.sort(first)
    return P[keep], keep


# ---------------------------------------------------------------- selection
def _correlation(A: np.ndarray, B: np.ndarray, width: np.ndarray) -> np.ndarray:
    """rho(a, b) = exp(-|(a - b) / width|^2 / 2), (len(A), len(B)); inputs of zero width
    (a fixed actuator, or one narrower than 1e-9 of its unit) do not count."""
    w = np.where(width > 1e-9, width, np.inf)
    a, b = A / w, B / w
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2 * a @ b.T
    return np.exp(-0.5 * np.maximum(d2, 0.0))


#: reference points of the integrated variance (the first of the candidates) at most
MAX_REFERENCE = 1024


def greedy_variance_reduction(candidates: np.ndarray, score: np.ndarray, n: int,
                              width: np.ndarray, known: np.ndarray | None = None,
                              reference: np.ndarray | None = None, nugget: float = 1e-6
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pick ``n`` of ``candidates`` (M, d) by greedy integrated variance reduction: a GP with
    prior std ``score`` (M,) and squared-exponential correlation of length ``width`` (d,);
    each pick is the candidate whose measurement most reduces the variance summed over the
    ``reference`` candidates (indices; default the first :data:`MAX_REFERENCE`, a uniform
    subset of a Sobol pool), given the picks before it (exact conditioning, a pivoted
    Cholesky factor) and the ``known`` configurations (approximately: the prior std shrunk
    by the nearest one, s sqrt(1 - rho^2)). Not the largest variance itself, which in a box
    of 6 inputs sits at its corners: the points the targets need are inside it.

    Returns (indices, each pick's prior std, its std when picked, the share of the summed
    reference variance left at that time that the pick removed)."""
    M = len(candidates)
    n = min(int(n), M)
    if n <= 0:
        return (np.zeros(0, dtype=int), np.zeros(0), np.zeros(0), np.zeros(0))
    s = np.asarray(score, dtype=float)
    if known is not None and len(known):
        near = np.zeros(M)
        for a in range(0, len(known), 512):
            near = np.maximum(near, _correlation(candidates, known[a:a + 512], width).max(1))
        s = s * np.sqrt(np.maximum(1.0 - near ** 2, 0.0))
    ref = np.arange(min(M, MAX_REFERENCE)) if reference is None else np.asarray(reference)
    noise = nugget * max(float((s * s).max()), 1e-300)   # the prior's scale
    K = s[ref, None] * s[None, :] * _correlation(candidates[ref], candidates, width)  # (R, M)
    v = s * s
    L = np.zeros((n, M))
    picked = np.zeros(n, dtype=int)
    at_pick, removed = np.zeros(n), np.zeros(n)
    free = np.ones(M, dtype=bool)
    for k in range(n):
        gain = np.einsum("rm,rm->m", K, K) / (v + noise)
        j = int(np.argmax(np.where(free, gain, -np.inf)))
        left = float(v[ref].sum())
        picked[k], at_pick[k] = j, math.sqrt(max(v[j], 0.0))
        removed[k] = gain[j] / left if left > 0 else 0.0
        free[j] = False
        if v[j] <= noise:   # nothing left to learn here (near-copies): the pick conditions
            continue        # nothing, which keeps the factor stable
        col = s * s[j] * _correlation(candidates, candidates[j:j + 1], width)[:, 0]
        col -= L[:k].T @ L[:k, j]
        L[k] = col / math.sqrt(max(v[j], 0.0) + noise)
        K -= np.outer(L[k, ref], L[k])
        v = np.maximum(v - L[k] ** 2, 0.0)
    return picked, np.asarray(score, dtype=float)[picked], at_pick, removed


def _warn_short(got: int, n: int, what: str) -> None:
    if got < n:
        from scp.errors import DataWarning

        warnings.warn(f"{what} gives {got} distinct configurations, fewer than the {n} asked "
                      "for (rounding or a narrow box merged the others)", DataWarning,
                      stacklevel=3)


def position_std(model: Any, P: np.ndarray) -> tuple[np.ndarray, str]:
    """The model's predictive std at P combined over its outputs in the first output's unit
    (the tip's 3-D std for x, y, z in mm): (N,), and that unit. Refused for a model with no
    predictive std."""
    std = np.asarray(model.predict_std(P), dtype=float)
    unit = model.outputs[0].unit
    cols = [j for j, ch in enumerate(model.outputs) if ch.unit == unit]
    out = np.sqrt(np.sum(std[:, cols] ** 2, axis=1))
    if not np.all(np.isfinite(out)):
        raise InputError(f"model: a {model.kind} model gives no predictive std here, so it "
                         "cannot say where it is least sure", argument="model")
    return out, unit


def _width(lo: np.ndarray, hi: np.ndarray, spread: float) -> np.ndarray:
    return _check_fraction(spread, "spread") * (hi - lo)


def _known(known: Any, d: int) -> np.ndarray | None:
    if known is None:
        return None
    K = np.asarray(known, dtype=float).reshape(-1, d)
    return K[np.all(np.isfinite(K), axis=1)]


def solution_candidates(model: Any, T: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                        per_target: int, seed: int, width: np.ndarray,
                        round_kpa: float | None) -> dict[str, Any]:
    """Candidates about the pressures the model's solver (``scp.solve``, what ``scp solve``
    runs) gives for targets ``T`` (K, m): per target its solution and ``per_target - 1``
    copies jittered by the pressures that move the tip by twice the predicted std (the
    pseudo-inverse of the Jacobian, clipped to ``width``), plus a small isotropic jitter (a
    tenth of ``width``); snapped to the box and made distinct.

    Returns {"configs" (M, n), "owner" (M,) the target of each, "solution" (M,) whether it is
    the target's solution itself, "std_at_solution" (K,), "unit", "solved" (the
    SolveResult)}."""
    from scp.solve import solve

    bounds = [{ch.name: float(v) for ch, v in zip(model.inputs, b, strict=True)}
              for b in (lo, hi)]
    sol = solve(model, T, p_min=bounds[0], p_max=bounds[1])
    P0 = sol.pressures
    std0, unit = position_std(model, P0)
    cands, owner = [P0], [np.arange(len(T))]
    if per_target > 1:
        sig = np.asarray(model.predict_std(P0), dtype=float)
        J = np.asarray(model.jacobian(P0), dtype=float)           # (K, m, n)
        rng = np.random.default_rng(seed)
        k = per_target - 1
        for i in range(len(T)):
            Jp = np.linalg.pinv(J[i])                              # (n, m)
            z = rng.standard_normal((k, sig.shape[1]))
            jit = (z * (2 * np.nan_to_num(sig[i]))) @ Jp.T
            jit = np.clip(jit, -width, width)  # a poor model's std would jitter to the bounds
            jit += rng.standard_normal((k, lo.size)) * (0.1 * width)
            cands.append(P0[i] + jit)
            owner.append(np.full(k, i))
    C = snap(np.vstack(cands), lo, hi, round_kpa)
    C, keep = _distinct(C)
    return {"configs": C, "owner": np.concatenate(owner)[keep], "solution": keep < len(T),
            "std_at_solution": std0, "unit": unit, "solved": sol}


#: where ``most_uncertain`` draws its candidates: ``workspace`` (where the solver goes for
#: targets across the model's workspace) or ``box`` (a Sobol pool over the input box)
POOLS = ("workspace", "box")
#: candidates per workspace target in a ``workspace`` pool (its solution and jittered copies)
WORKSPACE_PER_TARGET = 4
#: the pool of ``scp plan --from --n`` when nothing says otherwise
DEFAULT_POOL_FROM = "workspace"


def workspace_pool(model: Any, lo: np.ndarray, hi: np.ndarray, size: int, seed: int,
                   width: np.ndarray, round_kpa: float | None,
                   per_target: int = WORKSPACE_PER_TARGET) -> dict[str, Any]:
    """About ``size`` candidates where the solver goes for targets the arm can reach: the
    model's own prediction at ``size // per_target`` scrambled-Sobol inputs over the box (its
    workspace, as ``scp validate --random`` draws targets), each solved and jittered
    (:func:`solution_candidates`). What the user asks of the model are tip targets, and
    their solutions lie on a thin subset of the box (antagonists vented, bounds active):
    the uncertainty there is the one that costs accuracy."""
    k = max(1, size // per_target)
    U = unit_points(k, lo.size, seed + 1)   # not the box pool's own points
    T = np.asarray(model.predict(lo + U * (hi - lo)), dtype=float)
    return solution_candidates(model, T, lo, hi, per_target, seed, width, round_kpa)


def most_uncertain(model: Any, lo: Any, hi: Any, n: int, seed: int = 0, *,
                   known: Any = None, pool: int = DEFAULT_POOL,
                   pool_from: str = DEFAULT_POOL_FROM, box_share: float = 0.0,
                   spread: float = DEFAULT_SPREAD, round_kpa: float | None = 1.0,
                   per_target: int = WORKSPACE_PER_TARGET) -> Design:
    """The next ``n`` configurations where ``model`` is least sure, spread by greedy
    variance reduction over a pool of about ``pool`` candidates (module docstring).
    ``pool_from``: ``workspace``, where the solver goes for targets across the model's
    workspace (:func:`workspace_pool`), the variance summed over those solutions; or
    ``box``, a scrambled-Sobol pool over the box, the variance summed over the box. With
    ``workspace``, a ``box_share`` (0 to 1) of the ``n`` is then chosen from a box pool as
    well, given the workspace picks; ``per_target``: candidates per workspace target.
    ``known``: configurations already measured (K, inputs)."""
    lo, hi = check_box(lo, hi)
    n = check_count(n, "n")
    pool = check_count(pool, "pool")
    if pool_from not in POOLS:
        raise InputError(f"pool_from: {pool_from!r}; expected one of {', '.join(POOLS)}",
                         argument="pool_from")
    if not (isinstance(box_share, (int, float)) and 0 <= box_share <= 1):
        raise InputError(f"box_share: must be a number in [0, 1], got {box_share!r}",
                         argument="box_share")
    if pool < n:
        raise InputError(f"pool: {pool} candidates for {n} configurations; need at least as "
                         "many candidates", argument="pool")
    width = _width(lo, hi, spread)
    base = _known(known, lo.size)
    n_box = n if pool_from == "box" else int(round(box_share * n))
    configs, reasons, scores, picked_std = [], [], [], []
    unit = ""
    if n > n_box:   # where the solver goes: the variance over the workspace's solutions
        W = workspace_pool(model, lo, hi, pool, seed, width, round_kpa,
                           check_count(per_target, "per_target"))
        score, unit = position_std(model, W["configs"])
        ref = np.flatnonzero(W["solution"])[:MAX_REFERENCE]
        idx, s, s_pick, removed = greedy_variance_reduction(W["configs"], score, n - n_box,
                                                            width, base, ref)
        for j, a, b, r in zip(idx, s, s_pick, removed, strict=True):
            at = "" if W["solution"][j] else "jittered about "
            reasons.append(f"workspace: {at}where the solver goes for workspace target "
                           f"w{W['owner'][j] + 1} (the model's tip at a Sobol input); "
                           + _uncertain_reason(a, b, r, unit, len(reasons),
                                               "where the solver goes"))
        configs.append(W["configs"][idx])
        scores.append(score)
        picked_std.append(s)
        base = W["configs"][idx] if base is None else np.vstack([base, W["configs"][idx]])
    if n_box:       # the box: the variance over a uniform subset of a Sobol pool
        C, _ = _distinct(snap(lo + unit_points(pool, lo.size, seed) * (hi - lo), lo, hi,
                              round_kpa))
        score, unit = position_std(model, C)
        idx, s, s_pick, removed = greedy_variance_reduction(C, score, n_box, width, base)
        reasons += ["uncertain: " + _uncertain_reason(a, b, r, unit, len(reasons) + k,
                                                      "the box")
                    for k, (a, b, r) in enumerate(zip(s, s_pick, removed, strict=True))]
        configs.append(C[idx])
        scores.append(score)
        picked_std.append(s)
    P = np.vstack(configs)
    _warn_short(len(P), n, f"the pool of {pool} candidates")
    score, s = np.concatenate(scores), np.concatenate(picked_std)
    info: dict[str, Any] = {
        "pool": int(len(score)), "pool_from": pool_from, "spread": spread, "seed": seed,
        "predicted_std": {"unit": unit, "pool_median": float(np.median(score)),
                          "pool_max": float(score.max()), "picked_median": float(np.median(s))}}
    if pool_from == "workspace":
        info.update(box_share=float(box_share), picked_from_workspace=int(len(P) - n_box))
    method = ("uncertainty (greedy variance reduction)" if pool_from == "box" else
              "uncertainty where the solver goes for workspace targets (greedy variance "
              "reduction)")
    return Design(P, reasons, method, info)


def _uncertain_reason(a: float, b: float, r: float, unit: str, k: int, over: str) -> str:
    return (f"predicted std {a:.3g} {unit}, {b:.3g} {unit} given the data and the {k} picked "
            f"before it; removes {100 * r:.2g} % of the variance left over {over}")


def task_aware(model: Any, targets: Any, lo: Any, hi: Any, n: int | None = None,
               seed: int = 0, *, names: list[str] | None = None, known: Any = None,
               per_target: int = PER_TARGET, spread: float = DEFAULT_SPREAD,
               round_kpa: float | None = 1.0) -> Design:
    """Configurations around the pressures the model's solver needs for ``targets`` (T, m):
    per target its solution and ``per_target - 1`` jittered copies
    (:func:`solution_candidates`). Of these ``n`` (default one per target) are chosen by
    greedy variance reduction, the solutions first (so every target is served before any
    gets a second point, the most uncertain first), then the jittered copies."""
    lo, hi = check_box(lo, hi)
    T = np.atleast_2d(np.asarray(targets, dtype=float))
    n = check_count(len(T) if n is None else n, "n")
    per_target = check_count(per_target, "per_target")
    names = list(names) if names is not None else [f"t{i + 1}" for i in range(len(T))]
    width = _width(lo, hi, spread)
    got = solution_candidates(model, T, lo, hi, per_target, seed, width, round_kpa)
    C, owner_all, solution = got["configs"], got["owner"], got["solution"]
    std0, unit, sol = got["std_at_solution"], got["unit"], got["solved"]
    P0 = sol.pressures
    # every candidate of a target weighs what the target needs: the std at its solution
    # (a jittered copy is not worth more for being further from it). The solutions first
    # (every target served before any gets a second point), then the jittered copies.
    score = std0[owner_all]
    first = np.flatnonzero(solution)
    base = _known(known, lo.size)
    # the variance that matters is at the solutions: they are the reference of both stages
    i1, s1, b1, _ = greedy_variance_reduction(C[first], score[first], min(n, len(first)),
                                              0.5 * width, base)
    i1 = first[i1]
    rest = np.setdiff1d(np.arange(len(C)), i1)
    seen = C[i1] if base is None else np.vstack([base, C[i1]])
    i2, s2, b2, _ = greedy_variance_reduction(C[rest], score[rest], n - len(i1), 0.5 * width,
                                              seen, reference=np.flatnonzero(solution[rest]))
    idx = np.concatenate([i1, rest[i2]])
    _warn_short(len(idx), n, f"{per_target} candidates per target")
    s, s_pick = np.concatenate([s1, s2]), np.concatenate([b1, b2])
    reasons = []
    for j, a, b in zip(idx, s, s_pick, strict=True):
        i = int(owner_all[j])
        at = "its solution" if np.allclose(C[j], snap(P0[i:i + 1], lo, hi, round_kpa)[0]) \
            else "jittered about its solution"
        reach = ("" if sol.reachable[i]
                 else f"; unreachable by the model, closest point {sol.residual[i]:.3g} {unit}")
        reasons.append(f"target {names[i]}: {at} (predicted std at the solution "
                       f"{a:.3g} {unit}, {b:.3g} {unit} given the {len(reasons)} picked "
                       f"before){reach}")
    info = {"targets": int(len(T)), "per_target": per_target, "spread": spread,
            "seed": seed, "unreachable": int((~np.asarray(sol.reachable)).sum()),
            "predicted_std": {"unit": unit, "at_solutions_median": float(np.median(std0))}}
    return Design(C[idx], reasons, "task-aware (targets' solutions, greedy variance "
                  "reduction)", info)


# ---------------------------------------------------------------- order and the plan file
def in_pass_order(design: Design) -> tuple[Design, int]:
    """The design in the order ``scp sweep`` runs it: its monotonic passes (no pressure
    decreases within one; the fewest passes, so the fewest vents; order_passes), one after
    the other. Returns (the reordered design, the number of passes)."""
    from scp.acquire.plan import order_passes

    passes = order_passes(design.configs)
    return design.take([k for p in passes for k in p]), len(passes)


def plan_document(design: Design, input_names: list[str], *, name: str, repeats: int = 3,
                  seed: int = 0, description: str = "",
                  template: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``scp.plan/1`` body of a design (scp/acquire/plan.py): one ``list`` design whose
    ``reasons`` say why each configuration is there; ``template``'s ``settle``,
    ``outliers``, ``order``, ``transients`` and ``estimate`` sections are carried over."""
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise InputError(f"repeats: must be a positive integer, got {repeats!r}",
                         argument="repeats")
    doc: dict[str, Any] = {"name": name}
    if description:
        doc["description"] = description
    doc["seed"] = int(seed)
    doc["design"] = {"kind": "list", "inputs": list(input_names),
                     "configs": [[_num(v) for v in row] for row in design.configs],
                     "reasons": list(design.reasons)}
    doc["repeats"] = repeats
    for key in ("settle", "outliers", "order", "transients", "estimate"):
        if template and template.get(key) is not None:
            doc[key] = template[key]
    return doc


def _num(v: float) -> float | int:
    """A pressure as the plan file shows it: an integer when it is one."""
    f = float(v)
    return int(f) if f.is_integer() and abs(f) < 2 ** 53 else round(f, 6)
