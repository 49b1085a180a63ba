"""Identification: the affine fit and its metrics (Eq. 5), continuous-time transfer-function
estimation from transients (Eq. 4 and 6, :mod:`scp.identify.tfest`), and CSV import.

Sub-modules import their heavy dependencies (scipy, pandas, control) inside functions.
"""
