"""``svbrdf-tool export-usd``: an SVBRDF maps folder -> USD (.usda + PNGs + .mtlx, or .usdz)."""

from __future__ import annotations

import click

from ..safety import FILE_RULE_HELP


@click.command("export-usd")
@click.argument("recon_dir", type=click.Path(path_type=str))
@click.option("-o", "--out", "out_path", required=True, type=click.Path(path_type=str),
              help="Output file: .usda (with PNG textures and a .mtlx beside it) or .usdz (one package). " + FILE_RULE_HELP)
@click.option("--name", help="Material name (default: the output file's stem).")
@click.option("--anisotropy", type=click.Choice(["auto", "always", "never"]), default="auto", show_default=True,
              help="Carry the anisotropy: auto = unless the maps are isotropic; never = isotropic roughness "
                   "(ax ay)^(1/4), for viewers whose anisotropic lobe ignores normal maps (docs/materials.md).")
def command(recon_dir, out_path, name, anisotropy):
    """Write the SVBRDF of RECON_DIR (a reconstruction or ground-truth maps folder) as USD.

    A quad bound to a material with a UsdPreviewSurface network and a MaterialX
    gltf_pbr network (render context mtlx) that carries the anisotropy. See
    docs/materials.md.
    """
    from ..outputs.usd import write_usd
    from ..svbrdf import SVBRDF

    path = write_usd(SVBRDF.load(recon_dir), out_path, name=name, source=recon_dir, anisotropy=anisotropy)
    click.echo(f"wrote {path}")
