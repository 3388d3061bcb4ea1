"""Simulated scans: render a material through a device and write a scan folder (docs/design.md section 4).

Pipeline of :func:`simulate`:

1. the material: a built-in procedural one (:mod:`.materials`) or an SVBRDF maps folder;
2. the device (preset or device.json), optionally with the camera resolution
   scaled by ``camera_scale``; the patterns file, or seeded random 8-bit patterns;
3. the camera view in device units per pattern (:func:`.render.render_camera`);
4. camera values per second ``x = from_device_units(B)``: ``B / scale``, then
   ``inv(color_matrix)``, then times the flat field (the exact inverse of what
   ingestion applies, :mod:`svbrdf_tool.capture.radiometry`);
5. per capture an exposure bracket (:func:`auto_bracket`), each frame
   ``v = x e (+ dark current)`` with seeded shot and read noise
   (:class:`SensorModel`), clipped at full scale (1.0) and written as a 16-bit
   linear TIFF, or as an unclipped float EXR;
6. ``scan.json`` (validated against ``schemas/scan.schema.json``), the
   patterns file and its sha256, the device (``builtin:NAME`` or a
   ``device.json`` copy), the ground-truth maps in ``gt/``;
7. everything is written in a hidden temp folder and renamed into place at
   the end (:func:`svbrdf_tool.outdir.atomic_output_dir`), after the output
   path was checked against the inputs (:mod:`svbrdf_tool.safety`).

Held-out captures (``holdout=N``): N extra captures under seeded random
patterns, listed in ``scan.json`` ``meta.holdout`` (not in ``captures``, so
reconstruction never sees them), with their patterns in
``holdout_patterns.npy``.  ``svbrdf-tool validate --holdout K`` compares a
reconstruction's relit image with them.  See docs/simulator.md.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.ndimage import zoom

from .._version import __version__
from ..capture.radiometry import from_device_units
from ..device import Camera, Device, load_device
from ..device.presets import DEVICE_PRESETS
from ..errors import InputError
from ..io.images import write_exr, write_tiff16
from ..outdir import atomic_output_dir
from ..patterns import LEVELS, load_patterns, patterns_sha256, quantize
from ..progress import Progress
from ..safety import device_inputs, path_input
from ..schema import validate
from ..svbrdf import SVBRDF
from .materials import procedural_material, resolve_material_name
from .render import DEFAULT_CHUNK, default_workers, render_camera

FORMATS = ("tiff16", "exr")
#: Auto exposure: the longest frame puts this percentile of the brightest channel ...
AUTO_PERCENTILE = 99.0
#: ... at this fraction of full scale.
AUTO_TARGET = 0.8
#: Shorter frames are this factor apart ...
BRACKET_FACTOR = 8.0
#: ... at least this many frames per bracket ...
MIN_BRACKET = 3
#: ... and more (up to MAX_BRACKET) until the brightest pixel is below HIGHLIGHT_LEVEL in the shortest.
MAX_BRACKET = 8
HIGHLIGHT_LEVEL = 0.9
#: Exposure limits of the scan format, seconds.
MAX_EXPOSURE_S = 3600.0
#: Keep the stack of rendered images in memory up to this size, else in a memmap inside the temp folder.
IN_MEMORY_BYTES = 1 << 30
#: Seeds of random patterns: capture i of a scan with seed S uses pattern seed S * 1024 + i;
#: held-out capture i uses HOLDOUT_SEED_BASE + S * 1024 + i (reproducible with ``relight --pattern-seed``).
HOLDOUT_SEED_BASE = 1 << 30
#: Kinds of random patterns (:func:`random_pattern`) and the share of LEDs on in a sparse one.
PATTERN_KINDS = ("uniform", "sparse")
SPARSE_FRACTION = 0.02


@dataclass(frozen=True)
class SensorModel:
    """The simulated camera sensor (recorded in ``scan.json`` ``sensor``).

    Attributes
    ----------
    full_well_e : float
        Electrons at full scale (normalised value 1.0).  Shot noise: Poisson in electrons.
    read_noise_e : float
        Gaussian read noise, electrons RMS.
    saturation : float
        Normalised level at and above which ingestion treats a 16-bit pixel as clipped
        (the simulator clips at 1.0, full scale).
    dark_fraction : float
        With ``dark=True``: mean dark signal at the longest exposure of the scan, as a
        fraction of full scale (a fixed-pattern dark current, lognormal over pixels).
    """

    full_well_e: float = 20000.0
    read_noise_e: float = 3.0
    saturation: float = 0.98
    dark_fraction: float = 0.005

    def to_json(self) -> dict:
        return {"saturation": self.saturation, "full_well_e": self.full_well_e, "read_noise_e": self.read_noise_e}


@dataclass
class SimulationResult:
    """What :func:`simulate` wrote.

    Attributes
    ----------
    scan_dir : Path
    n_captures, n_holdout, n_frames : int
    camera_size : (width, height)
    timings_s : dict
        Seconds per stage: material, render, frames, ground_truth, total.
    notes : list of str
        Things the user should know (random patterns written, exposure clamped, ...).
    """

    scan_dir: Path
    n_captures: int
    n_holdout: int
    n_frames: int
    camera_size: tuple
    timings_s: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)


# ------------------------------------------------------------------ patterns
def random_pattern(pattern_seed: int, n_leds: int, kind: str = "uniform") -> np.ndarray:
    """One seeded random physical pattern (L,) float32 on the 8-bit grid of [0, 1].

    ``kind="uniform"``: every LED at a uniform random level.  ``kind="sparse"``: each
    LED on with probability :data:`SPARSE_FRACTION` at a level in [128/255, 1], the
    rest off (at least one on): distinct highlights, a sharper validation pattern.
    """
    if kind not in PATTERN_KINDS:
        raise InputError(f"unknown pattern kind '{kind}'; valid kinds: {', '.join(PATTERN_KINDS)}")
    rng = np.random.default_rng([int(pattern_seed), 0x5A77E27])
    if kind == "uniform":
        return (rng.integers(0, LEVELS + 1, n_leds) / LEVELS).astype(np.float32)
    on = rng.random(n_leds) < SPARSE_FRACTION
    on[rng.integers(n_leds)] = True
    levels = rng.integers(LEVELS // 2 + 1, LEVELS + 1, n_leds) / LEVELS
    return np.where(on, levels, 0.0).astype(np.float32)


def random_patterns(pattern_seeds, n_leds: int, kind: str = "uniform") -> np.ndarray:
    """(len(pattern_seeds), L) float32 random patterns, one per seed (see :func:`random_pattern`)."""
    return quantize(np.stack([random_pattern(s, n_leds, kind) for s in pattern_seeds]))


def capture_pattern_seeds(seed: int, n: int) -> list[int]:
    """Pattern seeds of the random capture patterns of a scan simulated with ``seed``."""
    return [int(seed) * 1024 + i for i in range(n)]


def holdout_pattern_seeds(seed: int, n: int) -> list[int]:
    """Pattern seeds of the held-out captures of a scan simulated with ``seed``."""
    return [HOLDOUT_SEED_BASE + int(seed) * 1024 + i for i in range(n)]


# ------------------------------------------------------------------ camera
def scale_camera(camera: Camera, factor: float) -> Camera:
    """The same camera with the image resolution scaled by ``factor`` (pixel centres at integers)."""
    if factor == 1.0:
        return camera
    w = max(1, int(round(camera.width * factor)))
    h = max(1, int(round(camera.height * factor)))
    sx, sy = w / camera.width, h / camera.height
    K = np.array(camera.K, float)
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return Camera(width=w, height=h, K=K, R=camera.R, t=camera.t, dist=camera.dist)


def scaled_device(device: Device, factor: float) -> Device:
    """``device`` with its camera (and flat field) resampled by ``factor``."""
    if factor == 1.0:
        return device
    cam = scale_camera(device.camera, factor)
    flat = device.flat_field
    if flat is not None:
        flat = zoom(flat, (cam.height / flat.shape[0], cam.width / flat.shape[1], 1), order=1).astype(np.float32)
        flat = flat[: cam.height, : cam.width]
    return replace(device, camera=cam, flat_field=flat)


def device_reference(device: Device) -> str | None:
    """``builtin:NAME`` when ``device`` is exactly a preset, else None (write a copy)."""
    if device.name in DEVICE_PRESETS and load_device(device.name).fingerprint == device.fingerprint:
        return f"builtin:{device.name}"
    return None


# ---------------------------------------------------------------- exposure
def auto_bracket(rate: np.ndarray, mask: np.ndarray) -> tuple[list[float], bool]:
    """Exposures (s, ascending) for a camera image of ``rate`` (H, W, 3) camera units per second.

    The longest exposure puts the :data:`AUTO_PERCENTILE` percentile of the
    brightest channel over ``mask`` at :data:`AUTO_TARGET` of full scale; shorter
    frames follow by factors of :data:`BRACKET_FACTOR`, at least
    :data:`MIN_BRACKET` frames and more (up to :data:`MAX_BRACKET`) until the
    brightest pixel lies below :data:`HIGHLIGHT_LEVEL` in the shortest frame.
    Returns the exposures and whether the brightest pixel still clips in every frame.
    """
    m = rate.max(axis=-1)[mask] if mask.any() else np.zeros(1)
    p = float(np.percentile(m, AUTO_PERCENTILE)) if m.size else 0.0
    peak = float(m.max()) if m.size else 0.0
    e_long = AUTO_TARGET / p if p > 0 else 1.0
    e_long = min(e_long, MAX_EXPOSURE_S)
    n = MIN_BRACKET
    while n < MAX_BRACKET and peak * e_long / BRACKET_FACTOR ** (n - 1) > HIGHLIGHT_LEVEL:
        n += 1
    exps = [float(f"{e_long / BRACKET_FACTOR ** j:.4g}") for j in range(n)][::-1]
    return exps, peak * exps[0] >= 1.0


def _frame_values(rate, exposure_s, dark_rate, sensor: SensorModel, rng, noise: bool, clip: bool):
    """Normalised frame values: signal ``rate * e`` (+ dark), shot + read noise, clipped to [0, 1] if ``clip``."""
    v = rate * np.float32(exposure_s)
    if dark_rate is not None:
        v = v + dark_rate * np.float32(exposure_s)
    if noise:
        F = sensor.full_well_e
        electrons = np.clip(v, 0, 2.0 if clip else None) * F  # far above full scale the value is clipped anyway
        electrons = rng.poisson(electrons).astype(np.float32) + rng.normal(0, sensor.read_noise_e, v.shape).astype(np.float32)
        v = electrons / np.float32(F)
    if clip:
        v = np.clip(v, 0.0, 1.0)
    return v.astype(np.float32)


# -------------------------------------------------------------------- inputs
def _load_material(material, maps, resolution, seed, device) -> tuple[SVBRDF, dict]:
    if (material is None) == (maps is None):
        raise InputError("give exactly one of a built-in material name or an SVBRDF maps folder")
    if maps is not None:
        sv = maps if isinstance(maps, SVBRDF) else SVBRDF.load(maps)
        return sv, {"source": "maps", "material": str(maps) if not isinstance(maps, SVBRDF) else "SVBRDF object"}
    name = resolve_material_name(material)
    sv = procedural_material(name, resolution=resolution, seed=seed, sample_size_mm=device.sample_size_mm)
    return sv, {"source": "procedural", "material": name}


def _load_patterns(patterns, device, n_patterns, seed, notes) -> tuple[np.ndarray, dict]:
    if patterns is None:
        if n_patterns < 1 or n_patterns > 1024:
            raise InputError(f"the number of random patterns must be 1..1024, got {n_patterns}")
        seeds = capture_pattern_seeds(seed, n_patterns)
        notes.append(f"no patterns file given: wrote {n_patterns} seeded random 8-bit patterns "
                     f"(pattern seeds {seeds[0]}..{seeds[-1]}) to the scan's patterns.npy")
        return random_patterns(seeds, device.n_leds), {"patterns": "random", "pattern_seeds": seeds}
    if isinstance(patterns, np.ndarray):
        P = np.asarray(patterns)
        if P.ndim != 2 or P.shape[1] != device.n_leds:
            raise InputError(f"patterns must be (#, {device.n_leds}), got {P.shape}")
        if not np.all(np.isfinite(P)) or P.min() < 0 or P.max() > 1:
            raise InputError("pattern values must be finite and in [0, 1]")
        q = quantize(P)
        if np.abs(q - P).max() > 1e-3 / LEVELS:
            raise InputError("pattern values are not on the 8-bit grid (multiples of 1/255)")
        return q, {"patterns": "array"}
    return load_patterns(patterns, n_leds=device.n_leds), {"patterns": "file", "patterns_file": os.fspath(patterns)}


def _parse_exposures(exposures) -> list[float] | None:
    if exposures is None or (isinstance(exposures, str) and exposures.strip().lower() == "auto"):
        return None
    if isinstance(exposures, str):
        try:
            vals = [float(v) for v in exposures.replace(";", ",").split(",") if v.strip()]
        except ValueError:
            raise InputError(f"exposures must be 'auto' or a comma-separated list of seconds, got '{exposures}'") from None
    else:
        vals = [float(v) for v in exposures]
    if not vals or any(not (0 < v <= MAX_EXPOSURE_S) or v != v for v in vals):
        raise InputError(f"exposures must be in (0, {MAX_EXPOSURE_S:g}] seconds, got {vals}")
    return sorted(vals)


# --------------------------------------------------------------------- main
def simulate(
    output_dir,
    material: str | None = None,
    maps=None,
    device="builtin:lightstage-12288",
    patterns=None,
    n_patterns: int = 12,
    resolution: int = 1024,
    exposures="auto",
    noise: bool = True,
    fmt: str = "tiff16",
    seed: int = 0,
    camera_scale: float = 1.0,
    holdout: int = 0,
    holdout_kind: str = "uniform",
    dark: bool = False,
    sensor: SensorModel = SensorModel(),
    workers: int | None = None,
    chunk: int = DEFAULT_CHUNK,
    overwrite: bool = False,
    progress: bool = True,
) -> SimulationResult:
    """Render a simulated scan of a material and write the scan folder ``output_dir``.

    Parameters
    ----------
    output_dir : path
        The scan folder to write (atomically; an earlier simulated scan there is
        replaced, anything else is refused unless ``overwrite``; never a captured
        scan, a model or a device folder, nor a path that is, contains or lies
        inside the maps folder, the patterns file or the device file:
        :mod:`svbrdf_tool.safety`).
    material : str, optional
        Built-in procedural material (:func:`.materials.material_names`), generated
        at ``resolution`` with ``seed`` ...
    maps : path or SVBRDF, optional
        ... or an SVBRDF maps folder (docs/design.md section 4 layout).
    device : str, path or Device
        Preset (``builtin:NAME``) or device.json.
    patterns : path, (K, L) array or None
        The physical patterns; None writes ``n_patterns`` seeded random 8-bit patterns.
    resolution : int
        Texture resolution of a procedural material (texels per side) and of ``gt/``.
    exposures : "auto" or list of float
        Per-capture auto brackets (:func:`auto_bracket`) or one fixed list (s) for all.
    noise : bool
        Seeded shot and read noise (:class:`SensorModel`).
    fmt : "tiff16" or "exr"
        16-bit linear TIFF frames clipped at full scale, or float32 EXR frames (not
        clipped; with auto exposure one frame per capture at the longest exposure).
    seed : int
        Seeds the material, random patterns and the noise.
    camera_scale : float
        Scales the camera resolution (0.25 renders 16x fewer pixels); the scan then
        carries a device.json with the scaled camera.
    holdout : int
        Extra held-out validation captures under random patterns (``meta.holdout``).
    holdout_kind : "uniform" or "sparse"
        The kind of their random patterns (:func:`random_pattern`).
    dark : bool
        Add a fixed-pattern dark current and write a dark frame.
    workers : int, optional
        Rendering processes (default: the CPUs available).
    chunk : int
        Pixels per rendering chunk.
    """
    t_start = time.perf_counter()
    notes: list[str] = []
    if fmt not in FORMATS:
        raise InputError(f"unknown frame format '{fmt}'; valid formats: {', '.join(FORMATS)}")
    if not (0 < float(camera_scale) <= 4):
        raise InputError(f"camera scale must be in (0, 4], got {camera_scale}")
    if holdout < 0 or holdout > 1024:
        raise InputError(f"holdout must be 0..1024, got {holdout}")
    if holdout_kind not in PATTERN_KINDS:
        raise InputError(f"unknown pattern kind '{holdout_kind}'; valid kinds: {', '.join(PATTERN_KINDS)}")
    fixed_exposures = _parse_exposures(exposures)
    dev0 = load_device(device)
    dev = scaled_device(dev0, float(camera_scale))
    workers = default_workers() if workers is None else max(1, int(workers))

    P, pat_info = _load_patterns(patterns, dev, n_patterns, seed, notes)  # cheap checks before the material
    if material is not None and maps is None:
        resolve_material_name(material)
    inputs = [*(maps.sources if isinstance(maps, SVBRDF) else [path_input("maps folder", maps)]),
              path_input("patterns file", patterns), *device_inputs(device)]
    with atomic_output_dir(output_dir, marker="scan.json", overwrite=overwrite, inputs=inputs) as tmp:
        t0 = time.perf_counter()
        svbrdf, source = _load_material(material, maps, resolution, seed, dev)
        t_material = time.perf_counter() - t0
        hold_seeds = holdout_pattern_seeds(seed, holdout)
        P_hold = (random_patterns(hold_seeds, dev.n_leds, holdout_kind) if holdout
                  else np.zeros((0, dev.n_leds), np.float32))
        P_all = np.concatenate([P, P_hold]) if holdout else P
        K_all = P_all.shape[0]
        H, W = dev.camera.height, dev.camera.width
        timings = {"material": t_material}

        # ------------------------------------------------------------ render
        t0 = time.perf_counter()
        nbytes = K_all * H * W * 3 * 4
        stack = None
        if nbytes > IN_MEMORY_BYTES:
            stack = np.lib.format.open_memmap(tmp / ".render-stack.npy", mode="w+", dtype=np.float32,
                                              shape=(K_all, H, W, 3))
        view = render_camera(svbrdf, dev, P_all, workers=workers, chunk=chunk, progress=progress, out=stack)
        timings["render"] = time.perf_counter() - t0

        # ------------------------------------------------------------ frames
        t0 = time.perf_counter()
        (tmp / "frames").mkdir()
        ext = "tif" if fmt == "tiff16" else "exr"
        rates = [None] * K_all
        brackets = []
        clipped_everywhere = 0
        for k in range(K_all):
            rate = from_device_units(view.images[k], dev)
            rates[k] = rate if K_all * H * W * 12 <= IN_MEMORY_BYTES else None
            if fixed_exposures is not None:
                exps = list(fixed_exposures)
            else:
                exps, clips = auto_bracket(rate, view.mask)
                clipped_everywhere += int(clips and fmt == "tiff16")
                if fmt == "exr":
                    exps = [exps[-1]]
            brackets.append(exps)
        e_ref = max(max(b) for b in brackets)
        dark_rate = None
        if dark:
            drng = np.random.default_rng([int(seed), 0xDA4C])
            fixed = drng.lognormal(mean=-0.125, sigma=0.5, size=(H, W, 1)).astype(np.float32)
            dark_rate = (fixed * np.float32(sensor.dark_fraction / e_ref)).repeat(3, axis=-1)

        def write_frame(path, values):
            if fmt == "tiff16":
                write_tiff16(path, values)
            else:
                write_exr(path, values)

        captures, hold_caps = [], []
        n_frames = sum(len(b) for b in brackets)
        with Progress(n_frames, "frames", unit="frames", enabled=progress) as bar:
            for k in range(K_all):
                rate = rates[k] if rates[k] is not None else from_device_units(view.images[k], dev)
                is_hold = k >= P.shape[0]
                row = k - P.shape[0] if is_hold else k
                prefix = f"h{row:03d}" if is_hold else f"p{row:03d}"
                frames = []
                for j, e in enumerate(brackets[k]):
                    rng = np.random.default_rng([int(seed), k, j, 0xF4A3])
                    v = _frame_values(rate, e, dark_rate, sensor, rng, noise, clip=(fmt == "tiff16"))
                    rel = f"frames/{prefix}_e{j}.{ext}"
                    write_frame(tmp / rel, v)
                    frames.append({"file": rel, "exposure_s": e})
                    bar.update(1)
                cap = {"pattern": row, "frames": frames}
                if is_hold:
                    cap["pattern_seed"] = hold_seeds[row]
                    cap["pattern_kind"] = holdout_kind
                    hold_caps.append(cap)
                else:
                    captures.append(cap)
                rates[k] = None
        dark_doc = None
        if dark:
            rng = np.random.default_rng([int(seed), 0xDA4D])
            v = _frame_values(np.zeros((H, W, 3), np.float32), e_ref, dark_rate, sensor, rng, noise,
                              clip=(fmt == "tiff16"))
            rel = f"frames/dark.{ext}"
            write_frame(tmp / rel, v)
            dark_doc = {"file": rel, "exposure_s": e_ref}
        if clipped_everywhere:
            notes.append(f"{clipped_everywhere} capture(s) have pixels clipped in every frame even after "
                         f"{MAX_BRACKET} exposures")
        if stack is not None:
            del view, stack
            os.remove(tmp / ".render-stack.npy")
        timings["frames"] = time.perf_counter() - t0

        # ------------------------------------------------------- side files
        t0 = time.perf_counter()
        np.save(tmp / "patterns.npy", P)
        ref = device_reference(dev)
        if ref is None:
            dev.save(tmp / "device.json")
            ref = "device.json"
        # svbrdf.json "device": builtin:NAME, or a path relative to the maps folder (relight's default device)
        gt_dev = ref if ref.startswith("builtin:") else f"../{ref}"
        gt = replace(svbrdf, meta={**svbrdf.meta, "device": gt_dev, "device_fingerprint": dev.fingerprint,
                                   "written_by": "svbrdf-tool simulate"})
        gt.save(tmp / "gt")
        timings["ground_truth"] = time.perf_counter() - t0

        meta = {
            "simulator": {
                "tool": f"svbrdf-tool {__version__} simulate",
                **source,
                "seed": int(seed),
                "texture_resolution": int(svbrdf.resolution),
                "camera_scale": float(camera_scale),
                "camera_size": [W, H],
                "noise": bool(noise),
                "noise_model": {**asdict(sensor), "shot": "poisson", "read": "gaussian"} if noise else None,
                "format": fmt,
                "exposures": "auto" if fixed_exposures is None else fixed_exposures,
                "dark": bool(dark),
                **pat_info,
            }
        }
        if holdout:
            np.save(tmp / "holdout_patterns.npy", P_hold)
            meta["holdout"] = {
                "patterns": {"file": "holdout_patterns.npy", "sha256": patterns_sha256(P_hold)},
                "captures": hold_caps,
                "note": "validation captures, not used by reconstruction; svbrdf-tool validate --holdout K",
            }
        doc = {
            "format": "svbrdf-tool/scan",
            "version": 1,
            "device": ref,
            "device_fingerprint": dev.fingerprint,
            "patterns": {"file": "patterns.npy", "sha256": patterns_sha256(P)},
            "captures": captures,
            "sensor": sensor.to_json(),
            "ground_truth": "gt",
            "meta": meta,
        }
        if dark_doc is not None:
            doc["dark"] = dark_doc
        timings["total"] = time.perf_counter() - t_start
        meta["simulator"]["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
        validate(doc, "scan", tmp / "scan.json")
        (tmp / "scan.json").write_text(json.dumps(doc, indent=1) + "\n")

    return SimulationResult(
        scan_dir=Path(output_dir),
        n_captures=len(captures),
        n_holdout=len(hold_caps),
        n_frames=n_frames + (1 if dark else 0),
        camera_size=(W, H),
        timings_s=timings,
        notes=notes,
    )
