"""Variable projection (Golub & Pereyra 1973) of the output-error problem of one output.

The model of Eq. 6 is linear in the numerator coefficients, so for given denominators and
delay they are eliminated by linear least squares (a thin QR; with many numerators, e.g. the
features of a basis model, the normal equations by an eigendecomposition of their small Gram
matrix) and only the denominators (:mod:`scp.identify.tfest.stable`) and the delay are
optimised, by ``scipy.optimize.least_squares`` (trust-region reflective) with Kaufman's
Jacobian (forward differences of the step responses). numpy at module level; scipy inside.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from scp.identify.tfest.simulate import CompressedDesign, Design
from scp.identify.tfest.stable import den_from_theta, theta_from_den

__all__ = ["Problem", "StructuredProblem", "make_problem"]


class Problem:
    """Variable-projection output-error problem for one output and one model order."""

    def __init__(self, design: Design, order: int, nz: int, active: list[int], shared: bool,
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
        dens = [den_from_theta(p[i * n:(i + 1) * n], n, self.lo) for i in range(self.n_den)]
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
        return theta_from_den(a, self.lo, self.hi)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Parameter bounds: decay rates in [lo, hi] (see :func:`den_from_theta`)."""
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


class StructuredProblem(Problem):
    """:class:`Problem` for a shared denominator on a fully compressed design, without
    forming the (n_inputs x lags) x (n_inputs x (nz+1)) regression matrix.

    Lag k of a compressed group has rows ``W_k`` (n x n) times the input vector, and with one
    denominator every input's columns there are ``W_k[:, j] st_k'`` (``st_k`` the nz+1 basis
    step responses at lag k). So the Gram matrix of the numerator least squares is
    ``sum_k Q_k[j, j'] st_k st_k'`` with ``Q_k = W_k' W_k``, its right-hand side
    ``sum_k (W_k' z_k)[j] st_k``, and the model at lag k is ``W_k (B st_k)``: every product
    costs lags x n^2 instead of lags x n^3 (n^2 (nz+1)^2), the same minimiser and residual
    as the normal-equations path of :meth:`Problem.solve`. Used when there are more
    numerator columns than :attr:`Problem.qr_max_columns` (e.g. the features of a basis)."""

    #: inputs from which :func:`make_problem` prefers this problem to the generic one
    min_inputs = 12

    def __init__(self, design: CompressedDesign, *args: Any) -> None:
        super().__init__(design, *args)
        act = np.asarray(self.active)
        self._groups = []
        for (_dt, _kmax, w), z in zip(design.groups, self._targets(design), strict=True):
            wa = w[:, :, act]                                   # (k, r, a)
            q = np.swapaxes(wa, 1, 2) @ wa                       # Q_k on the active inputs
            rz = (z[:, None, :] @ wa)[:, 0, :]                  # W_k' z_k
            self._groups.append((wa, q, rz, z))

    @staticmethod
    def _targets(design: CompressedDesign) -> list[np.ndarray]:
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


def make_problem(design: Any, order: int, nz: int, active: list[int], shared: bool,
             tau: float | None, tau_bounds: tuple[float, float], dc: np.ndarray | None,
             lo: float, hi: float) -> Problem:
    """The problem for a design: :class:`StructuredProblem` where it applies and pays.

    It applies to a shared denominator without fixed DC gains on a fully compressed design,
    and pays from :attr:`StructuredProblem.min_inputs` inputs on (its products cost n^2
    instead of n^3 per lag; measured on the demo sweep's 27 basis features at order 1: 3.5
    times faster than the QR of the generic problem, the same estimate to 1e-9), or when
    the generic problem would solve the normal equations anyway (more than
    :attr:`Problem.qr_max_columns` numerator columns)."""
    if (shared and dc is None and isinstance(design, CompressedDesign) and design.raw is None
            and design.groups and (len(active) >= StructuredProblem.min_inputs
                                   or len(active) * (nz + 1) > Problem.qr_max_columns)):
        return StructuredProblem(design, order, nz, active, shared, tau, tau_bounds, dc,
                                  lo, hi)
    return Problem(design, order, nz, active, shared, tau, tau_bounds, dc, lo, hi)
