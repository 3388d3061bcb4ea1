"""``svbrdf-tool batch``: reconstruct many scans, resumable, one output folder each."""

from __future__ import annotations

import sys

import click

from ..safety import FOLDER_RULE_HELP
from ..outputs.textures import DEFAULT_TEXTURE_SIZE
from .reconstruct import config_default


@click.command("batch")
# Paths are plain strings: the library checks them (a bad scan fails alone, in one line).
@click.argument("scans", nargs=-1, required=True, type=click.Path(path_type=str))
@click.option("-o", "--out", "out_root", required=True, type=click.Path(path_type=str), help="Folder that receives one output folder per scan. " + FOLDER_RULE_HELP)
@click.option("--model", type=click.Path(path_type=str), help="Model package folder (default: models/default).")
@click.option("--jobs", default=1, show_default=True, type=click.IntRange(1, 256), help="Scans at once (local executor).")
@click.option("--workers", default=None, type=click.IntRange(1, 256), help=f"Fitting processes per scan (default {config_default('workers')}, or 1 with --jobs > 1).")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True)
@click.option("--address", default=None, help="Ray cluster address (HOST:PORT); default: a local Ray instance.")
@click.option("--resolution", default=config_default("resolution"), show_default=True, type=click.IntRange(8, 8192))
@click.option("--chunk", default=config_default("chunk"), show_default=True, type=click.IntRange(1), help="Texels per chunk (rounded down to a multiple of 256).")
@click.option("--threads", default=None, type=click.IntRange(1, 256), help=f"Inference threads per scan (default {config_default('threads')}).")
@click.option("--patterns", type=click.Path(path_type=str), help="Patterns .npy; its hash must match every scan and the model.")
@click.option("--all-leds", is_flag=True, help="Decode the specular lumitexel on every LED (see reconstruct --help).")
@click.option("--refine/--no-refine", default=config_default("refine"), show_default=True,
              help="Refine each texel against its own measurements (see reconstruct --help).")
@click.option("--fit", "fit_preset", type=click.Choice(["default", "accurate"]), default="default", show_default=True,
              help="GGX fit preset (see reconstruct --help).")
@click.option("--texture-size", default=DEFAULT_TEXTURE_SIZE, show_default=True, type=click.IntRange(1, 8192),
              help="Largest side of the glTF/USD textures (see reconstruct --help).")
@click.option("--no-materials", is_flag=True, help="Skip the glTF/USD materials.")
@click.option("--json", "json_out", is_flag=True, help="Print the summary as JSON instead of a table.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars.")
def command(scans, out_root, model, jobs, workers, executor, address, resolution, chunk, threads, patterns, all_leds, refine,
            fit_preset, texture_size, no_materials, json_out, quiet):
    """Reconstruct every SCAN folder into OUT/<scan name>.

    Finished scans (complete report.json) are skipped; an interrupted one resumes from
    the chunks it completed; a failing scan is reported and the others go on. Exit
    status 1 if any scan failed.
    """
    import json
    from dataclasses import asdict

    from ..batch import batch, summary_table
    from ..reconstruct import FIT_PRESETS

    kwargs = dict(resolution=resolution, chunk=chunk, patterns=patterns, sparse=not all_leds, refine=refine,
                  fit=FIT_PRESETS[fit_preset](), materials=not no_materials, texture_size=texture_size)
    if workers is not None:
        kwargs["workers"] = workers
    if threads is not None:
        kwargs["threads"] = threads
    items = batch(
        scans, out_root, model=model, jobs=jobs, executor=executor, address=address, progress=not quiet,
        log=lambda m: click.echo(m, err=True), **kwargs,
    )
    click.echo(json.dumps([asdict(i) for i in items], indent=1) if json_out else summary_table(items))
    if any(i.status == "failed" for i in items):
        sys.exit(1)
