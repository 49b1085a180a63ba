"""``scp describe FILE``: what an artefact is, where it came from, what it holds.

The core is :func:`scp.describe.describe`; this module renders it (rich on stderr, or
``--json`` on stdout). With ``--check`` the exit status is 2 when a ``made_from`` input
is ``changed`` or ``missing``.
"""

from __future__ import annotations

from typing import Any

import click

from scp.errors import InputError

EPILOG = """\b
Examples:
  scp describe out/demo/model.yaml
  scp describe out/demo/dataset.parquet --json | jq .contents.coverage
  scp describe out/demo/validation.parquet --check   # exit 2 if an input changed
"""


def describe(path: str) -> dict[str, Any]:
    """Kept for callers of the old location: see :func:`scp.describe.describe`."""
    from scp.describe import describe as core

    return core(path)


def _fmt(v: Any, nd: int = 2) -> str:
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    if isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
        vals = {round(float(x), nd) for x in v}
        return _fmt(float(v[0]), nd) if len(vals) == 1 else "[" + ", ".join(
            _fmt(float(x), nd) for x in v) + "]"
    return str(v)


def _render(info: dict[str, Any]) -> None:
    from rich.table import Table

    from scp.console import console

    con = console()
    con.print(f"[bold]{info['path']}[/bold]: {info.get('schema')} (scp "
              f"{info.get('scp_version')}, created {info.get('created')})")
    colour = {"ok": "green", "changed": "red", "missing": "yellow"}
    for src in info["provenance"]:
        st = src["status"]
        where = "" if src["checked"] in (None, src["path"]) else f" (checked {src['checked']})"
        con.print(f"  made from {src['role']}: {src['path']} sha256 "
                  f"{str(src['sha256'])[:12]} [{colour[st]}]{st}[/{colour[st]}]{where}")
    c = info.get("contents") or {}
    kind = info.get("kind")
    if kind == "model":
        basis = c.get("basis")
        extra = (f", degree {basis['degree']}, threshold {_fmt(basis['threshold'], 0)} kPa, "
                 f"{basis['features']} features") if basis else ""
        con.print(f"  model kind {c.get('kind')}{extra}")
        con.print("  inputs: " + ", ".join(
            f"{i['name']} [{_fmt(i.get('min'), 0)}, {_fmt(i.get('max'), 0)}] {i.get('unit')}"
            for i in c.get("inputs", [])))
        con.print("  outputs: " + ", ".join(f"{o['name']} ({o.get('unit')})"
                                              for o in c.get("outputs", [])))
        if c.get("metrics"):
            tab = Table(title="fit", title_justify="left")
            for col in ("output", "fit %", "RMSE", "max", "R^2", "CV RMSE", "CV fit %"):
                tab.add_column(col, justify="left" if col == "output" else "right")
            for name, m in c["metrics"].items():
                tab.add_row(f"{name} [{m.get('unit', '')}]", _fmt(m.get("fit_percent"), 1),
                            _fmt(m.get("rmse")), _fmt(m.get("max_abs_error")),
                            _fmt(m.get("r_squared"), 4), _fmt(m.get("cv_rmse")),
                            _fmt(m.get("cv_fit_percent"), 1))
            con.print(tab)
        pe = c.get("position_error") or {}
        if pe.get("fit"):
            cv = pe.get("cross_validated") or {}
            con.print(f"  3-D position error RMS {_fmt(pe['fit'].get('rms'))} "
                      f"{pe.get('unit', 'mm')} (cross-validated {_fmt(cv.get('rms'))})")
        sel = c.get("selection")
        if sel:
            tab = Table(title=f"basis selection ({sel['requested']}, {sel['candidates']} "
                        "candidates, best threshold per degree)", title_justify="left")
            for col in ("degree", "threshold kPa", "CV fit %", "note"):
                tab.add_column(col, justify="right" if col != "note" else "left")
            for b in sel["best_per_degree"]:
                tab.add_row(str(b["degree"]), _fmt(b.get("threshold"), 0),
                            _fmt(b.get("cv_fit_percent"), 1), str(b.get("excluded", "")))
            con.print(tab)
        for name, tf in (c.get("transfer_functions") or {}).items():
            con.print(f"  transfer function {name}: " + ", ".join(
                f"{k} {_fmt(v, 1)}" for k, v in (tf.items() if isinstance(tf, dict) else [])))
        for w in c.get("warnings") or []:
            con.print(f"  [yellow]warning:[/yellow] {w}")
    elif kind == "calibration":
        con.print(f"  {_fmt(c.get('duration_s'), 1)} s at {_fmt(c.get('rate_hz'), 0)} Hz "
                  f"on rig {c.get('rig')}")
        tab = Table(title="per sensor (largest axis)", title_justify="left")
        for col in ("sensor", "samples", "noise mm", "noise deg", "drift mm/s", "drift deg/s"):
            tab.add_column(col, justify="left" if col == "sensor" else "right")
        for name, s in c.get("sensors", {}).items():
            tab.add_row(name, str(s.get("samples")), _fmt(s.get("noise_mm"), 3),
                        _fmt(s.get("noise_deg"), 3), _fmt(s.get("drift_mm_per_s"), 4),
                        _fmt(s.get("drift_deg_per_s"), 4))
        con.print(tab)
    elif kind == "dataset":
        line = f"  {c.get('configurations')} configurations"
        if "trials" in c:
            line += (f" ({c['configurations_measured']} measured), {c['trials']} trials, "
                     f"{c['kept']} kept, {c['dropped']} dropped")
        con.print(line)
        if c.get("sweep"):
            con.print("  sweep: " + ", ".join(f"{k} {v}" for k, v in c["sweep"].items()))
        con.print("  coverage: " + ", ".join(
            f"{v['name']} {_fmt(v['data_min'], 0)}-{_fmt(v['data_max'], 0)} {v.get('unit')} "
            f"({v['distinct']} levels)" for v in c.get("coverage", [])))
        con.print(f"  outputs: {', '.join(c.get('outputs', []))}")
    elif kind in ("validation", "reach", "validation-summary", "reach-summary"):
        s = c.get("summary") or {}
        err = (s.get("error") or {}).get("3d") or {}
        if err:
            con.print(f"  {s.get('targets')} targets ({s.get('kind')}, mode {s.get('mode')}): "
                      f"3-D error mean {_fmt(err.get('mean'))}, RMS {_fmt(err.get('rms'))}, "
                      f"95 % {_fmt(err.get('p95'))}, max {_fmt(err.get('max'))} mm")
        for k in ("reachable", "unreachable", "unsettled", "wall_s"):
            if k in s:
                con.print(f"  {k}: {s[k]}")
    elif kind == "transients":
        con.print(f"  {c.get('steps')} steps, {c.get('samples')} samples")
    if "rows" in info:
        cols = info["columns"]
        shown = ", ".join(cols[:16]) + (f", ... ({len(cols)} in all)" if len(cols) > 16 else "")
        con.print(f"  {info['rows']} rows; columns: {shown}")
    elif c.get("fields"):
        con.print(f"  fields: {', '.join(c['fields'])}")


@click.command("describe", epilog=EPILOG)
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print JSON on stdout (nothing on stderr).")
@click.option("--check", is_flag=True,
              help="Exit 2 when an input it was made from has changed or is missing.")
def command(path: str, as_json: bool, check: bool) -> None:
    """Describe any scp artefact: schema, provenance (each input's hash checked), contents."""
    from scp.describe import describe as core

    info = core(path)
    if as_json:
        from scp.console import emit_json

        emit_json(_json_safe(info))
    else:
        _render(info)
    bad = [s for s in info["provenance"] if s["status"] != "ok"]
    if check and bad:
        raise InputError(f"{path}: made_from {bad[0]['role']} ({bad[0]['path']}) is "
                         f"{bad[0]['status']}" + (f" (and {len(bad) - 1} more)"
                                                  if len(bad) > 1 else ""))


def _json_safe(obj: Any) -> Any:
    """Metadata as strict JSON: a non-finite number (JSON metadata may hold one) as text."""
    import math

    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj
