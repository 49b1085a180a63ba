"""The pictures scp draws (matplotlib, headless), with one shared look.

* :func:`validation_png`: where the tip went against where it was sent (top and side
  views, each target joined to its measurement), the error distribution, and the error
  against the target's displacement from the rest pose; the title states model kind,
  solver mode and the 3-D RMS error.
* :func:`identify_png`: the fit of ``scp identify --report``: per output, predicted
  (in-sample and cross-validated) against measured with fit % and CV RMSE, the residuals
  against each input, and for transfer functions (Eq. 4/6) a held-out step response
  against its measurement.

Shared styling lives here (:data:`COLORS`, :func:`new_figure`, :func:`save`,
:func:`style_axes`, :func:`error_hist`, :func:`joined_views`) so every picture (also
reach's) looks the same. matplotlib is imported inside the functions (never at start-up).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from scp.artefacts import atomic_path

#: one palette for every picture: targets, what was achieved/predicted, truth, errors
COLORS = {"target": "tab:blue", "achieved": "tab:orange", "truth": "black",
          "cv": "tab:green", "bad": "tab:red", "rms": "tab:red", "p95": "tab:purple",
          "link": "0.45", "model": "tab:blue", "measured": "0.35"}
DPI = 110


def model_label(model: Any) -> str:
    """'affine (Eq. 5)' or 'basis degree 2 (...)': the model in a picture's title (the
    model's own ``label``)."""
    return getattr(model, "label", None) or "affine (Eq. 5)"


def new_figure(nrows: int, ncols: int, title: str, subtitle: str | None = None,
               size: tuple[float, float] | None = None) -> tuple[Any, Any]:
    """A figure with the shared look: constrained layout, bold title, optional subtitle."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(nrows, ncols, figsize=size or (5.5 * ncols, 4.5 * nrows),
                             constrained_layout=True, squeeze=False)
    fig.suptitle(title if not subtitle else f"{title}\n{subtitle}", fontsize=12,
                 fontweight="bold")
    return fig, axes


def style_axes(ax: Any, title: str, xlabel: str, ylabel: str, legend: bool = True,
               legend_loc: str = "best") -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc=legend_loc, framealpha=0.85)


def save(fig: Any, path: str | os.PathLike) -> None:
    """Write the figure as a PNG atomically and free it."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=DPI, format="png")
    plt.close(fig)


def joined_views(axes: Any, target: np.ndarray, achieved: np.ndarray,
                 reachable: np.ndarray | None = None, achieved_label: str = "measured",
                 views: tuple = ((0, 1, "top view (x-y)", True),
                                 (0, 2, "side view (x-z)", False))) -> None:
    """Top and side views: each target (circle) joined by a line to where the tip went
    (dot). The top view keeps equal axes (x and y span alike); the side view does not, so
    a shallow z range is not squashed into a band."""
    from matplotlib.collections import LineCollection

    target = np.asarray(target, dtype=float)
    achieved = np.asarray(achieved, dtype=float)
    reachable = np.ones(len(target), bool) if reachable is None else np.asarray(reachable)
    ok = np.all(np.isfinite(achieved), axis=1)
    names = "xyz"
    for ax, (a, b, name, equal) in zip(axes, views, strict=False):
        if target.shape[1] <= max(a, b):
            ax.set_visible(False)
            continue
        segs = np.stack([target[ok][:, [a, b]], achieved[ok][:, [a, b]]], axis=1)
        ax.add_collection(LineCollection(segs, colors=COLORS["link"], linewidths=1.0,
                                         zorder=1, label=f"target → {achieved_label}"))
        ax.scatter(target[reachable, a], target[reachable, b], s=30, facecolors="none",
                   edgecolors=COLORS["target"], label="target", zorder=2)
        if (~reachable).any():
            ax.scatter(target[~reachable, a], target[~reachable, b], s=30, marker="x",
                       color=COLORS["bad"], label="target (unreachable)", zorder=2)
        ax.scatter(achieved[ok, a], achieved[ok, b], s=12, color=COLORS["achieved"],
                   label=achieved_label, zorder=3)
        if equal:
            ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        style_axes(ax, name, f"{names[a]} [mm]", f"{names[b]} [mm]")


