"""``scp import-csv data.csv --map map.yaml -o dataset.parquet``.

Converts a CSV of measured equilibria into an ``scp.dataset/1`` artefact using a column
mapping (``scp.import-map/1``; see :mod:`scp.acquire.importer`), so identification can run
on data a lab already has.
"""

from __future__ import annotations

import click

from scp.commands import epilog, output_path

#: the outputs this command writes, by parameter (scp.cli checks them against its inputs)
OUTPUTS = {"output": "dataset"}


@click.command("import-csv", epilog=epilog(
    "scp import-csv trunk.csv --map datasets/asl-trunk/map.yaml -o trunk.parquet",
    "scp import-csv lab.csv --map map.yaml -o lab.parquet --json | jq .configurations"))
@click.argument("csv_file", type=click.Path(dir_okay=False, path_type=str))
@click.option("--map", "map_file", required=True, type=click.Path(dir_okay=False, path_type=str),
              help="Column mapping (scp.import-map/1 YAML).")
@click.option("-o", "--output", required=True, type=output_path(".parquet", what="a dataset"),
              help="Dataset to write (scp.dataset/1 Parquet).")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def command(csv_file: str, map_file: str, output: str, as_json: bool) -> None:
    """Convert CSV_FILE to an scp dataset with the column mapping given by --map."""
    from rich.markup import escape

    from scp import console
    from scp.acquire.importer import convert_csv
    from scp.commands import collect_warnings

    with collect_warnings() as notes:
        result = convert_csv(csv_file, map_file, output)
    for w in notes if not as_json else []:  # --json: they are in the JSON
        console.warn(escape(w))
    meta = result.meta
    summary = {
        "dataset": output,
        "rows_read": result.rows_read,
        "rows_dropped": result.rows_dropped,
        "configurations": int(len(result.frame)),
        "inputs": meta["inputs"],
        "outputs": meta["outputs"],
        "warnings": notes,
    }
    ins = ", ".join(f"{c['name']} [{c['min']:g}, {c['max']:g}] {c['unit']}".rstrip()
                    for c in meta["inputs"])
    outs = ", ".join(f"{c['name']} ({c['unit']})" if c["unit"] else c["name"]
                     for c in meta["outputs"])
    if as_json:
        console.emit_json(summary)
    else:
        console.info(f"wrote {output}: {len(result.frame)} configurations from "
                     f"{result.rows_read} CSV rows; inputs {ins}; outputs {outs}")
