"""Scan folder to per-texel measurements: load, HDR merge, radiometry, rectification.

:func:`ingest` streams pattern by pattern: for each capture it reads that one
bracket's frames, merges them to HDR (:mod:`.hdr_merge`), converts to device
units (:mod:`.radiometry`) and samples the texel grid (:mod:`.rectify`) one block
of grid rows at a time; only one bracket's frames, one HDR image and one block's
sampling tables are in memory at once (the blocks' tables are kept between
captures while they fit :data:`SAMPLER_CACHE_BYTES`, else recomputed).

Memory: the output ``rgb`` is R*R x K x 3 float32 (1024^2 texels x 12 patterns:
151 MB) in memory, or a file (:class:`MeasurementFile`, ``out=``) whose memory is
one chunk's at a time; a 1024^2 bracket of three frames ~40 MB plus merge
temporaries of the same order; masks 3 bytes per texel.
"""

from __future__ import annotations

import dataclasses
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
from .rectify import TexelSampler, check_resolution, sample_footprint, texel_sampler
from .scan import Scan, load_scan


BLOCK_TEXELS = 1 << 20
"""Texels per block of grid rows the rectification samples at once (whole rows, at least one)."""
SAMPLER_CACHE_BYTES = 640 << 20
"""Sampling tables kept between captures at most (33 bytes per texel: up to ~4,500^2 texels); the blocks
beyond are recomputed for every capture (about 0.6 s per 1024^2 texels here)."""
_NO_POSITIONS, _NO_PIXELS = np.empty((0, 3)), np.empty((0, 2))


def physical_memory_bytes() -> int | None:
    """Physical memory of this machine in bytes (None where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


class MeasurementFile:
    """Measurements ``(T, K, 3)`` float32 in a file instead of memory, read by texel rows.

    On disk pattern-major, ``(K, T, 3)`` (each capture writes one contiguous column);
    ``f[rows]`` (a slice or a sorted index array) reads the rows' span of each pattern and
    gives ``(n, K, 3)`` float32, as an in-memory array would.  Made by :func:`ingest`
    with ``out=``; the file is the caller's to remove (:meth:`remove`).
    """

    def __init__(self, path, n_texels: int, n_patterns: int, create: bool = False):
        self.path = Path(path)
        self.shape = (int(n_texels), int(n_patterns), 3)
        self.dtype = np.dtype(np.float32)
        if create:
            with open(self.path, "wb") as f:
                f.truncate(self.nbytes)  # sparse: unseen texels read as 0
        self._f = open(self.path, "r+b")

    @property
    def nbytes(self) -> int:
        return self.shape[0] * self.shape[1] * 12

    def write_column(self, pattern: int, start: int, values: np.ndarray) -> None:
        """Texels ``start .. start + len(values)`` of one pattern: ``values`` (n, 3) float32."""
        v = np.ascontiguousarray(values, np.float32)
        os.pwrite(self._f.fileno(), v.tobytes(), (pattern * self.shape[0] + int(start)) * 12)

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, *args, **kwargs):
        raise TypeError(f"{self.path}: a MeasurementFile is read by rows (f[a:b]), not converted whole")

    def __getitem__(self, rows) -> np.ndarray:
        if isinstance(rows, slice):
            lo, hi, step = rows.indices(self.shape[0])
            if step != 1:
                raise IndexError("a MeasurementFile reads contiguous slices or sorted index arrays")
            pick = None
        else:
            rows = np.asarray(rows)
            if rows.dtype == bool:
                rows = np.flatnonzero(rows)
            if rows.size == 0:
                return np.zeros((0,) + self.shape[1:], np.float32)
            lo, hi = int(rows[0]), int(rows[-1]) + 1
            if lo < 0 or hi > self.shape[0] or np.any(np.diff(rows) < 0):
                raise IndexError("a MeasurementFile reads contiguous slices or sorted index arrays")
            pick = rows - lo
        n, K = max(hi - lo, 0), self.shape[1]
        out = np.empty((n, K, 3), np.float32)
        for k in range(K):
            raw = os.pread(self._f.fileno(), n * 12, (k * self.shape[0] + lo) * 12)
            out[:, k] = np.frombuffer(raw, np.float32).reshape(n, 3)
        return out if pick is None else out[pick]

    def close(self) -> None:
        self._f.close()

    def remove(self) -> None:
        """Close and delete the file."""
        self.close()
        self.path.unlink(missing_ok=True)


class TexelPositions:
    """Texel centres of an R x R grid computed on demand: ``p[rows]`` equals ``texel_positions_mm(R)[rows]``."""

    def __init__(self, device: Device, resolution: int):
        self._R = int(resolution)
        self.shape = (self._R * self._R, 3)
        self._x, self._y = device.texel_axes_mm(self._R)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows) -> np.ndarray:
        t = np.arange(self.shape[0])[rows] if isinstance(rows, slice) else np.asarray(rows)
        if t.dtype == bool:
            t = np.flatnonzero(t)
        i, j = np.divmod(t, self._R)
        return np.stack([self._x[j], self._y[i], np.zeros(t.shape)], axis=-1)


def _row_blocks(resolution: int) -> list[tuple[int, int]]:
    step = max(1, BLOCK_TEXELS // resolution)
    return [(r, min(r + step, resolution)) for r in range(0, resolution, step)]


@dataclass(eq=False)
class Measurements:
    """Per-texel measurements of a scan in device units.

    Attributes
    ----------
    rgb : (T, K, 3) float32, or a :class:`MeasurementFile` (``ingest(out=...)``) read the same way by rows
        T = R*R texels in row-major order (as ``positions_mm``), K patterns in
        patterns-file row order: ``rgb[t, k]`` is the RGB measurement ``B_k`` of
        texel ``t`` in device units (docs/design.md section 3).  Rows of texels the
        camera does not see are 0; texels whose pixels are saturated in every
        frame of some bracket hold that bracket's clipped lower bound.  Use
        ``mask`` to select valid texels.
    positions_mm : (T, 3) float64, or :class:`TexelPositions` (with a :class:`MeasurementFile`)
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


