"""``svbrdf-tool validate``: compare a relit SVBRDF with a captured photo (SSIM, PSNR, figure)."""

from __future__ import annotations

import json

import click

from ..safety import FILE_RULE_HELP


@click.command("validate")
@click.argument("recon_dir", type=click.Path(file_okay=False))
@click.argument("scan_dir", type=click.Path(file_okay=False))
@click.option("--capture", type=click.IntRange(0), help="Index into the scan's captures (a pattern the reconstruction saw).")
@click.option("--holdout", type=click.IntRange(0), help="Or index into the scan's held-out captures (meta.holdout; unseen patterns).")
@click.option("-o", "--out", "output", type=click.Path(path_type=str), help="Figure .png (photo | ours | error); numbers also in the same name .json. " + FILE_RULE_HELP)
@click.option("--downsample", default=1, show_default=True, type=click.Choice(["1", "2", "4", "8"]), help="Compare at 1/n of the camera resolution.")
@click.option("--workers", type=click.IntRange(1, 256), help="Rendering processes (default: the CPUs available).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def command(recon_dir, scan_dir, capture, holdout, output, downsample, workers, quiet):
    """Relight RECON_DIR under the pattern of a capture of SCAN_DIR and compare with its HDR photo.

    Prints SSIM (tone-mapped luminance) and PSNR (tone-mapped RGB); see docs/simulator.md.
    """
    from ..relight import validate

    res = validate(recon_dir, scan_dir, capture=capture, holdout=holdout, output=output,
                   downsample=int(downsample), workers=workers, progress=not quiet)
    psnr = "inf" if res["psnr_db"] is None else f"{res['psnr_db']:.2f}"
    click.echo(f"SSIM {res['ssim']:.4f}  PSNR {psnr} dB  (relative RMSE {res['rmse_linear_rel']:.4f}, "
               f"{res['pixels_compared']} pixels)")
    if output:
        click.echo(f"wrote {res['figure']} and {res['json']}")
    else:
        click.echo(json.dumps(res, indent=1))
