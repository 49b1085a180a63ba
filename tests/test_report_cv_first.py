"""The identify report (``fit.png``) leads with the cross-validated figures and labels the
in-sample ones (issue 20: a gp's "fit 100 %, 3-D RMS 0.01 mm" is in-sample)."""

from __future__ import annotations

import pandas as pd

from scp.model import load_model
from scp.report import identify_figure


def _texts(fig) -> list[str]:
    out = [t.get_text() for t in fig.texts]
    for ax in fig.axes:
        out.append(ax.get_title())
        leg = ax.get_legend()
        if leg is not None:
            out += [t.get_text() for t in leg.get_texts()]
    return out


def test_fit_png_puts_cross_validated_first_and_labels_in_sample(sim_small):
    model = load_model(sim_small.model)
    frame = pd.read_parquet(sim_small.dataset)
    P = frame[[c.column for c in model.inputs]].to_numpy(float)
    Y = frame[[c.column for c in model.outputs]].to_numpy(float)
    pe = model.extra["position_error"]
    assert pe.get("cross_validated"), "the fixture's model has cross-validated figures"
    fig = identify_figure(model, P, Y, model.predict(P), None, "t")
    texts = _texts(fig)
    sub = next(t for t in texts if "3-D RMS" in t)
    cv = f"cross-validated 3-D RMS {pe['cross_validated']['rms']:.2f}"
    assert cv in sub and f"(in-sample {pe['fit']['rms']:.2f})" in sub
    assert sub.index(cv) < sub.index("in-sample")
    heads = [t for t in texts if t.startswith("x: ")]
    assert heads and heads[0].startswith("x: CV fit ") and "(in-sample fit " in heads[0]
    assert "in-sample" in texts and "fit" not in texts          # the legend says which
