"""``svbrdf-tool compare``: error statistics of a reconstruction against ground-truth maps."""

from __future__ import annotations

import json

import click


@click.command("compare")
@click.argument("recon_dir", type=click.Path(file_okay=False))
@click.argument("truth_dir", type=click.Path(file_okay=False))
def command(recon_dir, truth_dir):
    """Print normal/tangent angle, alpha and albedo errors of RECON_DIR against TRUTH_DIR (JSON).

    TRUTH_DIR is a maps folder, e.g. the gt/ of a simulated scan.
    """
    from ..compare import compare
    from ..svbrdf import SVBRDF

    click.echo(json.dumps(compare(SVBRDF.load(recon_dir), SVBRDF.load(truth_dir)), indent=1))
