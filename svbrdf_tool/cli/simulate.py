"""``svbrdf-tool simulate``: render a simulated HDR scan of a material (procedural or a maps folder)."""

from __future__ import annotations

import click

from ..safety import FOLDER_RULE_HELP


@click.command("simulate")
@click.option("--material", help="Built-in procedural material: brushed, fabric, leather, paper, wood.")
@click.option("--maps", "maps_dir", type=click.Path(file_okay=False), help="Or an SVBRDF maps folder (reconstruction/ground-truth layout).")
@click.option("--device", default="builtin:lightstage-12288", show_default=True, help="Device preset (builtin:NAME) or device.json.")
@click.option("--patterns", type=click.Path(dir_okay=False), help="Patterns .npy (#, L); without it, seeded random 8-bit patterns are written.")
@click.option("--n-patterns", default=12, show_default=True, type=click.IntRange(1, 1024), help="How many random patterns when --patterns is not given.")
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(path_type=str), help="Scan folder to write (atomically). " + FOLDER_RULE_HELP)
@click.option("--resolution", default=1024, show_default=True, type=click.IntRange(1, 8192), help="Texture resolution of the material and of gt/ (texels per side).")
@click.option("--exposures", default="auto", show_default=True, help="'auto' (per-capture brackets) or a comma-separated list of seconds for every capture.")
@click.option("--noise/--no-noise", default=True, show_default=True, help="Seeded shot (Poisson, 20000 e- full well) and read (3 e-) noise.")
@click.option("--format", "fmt", default="tiff16", show_default=True, type=click.Choice(["tiff16", "exr"]), help="16-bit linear TIFF brackets (clipped) or float EXR frames (unclipped).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seeds the material, random patterns and noise.")
@click.option("--camera-scale", default=1.0, show_default=True, type=click.FloatRange(0, 4, min_open=True), help="Scale the camera resolution (the scan then carries a device.json).")
@click.option("--holdout", default=0, show_default=True, type=click.IntRange(0, 1024), help="Extra held-out validation captures (meta.holdout, not used by reconstruction).")
@click.option("--holdout-kind", default="uniform", show_default=True, type=click.Choice(["uniform", "sparse"]), help="Random patterns of the held-out captures: every LED at a random level, or ~2 % of the LEDs on (sharp highlights).")
@click.option("--dark", is_flag=True, help="Add a fixed-pattern dark current and write a dark frame.")
@click.option("--workers", type=click.IntRange(1, 256), help="Rendering processes (default: the CPUs available).")
@click.option("--chunk", default=256, show_default=True, type=click.IntRange(1, 1 << 16), help="Pixels per rendering chunk (a unit of work of the process pool; the kernel's own work arrays are ~3.5 MB whatever the chunk).")
@click.option("--overwrite", is_flag=True, help="Replace OUT even if it is not an earlier simulated scan (never an input, a captured scan, a model or a device folder).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars.")
def command(material, maps_dir, device, patterns, n_patterns, out_dir, resolution, exposures, noise, fmt, seed,
            camera_scale, holdout, holdout_kind, dark, workers, chunk, overwrite, quiet):
    """Render a simulated scan of a material into OUT: frames/, scan.json, patterns.npy, gt/.

    Give --material NAME (a built-in procedural material) or --maps DIR.  Each
    pattern is rendered per camera pixel with the shared physics and written as
    an exposure bracket; gt/ holds the ground-truth maps.  See docs/simulator.md.
    """
    from ..simulate import simulate

    res = simulate(
        out_dir, material=material, maps=maps_dir, device=device, patterns=patterns, n_patterns=n_patterns,
        resolution=resolution, exposures=exposures, noise=noise, fmt=fmt, seed=seed, camera_scale=camera_scale,
        holdout=holdout, holdout_kind=holdout_kind, dark=dark, workers=workers, chunk=chunk, overwrite=overwrite,
        progress=not quiet,
    )
    for note in res.notes:
        click.echo(f"note: {note}", err=True)
    w, h = res.camera_size
    hold = f" + {res.n_holdout} held-out" if res.n_holdout else ""
    click.echo(f"wrote {res.scan_dir} ({res.n_captures} captures{hold}, {res.n_frames} frames, {w}x{h} camera) "
               f"in {res.timings_s['total']:.1f} s")
