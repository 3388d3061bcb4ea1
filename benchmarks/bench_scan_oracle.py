"""What a simulated scan's own measurements allow: the fit and the refinement started from the ground truth.

The quality benchmark's oracle row (benchmarks/bench_quality.py) fits lumitexels rendered exactly at
each texel, with measurements to match; a scan's measurements are not that exact: the camera sees
the sample in perspective, each texel's value is resampled from the pixels around it, so wherever a
material varies within a pixel's footprint the measurements mix neighbouring texels' reflectance, and
the HDR merge adds its noise.  This benchmark feeds the fitter the exact lumitexels of the ground
truth (2 % noise, as the oracle row) together with the scan's ingested measurements, which the RGB
albedo solve and the refinement read, and reports per material:

- the relative measurement residual of the ground truth's own parameters (the lumitexel fit of exact
  lumitexels, 0.02 degrees from them): how far the scan's measurements are from the per-texel model
  at the true parameters (the noise floor of an HDR capture is 1-2 %);
- the errors of that fit (rho_d and rho_s from the measurements) and of the refinement started there:
  what the refinement does to a perfect start when the photographs are what the scan holds.

So a refined network's error that stays above this row's refined error is the network's start; one
near it is what the scan's measurements support at this resolution.

    python benchmarks/bench_scan_oracle.py [--materials brushed,fabric] [--resolution 256] [--camera-scale 0.25]
        [--texels 3000] [--out runs/scan-oracle] [--network] [--sweep]

``--network`` adds the start a reconstruction has (the model's decode of the same texels' measurements);
``--sweep`` refines with several priors on the normal's tilt besides the default.

Scans are simulated as the quality benchmark does (seed 0, the shipped model's patterns) into --out;
the bundled example's scan (brushed, 256², camera 0.25) is used as it is when --materials brushed and the
defaults are asked for.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def refine_settings(sweep: bool = False) -> dict:
    """label -> RefineConfig (None: the lumitexel fit alone): the default, and with ``sweep`` other tilt priors."""
    from svbrdf_tool.fitting.refine import RefineConfig

    base = RefineConfig()
    settings = {"fit": None, "fit + refine": base}
    if sweep:
        for sd in (1.0, 2.0, 8.0):
            settings[f"fit + refine, sigma_rot {sd:g} deg"] = dataclasses.replace(base, sigma_rot_deg=sd)
    return settings


def scan_oracle(scan: Path, resolution: int, n: int, seed: int = 0, model: str | None = None,
                refines: dict | None = None) -> dict:
    """Errors of the fits per start (``truth``: exact lumitexels; ``network``: ``model``'s decode of the scan's
    measurements) and refinement setting (``refines``: label -> RefineConfig or None; :func:`refine_settings`)."""
    from svbrdf_tool.capture import ingest
    from svbrdf_tool.compare import compare
    from svbrdf_tool.fitting import FitConfig, fit_lumitexels
    from svbrdf_tool.physics import Rig, lumitexels
    from svbrdf_tool.svbrdf import SVBRDF

    meas = ingest(scan, resolution=resolution, progress=False)
    gt = SVBRDF.load(scan / "gt")
    if gt.normal.shape[0] != resolution:
        raise SystemExit(f"{scan / 'gt'}: ground truth is {gt.normal.shape[0]}², not {resolution}²")
    device = meas.device
    rng = np.random.default_rng(seed)
    valid = np.flatnonzero(meas.mask.ravel() & gt.mask.ravel())
    idx = np.sort(rng.choice(valid, size=min(n, valid.size), replace=False))
    f = lambda a: np.asarray(a).reshape(resolution * resolution, -1)[idx].astype(np.float32)
    pos = np.asarray(meas.positions_mm[idx], np.float32)
    nrm, tan, rough = f(gt.normal), f(gt.tangent), f(gt.roughness)
    rd_rgb, rs_rgb = f(gt.diffuse_albedo), f(gt.specular_albedo)
    rig = Rig.from_device(device)
    dif, spe = [], []
    for s in range(0, idx.size, 256):
        sl = slice(s, s + 256)
        d, sp = lumitexels(rig, pos[sl], nrm[sl], tan[sl], rough[sl, 0], rough[sl, 1], rd_rgb[sl].mean(1),
                           rs_rgb[sl].mean(1))
        dif.append(d)
        spe.append(sp)
    noise = lambda a: a * (1 + 0.02 * rng.standard_normal(a.shape)).astype(np.float32)
    dif, spe = noise(np.concatenate(dif)), noise(np.concatenate(spe))
    rgb = np.asarray(meas.rgb[idx], np.float32)
    starts = {"truth": (dif, spe)}
    if model is not None:
        from svbrdf_tool.inference import load_model

        net = load_model(model)
        dec = net.run(rgb.mean(-1), positions_mm=pos if net.use_position else None)
        starts["network"] = (np.maximum(dec["diffuse"], 0), np.maximum(dec["specular"], 0))
    ref = SVBRDF(rd_rgb[None], rs_rgb[None], nrm[None], tan[None], rough[None], np.ones((1, idx.size), bool))
    out = {"texels": int(idx.size)}
    for start, (d_in, s_in) in starts.items():
        for label, rcfg in (refines or refine_settings()).items():
            t0 = time.perf_counter()
            fit = fit_lumitexels(rig, pos, d_in, s_in, rgb, meas.patterns, workers=2, config=FitConfig(refine=rcfg),
                                 led_intensity_rgb=device.led_intensity)
            rec = SVBRDF(fit.rho_d_rgb[None], fit.rho_s_rgb[None], fit.normal[None], fit.tangent[None],
                         np.stack([fit.ax, fit.ay], 1)[None], np.ones((1, idx.size), bool))
            out[(start, label)] = {"seconds": round(time.perf_counter() - t0, 1), "errors": compare(rec, ref),
                                   "residual_after": np.percentile(fit.residual_after, [50, 90]).tolist()}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--materials", default="brushed,fabric,leather,paper,wood")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--camera-scale", type=float, default=0.25)
    ap.add_argument("--texels", type=int, default=3000)
    ap.add_argument("--model", default=str(ROOT / "models" / "default"))
    ap.add_argument("--out", default="runs/scan-oracle")
    ap.add_argument("--network", action="store_true", help="also start from --model's decode of the scan")
    ap.add_argument("--sweep", action="store_true",
                    help="refine with several priors on the normal's tilt (sigma_rot_deg) besides the default")
    args = ap.parse_args(argv)
    from svbrdf_tool.simulate import simulate

    refines = refine_settings(args.sweep)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"resolution {args.resolution}², camera {args.camera_scale:g} x 1024 px, {args.texels} random valid texels "
          "per scan; exact lumitexels of the ground truth (2 % noise) with the scan's own measurements\n")
    print("| material | start | stage | residual median / p90 | normal median / p90 | tangent median | alpha rel. median | "
          "rho_d abs. median | rho_s rel. median | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for mat in args.materials.split(","):
        if mat == "brushed" and args.resolution == 256 and args.camera_scale == 0.25:
            scan = ROOT / "examples" / "brushed" / "scan"
        else:
            scan = out / f"{mat}-{args.resolution}-scan"
            if not (scan / "scan.json").exists():
                simulate(scan, material=mat, device="builtin:lightstage-12288",
                         patterns=Path(args.model) / "patterns.npy", resolution=args.resolution,
                         camera_scale=args.camera_scale, holdout=1, holdout_kind="sparse", seed=0, progress=False)
        r = scan_oracle(scan, args.resolution, args.texels, model=args.model if args.network else None, refines=refines)
        for key in [k for k in r if isinstance(k, tuple)]:
            e, s = r[key]["errors"], r[key]
            res = s["residual_after"]
            tan = e["tangent_deg_anisotropic"]["median"]
            print(f"| {mat} | {key[0]} | {key[1]} | {100 * res[0]:.2f} % / {100 * res[1]:.2f} % | {e['normal_deg']['median']:.2f} / "
                  f"{e['normal_deg']['p90']:.2f} | {'–' if tan is None else f'{tan:.2f}'} | "
                  f"{100 * e['alpha_rel']['median']:.1f} % | {e['rho_d_abs']['median']:.4f} | "
                  f"{100 * e['rho_s_rel']['median']:.1f} % | {s['seconds']:.1f} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
