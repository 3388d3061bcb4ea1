"""``svbrdf-tool reconstruct``: scan folder -> SVBRDF maps, materials, gating pictures."""

from __future__ import annotations

import click

from ..safety import FOLDER_RULE_HELP


@click.command("reconstruct")
# Paths are plain strings: the library checks them and names the file in one line.
@click.argument("scan_dir", type=click.Path(path_type=str))
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(path_type=str), help="Output folder (replaced atomically). " + FOLDER_RULE_HELP)
@click.option("--patterns", type=click.Path(path_type=str), help="Patterns .npy; its hash must match the scan and the model.")
@click.option("--model", type=click.Path(path_type=str), help="Model package folder (default: models/default or $SVBRDF_TOOL_MODEL).")
@click.option("--resolution", default=1024, show_default=True, type=click.IntRange(8, 8192), help="Texels per side.")
@click.option("--chunk", default=8192, show_default=True, type=click.IntRange(1), help="Texels per chunk (bounds memory; rounded down to a multiple of 256).")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(1, 256), help="Fitting processes.")
@click.option("--threads", default=2, show_default=True, type=click.IntRange(1, 256), help="Inference threads.")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="ray: chunks of texels on Ray actors (the dist extra).")
@click.option("--address", default=None, help="Ray cluster address (HOST:PORT); default: a local Ray instance.")
@click.option("--all-leds", is_flag=True,
              help="Decode the specular lumitexel on every LED and fit from all of them (~2x slower inference; "
                   "default: only the LEDs the fit reads, docs/performance.md).")
@click.option("--refine/--no-refine", default=False, show_default=True,
              help="Refine each texel's normal, tangent, roughness and albedos against its own measurements after "
                   "the lumitexel fit (docs/fitting.md, 'Refinement': more accurate maps, slower).")
@click.option("--no-materials", is_flag=True, help="Skip the glTF/USD materials.")
@click.option("--overwrite", is_flag=True, help="Replace OUT even if it is not an earlier svbrdf-tool output (never an input, a scan, a model or a device folder).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars.")
def command(scan_dir, out_dir, patterns, model, resolution, chunk, workers, threads, executor, address, all_leds,
            refine, no_materials, overwrite, quiet):
    """Reconstruct the anisotropic GGX SVBRDF of SCAN_DIR into OUT.

    Ingests the HDR capture stack, runs the gated network in chunks, fits GGX per
    texel, and writes maps/, previews/, viz/, material.gltf, material.usda and
    report.json.
    """
    from ..reconstruct import reconstruct_to_folder

    out = reconstruct_to_folder(
        scan_dir, out_dir, model=model, materials=not no_materials, overwrite=overwrite,
        resolution=resolution, patterns=patterns, chunk=chunk, workers=workers, threads=threads, progress=not quiet,
        executor=executor, address=address, sparse=not all_leds, refine=refine,
    )
    import json

    report = json.loads((out / "report.json").read_text())
    t = report["timings_s"]
    st = report["statistics"]
    click.echo(f"reconstructed {st['valid_texels']} texels in {t['total']:.1f} s "
               f"(ingest {t.get('ingest', 0):.1f} s, inference {t.get('inference', 0):.1f} s, fitting {t.get('fitting', 0):.1f} s"
               + (", overlapped)" if report["config"].get("pipelined") else ")"))
    for w in report.get("warnings", []):
        click.echo(f"warning: {w}", err=True)
    click.echo(f"wrote {out}/")
    click.echo(f"  maps/        diffuse_albedo, specular_albedo, normal, tangent, roughness (EXR), mask, expert, gate, "
               f"residual")
    click.echo(f"  previews/    PNG pictures of the maps")
    click.echo(f"  viz/         experts.png, expert_lumitexels.png, gate_histogram.png, gating.json, residual.png")
    res = st.get("measurement_residual") or {}
    if res.get("after"):
        click.echo(f"  residual     median {100 * res['after']['median']:.2f} %, p90 {100 * res['after']['p90']:.2f} % "
                   f"of the measurements" + (f" (lumitexel fit: {100 * res['before']['median']:.2f} %, "
                                              f"{res.get('refined_texels', 0)} texels refined)" if res.get("refined") else ""))
    if "materials" in report:
        click.echo(f"  materials    {', '.join(report['materials'])}")
    click.echo(f"  report.json  inputs, model, timings, statistics, warnings")
    click.echo(f"report page (open in a browser): {out / 'report.html'}")
