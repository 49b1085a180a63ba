"""The MISO transfer-function model of one output (the paper's Eq. 6) and its caveats.

:class:`MisoTF` holds ``Y = sum_j B_j/A_j e^{-s tau} U_j``, simulates it exactly on
:class:`~scp.identify.tfest.segments.Segment` data (the kernels of
:mod:`scp.identify.tfest.simulate`) or with python-control, scores it with
:func:`scp.identify.metrics.fit_percent` and round-trips through a plain dict for YAML.
numpy at module level; control inside functions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scp.errors import FitWarning, InputError
from scp.identify.metrics import fit_percent
from scp.identify.tfest.segments import Segment, as_array, check_segments
from scp.identify.tfest.simulate import Design, single_threaded_blas

__all__ = ["MisoTF", "TfestWarning"]


class TfestWarning(FitWarning):
    """A caveat about an estimate (an input never varied, collinear steps, weak excitation);
    one of scp's warning categories (:class:`scp.errors.FitWarning`)."""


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
            b = as_array(b, f"transfer function: field 'numerators[{j}]'", ndim=1)
            a = as_array(a, f"transfer function: field 'denominators[{j}]'", ndim=1)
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
        return self.deviations_on(Design(segments, self.n_inputs, time_unit=1.0))

    def deviations_on(self, design: Design) -> np.ndarray:
        """Simulated deviations from y0 on the rows of a :class:`Design` of segments (any time
        unit), so that several models can be scored on one design."""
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
        segs = check_segments(segments, "evaluate")
        for s in segs:
            self._check_segment(s)
        y = np.concatenate([s.y - s.y0 for s in segs])
        with single_threaded_blas():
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
