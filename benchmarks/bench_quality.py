"""End-to-end quality per procedural material; writes docs/quality.md.

For each material: simulate a noisy 16-bit scan on lightstage-12288 (camera at
``--camera-scale`` of 1024 px, texture ``--resolution``) with the shipped model's
patterns plus one held-out sparse pattern, reconstruct it with the shipped model,
compare the maps with the ground truth (svbrdf_tool.compare), and relight the
reconstruction under the held-out pattern against the captured photo (SSIM, PSNR).
An "oracle" row fits lumitexels rendered exactly from the ground truth at a random
subset of texels: it separates the network's error from the fitter's.

    nice python benchmarks/bench_quality.py --out runs/quality [--materials brushed,wood]
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def oracle_fit(gt, device, n: int, seed: int = 0) -> dict:
    from svbrdf_tool.compare import compare
    from svbrdf_tool.fitting import fit_lumitexels
    from svbrdf_tool.physics import Rig, lumitexels
    from svbrdf_tool.svbrdf import SVBRDF

    rng = np.random.default_rng(seed)
    R = gt.resolution
    idx = rng.choice(np.flatnonzero(gt.mask.ravel()), size=min(n, int(gt.mask.sum())), replace=False)
    pos = device.texel_positions_mm(R)[idx].astype(np.float32)
    f = lambda a: a.reshape(R * R, -1)[idx].astype(np.float32)
    n_, t_, r_ = f(gt.normal), f(gt.tangent), f(gt.roughness)
    rd, rs = f(gt.diffuse_albedo).mean(1), f(gt.specular_albedo).mean(1)
    rig = Rig.from_device(device)
    dif, spe = [], []
    for s in range(0, len(idx), 256):
        d, sp = lumitexels(rig, pos[s:s + 256], n_[s:s + 256], t_[s:s + 256], r_[s:s + 256, 0], r_[s:s + 256, 1],
                           rd[s:s + 256], rs[s:s + 256])
        dif.append(d)
        spe.append(sp)
    noise = lambda a: a * (1 + 0.02 * rng.standard_normal(a.shape)).astype(np.float32)
    fit = fit_lumitexels(rig, pos, noise(np.concatenate(dif)), noise(np.concatenate(spe)), workers=2)
    # a 1-row "map" of the fitted texels against the same texels of the ground truth
    shape = (1, len(idx))
    mk = lambda a, c: np.asarray(a, np.float32).reshape(shape + (c,))
    rec = SVBRDF(mk(np.repeat(fit.rho_d_gray[:, None], 3, 1), 3), mk(np.repeat(fit.rho_s_gray[:, None], 3, 1), 3),
                 mk(fit.normal, 3), mk(fit.tangent, 3), mk(np.stack([fit.ax, fit.ay], 1), 2), np.ones(shape, bool))
    ref = SVBRDF(mk(np.repeat(rd[:, None], 3, 1), 3), mk(np.repeat(rs[:, None], 3, 1), 3), mk(n_, 3), mk(t_, 3),
                 mk(r_, 2), np.ones(shape, bool))
    rec.normal.shape  # noqa: B018 (shapes are (1, n, c); compare() works on any 2-D grid)
    return compare(rec, ref)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/quality")
    ap.add_argument("--materials", default="brushed,fabric,leather,paper,wood")
    ap.add_argument("--model", default=str(ROOT / "models" / "default"))
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--camera-scale", type=float, default=0.25)
    ap.add_argument("--oracle-texels", type=int, default=2000)
    ap.add_argument("--doc", default=str(ROOT / "docs" / "quality.md"))
    args = ap.parse_args(argv)

    from svbrdf_tool.compare import compare
    from svbrdf_tool.device import load_device
    from svbrdf_tool.relight import validate
    from svbrdf_tool.simulate import simulate
    from svbrdf_tool.svbrdf import SVBRDF

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    device = load_device("builtin:lightstage-12288")
    rows = []
    for mat in args.materials.split(","):
        t0 = time.perf_counter()
        scan = out / f"{mat}-scan"
        simulate(scan, material=mat, device="builtin:lightstage-12288", patterns=Path(args.model) / "patterns.npy",
                 resolution=args.resolution, camera_scale=args.camera_scale, holdout=1, holdout_kind="sparse",
                 seed=0, progress=False)
        t1 = time.perf_counter()
        recon = out / f"{mat}-recon"
        if recon.exists():
            shutil.rmtree(recon)
        # in a child process, so that its peak memory is measured (ru_maxrss of the largest child so far)
        subprocess.run([sys.executable, "-m", "svbrdf_tool.cli", "reconstruct", str(scan), "-o", str(recon), "--model",
                        args.model, "--resolution", str(args.resolution), "--no-materials", "-q"], check=True,
                       stdout=subprocess.DEVNULL)
        t2 = time.perf_counter()
        stages = json.loads((recon / "report.json").read_text())["timings_s"]
        peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        err = compare(SVBRDF.load(recon), SVBRDF.load(scan / "gt"))
        val = validate(recon, scan, holdout=0, output=out / f"{mat}-validation.png", progress=False)
        orc = oracle_fit(SVBRDF.load(scan / "gt"), device, args.oracle_texels)
        row = {"material": mat, "network": err, "oracle_fit": orc, "relit_holdout": {"ssim": val["ssim"], "psnr_db": val["psnr_db"]},
               "seconds": {"simulate": round(t1 - t0, 1), "reconstruct": round(t2 - t1, 1),
                           **{k: round(stages.get(k, 0.0), 1) for k in ("ingest", "inference", "fitting", "total")}},
               "valid_texels": json.loads((recon / "report.json").read_text())["statistics"]["valid_texels"],
               "peak_rss_mb_largest_child": round(peak_mb)}
        rows.append(row)
        print(json.dumps(row), flush=True)
        (out / "quality.json").write_text(json.dumps(rows, indent=1))
    write_doc(rows, args, Path(args.doc))


def write_doc(rows, args, path: Path):
    f = lambda s, k, scale=1, d=2: "–" if s[k] is None else f"{s[k] * scale:.{d}f}"
    lines = [
        "# End-to-end reconstruction quality",
        "",
        "Measured by `nice python benchmarks/bench_quality.py` (raw numbers: `quality.json` in its output folder).",
        "",
        f"Setup: lightstage-12288, the shipped model `models/default` (12 patterns, 16 experts, trained on this 2-core "
        f"CPU, see its card), noisy 16-bit scans simulated with the camera at {args.camera_scale:g} x 1024 px, "
        f"textures of {args.resolution}² texels over the 200 mm sample, one held-out sparse pattern (about 2 % of the "
        f"LEDs lit) for the relighting check. Errors over all valid texels; normal and tangent in degrees "
        f"(tangent only where the ground truth has max/min alpha >= 1.5, compared as an axis); alpha and rho_s relative; "
        f"rho_d absolute. **network** = the full pipeline (scan -> ingest -> gated network -> GGX fit); "
        f"**oracle** = the same fitter on lumitexels rendered exactly from the ground truth with 2 % noise "
        f"({args.oracle_texels} random texels): the gap between the two rows is the network's error.",
        "",
        "| material | pipeline | normal median / p90 | tangent median / p90 | alpha rel. median / p90 | rho_d abs. median | rho_s rel. median | relit SSIM / PSNR (held-out) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for key, label in (("network", "network"), ("oracle_fit", "oracle")):
            e = r[key]
            relit = f"{r['relit_holdout']['ssim']:.3f} / {r['relit_holdout']['psnr_db']:.1f} dB" if key == "network" else ""
            lines.append(
                f"| {r['material']} | {label} | {f(e['normal_deg'], 'median')} / {f(e['normal_deg'], 'p90')} | "
                f"{f(e['tangent_deg_anisotropic'], 'median')} / {f(e['tangent_deg_anisotropic'], 'p90')} | "
                f"{f(e['alpha_rel'], 'median', 100, 1)} % / {f(e['alpha_rel'], 'p90', 100, 1)} % | "
                f"{f(e['rho_d_abs'], 'median', 1, 3)} | {f(e['rho_s_rel'], 'median', 100, 1)} % | {relit} |"
            )
    lines += ["", "Validation figures (photo | ours | error) of the held-out pattern: `<material>-validation.png` in the output folder.", "",
              "Time per material (`svbrdf-tool reconstruct` in a child process, default settings: chunk 8,192, 2 fitting "
              "workers, 2 inference threads; peak RSS = the largest process so far):", "",
              "| material | texels | simulate s | reconstruct wall s | ingest s | inference s | fitting s | peak RSS MB |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t = r["seconds"]
        lines.append(f"| {r['material']} | {r['valid_texels']:,} | {t['simulate']:.0f} | {t['reconstruct']:.0f} | "
                     f"{t['ingest']:.1f} | {t['inference']:.0f} | {t['fitting']:.0f} | {r['peak_rss_mb_largest_child']:,} |")
    lines.append("")
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    main()