def error_hist(ax: Any, errors: np.ndarray, label: str, truth_errors: np.ndarray | None = None,
               rms: float | None = None, p95: float | None = None) -> None:
    """Histogram of 3-D errors with RMS and 95 % lines; the legend sits below the axes so it
    never covers a bar."""
    errors = np.asarray(errors, dtype=float)
    errors = errors[np.isfinite(errors)]
    bins = max(5, min(30, int(np.sqrt(max(errors.size, 1))) + 3))
    ax.hist(errors, bins=bins, color=COLORS["achieved"], alpha=0.8, label=label)
    if truth_errors is not None:
        ax.hist(truth_errors[np.isfinite(truth_errors)], bins=bins, histtype="step",
                color=COLORS["truth"], lw=1.5, label="noise-free truth - target")
    if rms is not None:
        ax.axvline(rms, color=COLORS["rms"], ls="--", lw=1, label=f"RMS {rms:.2f} mm")
    if p95 is not None:
        ax.axvline(p95, color=COLORS["p95"], ls=":", lw=1, label=f"95 % {p95:.2f} mm")
    style_axes(ax, "error distribution", "3-D error [mm]", "targets", legend=False)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2,
              frameon=False)


def validation_png(path: str | os.PathLike, *args: Any, **kwargs: Any) -> None:
    """Write the four-panel validation report (:func:`validation_figure`) as a PNG."""
    save(validation_figure(*args, **kwargs), path)


def validation_figure(target: np.ndarray, achieved: np.ndarray, truth: np.ndarray | None,
                      reachable: np.ndarray, summary: dict[str, Any], title: str,
                      achieved_label: str = "measured", model_kind: str | None = None) -> Any:
    """The four-panel validation report (a matplotlib Figure)."""
    target = np.asarray(target, dtype=float)
    achieved = np.asarray(achieved, dtype=float)
    reachable = np.asarray(reachable, dtype=bool)
    ok = np.all(np.isfinite(achieved), axis=1)
    err = np.linalg.norm(achieved - target, axis=1)
    e3 = (summary.get("error") or {}).get("3d") or {}
    parts = []
    if model_kind:
        parts.append(f"model {model_kind}")
    if summary.get("mode"):
        parts.append(f"mode {summary['mode']}")
    if e3:
        parts.append(f"3-D RMS {e3['rms']:.2f} mm, 95 % {e3['p95']:.2f} mm, "
                     f"max {e3['max']:.2f} mm")
    fig, axes = new_figure(2, 2, title, ", ".join(parts) or None, size=(11, 9.5))
    joined_views(axes[0], target, achieved, reachable, achieved_label)
    terr = None
    if truth is not None:
        terr = np.linalg.norm(np.asarray(truth) - target, axis=1)[reachable]
    error_hist(axes[1, 0], err[ok & reachable], f"{achieved_label} - target", terr,
               e3.get("rms"), e3.get("p95"))
    ax = axes[1, 1]
    # targets are relative to the calibration's zero (the vented, straight arm), so |target|
    # is how far the arm was asked to move from its rest pose
    dist = np.linalg.norm(target[:, :3], axis=1)
    ax.scatter(dist[ok & reachable], err[ok & reachable], s=14, color=COLORS["achieved"],
               label=achieved_label)
    if truth is not None:
        ax.scatter(dist[reachable], terr, s=12, marker="+", color=COLORS["truth"],
                   label="noise-free truth")
    style_axes(ax, "error against displacement from the rest pose",
               "target's distance from the rest (zero) pose [mm]", "3-D error [mm]")
    return fig


