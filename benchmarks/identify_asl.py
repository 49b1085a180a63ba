"""5-fold cross-validated median 3-D tip error of the affine model on the ASL trunk data.

    python benchmarks/identify_asl.py [datasets/asl-trunk/dataset.parquet] [--seeds 10]

Prints, for the static affine model of Eq. 5 fitted by ordinary least squares (what
``scp identify`` writes), the median Euclidean tip error over out-of-fold predictions of a
5-fold cross-validation (seed 0, as ``scp identify`` reports it), its spread over fold
shuffles, and the in-sample figure. For context it also prints two general robust fits of the
same affine form (Huber M-estimate per output, and the 3-D least-absolute-deviation fit that
minimises the sum of Euclidean errors), each by iteratively reweighted least squares; they
would produce the same kind of model artefact, so they are the honest alternatives to compare.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scp.identify.affine import (  # noqa: E402
    cross_validated_predictions,
    fit_affine,
    kfold_indices,
    least_squares_affine,
    regression_matrix,
)
from scp.identify.dataset import load_dataset  # noqa: E402


def _irls(P: np.ndarray, Y: np.ndarray, weights, iterations: int = 50) -> np.ndarray:
    """Iteratively reweighted least squares for Eq. 5; returns theta ((n+1), m)."""
    X = regression_matrix(P)
    theta = np.linalg.lstsq(X, Y, rcond=None)[0]
    for _ in range(iterations):
        W = weights(Y - X @ theta)
        new = np.empty_like(theta)
        for i in range(Y.shape[1]):
            sw = np.sqrt(W[:, i])
            new[:, i] = np.linalg.lstsq(X * sw[:, None], Y[:, i] * sw, rcond=None)[0]
        if np.allclose(new, theta, rtol=1e-10, atol=1e-12):
            theta = new
            break
        theta = new
    return theta


def huber_weights(R: np.ndarray, k: float = 1.345) -> np.ndarray:
    """Huber weights per output, scale from the MAD of the residuals."""
    s = np.median(np.abs(R - np.median(R, axis=0)), axis=0) / 0.6745
    u = np.abs(R) / (k * np.maximum(s, 1e-12))
    return np.where(u <= 1, 1.0, 1.0 / np.maximum(u, 1e-12))


def euclidean_lad_weights(R: np.ndarray) -> np.ndarray:
    """Weights 1/||r_i|| (shared by x, y, z): minimises sum_i ||y_i - yhat_i||."""
    r = np.linalg.norm(R, axis=1)
    return np.repeat((1.0 / np.maximum(r, 1e-6))[:, None], R.shape[1], axis=1)


def cv_median(P: np.ndarray, Y: np.ndarray, fit, folds: int, seed: int) -> float:
    pred = np.empty_like(Y)
    for test in kfold_indices(len(P), folds, seed):
        train = np.ones(len(P), dtype=bool)
        train[test] = False
        pred[test] = regression_matrix(P[test]) @ fit(P[train], Y[train])
    return float(np.median(np.linalg.norm(pred - Y, axis=1)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", default=str(ROOT / "datasets/asl-trunk/dataset.parquet"))
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=10, help="fold shuffles for the spread")
    args = ap.parse_args()

    data = load_dataset(args.dataset, ["x", "y", "z"])
    P, Y = data.P, data.Y
    unit = data.outputs[0].unit
    t0 = time.perf_counter()
    fit = fit_affine(P, Y, folds=args.folds, seed=0,
                     input_names=[c.name for c in data.inputs])
    t_fit = time.perf_counter() - t0
    cv_err = np.linalg.norm(fit.cv_predictions - Y, axis=1)
    in_err = np.linalg.norm(fit.predictions - Y, axis=1)
    seeds = [float(np.median(np.linalg.norm(
        cross_validated_predictions(P, Y, args.folds, s) - Y, axis=1)))
        for s in range(args.seeds)]
    print(f"dataset: {args.dataset} ({data.n_configurations} configurations, "
          f"{len(data.inputs)} inputs, outputs x,y,z in {unit})")
    print(f"affine least squares (Eq. 5), {args.folds}-fold CV median 3-D tip error: "
          f"{np.median(cv_err):.2f} {unit} (seed 0; over {args.seeds} shuffles "
          f"{min(seeds):.2f}-{max(seeds):.2f}, mean {np.mean(seeds):.2f})")
    print(f"  CV mean {cv_err.mean():.2f}, RMS {np.sqrt(np.mean(cv_err ** 2)):.2f}, "
          f"p95 {np.percentile(cv_err, 95):.2f} {unit}; in-sample median "
          f"{np.median(in_err):.2f} {unit}")
    print("  per output fit % (CV): " + ", ".join(
        f"{c.name} {m.fit_percent:.1f} ({m.cv_fit_percent:.1f})"
        for c, m in zip(data.outputs, fit.metrics, strict=True)))
    print(f"  fit + {args.folds}-fold CV + standard errors: {t_fit * 1e3:.1f} ms")
    if "source_set" in data.frame.columns:
        # Honest for path-dependent data: whole collection runs held out together.
        sets = data.frame["source_set"].to_numpy()
        names = np.random.default_rng(0).permutation(np.unique(sets))
        pred = np.empty_like(Y)
        for part in np.array_split(names, args.folds):
            test = np.isin(sets, part)
            K, c = least_squares_affine(P[~test], Y[~test])
            pred[test] = P[test] @ K.T + c
        print(f"  {args.folds}-fold CV holding out whole collection runs ({names.size} runs): "
              f"median {np.median(np.linalg.norm(pred - Y, axis=1)):.2f} {unit}")
    for name, weights in (("Huber M-estimate (per output)", huber_weights),
                          ("3-D least absolute deviation", euclidean_lad_weights)):
        meds = [cv_median(P, Y, lambda a, b, w=weights: _irls(a, b, w), args.folds, s)
                for s in range(min(args.seeds, 3))]
        print(f"robust alternative, {name}: CV median {meds[0]:.2f} {unit} (seed 0; "
              f"{len(meds)} shuffles mean {np.mean(meds):.2f}, vs least squares "
              f"{np.mean(seeds[:len(meds)]):.2f})")


if __name__ == "__main__":
    main()
