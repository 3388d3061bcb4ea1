"""Scan folder to per-texel measurements: load, HDR merge, radiometry, rectification.

:func:`ingest` streams pattern by pattern: for each capture it reads that one
bracket's frames, merges them to HDR (:mod:`.hdr_merge`), converts to device
units (:mod:`.radiometry`) and samples the texel grid (:mod:`.rectify`); only
one bracket's frames, one HDR image and the output array are in memory at once.

Memory: the output ``rgb`` is R*R x K x 3 float32 (1024^2 texels x 12
patterns: 151 MB); the sampler adds ~90 MB at 1024^2; a 1024^2 bracket of
three frames ~40 MB plus merge temporaries of the same order.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..device import Device
from ..errors import InputError, MismatchError
from ..patterns import load_patterns, patterns_sha256
from ..progress import Progress
from .hdr_merge import merge_capture, read_frame
from .radiometry import to_device_units
from .rectify import sample_footprint, texel_sampler
from .scan import Scan, load_scan


def physical_memory_bytes() -> int | None:
    """Physical memory of this machine in bytes (None where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


@dataclass(eq=False)
class Measurements:
    """Per-texel measurements of a scan in device units.

    Attributes
    ----------
    rgb : (T, K, 3) float32
        T = R*R texels in row-major order (as ``positions_mm``), K patterns in
        patterns-file row order: ``rgb[t, k]`` is the RGB measurement ``B_k`` of
        texel ``t`` in device units (docs/design.md section 3).  Rows of texels the
        camera does not see are 0; texels whose pixels are saturated in every
        frame of some bracket hold that bracket's clipped lower bound.  Use
        ``mask`` to select valid texels.
    positions_mm : (T, 3) float64
        Texel centres, world frame, mm (z = 0).
    mask : (R, R) bool
        Valid texels: seen by the camera (in front of it, projecting inside the
        image with a 1-pixel border) and not saturated in any capture.
    saturated : (R, R) bool
        Seen texels left out of ``mask`` because a pixel they sample was clipped
        in every frame of a bracket.
    resolution : int
        R.
    device : Device
    patterns : (K, L) float32
    patterns_sha256 : str
    warnings : list of str
        One line per problem that did not stop the ingest.
    timings : dict
        Seconds: ``load`` (manifest, device, patterns, frame headers), ``geometry``
        (texel projection and sampling weights), ``read`` (frame pixels), ``merge``
        (HDR), ``rectify`` (radiometry and sampling), ``total``.
    scan_dir : Path or None
    """

    rgb: np.ndarray
    positions_mm: np.ndarray
    mask: np.ndarray
    saturated: np.ndarray
    resolution: int
    device: Device
    patterns: np.ndarray
    patterns_sha256: str
    warnings: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    scan_dir: Path | None = None

    @property
    def n_texels(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def n_patterns(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def gray(self) -> np.ndarray:
        """(T, K) float32: the mean of R, G, B, the network's input (docs/design.md section 3)."""
        return self.rgb.mean(axis=-1, dtype=np.float32)

    def masked(self) -> tuple[np.ndarray, np.ndarray]:
        """``(rgb (N, K, 3), positions_mm (N, 3))`` of the N valid texels, row-major order."""
        m = self.mask.ravel()
        return self.rgb[m], self.positions_mm[m]

    def summary(self) -> dict:
        """JSON-ready facts for a report: sizes, hashes, counts, timings, warnings."""
        return {
            "scan": None if self.scan_dir is None else str(self.scan_dir),
            "resolution": self.resolution,
            "patterns": self.n_patterns,
            "patterns_sha256": self.patterns_sha256,
            "device": self.device.name,
            "device_fingerprint": self.device.fingerprint,
            "texels_valid": int(self.mask.sum()),
            "texels_saturated": int(self.saturated.sum()),
            "timings_s": {k: round(float(v), 4) for k, v in self.timings.items()},
            "warnings": list(self.warnings),
        }


def ingest(scan_dir, resolution: int = 1024, patterns=None, device=None, progress: bool = True) -> Measurements:
    """Load a scan folder, merge each bracket to HDR and rectify it onto the R x R texel grid.

    Parameters
    ----------
    scan_dir : path or Scan
        The scan folder (or its ``scan.json``), or a :class:`Scan` from :func:`load_scan`.
    resolution : int
        Texture resolution R (texels per side), 1..8192; default 1024.
    patterns : path, optional
        External patterns file; its sha256 must match the scan's (see :func:`load_scan`).
    device : Device or str, optional
        Override the manifest's device (its recorded fingerprint is still checked).
    progress : bool
        Show a progress bar over the captures on stderr.

    Returns
    -------
    Measurements

    Raises
    ------
    InputError, MismatchError
        Everything :func:`load_scan` refuses, plus unreadable, truncated or
        corrupt pixels, NaN/Inf pixels (naming the frame) and a bracket in
        which every pixel of the sample is saturated (naming the capture).
    """
    t_start = time.perf_counter()
    if isinstance(scan_dir, Scan):
        scan = scan_dir
        if patterns is not None:
            ext = load_patterns(patterns, n_leds=scan.device.n_leds)
            if patterns_sha256(ext) != scan.patterns_sha256:
                raise MismatchError(
                    f"patterns sha256 {patterns_sha256(ext)[:16]}... differs from the scan's "
                    f"{scan.patterns_sha256[:16]}... ({scan.manifest_path})",
                    patterns,
                )
    else:
        scan = load_scan(scan_dir, patterns=patterns, device=device)
    dev = scan.device
    if not isinstance(resolution, bool) and isinstance(resolution, (int, np.integer)) and resolution > 0:
        need = int(resolution) ** 2 * scan.n_patterns * 3 * 4
        have = physical_memory_bytes()
        if have is not None and need > have:
            raise InputError(
                f"{resolution}x{resolution} texels x {scan.n_patterns} patterns need {need / 2**30:.1f} GiB for the "
                f"measurements, more than this machine's {have / 2**30:.1f} GiB; use a lower resolution",
                scan.manifest_path,
            )
    timings = {"load": time.perf_counter() - t_start, "geometry": 0.0, "read": 0.0, "merge": 0.0, "rectify": 0.0}
    t_geo = time.perf_counter()
    sampler = texel_sampler(dev, resolution)
    if sampler.n_seen == 0:
        raise InputError(f"no texel of the {resolution}x{resolution} grid is seen by the camera of '{dev.name}'",
                         scan.manifest_path)
    footprint = sample_footprint(dev) | sampler.footprint()
    n_footprint = int(footprint.sum())
    seen_idx = np.flatnonzero(sampler.seen)
    all_seen = seen_idx.size == sampler.seen.size
    timings["geometry"] = time.perf_counter() - t_geo

    dark = dark_e = None
    if scan.dark is not None:
        t = time.perf_counter()
        dark = read_frame(scan.dark)
        dark_e = scan.dark.exposure_s
        timings["read"] += time.perf_counter() - t

    T, K = resolution * resolution, scan.n_patterns
    rgb = np.zeros((T, K, 3), np.float32)
    texel_saturated = np.zeros(sampler.n_seen, bool)
    warnings: list[str] = []
    with Progress(len(scan.captures), "ingest", unit="captures", enabled=progress) as bar:
        for cap in scan.captures:
            merged = merge_capture(cap, scan.sensor, dark, dark_e)
            timings["read"] += merged.read_s
            timings["merge"] += merged.merge_s
            t = time.perf_counter()
            n_sat = int(np.count_nonzero(merged.saturated & footprint))
            if n_sat == n_footprint:
                shortest = min(cap.frames, key=lambda f: f.exposure_s)
                raise InputError(
                    f"{cap.label}: every pixel of the sample is saturated in all {len(cap.frames)} frame(s), "
                    f"even the shortest exposure {shortest.exposure_s:g} s ({shortest.file}); capture shorter exposures",
                    scan.manifest_path,
                )
            if n_sat:
                warnings.append(
                    f"{cap.label}: {n_sat} of {n_footprint} sample pixels saturated in every frame; "
                    f"their texels are left out of the mask"
                )
                texel_saturated |= sampler.touches(merged.saturated)
            values = sampler.sample(to_device_units(merged.radiance, dev))
            if all_seen:
                rgb[:, cap.pattern] = values
            else:  # scatter into a contiguous (T, 3) first: a fancy-indexed strided write is ~10x slower
                column = np.zeros((T, 3), np.float32)
                column[seen_idx] = values
                rgb[:, cap.pattern] = column
            del merged, values
            timings["rectify"] += time.perf_counter() - t
            bar.update(1)

    mask = sampler.seen.copy()
    mask[seen_idx[texel_saturated]] = False
    saturated = np.zeros(T, bool)
    saturated[seen_idx[texel_saturated]] = True
    n_unseen = T - sampler.n_seen
    if n_unseen:
        warnings.append(f"{n_unseen} of {T} texels are not seen by the camera; they are left out of the mask")
    if texel_saturated.any():
        warnings.append(f"{int(texel_saturated.sum())} texels left out of the mask for saturation")
    timings["total"] = time.perf_counter() - t_start
    return Measurements(
        rgb=rgb,
        positions_mm=sampler.positions_mm,
        mask=mask.reshape(resolution, resolution),
        saturated=saturated.reshape(resolution, resolution),
        resolution=resolution,
        device=dev,
        patterns=scan.patterns,
        patterns_sha256=scan.patterns_sha256,
        warnings=warnings,
        timings=timings,
        scan_dir=scan.root,
    )
