"""Identification: the affine fit and its metrics (Eq. 5), continuous-time transfer-function
estimation from transients (Eq. 4 and 6, :mod:`scp.identify.tfest`), and CSV import.

Calling the package, ``scp.identify(dataset, basis=...)``, runs the identification stage,
:func:`scp.identify.stage.identify` (see scp/_stage.py). Sub-modules import their heavy
dependencies (scipy, pandas, control) inside functions.
"""

from scp._stage import make_stage_module

make_stage_module(__name__, "scp.identify.stage:identify")
