"""The model the affine and basis kinds share: x = K phi(p) + c, linear in its coefficients.

With the identity basis (affine kind) phi(p) = p and this is the paper's Eq. 5,
x_i = sum_j K_ij p_j + c_i; the basis kind's phi is a :class:`scp.basis.Basis` (effective
pressures above a threshold and their products up to degree 3). The file's fields::

    kind: affine | basis
    basis: {degree, threshold, scale, features}      # basis kind only
    inputs, outputs
    gain:   [[...], ...]     # rows = outputs, columns = inputs (or features)
    offset: [...]
    uncertainty: {...}       # the least-squares prediction std (scp/uncertainty.py)

Also the fitting both kinds share (:func:`build`: Eq. 5's least squares on P or phi(P), with
its standard errors, condition and calibrated std) and the candidate of one basis
(:func:`candidate`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scp.basis import Basis
from scp.models.protocol import Built, Candidate, ModelBase

if TYPE_CHECKING:
    from scp.model import Channel
    from scp.uncertainty import DataRegion, LinearStd


@dataclass
class Model(ModelBase):
    """x = K phi(p) + c with per-input bounds p_min <= p <= p_max (Eq. 8).

    With the identity basis (the default) phi(p) = p and this is the paper's Eq. 5."""

    inputs: list[Channel]
    outputs: list[Channel]
    gain: np.ndarray
    offset: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)
    basis: Basis | None = None
    uncertainty: LinearStd | None = None    # the least-squares prediction std
    region: DataRegion | None = None        # the data's input region (extrapolation flags)

    def __post_init__(self) -> None:
        if self.basis is None:
            self.basis = Basis(tuple(c.name for c in self.inputs))
        self.gain = np.asarray(self.gain, dtype=float).reshape(len(self.outputs),
                                                               self.basis.n_features)
        self.offset = np.asarray(self.offset, dtype=float).reshape(len(self.outputs))

    @property
    def kind(self) -> str:  # type: ignore[override]
        return "affine" if self.basis.is_identity else "basis"

    @property
    def label(self) -> str:  # type: ignore[override]
        """'affine (Eq. 5)' or 'basis degree 2 (...)': the model in a picture's title."""
        b = self.basis
        if b.is_identity:
            return "affine (Eq. 5)"
        th = sorted({f"{v:g}" for v in (b.threshold if b.threshold is not None else [])})
        return f"basis degree {b.degree}" + (f", threshold {'/'.join(th)} kPa" if th else "")

    @property
    def fit_title(self) -> str:
        return "Eq. 5 least squares" + ("" if self.basis.is_identity else " on the basis")

    @property
    def regressors(self) -> str:  # type: ignore[override]
        return "P" if self.basis.is_identity else "phi(P)"

    @property
    def feature_names(self) -> list[str]:
        return self.basis.names

    def affine_part(self) -> tuple[np.ndarray, np.ndarray] | None:
        return (self.gain, self.offset) if self.basis.is_identity else None

    def linear_part(self) -> Model:
        return self

    def features(self, P: np.ndarray) -> np.ndarray:
        return P if self.basis.is_identity else self.basis.features(P)

    def summary_lines(self, unit: str) -> list[str]:
        b = self.basis
        if b.is_identity:
            return []
        if b.threshold is None:
            th = "none"
        elif len(set(b.threshold)) == 1:
            th = f"{b.threshold[0]:g} {unit}"
        else:  # per input: which input has which
            th = ", ".join(f"{name} {v:g}" for name, v in
                           zip(self.input_names, b.threshold, strict=True)) + f" {unit}"
        return [f"basis: degree {b.degree}, threshold {th}, {b.n_features} features "
                "(the gains per feature are in the model file)"]

    def predict(self, pressures: np.ndarray) -> np.ndarray:
        """x = K phi(p) + c (Eq. 5 for the identity basis), for a (n_inputs,) vector or an
        (N, n_inputs) batch. Row by row: a point's value does not depend on the batch it is
        evaluated in (no BLAS kernel choice by batch size), which the solvers' batch
        invariance relies on."""
        p = np.asarray(pressures, dtype=float)
        if self.basis.is_identity:
            out = np.einsum("Nn,mn->Nm", np.atleast_2d(p), self.gain) + self.offset
        else:  # features-major, the sum over features in order (Basis._monomials_t)
            out = np.einsum("fN,mf->mN", self.basis.features_t(p), self.gain)
            out = np.ascontiguousarray(out.T) + self.offset
        return out[0] if p.ndim == 1 else out

    def jacobian(self, pressures: np.ndarray) -> np.ndarray:
        """dx/dp: (N, n_outputs, n_inputs) for an (N, n_inputs) batch ((m, n) for a vector).

        dx_i/dp_j = sum_f K_if d phi_f/d e_j * de_j/dp_j, with d phi_f / d e_j a constant or a
        lower-degree feature (:meth:`Basis.derivative_terms`): one contraction of the
        lower features with a (lower, outputs, inputs) coefficient array, row by row."""
        p = np.asarray(pressures, dtype=float)
        P = np.atleast_2d(p)
        m, n = len(self.outputs), len(self.inputs)
        if self.basis.is_identity:
            J = np.broadcast_to(self.gain, (P.shape[0], m, n)).copy()
        else:
            e, de = self.basis.effective(P)
            df, dj, dl, dk = self.basis.derivative_terms()
            L = 1 + self.basis._plan["n_lower"]  # [1, features of lower degree]
            low = self.basis._monomials_t(e, below=self.basis.degree, ones=True)[:L]
            D = np.zeros((L, m, n))
            D[dl, :, dj] = (self.gain[:, df] * dk).T  # each (lower term, input) occurs once
            J = np.einsum("lN,lk->kN", low, D.reshape(L, m * n))  # in order, as predict
            J = np.ascontiguousarray(J.T).reshape(-1, m, n)
            J *= de[:, None, :]
        return J[0] if p.ndim == 1 else J

    def predict_std(self, pressures: np.ndarray) -> np.ndarray:
        """Predictive standard deviation of a measurement per output, (N, m) ((m,) for a
        vector): the least-squares prediction interval's; NaN for a model without one
        (written by hand)."""
        if self.uncertainty is None:
            return super().predict_std(pressures)
        p = np.asarray(pressures, dtype=float)
        out = self.uncertainty.predict_std(self.features(np.atleast_2d(p)))
        return out[0] if p.ndim == 1 else out

    def coefficient_std(self, P: np.ndarray) -> np.ndarray | None:
        """The std of the prediction from the coefficients' uncertainty alone (a GP's mean)."""
        if self.uncertainty is None:
            return None
        return self.uncertainty.parameter_std(self.features(P))

    # ------------------------------------------------------------ files
    def doc_head(self) -> dict[str, Any]:
        return {} if self.basis.is_identity else {"basis": self.basis.to_doc()}

    def doc_body(self) -> dict[str, Any]:
        return {"gain": self.gain.tolist(), "offset": self.offset.tolist()}

    def doc_tail(self) -> dict[str, Any]:
        return {} if self.uncertainty is None else {"uncertainty": self.uncertainty.to_doc()}

    def to_doc(self) -> dict[str, Any]:
        return self.layout(self.doc_head(), self.doc_body(), self.doc_tail())

    def json_keys(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return tuple(self.doc_head()), ("gain", "offset")


def from_doc(doc: dict[str, Any], inputs: list[Channel], outputs: list[Channel], path: Path,
             kind: str) -> Model:
    """The linear model of a file's ``basis`` (if any), ``gain``, ``offset`` and
    ``uncertainty`` (``kind`` is the file's, for the messages)."""
    from scp.artefacts import field as field_
    from scp.model import matrix

    basis = None
    if "basis" in doc:
        basis = Basis.from_doc(doc["basis"], [c.name for c in inputs], path)
    elif kind == "basis":
        raise _missing(path, "basis", kind)
    n_cols = len(inputs) if basis is None else basis.n_features
    gain = matrix(field_(doc, "gain", path), (len(outputs), n_cols), path, "gain")
    offset = matrix(field_(doc, "offset", path), (len(outputs),), path, "offset")
    unc = None
    if doc.get("uncertainty") is not None:
        from scp.uncertainty import LinearStd

        unc = LinearStd.from_doc(doc["uncertainty"], n_cols, len(outputs), path)
    return Model(inputs, outputs, gain, offset, basis=basis, uncertainty=unc)


def _missing(path: Path, key: str, kind: str) -> Exception:
    from scp.errors import InputError

    return InputError(f"{path}: field '{key}' is missing (kind: {kind})")


# ---------------------------------------------------------------- fitting
def candidate(ctx: Any, name: str, basis: Basis | None, row: dict[str, Any],
              t0: float) -> Candidate:
    """The least-squares candidate on features phi(P) (P itself for ``basis`` None),
    cross-validated on the context's folds; it can serve as a mean (``refit``)."""
    from scp.models.lsq import cv_lsq, lsq_fit, regression_matrix

    P, Y = ctx.data.P, ctx.data.Y
    F = P if basis is None else basis.features(P)

    def refit(train: np.ndarray):
        th = lsq_fit(F[train], Y[train])
        return lambda rows: regression_matrix(F[rows]) @ th

    c = Candidate(name, cv_lsq(F, Y, ctx.folds), row=row, state=basis, refit=refit)
    c.seconds = time.perf_counter() - t0
    return c


def is_eq5(basis: Basis, lo: np.ndarray) -> bool:
    """A degree-1 basis with no input ever below its threshold is Eq. 5 itself, which the
    exact affine solver inverts."""
    return basis.degree == 1 and bool(np.all(np.asarray(basis.threshold) <= lo))


def method(basis: Basis | None) -> str:
    if basis is None:
        return "ordinary least squares with an intercept (Eq. 5)"
    return (f"ordinary least squares with an intercept on a degree-{basis.degree} "
            f"basis of effective pressures (Eq. 5 with phi(p) for p)")


def build(ctx: Any, basis: Basis | None, mean: bool = False) -> Built:
    """Eq. 5 on P (``basis`` None, or a basis that is Eq. 5 itself) or on phi(P), on all
    data, with its metrics' ingredients; the std calibrated on held-out residuals (as a
    GP's mean: not calibrated, the GP calibrates its own)."""
    from scp.identify.affine import fit_affine
    from scp.models.lsq import linear_std, lsq_fit, single_threaded_blas

    data = ctx.data
    if basis is not None and is_eq5(basis, ctx.lo):
        basis = None
    names = [c.name for c in data.inputs] if basis is None else basis.names
    F = data.P if basis is None else basis.features(data.P)
    fit = fit_affine(F, data.Y, folds=ctx.n_folds, seed=ctx.seed, input_names=names)
    unc = None
    if fit.cv_predictions is not None:
        with single_threaded_blas():
            unc = linear_std(F, data.Y, lsq_fit(F, data.Y),
                             None if mean else fit.cv_predictions)
    model = Model(data.inputs, data.outputs, fit.gain, fit.offset, basis=basis,
                  uncertainty=unc)
    ident = {"method": method(basis),
             "condition": _finite_or_none(fit.condition),
             "condition_scaled": _finite_or_none(fit.condition_scaled),
             "residual_dof": int(data.n_configurations - F.shape[1] - 1),
             "folds": fit.folds}
    return Built(model, fit.predictions, fit.cv_predictions, ident,
                 [(m.gain_stderr, m.offset_stderr) for m in fit.metrics])


def _finite_or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def describe(doc: dict[str, Any]) -> dict[str, Any]:
    """The basis in brief, for ``scp describe`` (nothing for Eq. 5)."""
    basis = doc.get("basis")
    if not isinstance(basis, dict):
        return {}
    feats = basis.get("features") or []
    return {"basis": {"degree": basis.get("degree"), "threshold": basis.get("threshold"),
                      "features": len(feats)}}


def describe_line(contents: dict[str, Any]) -> str:
    from scp.describe import fmt

    basis = contents.get("basis")
    return (f", degree {basis['degree']}, threshold {fmt(basis['threshold'], 0)} kPa, "
            f"{basis['features']} features") if basis else ""


def describe_candidate(row: dict[str, Any]) -> str:
    """One line for a least-squares (or mean) row of the selection table."""
    b_ = row.get("basis")
    if b_ is None:
        return "Eq. 5 (the paper's model)"
    if b_ == "affine":
        return "mean Eq. 5"
    th = sorted({f"{v:g}" for v in b_["threshold"]})
    return f"degree {b_['degree']}, threshold {'/'.join(th)}"


class LinearKind:
    """What the affine and basis kinds share: a :class:`Model` built by least squares on
    the candidate's basis (``Candidate.state``; None for Eq. 5), its file and describe."""

    name = ""
    uses: tuple[str, ...] = ()
    required_keys: tuple[str, ...] = ("gain", "offset")

    def implied_by(self, given: dict[str, Any]) -> bool:
        return False

    def applicable(self, ctx: Any) -> str | None:
        return None

    def build(self, ctx: Any, cand: Candidate, mean: bool = False) -> Built:
        return build(ctx, cand.state, mean)

    def from_doc(self, doc: dict[str, Any], inputs: list, outputs: list, path: Any) -> Model:
        return from_doc(doc, inputs, outputs, path, self.name)

    describe = staticmethod(describe)
    describe_line = staticmethod(describe_line)
    describe_candidate = staticmethod(describe_candidate)
