"""The fit driver: one output's MISO transfer functions (Eq. 6) by output-error minimisation.

:func:`fit_miso` resolves its options (:class:`FitOptions`), checks which inputs the segments
can identify and whether their steps allow a denominator per input (:func:`input_structure`),
then fits in two stages:

1. a common denominator: a log-spaced scan of time constants (and of the delay when it is
   estimated), the SRIVC estimate (:mod:`scp.identify.tfest.srivc`) from the best scan point,
   each refined by variable projection (:mod:`scp.identify.tfest.varpro`) on the compressed
   design; the better is kept;
2. MATLAB's MISO structure: each G_j its own denominator, started from the common one and
   refined again; kept only if it lowers the cost.

The numerators and the residual are then evaluated on the raw samples and mapped back to
physical time (:func:`assemble_model`). numpy at module level; scipy inside functions.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from scp.errors import InputError
from scp.identify.metrics import fit_percent
from scp.identify.tfest.model import MisoTF, TfestWarning
from scp.identify.tfest.segments import Segment, as_array, check_segments
from scp.identify.tfest.simulate import (
    CompressedDesign,
    Design,
    single_threaded_blas,
    states_at,
)
from scp.identify.tfest.srivc import srivc
from scp.identify.tfest.varpro import Problem, make_problem

__all__ = ["ORDERS", "Designs", "FitOptions", "InputStructure", "fit_miso",
           "fit_with_options", "input_structure"]

ORDERS = (1, 2, 3)
DENOMINATORS = ("auto", "separate", "shared")

#: SRIVC initialises on at most this many evenly spread segments (a start need not use all;
#: measured on the demo sweep: 40 instead of 120 cuts the fit by a quarter, the same estimate)
SRIVC_MAX_SEGMENTS = 40
#: time constants scanned per delay for the starting denominator
SCAN_POINTS = 8
#: delays scanned in [0, max_delay] when the delay is estimated
SCAN_DELAYS = 5


@dataclass(frozen=True)
class FitOptions:
    """The resolved options of one fit; see :func:`fit_miso` for what each means.

    Built by :meth:`resolve`, which checks them and fills the defaults that depend on the
    segments (``max_delay``, ``max_time_constant``). Times in seconds. ``delay`` is None when
    the delay is estimated in ``[0, max_delay]``.
    """

    order: int
    n_zeros: int
    delay: float | None
    max_delay: float
    denominator: str
    dc_gains: np.ndarray | None
    max_condition: float
    max_time_constant: float
    input_names: tuple[str, ...]
    output_name: str = ""
    max_nfev: int = 60

    @classmethod
    def resolve(
        cls,
        segments: Sequence[Segment],
        order: int,
        *,
        n_zeros: int | None = None,
        delay: float | str = "estimate",
        max_delay: float | None = None,
        denominator: str = "auto",
        dc_gains: Sequence[float] | None = None,
        max_condition: float = 100.0,
        max_time_constant: float | None = None,
        input_names: Sequence[str] | None = None,
        output_name: str = "",
        max_nfev: int = 60,
    ) -> FitOptions:
        """Check the options against ``segments`` (already checked) and fill the defaults."""
        n_in = segments[0].n_inputs
        if order not in ORDERS:
            raise InputError(f"fit_miso: field 'order' must be 1, 2 or 3, got {order!r}")
        nz = order - 1 if n_zeros is None else int(n_zeros)
        if not 0 <= nz <= order:
            raise InputError(f"fit_miso: field 'n_zeros' must be in 0..{order}, got {n_zeros!r}")
        if denominator not in DENOMINATORS:
            raise InputError(f"fit_miso: field 'denominator' must be auto, separate or shared, "
                             f"got {denominator!r}")
        names = [f"u{j + 1}" for j in range(n_in)] if input_names is None else list(input_names)
        if len(names) != n_in:
            raise InputError(f"fit_miso: {len(names)} input names for {n_in} input columns")
        median_s = float(np.median([s.t[-1] - s.t_step for s in segments]))
        tau_fixed, tau_max = _resolve_delay(delay, max_delay, median_s)
        dc = None
        if dc_gains is not None:
            dc = as_array(dc_gains, "fit_miso: field 'dc_gains'", ndim=1)
            if dc.size != n_in:
                raise InputError(
                    f"fit_miso: field 'dc_gains' has {dc.size} values for {n_in} inputs")
        try:
            t_max = median_s / 3 if max_time_constant is None else float(max_time_constant)
        except (TypeError, ValueError):
            t_max = math.nan
        if not (math.isfinite(t_max) and t_max > 0):
            raise InputError(
                f"fit_miso: field 'max_time_constant' must be > 0 s, got {max_time_constant!r}"
            )
        return cls(order=order, n_zeros=nz, delay=tau_fixed, max_delay=tau_max,
                   denominator=denominator, dc_gains=dc, max_condition=float(max_condition),
                   max_time_constant=t_max, input_names=tuple(names),
                   output_name=output_name, max_nfev=int(max_nfev))


def _resolve_delay(delay: float | str, max_delay: float | None, median_s: float
                   ) -> tuple[float | None, float]:
    """(fixed delay or None, upper bound of the delay) in seconds."""
    if isinstance(delay, str) and delay == "estimate":
        tau_max = 0.25 * median_s if max_delay is None else float(max_delay)
        if not math.isfinite(tau_max) or tau_max < 0:
            raise InputError(f"fit_miso: field 'max_delay' must be >= 0, got {max_delay!r}")
        return None, tau_max
    try:
        tau_fixed = float(delay)
    except (TypeError, ValueError):
        raise InputError(
            f"fit_miso: field 'delay' must be 'estimate' or seconds, got {delay!r}"
        ) from None
    if not math.isfinite(tau_fixed) or tau_fixed < 0:
        raise InputError(f"fit_miso: field 'delay' must be >= 0 s, got {delay!r}")
    return tau_fixed, tau_fixed


@dataclass(frozen=True)
class _Scaling:
    """The fit's normalised time: ``unit`` (s) keeps the coefficients O(1); ``lo``/``hi`` are
    the slowest and fastest admissible pole decay rates and ``tau_bounds``/``tau`` the delay
    bounds and fixed delay (None: estimated), all in normalised time."""

    unit: float
    lo: float
    hi: float
    tau_bounds: tuple[float, float]
    tau: float | None

    @classmethod
    def of(cls, segments: Sequence[Segment], opts: FitOptions) -> _Scaling:
        unit, dt_min = _time_unit(segments)
        lo = unit / opts.max_time_constant
        hi = max(10.0 * unit / dt_min, 10 * lo)  # fastest: time constant dt/10
        tau = None if opts.delay is None else opts.delay / unit
        return cls(unit, lo, hi, (0.0, opts.max_delay / unit), tau)


def _time_unit(segments: Sequence[Segment]) -> tuple[float, float]:
    """(the internal time unit sqrt(shortest dt x longest record), the shortest dt)."""
    dt_min = float(min(np.median(np.diff(s.t)) for s in segments))
    dur_max = float(max(s.t[-1] - s.t_step for s in segments))
    return math.sqrt(dt_min * dur_max), dt_min


class Designs:
    """The designs of one list of segments, built once and shared by the fits of several
    orders (:func:`~scp.identify.tfest.order.select_order`): the raw samples, the compressed
    rows and, on first use, the subset SRIVC starts from."""

    def __init__(self, segments: Sequence[Segment]) -> None:
        self.segments = list(segments)
        self.unit = _time_unit(self.segments)[0]
        n_in = self.segments[0].n_inputs
        self.raw = Design(self.segments, n_in, self.unit)
        self.packed = CompressedDesign(self.segments, n_in, self.unit)
        self._srivc: tuple[Design, CompressedDesign] | None = None

    def srivc_subset(self) -> tuple[Design, CompressedDesign]:
        """Raw and compressed designs of at most :data:`SRIVC_MAX_SEGMENTS` evenly spread
        segments (the raw and compressed designs themselves when there are no more)."""
        if self._srivc is None:
            segs = self.segments
            if len(segs) <= SRIVC_MAX_SEGMENTS:
                self._srivc = (self.raw, self.packed)
            else:
                pick = np.linspace(0, len(segs) - 1, SRIVC_MAX_SEGMENTS).astype(int)
                sub = [segs[i] for i in pick]
                n_in = segs[0].n_inputs
                self._srivc = (Design(sub, n_in, self.unit),
                               CompressedDesign(sub, n_in, self.unit))
        return self._srivc


@dataclass(frozen=True)
class InputStructure:
    """What the segments identify: the inputs that ever move (``active``), whether one
    denominator is shared by them (``shared``) and why (``notes``)."""

    active: list[int]
    shared: bool
    notes: list[str]


def input_structure(increments: np.ndarray, names: Sequence[str], denominator: str,
                    max_condition: float) -> InputStructure:
    """Identifiability from the input increments (rows: steps, columns: inputs).

    An input that never moves is not identified. Collinear increments force a shared
    denominator; a scaled condition above ``max_condition`` is noted and, with
    ``denominator="auto"``, shares it too.
    """
    n_in = len(names)
    moved = np.any(increments != 0, axis=0) if increments.size else np.zeros(n_in, bool)
    active = [j for j in range(n_in) if moved[j]]
    notes = [f"input {names[j]} never changes in the segments: its G is not identified "
             "(set to 0)" for j in range(n_in) if not moved[j]]
    if not active:
        raise InputError("fit_miso: no input changes in any segment: nothing to identify")
    shared = denominator == "shared" or len(active) == 1
    if len(active) > 1:
        sub = increments[:, active]
        sub = sub / np.maximum(np.sqrt(np.mean(sub**2, axis=0)), 1e-300)
        sv = np.linalg.svd(sub, compute_uv=False)
        full = sv[-1] > sv[0] * 1e-12 and sub.shape[0] >= len(active)
        cond = float(sv[0] / sv[-1]) if full else math.inf
        if not math.isfinite(cond):
            notes.append("the input steps are collinear (e.g. inputs always step together in "
                         "proportion): individual G_j are not identifiable; one shared "
                         "denominator and minimum-norm numerators are used")
            shared = True
        elif cond > max_condition:
            notes.append(f"the input steps are poorly conditioned (condition {cond:.3g} > "
                         f"{max_condition:g}): separate G_j would be weakly identified"
                         + ("; a shared denominator is used" if denominator == "auto" else ""))
            if denominator == "auto":
                shared = True
    return InputStructure(active, shared, notes)


def fit_miso(
    segments: Sequence[Segment],
    order: int,
    *,
    n_zeros: int | None = None,
    delay: float | str = "estimate",
    max_delay: float | None = None,
    denominator: str = "auto",
    dc_gains: Sequence[float] | None = None,
    max_condition: float = 100.0,
    max_time_constant: float | None = None,
    input_names: Sequence[str] | None = None,
    output_name: str = "",
    max_nfev: int = 60,
    warn: bool = True,
) -> MisoTF:
    """Fit one output's MISO transfer-function model (Eq. 6) by output-error minimisation.

    ``segments``: step transients (:class:`Segment`). ``order``: denominator degree 1..3.
    ``n_zeros``: numerator degree, default ``order - 1`` (strictly proper); ``order`` gives a
    biproper G. ``delay``: ``"estimate"`` (default; one input delay for all inputs, bounded by
    ``max_delay``, default a quarter of the median segment duration) or a fixed value in s.
    ``denominator``: ``"separate"`` (each G_j its own, as MATLAB's MISO tfest),
    ``"shared"`` (one per output) or ``"auto"`` (separate unless the input increments are
    collinear or their scaled condition exceeds ``max_condition``). ``dc_gains``: optionally fix
    each G_j(0) to a given static gain (Eq. 5's K row). ``max_time_constant`` (s): the slowest
    admissible mode (every pole's real part <= -1/max_time_constant); default a third of the
    median segment duration, since transients are recorded until they settle; it keeps a
    pole-zero pair near the origin from extrapolating an arbitrary DC gain. ``max_nfev``: the
    evaluations of each refinement (twice that for the separate denominators). The notes
    (:attr:`MisoTF.notes`) are also issued as :class:`TfestWarning` unless ``warn`` is False.
    Raises InputError on bad input.
    """
    segs = check_segments(segments, "fit_miso")
    opts = FitOptions.resolve(
        segs, order, n_zeros=n_zeros, delay=delay, max_delay=max_delay,
        denominator=denominator, dc_gains=dc_gains, max_condition=max_condition,
        max_time_constant=max_time_constant, input_names=input_names,
        output_name=output_name, max_nfev=max_nfev)
    with single_threaded_blas():
        model = fit_with_options(segs, opts)
    if warn:
        for note in model.notes:
            warnings.warn(f"{output_name or 'output'}: {note}", TfestWarning, stacklevel=2)
    return model


def fit_with_options(segs: list[Segment], opts: FitOptions,
                     designs: Designs | None = None) -> MisoTF:
    """:func:`fit_miso` on checked segments with resolved options (no warnings issued);
    ``designs``: those of ``segs`` if already built (:class:`Designs`)."""
    if designs is None:
        designs = Designs(segs)
    sc = _Scaling.of(segs, opts)
    design, packed = designs.raw, designs.packed  # compressed: same minimiser, fewer rows
    struct = input_structure(design.increments, opts.input_names, opts.denominator,
                             opts.max_condition)
    common = _problem(make_problem, packed, opts, sc, struct.active, shared=True)
    p_common = _fit_common(designs, common, opts, sc, struct.active)
    final, p_final = common, p_common
    if not struct.shared:  # MATLAB's MISO structure: a denominator per input
        sep = _problem(Problem, packed, opts, sc, struct.active, shared=False)
        p_sep0 = np.tile(p_common[:opts.order], len(struct.active))
        if sc.tau is None:
            p_sep0 = np.append(p_sep0, p_common[-1])
        p_sep = sep.refine(p_sep0, opts.max_nfev * 2)
        if sep.cost(p_sep) <= common.cost(p_common):
            final, p_final = sep, p_sep
    # the numerators and the residual on the raw samples (same least-squares solution)
    raw = _problem(Problem, design, opts, sc, struct.active, shared=final.shared)
    return assemble_model(raw, p_final, opts, sc, struct)


def _problem(factory: Callable[..., Problem], design: Design | CompressedDesign,
             opts: FitOptions, sc: _Scaling, active: list[int], *, shared: bool) -> Problem:
    """The variable-projection problem of ``design`` for these options and inputs."""
    return factory(design, opts.order, opts.n_zeros, active, shared, sc.tau, sc.tau_bounds,
                   opts.dc_gains, sc.lo, sc.hi)


def _fit_common(designs: Designs, common: Problem, opts: FitOptions, sc: _Scaling,
                active: list[int]) -> np.ndarray:
    """The common-denominator stage: scan, SRIVC, refine each start; the best parameters."""
    best_p, best_c = None, math.inf
    delays = [sc.tau] if sc.tau is not None else list(np.linspace(0.0, sc.tau_bounds[1],
                                                                  SCAN_DELAYS))
    for d0 in delays:
        for a0 in _scan_poles(opts.order, sc.lo, sc.hi, SCAN_POINTS):
            p = common.theta(a0)
            if sc.tau is None:
                p = np.append(p, d0)
            c = common.cost(p)
            if c < best_c:
                best_p, best_c = p, c
    candidates = [best_p]
    if opts.dc_gains is None:
        # SRIVC on an evenly spread subset: an initialisation need not use every segment
        tau0 = sc.tau if sc.tau is not None else float(best_p[-1])
        sub_raw, sub_packed = designs.srivc_subset()
        sub_problem = common if sub_packed is designs.packed else _problem(
            make_problem, sub_packed, opts, sc, active, shared=True)
        a_iv = srivc(sub_raw, sub_problem, best_p, tau0)
        if a_iv is not None:
            p_iv = common.theta(a_iv)
            if sc.tau is None:
                p_iv = np.append(p_iv, tau0)
            candidates.append(p_iv)
    refined = [common.refine(p, opts.max_nfev) for p in candidates]
    return min(refined, key=common.cost)


def assemble_model(raw: Problem, p: np.ndarray, opts: FitOptions, sc: _Scaling,
                   struct: InputStructure) -> MisoTF:
    """The :class:`MisoTF` of parameters ``p`` of the problem on the raw samples: numerators
    by least squares, everything in physical time, the fit and the notes."""
    sol = raw.solve(p)
    n_in, order, nz = len(opts.input_names), opts.order, opts.n_zeros
    dens_n = sol["dens"]
    widths = [f.shape[1] for f in sol["frees"]]
    starts = np.concatenate([[0], np.cumsum(widths)])
    k_of = {j: k for k, j in enumerate(struct.active)}
    nums: list[list[float]] = []
    dens: list[list[float]] = []
    for j in range(n_in):
        if j not in k_of:
            nums.append([0.0])  # not identified: zero gain over the output's first denominator
            a_ref = dens_n[0] / sc.unit ** np.arange(order + 1)
            dens.append([float(v) for v in a_ref])
            continue
        k = k_of[j]
        a_n = dens_n[0] if raw.shared else dens_n[k]
        b_low = sol["coef"][starts[k]:starts[k + 1]]
        if opts.dc_gains is not None:
            b_low = np.concatenate([[opts.dc_gains[j] * a_n[-1]], b_low])
        # back to physical time: a_i = a'_i / T^(n-i), b_i = b'_i T^(i-n)
        a_phys = a_n / sc.unit ** np.arange(order + 1)  # highest first: power order - idx
        b_phys = b_low * sc.unit ** (np.arange(nz + 1) - order)
        nums.append([float(v) for v in b_phys[::-1]])
        dens.append([float(v) for v in a_phys])
    notes = list(struct.notes)
    t_max = opts.max_time_constant
    slow = [j for j in k_of if _unsettled(nums[j], dens[j], 3 * t_max)]
    if slow:
        notes.append(f"G for {', '.join(opts.input_names[j] for j in slow)} has a pole at the "
                     f"slowest admissible rate (time constant {t_max:.3g} s) and has not "
                     f"settled by {3 * t_max:.3g} s (the median record): the model order may "
                     "be too low for the data, or the records too short to settle (then pass "
                     "a larger max_time_constant)")
    design = raw.d
    return MisoTF(
        numerators=nums,
        denominators=dens,
        delay=float(sol["tau"] * sc.unit),
        fit_percent=fit_percent(design.y, design.y - sol["resid"]),
        order=order,
        n_zeros=nz,
        shared_denominator=bool(raw.shared and len(struct.active) > 1),
        identified=[j in k_of for j in range(n_in)],
        input_names=list(opts.input_names),
        output_name=opts.output_name,
        n_segments=len(raw.d.seg_spans),
        n_samples=design.n_rows,
        rmse=float(np.sqrt(np.mean(sol["resid"] ** 2))),
        notes=notes,
    )


def _scan_poles(order: int, lo: float, hi: float, count: int) -> list[np.ndarray]:
    """Starting denominators: real poles spread around a scanned characteristic rate."""
    starts = []
    for w in np.geomspace(lo * 3, hi / 3, count):
        poles = w * np.array([1.0, 3.0, 9.0][:order])
        starts.append(np.real(np.poly(-poles)))
    return starts


def _unsettled(b: list[float], a: list[float], t_end: float) -> bool:
    """True if G = b/a has a pole at the slowest admissible rate 3/t_end and its unit-step
    response is still more than 2 % of its peak away from its final value at ``t_end`` (a
    spare pole cancelled by a zero does not count)."""
    at_bound = np.abs(np.real(np.roots(a))) <= (3.0 / t_end) * (1 + 1e-3)
    if not any(b) or not np.any(at_bound):
        return False
    bb, aa = np.asarray(b, float), np.asarray(a, float)
    times = np.linspace(0.0, t_end, 201)
    resp = states_at(aa, bb.size - 1, times) @ bb[::-1]
    peak = float(np.max(np.abs(resp)))
    return bool(peak > 0 and abs(resp[-1] - bb[-1] / aa[-1]) > 0.02 * peak)
