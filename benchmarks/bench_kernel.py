"""Benchmark: unit-albedo lumitexels on all LEDs times pattern weights, old paths against pattern_basis.

On the same random points (docs/design.md section 3 parameters, normals within 40 deg)
on lightstage-12288, with 12 patterns x RGB LED intensities as weights (L, 36),
one thread, it times

- ``lumitexel_basis(rig, ...) @ W`` (the shared physics, blocks of 10 points; the
  simulator's old path),
- ``full_basis(rig, ...) @ W`` (the fit's float32 all-LED basis, blocks of 8
  points; the old RGB-albedo path),
- ``pattern_basis(rig, ..., W)`` (:mod:`svbrdf_tool.physics.patterned`), with the
  device's LED colours (gray on the built-in devices: 12 distinct columns) and
  with coloured LEDs (36 distinct columns),

prints Mpairs/s (points x LEDs per second, best of ``--repeat``) and the ratios,
the largest difference of the new results from the old ones, and the time of
``rgb_albedo`` on ``--albedo-texels`` texels (gray and coloured LEDs).  Run it niced::

    nice -n 5 python benchmarks/bench_kernel.py
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"  # one thread: set before numpy loads its BLAS

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from svbrdf_tool.device import load_device  # noqa: E402
from svbrdf_tool.fitting.albedo import rgb_albedo  # noqa: E402
from svbrdf_tool.physics import Rig, frame_matrix, lumitexel_basis  # noqa: E402
from svbrdf_tool.physics.kernels import full_basis  # noqa: E402
from svbrdf_tool.physics.patterned import pattern_basis  # noqa: E402
from svbrdf_tool.physics.sampling import random_materials  # noqa: E402


def best_of(fn, repeat):
    out, best = None, np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def blocked(basis, n, step, W):
    """``basis(slice)`` (two (b, L) arrays) times ``W`` over blocks of ``step`` points: (A, B) (n, J) float64."""
    A = np.empty((n, W.shape[1]))
    B = np.empty((n, W.shape[1]))
    for s in range(0, n, step):
        d, sp = basis(slice(s, s + step))
        A[s : s + step], B[s : s + step] = d @ W, sp @ W
    return A, B


def rel_diff(got, ref):
    scale = np.abs(ref).max(axis=1, keepdims=True)
    return float((np.abs(got - ref) / np.where(scale > 0, scale, 1.0)).max())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="builtin:lightstage-12288")
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--patterns", type=int, default=12)
    ap.add_argument("--albedo-texels", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the figures to this file")
    a = ap.parse_args(argv)

    dev = load_device(a.device)
    rig = Rig.from_device(dev)  # float32, as the pipeline builds it
    L, n = dev.n_leds, a.points
    p = random_materials(n, seed=0)
    rng = np.random.default_rng(1)
    P = rng.integers(0, 256, (a.patterns, L)) / 255.0
    rgb = np.asarray(dev.led_intensity, np.float64)
    W = np.ascontiguousarray((P.T[:, :, None] * (rgb / rgb.mean(1, keepdims=True))[:, None, :]).reshape(L, -1))
    W32 = W.astype(np.float32)
    W_col = W * np.tile([1.2, 1.0, 0.8], a.patterns)[None, :]
    frame = frame_matrix(p["normal"], p["tangent"])
    ax32, ay32 = p["ax"].astype(np.float32), p["ay"].astype(np.float32)
    pos32, nrm32, tan32 = (p[k].astype(np.float32) for k in ("pos", "normal", "tangent"))
    pairs = n * L
    report = {"device": dev.name, "n_leds": L, "points": n, "weights": list(W.shape), "threads": 1, "mpairs_per_s": {}}

    runs = {
        "lumitexel_basis @ W": lambda: blocked(
            lambda s: lumitexel_basis(rig, pos32[s], nrm32[s], tan32[s], ax32[s], ay32[s]), n, 10, W32),
        "full_basis @ W": lambda: blocked(
            lambda s: full_basis(rig, p["pos"][s], frame[s], p["ax"][s], p["ay"][s]), n, 8, W32),
        "pattern_basis": lambda: pattern_basis(rig, p["pos"], frame, p["ax"], p["ay"], W),
        # the device's LEDs may be gray (then W's three channels per pattern are equal and computed once):
        # the same with coloured LEDs, 3 x patterns distinct columns
        "pattern_basis, coloured": lambda: pattern_basis(rig, p["pos"], frame, p["ax"], p["ay"], W_col),
    }
    results = {}
    for name, fn in runs.items():
        results[name], t = best_of(fn, a.repeat)
        report["mpairs_per_s"][name] = pairs / t / 1e6
        print(f"{name:22s} {pairs / t / 1e6:7.1f} Mpairs/s  ({t:.2f} s for {n} points x {L} LEDs x {W.shape[1]} weights)")
    report["ratio"] = {}
    for k in ("pattern_basis", "pattern_basis, coloured"):
        for old in ("lumitexel_basis @ W", "full_basis @ W"):
            r = report["mpairs_per_s"][k] / report["mpairs_per_s"][old]
            report["ratio"][f"{k} / {old}"] = r
            print(f"{k} / {old}: {r:.2f}x")
    A, B = results["pattern_basis"]
    report["max_rel_diff"] = {}
    for k in ("lumitexel_basis @ W", "full_basis @ W"):
        dA, dB = rel_diff(A, results[k][0]), rel_diff(B, results[k][1])
        report["max_rel_diff"][k] = {"diffuse": dA, "specular": dB}
        print(f"largest difference from {k} (relative to the row's max): diffuse {dA:.1e}, specular {dB:.1e}")

    m = a.albedo_texels
    q = random_materials(m, seed=2)
    meas = rng.uniform(0.0, 1.0, (m, a.patterns, 3))
    report["rgb_albedo"] = {"texels": m, "patterns": a.patterns}
    for label, led in (("gray LEDs", None), ("coloured LEDs", np.tile([1.2, 1.0, 0.8], (L, 1)))):
        _, t = best_of(lambda: rgb_albedo(rig, q["pos"], q["normal"], q["tangent"], q["ax"], q["ay"], meas, P,
                                          led_intensity_rgb=led), a.repeat)
        report["rgb_albedo"][label] = {"seconds": t, "texels_per_s": m / t}
        print(f"rgb_albedo, {m} texels, {a.patterns} patterns, {label}: {t:.2f} s ({m / t:.0f} texels/s)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
