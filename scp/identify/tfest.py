"""Continuous-time transfer-function estimation from step transients (MATLAB's ``tfest``).

The dynamic form of the paper's model (Sokolov et al. 2025, Eq. 4 and 6; DESIGN.md section 2)
describes each output coordinate as a multi-input single-output (MISO) sum

    X(s) = sum_j G_xj(s) P_j(s) e^{-s tau},     G_xj(s) = B_j(s) / A_j(s),

with each ``G_xj`` a continuous-time transfer function of order n = 1..3, ``A_j`` monic of
degree n and ``B_j`` of degree ``n_zeros`` (default n - 1: strictly proper, MATLAB's default
``tfest(data, np)`` and the physically right choice, because a pressure step cannot move the
tip instantly; ``n_zeros = n`` gives a biproper G). ``tau`` is one input delay per output,
shared by all inputs (the pressure regulators are alike: dead time about 44 ms), fixed or
estimated. The DC gain ``G_xj(0) = b_0 / a_0`` is the static gain K_xj of Eq. 5.

Estimation is prediction-error minimisation of the *output error* (the simulated, noise-free
model output against the measurement, as ``tfest`` does for an output-error structure):

1. The data are step segments: in each the commanded input is piecewise constant (normally
   one step, at the command time ``t_step``, from the previous set-point ``u0`` to the new
   one) and the system starts at rest, so the fit works on deviations ``u - u0``, ``y - y0``.
2. Simulation is exact: the response of a state ``x' = A x + B u`` to a step of a
   piecewise-constant input is ``expm(M tau)`` of the augmented matrix ``M = [[A, B], [0, 0]]``
   (zero-order-hold exact discretisation); on a uniform sample grid it is the matrix powers
   ``E^k`` of ``E = expm(M dt)``, computed once per evaluation for all segments by repeated
   squaring, and a fractional input delay is one more ``expm`` (Astrom & Wittenmark, Computer
   Controlled Systems, ch. 2). Each segment's output is the sum of delayed step responses
   weighted by its input increments (a sparse product). Off-grid (jittered) samples are
   evaluated exactly by an eigen- or batched-``expm`` path.
3. Sweep segments (one step each, uniform grid) are compressed without approximation: the
   output-error sum of squares only depends, per lag k, on ``sum_s du_s du_s'`` and
   ``sum_s du_s y_s[k]`` over the segments still running, so the residual has n_inputs rows
   per lag instead of one per sample (:class:`_CompressedDesign`); metrics are computed on
   the raw samples.
4. The model is linear in the numerator coefficients, so they are eliminated by linear least
   squares (a thin QR; with many numerators, e.g. the features of a basis model, the normal
   equations by an eigendecomposition of their small Gram matrix) (variable projection,
   Golub & Pereyra 1973) and only the denominators and the delay
   are optimised, by ``scipy.optimize.least_squares`` (trust-region reflective) with Kaufman's
   Jacobian (forward differences of the step responses). Stability is enforced by
   construction: a denominator is ``(s + a)``, a quadratic with poles
   ``-sigma +/- (sigma - lo) sqrt(v)`` (real for v >= 0, complex for v < 0), or their product,
   with ``a, sigma`` in ``[lo, hi]`` and ``v <= 1``: every stable real polynomial of degree
   <= 3 whose poles decay no slower than ``lo = 1/max_time_constant`` is reachable and nothing
   unstable is. ``max_time_constant`` defaults to a third of the median record (records run
   until the transient settles), which stops a nearly cancelled pole-zero pair near the
   origin from extrapolating an arbitrary DC gain; a significant mode on that bound is noted.
5. Initialisation: a simplified refined instrumental-variable (SRIVC, Young & Jakeman 1980) fit
   of a common-denominator model, started from a log-spaced scan of time constants (and of the
   delay when it is estimated), then output-error refinement with the common denominator, then
   (MATLAB's MISO structure) each G_j gets its own denominator and everything is refined again;
   the separate model is kept only if it lowers the cost.
6. The order (1..3) is chosen by :func:`select_order` on held-out segments
   (:func:`split_by_step`: no held-out step was seen in training).

The inputs need not be pressures: ``scp identify`` with a basis model passes the commanded
pressures through the basis (:mod:`scp.basis`) first, a Hammerstein model whose static
nonlinearity is the basis and whose G per feature has the feature's static gain as DC gain.

Identifiability: with sweep data several inputs step at once. Each G_j is identifiable only if
the input increments across the segments span every input direction. The increments matrix
is checked: an input that never moves is reported and its G_j left at zero (not identified,
DC gain NaN);
collinear or badly conditioned increments (condition > ``max_condition`` after scaling) make
``denominator="auto"`` keep one denominator shared by all inputs of the output (the numerators,
hence the DC gains, are then minimum-norm least squares) and a note says why. Notes are kept on
the model (:attr:`MisoTF.notes`) and issued as :class:`TfestWarning`.

Fit percent is MATLAB ``compare``'s: ``100 (1 - ||y - yhat|| / ||y - mean(y)||)``; on a set of
segments it is computed on the pooled deviation signals ``y - y0``.

OpenBLAS runs single-threaded during a fit (see :func:`_single_thread_blas`). numpy is
imported at module level; scipy and control inside functions.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scp.errors import FitWarning, InputError

__all__ = [
    "Segment",
    "MisoTF",
    "TfestWarning",
    "fit_percent",
    "fit_miso",
    "select_order",
    "segments_from_transients",
    "split_alternate",
    "split_by_step",
]

ORDERS = (1, 2, 3)


class TfestWarning(FitWarning):
    """A caveat about an estimate (an input never varied, collinear steps, weak excitation)."""


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Segment:
    """One step transient: samples ``t`` (k,), commanded input ``u`` (k, n_inputs), output ``y``.

    ``u[i]`` is held from ``t[i]`` to ``t[i+1]`` (piecewise constant, zero-order hold). Before
    the first sample the input was ``u0`` (default ``u[0]``: no initial step) and the system
    was at rest with output ``y0`` (default ``y[0]``). The initial change ``u[0] - u0`` happens
    at ``t_step`` (default ``t[0]``; it may be earlier, e.g. ``0`` for a transient whose first
    tracker sample comes one period after the command). Times in seconds; ``t`` strictly
    increasing.
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    u0: np.ndarray | None = None
    y0: float | None = None
    name: str = "segment"
    t_step: float | None = None

    def __post_init__(self) -> None:
        name = self.name
        t = _as_array(self.t, f"{name}: field 't'", ndim=1)
        y = _as_array(self.y, f"{name}: field 'y'", ndim=1)
        u = _as_array(self.u, f"{name}: field 'u'", ndim=None)
        if u.ndim == 1:
            u = u[:, None]
        if u.ndim != 2:
            raise InputError(f"{name}: field 'u' must be (k, n_inputs), got shape {u.shape}")
        k = t.shape[0]
        if k < 2:
            raise InputError(f"{name}: field 't' needs at least 2 samples, got {k}")
        if y.shape[0] != k or u.shape[0] != k:
            raise InputError(
                f"{name}: mismatched lengths: t has {k} samples, u {u.shape[0]}, y {y.shape[0]}"
            )
        if u.shape[1] < 1:
            raise InputError(f"{name}: field 'u' has no input columns")
        if np.any(np.diff(t) <= 0):
            raise InputError(f"{name}: field 't' must be strictly increasing")
        u0 = u[0].copy() if self.u0 is None else _as_array(self.u0, f"{name}: field 'u0'", 1)
        if u0.shape != (u.shape[1],):
            raise InputError(
                f"{name}: field 'u0' has {u0.size} values for {u.shape[1]} input columns"
            )
        y0 = float(y[0]) if self.y0 is None else float(self.y0)
        if not math.isfinite(y0):
            raise InputError(f"{name}: field 'y0' is not finite: {y0}")
        t_step = float(t[0]) if self.t_step is None else float(self.t_step)
        if not math.isfinite(t_step) or t_step > t[0]:
            raise InputError(f"{name}: field 't_step' must be finite and <= t[0], got {t_step}")
        object.__setattr__(self, "t_step", t_step)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "u0", u0)
        object.__setattr__(self, "y0", y0)

    @property
    def n_inputs(self) -> int:
        return int(self.u.shape[1])

    def increments(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the samples at which the input changes, and the changes (m, n_inputs).

        Index 0 is the initial step ``u[0] - u0`` (at ``t_step``); index i > 0 a change at
        ``t[i]``.
        """
        du = np.vstack([self.u[:1] - self.u0[None, :], np.diff(self.u, axis=0)])
        idx = np.flatnonzero(np.any(du != 0.0, axis=1))
        return idx, du[idx]

    def increment_times(self) -> np.ndarray:
        """The times of :meth:`increments` (``t_step`` for the initial step)."""
        idx, _ = self.increments()
        times = self.t[idx].copy()
        if idx.size and idx[0] == 0:
            times[0] = self.t_step
        return times

    def grid(self) -> tuple[float, int] | None:
        """(dt, lag of t[0] after t_step) if uniformly sampled with t_step on the grid, else None.

        Timing differences up to 1e-3 dt are treated as on-grid (e.g. float32 time stamps).
        """
        k = self.t.size
        dt = float(f"{(self.t[-1] - self.t[0]) / (k - 1):.6g}")
        if np.max(np.abs(self.t - self.t[0] - dt * np.arange(k))) > 1e-3 * dt:
            return None
        lead = (self.t[0] - self.t_step) / dt
        m0 = int(round(lead))
        return (dt, m0) if abs(lead - m0) <= 1e-3 else None


def _as_array(value: Any, what: str, ndim: int | None) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what} is not numeric: {exc}") from None
    if ndim is not None and arr.ndim != ndim:
        raise InputError(f"{what} must be {ndim}-D, got shape {arr.shape}")
    if arr.size == 0:
        raise InputError(f"{what} is empty")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr.ravel()))[0])
        raise InputError(f"{what} has a non-finite value (NaN or inf) at flat index {bad}")
    return arr


def fit_percent(y: Any, yhat: Any) -> float:
    """MATLAB ``compare``'s fit: ``100 (1 - ||y - yhat|| / ||y - mean(y)||)`` (percent).

    100 is a perfect fit, 0 is no better than the mean, negative is worse. A constant ``y``
    has no variation to explain: the result is 100 if ``yhat`` equals it, else ``-inf``.
    """
    y = _as_array(y, "fit_percent: field 'y'", ndim=None).ravel()
    yhat = _as_array(yhat, "fit_percent: field 'yhat'", ndim=None).ravel()
    if y.shape != yhat.shape:
        raise InputError(f"fit_percent: y has {y.size} values, yhat {yhat.size}")
    err = float(np.linalg.norm(y - yhat))
    spread = float(np.linalg.norm(y - y.mean()))
    if spread == 0.0:
        return 100.0 if err == 0.0 else -math.inf
    return 100.0 * (1.0 - err / spread)


def split_alternate(segments: Sequence[Segment]) -> tuple[list[Segment], list[Segment]]:
    """Alternate segments into (train, validation): even positions train, odd validate."""
    segs = list(segments)
    return segs[0::2], segs[1::2]


def split_by_step(segments: Sequence[Segment]) -> tuple[list[Segment], list[Segment]]:
    """Split into (train, validation) by distinct step: segments with the same step (same
    set-point before, ``u0``, and after, the last ``u``) are repeats of one experiment and
    all go to the same side, so no validation step was seen in training. Distinct steps
    alternate in order of first appearance (both halves span the whole sweep)."""
    segs = list(segments)
    side: dict[bytes, int] = {}
    train: list[Segment] = []
    val: list[Segment] = []
    for sg in segs:
        key = np.concatenate([sg.u0, sg.u[-1]]).tobytes()
        if key not in side:
            side[key] = len(side) % 2
        (val if side[key] else train).append(sg)
    return train, val


# ----------------------------------------------------------------------------- model


@dataclass
class MisoTF:
    """One output's MISO transfer-function model (Eq. 6): ``Y = sum_j B_j/A_j e^{-s tau} U_j``.

    Polynomials are lists of floats, highest power first (python-control's convention);
    denominators are monic. ``delay`` (s) is the input delay shared by all inputs.
    ``fit_percent`` is the pooled fit on the data the model was fitted to.
    """

    numerators: list[list[float]]
    denominators: list[list[float]]
    delay: float = 0.0
    fit_percent: float = float("nan")
    order: int = 0
    n_zeros: int = 0
    shared_denominator: bool = False
    identified: list[bool] = field(default_factory=list)
    input_names: list[str] = field(default_factory=list)
    output_name: str = ""
    n_segments: int = 0
    n_samples: int = 0
    rmse: float = float("nan")
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if len(self.numerators) != len(self.denominators) or not self.numerators:
            raise InputError(
                f"transfer function: {len(self.numerators)} numerators for "
                f"{len(self.denominators)} denominators"
            )
        nums, dens = [], []
        for j, (b, a) in enumerate(zip(self.numerators, self.denominators, strict=True)):
            b = _as_array(b, f"transfer function: field 'numerators[{j}]'", ndim=1)
            a = _as_array(a, f"transfer function: field 'denominators[{j}]'", ndim=1)
            if a[0] == 0.0:
                raise InputError(f"transfer function: field 'denominators[{j}]' leads with 0")
            if b.size > a.size:
                raise InputError(
                    f"transfer function: field 'numerators[{j}]' has degree {b.size - 1} > "
                    f"denominator degree {a.size - 1} (improper)"
                )
            nums.append([float(v) / a[0] for v in b])
            dens.append([float(v) / a[0] for v in a])
        self.numerators, self.denominators = nums, dens
        if not math.isfinite(self.delay) or self.delay < 0:
            raise InputError(f"transfer function: field 'delay' must be >= 0, got {self.delay}")
        if not self.order:
            self.order = max(len(a) - 1 for a in dens)
        if not self.identified:
            self.identified = [True] * len(nums)
        if not self.input_names:
            self.input_names = [f"u{j + 1}" for j in range(len(nums))]
        for key in ("identified", "input_names"):
            if len(getattr(self, key)) != len(nums):
                raise InputError(f"transfer function: field '{key}' has "
                                 f"{len(getattr(self, key))} entries for {len(nums)} inputs")

    @property
    def n_inputs(self) -> int:
        return len(self.numerators)

    @property
    def dc_gains(self) -> np.ndarray:
        """G_j(0) = b_0 / a_0 per input: the static gains of Eq. 5.

        NaN for an input the data did not identify (it never changed; its G is simulated as 0).
        """
        return np.array([b[-1] / a[-1] if ok else math.nan for b, a, ok in
                         zip(self.numerators, self.denominators, self.identified, strict=True)])

    def poles(self) -> list[np.ndarray]:
        """The poles of each G_j (complex arrays)."""
        return [np.roots(a) for a in self.denominators]

    def to_control(self) -> list[Any]:
        """The G_j as ``control.TransferFunction`` objects (the delay is :attr:`delay`)."""
        import control

        return [control.tf(b, a) for b, a in zip(self.numerators, self.denominators,
                                                  strict=True)]

    def simulate(self, segment: Segment, method: str = "exact") -> np.ndarray:
        """The model output for ``segment`` (absolute: ``y0`` plus the simulated deviation).

        ``method="exact"`` uses the exact zero-order-hold step superposition the fit uses;
        ``method="control"`` simulates each G_j with ``control.forced_response`` on a fine
        uniform grid from each (delayed) input step, interpolated at the sample times; the two
        agree to interpolation accuracy.
        """
        self._check_segment(segment)
        if method == "exact":
            return segment.y0 + self._deviations([segment])
        if method == "control":
            return segment.y0 + self._simulate_control(segment)
        raise InputError(f"simulate: field 'method' must be 'exact' or 'control', got {method!r}")

    def _deviations(self, segments: Sequence[Segment]) -> np.ndarray:
        """Simulated deviations from y0 of all segments, stacked (one exact superposition)."""
        design = _Design(segments, self.n_inputs, time_unit=1.0)
        dev = np.zeros(design.n_rows)
        for j in range(self.n_inputs):
            if not any(self.numerators[j]):
                continue
            b, a = np.asarray(self.numerators[j]), np.asarray(self.denominators[j])
            dev += design.input_block(j, a, b.size - 1, self.delay) @ b[::-1]
        return dev

    def _simulate_control(self, seg: Segment) -> np.ndarray:
        import control

        idx, du = seg.increments()
        t_inc = seg.increment_times()
        out = np.zeros(seg.t.size)
        for j, g in enumerate(self.to_control()):
            if not any(self.numerators[j]):
                continue
            for i, d, te in zip(idx, du[:, j], t_inc, strict=True):
                if d == 0.0:
                    continue
                tau = np.where(np.arange(seg.t.size) >= i, seg.t - te - self.delay, -1.0)
                mask = tau >= 0
                if not np.any(mask):
                    continue
                # forced_response needs a uniform grid: a fine one from the (delayed) step
                # instant, linearly interpolated at the sample times
                span = float(tau[mask].max())
                grid = np.linspace(0.0, span, max(20001, 50 * int(mask.sum())))
                resp = control.forced_response(g, grid, np.ones_like(grid)).outputs
                out[mask] += d * np.interp(tau[mask], grid, np.asarray(resp).ravel())
        return out

    def evaluate(self, segments: Sequence[Segment]) -> float:
        """Pooled fit percent of the model on ``segments`` (deviation signals concatenated)."""
        segs = _check_segments(segments, "evaluate")
        for s in segs:
            self._check_segment(s)
        y = np.concatenate([s.y - s.y0 for s in segs])
        with _single_thread_blas():
            return fit_percent(y, self._deviations(segs))

    def segment_fits(self, segments: Sequence[Segment]) -> np.ndarray:
        """MATLAB compare's fit percent of each segment on its own."""
        return np.array([fit_percent(s.y, self.simulate(s)) for s in segments])

    def _check_segment(self, seg: Segment) -> None:
        if not isinstance(seg, Segment):
            raise InputError(f"simulate: expected a Segment, got {type(seg).__name__}")
        if seg.n_inputs != self.n_inputs:
            raise InputError(
                f"{seg.name}: has {seg.n_inputs} input columns, the model {self.n_inputs}"
            )

    def to_doc(self) -> dict[str, Any]:
        """A plain dict (floats, lists, strings) for YAML."""
        return {
            "output": self.output_name,
            "inputs": list(self.input_names),
            "order": int(self.order),
            "n_zeros": int(self.n_zeros),
            "delay_s": float(self.delay),
            "shared_denominator": bool(self.shared_denominator),
            "numerators": [[float(v) for v in b] for b in self.numerators],
            "denominators": [[float(v) for v in a] for a in self.denominators],
            "dc_gains": [float(v) for v in self.dc_gains],  # NaN: not identified
            "identified": [bool(v) for v in self.identified],
            "fit_percent": float(self.fit_percent),
            "rmse": float(self.rmse),
            "n_segments": int(self.n_segments),
            "n_samples": int(self.n_samples),
            "notes": list(self.notes),
        }

    @classmethod
    def from_doc(cls, doc: Mapping[str, Any], where: str = "transfer function") -> MisoTF:
        """Inverse of :meth:`to_doc`; ``where`` names the file/section in error messages."""
        if not isinstance(doc, Mapping):
            raise InputError(f"{where}: expected a mapping, got {type(doc).__name__}")
        for key in ("numerators", "denominators"):
            if key not in doc:
                raise InputError(f"{where}: missing field '{key}'")
            if not isinstance(doc[key], list) or not all(isinstance(r, list) for r in doc[key]):
                raise InputError(f"{where}: field '{key}' must be a list of lists of numbers")
        try:
            return cls(
                numerators=doc["numerators"],
                denominators=doc["denominators"],
                delay=float(doc.get("delay_s", 0.0)),
                fit_percent=float(doc.get("fit_percent", float("nan"))),
                order=int(doc.get("order", 0)),
                n_zeros=int(doc.get("n_zeros", 0)),
                shared_denominator=bool(doc.get("shared_denominator", False)),
                identified=[bool(v) for v in doc.get("identified", [])],
                input_names=[str(v) for v in doc.get("inputs", [])],
                output_name=str(doc.get("output", "")),
                n_segments=int(doc.get("n_segments", 0)),
                n_samples=int(doc.get("n_samples", 0)),
                rmse=float(doc.get("rmse", float("nan"))),
                notes=[str(v) for v in doc.get("notes", [])],
            )
        except InputError as exc:
            msg = str(exc).replace("transfer function: ", "").replace("'input_names'", "'inputs'")
            raise InputError(f"{where}: {msg}") from None
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: bad value: {exc}") from None


# ----------------------------------------------------------------------------- BLAS threads

_BLAS_SYMBOLS = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
)


@contextlib.contextmanager
def _single_thread_blas() -> Iterator[None]:
    """Run OpenBLAS single-threaded for the duration (restored afterwards).

    The fit makes thousands of tiny LAPACK calls (4x4 matrix exponentials) between tall-skinny
    products; after a threaded product OpenBLAS's workers spin and, on a loaded machine, stall
    the tiny calls by whole scheduler slices (measured: expm 8 us -> 3.5 ms). Single-threaded
    is faster here. A no-op where no OpenBLAS is loaded (Linux /proc/self/maps only).
    """
    restore = []
    try:
        import ctypes

        with open("/proc/self/maps") as fh:
            paths = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and "/" in ln}
        for path in sorted(paths):
            lib = ctypes.CDLL(path)
            for set_name, get_name in _BLAS_SYMBOLS:
                if hasattr(lib, set_name) and hasattr(lib, get_name):
                    setter, getter = getattr(lib, set_name), getattr(lib, get_name)
                    restore.append((setter, int(getter())))
                    setter(1)
                    break
    except OSError:
        pass
    try:
        yield
    finally:
        for setter, n in restore:
            setter(n)


