"""What an artefact is, where it came from and what it holds (``scp describe``).

:func:`describe` reads any scp artefact, found by its content (the Parquet magic bytes
``PAR1`` or YAML text; see :func:`scp.artefacts.sniff`), never by its name, and returns a
plain dict:

* ``schema``, ``scp_version``, ``created``: the header (docs/ARCHITECTURE.md);
* ``provenance``: one entry per ``made_from`` role with the recorded path and sha256 and a
  ``status``: ``ok`` (the file is there and hashes the same), ``changed`` (it is there
  and hashes differently: the artefact was made from another version of it) or
  ``missing``. A relative recorded path is looked up from the working directory, then
  beside the artefact (the artefacts of one pipeline sit in one folder). A ``made_from``
  that is not such a mapping, or an entry without a path and a sha256, is ``malformed``
  (with ``problem``, a line naming the field);
* ``contents``: a kind-specific summary: a model's kind, basis, inputs with bounds,
  outputs, fit metrics, cross-validation, basis selection and transfer functions; a
  calibration's per-sensor noise and drift; a dataset's configurations, trials, drops
  and coverage; a validation's (or reach's) summary; for other kinds the fields.

:func:`sections` decides what of it ``scp describe`` shows, per kind, as data (lines of
styled text and tables of text cells). Pure: no click, no rich (the command renders it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scp import models
from scp.errors import InputError

__all__ = ["describe", "check_provenance", "sections", "Line", "Table", "Section", "fmt"]


def check_provenance(made_from: Any, artefact: str | Path) -> list[dict[str, Any]]:
    """``[{role, path, sha256, status, checked}]`` for a ``made_from`` mapping.

    No ``made_from`` at all (a hand-written file) is no entry. A ``made_from`` that is not a
    mapping, or an entry that is not ``{path: non-empty text, sha256: 64 hex digits}``, is
    one entry of status ``malformed`` with ``problem``: a line naming the field."""
    from scp.artefacts import sha256_file

    if made_from is None:
        return []
    if not isinstance(made_from, dict):
        return [{"role": None, "path": None, "sha256": None, "status": "malformed",
                 "checked": None, "problem": f"made_from is {_what(made_from)}, not a mapping "
                                             "of role: {path, sha256}"}]
    out: list[dict[str, Any]] = []
    here = Path(artefact).parent
    for role, src in made_from.items():
        problem = _entry_problem(role, src)
        if problem is not None:
            out.append({"role": str(role), "path": None, "sha256": None,
                        "status": "malformed", "checked": None, "problem": problem})
            continue
        rec, want = src["path"], src["sha256"]
        entry: dict[str, Any] = {"role": str(role), "path": rec, "sha256": want,
                                 "status": "missing", "checked": None}
        p = Path(rec)
        candidates = [p] if p.is_absolute() else [p, here / p, here / p.name]
        for cand in candidates:
            if cand.is_file():
                got = sha256_file(cand)
                entry["checked"] = str(cand)
                entry["status"] = "ok" if got == want else "changed"
                if entry["status"] == "ok":
                    break
        out.append(entry)
    return out


def _what(value: Any) -> str:
    """``a str ('2026-01-01')``: a value's type and a short repr, for a problem line."""
    text = " ".join(repr(value).split())
    text = text if len(text) <= 40 else text[:37] + "..."
    return f"{'a' if type(value).__name__[0] not in 'aeiou' else 'an'} " \
           f"{type(value).__name__} ({text})"


def _entry_problem(role: Any, src: Any) -> str | None:
    """What is wrong with one ``made_from`` entry, naming the field, or None."""
    import re

    if not isinstance(role, str) or not role:
        return f"made_from has a role {_what(role)} that is not a name"
    if not isinstance(src, dict):
        return f"made_from.{role} is {_what(src)}, not {{path, sha256}}"
    path, sha = src.get("path"), src.get("sha256")
    if "path" not in src:
        return f"made_from.{role}.path is missing"
    if not isinstance(path, str) or not path or "\0" in path:
        return f"made_from.{role}.path is {_what(path)}, not a file path"
    if "sha256" not in src:
        return f"made_from.{role}.sha256 is missing"
    if not isinstance(sha, str) or re.fullmatch("[0-9a-f]{64}", sha) is None:
        return f"made_from.{role}.sha256 is {_what(sha)}, not 64 hex digits"
    return None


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
    out: dict[str, Any] = {"kind": doc.get("kind", models.DEFAULT)}
    kind = _kind(out["kind"])
    if kind is not None:  # what the kind says of itself (a basis's degree and thresholds)
        out.update(kind.describe(doc))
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


