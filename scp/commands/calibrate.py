"""``scp calibrate``: record the zero reference of the vented rig (paper section 2.2).

Vents the rig, lets it come to rest, records every tracker sensor for ``--duration``
seconds (5 s by default, as in the paper), and writes the calibration artefact: per sensor
the mean and std of the six values, their drift, the sample count and rate, and the rig's
identity. Refuses (exit 1, nothing written) when the tracker gives nothing or its noise or
drift is implausible.
"""

from __future__ import annotations

from pathlib import Path

import click

from scp import console
from scp.calibration import (
    MAX_DRIFT_DEG_PER_S,
    MAX_DRIFT_MM_PER_S,
    MAX_STD_DEG,
    MAX_STD_MM,
    calibrate,
    check_arguments,
)
from scp.commands import epilog, flags, output_path, rig_option
from scp.errors import InputError
from scp.rig.base import POSE_FIELDS
from scp.rig.config import load_rig_config, open_rig

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"out_path": "calibration"}

#: the core's argument names (scp.calibration.check_arguments) as this command spells them
_FLAGS = {"duration_s": "--duration", "settle_s": "--settle", "max_std_mm": "--max-std-mm",
          "max_std_deg": "--max-std-deg", "max_drift_mm_per_s": "--max-drift-mm-per-s",
          "max_drift_deg_per_s": "--max-drift-deg-per-s"}


@click.command("calibrate", epilog=epilog(
    "scp calibrate --rig configs/rigs/sim.yaml -o out/calibration.yaml",
    "scp calibrate --rig configs/rigs/udp-loopback.yaml --duration 10 -o cal.yaml --json"))
@rig_option()
@click.option("-o", "--output", "out_path", required=True,
              type=output_path(".yaml", ".yml", what="a calibration"),
              help="Calibration YAML to write.")
@click.option("--duration", default=5.0, show_default=True, type=float,
              help="Seconds of rest pose to record.")
@click.option("--settle", default=5.0, show_default=True, type=float,
              help="Seconds to wait after venting before recording.")
@click.option("--seed", default=None, type=int, help="Seed of the simulated rig.")
@click.option("--max-std-mm", default=MAX_STD_MM, show_default=True, type=float,
              help="Refuse if a position's noise std exceeds this.")
@click.option("--max-std-deg", default=MAX_STD_DEG, show_default=True, type=float,
              help="Refuse if an angle's noise std exceeds this.")
@click.option("--max-drift-mm-per-s", default=MAX_DRIFT_MM_PER_S, show_default=True,
              type=float, help="Refuse if a position drifts faster than this.")
@click.option("--max-drift-deg-per-s", default=MAX_DRIFT_DEG_PER_S, show_default=True,
              type=float, help="Refuse if an angle drifts faster than this.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON on stdout.")
def command(rig: str, out_path: str, duration: float, settle: float, seed: int | None,
            max_std_mm: float, max_std_deg: float, max_drift_mm_per_s: float,
            max_drift_deg_per_s: float, as_json: bool) -> None:
    """Record the zero reference of a vented rig."""
    rig_path, out_path = Path(rig), Path(out_path)
    with flags(**_FLAGS):             # the core's checks, before the rig is opened
        check_arguments(duration, settle, max_std_mm, max_std_deg, max_drift_mm_per_s,
                        max_drift_deg_per_s)
    cfg = load_rig_config(rig_path)
    overrides = {}
    if seed is not None:  # open_rig refuses it for a rig kind without a seed
        overrides["seed"] = seed
    parent = out_path.parent if str(out_path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"{out_path}: output folder {parent} does not exist")

    with flags(seed="--seed"):
        opened = open_rig(cfg, **overrides)
    with opened as rig:
        with console.progress(False if as_json else None, transient=True) as prog:
            task = prog.add_task(f"calibrating {cfg.name}", total=duration, status="vented")

            def report(done: float, total: float) -> None:
                prog.update(task, completed=done, status=f"{done:.1f}/{total:g} s")

            with flags(**_FLAGS):
                cal = calibrate(rig, duration, settle, max_std_mm=max_std_mm,
                                max_std_deg=max_std_deg,
                                max_drift_mm_per_s=max_drift_mm_per_s,
                                max_drift_deg_per_s=max_drift_deg_per_s, progress=report)
    cal.save(out_path)
    body = cal.body()
    if not as_json:
        _summary(out_path, cfg.name, body)
    else:
        console.emit_json({"calibration": str(out_path), "rig": body["rig"],
                           "duration_s": body["duration_s"], "rate_hz": body["rate_hz"],
                           "sensors": body["sensors"]})


def _summary(out_path: Path, rig_name: str, body: dict) -> None:
    from rich.table import Table

    table = Table(title=f"zero reference of {rig_name}", title_justify="left")
    table.add_column("value")
    sensors = body["sensors"]
    for name in sensors:
        table.add_column(f"{name} mean", justify="right")
        table.add_column(f"{name} std", justify="right")
    for i, fld in enumerate(POSE_FIELDS):
        cells = []
        for entry in sensors.values():
            cells += [f"{entry['mean'][i]:.2f}", f"{entry['std'][i]:.3f}"]
        table.add_row(fld, *cells)
    con = console.console()
    con.print(table)
    counts = ", ".join(f"{n}: {e['samples']}" for n, e in sensors.items())
    con.print(f"{body['duration_s']:g} s at {body['rate_hz']:.1f} Hz (samples {counts}); "
              f"wrote {out_path}")