# ---------------------------------------------------------------- identify report
def identify_png(path: str | os.PathLike, *args: Any, **kwargs: Any) -> None:
    """Write the identify report (:func:`identify_figure`) as a PNG."""
    save(identify_figure(*args, **kwargs), path)


def identify_figure(model: Any, P: np.ndarray, Y: np.ndarray, predictions: np.ndarray,
                    cv_predictions: np.ndarray | None, title: str,
                    step_examples: dict[str, Any] | None = None) -> Any:
    """The identify report (a matplotlib Figure): one row per output.

    Columns: predicted against measured (in-sample and cross-validated, with the identity
    line, fit % and CV RMSE from the model's metrics); the residual (measured - predicted)
    against each input; and, when ``step_examples`` has the output, a held-out step
    response: ``{output: (t, measured, simulated, label)}`` from the transfer function of
    Eq. 4/6 on a step never used in its fit.
    """
    P = np.asarray(P, dtype=float)
    Y = np.asarray(Y, dtype=float)
    pred = np.asarray(predictions, dtype=float)
    outs = model.outputs
    ins = model.inputs
    steps = step_examples or {}
    has_tf = any(ch.name in steps for ch in outs)
    # a model that knows its arm's shape (the pcc kind) draws it: one projection a row
    shape = getattr(model, "backbone", None)
    has_shape = callable(shape) and len(outs) == 3
    ncols = 1 + len(ins) + (1 if has_tf else 0) + (1 if has_shape else 0)
    metrics = model.extra.get("metrics", {}) if hasattr(model, "extra") else {}
    kind = model_label(model)
    pe = (model.extra.get("position_error") or {}) if hasattr(model, "extra") else {}
    sub = f"model {kind}, {len(Y)} configurations"
    if pe.get("fit"):
        # the cross-validated figure first: the in-sample one of a flexible model (a gp
        # interpolates its data) says nothing about a new configuration
        unit = pe.get("unit", "")
        if pe.get("cross_validated"):
            sub += (f"; cross-validated 3-D RMS {pe['cross_validated']['rms']:.2f} {unit} "
                    f"(in-sample {pe['fit']['rms']:.2f})")
        else:
            sub += f"; in-sample 3-D RMS {pe['fit']['rms']:.2f} {unit}"
    fig, axes = new_figure(len(outs), ncols, title, sub,
                           size=(3.3 * ncols + 1.5, 3.2 * len(outs) + 0.8))
    for i, ch in enumerate(outs):
        unit = f" [{ch.unit}]" if ch.unit else ""
        m = metrics.get(ch.name, {})
        ax = axes[i, 0]
        lo = float(np.nanmin([Y[:, i].min(), pred[:, i].min()]))
        hi = float(np.nanmax([Y[:, i].max(), pred[:, i].max()]))
        ax.plot([lo, hi], [lo, hi], color=COLORS["link"], lw=1, zorder=1)
        if cv_predictions is not None:
            ax.scatter(Y[:, i], np.asarray(cv_predictions)[:, i], s=8, color=COLORS["cv"],
                       alpha=0.6, label="cross-validated", zorder=2)
        ax.scatter(Y[:, i], pred[:, i], s=8, color=COLORS["achieved"], label="in-sample",
                   zorder=3)
        ax.set_aspect("equal", adjustable="datalim")
        fit = f"{m.get('fit_percent', float('nan')):.1f} %"
        if m.get("cv_rmse") is not None:
            cv = m.get("cv_fit_percent")
            head = f"{ch.name}: CV fit {cv:.1f} %, " if cv is not None else f"{ch.name}: "
            head += (f"CV RMSE {m['cv_rmse']:.2f}{unit.strip(' []') and ' ' + ch.unit} "
                     f"(in-sample fit {fit})")
        else:
            head = f"{ch.name}: in-sample fit {fit}"
        style_axes(ax, head, f"measured {ch.name}{unit}", f"predicted {ch.name}{unit}",
                   legend_loc="upper left")
        res = Y[:, i] - pred[:, i]
        for j, inp in enumerate(ins):
            ax = axes[i, 1 + j]
            ax.axhline(0.0, color=COLORS["link"], lw=1)
            ax.scatter(P[:, j], res, s=6, color=COLORS["achieved"], alpha=0.7)
            if cv_predictions is not None:
                ax.scatter(P[:, j], Y[:, i] - np.asarray(cv_predictions)[:, i], s=4,
                           color=COLORS["cv"], alpha=0.35)
            iu = f" [{inp.unit}]" if inp.unit else ""
            style_axes(ax, f"{ch.name} residual vs {inp.name}", f"{inp.name}{iu}",
                       f"measured - predicted{unit}" if j == 0 else "", legend=False)
        if has_shape:
            _backbone_panel(axes[i, ncols - 1], shape, P, Y, outs, i)
        if has_tf:
            ax = axes[i, 1 + len(ins)]
            if ch.name in steps:
                t, meas, sim, label = steps[ch.name]
                ax.plot(t, meas, color=COLORS["measured"], lw=1, label="measured")
                ax.plot(t, sim, color=COLORS["model"], lw=1.5, label="transfer function")
                style_axes(ax, f"{ch.name}: held-out step {label}", "time since command [s]",
                           f"{ch.name}{unit}", legend_loc="best")
            else:
                ax.set_visible(False)
    return fig