# ---------------------------------------------------------------- what to show
@dataclass(frozen=True)
class Line:
    """One line of the description: text segments, each with a style name or None
    (``path``, the provenance statuses ``ok``/``changed``/``missing``/``malformed``,
    ``warning``);
    the renderer decides what a style looks like."""

    parts: tuple[tuple[str, str | None], ...]

    @classmethod
    def plain(cls, text: str) -> Line:
        return cls(((text, None),))


@dataclass(frozen=True)
class Table:
    """A titled table of text cells; ``right`` says which columns are right-aligned."""

    title: str
    columns: tuple[str, ...]
    right: tuple[bool, ...]
    rows: tuple[tuple[str, ...], ...]


Section = Line | Table


def fmt(v: Any, nd: int = 2) -> str:
    """A value as the description shows it: floats to ``nd`` places, a list of numbers
    as one number when they all round alike, else each."""
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    if isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
        vals = {round(float(x), nd) for x in v}
        return fmt(float(v[0]), nd) if len(vals) == 1 else "[" + ", ".join(
            fmt(float(x), nd) for x in v) + "]"
    return str(v)


def sections(info: dict[str, Any]) -> list[Section]:
    """What ``scp describe`` shows of :func:`describe`'s result, in order: the header, the
    provenance, the kind's lines and tables, the table's columns or the fields."""
    out: list[Section] = [Line(((info["path"], "path"),
                                (f": {info.get('schema')} (scp {info.get('scp_version')}, "
                                 f"created {info.get('created')})", None)))]
    for src in info["provenance"]:
        st = src["status"]
        if st == "malformed":
            out.append(Line((("  ", None), ("malformed:", st), (f" {src['problem']}", None))))
            continue
        where = "" if src["checked"] in (None, src["path"]) else f" (checked {src['checked']})"
        out.append(Line(((f"  made from {src['role']}: {src['path']} sha256 "
                          f"{str(src['sha256'])[:12]} ", None), (st, st), (where, None))))
    c = info.get("contents") or {}
    kind = info.get("kind")
    for kinds, show in _SHOW:
        if kind in kinds:
            out.extend(show(c))
            break
    out.extend(_shape(info, c))
    return out


def _shape(info: dict[str, Any], c: dict[str, Any]) -> list[Section]:
    if "rows" in info:
        cols = info["columns"]
        shown = ", ".join(cols[:16]) + (f", ... ({len(cols)} in all)" if len(cols) > 16 else "")
        return [Line.plain(f"  {info['rows']} rows; columns: {shown}")]
    if c.get("fields"):
        return [Line.plain(f"  fields: {', '.join(c['fields'])}")]
    return []


def _table(title: str, columns: tuple[str, ...], left: tuple[str, ...],
           rows: list[tuple[str, ...]]) -> Table:
    return Table(title, columns, tuple(col not in left for col in columns), tuple(rows))


def _kind(name: Any) -> Any:
    """The model kind of that name, or None (a file of a kind this scp does not know is
    still described)."""
    try:
        return models.get(name)
    except InputError:
        return None


