"""``svbrdf-tool device-info``: describe a device preset or file."""

from __future__ import annotations

import json

import click


@click.command("device-info")
@click.argument("device", default="builtin:lightstage-12288")
@click.option("--save", "save_path", type=click.Path(dir_okay=False), help="Also write the device as JSON + NPZ here.")
def command(device, save_path):
    """Print a summary of DEVICE (a preset name like builtin:lightstage-12288, or a device.json)."""
    from ..device import load_device

    d = load_device(device)
    info = {
        "name": d.name,
        "fingerprint": d.fingerprint,
        "n_leds": d.n_leds,
        "n_groups": d.n_groups,
        "camera": {"width": d.camera.width, "height": d.camera.height, "focal_px": float(d.camera.K[0, 0]),
                   "centre_mm": [round(float(v), 3) for v in d.camera.centre_mm]},
        "sample_size_mm": [float(v) for v in d.sample_size_mm],
    }
    click.echo(json.dumps(info, indent=1))
    if save_path:
        d.save(save_path)
        click.echo(f"wrote {save_path}", err=True)
