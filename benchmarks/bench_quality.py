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
    ap.add_argument("--refine", choices=["off", "on", "both"], default="both",
                    help="reconstruct without / with the measurement-space refinement, or both (same scan, same model)")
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
        row = {"material": mat, "seconds": {"simulate": round(t1 - t0, 1)}}
        for refine in {"off": [False], "on": [True], "both": [False, True]}[args.refine]:
            key = "refined" if refine else "network"
            recon = out / (f"{mat}-recon" + ("-refined" if refine else ""))
            if recon.exists():
                shutil.rmtree(recon)
            t1 = time.perf_counter()
            # in a child process, so that its peak memory is measured (ru_maxrss of the largest child so far)
            subprocess.run([sys.executable, "-m", "svbrdf_tool.cli", "reconstruct", str(scan), "-o", str(recon),
                            "--model", args.model, "--resolution", str(args.resolution), "--no-materials", "-q",
                            "--refine" if refine else "--no-refine"], check=True, stdout=subprocess.DEVNULL)
            t2 = time.perf_counter()
            report = json.loads((recon / "report.json").read_text())
            stages = report["timings_s"]
            err = compare(SVBRDF.load(recon), SVBRDF.load(scan / "gt"))
            val = validate(recon, scan, holdout=0, output=out / f"{mat}-{key}-validation.png", progress=False)
            row[key] = err
            row[f"relit_holdout_{key}"] = {"ssim": val["ssim"], "psnr_db": val["psnr_db"]}
            row[f"residual_{key}"] = report["statistics"].get("measurement_residual")
            row["seconds"][key] = {"reconstruct": round(t2 - t1, 1),
                                   **{k: round(stages.get(k, 0.0), 1) for k in ("ingest", "inference", "fitting", "total")}}
            row["valid_texels"] = report["statistics"]["valid_texels"]
        row["oracle_fit"] = oracle_fit(SVBRDF.load(scan / "gt"), device, args.oracle_texels)
        row["peak_rss_mb_largest_child"] = round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)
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
        for key, label in (("network", "network"), ("refined", "network + refine"), ("oracle_fit", "oracle")):
            if key not in r:
                continue
            e = r[key]
            hold = r.get(f"relit_holdout_{key}")
            relit = f"{hold['ssim']:.3f} / {hold['psnr_db']:.1f} dB" if hold else ""
            lines.append(
                f"| {r['material']} | {label} | {f(e['normal_deg'], 'median')} / {f(e['normal_deg'], 'p90')} | "
                f"{f(e['tangent_deg_anisotropic'], 'median')} / {f(e['tangent_deg_anisotropic'], 'p90')} | "
                f"{f(e['alpha_rel'], 'median', 100, 1)} % / {f(e['alpha_rel'], 'p90', 100, 1)} % | "
                f"{f(e['rho_d_abs'], 'median', 1, 3)} | {f(e['rho_s_rel'], 'median', 100, 1)} % | {relit} |"
            )
    lines += ["", "Measurement residual (`report.json` statistics.measurement_residual: |m - m(maps)| / |m| per texel, "
              "median / p90) and how it tracks the true normal error (`svbrdf-tool compare`: texels in quintiles of the "
              "residual after refinement, median normal error per quintile; Spearman rank correlation):", "",
              "| material | pipeline | residual median / p90 | normal median per residual quintile (deg) | Spearman |",
              "|---|---|---|---|---|"]
    for r in rows:
        for key, label in (("network", "network"), ("refined", "network + refine")):
            if key not in r or not r.get(f"residual_{key}"):
                continue
            res = r[f"residual_{key}"]["after"]
            rb = r[key].get("residual_vs_error") or {}
            q = " / ".join("–" if b["normal_deg_median"] is None else f"{b['normal_deg_median']:.1f}" for b in rb.get("bins", []))
            lines.append(f"| {r['material']} | {label} | {100 * res['median']:.1f} % / {100 * res['p90']:.1f} % | {q} | "
                         f"{rb.get('spearman_residual_normal')} |")
    lines += ["", "Validation figures (photo | ours | error) of the held-out pattern: `<material>-<pipeline>-validation.png` in the output folder.", "",
              "Time per material (`svbrdf-tool reconstruct` in a child process, default settings: chunk 8,192, 2 fitting "
              "workers, 2 inference threads; peak RSS = the largest process so far):", "",
              "| material | texels | simulate s | reconstruct wall s | ingest s | inference s | fitting s | peak RSS MB |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for key in ("network", "refined"):
            if key not in r["seconds"]:
                continue
            t = r["seconds"][key]
            lines.append(f"| {r['material']}{' (refine)' if key == 'refined' else ''} | {r['valid_texels']:,} | "
                         f"{r['seconds']['simulate']:.0f} | {t['reconstruct']:.0f} | {t['ingest']:.1f} | "
                         f"{t['inference']:.0f} | {t['fitting']:.0f} | {r['peak_rss_mb_largest_child']:,} |")
    lines.append("")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    main()