def _backbone_panel(ax: Any, shape: Any, P: np.ndarray, Y: np.ndarray, outs: Any,
                    row: int, n: int = 6) -> None:
    """The fitted arm's backbone at ``n`` of the measured configurations (the most and least
    bent first), projected on plane ``row`` (x-z, y-z, x-y), with those measured tips."""
    a, b = ((0, 2), (1, 2), (0, 1))[row]
    spread = np.linalg.norm(Y - np.median(Y, axis=0), axis=1)
    order = np.argsort(spread)
    pick = np.unique(order[np.linspace(0, len(order) - 1, n).astype(int)])
    lines = shape(P[pick])
    for k, idx in enumerate(pick):
        ax.plot(lines[k, :, a], lines[k, :, b], color=COLORS["model"], lw=1.2,
                label="fitted backbone" if k == 0 else None)
        ax.scatter(Y[idx, a], Y[idx, b], s=14, color=COLORS["measured"], zorder=3,
                   label="measured tip" if k == 0 else None)
    ax.set_aspect("equal", adjustable="datalim")
    unit = f" [{outs[a].unit}]" if outs[a].unit else ""
    style_axes(ax, f"fitted arm, {outs[a].name}-{outs[b].name}", f"{outs[a].name}{unit}",
               f"{outs[b].name}{unit}", legend=row == 0, legend_loc="best")


