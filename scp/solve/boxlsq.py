"""The production solver: bound-constrained least squares, exact, batched over targets.

Solves the paper's problem (Eq. 7-8)

    min_p  || W^(1/2) (K p + c - x*) ||^2     subject to  p_min <= p <= p_max

for many targets x* at once, for any number of actuators n and outputs m. It is the
paper's KKT analysis (Eq. 12-16) turned into a finite active-set method: hypothesise the
active bounds, solve the reduced system for the free variables, and move to a better
hypothesis when the reduced solution leaves the box (a ratio step, then fix the blocking
bound) or a bound's KKT multiplier has the wrong sign (free it). This is Stark & Parker's
BVLS (1995), run for all targets in lock-step with NumPy. The reduced solutions are
pseudo-inverses of the free columns, cached per free set, so the cost per target and
iteration is a few small matrix-vector products.

K is 3x6 on the paper's rig, so Q = 2 K'K is singular and the minimiser is usually not
unique: every minimiser has the same predicted position, but the pressures differ. The
solver returns one documented answer (``mode``):

``least-norm`` (default)
    the minimiser of least Euclidean norm ||p||. A second active-set pass over the set of
    minimisers {p in box : W^(1/2) K p = W^(1/2) K p_1} finds it exactly: the bounds whose
    stage-1 multiplier is nonzero are held (every minimiser has them active), and the
    reduced solutions are again pseudo-inverses, with the multiplier test of
    min 1/2||p||^2 s.t. A p = y (p = A'nu + mu_lower - mu_upper). With an ill-conditioned
    K, points whose cost differs from the optimum only at rounding level can have visibly
    different pressures; the answer is then the least-norm one at the solver's tolerance.
``sparse``
    the minimiser that energises the fewest actuators (fewest p_i above p_min), the
    behaviour the paper reports; ties broken by least norm. It enumerates supports of
    increasing size (exponential in n, so limited to n <= 12).

Explicit regions (a multi-parametric view of the same method): the least-norm answer is
piecewise affine in the target, p = G b + h on the set of targets that share a final
active set, and every KKT condition there is an interval test on an affine function of the
target. The solver records the active sets it ends on (the one of a single target, the
most shared ones of a batch) and looks later targets up among them first, by one stacked
matrix-vector product; a target in none of them takes the active-set path. Regions are
used only for a well-conditioned K, where answers are identical to rounding either way.

Every solution comes with a certificate: the predicted position, the residual, which
bounds are active, and the KKT stationarity (projected-gradient) and complementarity
residuals of the QP of Eq. 9-11.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from scp.solve.solutions import (  # noqa: F401 - also imported from here by gauss_newton.py
    ACTIVE_NAMES,
    FREE,
    LOWER,
    MODES,
    SOLVER_MODES,
    UPPER,
    Solutions,
    checked_targets,
)

SPARSE_MAX_INPUTS = 12


def _mm(A: np.ndarray, X: np.ndarray) -> np.ndarray:
    """A (p, q) times X (q, k), summed in a fixed order so every column's result is the same
    whatever k is (BLAS picks different kernels, hence different rounding, for k = 1 and
    k large: batch and one-by-one answers must be identical)."""
    out = A[:, 0, None] * X[0]
    for j in range(1, A.shape[1]):
        out += A[:, j, None] * X[j]
    return out


class BoxLSQ:
    """The solver for one model: K (m x n), c (m,), bounds (n,), optional weights (m,).

    Build once per model (it caches the reduced pseudo-inverses), then call
    :meth:`solve` with one target (m,) or a batch (N, m).
    """

    def __init__(self, K: np.ndarray, c: np.ndarray, p_min: np.ndarray, p_max: np.ndarray,
                 weights: np.ndarray | None = None, reach_tol: float = 1e-6):
        K = np.atleast_2d(np.asarray(K, dtype=float))
        m, n = K.shape
        c = np.asarray(c, dtype=float).reshape(m)
        lo = np.asarray(p_min, dtype=float).reshape(n)
        hi = np.asarray(p_max, dtype=float).reshape(n)
        w = np.ones(m) if weights is None else np.asarray(weights, dtype=float).reshape(m)
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(c))):
            raise ValueError("K and c must be finite")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
            raise ValueError("bounds must be finite with p_min <= p_max")
        if np.any(w <= 0) or not np.all(np.isfinite(w)):
            raise ValueError("weights must be positive and finite")
        if n > 62:
            raise ValueError("at most 62 inputs are supported")
        # gains below sqrt(smallest normal float) square to zero: treat them as zero
        K = np.where(np.abs(K) < np.sqrt(np.finfo(float).tiny), 0.0, K)
        self.K, self.c, self.lo, self.hi, self.w = K, c, lo, hi, w
        self.m, self.n = m, n
        self.sqrt_w = np.sqrt(w)
        self.A = self.sqrt_w[:, None] * K  # the weighted gain
        self.reach_tol = float(reach_tol)
        self._bits = (1 << np.arange(n, dtype=np.int64))
        self._pinv: dict[int, np.ndarray] = {}
        self._regions: list[list] = []
        self._region_keys: set = set()
        # explicit regions only where the least-norm answer is numerically well posed: with
        # an ill-conditioned gain, minimisers that differ at rounding level have visibly
        # different pressures, and only the active-set path gives batch-identical answers
        sv = np.linalg.svd(self.A, compute_uv=False)
        self._regions_enabled = bool(sv.size and sv.min() > 1e-6 * sv.max())
        self._lo_list, self._hi_list = lo.tolist(), hi.tolist()
        # the size of |b| over the model's workspace, for the region tolerances
        self._b_scale = float(np.abs(self.A).sum(axis=1).max()
                              * max(1.0, np.abs(np.concatenate([lo, hi])).max()))
        self._stack: tuple | None = None
        self._dense = np.zeros((n, m, 1 << n)) if n <= 14 else None
        self._dense_ok = np.zeros(1 << n, dtype=bool) if n <= 14 else None
        self.fixed = lo == hi  # actuators with min == max never move
        # scale of the bounds, for feasibility tolerances
        self._eps_p = 1e-12 * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))

    # ---------------------------------------------------------------- reduced systems
    def _pinv_for(self, mask: int) -> np.ndarray:
        """(n, m) matrix whose free rows are pinv(A_F) and other rows zero (Eq. 13-15)."""
        out = self._pinv.get(mask)
        if out is None:
            free = np.flatnonzero((mask >> np.arange(self.n)) & 1)
            out = np.zeros((self.n, self.m))
            if free.size:
                out[free] = np.linalg.pinv(self.A[:, free])
            self._pinv[mask] = out
        return out

    def _pinv_columns(self, free: np.ndarray) -> np.ndarray:
        """(n, m, k) reduced pseudo-inverses for the k free sets given as columns of
        ``free`` (n, k)."""
        masks = self._bits @ free
        if self._dense is not None:  # small n: a table indexed by the free-set bitmask
            missing = np.flatnonzero(~self._dense_ok[masks])
            if missing.size:
                for u in sorted(set(masks[missing].tolist())):  # (np.unique imports numpy.ma)
                    self._dense[:, :, u] = self._pinv_for(int(u))
                    self._dense_ok[u] = True
            return self._dense[:, :, masks]
        uniq = sorted(set(masks.tolist()))
        index = {u: i for i, u in enumerate(uniq)}
        inverse = np.array([index[u] for u in masks.tolist()], dtype=np.int64)
        stack = np.stack([self._pinv_for(int(u)) for u in uniq], axis=-1)
        return stack[:, :, inverse]

    # ---------------------------------------------------------------- active-set core
    def _active_set(self, rhs: np.ndarray, p: np.ndarray, status: np.ndarray,
                    frozen: np.ndarray, rule: str, iters: np.ndarray,
                    start_solved: bool = False) -> np.ndarray:
        """Run the active-set method in place on (p, status) for all columns.

        Arrays are actuator-major: rhs (m, N), p and status (n, N), frozen (n, N).
        rule 'lsq': minimise ||A p - rhs||^2 (stage 1; any feasible start);
        rule 'norm': minimise ||p||^2 subject to A p = rhs (stage 2; p must satisfy it).
        start_solved: the free variables already hold their reduced solution (true after
        stage 1), so the first iteration goes straight to the multiplier test.
        Each iteration: solve the reduced system of the free variables (Eq. 13-15); if
        the solution leaves the box, step to the first bound it crosses and fix that
        bound (the projection of Eq. 16, made exact); otherwise accept it and free the
        bound whose KKT multiplier has the wrong sign, or stop when none has.
        Anti-cycling: a bound freed and at once hit again by a zero step is not freed
        again until the method makes progress. Returns the columns that did not finish.
        """
        A, At = self.A, self.A.T
        lo, hi = self.lo[:, None], self.hi[:, None]
        eps = self._eps_p[:, None]
        amax, m = float(np.abs(A).max(initial=0.0)), self.m
        colmax = np.abs(A).max(axis=0, initial=0.0)[:, None]  # per-actuator gain scale
        bound_scale = np.maximum(np.abs(lo), np.abs(hi))
        active = np.arange(p.shape[1])
        last_freed = np.full(p.shape[1], -1)
        stalled = np.zeros(p.shape[1], dtype=bool)  # ended with only blocked bounds to free
        blocked = np.zeros(p.shape, dtype=bool)
        any_blocked = False
        for _ in range(8 * self.n + 40):
            if active.size == 0:
                return np.flatnonzero(stalled)
            whole = active.size == p.shape[1]  # all columns: work on views, no copies
            pa, sa = (p, status) if whole else (p[:, active], status[:, active])
            rhs_a = rhs if whole else rhs[:, active]
            free = sa == FREE
            M = self._pinv_columns(free)
            solved = start_solved
            if start_solved:
                start_solved = False
                z = pa
                infeasible = np.zeros(active.size, dtype=bool)
            else:
                r = rhs_a - _mm(A, np.where(free, 0.0, pa))
                z = M[:, 0] * r[0]
                for jm in range(1, self.m):
                    z += M[:, jm] * r[jm]
                below = free & (z < lo - eps)
                above = free & (z > hi + eps)
                bad = below | above
                infeasible = bad.any(axis=0)
            iters[active] += 1

            if infeasible.any():  # step to the first bound crossed, fix it
                k = np.flatnonzero(infeasible)
                pk, zk, bk, blk = pa[:, k], z[:, k], bad[:, k], below[:, k]
                bnd = np.where(blk, lo, hi)
                with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                    alpha = np.where(bk, (bnd - pk) / (zk - pk), np.inf)
                alpha = np.nan_to_num(alpha, nan=0.0, posinf=np.inf)
                np.maximum(alpha, 0.0, out=alpha)
                j = np.argmin(alpha, axis=0)
                cols = np.arange(k.size)
                step = np.minimum(alpha[j, cols], 1.0)
                pk = np.where(free[:, k], pk + step * (zk - pk), pk)
                np.clip(pk, lo, hi, out=pk)
                hit_low = blk[j, cols]
                pk[j, cols] = np.where(hit_low, self.lo[j], self.hi[j])
                sk = sa[:, k]
                sk[j, cols] = np.where(hit_low, LOWER, UPPER)
                pa[:, k], sa[:, k] = pk, sk
                ids = active[k]
                zero_step = step <= 1e-14
                cyc = zero_step & (j == last_freed[ids])
                if cyc.any():
                    blocked[j[cyc], ids[cyc]] = True
                    any_blocked = True
                if any_blocked:
                    blocked[:, ids[~zero_step]] = False

            ok = ~infeasible
            done = np.zeros(active.size, dtype=bool)
            if ok.any():  # accept the reduced solution, test the bound multipliers
                k = np.flatnonzero(ok)
                allk = k.size == active.size  # the usual case: index with views, not copies
                sel = slice(None) if allk else k
                ids = active if allk else active[k]
                fk = free[:, sel]
                if solved:  # p already holds the reduced solution
                    pk = pa[:, sel]
                else:
                    pk = np.where(fk, np.minimum(np.maximum(z[:, sel], lo), hi), pa[:, sel])
                sk = sa[:, sel]
                at_lo, at_hi = sk == LOWER, sk == UPPER
                movable = ~(frozen if whole and allk else frozen[:, ids])
                if rule == "lsq":  # g = A'(rhs - A p) = minus half the gradient
                    rk = rhs_a[:, sel]
                    g = _mm(At, rk - _mm(A, pk))
                    tol = 1e-11 * colmax * (np.abs(rk).sum(axis=0)
                                            + (m * amax) * np.abs(pk).sum(axis=0)) + 1e-300
                    want = movable & ((at_lo & (g > tol)) | (at_hi & (g < -tol)))
                    score = np.where(want, np.abs(g), -1.0)
                else:  # p_F = A_F' nu; bound multipliers mu from v = A' nu
                    pf = np.where(fk, pk, 0.0)
                    Mk = M[:, :, sel]
                    nu = Mk[0] * pf[0]
                    for i in range(1, self.n):
                        nu += Mk[i] * pf[i]
                    v = _mm(At, nu)
                    tol = 1e-11 * (colmax * np.abs(nu).sum(axis=0) + bound_scale) + 1e-300
                    want = movable & ((at_lo & (v > lo + tol)) | (at_hi & (v < hi - tol)))
                    score = np.where(want, np.abs(v - np.where(at_lo, lo, hi)), -1.0)
                if any_blocked:
                    wanted = want.any(axis=0)
                    want &= ~blocked[:, ids]
                    score[~want] = -1.0
                    anyw = want.any(axis=0)
                    stalled[ids[wanted & ~anyw]] = True
                else:
                    anyw = want.any(axis=0)
                cols = np.flatnonzero(anyw)
                if cols.size:
                    j = np.argmax(score[:, cols], axis=0)
                    sk[j, cols] = FREE
                    last_freed[ids[cols]] = j
                pa[:, sel], sa[:, sel] = pk, sk
                done[k[~anyw]] = True
            if not whole:
                p[:, active], status[:, active] = pa, sa
            active = active[~done]
        stalled[active] = True
        return np.flatnonzero(stalled)

    # ---------------------------------------------------------------- public
    #: targets per block: small enough for the working set to stay in cache
    chunk = 32768

    def solve(self, targets: np.ndarray, mode: str = "least-norm") -> Solutions:
        """Solve for one target (m,) or a batch (N, m); see the module docstring."""
        t = np.asarray(targets, dtype=float)
        if t.ndim == 2 and t.shape[0] > self.chunk:
            return Solutions.concat([self.solve(t[i:i + self.chunk], mode)
                                     for i in range(0, t.shape[0], self.chunk)])
        if mode not in SOLVER_MODES:
            raise ValueError(f"mode must be one of {SOLVER_MODES}, got {mode!r}")
        single = t.ndim == 1
        if mode == "least-norm" and t.size == self.m and t.ndim <= 2:
            hit = self._solve_explicit(t.reshape(self.m))
            if hit is not None:
                return hit
        t = checked_targets(t, self.m)
        N = t.shape[0]
        iters = np.zeros(N, dtype=np.int64)
        notes: dict = {}
        p = np.empty((self.n, N))
        todo = np.arange(N)
        if mode == "least-norm" and self._regions and N >= 16:
            hit = self._screen(t, p)
            todo = np.flatnonzero(~hit)
            notes["explicit"] = int(hit.sum())
        if todo.size:
            sub = todo.size < N
            t_sub = t[todo] if sub else t
            it_sub = np.zeros(todo.size, dtype=np.int64)
            p_sub, sub_notes = self._active_path(t_sub, mode, it_sub)
            if sub:
                p[:, todo], iters[todo] = p_sub, it_sub
            else:
                p, iters = p_sub, it_sub
            for k, v in sub_notes.items():
                notes[k] = notes.get(k, 0) + v
        sol = self._certify(t, p, iters, mode, single)
        sol.notes.update(notes)
        return sol

    def _active_path(self, t: np.ndarray, mode: str, iters: np.ndarray
                     ) -> tuple[np.ndarray, dict]:
        """Both stages of the active-set method for targets t (N, m): p (n, N), notes."""
        N = t.shape[0]
        b = ((t - self.c) * self.sqrt_w).T  # weighted right-hand side, (m, N)

        # stage 1: a minimiser, from the clipped unconstrained least-norm solution
        lo, hi = self.lo[:, None], self.hi[:, None]
        p = np.clip(_mm(self._pinv_for((1 << self.n) - 1), b), lo, hi)
        status = np.full((self.n, N), FREE, dtype=np.int8)
        status[p <= lo] = LOWER
        status[(p >= hi) & (status != LOWER)] = UPPER
        status[self.fixed] = LOWER
        frozen = np.broadcast_to(self.fixed[:, None], (self.n, N))
        stalled = self._active_set(b, p, status, frozen, "lsq", iters)
        absA = np.abs(self.A)
        g = _mm(self.A.T, b - _mm(self.A, p))
        gscale = _mm(absA.T, np.abs(b) + _mm(absA, np.abs(p))) + 1e-300
        notes: dict = {}
        # with a badly conditioned face, rounding can stall the active set (a freed bound
        # hit again at once, or no end in sight): those few columns are re-solved by
        # scipy's BVLS and counted in notes["fallback"]
        if stalled.size:
            p[:, stalled] = self._fallback(b[:, stalled])
            status[:, stalled] = np.where(p[:, stalled] <= lo, LOWER,
                                          np.where(p[:, stalled] >= hi, UPPER, FREE))
            g = _mm(self.A.T, b - _mm(self.A, p))
            notes["fallback"] = int(stalled.size)

        # stage 2: among the minimisers, the least-norm one (or the sparsest)
        y = _mm(self.A, p)  # the unique optimal weighted prediction
        held = (np.abs(g) > 1e-9 * gscale) | self.fixed[:, None]
        if mode == "least-norm":
            unfinished = self._active_set(y, p, status, held, "norm", iters,
                                          start_solved=not stalled.size)
            if unfinished.size:  # still minimisers (every step keeps A p = y)
                notes["least_norm_unverified"] = int(unfinished.size)
            if self._regions_enabled and not notes:
                self._learn_regions(status, held)
        else:
            p_s, _ = self._sparse(y.T, p.T, status.T, held.T)
            p = p_s.T
        return p, notes

    def _fallback(self, b: np.ndarray) -> np.ndarray:
        """scipy's BVLS for the rare columns the batched method could not finish."""
        from scipy.optimize import lsq_linear

        free = ~self.fixed
        out = np.empty((self.n, b.shape[1]))
        for i in range(b.shape[1]):
            p = self.lo.copy()
            if free.any():
                rhs = b[:, i] - self.A[:, ~free] @ self.lo[~free]
                res = lsq_linear(self.A[:, free], rhs, bounds=(self.lo[free], self.hi[free]),
                                 method="bvls", tol=1e-14)
                p[free] = np.clip(res.x, self.lo[free], self.hi[free])
            out[:, i] = p
        return out

    # ---------------------------------------------------------------- explicit regions
    # The least-norm solution is piecewise affine in the target (a multi-parametric QP):
    # on the region of targets that share a final active set, p = G b + h, and every
    # optimality condition is an interval test on an affine function of b. One-target
    # solves first look the target up among the regions met before (all at once, one
    # stacked matrix-vector product) and fall back to the active-set method, which then
    # records the region.
    _max_regions = 256

    def _remember_region(self, status: np.ndarray, held: np.ndarray) -> None:
        key = (status.tobytes(), held.tobytes())
        if key in self._region_keys or len(self._regions) >= self._max_regions:
            return
        n, m, A, lo, hi = self.n, self.m, self.A, self.lo, self.hi
        if not self._regions_enabled:
            return
        free = status == FREE
        at_lo, at_hi = status == LOWER, status == UPPER
        Mf = self._pinv_for(int(free.astype(np.int64) @ self._bits))  # (n, m), zero rows
        bound = np.where(at_hi, hi, np.where(at_lo, lo, 0.0))
        G = Mf.copy()
        h = np.where(free, -(Mf @ (A @ bound)), bound)
        AtA = A.T @ A
        Cg, dg = A.T - AtA @ G, -AtA @ h  # g = A'(b - A p)
        MfT_G, MfT_h = Mf.T @ G, Mf.T @ h  # nu = M_F' p
        Cv, dv = A.T @ MfT_G, A.T @ MfT_h  # v = A' nu
        Cy, dy = self.K @ G, self.K @ h + self.c  # predicted position
        inf = np.inf
        soft = ~held
        p_lo = np.where(free, lo, -inf)
        p_hi = np.where(free, hi, inf)
        # g = A'(b - A p): <= 0 at a lower bound, >= 0 at an upper one, 0 if not held
        g_lo = np.where(at_hi | (at_lo & soft), 0.0, -inf)
        g_hi = np.where(at_lo | (at_hi & soft), 0.0, inf)
        g_lo[free], g_hi[free] = -inf, inf
        v_lo = np.where(at_hi & soft & ~self.fixed, hi, -inf)
        v_hi = np.where(at_lo & soft & ~self.fixed, lo, inf)
        C = np.vstack([G, Cg, Cv, Cy])
        d = np.concatenate([h, dg, dv, dy])
        # tolerances: p and v rows on the bound scale; g rows relative to |b|
        gs = np.abs(A).T @ np.ones(m)  # |A|' 1
        pscale = max(1.0, float(np.abs(np.concatenate([lo, hi])).max()))
        tol_base = np.concatenate([np.full(n, 1e-9 * pscale), 1e-9 * gs * (gs.max() * pscale),
                                   np.full(n, 1e-9 * pscale), np.zeros(m)])
        tol_b = np.concatenate([np.zeros(n), 1e-9 * gs, np.zeros(n), np.zeros(m)])
        lo_row = np.concatenate([p_lo, g_lo, v_lo, np.full(m, -inf)])
        hi_row = np.concatenate([p_hi, g_hi, v_hi, np.full(m, inf)])
        tol = tol_base + tol_b * self._b_scale
        # fold the weights and offset in: the rows map the target t, not b = sqrt(w)(t - c)
        Cw = C * self.sqrt_w[None, :]
        region = [key, Cw, d - Cw @ self.c, lo_row - tol, hi_row + tol, 0]
        self._regions.append(region)
        self._region_keys.add(key)
        self._stack = None

    def _stack_regions(self) -> None:
        regs = self._regions
        self._stack = (np.vstack([r[1] for r in regs]), np.concatenate([r[2] for r in regs]),
                       np.concatenate([r[3] for r in regs]), np.concatenate([r[4] for r in regs]),
                       regs[0][1].shape[0], len(regs))

    def _learn_regions(self, status: np.ndarray, held: np.ndarray) -> None:
        """Record the final active sets that many columns of a batch share (and the one
        of a single target), so later solves can look them up."""
        N = status.shape[1]
        if N == 1:
            self._remember_region(status[:, 0], held[:, 0])
            return
        code = (status.astype(np.int64) * 2 + held).T @ (6 ** np.arange(self.n, dtype=np.int64))
        values, first, counts = np.unique(code, return_index=True, return_counts=True)
        for i in np.argsort(-counts)[:4]:
            if counts[i] < max(8, N // 50):
                break
            j = first[i]
            self._remember_region(status[:, j], held[:, j])

    def _screen(self, t: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Batch lookup among the most used regions: fills p (n, N) where a target lies in
        one and returns that mask; the rest take the active-set path."""
        N = t.shape[0]
        hit = np.zeros(N, dtype=bool)
        rest = np.arange(N)
        order = sorted(range(len(self._regions)), key=lambda i: -self._regions[i][5])
        for i in order[:6]:
            reg = self._regions[i]
            _, Cw, dw, lo_adj, hi_adj, _ = reg
            x = _mm(Cw, t[rest].T) + dw[:, None]
            ok = ((x >= lo_adj[:, None]) & (x <= hi_adj[:, None])).all(axis=0)
            if ok.any():
                cols = rest[ok]
                p[:, cols] = np.minimum(np.maximum(x[:self.n, ok], self.lo[:, None]),
                                        self.hi[:, None])
                hit[cols] = True
                reg[5] += int(ok.sum())
                rest = rest[~ok]
            if rest.size == 0:
                break
        return hit

    def _solve_explicit(self, t: np.ndarray) -> Solutions | None:
        """Look one target up among the known regions; None if it lies in none of them.

        Tolerances are fixed on the model's scale (bounds, gains and the size of its
        workspace); a target far outside the workspace simply misses and takes the
        active-set path.
        """
        if not self._regions:
            return None
        if self._stack is None:
            self._stack_regions()
        C, d, lo_adj, hi_adj, q, n_regions = self._stack
        x = C @ t  # the regions' affine maps, weights and offset folded in
        x += d
        bad = np.flatnonzero((x < lo_adj) | (x > hi_adj))
        r = 0
        if bad.size:
            counts = np.bincount(bad // q, minlength=n_regions)
            r = int(counts.argmin())
            if counts[r]:
                return None
        self._regions[r][5] += 1
        n, m = self.n, self.m
        xs = x[r * q:(r + 1) * q].tolist()
        lo, hi = self._lo_list, self._hi_list
        # KKT certificate of the QP (Eq. 9-11): gradient Q p + f = -2 A'(b - A p)
        p, active = [], []
        stat = comp = 0.0
        for i in range(n):
            v, gi, li, ui = xs[i], -2.0 * xs[n + i], lo[i], hi[i]
            v = li if v < li else ui if v > ui else v
            p.append(v)
            active.append(LOWER if v <= li else UPPER if v >= ui else FREE)
            w = v - gi
            stat = max(stat, abs(v - (li if w < li else ui if w > ui else w)))
            comp = max(comp, gi * (v - li) if gi > 0 else -gi * (ui - v))
        pred = xs[3 * n:3 * n + m]
        res = math.dist(pred, t.tolist())
        vals = np.array(p + pred + [res, stat, comp])
        return Solutions(vals[None, :n], vals[None, n:n + m], vals[n + m:n + m + 1],
                         np.array([active], dtype=np.int8), vals[n + m + 1:n + m + 2],
                         vals[n + m + 2:], np.array([res <= self.reach_tol]),
                         np.zeros(1, dtype=np.int64), "least-norm", self.reach_tol,
                         {"single": True})

    def _sparse(self, y: np.ndarray, p1: np.ndarray, status1: np.ndarray,
                held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fewest energised actuators among the minimisers, by supports of growing size."""
        n = self.n
        if n > SPARSE_MAX_INPUTS:
            raise ValueError(f"sparse mode supports at most {SPARSE_MAX_INPUTS} inputs")
        N = y.shape[0]
        best_p, best_s = p1.copy(), status1.copy()
        best_cnt = np.full(N, n + 1)
        best_norm = np.full(N, np.inf)
        tol_y = 1e-9 * (np.abs(y).sum(axis=1) + np.abs(p1) @ np.abs(self.A).sum(axis=0) + 1e-300)
        unresolved = np.ones(N, dtype=bool)
        for size in range(n + 1):
            idx = np.flatnonzero(unresolved)
            if idx.size == 0:
                break
            for support in itertools.combinations(range(n), size):
                sup = np.zeros(n, dtype=bool)
                sup[list(support)] = True
                if np.any(sup & self.fixed):
                    continue
                for ups in itertools.product((FREE, UPPER), repeat=size):
                    st = np.full(n, LOWER, dtype=np.int8)
                    st[list(support)] = ups
                    free = st == FREE
                    base = np.where(st == UPPER, self.hi, self.lo)
                    M = self._pinv_for(int(free.astype(np.int64) @ self._bits))
                    r = y[idx] - (np.where(free, 0.0, base)) @ self.A.T
                    cand = np.where(free, r @ M.T, base)
                    feas = np.all((cand >= self.lo - self._eps_p) & (cand <= self.hi + self._eps_p),
                                  axis=1)
                    cand = np.clip(cand, self.lo, self.hi)
                    exact = np.abs(cand @ self.A.T - y[idx]).sum(axis=1) <= tol_y[idx]
                    # held bounds must stay where every minimiser has them
                    keep = np.all(~held[idx] | (cand == p1[idx]), axis=1)
                    energised = (cand > self.lo + self._eps_p).sum(axis=1)
                    nrm = np.einsum("ij,ij->i", cand, cand)
                    better = feas & exact & keep & (
                        (energised < best_cnt[idx])
                        | ((energised == best_cnt[idx]) & (nrm < best_norm[idx] - 1e-12 * nrm)))
                    sel = idx[better]
                    best_p[sel] = cand[better]
                    best_cnt[sel], best_norm[sel] = energised[better], nrm[better]
                    best_s[sel] = np.where(cand[better] <= self.lo, LOWER,
                                           np.where(cand[better] >= self.hi, UPPER, FREE))
            unresolved &= best_cnt > size
        return best_p, best_s

    def _certify(self, t: np.ndarray, p: np.ndarray, iters: np.ndarray, mode: str,
                 single: bool) -> Solutions:
        """The certificate of solutions p (n, N) for targets t (N, m), in the QP form of
        Eq. 9-11: gradient Q p + f, projected-gradient stationarity, complementarity."""
        lo, hi = self.lo[:, None], self.hi[:, None]
        predicted = _mm(self.K, p) + self.c[:, None]
        diff = predicted - t.T
        residual = np.sqrt((diff * diff).sum(axis=0))
        grad = 2.0 * _mm(self.K.T, diff * self.w[:, None])  # Q p + f (Eq. 9-11)
        stationarity = np.abs(p - np.minimum(np.maximum(p - grad, lo), hi)).max(axis=0,
                                                                               initial=0.0)
        complementarity = np.maximum(np.maximum(grad, 0.0) * (p - lo),
                                     np.maximum(-grad, 0.0) * (hi - p)).max(axis=0, initial=0.0)
        active = np.full(p.shape, FREE, dtype=np.int8)
        active[p <= lo] = LOWER
        active[(p >= hi) & (active == FREE)] = UPPER
        sol = Solutions(p.T, predicted.T, residual, active.T, stationarity, complementarity,
                        residual <= self.reach_tol, iters, mode, self.reach_tol)
        if single:
            sol.notes["single"] = True
        return sol


def solve_box_lsq(K: np.ndarray, c: np.ndarray, targets: np.ndarray, p_min: np.ndarray,
                  p_max: np.ndarray, weights: np.ndarray | None = None,
                  mode: str = "least-norm", reach_tol: float = 1e-6) -> Solutions:
    """One-call form of :class:`BoxLSQ` (build, then solve)."""
    return BoxLSQ(K, c, p_min, p_max, weights, reach_tol).solve(targets, mode)
