"""Reconstruction under a calibration error: the refinement's maps against the unrefined ones.

A real device's calibration errs: each LED's measured intensity and position are off by a few
percent and about a millimetre.  This benchmark photographs each material with a *perturbed*
device (every LED's RGB intensity scaled by a factor uniform in [0.95, 1.05], its position moved
by a uniform offset in [-1, 1] mm per axis; seeded), then reconstructs the scan with the
*nominal* calibration (the scan's device files replaced by the nominal ones), without and with
``--refine``, and compares both with the ground truth.  The same scan photographed by the
nominal device is the reference row.

    nice python benchmarks/bench_calibration.py --out runs/calibration [--materials brushed,wood] [--resolution 128]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def perturbed(device, seed: int, intensity: float = 0.05, position_mm: float = 1.0):
    rng = np.random.default_rng(seed)
    L = device.n_leds
    return dataclasses.replace(
        device, name=device.name + "-perturbed",
        led_intensity=device.led_intensity * rng.uniform(1 - intensity, 1 + intensity, (L, 1)),
        led_positions_mm=device.led_positions_mm + rng.uniform(-position_mm, position_mm, (L, 3)))


def with_nominal_calibration(scan: Path, nominal, tmp: Path) -> None:
    """Replace the LED calibration in the scan's device files by the nominal one (what a user whose
    calibration is off has); the scan's camera (scaled by the simulator) is kept."""
    from svbrdf_tool.device import load_device

    shot = load_device(scan / "device.json")
    fixed = dataclasses.replace(shot, name=nominal.name, led_intensity=nominal.led_intensity,
                                led_positions_mm=nominal.led_positions_mm)
    fixed.save(tmp / "device.json")
    for f in ("device.json", "device.npz"):
        shutil.copyfile(tmp / f, scan / f)
    doc = json.loads((scan / "scan.json").read_text())
    doc["device_fingerprint"] = fixed.fingerprint
    (scan / "scan.json").write_text(json.dumps(doc, indent=1) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/calibration")
    ap.add_argument("--materials", default="brushed,fabric,leather,paper,wood")
    ap.add_argument("--model", default=str(ROOT / "models" / "default"))
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--camera-scale", type=float, default=0.25)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args(argv)

    from svbrdf_tool.compare import compare
    from svbrdf_tool.device import load_device
    from svbrdf_tool.simulate import simulate
    from svbrdf_tool.svbrdf import SVBRDF

    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    nominal = load_device("builtin:lightstage-12288")
    bad = perturbed(nominal, args.seed)
    bad.save(out / "perturbed" / "device.json")
    rows = []
    f = lambda e, k, s=1, d=2: "–" if e[k]["median"] is None else f"{e[k]['median'] * s:.{d}f}"
    print("| material | photographed by | pipeline | normal med / p90 | tangent med | alpha rel. | rho_d abs. | rho_s rel. | residual med |")
    print("|---|---|---|---|---|---|---|---|---|")
    for mat in args.materials.split(","):
        for label, dev in (("nominal device", "builtin:lightstage-12288"), ("perturbed device", str(out / "perturbed" / "device.json"))):
            scan = out / f"{mat}-{label.split()[0]}-scan"
            simulate(scan, material=mat, device=dev, patterns=Path(args.model) / "patterns.npy",
                     resolution=args.resolution, camera_scale=args.camera_scale, seed=0, progress=False)
            if label.startswith("perturbed"):
                with_nominal_calibration(scan, nominal, out / f"{mat}-nominal-calibration")
            for refine in (False, True):
                recon = out / f"{mat}-{label.split()[0]}-{'refined' if refine else 'plain'}"
                subprocess.run([sys.executable, "-m", "svbrdf_tool.cli", "reconstruct", str(scan), "-o", str(recon),
                                "--model", args.model, "--resolution", str(args.resolution), "--no-materials", "-q",
                                "--refine" if refine else "--no-refine"], check=True, stdout=subprocess.DEVNULL)
                e = compare(SVBRDF.load(recon), SVBRDF.load(scan / "gt"))
                res = json.loads((recon / "report.json").read_text())["statistics"]["measurement_residual"]["after"]
                rows.append({"material": mat, "device": label, "refine": refine, "errors": e, "residual": res})
                print(f"| {mat} | {label} | {'network + refine' if refine else 'network'} | "
                      f"{f(e, 'normal_deg')} / {e['normal_deg']['p90']:.2f} | {f(e, 'tangent_deg_anisotropic')} | "
                      f"{f(e, 'alpha_rel', 100, 1)} % | {f(e, 'rho_d_abs', 1, 3)} | {f(e, 'rho_s_rel', 100, 1)} % | "
                      f"{100 * res['median']:.2f} % |", flush=True)
    (out / "calibration.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
