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
    min 1/2||p||^2 s.t. A p = y (p = A'nu + mu_lower - mu_upper).
``sparse``
    the minimiser that energises the fewest actuators (fewest p_i above p_min), the
    behaviour the paper reports; ties broken by least norm. It enumerates supports of
    increasing size (exponential in n, so limited to n <= 12).

Every solution comes with a certificate: the predicted position, the residual, which
bounds are active, and the KKT stationarity (projected-gradient) and complementarity
residuals of the QP of Eq. 9-11.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

FREE, LOWER, UPPER = 0, 1, 2
ACTIVE_NAMES = ("free", "lower", "upper")
MODES = ("least-norm", "sparse")
SPARSE_MAX_INPUTS = 12


@dataclass
class Solutions:
    """Solutions for N targets (arrays with a leading axis of N)."""

    pressures: np.ndarray        # (N, n)
    predicted: np.ndarray        # (N, m)  K p + c
    residual: np.ndarray         # (N,)    ||K p + c - x*|| (unweighted, output units)
    active: np.ndarray           # (N, n)  FREE / LOWER / UPPER
    stationarity: np.ndarray     # (N,)    ||p - clip(p - grad, lo, hi)||_inf, 0 iff KKT
    complementarity: np.ndarray  # (N,)    max_i lambda_i * (distance of p_i to its bound)
    reachable: np.ndarray        # (N,)    residual <= reach_tol
    iterations: np.ndarray       # (N,)    active-set iterations used
    mode: str = "least-norm"
    reach_tol: float = 1e-6
    notes: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.pressures.shape[0])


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
        self.K, self.c, self.lo, self.hi, self.w = K, c, lo, hi, w
        self.m, self.n = m, n
        self.sqrt_w = np.sqrt(w)
        self.A = self.sqrt_w[:, None] * K  # the weighted gain
        self.reach_tol = float(reach_tol)
        self._bits = (1 << np.arange(n, dtype=np.int64))
        self._pinv: dict[int, np.ndarray] = {}
        self._regions: list[list] = []
        self._stack: tuple | None = None
        self._dense = np.zeros((1 << n, n, m)) if n <= 14 else None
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

    def _pinv_stack(self, free: np.ndarray) -> np.ndarray:
        """(k, n, m) reduced pseudo-inverses for k free-set rows."""
        masks = free.astype(np.int64) @ self._bits
        if masks.shape[0] == 1:
            return self._pinv_for(int(masks[0]))[None]
        if self._dense is not None:  # small n: a table indexed by the free-set bitmask
            missing = np.flatnonzero(~self._dense_ok[masks])
            if missing.size:
                for u in np.unique(masks[missing]):
                    self._dense[u] = self._pinv_for(int(u))
                    self._dense_ok[u] = True
            return self._dense[masks]
        uniq, inverse = np.unique(masks, return_inverse=True)
        stack = np.stack([self._pinv_for(int(u)) for u in uniq])
        return stack[inverse]

    # ---------------------------------------------------------------- active-set core
    def _active_set(self, rhs: np.ndarray, p: np.ndarray, status: np.ndarray,
                    frozen: np.ndarray, rule: str, iters: np.ndarray) -> None:
        """Run the active-set method in place on (p, status) for all rows.

        rule 'lsq': minimise ||A p - rhs||^2 (stage 1);
        rule 'norm': minimise ||p||^2 subject to A p = rhs (stage 2; p must satisfy it).
        """
        A, lo, hi, eps = self.A, self.lo, self.hi, self._eps_p
        active = np.arange(p.shape[0])
        max_iter = 8 * self.n + 40
        for _ in range(max_iter):
            if active.size == 0:
                return
            pa, sa = p[active], status[active]
            free = sa == FREE
            M = self._pinv_stack(free)
            r = rhs[active] - np.where(free, 0.0, pa) @ A.T
            z = np.einsum("kij,kj->ki", M, r)
            below = free & (z < lo - eps)
            above = free & (z > hi + eps)
            bad = below | above
            infeasible = bad.any(axis=1)
            iters[active] += 1

            # --- the reduced solution leaves the box: step to the first bound, fix it
            if infeasible.any():
                k = np.flatnonzero(infeasible)
                pk, zk, bk = pa[k], z[k], bad[k]
                bound = np.where(below[k], lo, hi)
                with np.errstate(divide="ignore", invalid="ignore"):
                    alpha = np.where(bk, (bound - pk) / (zk - pk), np.inf)
                alpha = np.clip(np.nan_to_num(alpha, nan=0.0, posinf=np.inf), 0.0, None)
                j = np.argmin(alpha, axis=1)
                a = np.minimum(alpha[np.arange(k.size), j], 1.0)[:, None]
                fk = free[k]
                pk = np.where(fk, pk + a * (zk - pk), pk)
                pk = np.clip(pk, lo, hi)
                rows = np.arange(k.size)
                hit_low = below[k][rows, j]
                pk[rows, j] = np.where(hit_low, lo[j], hi[j])
                sk = sa[k]
                sk[rows, j] = np.where(hit_low, LOWER, UPPER)
                pa[k], sa[k] = pk, sk

            # --- the reduced solution is feasible: accept it, test the multipliers
            ok = ~infeasible
            done = np.zeros(active.size, dtype=bool)
            if ok.any():
                k = np.flatnonzero(ok)
                fk = free[k]
                pk = np.where(fk, np.clip(z[k], lo, hi), pa[k])
                sk = sa[k]
                at_lo, at_hi = sk == LOWER, sk == UPPER
                movable = ~frozen[active[k]]
                if rule == "lsq":
                    resid = rhs[active[k]] - pk @ A.T
                    g = resid @ A  # minus the gradient, per actuator
                    scale = (np.abs(rhs[active[k]]) + np.abs(pk) @ np.abs(A).T) @ np.abs(A)
                    tol = 1e-11 * (scale + 1e-300)
                    want = movable & ((at_lo & (g > tol)) | (at_hi & (g < -tol)))
                    score = np.where(want, np.abs(g), -1.0)
                else:  # 'norm': p_F = A_F' nu; bound multipliers from v = A' nu
                    nu = np.einsum("kij,ki->kj", M[k], np.where(fk, pk, 0.0))
                    v = nu @ A
                    tol = 1e-11 * (np.abs(nu) @ np.abs(A) + np.maximum(np.abs(lo), np.abs(hi))
                                   + 1e-300)
                    want = movable & ((at_lo & (v > lo + tol)) | (at_hi & (v < hi - tol)))
                    score = np.where(want, np.abs(v - np.where(at_lo, lo, hi)), -1.0)
                anyw = want.any(axis=1)
                j = np.argmax(score, axis=1)
                rows = np.flatnonzero(anyw)
                sk[rows, j[rows]] = FREE
                pa[k], sa[k] = pk, sk
                done[k[~anyw]] = True
            p[active], status[active] = pa, sa
            active = active[~done]

    # ---------------------------------------------------------------- public
    #: targets per block: small enough for the working set to stay in cache
    chunk = 8192

    def solve(self, targets: np.ndarray, mode: str = "least-norm") -> Solutions:
        """Solve for one target (m,) or a batch (N, m); see the module docstring."""
        t = np.asarray(targets, dtype=float)
        if t.ndim == 2 and t.shape[0] > self.chunk:
            parts = [self.solve(t[i:i + self.chunk], mode)
                     for i in range(0, t.shape[0], self.chunk)]
            return Solutions(*(np.concatenate([getattr(q, f) for q in parts]) for f in
                               ("pressures", "predicted", "residual", "active", "stationarity",
                                "complementarity", "reachable", "iterations")),
                             mode=mode, reach_tol=self.reach_tol)
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        single = t.ndim == 1
        if mode == "least-norm" and t.size == self.m and t.ndim <= 2:
            hit = self._solve_explicit(t.reshape(self.m))
            if hit is not None:
                return hit
        t = np.atleast_2d(t)
        if t.shape[1] != self.m:
            raise ValueError(f"targets must have {self.m} coordinates, got {t.shape[1]}")
        if not np.all(np.isfinite(t)):
            raise ValueError("targets must be finite")
        N = t.shape[0]
        b = (t - self.c) * self.sqrt_w  # weighted right-hand side
        iters = np.zeros(N, dtype=np.int64)

        # stage 1: a minimiser, from the clipped unconstrained least-norm solution
        p = np.clip(b @ self._pinv_for((1 << self.n) - 1).T, self.lo, self.hi)
        status = np.full((N, self.n), FREE, dtype=np.int8)
        status[p <= self.lo] = LOWER
        status[(p >= self.hi) & (status != LOWER)] = UPPER
        status[:, self.fixed] = LOWER
        frozen = np.broadcast_to(self.fixed, (N, self.n))
        self._active_set(b, p, status, frozen, "lsq", iters)

        # stage 2: among the minimisers, the least-norm one (or the sparsest)
        y = p @ self.A.T  # the unique optimal weighted prediction
        g = (b - y) @ self.A
        gscale = ((np.abs(b) + np.abs(p) @ np.abs(self.A).T) @ np.abs(self.A)) + 1e-300
        held = (np.abs(g) > 1e-9 * gscale) | self.fixed
        if mode == "least-norm":
            self._active_set(y, p, status, held, "norm", iters)
            if N == 1:
                self._remember_region(status[0], held[0])
        else:
            p, status = self._sparse(y, p, status, held)
        return self._certify(t, p, status, iters, mode, single)

    # ---------------------------------------------------------------- explicit regions
    # The least-norm solution is piecewise affine in the target (a multi-parametric QP):
    # on the region of targets that share a final active set, p = G b + h, and every
    # optimality condition is an interval test on an affine function of b. One-target
    # solves first look the target up among the regions met before (all at once, one
    # stacked matrix-vector product) and fall back to the active-set method, which then records the region.
    _max_regions = 256

    def _remember_region(self, status: np.ndarray, held: np.ndarray) -> None:
        key = (status.tobytes(), held.tobytes())
        if any(r[0] == key for r in self._regions):
            return
        n, m, A, lo, hi = self.n, self.m, self.A, self.lo, self.hi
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
        region = [key, C, d, lo_row, hi_row, tol_base, tol_b, status.copy()]
        self._regions.append(region)
        del self._regions[self._max_regions:]
        self._stack = None

    def _stack_regions(self) -> None:
        regs = self._regions
        self._stack = (np.vstack([r[1] for r in regs]), np.concatenate([r[2] for r in regs]),
                       np.concatenate([r[3] for r in regs]), np.concatenate([r[4] for r in regs]),
                       np.concatenate([r[5] for r in regs]), np.concatenate([r[6] for r in regs]),
                       len(regs[0][2]))

    def _solve_explicit(self, t: np.ndarray) -> Solutions | None:
        """Look one target up among the known regions; None if it lies in none of them."""
        if not self._regions or not np.all(np.isfinite(t)):
            return None
        if self._stack is None:
            self._stack_regions()
        C, d, lo_row, hi_row, tol_base, tol_b, q = self._stack
        b = (t - self.c) * self.sqrt_w
        x = C @ b + d
        tol = tol_base + tol_b * float(np.abs(b).max())
        bad = np.flatnonzero((x - lo_row < -tol) | (hi_row - x < -tol)) // q
        counts = np.bincount(bad, minlength=len(self._regions))
        r = int(np.argmin(counts))
        if counts[r]:
            return None
        n, m = self.n, self.m
        xs = x[r * q:(r + 1) * q]
        p = np.clip(xs[:n], self.lo, self.hi)
        grad = -2.0 * xs[n:2 * n]  # Q p + f = -2 A'(b - A p)
        pred = xs[3 * n:3 * n + m]
        diff = pred - t
        lo, hi = self.lo, self.hi
        stat = float(np.abs(p - np.clip(p - grad, lo, hi)).max(initial=0.0))
        comp = float(np.maximum(np.maximum(grad, 0.0) * (p - lo),
                                np.maximum(-grad, 0.0) * (hi - p)).max(initial=0.0))
        res = float(np.sqrt(diff @ diff))
        active = np.where(p <= lo, LOWER, np.where(p >= hi, UPPER, FREE)).astype(np.int8)
        return Solutions(p[None], pred[None], np.array([res]), active[None], np.array([stat]),
                         np.array([comp]), np.array([res <= self.reach_tol]),
                         np.zeros(1, dtype=np.int64), "least-norm", self.reach_tol,
                         {"single": True, "region": r})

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
                    best_p[sel], best_cnt[sel], best_norm[sel] = cand[better], energised[better], nrm[better]
                    best_s[sel] = np.where(cand[better] <= self.lo, LOWER,
                                           np.where(cand[better] >= self.hi, UPPER, FREE))
            unresolved &= best_cnt > size
        return best_p, best_s

    def _certify(self, t: np.ndarray, p: np.ndarray, status: np.ndarray, iters: np.ndarray,
                 mode: str, single: bool) -> Solutions:
        predicted = p @ self.K.T + self.c
        diff = predicted - t
        residual = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        grad = 2.0 * (diff * self.w) @ self.K  # Q p + f (Eq. 9-11)
        stationarity = np.abs(p - np.clip(p - grad, self.lo, self.hi)).max(axis=1, initial=0.0)
        lam_lo = np.maximum(grad, 0.0)
        lam_hi = np.maximum(-grad, 0.0)
        complementarity = np.maximum(lam_lo * (p - self.lo), lam_hi * (self.hi - p)).max(
            axis=1, initial=0.0)
        active = np.where(p <= self.lo, LOWER, np.where(p >= self.hi, UPPER, FREE)).astype(np.int8)
        sol = Solutions(p, predicted, residual, active, stationarity, complementarity,
                        residual <= self.reach_tol, iters, mode, self.reach_tol)
        if single:
            sol.notes["single"] = True
        return sol


def solve_box_lsq(K: np.ndarray, c: np.ndarray, targets: np.ndarray, p_min: np.ndarray,
                  p_max: np.ndarray, weights: np.ndarray | None = None,
                  mode: str = "least-norm", reach_tol: float = 1e-6) -> Solutions:
    """One-call form of :class:`BoxLSQ` (build, then solve)."""
    return BoxLSQ(K, c, p_min, p_max, weights, reach_tol).solve(targets, mode)