# ----------------------------------------------------------------------------- simulation


def _augmented(a: np.ndarray) -> np.ndarray:
    """M = [[A_c, B], [0, 0]] for the controllable canonical form of 1/A(s).

    States x = (w, w', ..., w^(n-1)) with w = U/A(s); ``a`` is monic, highest power first.
    """
    n = a.size - 1
    m = np.zeros((n + 1, n + 1))
    m[: n - 1, 1:n] = np.eye(n - 1)
    m[n - 1, :n] = -a[:0:-1]  # -a_0, -a_1, ..., -a_{n-1}
    m[n - 1, n] = 1.0
    return m


def _basis(states: np.ndarray, active: np.ndarray, a: np.ndarray, nz: int) -> np.ndarray:
    """Columns s^i/A(s) applied to a unit step, i = 0..nz, from the states (.., n)."""
    n = a.size - 1
    if nz < n:
        return states[:, : nz + 1]
    top = active - states @ a[:0:-1]  # w^(n) = u - sum a_i w^(i)
    return np.column_stack([states, top])


def _grid_states(a: np.ndarray, nz: int, dt: float, n_lags: int, tau: float) -> np.ndarray:
    """Basis step responses at ``lag * dt - tau``, lag = 0..n_lags-1 (zero before the step)."""
    from scipy.linalg import expm

    n = a.size - 1
    mm = _augmented(a)
    first = int(math.ceil(tau / dt - 1e-9))
    out_states = np.zeros((n_lags, n))
    active = np.zeros(n_lags)
    count = n_lags - first
    if count > 0:
        frac = max(first * dt - tau, 0.0)
        z0 = expm(mm * frac)[:, n] if frac > 0 else np.eye(n + 1)[:, n]
        e = expm(mm * dt)
        powers = np.empty((count, n + 1, n + 1))
        powers[0] = np.eye(n + 1)
        have, ek = 1, e
        while have < count:
            take = min(have, count - have)
            powers[have: have + take] = powers[:take] @ ek
            have += take
            ek = ek @ ek
        z = powers @ z0
        out_states[first:] = z[:, :n]
        active[first:] = 1.0
    return _basis(out_states, active, a, nz)


