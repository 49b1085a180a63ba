"""The solver for every non-affine model: batched projected Gauss-Newton from a table.

Solves the paper's problem (Eq. 7-8 with any smooth map h in place of Eq. 5)

    min_p  || W^(1/2) (h(p) - x*) ||^2     subject to  p_min <= p <= p_max

for many targets at once, using only the model's ``predict`` (h) and ``jacobian`` (dh/dp):
a basis model (x = K phi(p) + c, scp/basis.py) today, any other kind that offers the two
(a Gaussian process) unchanged. NumPy only; every array has a leading axis over
(target, start) rows and no Python loop runs per target.

How starts are chosen (the warm-start table)
    On construction the model is evaluated at ``table_size`` fixed points of a Halton
    sequence over the live box (above each input's dead zone, :meth:`_dead_zones`),
    stretched so that a share of every coordinate lies exactly on its bounds (least-norm
    answers sit on the low end, unreachable ones on the faces of the box). Its images are
    the table. For each target, chunk by chunk (an exact brute-force
    nearest-neighbour search, no tree), the starts are: the entry whose image is nearest
    the target, and the entries of least ||p|| among those whose image is within a small
    and a larger radius of the nearest distance (the radii are multiples of the table's
    own spacing in output space), and the nearest image in each of two interleaved halves
    of the table (stored part by part, each part sorted by norm, so one pass over the
    table finds them all). Building the table takes tens of milliseconds of CPU, about the cost of
    the one-target solve itself (benchmarks/solve_basis.py measures it beside loading it
    from a cache file), so it is built on load and never cached: no stale cache files
    beside models.

Where it is local
    From each start, stage 1 is a projected Levenberg-Marquardt on the squared residual
    (the step -J_F' (J_F J_F' + lambda I)^(-1) r over the inputs not held at a bound, a
    bound held while the gradient pushes outward), and stage 2 the least-norm point of
    {p in box : h(p) = h(p_1)} by Newton steps on the linearised constraint, each the
    exact least-norm solution of J q = J p + (y - h(p)) over the box (a small active set
    with multiplier tests), safeguarded by an exact-penalty merit and a trust region,
    then a nearly undamped Gauss-Newton polish of the points it did not leave within the
    residual tolerance (Newton steps on the constraint mostly do).
    Every start runs stage 1 to a loose stopping test first; only the rows near their
    target's best residual go on to the tight one. Inside both stages the arrays are
    component-major (components first, rows last and contiguous) and hold only the rows
    still iterating. Both are local: the answer is the best of the starts, so "least
    norm" and "closest" hold among the basins the table's starts lead into;
    benchmarks/solve_basis.py measures, on the project's demo quadratic and LHS cubic
    models, how often BasisLSQ or scipy multistart find a smaller residual or norm.
    Extra starts (the nearest image in each of 8 parts of the table) are added for
    targets the first starts do not reach, and one round of "drops" (an input just above
    its dead zone tried at p_min) for least norm across dead zones.

The answer of a target: the smallest stage-1 squared residual r_1^2 over its starts
defines the minimisers (squared residual within r_1^2 (1 + 1e-9) plus (1e-3 reach_tol)^2,
as in :mod:`scp.solve.nonlinear`); among the stage-2 points that are minimisers, the
least-norm one (``mode="least-norm"``), or (``mode="sparse"``) the one with the fewest
energised inputs, found by stage 1 on every support of m inputs, then m + 1, ... (the
others at p_min) while none reaches the minimal residual; ties by norm.

Memory: the iterations allocate and free arrays of megabytes thousands of times a batch;
while a batch of ``HEAP_PAD_MIN`` targets or more is solved the C heap keeps ``HEAP_PAD``
bytes spare (:func:`_heap_padding`), so that memory is not handed back to the kernel and
faulted in afresh each time; the answers do not change.

Deterministic: each row's iterations depend only on its own target and start (stopping
tests are per row, never batch-wide), the starts are fixed, and every operation is row by
row (elementwise NumPy, the small sums over components added in a fixed order by
:func:`_sum0`, no BLAS kernel or SIMD reduction whose rounding depends on the batch size
or layout), so a target gets bit-identical pressures alone or in any batch when the model's
predict and jacobian are row by row too (scp's are). Pressures never leave the bounds
(every step is clipped). Every answer carries the certificate of
:class:`~scp.solve.boxlsq.Solutions`, with the gradient 2 J(p)' W (h(p) - x*).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import sys

import numpy as np

from scp.solve.boxlsq import FREE, LOWER, SOLVER_MODES, UPPER, Solutions, checked_targets

_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79,
           83, 89, 97, 101, 103, 107, 109, 113, 127, 131)
TABLE_SIZE = 4096
LOWER_SHARE, UPPER_SHARE = 0.2, 0.1  # of every table coordinate, exactly on the bound
CHUNK = 8192                         # targets per block
N_PARTS = 2                          # table parts, a nearest start from each
N_EXTRA = 8                          # finer parts, for targets not reached from the others
STAGE2_STARTS = 3                    # stage-1 minimisers (least norm first) stage 2 starts from
RTOL = 1e-14                         # stage 1 converged: a step gains under this share
SCREEN_RTOL = 1e-8                   # ... the looser test every start is first run to
SCREEN_MARGIN = 1e-6                 # ... and how near its best a row goes on to the tight one
LN_STEP = 1e-8                       # stage 2 settled: a step under this share of the box
REJECT_STEP = 1e-9                   # a rejected step under this share of the box: converged
NN_CHUNK = 64                        # targets per nearest-neighbour block (in cache)
HEAP_PAD = 64 << 20                  # bytes the C heap keeps spare while a batch is solved
HEAP_PAD_MIN = 64                    # ... for batches of at least this many targets


@contextlib.contextmanager
def _heap_padding(pad: int = HEAP_PAD):
    """Keep ``pad`` bytes spare at the top of the C heap while inside (glibc's
    ``mallopt(M_TOP_PAD)``), then the default again (``MALLOC_TOP_PAD_`` or 128 KiB).

    The iterations allocate arrays of megabytes and free them again, thousands of times
    a batch; by default glibc gives such memory back to the kernel each time and faults it
    in afresh (zeroed page by page) on the next allocation. With the pad it stays mapped.
    Measured on this project's 2-core machine (16,384 targets, fresh processes): with
    blocks of 8,192 targets, minor page faults 85k -> 35-46k and 3-10 % less CPU a target;
    with blocks of 2,048, about a quarter less CPU. The results are bit-identical (only
    where memory comes from changes). Elsewhere than glibc on Linux, nothing is done."""
    libc = None
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL("libc.so.6")
            libc.mallopt  # noqa: B018 - glibc only
        except (OSError, AttributeError):
            libc = None
    m_top_pad = -2
    if libc is None or not libc.mallopt(m_top_pad, int(pad)):
        yield
        return
    try:
        yield
    finally:
        env = os.environ.get("MALLOC_TOP_PAD_", "")
        libc.mallopt(m_top_pad, int(env) if env.isdigit() else 128 * 1024)


def halton(count: int, dim: int, skip: int = 1) -> np.ndarray:
    """``count`` points of the Halton sequence in [0, 1)^dim, vectorised (radical inverse
    of the indices skip .. skip + count - 1 in the first ``dim`` primes)."""
    if dim > len(_PRIMES):
        raise ValueError(f"at most {len(_PRIMES)} inputs are supported")
    idx = np.arange(skip, skip + count, dtype=np.int64)
    out = np.empty((count, dim))
    for j in range(dim):
        b, k, f = _PRIMES[j], idx.copy(), 1.0
        x = np.zeros(count)
        while np.any(k):
            f /= b
            x += f * (k % b)
            k //= b
        out[:, j] = x
    return out


def _sum0(X: np.ndarray) -> np.ndarray:
    """X[0] + X[1] + ... in that order (a fixed order of additions whatever the layout:
    NumPy's own reductions and einsum sum short contiguous axes in SIMD blocks, and an axis
    is contiguous exactly when a batch has one row)."""
    acc = X[0].copy()
    for k in range(1, X.shape[0]):
        acc += X[k]
    return acc


def _matvec(J: np.ndarray, x: np.ndarray) -> np.ndarray:
    """J x for component-major J (m, n, R), x (n, R): (m, R)."""
    return _sum0(np.moveaxis(J * x[None, :, :], 1, 0))


def _rmatvec(J: np.ndarray, y: np.ndarray) -> np.ndarray:
    """J' y for component-major J (m, n, R), y (m, R): (n, R)."""
    return _sum0(J * y[:, None, :])


