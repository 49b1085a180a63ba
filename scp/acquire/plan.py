"""The sweep plan (``scp.plan/1``) and its ordering into monotonic passes.

A plan is user-written YAML (configs/sweeps/*.yaml)::

    schema: scp.plan/1
    name: demo
    seed: 0                      # LHS designs and the pass order per repeat (--seed overrides)
    design:                      # one design, or a list of designs (their union, deduplicated)
      - kind: factorial          # full factorial grid
        levels: [0, 250, 500]    # the same levels for every actuator, or
        # levels: {p1: [0, 500], p2: [0, 250, 500], ...}   per actuator (unnamed ones stay
        #                                                  at their minimum), or
        # groups:                                          per segment
        #   - {actuators: [p1, p2, p3], levels: [0, 250, 500]}
        #   - {actuators: [p4, p5, p6], levels: [0, 200, 400]}
        fraction: false          # true: the regular 1/L fraction of an L-level grid (below)
      - kind: list               # explicit pressure vectors, one value per actuator
        configs: [[0, 0, 0, 100, 100, 100]]
        inputs: [p1, p2, p3, p4, p5, p6]   # optional: the actuators in order (checked)
        reasons: ["why it is there"]       # optional: one line per configuration (scp plan
                                           # writes them; the sweep only checks them)
      - kind: lhs                # Latin hypercube within the limits (scipy.stats.qmc, seeded)
        n: 300
        seed: 1                  # optional: defaults to the plan seed
        min_kpa: 0               # optional: a number or one per actuator; default rig limits
        max_kpa: 500
        round_kpa: 1             # optional: round each pressure to a multiple of this
    repeats: 20                  # trials per configuration (paper section 2.2)
    settle:                      # equilibrium detector (paper section 2.2; scp.acquire.settle)
      speed_mm_s: 0.1            # translational speed threshold
      rate_deg_s: 0.05           # rotational speed threshold
      hold_s: 0.2                # held continuously this long
      window_s: 0.5              # then averaged over this window
      timeout_s: 15.0            # a trial not settled by then is recorded as unsettled
      derivative_window_s: auto  # regression window of the speed estimate (s), or auto:
                                 # from the calibration's noise (settle.auto_derivative_window)
      jump_mm: 2.0               # tracker jumps larger than this are removed from the speed
      sensors: all               # all | tip: which sensors must be still
      chunk_s: 0.5               # tracker read size after the first read; samples read past
                                 # the settle point become the averaging window, so chunks up
                                 # to window_s cost no rig time (the simulator costs per read)
      vent_timeout_s: 10.0       # after a vent, wait at most this long for the rig to be still
    outliers:                    # trial rejection (scp.acquire.outliers)
      k_mad: 4.0                 # reject beyond k robust standard deviations (1.4826 MAD)
      min_mm: 0.5                # ... but never closer than this to the median (mm)
      min_deg: 0.5               # ... or this (deg)
    order:
      method: auto               # auto | optimal | greedy   (see order_passes)
      shuffle: true              # a fresh random order of the passes in every repeat
    transients:
      repeats: null              # record transients in the first N repeats (null: all)
    estimate:                    # for --dry-run before any measured figure exists
      settle_s: 4.5              # typical time from a step to the end of the hold
      vent_s: 5.0                # typical time for a vent

Ordering (:func:`order_passes`). Within a pass no pressure ever decreases (paper section 2.2:
"depressurization sequences were intentionally omitted"): a pass is a chain in the
componentwise partial order. Between passes the rig is vented. The fewest passes that cover
every configuration is the width of the poset (Dilworth's theorem); it is computed exactly
as N minus a maximum matching in the bipartite comparability graph (Fulkerson's
construction, Hopcroft-Karp via scipy). Among the minimum covers it prefers small steps:
the matching is first attempted on the comparability edges with the smallest step
(L-infinity, kPa) and widened until it reaches the optimum size, so a full factorial is
covered by chains of single-level steps (a symmetric chain decomposition). Very large
plans fall back to a greedy heuristic (:func:`greedy_chains`).

Repeats. Every repeat runs the whole pass set again, each pass starting from a vent, so
the trials of a configuration are independent approaches from zero, never a configuration
held and re-read. With ``order.shuffle`` the passes of each repeat run in a fresh seeded
random order, so slow drift is not confounded with configuration.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scp.artefacts import as_float, read_yaml, sha256_file
from scp.artefacts import field as field_
from scp.errors import InputError

#: above this many configurations the exact (matching) cover is replaced by the greedy one
EXACT_LIMIT = 8192

#: The largest sweep a plan may ask for; beyond these it cannot run and is refused when the
#: plan is read, before anything is built (a plan with ``repeats: 100000000`` made the
#: schedule of ``--dry-run`` grow to 5.6 GB). 10^6 trials are about 17 rig days at 1.5 s a
#: trial; ordering 5 x 10^4 scattered configurations into passes takes minutes (greedy cover,
#: about O(N x passes)); a tracker read (``settle.window_s``/``chunk_s``) is at most an hour.
MAX_CONFIGURATIONS = 50_000
MAX_TRIALS = 1_000_000
MAX_READ_S = 3600.0


@dataclass(frozen=True)
class SettleSpec:
    speed_mm_s: float = 0.1
    rate_deg_s: float = 0.05
    hold_s: float = 0.2
    window_s: float = 0.5
    timeout_s: float = 15.0
    derivative_window_s: float | None = None   # None: auto from the calibration noise
    jump_mm: float = 2.0
    sensors: str = "all"
    chunk_s: float = 0.5
    vent_timeout_s: float = 10.0


@dataclass(frozen=True)
class OutlierSpec:
    k_mad: float = 4.0
    min_mm: float = 0.5
    min_deg: float = 0.5


@dataclass
class Plan:
    """A parsed plan. Call :meth:`configurations` with the rig's actuators and limits."""

    path: Path
    name: str
    designs: list[dict[str, Any]]
    repeats: int = 20
    seed: int = 0
    settle: SettleSpec = field(default_factory=SettleSpec)
    outliers: OutlierSpec = field(default_factory=OutlierSpec)
    order_method: str = "auto"
    shuffle: bool = True
    transient_repeats: int | None = None
    est_settle_s: float = 4.5
    est_vent_s: float = 5.0
    sha256: str = ""

    # ------------------------------------------------------------ configurations
    def configurations(self, actuators: list[str], p_min: np.ndarray, p_max: np.ndarray,
                       seed: int | None = None) -> np.ndarray:
        """The plan's distinct pressure vectors, (n_configs, n_actuators), in plan order.

        Raises InputError when a configuration is outside ``[p_min, p_max]`` (the rig's
        limits), naming the plan file, the design and the actuator.
        """
        p_min = np.asarray(p_min, dtype=float)
        p_max = np.asarray(p_max, dtype=float)
        seed = self.seed if seed is None else seed
        blocks = []
        for i, d in enumerate(self.designs):
            where = f"design[{i}]"
            block = _design_configs(d, actuators, p_min, p_max, seed + i, self.path, where)
            _check_limits(block, actuators, p_min, p_max, self.path, where)
            blocks.append(block)
        allc = np.concatenate(blocks, axis=0)
        _, first = np.unique(allc, axis=0, return_index=True)
        out = allc[np.sort(first)]
        if len(out) > MAX_CONFIGURATIONS:
            raise InputError(f"{self.path}: field 'design' gives {len(out)} configurations: "
                             f"at most {MAX_CONFIGURATIONS} can run")
        if len(out) * self.repeats > MAX_TRIALS:
            raise InputError(f"{self.path}: field 'repeats' is {self.repeats}: {self.repeats} x "
                             f"{len(out)} configurations = {self.repeats * len(out)} trials, "
                             f"at most {MAX_TRIALS} can run")
        return out


