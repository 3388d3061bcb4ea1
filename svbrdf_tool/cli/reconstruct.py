"""``svbrdf-tool reconstruct``: scan folder -> SVBRDF maps, materials, gating pictures."""

from __future__ import annotations

import click

from ..outputs.textures import DEFAULT_TEXTURE_SIZE
from ..safety import FOLDER_RULE_HELP


def config_default(name: str):
    """The default of the :class:`~svbrdf_tool.reconstruct.ReconstructConfig` field ``name`` (one place for them)."""
    from dataclasses import fields

    from ..reconstruct import ReconstructConfig

    return next(f.default for f in fields(ReconstructConfig) if f.name == name)


@click.command("reconstruct")
# Paths are plain strings: the library checks them and names the file in one line.
@click.argument("scan_dir", type=click.Path(path_type=str))
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(path_type=str), help="Output folder (replaced atomically). " + FOLDER_RULE_HELP)
@click.option("--patterns", type=click.Path(path_type=str), help="Patterns .npy; its hash must match the scan and the model.")
@click.option("--model", type=click.Path(path_type=str), help="Model package folder (default: models/default or $SVBRDF_TOOL_MODEL).")
@click.option("--resolution", default=config_default("resolution"), show_default=True, type=click.IntRange(8, 8192), help="Texels per side.")
@click.option("--chunk", default=config_default("chunk"), show_default=True, type=click.IntRange(1), help="Texels per chunk (bounds memory; rounded down to a multiple of 256).")
@click.option("--workers", default=config_default("workers"), show_default=True, type=click.IntRange(1, 256), help="Fitting processes.")
@click.option("--threads", default=config_default("threads"), show_default=True, type=click.IntRange(1, 256), help="Inference threads.")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="ray: chunks of texels on Ray actors (the dist extra).")
@click.option("--address", default=None, help="Ray cluster address (HOST:PORT); default: a local Ray instance.")
@click.option("--all-leds", is_flag=True,
              help="Decode the specular lumitexel on every LED and fit from all of them (~2x slower inference; "
                   "default: only the LEDs the fit reads, docs/performance.md).")
@click.option("--refine/--no-refine", default=config_default("refine"), show_default=True,
              help="Refine each texel's normal, tangent, roughness and albedos against its own measurements after "
                   "the lumitexel fit (docs/fitting.md, 'Refinement': more accurate maps, slower).")
@click.option("--fit", "fit_preset", type=click.Choice(["default", "accurate"]), default="default", show_default=True,
              help="GGX fit preset: accurate adds LM iterations on every lit LED (~11x slower fit; docs/fitting.md).")
@click.option("--resume", is_flag=True,
              help="Continue an interrupted run into OUT from the chunks it completed (kept beside OUT); the maps are "
                   "those of an uninterrupted run. Without earlier chunks of the same inputs and settings it starts "
                   "from the first chunk.")
@click.option("--texture-size", default=DEFAULT_TEXTURE_SIZE, show_default=True, type=click.IntRange(1, 8192),
              help="Largest side of the glTF/USD textures; larger maps are reduced for the materials only (maps/ "
                   "keeps the full resolution; docs/materials.md, 'Texture size').")
@click.option("--no-materials", is_flag=True, help="Skip the glTF/USD materials.")
@click.option("--overwrite", is_flag=True, help="Replace OUT even if it is not an earlier svbrdf-tool output (never an input, a scan, a model or a device folder).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars.")
def command(scan_dir, out_dir, patterns, model, resolution, chunk, workers, threads, executor, address, all_leds,
            refine, fit_preset, resume, texture_size, no_materials, overwrite, quiet):
    """Reconstruct the anisotropic GGX SVBRDF of SCAN_DIR into OUT.

    Ingests the HDR capture stack, runs the gated network in chunks, fits GGX per
    texel, and writes maps/, previews/, viz/, material.gltf, material.usda,
    report.json and report.html (with its pictures in report/).
    """
    from ..reconstruct import FIT_PRESETS, ReconstructConfig, reconstruct_to_folder

    config = ReconstructConfig(resolution=resolution, chunk=chunk, workers=workers, threads=threads,
                               sparse=not all_leds, refine=refine, fit=FIT_PRESETS[fit_preset]())
    out = reconstruct_to_folder(scan_dir, out_dir, model=model, config=config, materials=not no_materials,
                                overwrite=overwrite, resume=resume, texture_size=texture_size, patterns=patterns, progress=not quiet,
                                executor=executor, address=address)
    import json

    report = json.loads((out / "report.json").read_text())
    t = report["timings_s"]
    st = report["statistics"]
    click.echo(f"reconstructed {st['valid_texels']} texels in {t['total']:.1f} s "
               f"(ingest {t.get('ingest', 0):.1f} s, inference {t.get('inference', 0):.1f} s, fitting {t.get('fitting', 0):.1f} s"
               + (", overlapped)" if report["config"].get("pipelined") else ")"))
    if report.get("resumed"):
        r = report["resumed"]
        click.echo(f"resumed: {r['chunks_taken_over']} of {r['chunks']} chunks taken over from the interrupted run",
                   err=True)
    for w in report.get("warnings", []):
        click.echo(f"warning: {w}", err=True)
    click.echo(f"wrote {out}/")
    click.echo("  maps/        diffuse_albedo, specular_albedo, normal, tangent, roughness (EXR), mask, expert, gate, "
               "residual")
    click.echo("  previews/    PNG pictures of the maps")
    click.echo("  viz/         experts.png, expert_lumitexels.png, gate_histogram.png, gating.json, residual.png")
    res = st.get("measurement_residual") or {}
    if res.get("after"):
        click.echo(f"  residual     median {100 * res['after']['median']:.2f} %, p90 {100 * res['after']['p90']:.2f} % "
                   f"of the measurements" + (f" (lumitexel fit: {100 * res['before']['median']:.2f} %, "
                                              f"{res.get('refined_texels', 0)} texels refined)" if res.get("refined") else ""))
    if "materials" in report:
        click.echo(f"  materials    {', '.join(report['materials'])}")
    click.echo("  report.json  inputs, model, timings, statistics, warnings")
    click.echo(f"report page (open in a browser): {out / 'report.html'}")
