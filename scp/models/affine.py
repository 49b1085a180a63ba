"""The affine kind: the paper's Eq. 5, x = K p + c, fitted by least squares.

The model is :class:`scp.models.linear.Model` with the identity basis; the fit and its
metrics are scp/identify/affine.py's (standard errors, condition, identifiability warnings).
"""

from __future__ import annotations

import time
from typing import Any

from scp.models import linear
from scp.models.protocol import Candidate, KindOption


class AffineKind(linear.LinearKind):
    name = "affine"
    label = "Eq. 5 (the paper's model)"
    simplicity = 0
    options: tuple[KindOption, ...] = ()
    doc_keys = ("gain", "offset", "uncertainty")

    def candidates(self, ctx: Any) -> list[Candidate]:
        return [linear.candidate(ctx, self.name, None, {}, time.perf_counter())]


KIND = AffineKind()