def _states_at(a: np.ndarray, nz: int, times: np.ndarray) -> np.ndarray:
    """Basis step responses at arbitrary times (zero for negative times)."""
    from scipy.linalg import expm

    n = a.size - 1
    mm = _augmented(a)
    pos = times > 0
    states = np.zeros((times.size, n))
    if np.any(pos):
        tp = times[pos]
        lam, vec = np.linalg.eig(mm[:n, :n])
        if np.min(np.abs(lam)) > 0 and np.linalg.cond(vec) < 1e6:
            # x(t) = V diag((e^{lam t} - 1) / lam) V^-1 B
            coef = np.linalg.solve(vec, mm[:n, n].astype(complex))
            phi = np.expm1(np.outer(tp, lam)) / lam
            states[pos] = np.real((phi * coef) @ vec.T)
        else:  # near-repeated poles: exact batched matrix exponential
            states[pos] = expm(mm[None] * tp[:, None, None])[:, :n, n]
    return _basis(states, (times >= 0).astype(float), a, nz)


class _Design:
    """The segments' data arranged for fast superposition of delayed step responses.

    Row r of the stacked deviations ``y - y0`` gets ``sum_e du_e * S(t_r - t_e - tau)`` over the
    input increments e of its segment at or before it. Uniformly sampled segments with the same
    sampling interval share a lag grid (S is computed once on the grid per evaluation); the
    rest are evaluated at their exact elapsed times.
    """

    def __init__(self, segments: Sequence[Segment], n_inputs: int, time_unit: float) -> None:
        from scipy.sparse import csr_matrix

        self.time_unit = time_unit
        self.n_inputs = n_inputs
        ys, seg_of_row = [], []
        grids: dict[float, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        odd_rows, odd_times, odd_w = [], [], []
        incr_rows = []
        self.seg_spans: list[tuple[int, int, float | None]] = []  # start, length, grid dt
        times = []
        offset = 0
        for s_i, seg in enumerate(segments):
            k = seg.t.size
            ys.append(seg.y - seg.y0)
            seg_of_row.append(np.full(k, s_i))
            idx, du = seg.increments()
            incr_rows.append(du)
            grid = seg.grid()
            key = None if grid is None else grid[0] / time_unit
            self.seg_spans.append((offset, k, key))
            times.append(seg.t / time_unit)
            for i, d, te in zip(idx, du, seg.increment_times(), strict=True):
                rows = np.arange(i, k)
                w = np.broadcast_to(d, (rows.size, n_inputs))
                if grid is not None:
                    lead = grid[1] if i == 0 else 0  # samples between t_step and t[0]
                    grids.setdefault(key, []).append((offset + rows, rows - i + lead, w))
                else:
                    odd_rows.append(offset + rows)
                    odd_times.append((seg.t[rows] - te) / time_unit)
                    odd_w.append(w)
            offset += k
        self.n_rows = offset
        self.y = np.concatenate(ys)
        self.times = np.concatenate(times)
        self.seg_of_row = np.concatenate(seg_of_row)
        self.increments = np.vstack(incr_rows) if incr_rows else np.zeros((0, n_inputs))
        self.grids = []
        for dt, parts in grids.items():
            rows = np.concatenate([p[0] for p in parts])
            lags = np.concatenate([p[1] for p in parts])
            w = np.vstack([p[2] for p in parts])
            n_lags = int(lags.max()) + 1
            mats = [
                csr_matrix((w[:, j], (rows, lags)), shape=(offset, n_lags))
                for j in range(n_inputs)
            ]
            self.grids.append((dt, n_lags, mats))
        self.odd = None
        if odd_rows:
            rows = np.concatenate(odd_rows)
            times = np.concatenate(odd_times)
            w = np.vstack(odd_w)
            cols = np.arange(rows.size)
            mats = [
                csr_matrix((w[:, j], (rows, cols)), shape=(offset, rows.size))
                for j in range(n_inputs)
            ]
            self.odd = (times, mats)

    def segment_rows(self):
        """Row blocks for sequential filtering: (rows (n_seg, k) padded with -1, steps (k-1,))."""
        by_grid: dict[float, list[tuple[int, int]]] = {}
        for start, k, key in self.seg_spans:
            if key is None:
                rows = np.arange(start, start + k)
                yield rows[None, :], np.diff(self.times[rows])
            else:
                by_grid.setdefault(key, []).append((start, k))
        for key, spans in by_grid.items():
            kmax = max(k for _, k in spans)
            rows = np.full((len(spans), kmax), -1)
            for i, (start, k) in enumerate(spans):
                rows[i, :k] = np.arange(start, start + k)
            yield rows, np.full(kmax - 1, key)

    def responses(self, a: np.ndarray, nz: int, tau: float) -> list[tuple[Any, np.ndarray]]:
        """Per lag grid: the basis step responses of 1/A (shared by every input).

        The first entry is ``(None, zeros(0, nz+1))``: it carries the width when the segments
        have no input step at all (their simulated deviation is zero).
        """
        out: list[tuple[Any, np.ndarray]] = [(None, np.zeros((0, nz + 1)))]
        out += [(g, _grid_states(a, nz, g[0], g[1], tau)) for g in self.grids]
        if self.odd is not None:
            out.append(("odd", _states_at(a, nz, self.odd[0] - tau)))
        return out

    def apply(self, j: int, resp: list[tuple[Any, np.ndarray]]) -> np.ndarray:
        block = np.zeros((self.n_rows, resp[0][1].shape[1]))
        for g, s in resp[1:]:
            mat = self.odd[1][j] if isinstance(g, str) else g[2][j]
            block += mat @ s
        return block

    def input_block(self, j: int, a: np.ndarray, nz: int, delay_s: float) -> np.ndarray:
        """(rows, nz+1) columns for input j in physical units (a, delay physical)."""
        a_n = _scale_den(np.asarray(a, float), self.time_unit)
        cols = self.apply(j, self.responses(a_n, nz, delay_s / self.time_unit))
        # columns are s'^i/A'(s') in normalised time; convert to s^i/A(s): factor T^(i-n)
        n = a_n.size - 1
        return cols * self.time_unit ** (n - np.arange(nz + 1))[None, :]


class _CompressedDesign:
    """The same least-squares problem as :class:`_Design`, with sweep segments compressed.

    For segments on one uniform grid whose input steps once, at t = 0 (what ``scp sweep``
    records), the model at lag k is ``du_s . c[k]`` with ``c_j[k] = S_j[k] b_j``, so

        sum_s (y_sk - du_s . c[k])^2 = ||L_k' c[k] - L_k^+ r_k||^2 + const,

    with ``Q_k = sum_s du_s du_s' = L_k L_k'`` and ``r_k = sum_s du_s y_sk`` over the segments
    still running at lag k. The residual then has n_inputs rows per lag instead of one per sample
    (hundreds of times fewer) and the same minimiser. Other segments keep their raw rows.
    """

    def __init__(self, segments: Sequence[Segment], n_inputs: int, time_unit: float) -> None:
        self.n_inputs = n_inputs
        groups: dict[float, list[Segment]] = {}
        rest = []
        for seg in segments:
            idx, _ = seg.increments()
            grid = seg.grid()
            if idx.tolist() == [0] and grid is not None:
                groups.setdefault(grid[0] / time_unit, []).append((seg, grid[1]))
            else:
                rest.append(seg)
        self.groups = []
        targets = []
        for dt, members in groups.items():
            segs = [m[0] for m in members]
            kmax = max(sg.t.size + lead for sg, lead in members)
            du = np.array([sg.u[0] - sg.u0 for sg in segs])  # (n_s, n_in)
            yv = np.zeros((len(segs), kmax))
            mask = np.zeros((len(segs), kmax))
            for i, (sg, lead) in enumerate(members):
                yv[i, lead: lead + sg.t.size] = sg.y - sg.y0
                mask[i, lead: lead + sg.t.size] = 1.0
            n_s, n_in = du.shape  # Q_k = sum_s mask_sk du_s du_s', r_k = sum_s y_sk du_s
            q = (mask.T @ (du[:, :, None] * du[:, None, :]).reshape(n_s, -1)).reshape(
                kmax, n_in, n_in)
            r = yv.T @ du
            lam, vec = np.linalg.eigh(q)  # (k, n), (k, n, n)
            keep = lam > 1e-12 * np.max(lam, axis=1, keepdims=True)
            root = np.where(keep, np.sqrt(np.where(keep, lam, 1.0)), 0.0)
            w = root[:, :, None] * np.swapaxes(vec, 1, 2)  # Lambda^1/2 V'
            z = np.where(keep, np.einsum("kji,kj->ki", vec, r) / np.where(keep, root, 1.0), 0.0)
            self.groups.append((dt, kmax, w))
            targets.append(z.ravel())
        self.raw = _Design(rest, n_inputs, time_unit) if rest else None
        if self.raw is not None:
            targets.append(self.raw.y)
        self.y = np.concatenate(targets)
        self.n_rows = self.y.size

    def responses(self, a: np.ndarray, nz: int, tau: float) -> list[Any]:
        out: list[Any] = [_grid_states(a, nz, g[0], g[1], tau) for g in self.groups]
        if self.raw is not None:
            out.append(self.raw.responses(a, nz, tau))
        return out

    def apply(self, j: int, resp: list[Any]) -> np.ndarray:
        parts = []
        for (_, _kmax, w), st in zip(self.groups, resp, strict=False):
            parts.append((w[:, :, j, None] * st[:, None, :]).reshape(-1, st.shape[1]))
        if self.raw is not None:
            parts.append(self.raw.apply(j, resp[-1]))
        return np.vstack(parts) if len(parts) > 1 else parts[0]


def _scale_den(a: np.ndarray, unit: float) -> np.ndarray:
    """A(s) (physical, monic) -> A'(s') with s' = unit * s, monic: a'_i = a_i unit^(n-i)."""
    n = a.size - 1
    return a * unit ** np.arange(n + 1)


# ----------------------------------------------------------------------------- parametrisation


def _quad_from_theta(log_sigma: float, v: float, lo: float) -> tuple[float, float]:
    """(b1, b0) of s^2 + b1 s + b0 with poles -sigma +/- (sigma - lo) sqrt(v) (v >= 0, real)
    or -sigma +/- i (sigma - lo) sqrt(-v) (v < 0, complex), written through d = (sigma-lo)^2 v|v|
    so that it is smooth in v; every pole then decays at least as fast as ``lo``."""
    sigma = math.exp(log_sigma)
    d = (sigma - lo) ** 2 * v * abs(v)
    return 2.0 * sigma, sigma * sigma - d


def _den_from_theta(theta: np.ndarray, n: int, lo: float) -> np.ndarray:
    """A monic stable denominator from its parameters (normalised time).

    n = 1: (s + e^t0); n = 2: the quadratic of :func:`_quad_from_theta` (t0 = log sigma,
    t1 = v); n = 3: (s + e^t0) times that quadratic (t1, t2). With t0, log sigma in
    [log lo, log hi] and v in [-hi/lo, 1] this covers every real polynomial of degree <= 3 whose
    roots have real parts in [-2 hi, -lo], and nothing unstable.
    """
    if n == 1:
        return np.array([1.0, math.exp(theta[0])])
    if n == 2:
        b1, b0 = _quad_from_theta(theta[0], theta[1], lo)
        return np.array([1.0, b1, b0])
    a = math.exp(theta[0])
    b1, b0 = _quad_from_theta(theta[1], theta[2], lo)
    return np.array([1.0, a + b1, a * b1 + b0, a * b0])


def _theta_from_den(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Inverse of :func:`_den_from_theta`; roots outside [-2 hi, -lo] (unstable ones reflected
    into the left half plane first) are moved onto the nearest admissible value."""
    a = np.asarray(a, float) / a[0]
    n = a.size - 1
    r = np.roots(a)
    mags = np.clip(np.abs(np.real(r)), lo * (1 + 1e-9), hi)  # decay rates, reflected
    r = -mags + 1j * np.imag(r)

    def quad(pair: np.ndarray) -> list[float]:
        if np.all(np.abs(np.imag(pair)) < 1e-12 * np.abs(pair)):
            m1, m2 = np.sort(-np.real(pair))
            sigma = 0.5 * (m1 + m2)
            v = (0.5 * (m2 - m1)) / max(sigma - lo, 1e-300)
        else:
            sigma = float(-np.real(pair[0]))
            v = -abs(float(np.imag(pair[0]))) / max(sigma - lo, 1e-300)
        return [math.log(sigma), float(np.clip(v, -hi / lo, 1.0))]

    if n == 1:
        return np.array([math.log(mags[0])])
    if n == 2:
        return np.array(quad(r))
    i = int(np.argmin(np.abs(np.imag(r))))
    return np.array([math.log(float(-np.real(r[i]))), *quad(np.delete(r, i))])


# ----------------------------------------------------------------------------- the fit


class _Problem:
    """Variable-projection output-error problem for one output and one model order."""

    def __init__(self, design: _Design, order: int, nz: int, active: list[int], shared: bool,
                 tau: float | None, tau_bounds: tuple[float, float],
                 dc_gains: np.ndarray | None, lo: float, hi: float) -> None:
        self.d, self.n, self.nz = design, order, nz
        self.lo, self.hi = lo, hi  # admissible pole decay rates (normalised time)
        self.active, self.shared = active, shared
        self.tau_fixed = tau
        self.tau_bounds = tau_bounds
        self.dc = dc_gains
        self.n_den = 1 if shared else len(active)
        self._cache: tuple[bytes, Any] | None = None

    #: numerator columns up to which the linear step uses a QR (more: the normal equations)
    qr_max_columns = 48

    # parameter vector: [theta of each denominator ..., tau?]
    def unpack(self, p: np.ndarray) -> tuple[list[np.ndarray], float]:
        n = self.n
        dens = [_den_from_theta(p[i * n:(i + 1) * n], n, self.lo) for i in range(self.n_den)]
        tau = self.tau_fixed if self.tau_fixed is not None else float(p[self.n_den * n])
        return dens, tau

    def blocks(self, dens: list[np.ndarray], tau: float, which: int | None = None
               ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Free columns and fixed part per active input (the DC constraint moves b_0 left)."""
        frees, fixed = [], []
        shared_resp = self.d.responses(dens[0], self.nz, tau) if self.shared else None
        for k, j in enumerate(self.active):
            a = dens[0] if self.shared else dens[k]
            if which is not None and not self.shared and k != which:
                frees.append(None)
                fixed.append(None)
                continue
            resp = shared_resp if self.shared else self.d.responses(a, self.nz, tau)
            cols = self.d.apply(j, resp)
            if self.dc is None:
                frees.append(cols)
                fixed.append(np.zeros(self.d.n_rows))
            else:
                fixed.append(cols[:, 0] * (self.dc[j] * a[-1]))
                frees.append(cols[:, 1:])
        return frees, fixed

    def solve(self, p: np.ndarray) -> dict[str, Any]:
        key = p.tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        dens, tau = self.unpack(p)
        frees, fixed = self.blocks(dens, tau)
        target = self.d.y - np.sum(fixed, axis=0)
        phi = np.hstack(frees) if frees and frees[0].shape[1] else np.zeros((self.d.n_rows, 0))
        if phi.shape[1]:
            scale = np.linalg.norm(phi, axis=0)
            scale[scale == 0] = 1.0
            phis = phi / scale
            if phis.shape[1] <= self.qr_max_columns:
                # thin QR then the SVD of the small R (a tall SVD is slow with threaded
                # BLAS); singular directions below 1e-10 are dropped (minimum-norm numerators)
                q, r = np.linalg.qr(phis)
                ur, sv, vt = np.linalg.svd(r)
                keep = sv > sv[0] * 1e-10 if sv.size and sv[0] > 0 else np.zeros(sv.size, bool)
                u, sv, vt = q @ ur[:, keep], sv[keep], vt[keep]
                coef = (vt.T @ ((u.T @ target) / sv)) / scale

                def project(dm: np.ndarray, u: np.ndarray = u) -> np.ndarray:
                    return u @ (u.T @ dm)
            else:
                # many numerators (a basis of features): the QR of the tall matrix dominates,
                # so solve the normal equations by an eigendecomposition of the small Gram
                # matrix; directions below 1e-7 of the largest singular value are dropped
                lam, vec = np.linalg.eigh(phis.T @ phis)
                keep = lam > max(float(lam[-1]), 0.0) * 1e-14
                vec, inv = vec[:, keep], 1.0 / lam[keep]
                coef = (vec @ (inv * (vec.T @ (phis.T @ target)))) / scale

                def project(dm: np.ndarray, vec: np.ndarray = vec, inv: np.ndarray = inv,
                            phis: np.ndarray = phis) -> np.ndarray:
                    return phis @ (vec @ (inv * (vec.T @ (phis.T @ dm))))
            resid = target - phi @ coef
        else:
            coef = np.zeros(0)
            resid = target

            def project(dm: np.ndarray) -> np.ndarray:
                return np.zeros_like(dm)
        out = {"dens": dens, "tau": tau, "coef": coef, "resid": resid, "project": project,
               "frees": frees, "fixed": fixed}
        self._cache = (key, out)
        return out

    def fun(self, p: np.ndarray) -> np.ndarray:
        return self.solve(p)["resid"]

    def jac(self, p: np.ndarray) -> np.ndarray:
        """Kaufman's variable-projection Jacobian, d(model)/dp by forward differences."""
        base = self.solve(p)
        coef, project = base["coef"], base["project"]
        widths = [f.shape[1] for f in base["frees"]]
        starts = np.concatenate([[0], np.cumsum(widths)])
        model0 = self._model(base["frees"], base["fixed"], coef, starts, range(len(widths)))
        cols = []
        for i in range(p.size):
            h = 1e-6 * max(1.0, abs(p[i])) if i < self.n_den * self.n else 1e-6
            q = p.copy()
            q[i] += h
            dens, tau = self.unpack(q)
            if i < self.n_den * self.n and not self.shared:
                k = i // self.n
                frees, fixed = self.blocks(dens, tau, which=k)
                dm = (frees[k] @ coef[starts[k]:starts[k + 1]] + fixed[k]
                      - base["frees"][k] @ coef[starts[k]:starts[k + 1]] - base["fixed"][k])
            else:
                frees, fixed = self.blocks(dens, tau)
                dm = self._model(frees, fixed, coef, starts, range(len(widths))) - model0
            dm = dm / h
            cols.append(-(dm - project(dm)))
        return np.column_stack(cols)

    @staticmethod
    def _model(frees, fixed, coef, starts, ks) -> np.ndarray:
        total = 0.0
        for k in ks:
            total = total + frees[k] @ coef[starts[k]:starts[k + 1]] + fixed[k]
        return total

    def theta(self, a: np.ndarray) -> np.ndarray:
        return _theta_from_den(a, self.lo, self.hi)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Parameter bounds: decay rates in [lo, hi] (see :func:`_den_from_theta`)."""
        lo, hi = math.log(self.lo), math.log(self.hi)
        quad = ([lo, -self.hi / self.lo], [hi, 1.0])
        if self.n == 1:
            one = ([lo], [hi])
        elif self.n == 2:
            one = quad
        else:
            one = ([lo, *quad[0]], [hi, *quad[1]])
        lb = np.tile(one[0], self.n_den)
        ub = np.tile(one[1], self.n_den)
        if self.tau_fixed is None:
            lb = np.append(lb, self.tau_bounds[0])
            ub = np.append(ub, self.tau_bounds[1])
        return lb, ub

    def refine(self, p0: np.ndarray, max_nfev: int) -> np.ndarray:
        from scipy.optimize import least_squares

        lb, ub = self.bounds()
        eps = 1e-9 * (ub - lb)
        p0 = np.clip(p0, lb + eps, ub - eps)
        res = least_squares(self.fun, p0, jac=self.jac, bounds=(lb, ub), method="trf",
                            x_scale="jac", ftol=1e-10, xtol=1e-10, gtol=1e-10,
                            max_nfev=max_nfev)
        return res.x

    def cost(self, p: np.ndarray) -> float:
        return float(np.sum(self.solve(p)["resid"] ** 2))


class _StructuredProblem(_Problem):
    """:class:`_Problem` for a shared denominator on a fully compressed design, without
    forming the (n_inputs x lags) x (n_inputs x (nz+1)) regression matrix.

    Lag k of a compressed group has rows ``W_k`` (n x n) times the input vector, and with one
    denominator every input's columns there are ``W_k[:, j] st_k'`` (``st_k`` the nz+1 basis
    step responses at lag k). So the Gram matrix of the numerator least squares is
    ``sum_k Q_k[j, j'] st_k st_k'`` with ``Q_k = W_k' W_k``, its right-hand side
    ``sum_k (W_k' z_k)[j] st_k``, and the model at lag k is ``W_k (B st_k)``: every product
    costs lags x n^2 instead of lags x n^3 (n^2 (nz+1)^2), the same minimiser and residual
    as the normal-equations path of :meth:`_Problem.solve`. Used when there are more
    numerator columns than :attr:`_Problem.qr_max_columns` (e.g. the features of a basis)."""

    def __init__(self, design: _CompressedDesign, *args: Any) -> None:
        super().__init__(design, *args)
        act = np.asarray(self.active)
        self._groups = []
        for (_dt, _kmax, w), z in zip(design.groups, self._targets(design), strict=True):
            wa = w[:, :, act]                                   # (k, r, a)
            q = np.swapaxes(wa, 1, 2) @ wa                       # Q_k on the active inputs
            rz = (z[:, None, :] @ wa)[:, 0, :]                  # W_k' z_k
            self._groups.append((wa, q, rz, z))

    @staticmethod
    def _targets(design: _CompressedDesign) -> list[np.ndarray]:
        out, start = [], 0
        for _dt, kmax, w in design.groups:
            size = kmax * w.shape[1]
            out.append(design.y[start:start + size].reshape(kmax, w.shape[1]))
            start += size
        return out

    def _states(self, p: np.ndarray) -> tuple[list[np.ndarray], float, list[np.ndarray]]:
        dens, tau = self.unpack(p)
        return dens, tau, self.d.responses(dens[0], self.nz, tau)

    def _apply(self, sts: list[np.ndarray], coef: np.ndarray) -> np.ndarray:
        """phi @ coef, in the compressed rows."""
        b = coef.reshape(len(self.active), self.nz + 1)
        return np.concatenate([(wa @ (st @ b.T)[:, :, None]).ravel()
                               for (wa, _q, _rz, _z), st in zip(self._groups, sts,
                                                                strict=True)])

    def _adjoint(self, sts: list[np.ndarray], v: np.ndarray) -> np.ndarray:
        """phi' @ v for v in the compressed rows."""
        out = np.zeros((len(self.active), self.nz + 1))
        start = 0
        for (wa, _q, _rz, _z), st in zip(self._groups, sts, strict=True):
            size = wa.shape[0] * wa.shape[1]
            vk = v[start:start + size].reshape(wa.shape[0], wa.shape[1])
            out += (vk[:, None, :] @ wa)[:, 0, :].T @ st
            start += size
        return out.ravel()

    def solve(self, p: np.ndarray) -> dict[str, Any]:
        key = p.tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        dens, tau, sts = self._states(p)
        a, m = len(self.active), self.nz + 1
        gram = np.zeros((a * m, a * m))
        rhs = np.zeros(a * m)
        for (_wa, q, rz, _z), st in zip(self._groups, sts, strict=True):
            ss = (st[:, :, None] * st[:, None, :]).reshape(st.shape[0], m * m)
            g4 = (q.reshape(q.shape[0], a * a).T @ ss).reshape(a, a, m, m)
            gram += g4.transpose(0, 2, 1, 3).reshape(a * m, a * m)
            rhs += (rz.T @ st).ravel()
        scale = np.sqrt(np.maximum(np.diag(gram), 0.0))
        scale[scale == 0] = 1.0
        lam, vec = np.linalg.eigh(gram / np.outer(scale, scale))
        keep = lam > max(float(lam[-1]), 0.0) * 1e-14
        vec, inv = vec[:, keep], 1.0 / lam[keep]
        coef = (vec @ (inv * (vec.T @ (rhs / scale)))) / scale
        resid = self.d.y - self._apply(sts, coef)

        def project(dm: np.ndarray) -> np.ndarray:
            x = self._adjoint(sts, dm) / scale
            return self._apply(sts, (vec @ (inv * (vec.T @ x))) / scale)

        out = {"dens": dens, "tau": tau, "coef": coef, "resid": resid, "project": project,
               "states": sts}
        self._cache = (key, out)
        return out

    def jac(self, p: np.ndarray) -> np.ndarray:
        """Kaufman's variable-projection Jacobian, d(model)/dp by forward differences."""
        base = self.solve(p)
        coef, project = base["coef"], base["project"]
        model0 = self._apply(base["states"], coef)
        cols = []
        for i in range(p.size):
            h = 1e-6 * max(1.0, abs(p[i])) if i < self.n_den * self.n else 1e-6
            q = p.copy()
            q[i] += h
            dm = (self._apply(self._states(q)[2], coef) - model0) / h
            cols.append(-(dm - project(dm)))
        return np.column_stack(cols)


def _problem(design: Any, order: int, nz: int, active: list[int], shared: bool,
             tau: float | None, tau_bounds: tuple[float, float], dc: np.ndarray | None,
             lo: float, hi: float) -> _Problem:
    """The problem for a design: :class:`_StructuredProblem` where it applies and pays."""
    if (shared and dc is None and isinstance(design, _CompressedDesign) and design.raw is None
            and design.groups and len(active) * (nz + 1) > _Problem.qr_max_columns):
        return _StructuredProblem(design, order, nz, active, shared, tau, tau_bounds, dc,
                                  lo, hi)
    return _Problem(design, order, nz, active, shared, tau, tau_bounds, dc, lo, hi)


def _scan_poles(order: int, lo: float, hi: float, count: int) -> list[np.ndarray]:
    """Starting denominators: real poles spread around a scanned characteristic rate."""
    starts = []
    for w in np.geomspace(lo * 3, hi / 3, count):
        poles = w * np.array([1.0, 3.0, 9.0][:order])
        starts.append(np.real(np.poly(-poles)))
    return starts


def _srivc(design: _Design, problem: _Problem, p0: np.ndarray, tau: float,
           iterations: int = 5) -> np.ndarray | None:
    """Simplified refined instrumental variable (SRIVC, Young & Jakeman 1980), common denominator.

    With the prefilter 1/A_hat(s) the model A(s) y = sum_j B_j(s) u_j is linear in (a, b):
    y_f^(n) = -sum_{i<n} a_i y_f^(i) + sum_j sum_i b_ji u_jf^(i). Filtered inputs are exact (step
    superposition); the filtered measured output is simulated with first-order hold. The
    instruments replace y_f by the filtered noise-free auxiliary output B_hat/A_hat u, and each
    iteration updates (A_hat, B_hat). Starts from the denominator in ``p0`` with its optimal
    numerator; returns the denominator (normalised time), or None if the iteration breaks down.
    """
    n, nz, active = problem.n, problem.nz, problem.active
    sol = problem.solve(p0)
    a, b = sol["dens"][0], sol["coef"]
    for _ in range(iterations):
        resp = design.responses(a, n, tau)  # s^i/A_hat(s) on unit steps, i = 0..n
        reg_u = np.hstack([design.apply(j, resp)[:, : nz + 1] for j in active])
        yf = _filter_output(design, a)  # s^i/A_hat(s) y, i = 0..n
        # filtered auxiliary output: s^i B_j / A_hat^2 u_j
        prod = np.polymul(a, a)
        resp2 = design.responses(prod, 2 * n, tau)
        xf = np.zeros((design.n_rows, n + 1))
        for k, j in enumerate(active):
            cols = design.apply(j, resp2)
            bk = b[k * (nz + 1):(k + 1) * (nz + 1)]
            for i in range(n + 1):
                xf[:, i] += cols[:, i: i + nz + 1] @ bk
        phi = np.hstack([-yf[:, :n], reg_u])
        zeta = np.hstack([-xf[:, :n], reg_u])
        scale = np.linalg.norm(phi, axis=0)
        scale[scale == 0] = 1.0
        try:
            sol_iv = np.linalg.solve((zeta / scale).T @ (phi / scale), (zeta / scale).T @ yf[:, n])
        except np.linalg.LinAlgError:
            return None
        sol_iv = sol_iv / scale
        if not np.all(np.isfinite(sol_iv)):
            return None
        a_next = _den_from_theta(problem.theta(np.concatenate([[1.0], sol_iv[:n][::-1]])), n,
                                 problem.lo)
        b = sol_iv[n:]
        done = np.allclose(a_next, a, rtol=1e-7)
        a = a_next
        if done:
            break
    return a


def _filter_output(design: _Design, a: np.ndarray) -> np.ndarray:
    """s^i/A(s) applied to the measured deviations, i = 0..n, each segment from rest.

    Exact for a signal linear between samples (first-order hold), per segment; segments of one
    lag grid are simulated together.
    """
    from scipy.linalg import expm

    n = a.size - 1
    am = _augmented(a)[:n, :n]
    bm = np.zeros(n)
    bm[n - 1] = 1.0
    out = np.zeros((design.n_rows, n + 1))
    for rows, dts in design.segment_rows():
        # FOH: x+ = Ad x + G0 y_k + G1 (y_{k+1} - y_k) / h from the augmented exponential
        m = np.zeros((n + 2, n + 2))
        m[:n, :n] = am
        m[:n, n] = bm
        m[n, n + 1] = 1.0
        y = design.y[rows]  # (n_seg, k) padded with the last value
        x = np.zeros((y.shape[0], n))
        states = np.zeros((y.shape[0], y.shape[1], n))
        hs, which = np.unique(dts, return_inverse=True)
        es = expm(m[None] * hs[:, None, None])
        for k in range(y.shape[1] - 1):
            e = es[which[k]]
            ad, g0, g1 = e[:n, :n], e[:n, n], e[:n, n + 1] / hs[which[k]]
            x = x @ ad.T + np.outer(y[:, k], g0) + np.outer(y[:, k + 1] - y[:, k], g1)
            states[:, k + 1] = x
        valid = rows >= 0
        out[rows[valid], :n] = states[valid]
    out[:, n] = design.y - out[:, :n] @ a[:0:-1]
    return out


def _unsettled(b: list[float], a: list[float], t_end: float) -> bool:
    """True if G = b/a has a pole at the slowest admissible rate 3/t_end and its unit-step
    response is still more than 2 % of its peak away from its final value at ``t_end`` (a
    spare pole cancelled by a zero does not count)."""
    at_bound = np.abs(np.real(np.roots(a))) <= (3.0 / t_end) * (1 + 1e-3)
    if not any(b) or not np.any(at_bound):
        return False
    bb, aa = np.asarray(b, float), np.asarray(a, float)
    times = np.linspace(0.0, t_end, 201)
    resp = _states_at(aa, bb.size - 1, times) @ bb[::-1]
    peak = float(np.max(np.abs(resp)))
    return bool(peak > 0 and abs(resp[-1] - bb[-1] / aa[-1]) > 0.02 * peak)


def _check_segments(segments: Any, what: str) -> list[Segment]:
    if segments is None:
        raise InputError(f"{what}: no segments")
    segs = list(segments)
    if not segs:
        raise InputError(f"{what}: no segments (empty list)")
    for s in segs:
        if not isinstance(s, Segment):
            raise InputError(f"{what}: expected Segment objects, got {type(s).__name__}")
    n_in = segs[0].n_inputs
    for s in segs:
        if s.n_inputs != n_in:
            raise InputError(
                f"{what}: {s.name} has {s.n_inputs} input columns, {segs[0].name} has {n_in}"
            )
    return segs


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
    pole-zero pair near the origin from extrapolating an arbitrary DC gain. Raises InputError
    on bad input.
    """
    with _single_thread_blas():
        return _fit_miso(segments, order, n_zeros, delay, max_delay, denominator, dc_gains,
                         max_condition, max_time_constant, input_names, output_name, max_nfev,
                         warn)


def _fit_miso(segments, order, n_zeros, delay, max_delay, denominator, dc_gains, max_condition,
              max_time_constant, input_names, output_name, max_nfev, warn) -> MisoTF:
    segs = _check_segments(segments, "fit_miso")
    n_in = segs[0].n_inputs
    if order not in ORDERS:
        raise InputError(f"fit_miso: field 'order' must be 1, 2 or 3, got {order!r}")
    nz = order - 1 if n_zeros is None else int(n_zeros)
    if not 0 <= nz <= order:
        raise InputError(f"fit_miso: field 'n_zeros' must be in 0..{order}, got {n_zeros!r}")
    if denominator not in ("auto", "separate", "shared"):
        raise InputError(
            f"fit_miso: field 'denominator' must be auto, separate or shared, got {denominator!r}"
        )
    names = [f"u{j + 1}" for j in range(n_in)] if input_names is None else list(input_names)
    if len(names) != n_in:
        raise InputError(f"fit_miso: {len(names)} input names for {n_in} input columns")
    durations = np.array([s.t[-1] - s.t_step for s in segs])
    dts = np.array([np.median(np.diff(s.t)) for s in segs])
    dt_min, dur_max = float(dts.min()), float(durations.max())
    unit = math.sqrt(dt_min * dur_max)  # internal time unit: keeps coefficients O(1)
    if delay == "estimate":
        tau_max = 0.25 * float(np.median(durations)) if max_delay is None else float(max_delay)
        if not math.isfinite(tau_max) or tau_max < 0:
            raise InputError(f"fit_miso: field 'max_delay' must be >= 0, got {max_delay!r}")
        tau_fixed = None
    else:
        try:
            tau_fixed = float(delay)
        except (TypeError, ValueError):
            raise InputError(
                f"fit_miso: field 'delay' must be 'estimate' or seconds, got {delay!r}"
            ) from None
        if not math.isfinite(tau_fixed) or tau_fixed < 0:
            raise InputError(f"fit_miso: field 'delay' must be >= 0 s, got {delay!r}")
        tau_max = tau_fixed
    dc = None
    if dc_gains is not None:
        dc = _as_array(dc_gains, "fit_miso: field 'dc_gains'", ndim=1)
        if dc.size != n_in:
            raise InputError(f"fit_miso: field 'dc_gains' has {dc.size} values for {n_in} inputs")

    design = _Design(segs, n_in, unit)
    notes: list[str] = []
    incr = design.increments
    moved = np.any(incr != 0, axis=0) if incr.size else np.zeros(n_in, bool)
    active = [j for j in range(n_in) if moved[j]]
    for j in range(n_in):
        if not moved[j]:
            notes.append(f"input {names[j]} never changes in the segments: its G is not "
                         "identified (set to 0)")
    if not active:
        raise InputError("fit_miso: no input changes in any segment: nothing to identify")
    shared = denominator == "shared" or len(active) == 1
    if len(active) > 1:
        sub = incr[:, active]
        sub = sub / np.maximum(np.sqrt(np.mean(sub**2, axis=0)), 1e-300)
        sv = np.linalg.svd(sub, compute_uv=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > sv[0] * 1e-12 and sub.shape[0] >= len(active) \
            else math.inf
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

    try:
        t_max = float(np.median(durations)) / 3 if max_time_constant is None \
            else float(max_time_constant)
    except (TypeError, ValueError):
        t_max = math.nan
    if not (math.isfinite(t_max) and t_max > 0):
        raise InputError(
            f"fit_miso: field 'max_time_constant' must be > 0 s, got {max_time_constant!r}"
        )
    lo = unit / t_max  # slowest admissible decay rate (normalised time)
    hi = max(10.0 * unit / dt_min, 10 * lo)  # fastest: time constant dt/10
    tau_b = (0.0, tau_max / unit)
    tau_n = None if tau_fixed is None else tau_fixed / unit

    # 1. common-denominator initialisation: scan rates (and delays), SRIVC, OE refinement
    packed = _CompressedDesign(segs, n_in, unit)  # same minimiser, far fewer residual rows
    common = _problem(packed, order, nz, active, True, tau_n, tau_b, dc, lo, hi)
    delays = [tau_n] if tau_n is not None else list(np.linspace(0.0, tau_b[1], 5))
    best_p, best_c = None, math.inf
    for d0 in delays:
        for a0 in _scan_poles(order, lo, hi, 8):
            p = common.theta(a0)
            if tau_n is None:
                p = np.append(p, d0)
            c = common.cost(p)
            if c < best_c:
                best_p, best_c = p, c
    candidates = [best_p]
    tau0 = tau_n if tau_n is not None else float(best_p[-1])
    if dc is None:
        # SRIVC on at most 120 evenly spread segments: an initialisation need not use them all
        sub = segs if len(segs) <= 120 else [segs[i] for i in
                                             np.linspace(0, len(segs) - 1, 120).astype(int)]
        sub_design = design if sub is segs else _Design(sub, n_in, unit)
        sub_problem = _problem(_CompressedDesign(sub, n_in, unit), order, nz, active, True,
                               tau_n, tau_b, dc, lo, hi) if sub is not segs else common
        a_iv = _srivc(sub_design, sub_problem, best_p, tau0)
        if a_iv is not None:
            p_iv = common.theta(a_iv)
            if tau_n is None:
                p_iv = np.append(p_iv, tau0)
            candidates.append(p_iv)
    refined = [common.refine(p, max_nfev) for p in candidates]
    p_common = min(refined, key=common.cost)
    final, p_final = common, p_common

    # 2. MATLAB's MISO structure: a denominator per input, started from the common one
    if not shared:
        sep = _Problem(packed, order, nz, active, False, tau_n, tau_b, dc, lo, hi)
        p_sep0 = np.tile(p_common[:order], len(active))
        if tau_n is None:
            p_sep0 = np.append(p_sep0, p_common[-1])
        p_sep = sep.refine(p_sep0, max_nfev * 2)
        if sep.cost(p_sep) <= common.cost(p_common):
            final, p_final = sep, p_sep

    # the numerators and the residual on the raw samples (same least-squares solution)
    sol = _Problem(design, order, nz, active, final.shared, tau_n, tau_b, dc, lo, hi
                   ).solve(p_final)
    dens_n, tau = sol["dens"], sol["tau"]
    nums: list[list[float]] = []
    dens: list[list[float]] = []
    widths = [f.shape[1] for f in sol["frees"]]
    starts = np.concatenate([[0], np.cumsum(widths)])
    k_of = {j: k for k, j in enumerate(active)}
    for j in range(n_in):
        if j not in k_of:
            nums.append([0.0])  # not identified: zero gain over the output's first denominator
            a_ref = dens_n[0] / unit ** np.arange(order + 1)
            dens.append([float(v) for v in a_ref])
            continue
        k = k_of[j]
        a_n = dens_n[0] if final.shared else dens_n[k]
        b_low = sol["coef"][starts[k]:starts[k + 1]]
        if dc is not None:
            b_low = np.concatenate([[dc[j] * a_n[-1]], b_low])
        # back to physical time: a_i = a'_i / T^(n-i), b_i = b'_i T^(i-n)
        powers = np.arange(order + 1)  # highest first: power order - idx
        a_phys = a_n / unit ** powers
        b_phys = b_low * unit ** (np.arange(nz + 1) - order)
        nums.append([float(v) for v in b_phys[::-1]])
        dens.append([float(v) for v in a_phys])
    slow = [j for j in range(n_in) if j in k_of and _unsettled(nums[j], dens[j], 3 * t_max)]
    if slow:
        notes.append(f"G for {', '.join(names[j] for j in slow)} has a pole at the slowest "
                     f"admissible rate (time constant {t_max:.3g} s) and has not settled by "
                     f"{3 * t_max:.3g} s (the median record): the model order may be too low "
                     "for the data, or the records too short to settle (then pass a larger "
                     "max_time_constant)")
    yhat = design.y - sol["resid"]
    model = MisoTF(
        numerators=nums,
        denominators=dens,
        delay=float(tau * unit),
        fit_percent=fit_percent(design.y, yhat),
        order=order,
        n_zeros=nz,
        shared_denominator=bool(final.shared and len(active) > 1),
        identified=[j in k_of for j in range(n_in)],
        input_names=names,
        output_name=output_name,
        n_segments=len(segs),
        n_samples=design.n_rows,
        rmse=float(np.sqrt(np.mean(sol["resid"] ** 2))),
        notes=notes,
    )
    if warn:
        for note in notes:
            warnings.warn(f"{output_name or 'output'}: {note}", TfestWarning, stacklevel=3)
    return model


def select_order(
    segments_train: Sequence[Segment],
    segments_val: Sequence[Segment],
    orders: Sequence[int] = ORDERS,
    *,
    tolerance: float = 0.05,
    **fit_kwargs: Any,
) -> tuple[MisoTF, dict[int, float]]:
    """Fit each order on ``segments_train``, score it on ``segments_val`` (pooled fit percent).

    Returns the chosen model (fitted on the training segments) and ``{order: val_fit}``. The
    chosen order is the lowest whose validation misfit ``100 - fit`` is within a fraction
    ``tolerance`` of the best order's (parsimony: a higher order that only matches a lower one,
    or improves it by less than 5 % of the remaining error, is not preferred).
    ``fit_kwargs`` go to :func:`fit_miso`.
    """
    train = _check_segments(segments_train, "select_order (train)")
    val = _check_segments(segments_val, "select_order (validation)")
    if train[0].n_inputs != val[0].n_inputs:
        raise InputError("select_order: training and validation segments differ in inputs")
    orders = list(orders)
    if not orders or any(o not in ORDERS for o in orders):
        raise InputError(f"select_order: field 'orders' must be a subset of 1, 2, 3: {orders}")
    models: dict[int, MisoTF] = {}
    scores: dict[int, float] = {}
    warn = bool(fit_kwargs.pop("warn", True))
    for o in sorted(set(orders)):
        models[o] = fit_miso(train, o, warn=False, **fit_kwargs)
        scores[o] = models[o].evaluate(val)
    if not (math.isfinite(tolerance) and tolerance >= 0):
        raise InputError(f"select_order: field 'tolerance' must be >= 0, got {tolerance!r}")
    best_misfit = 100.0 - max(scores.values())
    chosen = min(o for o, f in scores.items()
                 if 100.0 - f <= (1.0 + tolerance) * best_misfit + 1e-9)
    model = models[chosen]
    if warn:  # only the chosen model's caveats
        for note in model.notes:
            warnings.warn(f"{model.output_name or 'output'}: {note}", TfestWarning, stacklevel=2)
    return model, scores


def segments_from_transients(
    frame: Any,
    output_column: str,
    input_columns: Sequence[str],
    *,
    where: str = "transients",
    baseline_s: float = 0.0,
) -> list[Segment]:
    """Build one :class:`Segment` per trial step from a ``scp.transients/1`` table.

    Rows are grouped by the step keys present among ``trial_id, pass_id, step`` and sorted by
    ``t_s``; ``u`` is the commanded set-point columns ``input_columns`` (e.g. ``p1_kpa``),
    ``u0`` the previous set-point ``<column>_prev`` of the first row, ``y`` the output column.
    ``t_s`` is the time since the step's command, so the step happens at ``t_step = 0`` (the
    first tracker sample normally comes one period later). Samples before the command
    (``t_s < 0``), if any, are given the previous set-point. The rest output ``y0`` is the
    first sample, or the mean of the samples with ``t_s <= baseline_s`` (choose it below the
    dead time to average out tracker noise). Angle outputs (``*_deg``) are unwrapped along
    each step, so a crossing of +/-180 deg is not a jump.
    """
    if not math.isfinite(baseline_s):
        raise InputError(f"{where}: field 'baseline_s' must be finite, got {baseline_s}")
    cols = list(frame.columns)
    need = ["t_s", output_column, *input_columns, *[f"{c}_prev" for c in input_columns]]
    for c in need:
        if c not in cols:
            raise InputError(f"{where}: missing column '{c}'")
    if not input_columns:
        raise InputError(f"{where}: no input columns given")
    keys = [k for k in ("trial_id", "pass_id", "step") if k in cols]
    if not keys:
        raise InputError(f"{where}: missing column 'trial_id' (no step key to group by)")
    segs: list[Segment] = []
    for key, grp in frame.groupby(keys, sort=True):
        grp = grp.sort_values("t_s")
        label = ", ".join(f"{k}={v}" for k, v in zip(keys, np.atleast_1d(key), strict=True))
        name = f"{where} ({label})"
        if len(grp) < 2:
            continue
        t = grp["t_s"].to_numpy(dtype=float)
        y = grp[output_column].to_numpy(dtype=float, copy=True)
        if output_column.endswith("_deg") and np.all(np.isfinite(y)):
            y = np.unwrap(y, period=360.0)  # an angle crossing +/-180 within the step
        u = grp[list(input_columns)].to_numpy(dtype=float, copy=True)
        u0 = grp[[f"{c}_prev" for c in input_columns]].to_numpy(dtype=float)[0]
        before = t < 0
        u[before] = u0
        early = t <= max(baseline_s, t[0])
        y0 = float(np.mean(y[early])) if np.all(np.isfinite(y[early])) else None
        segs.append(Segment(t=t, u=u, y=y, u0=u0, y0=y0, name=name,
                            t_step=0.0 if t[0] >= 0 else None))
    if not segs:
        raise InputError(f"{where}: no step with at least 2 samples")
    return segs
