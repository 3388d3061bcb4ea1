"""``svbrdf-tool device-info``: describe a device preset or file."""

from __future__ import annotations

import json

import click

from ..safety import FILE_RULE_HELP


@click.command("device-info")
@click.argument("device", default="builtin:lightstage-12288")
@click.option("--save", "save_path", type=click.Path(path_type=str),
              help="Also write the device as JSON + NPZ here (never over an existing file: a device file is a "
                   "calibration). " + FILE_RULE_HELP)
def command(device, save_path):
    """Print a summary of DEVICE (a preset name like builtin:lightstage-12288, or a device.json)."""
    from pathlib import Path

    from ..device import load_device
    from ..errors import OutputError
    from ..safety import check_output, device_inputs

    if save_path:
        p = Path(save_path)  # Device.save writes p, p.npz and p_flat_field.exr beside it
        check_output([save_path, p.with_suffix(".npz"), p.with_name(p.stem + "_flat_field.exr")], device_inputs(device))
        if p.is_dir():
            raise OutputError("is a folder; --save takes a file name such as device.json", p)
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
