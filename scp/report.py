"""The validation picture (matplotlib, headless): where the tip went against where it was
sent, the error distribution, and the error against distance from the straight pose."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from scp.artefacts import atomic_path


def validation_png(path: str | os.PathLike, target: np.ndarray, achieved: np.ndarray,
                   truth: np.ndarray | None, reachable: np.ndarray, summary: dict[str, Any],
                   title: str, achieved_label: str = "measured") -> None:
    """Write the four-panel validation report as a PNG (atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    target = np.asarray(target, dtype=float)
    achieved = np.asarray(achieved, dtype=float)
    ok = np.all(np.isfinite(achieved), axis=1)
    err = np.linalg.norm(achieved - target, axis=1)
    fig, axes = plt.subplots(2, 2, figsize=(11, 9), constrained_layout=True)
    fig.suptitle(title)
    views = [((0, 1), "x [mm]", "y [mm]", "top view (x-y)"),
             ((0, 2), "x [mm]", "z [mm]", "side view (x-z)")]
    for ax, ((a, b), la, lb, name) in zip(axes[0], views, strict=True):
        if target.shape[1] <= max(a, b):
            ax.set_visible(False)
            continue
        for i in np.flatnonzero(ok):
            ax.plot([target[i, a], achieved[i, a]], [target[i, b], achieved[i, b]],
                    color="0.6", lw=0.8, zorder=1)
        ax.scatter(target[reachable, a], target[reachable, b], s=28, facecolors="none",
                   edgecolors="tab:blue", label="target", zorder=2)
        if (~reachable).any():
            ax.scatter(target[~reachable, a], target[~reachable, b], s=28, marker="x",
                       color="tab:red", label="target (unreachable)", zorder=2)
        ax.scatter(achieved[ok, a], achieved[ok, b], s=10, color="tab:orange",
                   label=achieved_label, zorder=3)
        ax.set_xlabel(la)
        ax.set_ylabel(lb)
        ax.set_title(name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    ax = axes[1, 0]
    bins = max(5, min(30, int(np.sqrt(max(ok.sum(), 1))) + 3))
    ax.hist(err[ok & reachable], bins=bins, color="tab:orange", alpha=0.8,
            label=f"{achieved_label} - target")
    if truth is not None:
        terr = np.linalg.norm(np.asarray(truth) - target, axis=1)
        ax.hist(terr[reachable], bins=bins, histtype="step", color="k", lw=1.5,
                label="noise-free truth - target")
    e3 = summary.get("error", {}).get("3d")
    if e3:
        ax.axvline(e3["rms"], color="tab:red", ls="--", lw=1, label=f"RMS {e3['rms']:.2f} mm")
        ax.axvline(e3["p95"], color="tab:purple", ls=":", lw=1, label=f"95 % {e3['p95']:.2f} mm")
    ax.set_xlabel("3-D error [mm]")
    ax.set_ylabel("targets")
    ax.set_title("error distribution")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1, 1]
    dist = np.linalg.norm(target[:, :3], axis=1)
    ax.scatter(dist[ok & reachable], err[ok & reachable], s=14, color="tab:orange",
               label=achieved_label)
    if truth is not None:
        ax.scatter(dist[reachable], terr[reachable], s=10, marker="+", color="k",
                   label="noise-free truth")
    ax.set_xlabel("target distance from the straight (zero) pose [mm]")
    ax.set_ylabel("3-D error [mm]")
    ax.set_title("error against bend")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def reach_figure(path: str | os.PathLike, result: Any, title: str) -> None:
    """The ``scp reach`` figure (atomically): the measured error against iteration, one line
    per target, the median bold and the tolerance marked; and the final errors on a top
    view (each target a circle, its final error by colour, not converged as crosses).

    result: a :class:`scp.reach.ReachResult`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, top) = plt.subplots(1, 2, figsize=(12, 5.2), constrained_layout=True)
    fig.suptitle(title)
    by: dict[int, list[Any]] = {}
    for r in result.iterations:
        by.setdefault(r.target, []).append(r)
    n_it = max([r.iteration for r in result.iterations], default=0)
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
            ax.plot(its, errs, color="tab:red" if not t.converged else "0.55", lw=0.8,
                    alpha=0.7)
            curves[k, its[0]:] = np.interp(np.arange(its[0], n_it + 1), its, errs,
                                           right=errs[-1])
    with np.errstate(all="ignore"):
        med = np.nanmedian(curves, axis=0) if len(result.targets) else np.zeros(0)
    ax.plot(np.arange(n_it + 1), med, color="k", lw=2.5, label="median")
    ax.axhline(result.tol_mm, color="tab:green", ls="--", lw=1.2,
               label=f"tolerance {result.tol_mm:g} mm")
    ax.set_yscale("log")
    ax.set_xlabel("iteration (0: open loop)")
    ax.set_ylabel("best measured 3-D error so far [mm]")
    ax.set_title("error against iteration (red: not converged)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    T = np.array([t.target for t in result.targets]).reshape(len(result.targets), -1)
    err = np.array([t.error_mm for t in result.targets], dtype=float)
    conv = np.array([t.converged for t in result.targets], dtype=bool)
    if T.shape[1] >= 2 and len(T):
        sc = top.scatter(T[conv, 0], T[conv, 1], c=err[conv], cmap="viridis", s=30,
                         vmin=0, vmax=max(result.tol_mm, float(np.nanmax(err[conv]))
                                          if conv.any() else result.tol_mm))
        fig.colorbar(sc, ax=top, label="final measured error [mm]")
        if (~conv).any():
            top.scatter(T[~conv, 0], T[~conv, 1], marker="x", color="tab:red", s=40,
                        label="not converged")
            top.legend(fontsize=8)
        top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("target x [mm]")
    top.set_ylabel("target y [mm]")
    top.set_title("final errors, top view")
    top.grid(alpha=0.3)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
