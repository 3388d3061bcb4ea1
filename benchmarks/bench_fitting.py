"""Fitting benchmark (docs/fitting.md, Speed): the batched fitter against the per-texel reference.

The same texels -- random parameters (docs/design.md section 3 ranges) on lightstage-12288, lumitexels
rendered by the shared physics with 2 % multiplicative noise -- are fitted by

- ``fit_lumitexels`` (the batched fitter) with the default configuration and the
  ``accurate`` preset (plus four iterations on every lit LED), on all texels,
  with ``--workers`` processes (cold: first call, with pool start and table
  build; warm: a second call) and with one process;
- the reference (scipy L-BFGS-B per texel on the whole lumitexel, Kang et al.;
  :mod:`svbrdf_tool.fitting.reference`) on the first ``--reference-texels``,
  spread over ``--workers`` processes; its throughput is per process, from the
  per-texel times.

Prints throughputs, the ratio, and the error statistics side by side (on the
reference's texels and on all), and writes them as JSON with ``--json``.
Run it niced, the CPU is shared::

    nice -n 5 python benchmarks/bench_fitting.py --json bench_fitting.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

import numpy as np

from svbrdf_tool.device import load_device
from svbrdf_tool.fitting import FitConfig, fit_lumitexels, shutdown_pool
from svbrdf_tool.fitting.diffuse import GroupLayout
from svbrdf_tool.fitting.reference import fit_reference_texel
from svbrdf_tool.fitting.synthetic import angle_deg, canonical_truth, render
from svbrdf_tool.physics.sampling import random_materials
from svbrdf_tool.physics import Rig

CONFIGS = {"default": FitConfig(), "accurate": FitConfig.accurate()}


def errors(normal, tangent, ax, ay, rho_s, rho_d, p, idx):
    """Error arrays of fitted parameters against the truth ``p`` on texels ``idx``."""
    sub = {k: v[idx] for k, v in p.items()}
    t_true, big, small = canonical_truth(sub)
    f_big, f_small = np.maximum(ax, ay), np.minimum(ax, ay)
    t_fit = np.where((ax >= ay)[:, None], tangent, np.cross(normal, tangent))
    aniso = big / small >= 1.5
    return {
        "normal_deg": angle_deg(normal, sub["normal"]),
        "alpha_rel": np.r_[np.abs(f_big / big - 1), np.abs(f_small / small - 1)],
        "tangent_deg": angle_deg(t_fit, t_true, axial=True)[aniso],
        "rho_s_rel": np.abs(rho_s / sub["rho_s"] - 1),
        "rho_d_rel": np.abs(rho_d / sub["rho_d"] - 1),
    }


def stats(err):
    return {k: {"median": float(np.median(v)), "p90": float(np.percentile(v, 90))} for k, v in err.items()}


_REF = {}


def _ref_init(device_name):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    dev = load_device(device_name)
    _REF["rig"] = Rig.from_device(dev, dtype=np.float64)
    _REF["layout"] = GroupLayout.build(_REF["rig"])


def _ref_one(args):
    i, pos, dg, sp = args
    t0, c0 = time.perf_counter(), time.process_time()
    r = fit_reference_texel(_REF["rig"], _REF["layout"], pos, dg, sp, seed=i)
    return i, r, time.perf_counter() - t0, time.process_time() - c0


def run_reference(device_name, p, dg, sp, n, workers):
    tasks = [(i, p["pos"][i], dg[i], sp[i]) for i in range(n)]
    res = [None] * n
    wall = np.zeros(n)
    cpu = np.zeros(n)
    with mp.get_context("spawn").Pool(workers, initializer=_ref_init, initargs=(device_name,)) as pool:
        for k, (i, r, w, c) in enumerate(pool.imap_unordered(_ref_one, tasks)):
            res[i], wall[i], cpu[i] = r, w, c
            if (k + 1) % 10 == 0 or k + 1 == n:
                print(f"  reference {k + 1}/{n} texels, {wall[: k + 1].mean():.2f} s each", file=sys.stderr, flush=True)
    return res, wall, cpu


def fmt_row(name, thr, st):
    s = st
    return (
        f"{name:34s} {thr:11.2f}  "
        f"{s['normal_deg']['median']:7.4f} {s['normal_deg']['p90']:7.4f}  "
        f"{100 * s['alpha_rel']['median']:6.3f} {100 * s['alpha_rel']['p90']:6.2f}  "
        f"{s['tangent_deg']['median']:6.3f} {s['tangent_deg']['p90']:6.3f}  "
        f"{100 * s['rho_s_rel']['median']:6.3f} {100 * s['rho_d_rel']['median']:6.3f}"
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="builtin:lightstage-12288")
    ap.add_argument("--texels", type=int, default=2000)
    ap.add_argument("--reference-texels", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--noise", type=float, default=0.02)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--configs", default="default,accurate")
    ap.add_argument("--json", default=None, help="write the figures to this file")
    a = ap.parse_args(argv)

    dev = load_device(a.device)
    rig64, rig32 = Rig.from_device(dev, dtype=np.float64), Rig.from_device(dev)
    p = random_materials(a.texels, seed=a.seed)
    t0 = time.perf_counter()
    dg, sp = render(rig64, p, noise=a.noise, seed=a.seed + 1)
    print(f"rendered {a.texels} texels in {time.perf_counter() - t0:.1f} s; load average {os.getloadavg()}, "
          f"{os.cpu_count()} CPUs", file=sys.stderr)
    R = min(a.reference_texels, a.texels)
    ref_idx, all_idx = np.arange(R), np.arange(a.texels)
    report = {"texels": a.texels, "reference_texels": R, "workers": a.workers, "noise": a.noise,
              "device": a.device, "cpus": os.cpu_count(), "load_average": {}, "fitter": {}}

    for name in a.configs.split(","):
        cfg = CONFIGS[name]
        shutdown_pool()
        report["load_average"][f"{name}_start"] = os.getloadavg()
        runs = {}
        for label, workers in (("cold", a.workers), ("warm", a.workers), ("1 process", 1)):
            t0, c0 = time.perf_counter(), time.process_time()
            res = fit_lumitexels(rig32, p["pos"], dg, sp, workers=workers, config=cfg)
            runs[label] = (time.perf_counter() - t0, res)
        cpu_one = time.process_time() - c0  # the 1-process run: all of its work is in this process
        res = runs["warm"][1]
        e_all = errors(res.normal, res.tangent, res.ax, res.ay, res.rho_s_gray, res.rho_d_gray, p, all_idx)
        e_ref = {k: v for k, v in errors(res.normal[:R], res.tangent[:R], res.ax[:R], res.ay[:R],
                                          res.rho_s_gray[:R], res.rho_d_gray[:R], p, ref_idx).items()}
        report["fitter"][name] = {
            "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
            "seconds": {k: v[0] for k, v in runs.items()},
            "texels_per_s": {k: a.texels / v[0] for k, v in runs.items()},
            "cpu_seconds_per_texel": cpu_one / a.texels,
            "errors_all": stats(e_all),
            "errors_reference_texels": stats(e_ref),
        }
        print(f"{name}: " + ", ".join(f"{k} {a.texels / v[0]:.0f} texels/s" for k, v in runs.items()), file=sys.stderr)
    shutdown_pool()

    report["load_average"]["reference_start"] = os.getloadavg()
    res, wall, cpu = run_reference(a.device, p, dg, sp, R, a.workers)
    report["load_average"]["reference_end"] = os.getloadavg()
    e = errors(np.array([r.normal for r in res]), np.array([r.tangent for r in res]), np.array([r.ax for r in res]),
               np.array([r.ay for r in res]), np.array([r.rho_s for r in res]), np.array([r.rho_d for r in res]),
               p, ref_idx)
    ref_thr = 1.0 / wall.mean()  # per process
    report["reference"] = {
        "seconds_per_texel": float(wall.mean()), "cpu_seconds_per_texel": float(cpu.mean()),
        "texels_per_s_per_process": ref_thr, "texels_per_s_pool": ref_thr * a.workers,
        "runs_mean": float(np.mean([r.runs for r in res])), "evaluations_mean": float(np.mean([r.evaluations for r in res])),
        "errors": stats(e),
    }

    head = (f"{'method':34s} {'texels/s':>11s}  {'normal deg':>15s}  {'alpha %':>13s}  {'tangent deg':>13s}  "
            f"{'rho_s %':>6s} {'rho_d %':>7s}\n{'':34s} {'':11s}  {'median':>7s} {'p90':>7s}  {'median':>6s} {'p90':>6s}  "
            f"{'median':>6s} {'p90':>6s}  {'median':>6s} {'median':>7s}")
    print(f"\n{R} reference texels (of {a.texels}), 2 % noise; throughput: the fitter with {a.workers} workers (warm), "
          f"the reference per process x {a.workers}")
    print(head)
    print(fmt_row(f"reference L-BFGS-B ({a.workers} proc)", ref_thr * a.workers, report["reference"]["errors"]))
    for name, r in report["fitter"].items():
        print(fmt_row(f"fit_lumitexels {name}", r["texels_per_s"]["warm"], r["errors_reference_texels"]))
    print(f"\nall {a.texels} texels")
    print(head)
    for name, r in report["fitter"].items():
        print(fmt_row(f"fit_lumitexels {name}", r["texels_per_s"]["warm"], r["errors_all"]))
    print()
    for name, r in report["fitter"].items():
        t = r["texels_per_s"]
        ratio_pool = t["warm"] / (ref_thr * a.workers)
        ratio_one = t["1 process"] / ref_thr
        ratio_cpu = cpu.mean() / r["cpu_seconds_per_texel"]
        r["ratio_to_reference"] = {"pool_wall": ratio_pool, "one_process_wall": ratio_one, "cpu_time": ratio_cpu}
        print(f"{name}: {t['cold']:.0f} texels/s cold, {t['warm']:.0f} warm ({a.workers} workers), "
              f"{t['1 process']:.0f} with 1 process ({1e3 * r['cpu_seconds_per_texel']:.2f} ms CPU per texel); "
              f"{ratio_pool:.0f}x the reference's wall throughput ({a.workers} processes each), "
              f"{ratio_one:.0f}x per process, {ratio_cpu:.0f}x in CPU time per texel")
    print(f"reference: {wall.mean():.2f} s per texel (wall, {cpu.mean():.2f} s CPU), {report['reference']['runs_mean']:.2f} "
          f"runs and {report['reference']['evaluations_mean']:.0f} evaluations per texel")
    print(f"load average (1, 5, 15 min): {report['load_average']}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