# ---------------------------------------------------------------- reach report
def reach_figure(path: str | os.PathLike, result: Any, title: str) -> None:
    """The ``scp reach`` figure (atomically), in the shared look: the measured error against
    iteration, one line per target, the median bold and the tolerance marked; and the final
    errors on a top view (each target a circle, its final error by colour, not converged as
    crosses).

    result: a :class:`scp.reach.ReachResult`."""
    by: dict[int, list[Any]] = {}
    for r in result.iterations:
        by.setdefault(r.target, []).append(r)
    n_it = max([r.iteration for r in result.iterations], default=0)
    n_conv = sum(bool(t.converged) for t in result.targets)
    fig, axes = new_figure(1, 2, title, f"{n_conv} of {len(result.targets)} targets within "
                           f"{result.tol_mm:g} mm", size=(12, 5.6))
    ax, top = axes[0, 0], axes[0, 1]
    curves = np.full((len(result.targets), n_it + 1), np.nan)
    for k, t in enumerate(result.targets):
        rows = sorted(by.get(t.index, []), key=lambda r: r.iteration)
        best = np.inf
        its, errs = [], []
        for r in rows:
            if r.clean:
                best = min(best, r.error_mm)
            if np.isfinite(best):
                its.append(r.iteration)
                errs.append(best)
        if its:
            ax.plot(its, errs, color=COLORS["bad"] if not t.converged else COLORS["link"],
                    lw=0.8, alpha=0.7)
            curves[k, its[0]:] = np.interp(np.arange(its[0], n_it + 1), its, errs,
                                           right=errs[-1])
    with np.errstate(all="ignore"):
        med = np.nanmedian(curves, axis=0) if len(result.targets) else np.zeros(0)
    ax.plot(np.arange(n_it + 1), med, color=COLORS["truth"], lw=2.5, label="median")
    ax.axhline(result.tol_mm, color=COLORS["cv"], ls="--", lw=1.2,
               label=f"tolerance {result.tol_mm:g} mm")
    ax.set_yscale("log")
    style_axes(ax, "error against iteration (red: not converged)",
               "iteration (0: open loop)", "best measured 3-D error so far [mm]")
    ax.grid(alpha=0.3, which="both")
    T = np.array([t.target for t in result.targets]).reshape(len(result.targets), -1)
    err = np.array([t.error_mm for t in result.targets], dtype=float)
    conv = np.array([t.converged for t in result.targets], dtype=bool)
    if T.shape[1] >= 2 and len(T):
        sc = top.scatter(T[conv, 0], T[conv, 1], c=err[conv], cmap="viridis", s=30,
                         vmin=0, vmax=max(result.tol_mm, float(np.nanmax(err[conv]))
                                          if conv.any() else result.tol_mm))
        fig.colorbar(sc, ax=top, label="final measured error [mm]")
        if (~conv).any():
            top.scatter(T[~conv, 0], T[~conv, 1], marker="x", color=COLORS["bad"], s=40,
                        label="not converged")
        top.set_aspect("equal", adjustable="datalim")
    style_axes(top, "final errors, top view", "target x [mm]", "target y [mm]")
    save(fig, path)


def workspace_png(path: str | os.PathLike, ws: Any) -> None:
    """The workspace's three orthogonal projections (scp/workspace.py): samples per voxel
    column (log shading), the model's prediction at its measured configurations over it."""
    from matplotlib.colors import LogNorm

    s = ws.summary
    vol = (f"{s['volume_cm3']:.4g} cm^3" if s.get("volume_cm3") is not None
           else f"{s['volume']:.4g} {ws.unit}^3")
    inside = s.get("inside_data_region")
    fig, axes = new_figure(
        1, 3, f"workspace: {s['samples']:,} Sobol samples through "
              f"{ws.model_label or 'the model'}",
        f"reachable volume {vol} at voxel {s['voxel']:g} {ws.unit}"
        + (f"; {100 * inside:.1f} % of it inside the data region" if inside is not None
           else "; the model has no data region"), size=(16, 5.2))
    u = f" [{ws.unit}]" if ws.unit else ""
    for ax, (a, b) in zip(axes[0], ((0, 1), (0, 2), (1, 2)), strict=True):
        img, ea, eb = ws.occupancy.projection(a, b)
        img = np.where(img > 0, img, np.nan)
        mesh = ax.pcolormesh(ea, eb, img.T, cmap="Blues", norm=LogNorm(), shading="flat")
        if ws.measured is not None:
            ax.scatter(ws.measured[:, a], ws.measured[:, b], s=6, c=COLORS["achieved"],
                       edgecolors="none", label="model at measured configurations")
        ax.set_aspect("equal", adjustable="datalim")
        na, nb = ws.output_names[a], ws.output_names[b]
        style_axes(ax, f"{na}-{nb} projection", f"{na}{u}", f"{nb}{u}")
    fig.colorbar(mesh, ax=axes[0].tolist(), label="samples per voxel column", shrink=0.85)
    save(fig, path)
