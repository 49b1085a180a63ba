"""The solver for basis models: nonlinear bound-constrained least squares.

Solves the paper's problem (Eq. 7-8 with x = K phi(p) + c in place of Eq. 5)

    min_p  || W^(1/2) (h(p) - x*) ||^2     subject to  p_min <= p <= p_max,
    h(p) = K phi(p) + c

for a model whose features phi (:class:`scp.basis.Basis`) are effective pressures above a
threshold and their products. This is no longer a QP: h is smooth except at the
thresholds, flat below them (an actuator under its threshold moves nothing), and not convex
once products enter. The solver works in two stages, each from several fixed starting
points, and returns the best point it finds:

stage 1 (the minimal residual)
    scipy's ``least_squares`` with the bounds and the analytic Jacobian, to tight
    tolerances, from the box centre, from the exact :class:`~scp.solve.boxlsq.BoxLSQ`
    least-norm answer of the model linearised at the box centre, and from a few fixed
    quasi-random points (a Halton sequence) above the thresholds (a start at p = 0 would be
    useless: the Jacobian is zero there). The method is ``dogbox`` first: with 3 outputs
    and 6 inputs the Jacobian has more columns than rows, and ``trf`` then takes about 10
    times the evaluations (~10 ms a start) and reaches bounds only asymptotically. Where
    dogbox creeps (inputs under their thresholds leave J rank-deficient) and runs out of
    its 60 evaluations, ``trf`` goes on from where it stopped. ``method="trf"`` uses trf
    throughout; both find the same minimal residuals in the tests.
stage 2 (one well-defined answer among the minimisers), as in :mod:`scp.solve.boxlsq`:

    ``least-norm`` minimise ||p||^2 over the box by SLSQP subject to h(p) = h(p_1), p_1 the
        stage-1 point: every such p has the stage-1 residual, and the constraint is regular
        where J has full row rank. (The inequality ||W^(1/2)(h(p) - x*)||^2 <= r_1^2 + tol
        describes the same set but its gradient vanishes on it, so SLSQP crawls; it is only
        the fallback when no equality run succeeds.) Started from the smallest stage-1
        minimisers and the linearised answer; a result is accepted only if its residual is
        within tolerance of r_1 and its norm smaller, so stage 2 never makes things worse.
        Thresholds make least norm combinatorial (an input just above its threshold costs
        about theta^2, at p_min nothing, and between the two it moves the tip), so each
        input energised just above its threshold is then also tried at p_min, the others
        re-solved, and kept there if the norm drops.
    ``sparse`` stage 1 on every support of m inputs (C(6, 3) = 20 for x, y, z), the others
        held at p_min, then on supports of m + 1, ... while none reaches the best residual
        (an input at its upper bound counts as energised too, so a reachable target can
        need more than m); the answer is the minimiser with the fewest energised inputs,
        ties by the smaller norm, the least-norm answer among the candidates (returned, and
        counted in ``notes["sparse_fallback"]``, when no support beats it).

Tolerance: a point is a minimiser when its squared residual is within r_1^2 (1 + 1e-9) plus
(1e-3 reach_tol)^2 (at least (1e-12 |x*|)^2), never past reach_tol when stage 1 reached.
Reachable answers are polished by minimum-norm Gauss-Newton steps to a residual at
rounding level.

Being local methods from several starts, both stages are sound where the problem is mildly
nonlinear (degree 1 with thresholds, moderate degree 2: there the tests find no smaller
minimiser from random starts). For strongly nonlinear models "least norm" and "sparsest"
hold among the points the starts reach.

Returned pressures are always inside the bounds, finite and deterministic (the same target
gives bit-identical pressures, in a batch or alone). A target far outside the workspace
(more than 1e7 workspace sizes away) is solved for the point in its direction at that
distance, where its squared residual still resolves p (``notes["far_target"]``).

Batches are solved one target at a time. Measured medians, six inputs, degree 1 to 3:
6-17 ms a reachable target in least-norm mode, 7-31 ms an unreachable one, 13-50 ms in
sparse mode. Every solution carries the certificate of :class:`~scp.solve.boxlsq.Solutions`
with the gradient 2 J(p)' W (h(p) - x*) in place of Q p + f; ``iterations`` counts model
evaluations. scipy is imported only when a target is solved.
"""