def _spd_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve A x = b for a batch of small symmetric positive definite A, component-major
    (m, m, R), b (m, R), by an unrolled Cholesky factorisation (elementwise over the rows,
    no LAPACK call per matrix, and a row's result does not depend on the batch)."""
    m = b.shape[0]
    L: list[list] = [[None] * m for _ in range(m)]
    for j in range(m):
        d = A[j, j].copy()
        for k in range(j):
            d -= L[j][k] * L[j][k]
        L[j][j] = np.sqrt(np.maximum(d, 1e-300))
        for i in range(j + 1, m):
            v = A[i, j].copy()
            for k in range(j):
                v -= L[i][k] * L[j][k]
            L[i][j] = v / L[j][j]
    z: list = [None] * m
    for i in range(m):
        v = b[i].copy()
        for k in range(i):
            v -= L[i][k] * z[k]
        z[i] = v / L[i][i]
    x: list = [None] * m
    for i in range(m - 1, -1, -1):
        v = z[i].copy()
        for k in range(i + 1, m):
            v -= L[k][i] * x[k]
        x[i] = v / L[i][i]
    return np.stack(x)


def _gram(J: np.ndarray, reg: np.ndarray | float) -> np.ndarray:
    """The lower triangle (what :func:`_spd_solve` reads) of J J' + reg * (mean diagonal +
    tiny) I for component-major J (m, n, R): (m, m, R), the upper triangle unset."""
    m = J.shape[0]
    A = np.empty((m, m) + J.shape[2:])
    for i in range(m):
        for j in range(i + 1):
            A[i, j] = _sum0(J[i] * J[j])
    tr = _sum0(A[np.arange(m), np.arange(m)]) / m
    A[np.arange(m), np.arange(m)] += reg * tr + 1e-300
    return A


class GaussNewtonLSQ:
    """The solver for one non-affine model (anything with ``inputs``, ``outputs``,
    ``predict`` and ``jacobian``), bounds (n,), optional output weights (m,).

    Build once per model (it evaluates the warm-start table), then call :meth:`solve` with
    one target (m,) or a batch (N, m)."""

    def __init__(self, model, p_min: np.ndarray, p_max: np.ndarray,
                 weights: np.ndarray | None = None, reach_tol: float = 1e-6,
                 table_size: int = TABLE_SIZE):
        m, n = len(model.outputs), len(model.inputs)
        lo = np.asarray(p_min, dtype=float).reshape(n)
        hi = np.asarray(p_max, dtype=float).reshape(n)
        w = np.ones(m) if weights is None else np.asarray(weights, dtype=float).reshape(m)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
            raise ValueError("bounds must be finite with p_min <= p_max")
        if np.any(w <= 0) or not np.all(np.isfinite(w)):
            raise ValueError("weights must be positive and finite")
        if not reach_tol >= 0:
            raise ValueError("reach_tol must be a non-negative number")
        if table_size < 1:
            raise ValueError("table_size must be positive")
        self.model = model
        self.m, self.n = m, n
        self.lo, self.hi, self.w = lo, hi, w
        self.sqrt_w = np.sqrt(w)
        self.reach_tol = float(reach_tol)
        self.fixed = lo == hi
        self.span = np.where(self.fixed, 1.0, hi - lo)
        self.p_scale = max(1.0, float(np.abs(np.concatenate([lo, hi])).max()))
        self.centre = 0.5 * (lo + hi)
        self._build_table(table_size)

    # ---------------------------------------------------------------- the table
    def _build_table(self, size: int) -> None:
        """Model images of a stretched Halton set over the live box (see the module
        docstring)."""
        self.dead, self.live = self._dead_zones()
        # an energised input is kept at or above its live floor (a step into the dead zone
        # could never come back: the Jacobian column is zero there); one that ends on it
        # goes to p_min (:meth:`_off`)
        self.floor = np.where(self.live > self.lo, self.live, self.lo)
        live = np.minimum(self.dead + 1e-3 * (self.hi - self.lo), self.hi)
        # part-major: the entries of part k (Halton indices k, k + N_EXTRA, ...) contiguous
        order = np.concatenate([np.arange(k, size, N_EXTRA) for k in range(N_EXTRA)])
        self._parts = np.cumsum([0] + [len(range(k, size, N_EXTRA)) for k in range(N_EXTRA)])
        u = halton(size, self.n)[order]
        v = np.clip((u - LOWER_SHARE) / (1.0 - LOWER_SHARE - UPPER_SHARE), 0.0, 1.0)
        P = live + v * (self.hi - live)
        # each part in order of norm: the least-norm entry of a part within a radius is
        # its first one there
        nrm = np.einsum("mn,mn->m", P, P)
        P = P[np.concatenate([a + np.argsort(nrm[a:b], kind="stable")
                              for a, b in zip(self._parts[:-1], self._parts[1:],
                                              strict=True)])]
        Y = self._h(P)
        self.table_p = P
        self.table_y = Y * self.sqrt_w  # weighted images: distances in the solver's metric
        self.table_norm = np.einsum("mn,mn->m", P, P)
        self._table_y32 = np.ascontiguousarray(self.table_y.T, dtype=np.float32)
        self._table_m2y32 = -2.0 * self._table_y32
        self._table_norm32 = self.table_norm.astype(np.float32)
        self.h0 = self._h(self.centre[None, :])[0]
        # the spread of the images (for far targets) and their spacing (for the radii)
        ext = self.table_y.max(axis=0) - self.table_y.min(axis=0)
        self.spread = 1.0 + float(np.abs(ext / self.sqrt_w).max())
        dim = max(1, min(self.m, int(np.sum(ext > 0))))
        vol = float(np.prod(ext[ext > 0])) if np.any(ext > 0) else 1.0
        self.spacing = max((vol / size) ** (1.0 / dim), 1e-12)

    def _dead_zones(self, probes: int = 8, steps: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Per input, the top of the range above p_min over which the model does not move
        at all (a muscle under its threshold), found from ``predict`` alone: at a few
        interior points, the largest p_j for which h is unchanged from p_j = p_min, by
        bisection, and the first p_j found to move, a hair above it (the live floor). A
        Jacobian column is zero in the dead zone, so no Gauss-Newton step can energise
        such an input: the table's starts lie above it (the images are the same), and
        inputs that end on the floor are put back on p_min."""
        n, lo, hi = self.n, self.lo, self.hi
        base = lo + (0.1 + 0.8 * halton(probes, n, skip=probes + 7)) * (hi - lo)
        rows = np.repeat(np.arange(n), probes)  # input j of each probe row
        B = np.tile(base, (n, 1))
        at_lo = B.copy()
        at_lo[np.arange(n * probes), rows] = lo[rows]
        ref = self._h(at_lo)
        tol = 1e-12 * (1.0 + np.abs(ref).max())
        a = lo.copy()        # dead up to here
        b = hi.copy()        # moves by here (or the bound)
        for _ in range(steps):
            mid = 0.5 * (a + b)
            Q = at_lo.copy()
            Q[np.arange(n * probes), rows] = mid[rows]
            same = (np.abs(self._h(Q) - ref) <= tol).all(axis=1)
            dead = np.ones(n, dtype=bool)
            np.logical_and.at(dead, rows, same)
            a, b = np.where(dead, mid, a), np.where(dead, b, mid)
        return np.where(self.fixed, lo, a), np.where(self.fixed, lo, b)

    def _h(self, P: np.ndarray) -> np.ndarray:
        return np.asarray(self.model.predict(P), dtype=float).reshape(P.shape[0], self.m)

    def _jac(self, P: np.ndarray) -> np.ndarray:
        return np.asarray(self.model.jacobian(P), dtype=float).reshape(P.shape[0], self.m,
                                                                       self.n)

    def starts(self, tw: np.ndarray) -> np.ndarray:
        """Table indices of the starts of weighted targets tw (N, m): (N, 3 + N_PARTS +
        N_EXTRA) (see the module docstring). Exact brute force in blocks of targets, in
        float32 (a start needs no more digits), elementwise so that a target's starts never
        depend on the others. The table is stored part by part (N_EXTRA interleaved parts
        of the Halton sequence, each covering the whole box; part k lies in half k mod
        N_PARTS), so one pass finds the nearest entry of every part, and from those the
        nearest of each half and of the whole table."""
        N = tw.shape[0]
        first = 3 + N_PARTS
        out = np.empty((N, first + N_EXTRA), dtype=np.intp)
        M2Y = self._table_m2y32
        nrm = self._table_norm32
        r1, r2 = (2.0 * self.spacing) ** 2, (6.0 * self.spacing) ** 2
        y2 = np.einsum("mk,mk->m", self.table_y, self.table_y).astype(np.float32)
        t32 = tw.astype(np.float32)
        t2 = np.einsum("nk,nk->n", tw, tw)
        live = [k for k in range(N_EXTRA) if self._parts[k + 1] > self._parts[k]]
        half = np.array([k % N_PARTS for k in live])
        for a in range(0, N, NN_CHUNK):
            t = t32[a:a + NN_CHUNK]
            rows = np.arange(len(t))
            # |y|^2 - 2 t.y; |t|^2 is added only to the minimum
            d2 = t[:, 0, None] * M2Y[0]
            d2 += y2
            tmp = np.empty_like(d2)
            for k in range(1, self.m):
                np.multiply(t[:, k, None], M2Y[k], out=tmp)
                d2 += tmp
            at = np.stack([self._parts[k] + d2[:, self._parts[k]:self._parts[k + 1]].argmin(axis=1)
                           for k in live], axis=1)
            val = d2[rows[:, None], at]
            near = at[rows, val.argmin(axis=1)]
            dmin = d2[rows, near]
            out[a:a + NN_CHUNK, 0] = near
            scale = np.maximum(t2[a:a + NN_CHUNK] + dmin, 0.0)  # the nearest distance^2
            for c, r in ((1, r1), (2, r2)):
                thr = (dmin + r + 1e-6 * scale).astype(np.float32)
                within = d2 <= thr[:, None]
                # per part its first entry within (its least norm), then the least of those
                first_in = np.stack([self._parts[k] + within[:, self._parts[k]:self._parts[k + 1]]
                                     .argmax(axis=1) for k in live], axis=1)
                cand = np.where(within[rows[:, None], first_in], nrm[first_in], np.inf)
                out[a:a + NN_CHUNK, c] = first_in[rows, cand.argmin(axis=1)]
            # other points of the solution set: the nearest image in each half
            for h in range(N_PARTS):
                ins = np.flatnonzero(half == h)
                out[a:a + NN_CHUNK, 3 + h] = (near if ins.size == 0 else
                                              at[rows, ins[val[:, ins].argmin(axis=1)]])
            # for targets that stage 1 does not reach: the nearest of every part
            out[a:a + NN_CHUNK, first:] = near[:, None]
            out[a:a + NN_CHUNK, [first + k for k in live]] = at
        return out

    # ---------------------------------------------------------------- public
    def solve(self, targets: np.ndarray, mode: str = "least-norm") -> Solutions:
        """Solve for one target (m,) or a batch (N, m); see the module docstring."""
        if mode not in SOLVER_MODES:
            raise ValueError(f"mode must be one of {SOLVER_MODES}, got {mode!r}")
        t = np.asarray(targets, dtype=float)
        single = t.ndim == 1
        t = checked_targets(t, self.m)
        N = t.shape[0]
        P = np.empty((N, self.n))
        iters = np.zeros(N, dtype=np.int64)
        notes: dict = {}
        pad = _heap_padding() if N >= HEAP_PAD_MIN else contextlib.nullcontext()
        with pad, np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # far targets
            for a in range(0, N, CHUNK):
                P[a:a + CHUNK], iters[a:a + CHUNK] = self._solve_block(t[a:a + CHUNK], mode,
                                                                       notes)
        sol = self._certify(t, P, iters, mode)
        sol.notes.update(notes)
        if single:
            sol.notes["single"] = True
        return sol

    # ---------------------------------------------------------------- the block
    def _solve_block(self, t: np.ndarray, mode: str, notes: dict
                     ) -> tuple[np.ndarray, np.ndarray]:
        N = t.shape[0]
        # a target absurdly far from the workspace: only its direction matters; solve for
        # the point in that direction at 1e7 workspace sizes (as scp.solve.nonlinear does)
        d = t - self.h0
        size = np.abs(d).max(axis=1)
        far = size > 1e7 * self.spread
        if far.any():
            t = t.copy()
            t[far] = self.h0 + d[far] * (1e7 * self.spread / size[far])[:, None]
            notes["far_target"] = notes.get("far_target", 0) + int(far.sum())
        tw = t * self.sqrt_w
        idx = self.starts(tw)
        S = idx.shape[1]
        # duplicate starts of one target are solved once
        dup = np.zeros((N, S), dtype=bool)
        for c in range(1, S):
            dup[:, c] = (idx[:, :c] == idx[:, c, None]).any(axis=1)
        first = 3 + N_PARTS
        row_t, P1, f1, it1 = self._stage1(tw, idx[:, :first], dup[:, :first],
                                          np.arange(N))
        f_best = np.full(N, np.inf)
        np.minimum.at(f_best, row_t, f1)
        # a target not reached: stage 1 also from the extra starts
        more = np.flatnonzero(f_best > self.reach_tol ** 2)
        if more.size:
            rt2, P12, f12, it12 = self._stage1(tw, idx[more, first:], dup[more, first:], more)
            row_t, P1 = np.concatenate([row_t, rt2]), np.concatenate([P1, P12])
            f1, it1 = np.concatenate([f1, f12]), np.concatenate([it1, it12])
            np.minimum.at(f_best, rt2, f12)
        order = np.argsort(row_t, kind="stable")  # rows in target order (ties: first start)
        row_t, P1, f1, it1 = row_t[order], P1[order], f1[order], it1[order]
        # every start ran to the looser test; those near their target's best go on to the
        # tight one (a start far above it is no minimiser: not worth the iterations)
        near = np.flatnonzero((f1 > self.reach_tol ** 2)
                              & (f1 <= f_best[row_t] * (1.0 + SCREEN_MARGIN) + 1e-24))
        if near.size:
            fx = np.broadcast_to(self.fixed, (near.size, self.n))
            Pr, f1[near], itr = self._lm(tw[row_t[near]], P1[near], fx)
            P1[near] = self._off(Pr, fx)
            it1[near] += itr
            np.minimum.at(f_best, row_t[near], f1[near])
        fixed = np.broadcast_to(self.fixed, P1.shape)
        allowed = self._allowed(f_best, t)
        iters = np.zeros(N, dtype=np.int64)
        np.add.at(iters, row_t, it1)
        # stage 2 from the STAGE2_STARTS minimisers of least norm of each target
        # (a minimiser that several starts led to counts once)
        nrm1 = np.where(f1 <= allowed[row_t], np.einsum("rn,rn->r", P1, P1), np.inf)
        order = np.lexsort((nrm1, row_t))
        ro, po = row_t[order], P1[order]
        same = np.zeros(order.size, dtype=bool)
        same[1:] = (ro[1:] == ro[:-1]) & (
            np.abs(po[1:] - po[:-1]) <= 1e-9 * self.span).all(axis=1)
        nrm1[order[same]] = np.inf
        ok = np.isfinite(nrm1[order])
        count = np.cumsum(ok)
        first_of = np.searchsorted(ro, ro, side="left")
        rank = np.empty(row_t.size, dtype=np.intp)
        rank[order] = count - 1 - np.where(first_of > 0, count[first_of - 1], 0)
        rows = np.flatnonzero(np.isfinite(nrm1) & (rank < STAGE2_STARTS))
        P, nrm = self._stage2(tw, row_t[rows], P1[rows], fixed[rows], f_best, allowed, iters)
        # least norm across dead zones: an input just above its dead zone costs about its
        # top squared, at p_min nothing, and on the way down it moves the tip, so stage 2
        # stops there. Try each such input (in the lower quarter of its live range) at
        # p_min, the residual restored by the others, and keep what is smaller.
        floor = self.floor
        band = (P > floor) & (P <= floor + 0.25 * (self.hi - floor)) & ~self.fixed \
            & (floor > self.lo)
        dt, dj = np.nonzero(band)
        if dt.size:
            Pd = P[dt].copy()
            Pd[np.arange(dt.size), dj] = self.lo[dj]
            fx = np.broadcast_to(self.fixed, Pd.shape).copy()
            fx[np.arange(dt.size), dj] = True
            Pd, fd, itd = self._lm(tw[dt], Pd, fx)
            np.add.at(iters, dt, itd)
            ok = np.flatnonzero(fd <= allowed[dt])
            if ok.size:
                Pn, nn = self._stage2(tw, dt[ok], self._off(Pd[ok], fx[ok]), fx[ok], f_best,
                                      allowed, iters)
                better = nn < nrm * (1.0 - 1e-12)
                P[better], nrm[better] = Pn[better], nn[better]
        if mode == "sparse":
            P, it3 = self._sparse(t, tw, P, f_best, allowed)
            iters += it3
        return np.clip(P, self.lo, self.hi), iters

    def _stage1(self, tw: np.ndarray, idx: np.ndarray, dup: np.ndarray, targets: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Stage 1 from the table entries idx (len(targets), k) of the given targets, the
        duplicates left out: rows' targets, points, squared residuals, evaluations."""
        keep = ~dup.reshape(-1)
        row_t = np.repeat(targets, idx.shape[1])[keep]
        P0 = self.table_p[idx.reshape(-1)[keep]]
        fixed = np.broadcast_to(self.fixed, P0.shape)
        P1, f1, it1 = self._lm(tw[row_t], P0, fixed, rtol=SCREEN_RTOL, reached=1e-2)
        return row_t, self._off(P1, fixed), f1, it1

    def _stage2(self, tw: np.ndarray, row_t: np.ndarray, P1: np.ndarray, fixed: np.ndarray,
                f_best: np.ndarray, allowed: np.ndarray, iters: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """Stage 2 from minimisers P1 (rows of targets row_t), then per target the least
        norm point among the rows' stage-1 and stage-2 points that are minimisers: (N, n)
        and its squared norm (inf, and p_min, for a target with no row)."""
        N = tw.shape[0]
        # the least-norm point on h(p) = y, y the target when it is reached, else the
        # minimiser's image
        y = tw[row_t].copy()
        unreached = f_best[row_t] > self.reach_tol ** 2
        y[unreached] = self._h(P1[unreached]) * self.sqrt_w
        P2, it2, f2 = self._least_norm(tw[row_t], y, P1, fixed, allowed[row_t])
        # polish (Gauss-Newton steps, nearly undamped: the minimal move that brings the
        # residual to rounding level) the rows stage 2 did not leave within ``allowed``
        # (Newton steps on the constraint mostly do: there a polish only re-evaluates)
        pol = np.flatnonzero(~(f2 <= allowed[row_t]))
        it3 = np.zeros(row_t.size, dtype=np.int64)
        if pol.size:
            P2[pol], f2[pol], it3[pol] = self._lm(tw[row_t[pol]], P2[pol], fixed[pol],
                                                  max_iter=6, lam0=1e-9)
        np.add.at(iters, row_t, it2 + it3)
        cand_t = np.concatenate([row_t, row_t])
        cand_p = np.concatenate([P2, P1])
        cand_ok = np.concatenate([f2 <= allowed[row_t], np.ones(row_t.size, bool)])
        nrm = np.where(cand_ok, np.einsum("rn,rn->r", cand_p, cand_p), np.inf)
        best = np.full(N, np.inf)
        np.minimum.at(best, cand_t, nrm)
        pick = np.full(N, -1, dtype=np.intp)
        sel = np.flatnonzero(nrm <= best[cand_t])
        pick[cand_t[sel][::-1]] = sel[::-1]  # a tie goes to the first
        out = np.where((pick >= 0)[:, None], cand_p[np.maximum(pick, 0)], self.lo)
        return out, best

    def _allowed(self, fsq: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The squared residual a point may have and still count as a minimiser (as in
        scp.solve.nonlinear): the best one, relative 1e-9, plus a floor far under
        reach_tol, and never past reach_tol when the best reaches."""
        floor = np.maximum(1e-3 * self.reach_tol, 1e-12 * (1.0 + np.abs(t).max(axis=1)))
        allowed = fsq * (1.0 + 1e-9) + floor * floor
        reach = fsq <= self.reach_tol ** 2
        return np.where(reach, np.minimum(allowed, np.maximum(self.reach_tol ** 2, fsq)),
                        allowed)

    def _hw(self, p: np.ndarray) -> np.ndarray:
        """Weighted images W^(1/2) h(p), component-major: (m, R) for p (n, R), weighted
        and transposed in one pass."""
        y = self._h(np.ascontiguousarray(p.T))
        out = np.empty((self.m, y.shape[0]))
        np.multiply(y.T, self.sqrt_w[:, None], out=out)
        return out

    def _jw(self, p: np.ndarray) -> np.ndarray:
        """Weighted Jacobians W^(1/2) J(p), component-major: (m, n, R) for p (n, R),
        weighted and transposed in one pass."""
        J = self._jac(np.ascontiguousarray(p.T))
        out = np.empty((self.m, self.n, J.shape[0]))
        np.multiply(J.transpose(1, 2, 0), self.sqrt_w[:, None, None], out=out)
        return out

    # ---------------------------------------------------------------- stage 1
    def _lm(self, tw: np.ndarray, P: np.ndarray, fixed: np.ndarray, max_iter: int = 60,
            lam0: float = 1e-3, rtol: float = RTOL, reached: float = 1e-6
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Projected Levenberg-Marquardt on ||W^(1/2)(h(p) - x*)||^2 for rows (R, .):
        points, squared residuals, model evaluations used; a row stops when a step lowers
        the squared residual by no more than ``rtol`` of it, or under ``reached`` times
        (1e-3 reach_tol)^2 (stage 1 stops a reached row at a residual of 1e-4 reach_tol:
        stage 2 and its polish take it to rounding level). Inside, every array is
        component-major (components first, the rows last and contiguous) and holds only
        the rows still iterating."""
        R = P.shape[0]
        out_p, out_f = P.copy(), np.empty(R)
        evals = np.ones(R, dtype=np.int64)
        lo, hi = self.lo[:, None], self.hi[:, None]
        floor, span = self.floor[:, None], self.span[:, None]
        ids = np.arange(R)
        p = P.T.copy()  # C order: rows last
        t = np.ascontiguousarray(tw.T)
        fx = np.ascontiguousarray(np.broadcast_to(fixed, P.shape).T)
        r = self._hw(p) - t
        f = _sum0(r * r)
        J = self._jw(p)
        lam = np.full(R, lam0)
        tiny = (1e-3 * self.reach_tol) ** 2 * reached  # reached: stop
        gap = 1e-12 * span  # a hair inside a bound counts as on it (a step off it)
        keep = f > 0
        for it in range(max_iter + 1):
            if not keep.all():  # rows done: out, the others compacted
                gone = ~keep
                out_p[ids[gone]], out_f[ids[gone]] = p[:, gone].T, f[gone]
                ids, p, t, fx, r, f, J, lam = (ids[keep], p[:, keep], t[:, keep],
                                              fx[:, keep], r[:, keep], f[keep],
                                              J[:, :, keep], lam[keep])
            if ids.size == 0 or it == max_iter:
                break
            lo_a = np.where(p > lo, floor, lo)
            g = _rmatvec(J, r)
            held = fx | ((p <= lo_a + gap) & (g > 0)) | ((p >= hi - gap) & (g < 0))
            Jf = J * ~held[None]
            step = _rmatvec(Jf, _spd_solve(_gram(Jf, lam), r))
            q = np.clip(p - step, lo_a, hi)
            stay = held | ~np.isfinite(q)
            q[stay] = p[stay]
            rq = self._hw(q) - t
            fq = _sum0(rq * rq)
            evals[ids] += 1
            acc = fq < f
            moved = (np.abs(q - p) / span).max(axis=0)
            done = (fq <= tiny) | (acc & ((f - fq <= rtol * f) | (moved <= 1e-13))) | (
                ~acc & (moved <= REJECT_STEP))  # more damping: a still smaller step
            lam = np.where(acc, np.maximum(lam * 0.2, 1e-12), lam * 10.0)
            keep = ~(done | (lam > 1e8))
            if acc.any():
                p[:, acc], r[:, acc], f[acc] = q[:, acc], rq[:, acc], fq[acc]
                go = acc & keep  # a row that stops needs no new Jacobian
                if go.any():
                    J[:, :, go] = self._jw(q[:, go])
        out_p[ids], out_f[ids] = p.T, f
        return out_p, out_f, evals

    # ---------------------------------------------------------------- stage 2
    def _ln_step(self, J: np.ndarray, e: np.ndarray, p: np.ndarray, fixed: np.ndarray,
                 lo: np.ndarray) -> np.ndarray:
        """The least-norm q with J q = J p + e over the box [lo (per row), p_max], all
        component-major (J (m, n, R), e (m, R), p, fixed, lo and q (n, R)): an active set of
        at most 2n + 1 passes per row (clamp every violator; else free the bound whose
        multiplier has the wrong sign most), each pass over the rows not yet settled."""
        hi = self.hi[:, None]
        R = p.shape[1]
        at_lo = fixed | (p <= lo)
        at_hi = ~at_lo & (p >= hi)
        base = _matvec(J, p) + e
        q = np.empty_like(p)
        act = np.arange(R)
        for _ in range(2 * self.n + 1):
            if act.size == 0:
                break
            whole = act.size == R
            Ja = J if whole else J[:, :, act]
            la, ha = (at_lo, at_hi) if whole else (at_lo[:, act], at_hi[:, act])
            fa, lo_a = (fixed, lo) if whole else (fixed[:, act], lo[:, act])
            clamped = la | ha
            z = np.where(la, np.where(fa, p if whole else p[:, act], lo_a), hi)
            b = (base if whole else base[:, act]) - _matvec(Ja, np.where(clamped, z, 0.0))
            nu = _spd_solve(_gram(Ja * ~clamped[None], 1e-14), b)
            v = _rmatvec(Ja, nu)
            qa = np.where(clamped, z, v)
            q[:, act] = qa
            below, above = ~clamped & (qa < lo_a), ~clamped & (qa > hi)
            has_viol = (below | above).any(axis=0)
            wrong = (np.where(la & ~fa & (v > lo_a), v - lo_a, 0.0)
                     + np.where(ha & (v < hi), hi - v, 0.0))
            wrong[:, has_viol] = 0.0
            j = wrong.argmax(axis=0)
            cols = np.arange(act.size)
            free_one = wrong[j, cols] > 0
            la, ha = la | below, ha | above
            la[j[free_one], cols[free_one]] = False
            ha[j[free_one], cols[free_one]] = False
            at_lo[:, act], at_hi[:, act] = la, ha
            act = act[has_viol | free_one]
        return np.clip(q, lo, hi)

    def _least_norm(self, tw: np.ndarray, y: np.ndarray, P: np.ndarray, fixed: np.ndarray,
                    allowed: np.ndarray, max_iter: int = 20
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The least-norm point of {p in box : h(p) = y} near each row's P (a minimiser):
        Newton steps on the linearised constraint, each the exact least-norm solution of
        J q = J p + (y - h(p)) over the box, at most half the box wide; the smallest
        iterate that is a minimiser of the original target (within ``allowed``) is
        returned, so stage 2 never makes the residual worse than stage 1 allows. Returns
        the points, the model evaluations, and each point's squared residual (inf where
        it is not known: the start returned, or an input put on p_min after).

        Dead zones (an input that moves nothing up to some pressure, :meth:`_dead_zones`)
        make the problem combinatorial: an energised input is bounded below by the top of
        its dead zone, and one that reaches it goes to p_min (the same image, a smaller
        norm); an input at p_min stays there (its Jacobian column is zero). Which inputs
        are energised is chosen by the starts. Component-major inside, as :meth:`_lm`."""
        R = P.shape[0]
        lo0, hi = self.lo[:, None], self.hi[:, None]
        floor, span = self.floor[:, None], self.span[:, None]
        loose = allowed * (1.0 + 1e-6) + (0.1 * self.reach_tol) ** 2  # polished after
        has_dead = bool(np.any(self.floor > self.lo))
        best = P.copy()
        evals = np.zeros(R, dtype=np.int64)
        ids = np.arange(R)
        p = P.T.copy()  # C order: rows last
        yt = np.ascontiguousarray(y.T)
        tt = np.ascontiguousarray(tw.T)
        fx = np.ascontiguousarray(np.broadcast_to(fixed, P.shape).T)
        best_n = _sum0(p * p)
        best_f = np.full(R, np.inf)
        c = yt - self._hw(p)  # constraint residual (weighted)
        lim = loose.copy()
        for _ in range(max_iter):
            if ids.size == 0:
                break
            if has_dead:  # inputs in their dead zone: to p_min (h does not change)
                off = (p > lo0) & (p <= floor) & ~fx
                if off.any():
                    p = np.where(off, lo0, p)
                    cols = np.flatnonzero(off.any(axis=0))
                    c[:, cols] = yt[:, cols] - self._hw(p[:, cols])
            lo = np.where(p > lo0, floor, lo0)
            q = self._ln_step(self._jw(p), c, p, fx, lo)
            step = q - p
            size = (np.abs(step) / span).max(axis=0)
            scale = np.minimum(1.0, 0.5 / np.maximum(size, 1e-300))
            q = np.clip(p + step * scale, lo, hi)
            q = np.where(np.isfinite(q), q, p)
            cq = yt - self._hw(q)
            evals[ids] += 1
            p, c = q, cq
            rt = yt - cq - tt  # W^(1/2)(h(q) - x*)
            ft = _sum0(rt * rt)
            nq = _sum0(q * q)
            good = (ft <= lim) & (nq < best_n)
            if good.any():
                best[ids[good]], best_n[good] = q[:, good].T, nq[good]
                best_f[ids[good]] = ft[good]
            keep = size * scale > LN_STEP
            if not keep.all():
                ids, p, c, yt, tt, fx, best_n, lim = (ids[keep], p[:, keep], c[:, keep],
                                                      yt[:, keep], tt[:, keep], fx[:, keep],
                                                      best_n[keep], lim[keep])
        out = self._off(best, fixed)
        best_f[(out != best).any(axis=1)] = np.inf
        return out, evals, best_f

    def _off(self, P: np.ndarray, fixed: np.ndarray) -> np.ndarray:
        """Inputs inside their dead zone or on its live floor put on p_min: the same image
        (to a hair), a smaller norm."""
        off = (P > self.lo) & (P <= self.floor) & ~fixed
        return np.where(off, self.lo, P) if off.any() else P

    # ---------------------------------------------------------------- sparse
    def _sparse(self, t: np.ndarray, tw: np.ndarray, P_ln: np.ndarray, f_best: np.ndarray,
                allowed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fewest energised inputs among the minimisers: stage 1 on every support of m
        inputs, then m + 1, ..., the others at p_min, for the targets whose least-norm
        answer energises more; ties by norm; least norm on a chosen support."""
        N, n, lo = t.shape[0], self.n, self.lo
        free = np.flatnonzero(~self.fixed)
        iters = np.zeros(N, dtype=np.int64)
        energised = (P_ln > lo).sum(axis=1)
        best_p, best_cnt = P_ln.copy(), energised.copy()
        best_n = np.einsum("rn,rn->r", P_ln, P_ln)
        todo = np.ones(N, dtype=bool)
        for size in range(min(self.m, free.size), free.size):
            cand = np.flatnonzero(todo & (energised > size))
            if cand.size == 0:
                break
            sups = list(itertools.combinations(free.tolist(), size))
            rows_t = np.repeat(cand, 2 * len(sups))
            masks = np.zeros((len(sups), n), dtype=bool)
            for k, s in enumerate(sups):
                masks[k, list(s)] = True
            mask = np.tile(np.repeat(masks, 2, axis=0), (cand.size, 1))
            start = np.tile(np.stack([P_ln[cand], np.broadcast_to(self.centre,
                                                                  (cand.size, n))], 1),
                            (1, len(sups), 1)).reshape(-1, n)
            start = np.where(mask, start, lo)
            fixed = ~mask | self.fixed
            Ps, fs, its = self._lm(tw[rows_t], start, fixed)
            np.add.at(iters, rows_t, its)
            ok = fs <= allowed[rows_t]
            Ps = np.where(mask, Ps, lo)
            cnt = (Ps > lo).sum(axis=1)
            nrm = np.einsum("rn,rn->r", Ps, Ps)
            if ok.any():
                r_ok = np.flatnonzero(ok)
                # the least-norm point on the support for supports of more than m inputs
                if size > self.m:
                    Pl, il, _ = self._least_norm(tw[rows_t[r_ok]], tw[rows_t[r_ok]], Ps[r_ok],
                                              fixed[r_ok], allowed[rows_t[r_ok]])
                    np.add.at(iters, rows_t[r_ok], il)
                    Ps[r_ok] = Pl
                    nrm[r_ok] = np.einsum("rn,rn->r", Pl, Pl)
                    cnt[r_ok] = (Pl > lo).sum(axis=1)
                for r in r_ok:  # few rows: the winners per target, in a fixed order
                    i = rows_t[r]
                    if (cnt[r], nrm[r]) < (best_cnt[i], best_n[i]):
                        best_p[i], best_cnt[i], best_n[i] = Ps[r], cnt[r], nrm[r]
                todo[np.unique(rows_t[r_ok])] = False
        return best_p, iters

    # ---------------------------------------------------------------- certificate
    def _certify(self, t: np.ndarray, P: np.ndarray, iters: np.ndarray, mode: str
                 ) -> Solutions:
        """The certificate of solutions P (N, n) for targets t (N, m), as BasisLSQ's: the
        formulas of BoxLSQ's with the gradient 2 J(p)' W (h(p) - x*)."""
        predicted = self._h(P)
        J = self._jac(P)
        diff = predicted - t
        with np.errstate(over="ignore", invalid="ignore"):  # |x*| near the float limit
            grad = 2.0 * np.einsum("rmn,rm->rn", J, self.w * diff)
        big = np.abs(diff).max(axis=1, keepdims=True)
        big[big == 0] = 1.0
        residual = big[:, 0] * np.sqrt(((diff / big) ** 2).sum(axis=1))
        lo, hi = self.lo, self.hi
        stationarity = np.abs(P - np.minimum(np.maximum(P - grad, lo), hi)).max(axis=1,
                                                                               initial=0.0)
        with np.errstate(over="ignore", invalid="ignore"):
            complementarity = np.maximum(
                np.where(P > lo, np.maximum(grad, 0.0) * (P - lo), 0.0),
                np.where(P < hi, np.maximum(-grad, 0.0) * (hi - P), 0.0)).max(axis=1,
                                                                               initial=0.0)
        active = np.full(P.shape, FREE, dtype=np.int8)
        active[P <= lo] = LOWER
        active[(P >= hi) & (active == FREE)] = UPPER
        return Solutions(P, predicted, residual, active, stationarity, complementarity,
                         residual <= self.reach_tol, iters, mode, self.reach_tol)


__all__ = ["GaussNewtonLSQ", "halton", "TABLE_SIZE"]
