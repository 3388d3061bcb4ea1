"""Tiny synthetic scans on lightstage-mini (256 x 256 camera) for the capture tests.

A scan written by :func:`write_scan` has K patterns, each captured as a bracket
of 16-bit TIFF frames of a smooth known radiance (camera values per second),
so tests can mutate one thing (a path, a frame, a field) and check the error.
Nothing here uses the simulator.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from svbrdf_tool.device import load_device
from svbrdf_tool.io.images import write_exr, write_tiff16
from svbrdf_tool.patterns import patterns_sha256, save_patterns

MINI = "builtin:lightstage-mini"
CAMERA_PX = 256


def mini_device():
    return load_device(MINI)


def radiance_image(k: int, height: int = CAMERA_PX, width: int = CAMERA_PX) -> np.ndarray:
    """Smooth known radiance of pattern k, camera values per second (H, W, 3) float32, in [10, 40]."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    base = 10.0 + 10.0 * (u / max(width - 1, 1)) + 5.0 * (v / max(height - 1, 1))
    rgb = np.stack([base * (1 + 0.1 * k), base * 0.8, base * (1.2 - 0.05 * k)], axis=-1)
    return rgb.astype(np.float32)


def write_scan(
    root: Path,
    n_patterns: int = 2,
    exposures=(0.004, 0.016),
    fmt: str = "tif",
    radiance=radiance_image,
    extra: dict | None = None,
) -> dict:
    """Write a valid scan folder into ``root``; returns the manifest dict (also written as scan.json).

    Frame i of pattern k holds ``radiance(k) * exposures[i]`` (clipped to [0, 1] by the 16-bit writer).
    """
    root = Path(root)
    (root / "frames").mkdir(parents=True, exist_ok=True)
    dev = mini_device()
    rng = np.random.default_rng(0)
    pats = np.round(rng.uniform(0, 1, (n_patterns, dev.n_leds)) * 255) / 255
    sha = save_patterns(root / "patterns.npy", pats)
    captures = []
    for k in range(n_patterns):
        frames = []
        for i, e in enumerate(exposures):
            name = f"frames/p{k:02d}_e{i}.{fmt}"
            img = radiance(k) * e
            if fmt == "exr":
                write_exr(root / name, img)
            else:
                write_tiff16(root / name, img)
            frames.append({"file": name, "exposure_s": e})
        captures.append({"pattern": k, "frames": frames})
    doc = {
        "format": "svbrdf-tool/scan",
        "version": 1,
        "device": MINI,
        "patterns": {"file": "patterns.npy", "sha256": sha},
        "captures": captures,
    }
    if extra:
        doc.update(extra)
    write_manifest(root, doc)
    return doc


def tiff_header(width: int, height: int, channels: int = 3, bits: int = 16, sample_format: int = 1) -> bytes:
    """A little-endian TIFF that claims ``width x height x channels`` samples of ``bits`` bits (SampleFormat
    ``sample_format``: 1 unsigned, 2 signed, 3 float) but holds only 16 bytes of pixel data."""
    strip = width * height * channels * max(bits, 1) // 8 & 0xFFFFFFFF
    entries = [  # tag, type (3 SHORT, 4 LONG), count, value
        (256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, bits), (259, 3, 1, 1),
        (262, 3, 1, 2 if channels >= 3 else 1), (273, 4, 1, 8), (277, 3, 1, channels), (278, 4, 1, height),
        (279, 4, 1, strip), (339, 3, 1, sample_format),
    ]
    ifd = struct.pack("<H", len(entries))
    for tag, typ, count, value in entries:
        value = struct.pack("<HH", value, 0) if typ == 3 else struct.pack("<I", value)
        ifd += struct.pack("<HHI", tag, typ, count) + value
    ifd += struct.pack("<I", 0)
    data = b"\0" * 16
    return b"II*\0" + struct.pack("<I", 8 + len(data)) + data + ifd


def write_manifest(root: Path, doc: dict) -> None:
    (Path(root) / "scan.json").write_text(json.dumps(doc, indent=1))


def edit_manifest(root: Path, fn) -> dict:
    """Load scan.json, apply ``fn(doc)`` (in place), write it back."""
    doc = json.loads((Path(root) / "scan.json").read_text())
    fn(doc)
    write_manifest(root, doc)
    return doc


__all__ = ["MINI", "CAMERA_PX", "mini_device", "radiance_image", "write_scan", "write_manifest", "edit_manifest",
           "tiff_header", "patterns_sha256"]
