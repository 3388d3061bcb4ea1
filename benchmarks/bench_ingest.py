"""Ingest time and peak memory: 1024 x 1024 camera, 12 patterns, 3-frame brackets of 16-bit TIFFs.

Usage::

    nice -n 10 python benchmarks/bench_ingest.py                 # synthesise a scan, then ingest it
    nice -n 10 python benchmarks/bench_ingest.py --scan DIR      # ingest an existing scan (e.g. the simulator's)

The synthetic scan (lightstage-12288, 1024^2 camera) holds smooth gradients
(one per pattern, so every bracket differs), written as zip-compressed 16-bit
TIFFs with exposures 1, 1/4 and 1/16 of the longest, the longest frame clipping
its brightest ~10 % of pixels (so the merge does real work).

Memory: synthesis and ingest each run in a fresh child process of a parent that
imports only the standard library.  Linux carries ``ru_maxrss`` over an exec
(the pre-exec image counts), so a child forked from a large parent would report
the parent's size; from this small parent ``resource.getrusage(RUSAGE_SELF).ru_maxrss``
in the ingest child is the ingest's own peak (``peak_rss_mb``, interpreter and
imports included).  ``VmHWM`` from /proc is printed beside it as a check.  The
figures are printed as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def synthesise(root: Path, n_patterns: int = 12, n_frames: int = 3, device: str = "builtin:lightstage-12288") -> float:
    """Write a synthetic scan into ``root``; returns seconds spent."""
    import numpy as np

    from svbrdf_tool.device import load_device
    from svbrdf_tool.io.images import write_tiff16
    from svbrdf_tool.patterns import save_patterns

    t0 = time.perf_counter()
    dev = load_device(device)
    h, w = dev.camera.height, dev.camera.width
    rng = np.random.default_rng(0)
    (root / "frames").mkdir(parents=True, exist_ok=True)
    sha = save_patterns(root / "patterns.npy", rng.uniform(0, 1, (n_patterns, dev.n_leds)))
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    u /= w - 1
    v /= h - 1
    captures = []
    for k in range(n_patterns):
        a, b = rng.uniform(0.2, 1.0, 2)
        base = 0.1 + a * u + b * v * (1 - u) + 0.2 * np.sin(6 * u + k) * v  # camera values per second, up to ~2
        rate = np.stack([base, 0.8 * base, 0.6 * base], -1)
        e_long = 1.0 / np.percentile(rate, 90)  # the longest frame clips its top ~10 %
        frames = []
        for i in range(n_frames):
            e = float(e_long / 4**i)
            name = f"frames/p{k:02d}_e{i}.tif"
            write_tiff16(root / name, rate * e)
            frames.append({"file": name, "exposure_s": e})
        captures.append({"pattern": k, "frames": frames})
    doc = {"format": "svbrdf-tool/scan", "version": 1, "device": device,
           "device_fingerprint": dev.fingerprint, "patterns": {"file": "patterns.npy", "sha256": sha},
           "captures": captures, "meta": {"source": "benchmarks/bench_ingest.py"}}
    (root / "scan.json").write_text(json.dumps(doc, indent=1))
    return time.perf_counter() - t0


def _vm_hwm_mb():
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    return None


def ingest_child(scan: str, resolution: int) -> None:
    """Run in a fresh process: ingest and print timings and peak RSS as JSON."""
    import resource

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    from svbrdf_tool.capture import ingest

    t0 = time.perf_counter()
    m = ingest(scan, resolution=resolution, progress=False)
    wall = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_SELF)
    out = {
        "scan": scan,
        "resolution": resolution,
        "camera": [m.device.camera.width, m.device.camera.height],
        "patterns": m.n_patterns,
        "frames": sum(1 for _ in Path(scan, "frames").glob("*")) if Path(scan, "frames").is_dir() else None,
        "ingest_s": round(wall, 3),
        "stages_s": {k: round(v, 3) for k, v in m.timings.items()},
        "cpu_s": round(ru.ru_utime + ru.ru_stime, 3),
        "peak_rss_mb": round(ru.ru_maxrss / 1024, 1),
        "rss_before_import_mb": round(rss0 / 1024, 1),
        "vm_hwm_mb": _vm_hwm_mb(),
        "output_mb": round(m.rgb.nbytes / 2**20, 1),
        "texels_valid": int(m.mask.sum()),
        "warnings": len(m.warnings),
    }
    print(json.dumps(out))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scan", help="ingest this scan folder instead of synthesising one")
    ap.add_argument("--resolution", type=int, default=1024)
    ap.add_argument("--patterns", type=int, default=12)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--keep", help="write the synthetic scan here and keep it")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--synth-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        ingest_child(args.scan, args.resolution)
        return 0
    if args.synth_child:
        synth_s = synthesise(Path(args.scan), args.patterns, args.frames)
        size = sum(p.stat().st_size for p in Path(args.scan).rglob("*") if p.is_file())
        print(json.dumps({"synthesised": args.scan, "synth_s": round(synth_s, 2), "scan_mb": round(size / 2**20, 1)}))
        return 0
    tmp = None
    if args.scan:
        scan = args.scan
    else:
        if args.keep:
            scan = args.keep
        else:
            tmp = tempfile.TemporaryDirectory(prefix="bench_ingest_")
            scan = tmp.name
        res = subprocess.run([sys.executable, os.path.abspath(__file__), "--synth-child", "--scan", scan,
                              "--patterns", str(args.patterns), "--frames", str(args.frames)])
        if res.returncode:
            return res.returncode
    try:
        res = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", "--scan", scan,
                              "--resolution", str(args.resolution)], capture_output=True, text=True)
        sys.stdout.write(res.stdout)
        if res.returncode:
            sys.stderr.write(res.stderr)
        return res.returncode
    finally:
        if tmp is not None:
            tmp.cleanup()


if __name__ == "__main__":
    sys.exit(main())
