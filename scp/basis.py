"""Input bases for quasi-static models: the features a model is linear in.

The paper's Eq. 5 is linear in the pressures, x = K p + c. A pneumatic muscle is not: it
produces no force below a threshold pressure, and a continuum arm shortens with the square of
its bend, so the tip's height is close to quadratic in the pressures. A *basis* keeps the
model linear in its coefficients (identified by the same least squares as Eq. 5) while
letting it follow those effects:

    e_j = max(p_j - theta_j, 0) / s_j                          (effective pressure)
    e_j = p_j / s_j                                            (no threshold)
    phi(p) = [e_1, ..., e_n]                                   degree 1
           + [e_i e_j for i <= j]                              degree 2
           + [e_i e_j e_k for i <= j <= k]                     degree 3
    x = K phi(p) + c

Without a threshold and with ``s = 1`` at degree 1, ``phi(p) = p`` and the model is exactly Eq. 5.
The same features drive the transfer functions of Eq. 6 (a Hammerstein model: a static
nonlinearity followed by linear dynamics, X(s) = sum_k G_k(s) Phi_k(s)); their DC gains are
the static coefficients K. NumPy only.
"""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from scp.errors import InputError

DEGREES = (1, 2, 3)



@dataclass(frozen=True)
class Basis:
    """The feature map ``phi`` of a model over ``n`` inputs (see the module docstring)."""

    input_names: tuple[str, ...]
    degree: int = 1
    threshold: tuple[float, ...] | None = None   # theta_j, input units; None = no threshold
    scale: tuple[float, ...] | None = None       # s_j, input units; None = all one

    def __post_init__(self) -> None:
        n = len(self.input_names)
        if n < 1:
            raise InputError("basis: no inputs")
        if self.degree not in DEGREES:
            raise InputError(f"basis: field 'degree' must be 1, 2 or 3, got {self.degree!r}")
        for key, default in (("threshold", None), ("scale", 1.0)):
            v = getattr(self, key)
            if v is None and default is None:
                continue
            v = (default,) * n if v is None else tuple(float(x) for x in v)
            if len(v) != n:
                raise InputError(f"basis: field '{key}' has {len(v)} values for {n} inputs")
            if not all(math.isfinite(x) for x in v):
                raise InputError(f"basis: field '{key}' has a value that is not finite")
            object.__setattr__(self, key, v)
        if any(s <= 0 for s in self.scale):
            raise InputError("basis: field 'scale' must be positive")
        object.__setattr__(self, "input_names", tuple(self.input_names))
        object.__setattr__(self, "_terms", _terms(n, self.degree))
        object.__setattr__(self, "_plan", _plan(self._terms, n))  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ structure
    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    @property
    def n_features(self) -> int:
        return len(self._terms)  # type: ignore[attr-defined]

    @property
    def terms(self) -> list[tuple[int, ...]]:
        """Each feature as the tuple of input indices it multiplies (``(0,)``, ``(0, 1)``)."""
        return list(self._terms)  # type: ignore[attr-defined]

    @property
    def names(self) -> list[str]:
        """Feature names: ``p1``, ``p1^2``, ``p1*p2``, ``p1^2*p3`` ..."""
        out = []
        for term in self.terms:
            parts = []
            for j in sorted(set(term)):
                k = term.count(j)
                parts.append(self.input_names[j] + (f"^{k}" if k > 1 else ""))
            out.append("*".join(parts))
        return out

    @property
    def is_identity(self) -> bool:
        """phi(p) = p: the model is the paper's affine Eq. 5."""
        return (self.degree == 1 and self.threshold is None
                and all(s == 1 for s in self.scale))

    # ------------------------------------------------------------------ evaluation
    def effective(self, P: Any) -> tuple[np.ndarray, np.ndarray]:
        """``e`` (N, n) and its derivative ``de/dp`` (N, n) for inputs P (N, n) or (n,)."""
        P = np.atleast_2d(np.asarray(P, dtype=float))
        if P.shape[-1] != self.n_inputs:
            raise InputError(f"basis: {P.shape[-1]} input values for {self.n_inputs} inputs")
        s = np.asarray(self.scale)
        if self.threshold is None:
            return P / s, np.broadcast_to(1.0 / s, P.shape).copy()
        th = np.asarray(self.threshold)
        above = P > th
        e = np.where(above, (P - th) / s, 0.0)
        return e, np.where(above, 1.0 / s, 0.0)

    def features(self, P: Any) -> np.ndarray:
        """phi(P): (N, n_features) for P (N, n) or (n,)."""
        e, _ = self.effective(P)
        return self._monomials(e)

    def features_t(self, P: Any) -> np.ndarray:
        """phi(P) feature-major: (n_features, N) for P (N, n) or (n,) (see
        :meth:`_monomials_t`)."""
        e, _ = self.effective(P)
        return self._monomials_t(e)

    def _monomials(self, e: np.ndarray, below: int | None = None) -> np.ndarray:
        """Every feature from e (N, n) (with ``below``, only those of degree under it),
        row-major (N, width): :meth:`_monomials_t` transposed."""
        return np.ascontiguousarray(self._monomials_t(e, below).T)

    def _monomials_t(self, e: np.ndarray, below: int | None = None,
                     ones: bool = False) -> np.ndarray:
        """Every feature from e (N, n) (with ``below``, only those of degree under it; with
        ``ones``, a row of ones first), feature-major: (width, N). Each product of degree
        d is one of degree d - 1 times one e_j (elementwise, so a row's values do not
        depend on the batch around it), a run of features that share the lower term and
        take consecutive e_j in one multiply (a gather along the features of a row-major
        array costs several times more).

        The result is a view of a buffer one column wider than N: a feature's stride is
        never one element, even for N = 1, so a contraction over the features (NumPy's
        einsum) never takes its contiguous SIMD path, whose order of additions would differ
        between one row and a batch."""
        plan = self._plan  # type: ignore[attr-defined]
        width = plan["width"][min(below or self.degree + 1, self.degree + 1) - 1]
        N, n = e.shape
        lead = 1 if ones else 0
        out = np.empty((lead + width, N + 1))[:, :N]
        if ones:
            out[0] = 1.0
        phi = out[lead:]
        phi[:n] = e.T
        for a, z, low, j0, j1 in plan["runs"]:
            if z > width:
                break
            np.multiply(phi[low], phi[j0:j1], out=phi[a:z])
        return out

    def derivative_terms(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The sparse structure of d phi / d e: entries (f, j, l, k) meaning
        d phi_f / d e_j = sum k * low_l, where low = [1, phi_1, ..., phi_L] are the constant
        and the features of degree below the basis degree (the first features)."""
        plan = self._plan  # type: ignore[attr-defined]
        return plan["df"], plan["dj"], plan["dl"], plan["dk"]

    def lower_features(self, phi: np.ndarray) -> np.ndarray:
        """[1, features of degree < degree] (N, 1 + L) from phi (N, n_features)."""
        L = self._plan["n_lower"]  # type: ignore[attr-defined]
        return np.concatenate([np.ones((phi.shape[0], 1)), phi[:, :L]], axis=1)

    def jacobian(self, P: Any) -> np.ndarray:
        """d phi / d p: (N, n_features, n) for P (N, n) or (n,)."""
        e, de = self.effective(P)
        N, n = e.shape
        low = self.lower_features(self._monomials(e, below=self.degree))
        df, dj, dl, dk = self.derivative_terms()
        J = np.zeros((N, self.n_features, n))
        J[:, df, dj] = low[:, dl] * (dk * de[:, dj])  # each (f, j) occurs once
        return J

    # ------------------------------------------------------------------ files
    def to_doc(self) -> dict[str, Any]:
        return {"degree": self.degree,
                "threshold": None if self.threshold is None else list(self.threshold),
                "scale": list(self.scale), "features": self.names}

    @classmethod
    def from_doc(cls, doc: Any, input_names: list[str], path: str | os.PathLike,
                 key: str | None = None) -> Basis:
        """Read a basis mapping (``{degree, threshold, scale}``); errors name file and field
        (``key``, by default the model file's field, named after the class)."""
        key = key or cls.__name__.lower()
        if not isinstance(doc, dict):
            raise InputError(f"{path}: field '{key}' must be a mapping with 'degree'")
        unknown = sorted(set(doc) - {"degree", "threshold", "scale", "features"})
        if unknown:
            raise InputError(f"{path}: unknown field '{key}.{unknown[0]}'")
        degree = doc.get("degree", 1)
        if isinstance(degree, bool) or degree not in DEGREES:
            raise InputError(f"{path}: field '{key}.degree' must be 1, 2 or 3, got {degree!r}")
        n = len(input_names)
        vals: dict[str, tuple[float, ...] | None] = {"threshold": None, "scale": None}
        for name in ("threshold", "scale"):
            raw = doc.get(name)
            if raw is None:  # no threshold; unit scale
                continue
            if not isinstance(raw, list):
                raw = [raw] * n
            if len(raw) != n:
                raise InputError(f"{path}: field '{key}.{name}' has {len(raw)} values for "
                                 f"{n} inputs")
            if any(isinstance(x, bool) or not isinstance(x, int | float) for x in raw):
                raise InputError(f"{path}: field '{key}.{name}' must be numbers")
            v = tuple(float(x) for x in raw)
            if not all(math.isfinite(x) for x in v):
                raise InputError(f"{path}: field '{key}.{name}' has a value that is not finite")
            vals[name] = v
        if any(s <= 0 for s in vals["scale"] or ()):
            raise InputError(f"{path}: field '{key}.scale' must be positive")
        basis = cls(tuple(input_names), int(degree), vals["threshold"], vals["scale"])
        listed = doc.get("features")
        if listed is not None and (not isinstance(listed, list) or listed != basis.names):
            raise InputError(f"{path}: field '{key}.features' does not match the basis "
                             f"(expected {', '.join(basis.names)})")
        return basis


def _terms(n: int, degree: int) -> tuple[tuple[int, ...], ...]:
    out: list[tuple[int, ...]] = []
    for d in range(1, degree + 1):
        out.extend(itertools.combinations_with_replacement(range(n), d))
    return tuple(out)


def _plan(terms: tuple[tuple[int, ...], ...], n: int) -> dict[str, Any]:
    """Index arrays for evaluating the features and their derivatives without a Python loop
    over features: per degree above 1, the lower term and the factor of each term; and the
    entries of d phi / d e (see :meth:`Basis.derivative_terms`)."""
    index = {t: i for i, t in enumerate(terms)}
    degree = max(len(t) for t in terms)
    start = {d: min(i for i, t in enumerate(terms) if len(t) == d) for d in range(1, degree + 1)}
    steps = []
    for d in range(2, degree + 1):
        block = [t for t in terms if len(t) == d]
        lower = np.array([index[t[:-1]] - start[d - 1] for t in block], dtype=np.intp)
        steps.append((lower, np.array([t[-1] for t in block], dtype=np.intp)))
    df, dj, dl, dk = [], [], [], []
    for f, t in enumerate(terms):
        for j in sorted(set(t)):
            rest = list(t)
            rest.remove(j)
            df.append(f)
            dj.append(j)
            dl.append(0 if not rest else 1 + index[tuple(rest)])
            dk.append(float(t.count(j)))
    n_lower = sum(1 for t in terms if len(t) < degree)
    # the steps as runs (first, end, lower term, first e_j, end e_j): features first..end
    # are the lower term times e_j0 .. e_(j1 - 1)
    runs, at, prev = [], n, 0
    for lower, factor in steps:
        i = 0
        while i < lower.size:
            k = i
            while (k + 1 < lower.size and lower[k + 1] == lower[i]
                   and factor[k + 1] == factor[k] + 1):
                k += 1
            runs.append((at + i, at + k + 1, prev + int(lower[i]), int(factor[i]),
                         int(factor[k]) + 1))
            i = k + 1
        prev, at = at, at + lower.size
    # width[d - 1]: how many features have degree under d (d = 1 .. degree + 1)
    width = [sum(1 for t in terms if len(t) < d) for d in range(1, degree + 2)]
    width[0] = n  # e itself is always computed
    return {"steps": steps, "runs": runs, "width": width,
            "df": np.array(df, dtype=np.intp), "dj": np.array(dj, dtype=np.intp),
            "dl": np.array(dl, dtype=np.intp), "dk": np.array(dk), "n_lower": n_lower}
