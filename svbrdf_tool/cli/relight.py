"""``svbrdf-tool relight``: render an SVBRDF maps folder through the device into the camera view."""

from __future__ import annotations

import json

import click

from ..safety import FILE_RULE_HELP


@click.command("relight")
@click.argument("recon_dir", type=click.Path(file_okay=False))
@click.option("--pattern", "pattern_file", type=click.Path(dir_okay=False), help="Patterns .npy; lit with row --row.")
@click.option("--row", default=0, show_default=True, type=click.IntRange(0), help="Row of --pattern to use.")
@click.option("--led", type=click.IntRange(0), help="Or light a single LED (index).")
@click.option("--pattern-seed", type=int, help="Or a seeded random 8-bit pattern (as simulate's held-out captures).")
@click.option("--pattern-kind", default="uniform", show_default=True, type=click.Choice(["uniform", "sparse"]), help="Kind of the --pattern-seed pattern (a held-out capture records its own).")
@click.option("-o", "--out", "output", required=True, type=click.Path(path_type=str), help="Image: .exr (linear float) or .png (sRGB preview). " + FILE_RULE_HELP)
@click.option("--device", help="Device preset or device.json (default: the one recorded with the maps, else builtin:lightstage-12288).")
@click.option("--units", default="device", show_default=True, type=click.Choice(["device", "camera"]), help="device: calibrated device units; camera: camera values per second (x --exposure).")
@click.option("--exposure", "exposure_s", type=click.FloatRange(0, min_open=True), help="With --units camera: the exposure in seconds.")
@click.option("--camera-scale", default=1.0, show_default=True, type=click.FloatRange(0, 4, min_open=True), help="Scale the camera resolution.")
@click.option("--workers", type=click.IntRange(1, 256), help="Rendering processes (default: the CPUs available).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def command(recon_dir, pattern_file, row, led, pattern_seed, pattern_kind, output, device, units, exposure_s,
            camera_scale, workers, quiet):
    """Relight RECON_DIR (SVBRDF maps) under one pattern or LED, as the device's camera sees it (no noise).

    Give one of --pattern P.npy [--row K], --led N or --pattern-seed S.
    """
    from ..relight import relight_to_file

    info = relight_to_file(
        recon_dir, output, device=device, pattern=pattern_file if led is None and pattern_seed is None else None,
        row=row, led=led, pattern_seed=pattern_seed, pattern_kind=pattern_kind, units=units, exposure_s=exposure_s,
        camera_scale=camera_scale, workers=workers, progress=not quiet,
    )
    click.echo(json.dumps(info, indent=1))