def _design_configs(d: dict[str, Any], actuators: list[str], p_min: np.ndarray,
                    p_max: np.ndarray, seed: int, path: Path, where: str) -> np.ndarray:
    n = len(actuators)
    kind = d.get("kind")
    if kind == "factorial":
        levels = _factorial_levels(d, actuators, p_min, path, where)
        frac = d.get("fraction", False)
        if not isinstance(frac, bool):
            raise InputError(f"{path}: field '{where}.fraction' must be true or false")
        full = math.prod(len(lv) for lv in levels)   # a Python int: no overflow
        count = full // max(len(lv) for lv in levels) if frac else full
        if count > MAX_CONFIGURATIONS or full > 20 * MAX_CONFIGURATIONS:
            raise InputError(f"{path}: field '{where}.levels' gives {count} configurations "
                             f"({' x '.join(str(len(lv)) for lv in levels)}"
                             f"{' / fraction' if frac else ''}): at most "
                             f"{MAX_CONFIGURATIONS} can run")
        grids = np.meshgrid(*levels, indexing="ij")
        out = np.stack([g.ravel() for g in grids], axis=1)
        if frac:
            # regular L^(n-1) fraction, defining relation: level indices sum to 0 mod L
            # (for 3^(6-1) resolution VI: main effects and two-factor interactions clear)
            sizes = {len(lv) for lv in levels if len(lv) > 1}
            if len(sizes) != 1:
                raise InputError(f"{path}: field '{where}.fraction' needs the same number of "
                                 "levels (at least 2) for every varied actuator")
            big = sizes.pop()
            idx = np.stack([g.ravel() for g in np.meshgrid(
                *[np.arange(len(lv)) for lv in levels], indexing="ij")], axis=1)
            out = out[idx.sum(axis=1) % big == 0]
        return out
    if kind == "list":
        rows = d.get("configs")
        if not isinstance(rows, list) or not rows:
            raise InputError(f"{path}: field '{where}.configs' must be a non-empty list")
        _check_list_extras(d, len(rows), actuators, path, where)
        out = np.empty((len(rows), n))
        for r, row in enumerate(rows):
            if not isinstance(row, list) or len(row) != n:
                raise InputError(f"{path}: field '{where}.configs[{r}]' must have {n} values "
                                 f"({', '.join(actuators)})")
            for c, v in enumerate(row):
                out[r, c] = as_float(v, path, f"{where}.configs[{r}][{c}]")
        return out
    if kind == "lhs":
        from scipy.stats import qmc

        count = d.get("n")
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise InputError(f"{path}: field '{where}.n' must be a positive integer, got {count!r}")
        if count > MAX_CONFIGURATIONS:
            raise InputError(f"{path}: field '{where}.n' is {count}: at most "
                             f"{MAX_CONFIGURATIONS} configurations can run")
        lo = _vector(d.get("min_kpa", p_min), n, path, f"{where}.min_kpa")
        hi = _vector(d.get("max_kpa", p_max), n, path, f"{where}.max_kpa")
        if np.any(hi < lo):
            raise InputError(f"{path}: field '{where}.max_kpa' is below 'min_kpa'")
        s = d.get("seed", seed)
        if isinstance(s, bool) or not isinstance(s, int):
            raise InputError(f"{path}: field '{where}.seed' must be an integer, got {s!r}")
        sample = qmc.LatinHypercube(d=n, seed=np.random.default_rng(s)).random(count)
        out = lo + sample * (hi - lo)
        step = d.get("round_kpa")
        if step is not None:
            step = as_float(step, path, f"{where}.round_kpa")
            if step <= 0:
                raise InputError(f"{path}: field '{where}.round_kpa' must be positive")
            out = np.clip(np.round(out / step) * step, lo, hi)
        return out
    raise InputError(f"{path}: field '{where}.kind' is {kind!r}; expected factorial, list or lhs")


