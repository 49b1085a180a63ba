"""The pictures: the identify report (--report) and the validation figure's fixes."""

from __future__ import annotations

import numpy as np
import pytest

from scp.artefacts import write_parquet
from tests.test_identify import _first_order_transients, make_dataset, run_cli


def _png_size(path):
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    return img.shape[1], img.shape[0]


def test_identify_report_has_a_row_per_output_and_a_step_panel_with_transients(tmp_path,
                                                                               capsys):
    K = np.array([[0.08, -0.03], [0.02, 0.05]])
    c = np.array([1.0, -2.0])
    rng = np.random.default_rng(1)
    P = rng.uniform(0, 500, (30, 2))
    Y = np.column_stack([P @ K.T + c + rng.normal(0, 0.1, (30, 2)), np.zeros(30)])
    ds = make_dataset(tmp_path / "d.parquet", P, Y)
    static = tmp_path / "static.png"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(tmp_path / "m.yaml"), "--outputs",
                          "x,y", "--report", str(static)], capsys)
    assert rc == 0, err
    w0, h0 = _png_size(static)
    tr = tmp_path / "transients.parquet"
    write_parquet(tr, "transients", _first_order_transients(K, np.array([[0.4, 0.7],
                                                                        [0.5, 0.3]]), c))
    dyn = tmp_path / "tf.png"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(tmp_path / "m2.yaml"), "--outputs",
                          "x,y", "--transients", str(tr), "--report", str(dyn)], capsys)
    assert rc == 0, err
    w1, h1 = _png_size(dyn)
    assert h1 == h0 and w1 > w0  # one more column: the held-out step responses


def test_identify_step_example_is_held_out_and_fits(tmp_path):
    from scp.identify.stage import identify

    K = np.array([[0.08, -0.03]])
    c = np.array([1.0])
    rng = np.random.default_rng(2)
    P = rng.uniform(0, 500, (30, 2))
    Y = np.column_stack([P @ K.T + c, np.zeros(30), np.zeros(30)])
    ds = make_dataset(tmp_path / "d.parquet", P, Y)
    tr = tmp_path / "t.parquet"
    frame = _first_order_transients(np.vstack([K, K]), np.array([[0.4, 0.7]] * 2),
                                    np.array([1.0, 1.0]))
    write_parquet(tr, "transients", frame)
    examples = identify(str(ds), outputs=["x"], transients=tr).step_examples
    t, meas, sim, label = examples["x"]
    assert len(t) == len(meas) == len(sim) and "fit" in label
    # the exact first-order data is reproduced on a step it was not fitted on
    assert np.max(np.abs(meas - sim)) < 0.1 * np.ptp(meas)


def test_report_must_be_a_png_and_nothing_is_written(tmp_path, capsys):
    rng = np.random.default_rng(1)
    P = rng.uniform(0, 500, (20, 2))
    ds = make_dataset(tmp_path / "d.parquet", P, np.column_stack([P[:, :1], P[:, 1:], P[:, :1]]))
    out = tmp_path / "m.yaml"
    rc, _, err = run_cli(["identify", str(ds), "-o", str(out), "--report",
                          str(tmp_path / "fit.jpg")], capsys)
    assert rc == 2 and ".png" in err and not out.exists()


@pytest.fixture
def validation_fig():
    from scp.report import validation_figure

    rng = np.random.default_rng(0)
    target = np.column_stack([rng.uniform(-300, 300, 30), rng.uniform(-300, 300, 30),
                              rng.uniform(20, 120, 30)])
    achieved = target + rng.normal(0, 5, target.shape)
    achieved[3] = np.nan  # never settled
    err = np.linalg.norm(achieved - target, axis=1)
    e = err[np.isfinite(err)]
    summary = {"mode": "sparse", "error": {"3d": {"rms": float(np.sqrt(np.mean(e ** 2))),
                                                  "p95": float(np.percentile(e, 95)),
                                                  "max": float(e.max()), "mean": e.mean()}}}
    fig = validation_figure(target, achieved, None, np.ones(30, bool), summary, "validation",
                            model_kind="basis degree 2")
    yield fig, summary
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_validation_figure_title_states_kind_mode_and_rms(validation_fig):
    fig, summary = validation_fig
    title = fig._suptitle.get_text()
    assert "basis degree 2" in title and "mode sparse" in title
    assert f"RMS {summary['error']['3d']['rms']:.2f} mm" in title


def test_validation_views_join_targets_to_measurements_side_view_not_squashed(validation_fig):
    from matplotlib.collections import LineCollection

    fig, _ = validation_fig
    top, side, hist, dist = fig.axes[:4]
    for ax in (top, side):
        links = [c for c in ax.collections if isinstance(c, LineCollection)]
        assert len(links) == 1 and len(links[0].get_segments()) == 29  # one per measurement
    assert top.get_aspect() == 1.0 and side.get_aspect() == "auto"
    # the side view spans the z data (20-120 mm), not the x range
    lo, hi = side.get_ylim()
    assert hi - lo < 200
    # the histogram's legend is below the axes, over no bar
    leg = hist.get_legend()
    assert leg is not None and leg.get_bbox_to_anchor().y0 < hist.get_window_extent().y0
    assert "displacement" in dist.get_title() and "bend" not in dist.get_title()
