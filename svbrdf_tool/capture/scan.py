"""Scan folders: the ``scan.json`` manifest, its device and patterns, and path safety (docs/design.md section 4).

A scan folder holds ``scan.json`` and the files it names::

    scan.json
    patterns.npy                 (#, L) float32, the physical patterns captured
    device.json (+ .npz)         optional; or "device": "builtin:NAME"
    frames/p00_e0.tif ...        one exposure bracket per physical pattern
    dark.tif                     optional dark frame (lights off)

:func:`load_scan` reads and checks everything that can be checked without
reading pixels: the manifest against ``schemas/scan.schema.json``, the format
version, the device (and its fingerprint, if the manifest records one), the
patterns file and its sha256, that every pattern row is captured exactly once,
that every path stays inside the scan folder, and each frame's header (size,
channel count, pixel format).  Pixels are read later, one bracket at a time, by
:mod:`svbrdf_tool.capture.hdr_merge`.

Every problem raises :class:`~svbrdf_tool.errors.InputError` (bad or unreadable
input) or :class:`~svbrdf_tool.errors.MismatchError` (inputs that do not belong
together), one line naming the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np

from ..device import Device, load_device
from ..errors import InputError, MismatchError
from ..io.images import image_spec
from ..patterns import load_patterns, patterns_sha256
from ..safety import path_too_long, shown_path
from ..schema import read_json, validate

FORMAT = "svbrdf-tool/scan"
VERSION = 1
MANIFEST = "scan.json"

#: Pixel formats (OpenImageIO names) a frame may have: 16-bit integer or float.
INTEGER_FORMATS = {"uint16": 65535}
FLOAT_FORMATS = {"half", "float", "double"}
#: Frame channel counts accepted: RGB, or RGBA (alpha ignored).
CHANNELS_OK = (3, 4)


@dataclass(frozen=True)
class Sensor:
    """Noise model of the camera used for the HDR merge weights (``scan.json`` ``sensor`` block).

    Attributes
    ----------
    saturation : float
        Normalised value (full scale = 1) at and above which a pixel of an
        integer (16-bit) frame counts as clipped, in (0, 1].  Default 0.98.
    full_well_e : float
        Electrons at full scale (normalised value 1).  Default 20,000.
    read_noise_e : float
        Read noise, electrons RMS.  Default 3.
    float_saturation : float or None
        Float (EXR) frames carry no full scale: they are never treated as clipped
        unless this value is set, in which case values at and above it count as
        clipped.  Default ``None``.
    """

    saturation: float = 0.98
    full_well_e: float = 20000.0
    read_noise_e: float = 3.0
    float_saturation: float | None = None

    @classmethod
    def from_json(cls, doc: dict | None) -> "Sensor":
        doc = doc or {}
        return cls(
            saturation=float(doc.get("saturation", cls.saturation)),
            full_well_e=float(doc.get("full_well_e", cls.full_well_e)),
            read_noise_e=float(doc.get("read_noise_e", cls.read_noise_e)),
            float_saturation=None if doc.get("float_saturation") is None else float(doc["float_saturation"]),
        )


@dataclass(frozen=True)
class Frame:
    """One image file of a bracket, with its header (pixels not read).

    Attributes
    ----------
    file : str
        The path as written in ``scan.json`` (relative, POSIX or Windows separators).
    path : Path
        The resolved absolute path (inside the scan folder).
    exposure_s : float
        Exposure time, seconds, > 0.
    width, height, channels : int
        From the file header.
    pixel_format : str
        OpenImageIO format name: ``uint16``, ``half``, ``float`` or ``double``.
    """

    file: str
    path: Path
    exposure_s: float
    width: int
    height: int
    channels: int
    pixel_format: str

    @property
    def is_float(self) -> bool:
        return self.pixel_format in FLOAT_FORMATS

    @property
    def quantization_step(self) -> float:
        """One code value in normalised units (1/65535 for 16-bit files; 0 for float)."""
        full = INTEGER_FORMATS.get(self.pixel_format)
        return 0.0 if full is None else 1.0 / full


@dataclass(frozen=True)
class Capture:
    """The exposure bracket of one physical pattern.

    Attributes
    ----------
    index : int
        Position in the manifest's ``captures`` list (for messages: ``captures[index]``).
    pattern : int
        Row of the patterns file lit for this capture.
    frames : tuple of Frame
        The bracket, in manifest order (at least one frame).
    """

    index: int
    pattern: int
    frames: tuple

    @property
    def label(self) -> str:
        return f"captures[{self.index}] (pattern {self.pattern})"


@dataclass(frozen=True, eq=False)
class Scan:
    """A checked scan folder, ready to be merged and rectified (see :func:`load_scan`).

    Attributes
    ----------
    root : Path
        The scan folder (real path, symlinks resolved).
    manifest_path : Path
        ``root / "scan.json"``.
    device : Device
    device_ref : str
        The manifest's ``device`` value (``builtin:NAME`` or a relative path).
    patterns : (K, L) float32
        The physical patterns, one row per capture, on the 8-bit grid.
    patterns_sha256 : str
        Content hash of ``patterns`` (:func:`svbrdf_tool.patterns.patterns_sha256`).
    patterns_path : Path
        The patterns file used (the scan's own, or the external one passed in).
    captures : tuple of Capture
        In manifest order; each pattern row appears exactly once.
    dark : Frame or None
        Dark frame (lights off), subtracted scaled to each frame's exposure.
    sensor : Sensor
    ground_truth : Path or None
        Folder of the simulator's ground-truth maps, if the manifest names one.
    meta : dict
        The manifest's free-form ``meta`` block.
    """

    root: Path
    manifest_path: Path
    device: Device
    device_ref: str
    patterns: np.ndarray
    patterns_sha256: str
    patterns_path: Path
    captures: tuple
    dark: Frame | None
    sensor: Sensor
    ground_truth: Path | None = None
    meta: dict = field(default_factory=dict)

    @property
    def n_patterns(self) -> int:
        return int(self.patterns.shape[0])

    @property
    def n_frames(self) -> int:
        return sum(len(c.frames) for c in self.captures)


MIN_EXPOSURE_S = 1e-9
"""Shortest exposure a frame may have (1 ns; the schema asks only for > 0).  The HDR merge scales by 1/t in
float32: 1e-300 s overflowed to inf, NaN radiance and two numpy RuntimeWarnings on stderr (found by
tests/production/test_fuzz.py)."""


# ---------------------------------------------------------------- path safety
def resolve_inside(root: Path, rel: str, where: str, manifest: Path) -> Path:
    """Resolve the manifest path ``rel`` against the scan folder ``root``, refusing escapes.

    Refused (InputError naming ``manifest`` and the field ``where``): absolute
    paths (POSIX ``/x``, Windows ``C:\\x`` or ``\\\\server\\x``), any ``..``
    component, NUL characters, paths too long for the file system
    (:func:`svbrdf_tool.safety.path_too_long`), and paths whose real path (symlinks
    resolved, ``os.path.realpath``) lies outside the real path of ``root``.
    """
    if "\x00" in rel:
        raise InputError(f"{where}: path contains a NUL character", manifest)
    win = PureWindowsPath(rel)
    if PurePosixPath(rel).is_absolute() or win.is_absolute() or win.drive or rel.startswith(("\\", "/")):
        raise InputError(f"{where}: absolute path '{rel}' refused; paths must be relative to the scan folder", manifest)
    parts = rel.replace("\\", "/").split("/")
    if ".." in parts:
        raise InputError(f"{where}: path '{rel}' leaves the scan folder ('..' is not allowed)", manifest)
    root_real = os.path.realpath(root)
    joined = os.path.join(root_real, *[p for p in parts if p not in ("", ".")])
    too_long = path_too_long(joined)
    if too_long:
        raise InputError(f"{where}: path '{shown_path(rel)}' is too long for the file system ({too_long})", manifest)
    target = os.path.realpath(joined)
    if os.path.commonpath([root_real, target]) != root_real:
        raise InputError(f"{where}: path '{rel}' resolves to {target}, outside the scan folder (symlink)", manifest)
    return Path(target)


# ------------------------------------------------------------------- headers
def read_frame_header(path: Path, exposure_s: float, file: str, where: str, manifest: Path) -> Frame:
    """Check a frame's header (no pixels read): existence, readability, size limit, channels, format; and that its
    exposure is at least :data:`MIN_EXPOSURE_S`."""
    if not exposure_s >= MIN_EXPOSURE_S:  # the schema refuses <= 0, NaN and > 3600 s by themselves
        raise InputError(f"{where}.exposure_s: {exposure_s:g} s is shorter than {MIN_EXPOSURE_S:g} s (1 ns), "
                         f"shorter than any shutter", manifest)
    if not path.exists():
        raise InputError(f"frame file not found ({where} in {manifest.name})", path)
    if not path.is_file():
        raise InputError(f"frame is not a regular file ({where} in {manifest.name})", path)
    try:
        width, height, channels, fmt = image_spec(path)
    except InputError as e:
        raise InputError(f"{e.problem} ({where})", path) from None
    except Exception as e:  # OpenImageIO raising instead of returning None
        raise InputError(f"cannot open image ({type(e).__name__}: {e}) ({where})", path) from None
    if channels not in CHANNELS_OK:
        raise InputError(f"frame has {channels} channel(s); expected 3 (RGB) or 4 (RGBA)", path)
    if fmt not in INTEGER_FORMATS and fmt not in FLOAT_FORMATS:
        raise InputError(
            f"frame pixel format is {fmt}; expected 16-bit integer (TIFF/PNG) or float/half (EXR) linear data", path
        )
    return Frame(file=file, path=path, exposure_s=float(exposure_s), width=width, height=height,
                 channels=channels, pixel_format=fmt)


def _check_frame_size(frame: Frame, device: Device, where: str, first: Frame | None) -> None:
    if first is not None and (frame.width, frame.height) != (first.width, first.height):
        raise InputError(
            f"frame is {frame.width}x{frame.height} but {first.file} of the same bracket is "
            f"{first.width}x{first.height} ({where})",
            frame.path,
        )
    cam = device.camera
    if (frame.width, frame.height) != (cam.width, cam.height):
        raise InputError(
            f"frame is {frame.width}x{frame.height} but the device camera ({device.name}) is "
            f"{cam.width}x{cam.height} ({where})",
            frame.path,
        )


# ------------------------------------------------------------------ manifest
def _manifest_path(scan_dir) -> Path:
    p = Path(os.fspath(scan_dir))
    if p.is_dir():
        m = p / MANIFEST
        if not m.exists():
            raise InputError(f"no {MANIFEST} in the scan folder", p)
        return m
    if p.name == MANIFEST or p.suffix == ".json":
        if not p.exists():
            raise InputError("scan manifest not found", p)
        return p
    raise InputError("scan folder not found", p)


def _read_manifest(path: Path) -> dict:
    doc = read_json(path)  # malformed JSON, size limit, encoding
    if not isinstance(doc, dict):
        raise InputError(f"the manifest must be a JSON object, got {type(doc).__name__}", path)
    fmt = doc.get("format")
    if fmt != FORMAT:
        raise InputError(f"not a scan manifest: format is {fmt!r}, expected '{FORMAT}'", path)
    version = doc.get("version")
    if version != VERSION:
        raise InputError(f"unsupported scan format version {version!r}; this tool reads version {VERSION}", path)
    validate(doc, "scan", path)
    return doc


def _resolve_device(doc: dict, root: Path, manifest: Path, device) -> tuple[Device, str]:
    ref = doc["device"]
    if device is not None:
        dev = load_device(device)
    elif ref.startswith("builtin:"):
        try:
            dev = load_device(ref)
        except InputError as e:
            if e.path is None:
                raise InputError(f"device: {e.problem}", manifest) from None
            raise
    else:
        path = resolve_inside(root, ref, "device", manifest)
        if path.is_dir():
            path = path / "device.json"
        if not path.exists():
            raise InputError(f"device file not found (named by 'device' in {manifest.name}; "
                             f"use builtin:NAME for a preset)", path)
        dev = load_device(path)
    want = doc.get("device_fingerprint")
    if want is not None and dev.fingerprint != want:
        raise MismatchError(
            f"device '{dev.name}' has fingerprint {dev.fingerprint[:16]}..., but the scan was captured with "
            f"device_fingerprint {want[:16]}...",
            manifest,
        )
    return dev, ref


def _resolve_patterns(doc: dict, root: Path, manifest: Path, device: Device, external):
    rel = doc["patterns"]["file"]
    recorded = doc["patterns"]["sha256"]
    own_path = resolve_inside(root, rel, "patterns.file", manifest)
    if external is not None:
        ext_path = Path(os.fspath(external))
        pats = load_patterns(ext_path, n_leds=device.n_leds)
        sha = patterns_sha256(pats)
        if sha != recorded:
            raise MismatchError(
                f"patterns sha256 {sha[:16]}... differs from the {recorded[:16]}... that {manifest} records for "
                f"its patterns file {own_path}: this scan was not captured with these patterns",
                ext_path,
            )
        return pats, sha, ext_path
    pats = load_patterns(own_path, n_leds=device.n_leds)
    sha = patterns_sha256(pats)
    if sha != recorded:
        raise MismatchError(
            f"patterns content sha256 {sha[:16]}... does not match the sha256 {recorded[:16]}... recorded in "
            f"{manifest}",
            own_path,
        )
    return pats, sha, own_path


def _check_coverage(doc: dict, n_patterns: int, manifest: Path, patterns_path: Path) -> None:
    seen: dict[int, int] = {}
    for i, cap in enumerate(doc["captures"]):
        k = int(cap["pattern"])
        if k >= n_patterns:
            raise InputError(
                f"captures[{i}].pattern is {k} but the patterns file {patterns_path.name} has {n_patterns} rows "
                f"(0..{n_patterns - 1})",
                manifest,
            )
        if k in seen:
            raise InputError(f"pattern {k} is captured twice (captures[{seen[k]}] and captures[{i}])", manifest)
        seen[k] = i
    missing = sorted(set(range(n_patterns)) - set(seen))
    if missing:
        shown = ", ".join(map(str, missing[:8])) + (" ..." if len(missing) > 8 else "")
        raise InputError(
            f"pattern count mismatch: the patterns file {patterns_path.name} has {n_patterns} rows but "
            f"{len(seen)} captures are listed; rows without a capture: {shown}",
            manifest,
        )


def load_scan(scan_dir, patterns=None, device=None) -> Scan:
    """Read and check a scan folder without reading pixels.

    Parameters
    ----------
    scan_dir : path
        The scan folder (or its ``scan.json``).
    patterns : path, optional
        An external patterns file (e.g. the model's ``patterns.npy``).  Its
        content sha256 must equal the one recorded in ``scan.json``
        (:class:`MismatchError` naming both files); it is then used instead of
        the scan's own copy.
    device : Device or str, optional
        Use this device instead of the manifest's ``device``; the manifest's
        ``device_fingerprint``, if present, is still checked.

    Returns
    -------
    Scan

    Raises
    ------
    InputError
        Missing or malformed ``scan.json``, schema violations, an unknown format
        version or device preset, paths leaving the folder, missing, unreadable
        or corrupt frames, wrong frame size, channel count or pixel format,
        frames of different sizes in one bracket, pattern rows not captured
        exactly once.
    MismatchError
        Wrong device fingerprint or patterns hash.
    """
    manifest = _manifest_path(scan_dir)
    root = Path(os.path.realpath(manifest.parent))
    doc = _read_manifest(manifest)
    dev, ref = _resolve_device(doc, root, manifest, device)
    pats, sha, pats_path = _resolve_patterns(doc, root, manifest, dev, patterns)
    _check_coverage(doc, pats.shape[0], manifest, pats_path)

    captures = []
    for i, cap in enumerate(doc["captures"]):
        frames: list[Frame] = []
        for j, fr in enumerate(cap["frames"]):
            where = f"captures[{i}].frames[{j}]"
            path = resolve_inside(root, fr["file"], where, manifest)
            frame = read_frame_header(path, fr["exposure_s"], fr["file"], where, manifest)
            _check_frame_size(frame, dev, where, frames[0] if frames else None)
            frames.append(frame)
        captures.append(Capture(index=i, pattern=int(cap["pattern"]), frames=tuple(frames)))

    dark = None
    if "dark" in doc:
        d = doc["dark"]
        path = resolve_inside(root, d["file"], "dark", manifest)
        dark = read_frame_header(path, d["exposure_s"], d["file"], "dark", manifest)
        _check_frame_size(dark, dev, "dark", None)

    gt = None
    if "ground_truth" in doc:
        gt = resolve_inside(root, doc["ground_truth"], "ground_truth", manifest)

    return Scan(
        root=root,
        manifest_path=manifest,
        device=dev,
        device_ref=ref,
        patterns=pats,
        patterns_sha256=sha,
        patterns_path=pats_path,
        captures=tuple(captures),
        dark=dark,
        sensor=Sensor.from_json(doc.get("sensor")),
        ground_truth=gt,
        meta=dict(doc.get("meta", {})),
    )
