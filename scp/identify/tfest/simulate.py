"""Exact simulation kernels: step responses of 1/A(s) and their superposition over segments.

The response of a state ``x' = A x + B u`` to a step of a piecewise-constant input is
``expm(M tau)`` of the augmented matrix ``M = [[A, B], [0, 0]]`` (zero-order-hold exact
discretisation; Astrom & Wittenmark, Computer Controlled Systems, ch. 2). On a uniform
sample grid it is the matrix powers ``E^k`` of ``E = expm(M dt)``, computed once per
evaluation for all segments by repeated squaring; a fractional input delay is one more
``expm``. Off-grid (jittered) samples are evaluated exactly by an eigen- or batched-``expm``
path. Each segment's output is the sum of delayed step responses weighted by its input
increments (a sparse product, :class:`Design`); sweep segments (one step each, uniform grid)
are compressed without approximation (:class:`CompressedDesign`).

These kernels make thousands of tiny LAPACK calls; :func:`single_threaded_blas` runs them with
one BLAS thread. numpy at module level; scipy and threadpoolctl inside functions.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from scp.identify.tfest.segments import Segment

__all__ = ["CompressedDesign", "Design", "filter_output", "grid_states", "scale_den",
           "single_threaded_blas", "states_at"]


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the BLAS libraries (numpy's and scipy's) single-threaded for the duration.

    The fit makes thousands of tiny LAPACK calls (4x4 matrix exponentials) between tall-skinny
    products; after a threaded product OpenBLAS's workers spin and, on a loaded machine, stall
    the tiny calls by whole scheduler slices (measured: expm 8 us -> 3.5 ms). Single-threaded
    is faster here. ``threadpoolctl`` finds every loaded BLAS (OpenBLAS, MKL, BLIS) and
    restores its thread count afterwards; scipy.linalg is imported first so that scipy's own
    OpenBLAS is loaded and limited too.
    """
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS before the limit is taken)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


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


def grid_states(a: np.ndarray, nz: int, dt: float, n_lags: int, tau: float) -> np.ndarray:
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


def states_at(a: np.ndarray, nz: int, times: np.ndarray) -> np.ndarray:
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


class Design:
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
        out += [(g, grid_states(a, nz, g[0], g[1], tau)) for g in self.grids]
        if self.odd is not None:
            out.append(("odd", states_at(a, nz, self.odd[0] - tau)))
        return out

    def apply(self, j: int, resp: list[tuple[Any, np.ndarray]]) -> np.ndarray:
        block = np.zeros((self.n_rows, resp[0][1].shape[1]))
        for g, s in resp[1:]:
            mat = self.odd[1][j] if isinstance(g, str) else g[2][j]
            block += mat @ s
        return block

    def input_block(self, j: int, a: np.ndarray, nz: int, delay_s: float) -> np.ndarray:
        """(rows, nz+1) columns for input j in physical units (a, delay physical)."""
        a_n = scale_den(np.asarray(a, float), self.time_unit)
        cols = self.apply(j, self.responses(a_n, nz, delay_s / self.time_unit))
        # columns are s'^i/A'(s') in normalised time; convert to s^i/A(s): factor T^(i-n)
        n = a_n.size - 1
        return cols * self.time_unit ** (n - np.arange(nz + 1))[None, :]


class CompressedDesign:
    """The same least-squares problem as :class:`Design`, with sweep segments compressed.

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
        self.raw = Design(rest, n_inputs, time_unit) if rest else None
        if self.raw is not None:
            targets.append(self.raw.y)
        self.y = np.concatenate(targets)
        self.n_rows = self.y.size

    def responses(self, a: np.ndarray, nz: int, tau: float) -> list[Any]:
        out: list[Any] = [grid_states(a, nz, g[0], g[1], tau) for g in self.groups]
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


def scale_den(a: np.ndarray, unit: float) -> np.ndarray:
    """A(s) (physical, monic) -> A'(s') with s' = unit * s, monic: a'_i = a_i unit^(n-i)."""
    n = a.size - 1
    return a * unit ** np.arange(n + 1)


def filter_output(design: Design, a: np.ndarray) -> np.ndarray:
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
