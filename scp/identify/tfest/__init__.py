"""Continuous-time transfer-function estimation from step transients (MATLAB's ``tfest``).

The dynamic form of the paper's model (Sokolov et al. 2025, Eq. 4 and 6; docs/ARCHITECTURE.md)
describes each output coordinate as a multi-input single-output (MISO) sum

    X(s) = sum_j G_xj(s) P_j(s) e^{-s tau},     G_xj(s) = B_j(s) / A_j(s),

with each ``G_xj`` a continuous-time transfer function of order n = 1..3, ``A_j`` monic of
degree n and ``B_j`` of degree ``n_zeros`` (default n - 1: strictly proper, MATLAB's default
``tfest(data, np)`` and the physically right choice, because a pressure step cannot move the
tip instantly; ``n_zeros = n`` gives a biproper G). ``tau`` is one input delay per output,
shared by all inputs (the pressure regulators are alike: dead time about 44 ms), fixed or
estimated. The DC gain ``G_xj(0) = b_0 / a_0`` is the static gain K_xj of Eq. 5.

Estimation is prediction-error minimisation of the *output error* (the simulated, noise-free
model output against the measurement, as ``tfest`` does for an output-error structure). The
package is split by concept:

- :mod:`~scp.identify.tfest.segments`: the data, step segments in which the commanded input
  is piecewise constant and the system starts at rest (the fit works on deviations
  ``u - u0``, ``y - y0``), and the train/validation splits;
- :mod:`~scp.identify.tfest.model`: :class:`MisoTF`, the fitted model (simulation, DC gains,
  python-control objects, YAML documents) and :class:`TfestWarning`;
- :mod:`~scp.identify.tfest.simulate`: the exact zero-order-hold simulation kernels and the
  designs that superpose delayed step responses over all segments (sweep segments compressed
  without approximation: n_inputs residual rows per lag instead of one per sample);
- :mod:`~scp.identify.tfest.stable`: the parametrisation in which every admissible
  denominator is stable by construction (poles no slower than ``1/max_time_constant``);
- :mod:`~scp.identify.tfest.varpro`: variable projection (Golub & Pereyra 1973): numerators
  eliminated by linear least squares, denominators and delay by trust-region least squares
  with Kaufman's Jacobian;
- :mod:`~scp.identify.tfest.srivc`: the SRIVC initialisation (Young & Jakeman 1980);
- :mod:`~scp.identify.tfest.fit`: the fit driver :func:`fit_miso` (common denominator, then
  MATLAB's MISO structure with a denominator per input, kept only if it lowers the cost);
- :mod:`~scp.identify.tfest.order`: the order (1..3) chosen by :func:`select_order` on
  held-out segments (:func:`split_by_step`: no held-out step was seen in training);
- :mod:`~scp.identify.tfest.frames`: the pandas adapter :func:`segments_from_transients`.

The inputs need not be pressures: ``scp identify`` with a basis model passes the commanded
pressures through the basis (:mod:`scp.basis`) first, a Hammerstein model whose static
nonlinearity is the basis and whose G per feature has the feature's static gain as DC gain.

Identifiability: with sweep data several inputs step at once. Each G_j is identifiable only if
the input increments across the segments span every input direction. An input that never
moves is reported and its G_j left at zero (not identified, DC gain NaN); collinear or badly
conditioned increments (condition > ``max_condition`` after scaling) make
``denominator="auto"`` keep one denominator shared by all inputs of the output (the numerators,
hence the DC gains, are then minimum-norm least squares) and a note says why. Notes are kept on
the model (:attr:`MisoTF.notes`) and issued as :class:`TfestWarning`.

Fit percent is MATLAB ``compare``'s (:func:`scp.identify.metrics.fit_percent`, the one the
static fit uses too); on a set of segments it is computed on the pooled deviation signals
``y - y0``.

BLAS runs single-threaded during a fit (threadpoolctl, see
:func:`~scp.identify.tfest.simulate.single_threaded_blas`). numpy is imported at module level;
scipy, threadpoolctl and control inside functions.
"""

from __future__ import annotations

from scp.identify.metrics import fit_percent
from scp.identify.tfest.fit import ORDERS, FitOptions, fit_miso
from scp.identify.tfest.frames import segments_from_transients
from scp.identify.tfest.model import MisoTF, TfestWarning
from scp.identify.tfest.order import select_order
from scp.identify.tfest.segments import Segment, split_alternate, split_by_step

__all__ = [
    "ORDERS",
    "FitOptions",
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
