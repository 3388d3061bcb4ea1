"""The measurement-space refinement on held-out texels: the prior's weight, and what the refinement buys.

Texels with known parameters (random texels of the training distribution drawn with a seed the
other benchmarks do not use, and an invented material: a random mix of the training ranges with
normals up to 35 degrees) are rendered exactly by the shared physics (1 % measurement noise);
the model's ONNX graph decodes their measurements; the project's GGX fit fits the decoded
lumitexels (the start); then the refinement runs with each prior setting of a sweep.  Also:
the oracle start (exact lumitexels) refined with exact measurements, which must stay at the
fitter's floor.  Gray albedos (the three channels equal).

    python benchmarks/bench_refine.py [models/default] [--texels 768]

Prints one table row per setting: normal median / p90 (deg), tangent median where anisotropic,
alpha relative median, rho_d absolute, rho_s relative, measurement residual median, seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_model import MEASUREMENT_NOISE, render  # noqa: E402


def errors(fit, t) -> dict:
    from svbrdf_tool.compare import compare
    from svbrdf_tool.svbrdf import SVBRDF

    n = len(t["ax"])
    mk = lambda a, c: np.asarray(a, np.float32).reshape((1, n, c))
    gray3 = lambda a: mk(np.repeat(np.asarray(a)[:, None], 3, 1), 3)
    rec = SVBRDF(mk(fit.rho_d_rgb, 3), mk(fit.rho_s_rgb, 3), mk(fit.normal, 3), mk(fit.tangent, 3),
                 mk(np.stack([fit.ax, fit.ay], 1), 2), np.ones((1, n), bool))
    ref = SVBRDF(gray3(t["rho_d"]), gray3(t["rho_s"]), mk(t["normal"], 3), mk(t["tangent"], 3),
                 mk(np.stack([t["ax"], t["ay"]], 1), 2), np.ones((1, n), bool))
    e = compare(rec, ref)
    return {"normal": (e["normal_deg"]["median"], e["normal_deg"]["p90"]), "tangent": e["tangent_deg_anisotropic"]["median"],
            "alpha": e["alpha_rel"]["median"], "rho_d": e["rho_d_abs"]["median"], "rho_s": e["rho_s_rel"]["median"],
            "residual": float(np.median(fit.residual_after))}


def invented_material(n: int, seed: int) -> dict:
    """A material none of the procedural five is: rough-to-glossy, tinted, normals up to 35 degrees."""
    from svbrdf_tool.physics.sampling import random_materials

    t = random_materials(n, seed, max_tilt_deg=35.0)
    rng = np.random.default_rng(seed + 1)
    t["rho_d"] = rng.uniform(0.05, 0.6, n)
    t["rho_s"] = rng.uniform(0.2, 3.0, n)
    return t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", nargs="?", default=str(ROOT / "models" / "default"))
    ap.add_argument("--texels", type=int, default=768)
    ap.add_argument("--seed", type=int, default=101, help="held out: bench_model.py uses 0")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)

    from svbrdf_tool.device import load_device
    from svbrdf_tool.fitting import FitConfig, fit_lumitexels
    from svbrdf_tool.fitting.refine import RefineConfig
    from svbrdf_tool.physics.sampling import random_materials
    from svbrdf_tool.inference import load_model
    from svbrdf_tool.physics import Rig

    net = load_model(args.model)
    device = load_device("builtin:" + net.card["device"]["name"])
    patterns = np.load(Path(args.model) / "patterns.npy").astype(np.float32)
    rig64, rig = Rig.from_device(device, dtype=np.float64), Rig.from_device(device)
    rng = np.random.default_rng(args.seed + 7)
    base = RefineConfig()
    sweep = [("no refinement", None)]
    for s_rot in (1.0, 4.0, 15.0):
        for s_la in (0.25, 0.7, 2.0):
            sweep.append((f"sigma_rot {s_rot:g} deg, sigma_log_alpha {s_la:g}",
                          dataclasses.replace(base, sigma_rot_deg=s_rot, sigma_log_alpha=s_la)))
    sweep.append(("default, no photometric stereo", dataclasses.replace(base, photometric_stereo=False)))
    sweep.append(("default, 12 iterations", dataclasses.replace(base, iterations=12)))
    sets = {"training distribution (held out)": random_materials(args.texels, args.seed, max_tilt_deg=40.0),
            "invented material": invented_material(args.texels, args.seed + 50)}
    print(f"default: {base}")
    for name, t in sets.items():
        dif, spe, full = render(rig64, t)
        meas = (full.astype(np.float64) @ patterns.T.astype(np.float64)).astype(np.float32)
        exact = np.repeat(meas[:, :, None], 3, 2)
        meas *= (1 + MEASUREMENT_NOISE * rng.standard_normal(meas.shape)).astype(np.float32)
        meas3 = np.repeat(meas[:, :, None], 3, 2)
        out = net.run(meas, positions_mm=t["pos"].astype(np.float32) if net.use_position else None)
        pos = t["pos"].astype(np.float32)
        print(f"\n### {name} ({len(t['ax'])} texels)\n")
        print("| start | refinement | normal med / p90 | tangent med | alpha rel. | rho_d abs. | rho_s rel. | residual | s |")
        print("|---|---|---|---|---|---|---|---|---|")
        for label, cfg in sweep:
            t0 = time.perf_counter()
            fit = fit_lumitexels(rig, pos, np.maximum(out["diffuse"], 0), np.maximum(out["specular"], 0), meas3,
                                 patterns, workers=args.workers, config=FitConfig(refine=cfg))
            print(row("network", label, errors(fit, t), time.perf_counter() - t0), flush=True)
        for label, cfg in (("no refinement", None), ("default", base)):
            t0 = time.perf_counter()
            fit = fit_lumitexels(rig, pos, dif, spe, exact, patterns, workers=args.workers, config=FitConfig(refine=cfg))
            print(row("oracle (exact)", label, errors(fit, t), time.perf_counter() - t0), flush=True)


def row(start, label, e, seconds) -> str:
    f = lambda v, s=1, d=2: "–" if v is None else f"{v * s:.{d}f}"
    return (f"| {start} | {label} | {f(e['normal'][0])} / {f(e['normal'][1])} | {f(e['tangent'])} | "
            f"{f(e['alpha'], 100, 1)} % | {f(e['rho_d'], 1, 4)} | {f(e['rho_s'], 100, 1)} % | "
            f"{f(e['residual'], 100, 2)} % | {seconds:.1f} |")


if __name__ == "__main__":
    main()