from __future__ import annotations

import itertools

import numpy as np

from scp.models.protocol import ModelBase as Model
from scp.solve.boxlsq import BoxLSQ
from scp.solve.solutions import FREE, LOWER, SOLVER_MODES, UPPER, Solutions, checked_targets

N_QUASI_RANDOM = 4      # quasi-random starts of stage 1, besides the centre and the linearisation
_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79,
           83, 89, 97, 101, 103, 107, 109, 113, 127, 131)
_LSQ_TOL = 1e-15        # ftol = xtol = gtol of least_squares (scipy clips them at eps)


def halton(count: int, dim: int, skip: int = 1) -> np.ndarray:
    """The first ``count`` points of the Halton sequence in [0, 1)^dim (after ``skip``):
    fixed, evenly spread starting points, no random state."""
    if dim > len(_PRIMES):
        raise ValueError(f"at most {len(_PRIMES)} inputs are supported")
    out = np.empty((count, dim))
    for j in range(dim):
        b = _PRIMES[j]
        for i in range(count):
            k, f, x = i + skip, 1.0, 0.0
            while k:
                f /= b
                x += f * (k % b)
                k //= b
            out[i, j] = x
    return out


class _Map:
    """h(p) = K phi(p) + c and its Jacobian for one point, vectorised over the features.

    The same numbers as :meth:`Model.predict` and :meth:`Model.jacobian` (the tests check
    it) without their per-feature Python loop, which dominates a solve."""

    def __init__(self, model: Model):
        self.affine = model.is_affine
        # a model that is not x = K phi(p) + c itself (a GP on a mean, a plug-in kind): its
        # own predict and jacobian (NumPy only)
        self.general = model if model.linear_part() is not model else None
        if self.general is not None:  # no flat region below a threshold to rely on
            self.th = np.full(len(model.inputs), -np.inf)
            return
        basis = model.basis
        n, d = basis.n_inputs, basis.degree
        self.K, self.c = model.gain, model.offset
        # no threshold (None): e = p / s, linear; stored as -inf so that no input is
        # ever "under its threshold"
        self.linear_e = basis.threshold is None
        self.th = np.full(n, -np.inf) if self.linear_e else np.asarray(basis.threshold)
        self.s = np.asarray(basis.scale)
        terms = basis.terms
        F = len(terms)
        # term indices padded with n (a constant 1), and for each position the others
        self.T = np.array([t + (n,) * (d - len(t)) for t in terms], dtype=np.intp)
        self.others = [np.delete(self.T, pos, axis=1) for pos in range(d)]
        S = np.zeros((d * F, n + 1))
        S[np.arange(d * F), self.T.T.reshape(-1)] = 1.0  # position-major scatter
        self.S = S[:, :n]
        self.Kd = np.tile(self.K, (1, d))
        self.n = n

    def __call__(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.affine:
            return self.K @ p + self.c, self.K
        if self.general is not None:
            q = p[None, :]
            return self.general.predict(q)[0], self.general.jacobian(q)[0]
        if self.linear_e:
            e, de = np.append(p / self.s, 1.0), 1.0 / self.s
        else:
            above = p > self.th
            e = np.append(np.where(above, (p - self.th) / self.s, 0.0), 1.0)
            de = np.where(above, 1.0 / self.s, 0.0)
        E = e[self.T]
        phi = E.prod(axis=1)
        # d phi_f / d e_j: sum over the positions of j in term f of the product of the others
        rest = np.concatenate([e[o].prod(axis=1) for o in self.others])
        J = ((self.Kd * rest) @ self.S) * de
        return self.K @ phi + self.c, J


class BasisLSQ:
    """The solver for one basis model, bounds (n,), optional output weights (m,).

    Build once per model, then call :meth:`solve` with one target (m,) or a batch (N, m)."""

    def __init__(self, model: Model, p_min: np.ndarray, p_max: np.ndarray,
                 weights: np.ndarray | None = None, reach_tol: float = 1e-6,
                 method: str = "dogbox"):
        m, n = len(model.outputs), len(model.inputs)
        lo = np.asarray(p_min, dtype=float).reshape(n)
        hi = np.asarray(p_max, dtype=float).reshape(n)
        w = np.ones(m) if weights is None else np.asarray(weights, dtype=float).reshape(m)
        lin = model.linear_part()
        if lin is not None and not (np.all(np.isfinite(lin.gain))
                                    and np.all(np.isfinite(lin.offset))):
            raise ValueError("the model's gain and offset must be finite")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
            raise ValueError("bounds must be finite with p_min <= p_max")
        if np.any(w <= 0) or not np.all(np.isfinite(w)):
            raise ValueError("weights must be positive and finite")
        if not reach_tol >= 0:
            raise ValueError("reach_tol must be a non-negative number")
        if method not in ("dogbox", "trf"):
            raise ValueError(f"method must be 'dogbox' or 'trf', got {method!r}")
        self.model = model
        self.method = method
        self.m, self.n = m, n
        self.lo, self.hi, self.w = lo, hi, w
        self.sqrt_w = np.sqrt(w)
        self.reach_tol = float(reach_tol)
        self.h = _Map(model)
        self.free = np.flatnonzero(lo < hi)
        self.centre = 0.5 * (lo + hi)
        # the model linearised at the box centre: x ~ K_lin p + c_lin
        h0, J0 = self.h(self.centre)
        self.K_lin = np.array(J0, dtype=float)
        self.c_lin = h0 - J0 @ self.centre
        # quasi-random starts in the part of the box above the thresholds (the Jacobian is
        # zero below them), kept off the bounds
        floor = np.clip(self.h.th, lo, hi)
        u = 0.05 + 0.9 * halton(N_QUASI_RANDOM, n)
        self.quasi_random = floor + u * (hi - floor)
        self.p_scale = max(1.0, float(np.abs(np.concatenate([lo, hi])).max()))
        # the size of the workspace, from the centre and the starts
        self.h0 = h0
        self.spread = 1.0 + max(float(np.abs(self.h(q)[0] - h0).max())
                                for q in [lo, hi, *self.quasi_random])

    # ---------------------------------------------------------------- public
    def solve(self, targets: np.ndarray, mode: str = "least-norm") -> Solutions:
        """Solve for one target (m,) or a batch (N, m), one target at a time; see the module
        docstring."""
        if mode not in SOLVER_MODES:
            raise ValueError(f"mode must be one of {SOLVER_MODES}, got {mode!r}")
        t = np.asarray(targets, dtype=float)
        single = t.ndim == 1
        t = checked_targets(t, self.m)
        N = t.shape[0]
        P = np.empty((N, self.n))
        iters = np.zeros(N, dtype=np.int64)
        notes: dict = {}
        for i in range(N):
            P[i], iters[i], one = self._solve_one(t[i].copy(), mode)
            for k, v in one.items():
                notes[k] = notes.get(k, 0) + v
        sol = self._certify(t, P, iters, mode)
        sol.notes.update(notes)
        if single:
            sol.notes["single"] = True
        return sol

    # ---------------------------------------------------------------- pieces
    def _fsq(self, p: np.ndarray, t: np.ndarray) -> float:
        """The weighted squared residual ||W^(1/2)(h(p) - x*)||^2."""
        r = self.sqrt_w * (self.h(p)[0] - t)
        return float(r @ r)

    def _allowed(self, r1sq: float, t: np.ndarray) -> float:
        """The squared residual a point may have and still count as a minimiser: the best
        one, relative 1e-9, plus a floor far under reach_tol (and never past reach_tol when
        the best reaches)."""
        floor = max(1e-3 * self.reach_tol, 1e-12 * (1.0 + float(np.abs(t).max())))
        allowed = r1sq * (1.0 + 1e-9) + floor * floor
        if r1sq <= self.reach_tol ** 2:
            allowed = min(allowed, max(self.reach_tol ** 2, r1sq))
        return allowed

    def _at(self, base: np.ndarray, idx: np.ndarray):
        """z -> (h, dh/dz) at base with base[idx] = z, remembering the last point (scipy
        asks for the value and the Jacobian at the same point one after the other)."""
        last: list = [None, None]

        def ev(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            if last[0] is None or not np.array_equal(last[0], z):
                q = base.copy()
                q[idx] = z
                x, J = self.h(q)
                last[0], last[1] = z.copy(), (x, J[:, idx])
            return last[1]

        return ev

    def _lsq(self, t: np.ndarray, idx: np.ndarray, base: np.ndarray,
             x0: np.ndarray, tol: float = _LSQ_TOL) -> tuple[np.ndarray, float, int]:
        """Stage 1 over the inputs ``idx`` (the others as in ``base``) from ``x0``: the
        point (clipped into the box), its squared residual and the evaluations used."""
        from scipy.optimize import least_squares

        p = base.copy()
        if idx.size == 0:
            return p, self._fsq(p, t), 1
        lo, hi, sw = self.lo[idx], self.hi[idx], self.sqrt_w
        at = self._at(p, idx)

        def ev(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            x, J = at(z)
            return sw * (x - t), sw[:, None] * J

        z, nfev = np.clip(x0[idx], lo, hi), 0
        scale = np.maximum(hi - lo, 1e-9 * self.p_scale)  # no overflow on a sliver box
        for method, budget in ((self.method, 60), ("trf", 100 * idx.size)):
            res = least_squares(lambda z: ev(z)[0], z, jac=lambda z: ev(z)[1], bounds=(lo, hi),
                                method=method, ftol=tol, xtol=tol, gtol=tol, x_scale=scale,
                                max_nfev=budget)
            z, nfev = np.clip(res.x, lo, hi), nfev + int(res.nfev)
            if res.status != 0 or method == "trf":  # converged; dogbox out of budget: trf
                break
        p[idx] = z
        return p, self._fsq(p, t), nfev

    def _snap(self, t: np.ndarray, p: np.ndarray, idx: np.ndarray, allowed: float
              ) -> tuple[np.ndarray, int]:
        """Put inputs left just inside a bound on the bound (trf approaches bounds from
        inside) and re-solve the others; kept only if the residual stays within
        ``allowed``."""
        gap = 1e-6 * (self.hi - self.lo)
        near_lo = (p - self.lo <= gap) & (p > self.lo)
        near_hi = (self.hi - p <= gap) & (p < self.hi)
        near = (near_lo | near_hi)[idx]
        if not near.any():
            return p, 0
        q = np.where(near_lo, self.lo, np.where(near_hi, self.hi, p))
        q, fsq, nfev = self._lsq(t, idx[~near], q, q)
        return (q if fsq <= allowed else p), nfev

    def _stage1(self, t: np.ndarray, idx: np.ndarray, base: np.ndarray,
                starts: list[np.ndarray]) -> tuple[list[tuple[float, np.ndarray]], int]:
        """Stage 1 from every start: [(squared residual, p)] sorted best first, evaluations."""
        out, nfev = [], 0
        for x0 in starts:
            p, fsq, k = self._lsq(t, idx, base, x0)
            out.append((fsq, p))
            nfev += k
        out.sort(key=lambda r: (r[0], float(r[1] @ r[1])))
        return out, nfev

    def _linearised(self, t: np.ndarray, idx: np.ndarray, base: np.ndarray) -> np.ndarray:
        """The exact least-norm answer of the model linearised at the box centre, over the
        inputs ``idx`` (the others as in ``base``). A fresh BoxLSQ each time: its learned
        regions would make the answer depend on earlier targets at rounding level."""
        p = base.copy()
        if idx.size:
            rest = np.ones(self.n, dtype=bool)
            rest[idx] = False
            c = self.c_lin + self.K_lin[:, rest] @ base[rest]
            lin = BoxLSQ(self.K_lin[:, idx], c, self.lo[idx], self.hi[idx], self.w)
            p[idx] = lin.solve(t[None, :]).pressures[0]
        return p

    def _least_norm(self, t: np.ndarray, p1: np.ndarray, allowed: float, idx: np.ndarray,
                    starts: list[np.ndarray]) -> tuple[np.ndarray, int]:
        """Stage 2, least norm over the inputs ``idx`` (the others as in p1): SLSQP on
        ||p||^2 subject to h(p) = h(p1) and the box, from each start; the smallest point
        whose residual is within ``allowed``, never larger than p1.

        Every p with h(p) = h(p1) has the stage-1 residual, and the constraint is regular
        where J has full row rank. Should no run succeed (a rank-deficient J), the other
        form, ||W^(1/2)(h(p) - x*)||^2 <= allowed, is tried; it is degenerate at the
        minimisers (its gradient vanishes there), hence slow, and only a fallback."""
        from scipy.optimize import minimize

        best, best_nrm = p1, float(p1 @ p1)
        if idx.size == 0:
            return best, 0
        sw, ps = self.sqrt_w, self.p_scale
        y1 = self.h(p1)[0]
        ev = self._at(p1, idx)

        def obj(u: np.ndarray) -> tuple[float, np.ndarray]:
            z = u / ps
            return float(z @ z) + rest, 2.0 * z / ps

        def eq(u: np.ndarray) -> np.ndarray:
            return sw * (ev(u)[0] - y1) / ps

        def eq_jac(u: np.ndarray) -> np.ndarray:
            return sw[:, None] * ev(u)[1] / ps

        def ineq(u: np.ndarray) -> np.ndarray:
            r = sw * (ev(u)[0] - t)
            return np.array([(allowed - r @ r) / allowed])

        def ineq_jac(u: np.ndarray) -> np.ndarray:
            x, J = ev(u)
            return (-2.0 * (sw * sw * (x - t)) @ J / allowed)[None, :]

        others = np.ones(self.n, dtype=bool)
        others[idx] = False
        rest = float(p1[others] @ p1[others]) / (ps * ps)
        lo, hi = self.lo[idx], self.hi[idx]
        bounds = list(zip(lo, hi, strict=True))
        nfev, succeeded = 0, False
        for con in ({"type": "eq", "fun": eq, "jac": eq_jac},
                    {"type": "ineq", "fun": ineq, "jac": ineq_jac}):
            if succeeded:
                break
            for x0 in starts:
                res = minimize(obj, np.clip(x0[idx], lo, hi), jac=True, method="SLSQP",
                               bounds=bounds, constraints=[con],
                               options={"ftol": 1e-15, "maxiter": 100})
                nfev += int(res.nfev)
                succeeded |= bool(res.success)
                q = p1.copy()
                q[idx] = np.clip(res.x, lo, hi)
                if not np.all(np.isfinite(q)):
                    continue
                fsq = self._fsq(q, t)
                if fsq > allowed:  # SLSQP's constraint is met to ~1e-10: polish it
                    q, fsq, k = self._lsq(t, idx, q, q)
                    nfev += k
                nrm = float(q @ q)
                if fsq <= allowed and nrm < best_nrm:
                    best, best_nrm = q, nrm
        return best, nfev

    def _drop(self, t: np.ndarray, p: np.ndarray, allowed: float) -> tuple[np.ndarray, int, int]:
        """Least norm across thresholds. An input just above its threshold costs about
        theta^2 in ||p||^2, one at p_min costs p_min^2, and on the way down it must pass
        the threshold, where it moves the tip; so SLSQP stops at such points (local minima
        of a problem that is combinatorial in which inputs are energised). Try each input
        in the lower quarter of its range above the threshold, smallest first: put it at
        p_min, restore the residual with the others, run least norm again, keep the result
        if it is smaller. (Over 300 targets on degree 1-3 models every drop that paid was
        of an input under theta + 0.12 (p_max - theta); higher ones cost more to make up
        for than they save.) Returns p, evaluations, drops kept."""
        th = np.clip(self.h.th, self.lo, self.hi)
        jump = self.lo < th
        if not jump.any():
            return p, 0, 0
        reach = th + 0.25 * (self.hi - th)
        nfev = kept = 0
        tried: set = set()
        while True:
            order = [j for j in np.argsort(p, kind="stable").tolist()
                     if jump[j] and th[j] < p[j] <= reach[j] and j not in tried]
            for j in order:
                tried.add(j)
                others = self.free[self.free != j]
                q = p.copy()
                q[j] = self.lo[j]
                q, fsq, k = self._lsq(t, others, q, q)
                nfev += k
                if fsq > allowed:
                    continue
                q, k = self._least_norm(t, q, allowed, others, [q])
                nfev += k
                if float(q @ q) < float(p @ p):
                    p, kept = q, kept + 1
                    break
            else:
                return p, nfev, kept

    def _polish(self, t: np.ndarray, p: np.ndarray) -> np.ndarray:
        """A few minimum-norm Gauss-Newton steps on the inputs strictly inside their bounds
        toward h(p) = x*, for a reachable target: SLSQP meets its constraint only to about
        1e-10, this brings the residual to rounding level and moves p by as much."""
        fsq = self._fsq(p, t)
        for _ in range(3):
            inner = np.flatnonzero((p > self.lo) & (p < self.hi))
            if fsq == 0.0 or inner.size == 0:
                break
            x, J = self.h(p)
            A = self.sqrt_w[:, None] * J[:, inner]
            step = np.linalg.lstsq(A, self.sqrt_w * (t - x), rcond=None)[0]
            q = p.copy()
            q[inner] = np.clip(p[inner] + step, self.lo[inner], self.hi[inner])
            gsq = self._fsq(q, t)
            if not gsq < fsq:
                break
            p, fsq = q, gsq
        return p

    def _prune(self, t: np.ndarray, p: np.ndarray, allowed: float) -> tuple[np.ndarray, int]:
        """De-energise what moves nothing: inputs at or under their threshold go to p_min
        (h does not change), and inputs just above p_min are snapped onto it."""
        p = np.where((p > self.lo) & (p <= self.h.th), self.lo, p)
        return self._snap(t, p, np.flatnonzero(p > self.lo), allowed)

    def _support(self, t: np.ndarray, idx: np.ndarray, allowed: float
                 ) -> tuple[tuple[float, np.ndarray], int]:
        """Stage 1 on the inputs ``idx``, the others at p_min, from the centre of the
        support's box: first to a loose tolerance (most supports cannot reach the target,
        and that shows early), then tightly where the residual is near ``allowed``."""
        x0 = np.where(np.isin(np.arange(self.n), idx), self.centre, self.lo)
        p, fsq, nfev = self._lsq(t, idx, self.lo, x0, tol=1e-8)
        near = allowed * (1.0 + 1e-6) + (1e-3 * (1.0 + float(np.abs(t).max()))) ** 2
        if fsq <= near:
            p, fsq, k = self._lsq(t, idx, self.lo, p)
            nfev += k
        return (fsq, p), nfev

    def _sparse(self, t: np.ndarray, r1sq: float, p_ln: np.ndarray
                ) -> tuple[np.ndarray, int, dict]:
        """Stage 2, sparse: stage 1 on every support of m inputs (then m + 1, ... while
        none reaches the best residual), the others at p_min; the fewest energised inputs
        among the minimisers found (the least-norm answer is one of them), ties by the
        smaller norm, then least norm on that support if it has more than m inputs."""
        free = self.free
        cands = [(self._fsq(p_ln, t), p_ln)]
        nfev, notes = 0, {}
        best_sq = min(r1sq, cands[0][0])
        n_ln = int(np.sum(p_ln > self.lo))
        for size in range(min(self.m, free.size), n_ln):
            allowed = self._allowed(best_sq, t)
            for sup in itertools.combinations(free.tolist(), size):
                (fsq, p), k = self._support(t, np.array(sup, dtype=np.intp), allowed)
                nfev += k
                cands.append((fsq, p))
                best_sq = min(best_sq, fsq)
            allowed = self._allowed(best_sq, t)
            if any(fsq <= allowed and p is not p_ln for fsq, p in cands):
                break
        allowed = self._allowed(best_sq, t)
        keyed = []
        for fsq, p in cands:
            if fsq <= allowed:
                if p is not p_ln:
                    p, k = self._prune(t, p, allowed)
                    nfev += k
                keyed.append(((int(np.sum(p > self.lo)), float(p @ p)), p))
        keyed.sort(key=lambda r: r[0])  # never empty: the best residual is in it
        chosen = keyed[0][1]
        if r1sq > allowed:
            notes["sparse_better_residual"] = 1  # a support beat the multi-start stage 1
        if chosen is p_ln:  # no support reached it with fewer energised inputs
            notes["sparse_fallback"] = 1
            return chosen, nfev, notes
        sup = np.flatnonzero(chosen > self.lo)
        if sup.size > self.m:
            chosen, k = self._least_norm(t, chosen, allowed, sup, [chosen])
            nfev += k
        return chosen, nfev, notes

    def _solve_one(self, t: np.ndarray, mode: str) -> tuple[np.ndarray, int, dict]:
        free, lo = self.free, self.lo
        notes: dict = {}
        # a target absurdly far from the workspace: its squared residual would lose every
        # digit that p changes (or overflow). Far away only its direction from the
        # workspace matters, so solve for the point in that direction at a distance of
        # 1e7 workspace sizes instead.
        d = t - self.h0
        size = float(np.abs(d).max())
        if size > 1e7 * self.spread:
            t = self.h0 + d * (1e7 * self.spread / size)
            notes["far_target"] = 1
        p_lin = self._linearised(t, free, lo)
        starts = [self.centre, p_lin] + list(self.quasi_random)
        runs, nfev = self._stage1(t, free, lo, starts)
        r1sq = runs[0][0]
        allowed = self._allowed(r1sq, t)
        # the stage-1 minimisers (within tolerance), smallest first, start stage 2
        mins = sorted((p for fsq, p in runs if fsq <= allowed), key=lambda p: float(p @ p))
        p1, k = self._snap(t, mins[0], free, allowed)
        nfev += k
        p, k = self._least_norm(t, p1, allowed, free, [p1] + mins[1:2] + [p_lin])
        nfev += k
        notes["starts"] = len(starts)
        p, k = self._snap(t, p, free, allowed)
        nfev += k
        p, k, drops = self._drop(t, p, allowed)
        nfev += k
        if drops:
            notes["threshold_drops"] = drops
        if mode == "sparse":
            p, k, more = self._sparse(t, r1sq, p)
            nfev += k
            notes.update(more)
        if r1sq <= self.reach_tol ** 2:
            p = self._polish(t, p)
        return np.clip(p, self.lo, self.hi), nfev, notes

    # ---------------------------------------------------------------- certificate
    def _certify(self, t: np.ndarray, P: np.ndarray, iters: np.ndarray, mode: str
                 ) -> Solutions:
        """The certificate of solutions P (N, n) for targets t (N, m): the formulas of
        BoxLSQ's, with the gradient 2 J(p)' W (h(p) - x*) of the squared residual."""
        N = P.shape[0]
        predicted = np.empty((N, self.m))
        grad = np.empty((N, self.n))
        for i in range(N):  # one row at a time: a batch gives the same numbers as one target
            predicted[i] = self.model.predict(P[i])
            J = self.h(P[i])[1]
            with np.errstate(over="ignore", invalid="ignore"):  # |x*| near the float limit
                grad[i] = 2.0 * (self.w * (predicted[i] - t[i])) @ J
        diff = predicted - t
        big = np.abs(diff).max(axis=1, keepdims=True)  # scaled: no overflow far away
        big[big == 0] = 1.0
        residual = big[:, 0] * np.sqrt(((diff / big) ** 2).sum(axis=1))
        lo, hi = self.lo, self.hi
        stationarity = np.abs(P - np.minimum(np.maximum(P - grad, lo), hi)).max(axis=1,
                                                                               initial=0.0)
        with np.errstate(over="ignore", invalid="ignore"):  # inf gradient x zero distance
            complementarity = np.maximum(np.where(P > lo, np.maximum(grad, 0.0) * (P - lo), 0.0),
                                         np.where(P < hi, np.maximum(-grad, 0.0) * (hi - P),
                                                  0.0)).max(axis=1, initial=0.0)
        active = np.full(P.shape, FREE, dtype=np.int8)
        active[P <= lo] = LOWER
        active[(P >= hi) & (active == FREE)] = UPPER
        return Solutions(P, predicted, residual, active, stationarity, complementarity,
                         residual <= self.reach_tol, iters, mode, self.reach_tol)


__all__ = ["BasisLSQ", "halton"]
