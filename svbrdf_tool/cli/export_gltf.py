"""``svbrdf-tool export-gltf``: an SVBRDF maps folder -> glTF 2.0 (.gltf + .bin + PNGs, or .glb)."""

from __future__ import annotations

import click

from ..safety import FILE_RULE_HELP


@click.command("export-gltf")
@click.argument("recon_dir", type=click.Path(path_type=str))
@click.option("-o", "--out", "out_path", required=True, type=click.Path(path_type=str),
              help="Output file: .gltf (with .bin and PNG textures beside it) or .glb (one file). " + FILE_RULE_HELP)
@click.option("--name", help="Material and node name (default: the output file's stem).")
@click.option("--anisotropy", type=click.Choice(["auto", "always", "never"]), default="auto", show_default=True,
              help="Carry the anisotropy: auto = unless the maps are isotropic; never = isotropic roughness "
                   "(ax ay)^(1/4), for viewers whose anisotropic lobe ignores normal maps (docs/materials.md).")
def command(recon_dir, out_path, name, anisotropy):
    """Write the SVBRDF of RECON_DIR (a reconstruction or ground-truth maps folder) as glTF 2.0.

    A quad of the sample's physical size (metres, +Y up) with an anisotropic material:
    KHR_materials_anisotropy, KHR_materials_specular, 16-bit data textures. See
    docs/materials.md.
    """
    from ..outputs.gltf import write_gltf
    from ..svbrdf import SVBRDF

    path = write_gltf(SVBRDF.load(recon_dir), out_path, name=name, source=recon_dir, anisotropy=anisotropy)
    click.echo(f"wrote {path}")
