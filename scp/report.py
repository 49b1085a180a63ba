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