def _check_list_extras(d: dict[str, Any], n_rows: int, actuators: list[str], path: Path,
                       where: str) -> None:
    """A list design's optional ``inputs`` (the actuators its columns are, in the rig's
    order) and ``reasons`` (one line of text per configuration, as ``scp plan`` writes)."""
    names = d.get("inputs")
    if names is not None and names != list(actuators):
        raise InputError(f"{path}: field '{where}.inputs' is {names!r}; the rig's actuators "
                         f"are {list(actuators)} (in this order)")
    reasons = d.get("reasons")
    if reasons is None:
        return
    if not isinstance(reasons, list) or len(reasons) != n_rows:
        raise InputError(f"{path}: field '{where}.reasons' must be a list of {n_rows} lines, "
                         f"one per configuration")
    for r, text in enumerate(reasons):
        if not isinstance(text, str):
            raise InputError(f"{path}: field '{where}.reasons[{r}]' must be text")


def _factorial_levels(d: dict[str, Any], actuators: list[str], p_min: np.ndarray, path: Path,
                      where: str) -> list[np.ndarray]:
    n = len(actuators)
    if "groups" in d:
        groups = d["groups"]
        if not isinstance(groups, list) or not groups:
            raise InputError(f"{path}: field '{where}.groups' must be a non-empty list")
        levels: list[np.ndarray | None] = [None] * n
        for g, grp in enumerate(groups):
            gw = f"{where}.groups[{g}]"
            if not isinstance(grp, dict):
                raise InputError(f"{path}: field '{gw}' must be a mapping with actuators, levels")
            names = grp.get("actuators")
            if not isinstance(names, list) or not names:
                raise InputError(f"{path}: field '{gw}.actuators' must be a list of names")
            lv = _levels(grp.get("levels"), path, f"{gw}.levels")
            for a in names:
                if a not in actuators:
                    raise InputError(f"{path}: field '{gw}.actuators' names {a!r}, not an "
                                     f"actuator of the rig ({', '.join(actuators)})")
                levels[actuators.index(a)] = lv
        return [lv if lv is not None else np.array([p_min[i]]) for i, lv in enumerate(levels)]
    raw = d.get("levels")
    if isinstance(raw, dict):
        for a in raw:
            if a not in actuators:
                raise InputError(f"{path}: field '{where}.levels' names {a!r}, not an actuator "
                                 f"of the rig ({', '.join(actuators)})")
        return [_levels(raw[a], path, f"{where}.levels.{a}") if a in raw
                else np.array([p_min[i]]) for i, a in enumerate(actuators)]
    lv = _levels(raw, path, f"{where}.levels")
    return [lv] * n


