"""``svbrdf-tool export-onnx RUN_DIR -o models/NAME``: a training run becomes a model package."""

from __future__ import annotations

import json

import click

from ..safety import FOLDER_RULE_HELP


@click.command("export-onnx")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=str),
              help="Package folder to write (model.onnx, patterns.npy, card.json). " + FOLDER_RULE_HELP)
@click.option("--name", default=None, help="Model name in the card (default: the output folder's name).")
@click.option("--overwrite", is_flag=True, help="Replace an existing folder that is not an earlier package (never an input, a scan, a training run or a device folder).")
def command(run_dir, out_dir, name, overwrite):
    """Export the trained network of RUN_DIR (see docs/training.md) as ONE ONNX graph with its card.

    Needs the `train` extra (torch, onnx).  The graph is checked with onnx.checker and
    shape inference and compared with a float64 reference before the folder appears.
    """
    from ..safety import check_output, check_replaceable

    check_output(out_dir, [("training run", run_dir)])  # before torch loads: nothing written yet
    check_replaceable(out_dir, "card.json", overwrite)
    try:
        from ..export.package import export_run, package_size_bytes
    except ImportError as e:  # torch or onnx missing
        raise click.ClickException(f"export-onnx needs the train extra (pip install 'svbrdf-tool[train]'): {e}")
    card = export_run(run_dir, out_dir, name=name, overwrite=overwrite)
    summary = {k: card[k] for k in ("name", "architecture", "n_patterns", "n_experts", "parameters")}
    summary["size_mb"] = round(package_size_bytes(out_dir) / 1e6, 2)
    summary["export_check"] = card["training"].get("export_check")
    click.echo(json.dumps(summary))
    click.echo(f"wrote {out_dir}", err=True)
