"""What an artefact is, where it came from and what it holds (``scp describe``).

:func:`describe` reads any scp artefact, found by its content (the Parquet magic bytes
``PAR1`` or YAML text; see :func:`scp.artefacts.sniff`), never by its name, and returns a
plain dict:

* ``schema``, ``scp_version``, ``created``: the header (docs/ARCHITECTURE.md);
* ``provenance``: one entry per ``made_from`` role with the recorded path and sha256 and a
  ``status``: ``ok`` (the file is there and hashes the same), ``changed`` (it is there
  and hashes differently: the artefact was made from another version of it) or
  ``missing``. A relative recorded path is looked up from the working directory, then
  beside the artefact (the artefacts of one pipeline sit in one folder);
* ``contents``: a kind-specific summary: a model's kind, basis, inputs with bounds,
  outputs, fit metrics, cross-validation, basis selection and transfer functions; a
  calibration's per-sensor noise and drift; a dataset's configurations, trials, drops
  and coverage; a validation's (or reach's) summary; for other kinds the fields.

Pure: no click, no rich (the command renders it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from scp.errors import InputError

__all__ = ["describe", "check_provenance"]


def check_provenance(made_from: Any, artefact: str | Path) -> list[dict[str, Any]]:
    """``[{role, path, sha256, status, checked}]`` for a ``made_from`` mapping."""
    from scp.artefacts import sha256_file

    out: list[dict[str, Any]] = []
    if not isinstance(made_from, dict):
        return out
    here = Path(artefact).parent
    for role, src in made_from.items():
        src = src if isinstance(src, dict) else {}
        rec = str(src.get("path", ""))
        want = src.get("sha256")
        entry: dict[str, Any] = {"role": str(role), "path": rec, "sha256": want,
                                 "status": "missing", "checked": None}
        p = Path(rec)
        candidates = [p] if p.is_absolute() else [p, here / p, here / p.name]
        for cand in candidates:
            if rec and cand.is_file():
                got = sha256_file(cand)
                entry["checked"] = str(cand)
                entry["status"] = "ok" if got == want else "changed"
                if entry["status"] == "ok":
                    break
        out.append(entry)
    return out


def describe(path: str | Path) -> dict[str, Any]:
    """Header, provenance check and kind-specific contents of any scp artefact."""
    from scp.artefacts import load_yaml_file, read_parquet_meta, sniff

    p = Path(path)
    if not p.exists():
        raise InputError(f"{path}: no such file")
    if p.is_dir():
        raise InputError(f"{path}: is a folder, not an scp artefact")
    fmt = sniff(p)
    if fmt == "parquet":
        meta = read_parquet_meta(p)
        doc = meta
    else:
        doc = load_yaml_file(p)
        if not isinstance(doc, dict) or "schema" not in doc:
            raise InputError(f"{path}: field 'schema' is missing (not an scp artefact)")
    info: dict[str, Any] = {"path": str(path), "format": fmt}
    info.update({k: doc.get(k) for k in ("schema", "scp_version", "created")})
    info["made_from"] = doc.get("made_from")
    info["provenance"] = check_provenance(doc.get("made_from"), p)
    kind = str(doc.get("schema", "")).partition("/")[0].removeprefix("scp.")
    info["kind"] = kind
    if fmt == "parquet":
        import pyarrow.parquet as pq

        pf = pq.ParquetFile(p)
        info["rows"] = pf.metadata.num_rows
        info["columns"] = pf.schema_arrow.names
        info["contents"] = _parquet_contents(kind, p, meta)
    else:
        head = {"schema", "scp_version", "created", "made_from"}
        info["fields"] = [k for k in doc if k not in head]
        info["contents"] = _yaml_contents(kind, doc)
    return info


# ---------------------------------------------------------------- YAML kinds
def _yaml_contents(kind: str, doc: dict[str, Any]) -> dict[str, Any]:
    if kind == "model":
        return _model(doc)
    if kind == "calibration":
        return _calibration(doc)
    if kind in ("validation-summary", "reach-summary"):
        return {"summary": doc.get("summary")}
    head = {"schema", "scp_version", "created", "made_from"}
    return {"fields": [k for k in doc if k not in head]}


def _model(doc: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"kind": doc.get("kind", "affine")}
    basis = doc.get("basis")
    if isinstance(basis, dict):
        feats = basis.get("features") or []
        out["basis"] = {"degree": basis.get("degree"), "threshold": basis.get("threshold"),
                        "features": len(feats)}
    out["inputs"] = [{k: c.get(k) for k in ("name", "unit", "min", "max")}
                     for c in doc.get("inputs") or [] if isinstance(c, dict)]
    out["outputs"] = [{k: c.get(k) for k in ("name", "unit")}
                      for c in doc.get("outputs") or [] if isinstance(c, dict)]
    metrics = doc.get("metrics")
    if isinstance(metrics, dict):
        keys = ("unit", "fit_percent", "rmse", "max_abs_error", "r_squared", "cv_rmse",
                "cv_fit_percent")
        out["metrics"] = {name: {k: m.get(k) for k in keys if k in m}
                          for name, m in metrics.items() if isinstance(m, dict)}
    pe = doc.get("position_error")
    if isinstance(pe, dict):
        out["position_error"] = pe
    ident = doc.get("identification")
    if isinstance(ident, dict):
        out["method"] = ident.get("method")
        out["folds"] = ident.get("folds")
        sel = ident.get("basis_selection")
        if isinstance(sel, dict):
            cands = [c for c in sel.get("candidates") or [] if isinstance(c, dict)]
            best: dict[int, dict[str, Any]] = {}
            for c in cands:  # the best threshold of each degree: the selection in brief
                d = c.get("degree")
                f = c.get("cv_fit_percent")
                if f is not None and (d not in best or f > best[d]["cv_fit_percent"]):
                    best[d] = {"degree": d, "threshold": c.get("threshold"),
                               "cv_fit_percent": f,
                               **({"excluded": c["excluded"]} if "excluded" in c else {})}
            out["selection"] = {"requested": sel.get("requested"),
                                "candidates": len(cands),
                                "best_per_degree": [best[d] for d in sorted(best)]}
    tfs = doc.get("transfer_functions")
    if isinstance(tfs, dict):
        out["transfer_functions"] = _tf_summary(tfs)
    data = doc.get("data")
    if isinstance(data, dict):
        out["data"] = {k: data.get(k) for k in ("n_configurations", "excluded_configurations",
                                                "distinct_configurations") if k in data}
    if doc.get("warnings"):
        out["warnings"] = doc["warnings"]
    return out


def _tf_summary(tfs: dict[str, Any]) -> dict[str, Any]:
    """Per output: order and fits (whatever the section records besides the polynomials)."""
    out: dict[str, Any] = {}
    per = tfs.get("outputs") if isinstance(tfs.get("outputs"), dict) else tfs
    for name, tf in per.items():
        if not isinstance(tf, dict):
            if not isinstance(tf, list):
                out[name] = tf
            continue
        out[name] = {k: v for k, v in tf.items()
                     if not isinstance(v, (dict, list)) or k in ("order", "orders")}
    return out


def _calibration(doc: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {k: doc.get(k) for k in ("duration_s", "rate_hz")}
    rig = doc.get("rig")
    if isinstance(rig, dict):
        out["rig"] = rig.get("name")
    sensors = {}
    for name, s in (doc.get("sensors") or {}).items():
        if not isinstance(s, dict):
            continue
        std = list(s.get("std") or [])
        drift = list(s.get("drift_per_s") or [])
        sensors[name] = {
            "samples": s.get("samples"),
            "noise_mm": _max_abs(std[:3]), "noise_deg": _max_abs(std[3:6]),
            "drift_mm_per_s": _max_abs(drift[:3]), "drift_deg_per_s": _max_abs(drift[3:6]),
            "mean": s.get("mean"),
        }
    out["sensors"] = sensors
    return out


def _max_abs(values: list[Any]) -> float | None:
    vals = [abs(float(v)) for v in values if isinstance(v, (int, float))]
    return max(vals) if vals else None


# ---------------------------------------------------------------- Parquet kinds
def _parquet_contents(kind: str, path: Path, meta: dict[str, Any]) -> dict[str, Any]:
    if kind == "dataset":
        return _dataset(path, meta)
    if kind in ("validation", "reach"):
        summary = path.with_suffix(".yaml")
        out: dict[str, Any] = {}
        if summary.is_file():
            from scp.artefacts import load_yaml_file

            doc = load_yaml_file(summary)
            if isinstance(doc, dict):
                out = {"summary": doc.get("summary"), "summary_file": str(summary)}
        return out
    if kind == "transients":
        import pyarrow.parquet as pq

        t = pq.read_table(path, columns=["trial_id"]).column("trial_id").to_numpy()
        import numpy as np

        return {"steps": int(np.unique(t).size), "samples": int(t.size)}
    head = {"schema", "scp_version", "created", "made_from"}
    return {"metadata": {k: v for k, v in meta.items() if k not in head}}


def _dataset(path: Path, meta: dict[str, Any]) -> dict[str, Any]:
    import numpy as np
    import pyarrow.parquet as pq

    inputs = [c for c in meta.get("inputs") or [] if isinstance(c, dict)]
    names = pq.ParquetFile(path).schema_arrow.names
    in_cols = [f"{c.get('name')}_{str(c.get('unit', '')).lower()}" for c in inputs]
    cols = [c for c in in_cols + ["n_kept", "n_dropped", "settled"] if c in names]
    tab = pq.read_table(path, columns=cols)
    out: dict[str, Any] = {"configurations": tab.num_rows}
    if "n_kept" in cols and "n_dropped" in cols:
        kept = tab.column("n_kept").to_numpy()
        drop = tab.column("n_dropped").to_numpy()
        out.update(trials=int(kept.sum() + drop.sum()), kept=int(kept.sum()),
                   dropped=int(drop.sum()), configurations_measured=int((kept > 0).sum()))
    sweep = meta.get("sweep")
    if isinstance(sweep, dict):
        out["sweep"] = {k: sweep.get(k) for k in ("plan", "repeats", "seed", "passes",
                                                  "trials_unsettled", "rig_time_s")
                        if k in sweep}
    coverage = []
    for c, col in zip(inputs, in_cols, strict=True):
        if col not in cols:
            continue
        v = tab.column(col).to_numpy().astype(float)
        coverage.append({"name": c.get("name"), "unit": c.get("unit"),
                         "min": c.get("min"), "max": c.get("max"),
                         "data_min": float(np.nanmin(v)) if v.size else None,
                         "data_max": float(np.nanmax(v)) if v.size else None,
                         "distinct": int(np.unique(v[np.isfinite(v)]).size)})
    out["coverage"] = coverage
    out["outputs"] = [f"{o.get('name')}/{o.get('unit')}" for o in meta.get("outputs") or []
                      if isinstance(o, dict)]
    if meta.get("tip_sensor"):
        out["tip_sensor"] = meta["tip_sensor"]
    return out