def _levels(raw: Any, path: Path, name: str) -> np.ndarray:
    if not isinstance(raw, list) or not raw:
        raise InputError(f"{path}: field '{name}' must be a non-empty list of pressures (kPa)")
    vals = np.array([as_float(v, path, f"{name}[{i}]") for i, v in enumerate(raw)])
    return np.unique(vals)


def _vector(raw: Any, n: int, path: Path, name: str) -> np.ndarray:
    if isinstance(raw, np.ndarray):
        return raw.astype(float)
    if isinstance(raw, list):
        if len(raw) != n:
            raise InputError(f"{path}: field '{name}' has {len(raw)} values, need {n}")
        return np.array([as_float(v, path, f"{name}[{i}]") for i, v in enumerate(raw)])
    return np.full(n, as_float(raw, path, name))


def _check_limits(block: np.ndarray, actuators: list[str], p_min: np.ndarray,
                  p_max: np.ndarray, path: Path, where: str) -> None:
    bad = ~np.isfinite(block)
    low = block < p_min
    high = block > p_max
    for mask, what in ((bad, "not finite"), (high, "above"), (low, "below")):
        if mask.any():
            r, c = (int(v) for v in np.argwhere(mask)[0])
            if what == "not finite":
                raise InputError(f"{path}: {where} configuration {r}: {actuators[c]} is not finite")
            lim = p_max[c] if what == "above" else p_min[c]
            raise InputError(f"{path}: {where} configuration {r}: {actuators[c]} = "
                             f"{block[r, c]:g} kPa is {what} the rig's limit {lim:g} kPa")


# ---------------------------------------------------------------- loading
_TOP = {"schema", "name", "description", "seed", "design", "repeats", "settle", "outliers",
        "order", "transients", "estimate"}


