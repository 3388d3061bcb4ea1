"""Benchmark: simulate a 1024 x 1024 camera image with 12 patterns on lightstage-12288.

Usage (2-core machine, shared): ``nice -n 10 python benchmarks/bench_simulate.py``

By default the scan is rendered at ``--camera-scale 0.25`` (256 x 256 pixels, 1/16
of the pixels) and the per-pixel stages (rendering, frame synthesis and writing)
are extrapolated to 1024 x 1024 by the ratio of camera pixels that see the sample
(the cost per pixel does not depend on the camera resolution: every pixel
evaluates all LEDs).  ``--camera-scale 1`` measures the full image directly.
The material is generated once at ``--resolution`` (timed) and passed to
``simulate`` as an SVBRDF.  Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from svbrdf_tool.device import load_device
from svbrdf_tool.simulate import camera_hits, procedural_material, scaled_device, simulate


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="builtin:lightstage-12288")
    ap.add_argument("--material", default="brushed")
    ap.add_argument("--patterns", type=int, default=12)
    ap.add_argument("--resolution", type=int, default=1024)
    ap.add_argument("--camera-scale", type=float, default=0.25)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=256)
    args = ap.parse_args(argv)

    dev = load_device(args.device)
    t0 = time.perf_counter()
    sv = procedural_material(args.material, args.resolution, seed=0, sample_size_mm=dev.sample_size_mm)
    t_material = time.perf_counter() - t0

    hits_full = camera_hits(dev).pixel_index.size
    hits_run = camera_hits(scaled_device(dev, args.camera_scale)).pixel_index.size
    factor = hits_full / hits_run
    with tempfile.TemporaryDirectory() as tmp:
        res = simulate(Path(tmp) / "scan", maps=sv, device=dev, n_patterns=args.patterns,
                       camera_scale=args.camera_scale, workers=args.workers, chunk=args.chunk, progress=True)
    t = res.timings_s
    per_pixel = t["render"] + t["frames"]
    full = t_material + per_pixel * factor + t["ground_truth"]
    self_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    out = {
        "device": dev.name,
        "n_leds": dev.n_leds,
        "patterns": args.patterns,
        "material": args.material,
        "texture_resolution": args.resolution,
        "workers": args.workers,
        "camera_measured": list(res.camera_size),
        "camera_target": [dev.camera.width, dev.camera.height],
        "sample_pixels_measured": hits_run,
        "sample_pixels_target": hits_full,
        "extrapolation_factor": round(factor, 3),
        "frames_measured": res.n_frames,
        "seconds_measured": {k: round(v, 2) for k, v in t.items()},
        "material_seconds": round(t_material, 2),
        "render_pixels_per_s": round(hits_run / t["render"], 1),
        "render_pixel_leds_per_s": round(hits_run * dev.n_leds / t["render"], 0),
        "simulate_seconds_1024": round(full, 1),
        "simulate_minutes_1024": round(full / 60, 2),
        "extrapolated": factor != 1.0,
        "peak_rss_mb": {"main": round(self_mb, 1), "largest_worker": round(child_mb, 1)},
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
