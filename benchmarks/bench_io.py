"""Ingest alone and writing alone at large texture resolutions: time and peak memory of each.

Usage::

    nice python benchmarks/bench_io.py [--scan examples/brushed/scan] [--resolution 8192] [--steps ingest-file,ingest,write]

``ingest``: :func:`svbrdf_tool.capture.ingest` of the scan at ``--resolution`` (the
measurements every reconstruction starts from, 12 bytes per pattern and texel) into memory,
as the library's ``reconstruct`` does; ``ingest-file``: the same into a file
(``ingest(out=...)``), as a reconstruction into a folder does.
``write``: the output a reconstruction writes once its maps exist, for maps of
``--resolution`` made by repeating the scan's ground-truth maps (``gt/``) over the
grid: ``SVBRDF.save`` (the EXR maps, mask and previews), then the glTF and USD
materials with their textures reduced to the default texture size
(:func:`svbrdf_tool.reconstruct.write_materials`).  What the network and the fit cost
in between is measured by ``benchmarks/bench_e2e.py``.

Each step runs in a fresh child process of this small parent, so that
``ru_maxrss`` of the child is that step's own peak (the maps it is given included).
Prints one JSON line per step.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, resource, sys, time
from pathlib import Path
import numpy as np
step, scan, R, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), Path(sys.argv[4])
t = {}
if step.startswith("ingest"):
    from svbrdf_tool.capture import ingest, load_scan
    t0 = time.perf_counter()
    out.mkdir(parents=True)
    meas = ingest(load_scan(scan), resolution=R, progress=False, out=out / "m.f32" if step == "ingest-file" else None)
    t["ingest"] = time.perf_counter() - t0
    extra = {"valid_texels": int(np.count_nonzero(meas.mask)), "measurements_mb": round(meas.rgb.nbytes / 2**20),
             "timings": {k: round(v, 1) for k, v in meas.timings.items()}}
else:
    from dataclasses import replace
    from svbrdf_tool.reconstruct import write_materials
    from svbrdf_tool.svbrdf import SVBRDF
    gt = SVBRDF.load(Path(scan) / "gt")
    reps = -(-R // gt.resolution)
    tile = lambda a: np.ascontiguousarray(np.tile(a, (reps, reps) + (1,) * (a.ndim - 2))[:R, :R])
    t0 = time.perf_counter()
    big = replace(gt, diffuse_albedo=tile(gt.diffuse_albedo), specular_albedo=tile(gt.specular_albedo),
                  normal=tile(gt.normal), tangent=tile(gt.tangent), roughness=tile(gt.roughness), mask=tile(gt.mask),
                  meta={}, sources=())
    t["make_maps"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    big.save(out)
    t["write_maps"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    files = write_materials(big, out)
    t["write_materials"] = time.perf_counter() - t0
    extra = {"materials": files, "output_mb": round(sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2**20)}
print(json.dumps({"step": step, "resolution": R, "seconds": {k: round(v, 1) for k, v in t.items()},
                  "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024), **extra}))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scan", default=str(ROOT / "examples" / "brushed" / "scan"))
    ap.add_argument("--resolution", type=int, default=8192)
    ap.add_argument("--steps", default="ingest-file,ingest,write", help="comma-separated: ingest-file, ingest, write")
    args = ap.parse_args(argv)
    for step in args.steps.split(","):
        if step not in ("ingest-file", "ingest", "write"):
            ap.error(f"unknown step {step!r}: ingest-file, ingest or write")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            done = subprocess.run([sys.executable, "-c", _CHILD, step, args.scan, str(args.resolution), str(Path(tmp) / "out")],
                                  capture_output=True, text=True)
            if done.returncode:
                print(done.stderr, file=sys.stderr)
                return done.returncode
            row = json.loads(done.stdout.strip().splitlines()[-1])
            row["wall_s"] = round(time.perf_counter() - t0, 1)
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