def _section(doc: dict[str, Any], key: str, path: Path) -> dict[str, Any]:
    sec = doc.get(key) or {}
    if not isinstance(sec, dict):
        raise InputError(f"{path}: field '{key}' must be a mapping")
    return sec


def _positive(sec: dict[str, Any], key: str, default: float, path: Path, prefix: str,
              allow_zero: bool = False, maximum: float = math.inf) -> float:
    if key not in sec or sec[key] is None:
        return default
    v = as_float(sec[key], path, f"{prefix}.{key}")
    if v < 0 or (v == 0 and not allow_zero):
        raise InputError(f"{path}: field '{prefix}.{key}' must be positive, got {sec[key]!r}")
    if v > maximum:
        raise InputError(f"{path}: field '{prefix}.{key}' is {sec[key]!r}: at most "
                         f"{maximum:g} s (one tracker read)")
    return v


def load_plan(path: str | os.PathLike) -> Plan:
    """Read and check a ``scp.plan/1`` YAML file (no rig needed; see Plan.configurations)."""
    path = Path(path)
    doc = read_yaml(path, "plan")
    unknown = sorted(set(doc) - _TOP - {"scp_version", "created", "made_from"})
    if unknown:
        raise InputError(f"{path}: unknown field '{unknown[0]}'")
    name = doc.get("name", path.stem)
    if not isinstance(name, str):
        raise InputError(f"{path}: field 'name' must be a string")
    design = field_(doc, "design", path)
    if isinstance(design, dict):
        design = [design]
    if not isinstance(design, list) or not design or not all(isinstance(d, dict) for d in design):
        raise InputError(f"{path}: field 'design' must be a design mapping or a list of them")
    repeats = doc.get("repeats", 20)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise InputError(f"{path}: field 'repeats' must be a positive integer, got {repeats!r}")
    if repeats > MAX_TRIALS:
        raise InputError(f"{path}: field 'repeats' is {repeats}: at most {MAX_TRIALS} trials "
                         "(configurations x repeats) can run")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"{path}: field 'seed' must be a non-negative integer, got {seed!r}")

    s = _section(doc, "settle", path)
    unknown = sorted(set(s) - set(SettleSpec.__dataclass_fields__))
    if unknown:
        raise InputError(f"{path}: unknown field 'settle.{unknown[0]}'")
    d = SettleSpec()
    sensors = s.get("sensors", d.sensors)
    if sensors not in ("all", "tip"):
        raise InputError(f"{path}: field 'settle.sensors' must be 'all' or 'tip', got {sensors!r}")
    settle = SettleSpec(
        speed_mm_s=_positive(s, "speed_mm_s", d.speed_mm_s, path, "settle"),
        rate_deg_s=_positive(s, "rate_deg_s", d.rate_deg_s, path, "settle"),
        hold_s=_positive(s, "hold_s", d.hold_s, path, "settle", allow_zero=True),
        window_s=_positive(s, "window_s", d.window_s, path, "settle", maximum=MAX_READ_S),
        timeout_s=_positive(s, "timeout_s", d.timeout_s, path, "settle"),
        derivative_window_s=(None if s.get("derivative_window_s", "auto") in ("auto", None)
                             else _positive(s, "derivative_window_s", 1.0, path, "settle",
                                            maximum=MAX_READ_S)),
        jump_mm=_positive(s, "jump_mm", d.jump_mm, path, "settle", allow_zero=True),
        sensors=sensors,
        chunk_s=_positive(s, "chunk_s", d.chunk_s, path, "settle", maximum=MAX_READ_S),
        vent_timeout_s=_positive(s, "vent_timeout_s", d.vent_timeout_s, path, "settle",
                                 allow_zero=True),
    )
    o = _section(doc, "outliers", path)
    unknown = sorted(set(o) - set(OutlierSpec.__dataclass_fields__))
    if unknown:
        raise InputError(f"{path}: unknown field 'outliers.{unknown[0]}'")
    od = OutlierSpec()
    outliers = OutlierSpec(k_mad=_positive(o, "k_mad", od.k_mad, path, "outliers"),
                           min_mm=_positive(o, "min_mm", od.min_mm, path, "outliers", True),
                           min_deg=_positive(o, "min_deg", od.min_deg, path, "outliers", True))
    order = _section(doc, "order", path)
    method = order.get("method", "auto")
    if method not in ("auto", "optimal", "greedy"):
        raise InputError(f"{path}: field 'order.method' must be auto, optimal or greedy, "
                         f"got {method!r}")
    shuffle = order.get("shuffle", True)
    if not isinstance(shuffle, bool):
        raise InputError(f"{path}: field 'order.shuffle' must be true or false")
    tr = _section(doc, "transients", path)
    trep = tr.get("repeats")
    if trep is not None and (isinstance(trep, bool) or not isinstance(trep, int) or trep < 0):
        raise InputError(f"{path}: field 'transients.repeats' must be a non-negative integer "
                         "or null")
    est = _section(doc, "estimate", path)
    return Plan(path=path, name=name, designs=design, repeats=repeats, seed=seed, settle=settle,
                outliers=outliers, order_method=method, shuffle=shuffle, transient_repeats=trep,
                est_settle_s=_positive(est, "settle_s", 4.5, path, "estimate", True),
                est_vent_s=_positive(est, "vent_s", 5.0, path, "estimate", True),
                sha256=sha256_file(path))