def _show_model(c: dict[str, Any]) -> list[Section]:
    kind = _kind(c.get("kind"))
    extra = kind.describe_line(c) if kind is not None else ""
    out: list[Section] = [
        Line.plain(f"  model kind {c.get('kind')}{extra}"),
        Line.plain("  inputs: " + ", ".join(
            f"{i['name']} [{fmt(i.get('min'), 0)}, {fmt(i.get('max'), 0)}] {i.get('unit')}"
            for i in c.get("inputs", []))),
        Line.plain("  outputs: " + ", ".join(f"{o['name']} ({o.get('unit')})"
                                             for o in c.get("outputs", [])))]
    # the kind's own lines (e.g. a physical model's fitted lengths), if it has any
    out.extend(Line.plain(f"  {line}") for line in
               getattr(kind, "describe_lines", lambda _c: [])(c))
    if c.get("metrics"):
        out.append(_table("fit", ("output", "fit %", "RMSE", "max", "R^2", "CV RMSE",
                                  "CV fit %"), ("output",),
                          [(f"{name} [{m.get('unit', '')}]", fmt(m.get("fit_percent"), 1),
                            fmt(m.get("rmse")), fmt(m.get("max_abs_error")),
                            fmt(m.get("r_squared"), 4), fmt(m.get("cv_rmse")),
                            fmt(m.get("cv_fit_percent"), 1))
                           for name, m in c["metrics"].items()]))
    pe = c.get("position_error") or {}
    if pe.get("fit"):
        cv = pe.get("cross_validated") or {}
        out.append(Line.plain(f"  3-D position error RMS {fmt(pe['fit'].get('rms'))} "
                              f"{pe.get('unit', 'mm')} (cross-validated {fmt(cv.get('rms'))})"))
    sel = c.get("selection")
    if sel:
        out.append(_table(f"basis selection ({sel['requested']}, {sel['candidates']} "
                          "candidates, best threshold per degree)",
                          ("degree", "threshold kPa", "CV fit %", "note"), ("note",),
                          [(str(b["degree"]), fmt(b.get("threshold"), 0),
                            fmt(b.get("cv_fit_percent"), 1), str(b.get("excluded", "")))
                           for b in sel["best_per_degree"]]))
    for name, tf in (c.get("transfer_functions") or {}).items():
        out.append(Line.plain(f"  transfer function {name}: " + ", ".join(
            f"{k} {fmt(v, 1)}" for k, v in (tf.items() if isinstance(tf, dict) else []))))
    for w in c.get("warnings") or []:
        out.append(Line((("  ", None), ("warning:", "warning"), (f" {w}", None))))
    return out


def _show_calibration(c: dict[str, Any]) -> list[Section]:
    return [Line.plain(f"  {fmt(c.get('duration_s'), 1)} s at {fmt(c.get('rate_hz'), 0)} Hz "
                       f"on rig {c.get('rig')}"),
            _table("per sensor (largest axis)",
                   ("sensor", "samples", "noise mm", "noise deg", "drift mm/s", "drift deg/s"),
                   ("sensor",),
                   [(name, str(s.get("samples")), fmt(s.get("noise_mm"), 3),
                     fmt(s.get("noise_deg"), 3), fmt(s.get("drift_mm_per_s"), 4),
                     fmt(s.get("drift_deg_per_s"), 4))
                    for name, s in c.get("sensors", {}).items()])]


def _show_dataset(c: dict[str, Any]) -> list[Section]:
    line = f"  {c.get('configurations')} configurations"
    if "trials" in c:
        line += (f" ({c['configurations_measured']} measured), {c['trials']} trials, "
                 f"{c['kept']} kept, {c['dropped']} dropped")
    out = [Line.plain(line)]
    if c.get("sweep"):
        out.append(Line.plain("  sweep: " + ", ".join(f"{k} {v}"
                                                      for k, v in c["sweep"].items())))
    out.append(Line.plain("  coverage: " + ", ".join(
        f"{v['name']} {fmt(v['data_min'], 0)}-{fmt(v['data_max'], 0)} {v.get('unit')} "
        f"({v['distinct']} levels)" for v in c.get("coverage", []))))
    out.append(Line.plain(f"  outputs: {', '.join(c.get('outputs', []))}"))
    return out


def _show_summary(c: dict[str, Any]) -> list[Section]:
    s = c.get("summary") or {}
    err = (s.get("error") or {}).get("3d") or {}
    out = []
    if err:
        out.append(Line.plain(
            f"  {s.get('targets')} targets ({s.get('kind')}, mode {s.get('mode')}): "
            f"3-D error mean {fmt(err.get('mean'))}, RMS {fmt(err.get('rms'))}, "
            f"95 % {fmt(err.get('p95'))}, max {fmt(err.get('max'))} mm"))
    out.extend(Line.plain(f"  {k}: {s[k]}")
               for k in ("reachable", "unreachable", "unsettled", "wall_s") if k in s)
    return out


def _show_transients(c: dict[str, Any]) -> list[Section]:
    return [Line.plain(f"  {c.get('steps')} steps, {c.get('samples')} samples")]


#: per artefact kind, what its contents show
_SHOW: tuple[tuple[tuple[str, ...], Callable[[dict[str, Any]], list[Section]]], ...] = (
    (("model",), _show_model),
    (("calibration",), _show_calibration),
    (("dataset",), _show_dataset),
    (("validation", "reach", "validation-summary", "reach-summary"), _show_summary),
    (("transients",), _show_transients),
)
