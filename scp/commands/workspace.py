"""``scp workspace``: what the arm can reach, from a model (scp/workspace.py).

A thin layer: parse, call :func:`scp.workspace.workspace` (a progress bar on stderr), save
the summary YAML and the PNG beside the table, print the summary (stdout is the result).
"""

from __future__ import annotations

from pathlib import Path

import click

from scp.commands import output_path

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": "workspace"}

EPILOG = """\b
Examples:
  scp workspace --model out/demo/model.yaml --samples 1000000 --seed 1 -o ws.parquet
  scp workspace --model out/demo/model.yaml --samples 10000000 -o ws.parquet \\
      --scheduler local:2 --voxel 2
  scp solve --model out/demo/model.yaml --workspace ws.parquet --random 1000 -o s.parquet
"""


def _siblings(output: str) -> tuple[Path, Path]:
    from scp.artefacts import check_output

    out = Path(output)
    yaml_path, png_path = out.with_suffix(".yaml"), out.with_suffix(".png")
    check_output(yaml_path, "workspace-summary")   # never over an input, checked up front
    check_output(png_path, None)
    return yaml_path, png_path


@click.command("workspace", epilog=EPILOG)
@click.option("--model", "model_path", required=True, type=click.Path(dir_okay=False),
              help="Model artefact (scp.model/1 YAML).")
@click.option("--samples", type=int, required=True,
              help="Pressure samples (scrambled Sobol over the model's input box).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the scrambling.")
@click.option("--voxel", type=float, default=5.0, show_default=True,
              help="Voxel edge for the reachable volume, in the outputs' unit.")
@click.option("--scheduler",
              help="Sample on Dask: local:N (N worker processes here) or a scheduler address "
                   "tcp://host:8786 (needs pip install 'scp[dask]').")
@click.option("-o", "--output", required=True,
              type=output_path(".parquet", what="the workspace table"),
              help="ws.parquet (summary .yaml and projections .png beside it).")
@click.option("--no-plot", is_flag=True, help="Skip the PNG.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def command(model_path, samples, seed, voxel, scheduler, output, no_plot, as_json):
    """Sample the model's pressure box (scrambled Sobol, seeded) through the forward model:
    a table of (pressures, tip, predicted std, extrapolating), the reachable volume at a
    voxel size, its bounding box and the share inside the data region (YAML), and three
    orthogonal projections with the measured configurations over them (PNG)."""
    from scp import console
    from scp.commands import flags, sigterm_as_interrupt
    from scp.errors import Interrupted
    from scp.model import load_model
    from scp.workspace import workspace

    yaml_path, png_path = _siblings(output)
    model = load_model(model_path)
    try:
        with sigterm_as_interrupt(), \
                flags(samples="--samples", voxel="--voxel", scheduler="--scheduler",
                      model="--model"), \
                console.progress_callback("sampling", False if as_json else None) as progress:
            ws = workspace(model, samples, output, seed=seed, voxel=voxel, scheduler=scheduler,
                           made_from={"model": model_path}, progress=progress)
    except KeyboardInterrupt:
        raise Interrupted(f"interrupted: {output} was not written (its temporary file was "
                          "removed); run the same command again") from None
    ws.save(yaml_path, None if no_plot else png_path)
    s = ws.summary
    if as_json:
        console.emit_json(s)
        return
    con = console.report_console()
    vol = (f"{s['volume_cm3']:.4g} cm^3" if s["volume_cm3"] is not None
           else f"{s['volume']:.4g} {s['unit']}^3")
    box = ", ".join(f"{k} {lo:.1f} .. {hi:.1f}" for k, (lo, hi) in s["bounding_box"].items())
    inside = s["inside_data_region"]
    con.print(f"{s['samples']} samples (seed {s['seed']}): reachable volume {vol} "
              f"({s['occupied_voxels']} voxels of {s['voxel']:g} {s['unit']}, "
              f"{s['samples_per_voxel']['mean']:.1f} samples each on average)")
    con.print(f"bounding box {box} {s['unit']}")
    con.print("inside the data region: " + (f"{100 * inside:.1f} % of the volume"
                                            if inside is not None
                                            else "- (the model has no data region)"))
    console.console().print(f"wrote {output}, {yaml_path}" + ("" if no_plot else f", {png_path}"))