# ---------------------------------------------------------------- ordering into passes
def comparability_edges(configs: np.ndarray, block: int = 256) -> tuple[np.ndarray, np.ndarray,
                                                                         np.ndarray]:
    """All pairs (i, j), i != j, with configs[i] <= configs[j] componentwise.

    Returns (i, j, step) where step is the L-infinity size of the step i -> j (kPa).
    Computed in row blocks so 4096 configurations need only a few MB at a time.
    """
    c = np.asarray(configs, dtype=float)
    n = len(c)
    ii, jj, ss = [], [], []
    for a in range(0, n, block):
        sub = c[a:a + block]
        diff = c[None, :, :] - sub[:, None, :]          # (b, n, d): step from row to column
        le = np.all(diff >= 0, axis=2)
        le[np.arange(len(sub)), np.arange(a, a + len(sub))] = False
        r, k = np.nonzero(le)
        ii.append(r + a)
        jj.append(k)
        ss.append(diff[r, k].max(axis=1) if len(r) else np.zeros(0))
    if not ii:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    return np.concatenate(ii), np.concatenate(jj), np.concatenate(ss)


def _matching(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """succ[i] = j for a maximum matching of the bipartite graph (left i -> right j)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_bipartite_matching

    if len(i) == 0:
        return np.full(n, -1)
    g = csr_matrix((np.ones(len(i), dtype=np.int8), (i, j)), shape=(n, n))
    return np.asarray(maximum_bipartite_matching(g, perm_type="column"))


def _chains_from_successors(configs: np.ndarray, succ: np.ndarray) -> list[list[int]]:
    n = len(configs)
    has_pred = np.zeros(n, bool)
    has_pred[succ[succ >= 0]] = True
    chains = []
    for start in np.flatnonzero(~has_pred):
        chain = [int(start)]
        while succ[chain[-1]] >= 0:
            chain.append(int(succ[chain[-1]]))
        chains.append(chain)
    return chains


def optimal_chains(configs: np.ndarray) -> list[list[int]]:
    """A minimum chain cover (Dilworth/Fulkerson), preferring the smallest steps.

    A maximum matching M in the bipartite graph with an edge i -> j whenever
    configs[i] <= configs[j] gives a cover by N - |M| chains, and no cover has fewer.
    The matching is first tried on the shortest steps only, widening the allowed step
    until it reaches the optimum size, so the chains step through near neighbours.
    """
    configs = np.asarray(configs, dtype=float)
    n = len(configs)
    if n == 0:
        return []
    i, j, step = comparability_edges(configs)
    best = _matching(n, i, j)
    size = int((best >= 0).sum())
    if len(step) and size:
        levels = np.unique(np.quantile(step, [0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.75]))
        for tau in levels:
            keep = step <= tau
            succ = _matching(n, i[keep], j[keep])
            if int((succ >= 0).sum()) == size:
                best = succ
                break
    return _chains_from_successors(configs, best)


def greedy_chains(configs: np.ndarray) -> list[list[int]]:
    """A fast chain cover: visit configurations by increasing total pressure and append
    each to the chain whose last element is below it with the smallest step (L-infinity);
    open a new chain when none fits. Near-optimal in practice,
    O(N x chains) vectorised."""
    configs = np.asarray(configs, dtype=float)
    order = np.lexsort(configs.T[::-1])
    order = order[np.argsort(configs[order].sum(axis=1), kind="stable")]
    tails = np.empty((0, configs.shape[1]))
    chains: list[list[int]] = []
    for idx in order:
        p = configs[idx]
        if len(tails):
            diff = p[None, :] - tails
            ok = np.all(diff >= 0, axis=1)
            if ok.any():
                cand = np.flatnonzero(ok)
                score = diff[cand].max(axis=1)
                k = int(cand[np.argmin(score)])
                chains[k].append(int(idx))
                tails[k] = p
                continue
        chains.append([int(idx)])
        tails = np.vstack([tails, p])
    return chains


def order_passes(configs: np.ndarray, method: str = "auto") -> list[list[int]]:
    """Cover the configurations by monotonic passes (chains); each pass is a list of
    configuration indices in the order to apply them (no pressure ever decreases).

    method: "optimal" (minimum number of passes), "greedy", or "auto" (optimal up to
    EXACT_LIMIT configurations, greedy beyond). Passes are returned longest first, ties
    by their first configuration, so the result is deterministic.
    """
    configs = np.asarray(configs, dtype=float)
    if method == "auto":
        method = "optimal" if len(configs) <= EXACT_LIMIT else "greedy"
    chains = optimal_chains(configs) if method == "optimal" else greedy_chains(configs)
    out = []
    for ch in chains:
        ch = sorted(ch, key=lambda k: (configs[k].sum(), tuple(configs[k])))
        out.append(ch)
    out.sort(key=lambda ch: (-len(ch), ch[0]))
    return out


def is_monotone_pass(configs: np.ndarray, chain: list[int]) -> bool:
    """True when no pressure decreases along the pass (starting from a vent, i.e. zero)."""
    if not chain:
        return True
    seq = np.asarray(configs, dtype=float)[chain]
    return bool(np.all(seq[0] >= 0) and np.all(np.diff(seq, axis=0) >= 0))


@dataclass(frozen=True)
class ScheduledTrial:
    trial_id: int
    config_id: int
    pass_id: int
    repeat: int
    step: int


def schedule(passes: list[list[int]], repeats: int, seed: int, shuffle: bool = True
             ) -> list[list[ScheduledTrial]]:
    """The trial sequence: every repeat runs every pass (each from a vent); with ``shuffle``
    the passes of each repeat come in a seeded random order. Trial ids count up in run order
    and depend only on (passes, repeats, seed, shuffle), so a resumed sweep recognises them."""
    out: list[list[ScheduledTrial]] = []
    tid = 0
    for r in range(repeats):
        order = np.arange(len(passes))
        if shuffle:
            order = np.random.default_rng([seed, r]).permutation(len(passes))
        for k in order:
            pid = len(out)
            trials = []
            for step, cid in enumerate(passes[int(k)]):
                trials.append(ScheduledTrial(tid, int(cid), pid, r, step))
                tid += 1
            out.append(trials)
    return out


def estimate_rig_time(n_trials: int, n_passes: int, plan: Plan) -> float:
    """Rig seconds a sweep needs: per trial the settle time (to the end of the hold) and the
    averaging window; per pass a vent (``estimate`` in the plan; defaults measured on the
    simulated rig)."""
    s = plan.settle
    per_trial = plan.est_settle_s + max(s.window_s, s.chunk_s)
    return n_trials * per_trial + n_passes * plan.est_vent_s


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"