def ingest(scan_dir, resolution: int = 1024, patterns=None, device=None, progress: bool = True,
           out=None) -> Measurements:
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
    out : path, optional
        Write the measurements to this file (:class:`MeasurementFile`; ``positions_mm`` then a
        :class:`TexelPositions`) instead of holding them in memory: what a reconstruction into a
        folder does, so that its memory does not grow with the resolution.  Removed again if
        the ingest fails.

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
    if out is None and not isinstance(resolution, bool) and isinstance(resolution, (int, np.integer)) and resolution > 0:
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
    R = check_resolution(resolution)  # before anything is allocated
    T, K = R * R, scan.n_patterns
    blocks = _row_blocks(R)
    cache: dict[int, TexelSampler] = {}
    cached_bytes = 0
    seen = np.zeros(T, bool)
    footprint = sample_footprint(dev)
    for b, (r0, r1) in enumerate(blocks):
        sampler = texel_sampler(dev, R, rows=(r0, r1))
        seen[r0 * R:r1 * R] = sampler.seen
        footprint |= sampler.footprint()
        slim = dataclasses.replace(sampler, positions_mm=_NO_POSITIONS, pixels=_NO_PIXELS)  # sampling needs neither
        if cached_bytes + slim.nbytes <= SAMPLER_CACHE_BYTES:
            cache[b] = slim
            cached_bytes += slim.nbytes
    del sampler
    if not seen.any():
        raise InputError(f"no texel of the {resolution}x{resolution} grid is seen by the camera of '{dev.name}'",
                         scan.manifest_path)
    n_footprint = int(footprint.sum())
    timings["geometry"] = time.perf_counter() - t_geo

    dark = dark_e = None
    if scan.dark is not None:
        t = time.perf_counter()
        dark = read_frame(scan.dark)
        dark_e = scan.dark.exposure_s
        timings["read"] += time.perf_counter() - t

    rgb = np.zeros((T, K, 3), np.float32) if out is None else MeasurementFile(out, T, K, create=True)
    try:
        saturated, warnings = _rectify_captures(scan, dev, R, blocks, cache, footprint, n_footprint, dark, dark_e,
                                                rgb, timings, progress)
    except BaseException:
        if out is not None:
            rgb.remove()
        raise
    mask = seen & ~saturated
    n_unseen = T - int(seen.sum())
    if n_unseen:
        warnings.append(f"{n_unseen} of {T} texels are not seen by the camera; they are left out of the mask")
    if saturated.any():
        warnings.append(f"{int(saturated.sum())} texels left out of the mask for saturation")
    timings["total"] = time.perf_counter() - t_start
    return Measurements(
        rgb=rgb,
        positions_mm=dev.texel_positions_mm(R) if out is None else TexelPositions(dev, R),
        mask=mask.reshape(R, R),
        saturated=saturated.reshape(R, R),
        resolution=R,
        device=dev,
        patterns=scan.patterns,
        patterns_sha256=scan.patterns_sha256,
        warnings=warnings,
        timings=timings,
        scan_dir=scan.root,
    )


def _rectify_captures(scan, dev, R, blocks, cache, footprint, n_footprint, dark, dark_e, rgb, timings,
                      progress) -> tuple[np.ndarray, list[str]]:
    """Merge every capture and sample it onto the grid, block by block, into ``rgb``.

    Returns the (T,) texels left out for saturation and the warnings."""
    T = R * R
    saturated = np.zeros(T, bool)
    warnings: list[str] = []
    with Progress(len(scan.captures), "ingest", unit="captures", enabled=progress) as bar:
        for cap in scan.captures:
            merged = merge_capture(cap, scan.sensor, dark, dark_e)
            timings["read"] += merged.read_s
            timings["merge"] += merged.merge_s
            t = time.perf_counter()
            geometry = 0.0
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
            radiance = to_device_units(merged.radiance, dev)
            for b, (r0, r1) in enumerate(blocks):
                sampler = cache.get(b)
                if sampler is None:
                    tg = time.perf_counter()
                    sampler = texel_sampler(dev, R, rows=(r0, r1))
                    geometry += time.perf_counter() - tg
                if n_sat:
                    block = saturated[r0 * R:r1 * R]
                    block[sampler.seen] |= sampler.touches(merged.saturated)
                values = sampler.sample(radiance)
                if sampler.n_seen != sampler.seen.size:  # scatter into a contiguous (n, 3) first: a fancy-indexed
                    column = np.zeros((sampler.seen.size, 3), np.float32)  # strided write is ~10x slower
                    column[sampler.seen] = values
                    values = column
                if isinstance(rgb, MeasurementFile):
                    rgb.write_column(cap.pattern, r0 * R, values)
                else:
                    rgb[r0 * R:r1 * R, cap.pattern] = values
            del merged, radiance, values
            timings["geometry"] += geometry
            timings["rectify"] += time.perf_counter() - t - geometry
            bar.update(1)
    return saturated, warnings
