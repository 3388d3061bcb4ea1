"""End-to-end reconstruction time and peak memory at a given texture resolution.

Runs ``svbrdf-tool reconstruct`` in a child process (so ``ru_maxrss`` is the
reconstruction's own peak) on a scan and prints the stage timings of its
report.json, the wall time and the peak RSS.

    nice python benchmarks/bench_e2e.py [--scan examples/brushed/scan] [--resolution 1024] [--refine both]
    nice python benchmarks/bench_e2e.py --resolution 1024 --src /tmp/before --src .   # two checkouts side by side

``--src DIR`` (repeatable) runs the reconstruction with the ``svbrdf_tool`` package of the
source tree DIR (a ``git worktree`` of an older commit, say), each one after the other in
the order given, so that two versions are timed on the same machine in one run.

The bundled example has a 256 x 256 camera; at --resolution 1024 ingestion
samples it bilinearly, so ingest is cheaper than with a 1024 x 1024 camera
(benchmarks/bench_ingest.py measures that: ~5-16 s) while inference and fitting,
which dominate, cost the same per texel.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scan", default=str(ROOT / "examples" / "brushed" / "scan"))
    ap.add_argument("--model", default=str(ROOT / "models" / "default"))
    ap.add_argument("--resolution", type=int, default=1024)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=8192)
    ap.add_argument("--all-leds", action="store_true", help="pass --all-leds to reconstruct")
    ap.add_argument("--refine", choices=["off", "on", "both"], default="off",
                    help="reconstruct without / with --refine, or both one after the other in this run (their ratio)")
    ap.add_argument("--src", action="append", default=None,
                    help="source tree whose svbrdf_tool runs the reconstruction (repeatable; default: this one)")
    args = ap.parse_args(argv)
    if args.src and args.refine == "both":
        ap.error("--src and --refine both: give one of them")
    walls = {}
    if args.src:
        for src in args.src:
            print(f"source tree {Path(src).resolve()}")
            walls[src] = run_once(args, args.refine == "on", src=src)
        return
    for refine in {"off": [False], "on": [True], "both": [False, True]}[args.refine]:
        walls[refine] = run_once(args, refine)
    if len(walls) == 2:
        print(f"refine on / off: wall {walls[True][0] / walls[False][0]:.2f}x, "
              f"peak RSS {walls[True][1]:.0f} / {walls[False][1]:.0f} MB")


# a child that runs the reconstruction and prints its own children's peak RSS: one figure per run
_PEAK = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True); "
         "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)")


def run_once(args, refine: bool, src: str | None = None):
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "recon"
        cmd = [sys.executable, "-m", "svbrdf_tool.cli", "reconstruct", args.scan, "-o", str(out), "--model", args.model,
               "--resolution", str(args.resolution), "--workers", str(args.workers), "--chunk", str(args.chunk), "-q",
               "--refine" if refine else "--no-refine"]
        if args.all_leds:
            cmd.append("--all-leds")
        env = None
        if src is not None:  # the child imports that tree's svbrdf_tool first
            import os

            root = str(Path(src).resolve())
            env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", _PEAK, *cmd], check=True, capture_output=True, text=True, env=env,
                              cwd=None if src is None else str(Path(src).resolve()))
        wall = time.perf_counter() - t0
        peak_mb = float(done.stdout.strip().splitlines()[-1])
        report = json.loads((out / "report.json").read_text())
    print(f"resolution {args.resolution}^2 ({report['statistics']['valid_texels']} texels), workers {args.workers}, "
          f"chunk {args.chunk}, refine {'on' if refine else 'off'}, "
          f"{'all LEDs' if args.all_leds else 'sparse LEDs ' + str(report['statistics']['sparse_inference'])}")
    for k, v in report["timings_s"].items():
        print(f"  {k:<16} {v:9.1f} s")
    n = report["statistics"]["valid_texels"]
    t = report["timings_s"]
    print(f"  inference        {n / t['inference']:9.0f} texels/s")
    print(f"  fitting          {n / t['fitting']:9.0f} texels/s")
    res = report["statistics"].get("measurement_residual") or {}
    if res.get("after"):
        print(f"  residual         median {100 * res['after']['median']:.2f} %, p90 {100 * res['after']['p90']:.2f} %")
    print(f"wall {wall:.1f} s ({wall / 60:.1f} min), peak RSS of the largest process {peak_mb:.0f} MB", flush=True)
    return wall, peak_mb

if __name__ == "__main__":
    main()
