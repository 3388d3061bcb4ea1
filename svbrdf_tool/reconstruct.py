"""Reconstruction: scan folder -> measurements -> gated inference -> GGX fit -> SVBRDF.

The library entry point is :func:`reconstruct`; :func:`reconstruct_to_folder`
also writes the output folder of docs/design.md section 4 (maps, previews, viz,
materials, report.json) atomically.  The CLI command ``svbrdf-tool
reconstruct`` calls the latter.

Decoded lumitexels exist for one chunk of texels at a time (``chunk`` rows x 12,288 LEDs
x 4 bytes, 0.4 GB at the default 8,192, twice when pipelined).  :func:`reconstruct` holds the
measurements and returns the maps assembled whole, so its memory grows with the resolution;
:func:`reconstruct_to_folder` keeps the measurements in a file of the output's temp folder
(:data:`MEASUREMENTS_FILE`) read chunk by chunk and writes the outputs from the chunk store a
block of rows at a time (:class:`StoredMap`, :func:`write_outputs`), so that nothing of the
texture's size is held whole (:func:`memory_needed`, checked before any pixel is read).
The chunk processing lives in :mod:`svbrdf_tool.chunks`, the completed chunks in a store
(:mod:`svbrdf_tool.chunkstore`: on disk in the output's temp folder for
:func:`reconstruct_to_folder`, so that ``resume`` continues an interrupted run), the
report in :mod:`svbrdf_tool.report`.

Thread safety: one call per thread is safe; each call opens its own inference
session and process pool.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from . import capture
from ._heap import heap_bound, trim_heap
from .capture.ingest import MeasurementFile, physical_memory_bytes
from .chunks import TEXEL_BYTES, TEXEL_FIELDS, ChunkProcessor, ChunkTotals, aligned_chunk, chunk_slices
from .blockwise import GridRows
from .chunkstore import DiskStore, MemoryStore, measurements_digest, remove_store, run_identity, runtime_identity
from .dist import run_chunks
from .errors import InputError, OutputError
from .fitting import FitConfig, shutdown_idle_pool
from .inference import load_model
from .io.images import RowImage
from .outdir import atomic_output_dir, write_json
from .outputs.gltf import write_gltf
from .outputs.report_html import ground_truth_dir, write_report_html
from .outputs.textures import DEFAULT_TEXTURE_SIZE, material_factor, reduced
from .outputs.usd import write_usd
from .physics import Rig
from .progress import Progress
from .report import ReconstructedSVBRDF, build_report
from .safety import path_input, scan_folder
from .svbrdf import SVBRDF
from .viz import write_gating_pictures, write_residual_picture

__all__ = ["FIT_PRESETS", "ReconstructConfig", "Reconstruction", "StoredMap", "default_model_dir", "reconstruct",
           "reconstruct_to_folder", "reconstruction_inputs", "resolve_config", "run", "stored_maps", "write_outputs"]

DEFAULT_MODEL_ENV = "SVBRDF_TOOL_MODEL"


def default_model_dir() -> Path:
    """The model used when none is given (docs/conventions.md, "Default model").

    ``$SVBRDF_TOOL_MODEL`` when set; else the copy a wheel installs with the package
    (``svbrdf_tool/models/default``, package data); else a source checkout's
    ``models/default``.  Raises :class:`InputError` naming ``--model`` when neither exists.
    """
    env = os.environ.get(DEFAULT_MODEL_ENV)
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent
    for candidate in (here / "models" / "default", here.parent / "models" / "default"):
        if (candidate / "card.json").is_file():
            return candidate
    raise InputError(f"no default model: pass --model DIR or set ${DEFAULT_MODEL_ENV} (neither {here / 'models' / 'default'} "
                     f"nor a source checkout's models/default exists)")


FIT_PRESETS = {"default": FitConfig, "accurate": FitConfig.accurate}
"""The fit presets ``reconstruct --fit`` names (:class:`~svbrdf_tool.fitting.FitConfig` and its
``accurate`` preset, docs/fitting.md)."""


@dataclass(frozen=True)
class ReconstructConfig:
    """Settings of one reconstruction (recorded in report.json); the CLI's defaults are these fields' defaults."""

    resolution: int = 1024
    """Texture resolution R (texels per side)."""
    chunk: int = 8192
    """Texels per inference/fitting chunk (a multiple of :data:`~svbrdf_tool.chunks.CHUNK_QUANTUM`); bounds the decoded lumitexels'
    memory (2 x chunk x LEDs x 4 bytes), not the rest (:func:`memory_needed`)."""
    workers: int = 2
    """Fitting processes (one thread each)."""
    threads: int = 2
    """ONNX Runtime intra-op threads."""
    sparse: bool = True
    """Decode the specular lumitexel only on the LEDs a restricted fit reads (:mod:`.inference.sparse`)."""
    refine: bool = False
    """Refine each texel against its own measurements after the lumitexel fit (:mod:`.fitting.refine`)."""
    pipelined: bool = True
    """One chunk's fit overlaps the next chunk's inference (local executor, ``workers > 1``;
    :meth:`ChunkProcessor.pipelined`).  The report's ``inference`` and ``fitting`` timings are
    then sums of overlapping stage times and may add up to more than ``total``."""
    fit: FitConfig = field(default_factory=FitConfig)
    """The GGX fit's settings; its LED candidates follow ``sparse`` and its refinement ``refine``."""

    def report(self) -> dict:
        """JSON-ready, as report.json records it."""
        return asdict(self)

    def map_settings(self) -> dict:
        """The settings the maps depend on (not ``workers``, ``threads`` nor ``pipelined``: tested), JSON-ready."""
        return {k: v for k, v in self.report().items() if k not in ("workers", "threads", "pipelined")}


def resolve_config(config: ReconstructConfig | None = None, **settings) -> ReconstructConfig:
    """``config`` (default :class:`ReconstructConfig`) with ``settings`` replaced, checked and normalised.

    An unknown setting is a ``TypeError`` (a programming error); a bad value a one-line
    :class:`InputError`.  ``chunk`` is rounded to a multiple of :data:`~svbrdf_tool.chunks.CHUNK_QUANTUM`.
    """
    unknown = sorted(set(settings) - {f.name for f in fields(ReconstructConfig)})
    if unknown:
        raise TypeError(f"unknown reconstruction settings: {', '.join(unknown)}")
    cfg = replace(config if config is not None else ReconstructConfig(), **settings)
    r = cfg.resolution
    if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or not 8 <= r <= 8192:
        raise InputError(f"resolution must be an integer in [8, 8192], got {r}")
    if cfg.chunk < 1 or cfg.workers < 1 or cfg.threads < 1:
        raise InputError("chunk, workers and threads must be >= 1")
    if not isinstance(cfg.fit, FitConfig):
        raise InputError(f"fit must be a FitConfig, got {type(cfg.fit).__name__}")
    return replace(cfg, resolution=int(r), chunk=aligned_chunk(cfg.chunk), workers=int(cfg.workers),
                   threads=int(cfg.threads), sparse=bool(cfg.sparse), refine=bool(cfg.refine))


@dataclass
class Timer:
    stages: dict = field(default_factory=dict)

    def add(self, name: str, seconds: float) -> None:
        self.stages[name] = round(self.stages.get(name, 0.0) + seconds, 4)


def _check_model_memory(net, device) -> None:
    """Refuse a model whose expert count would need more memory than this machine has.

    The gating pictures sum lumitexels per expert: ``n_experts x n_leds`` float64, kept
    twice (the running sum and one chunk's); refused before anything is allocated.
    """
    n_experts = int(net.card.get("n_experts", 1))
    need = 2 * 8 * n_experts * int(device.n_leds)
    have = physical_memory_bytes()
    if have is not None and need > have // 2:
        raise InputError(
            f"n_experts {n_experts} x {device.n_leds} LEDs would need {need / 2**30:.1f} GiB for the per-expert "
            f"lumitexel sums, more than half of this machine's {have / 2**30:.1f} GiB", Path(net.path) / "card.json")


MEMORY_BASE_BYTES = 2000 << 20
"""Peak memory of a reconstruction besides what grows with the texels: the model, the two specular buffers of
the pipelined chunks (2 x 8,192 x 12,288 float32), the fitting workers (docs/performance.md)."""
HEAP_HEADROOM_BYTES = 1792 << 20
"""What the chunks may add to the resident set the run holds when they start (measured after a trim,
:func:`svbrdf_tool._heap.heap_bound`: 245 MiB at 4096², 901 before it) before the heap's free pages are given
back (:func:`svbrdf_tool._heap.trim_heap`, checked after each chunk): about what a 1024² run's chunks add (its
main process peaks at 2.05-2.07 GB), and a bound on a long run's heap fragmentation (a 4096² run grew 2.37 ->
2.84 GB over 50 minutes without it; docs/performance.md)."""
MEMORY_BYTES_PER_TEXEL = 110
"""With the measurements in memory (:func:`reconstruct`): peak memory per texel besides them (12 bytes per
pattern): the texel positions, the masks and the maps assembled after the measurements are freed; with the
measurements 254 bytes at 12 patterns, against 248 measured between 1024² and 4096² when every
reconstruction held them (docs/performance.md, "Resolution and memory")."""
FOLDER_BYTES_PER_TEXEL = 2
"""With the measurements in a file and the outputs written from the chunk store (:func:`reconstruct_to_folder`):
what a run holds per texel from ingest to the end, the valid and the saturated texels' masks (1 byte each); the
chunks, the store's reads and the outputs' blocks of rows are bounded by the chunk and block sizes."""
OUTPUT_BASE_BYTES = 420 << 20
"""What the main process of a folder run holds when its output stage starts, the fit's pool ended
(:func:`~svbrdf_tool.fitting.shutdown_idle_pool`): 417 MB measured at 128² (docs/performance.md)."""
MATERIAL_BYTES_PER_TEXTURE_TEXEL = 140
"""The output stage's memory per texel of the material textures (at most
:data:`~svbrdf_tool.outputs.textures.DEFAULT_TEXTURE_SIZE` per side by default): the maps reduced to that size
(float32), the integer textures they are encoded into a block of rows at a time and the PNG writers' buffers;
(757 - 200 - 16) MiB over 2048² texels (135 bytes) measured at 4096² by ``benchmarks/bench_io.py`` (a 200 MB
process of its own, 16 MB of masks; 808 MiB at 8192², the masks 48 MiB more)."""


def memory_needed(resolution: int, n_patterns: int, in_memory: bool = True,
                  texture_size: int | None = DEFAULT_TEXTURE_SIZE) -> int:
    """Bytes of memory a reconstruction at ``resolution`` with ``n_patterns`` patterns needs at its peak, about.

    ``in_memory``: the measurements held in memory (:func:`reconstruct`), whose peak grows with
    them and with the maps it returns; else in a file and the outputs written from the chunk store
    (:func:`reconstruct_to_folder`): the peak is that of the chunks or of the output stage, whichever is
    higher, and beyond them 2 bytes per texel.  The output stage holds the maps reduced to the material
    textures' size (``texture_size`` per side, None: the maps' own; 0: no materials).

    >>> round(memory_needed(1024, 12) / 2**30, 1), round(memory_needed(4096, 12) / 2**30, 1)
    (2.2, 5.9)
    >>> [round(memory_needed(r, 12, in_memory=False) / 2**30, 2) for r in (1024, 2048, 4096, 8192)]
    [1.96, 1.96, 1.98, 2.08]
    """
    R = int(resolution)
    if in_memory:
        return MEMORY_BASE_BYTES + R ** 2 * (12 * int(n_patterns) + MEMORY_BYTES_PER_TEXEL)
    textures = reduced_size(R, texture_size) ** 2 if texture_size != 0 else 0
    outputs = OUTPUT_BASE_BYTES + textures * MATERIAL_BYTES_PER_TEXTURE_TEXEL
    return max(MEMORY_BASE_BYTES, outputs) + R ** 2 * FOLDER_BYTES_PER_TEXEL


def counted_texture_size(materials: bool, texture_size: int | None) -> int | None:
    """The material textures' size :func:`memory_needed` counts for a run: ``texture_size``, 0 without materials."""
    return texture_size if materials else 0


def _check_run_memory(resolution: int, scan, in_memory: bool = True,
                      texture_size: int | None = DEFAULT_TEXTURE_SIZE) -> None:
    """Refuse, before any pixel is read, a resolution whose maps would not fit in this machine's memory (a run
    that would otherwise die after hours of work)."""
    need = memory_needed(resolution, scan.n_patterns, in_memory, texture_size)
    have = physical_memory_bytes()
    if have is not None and need > have:
        hint = "use a lower resolution" if in_memory or texture_size == 0 else "use a lower resolution or --texture-size"
        raise InputError(
            f"a {resolution}x{resolution} reconstruction needs about {need / 2**30:.1f} GiB of memory, more than "
            f"this machine's {have / 2**30:.1f} GiB; {hint}", scan.manifest_path)


MAP_DEFAULTS = {"normal": (0.0, 0.0, 1.0), "tangent": (1.0, 0.0, 0.0), "roughness": (0.5, 0.5)}
"""Values of the texels outside the mask (every other quantity is 0 there)."""


class StoredMap(RowImage):
    """One quantity of a chunk store laid out on the texel grid: (R, R, width), or (R, R) for width 1, read a block
    of rows at a time.

    ``m[r0:r1]`` reads the valid texels of those rows from ``store`` (``store.read``: valid texels in
    row-major order, :class:`~svbrdf_tool.blockwise.GridRows`) and gives the rows with
    :data:`MAP_DEFAULTS` (or 0) outside the mask; ``np.asarray(m)`` reads the whole map.  Nothing is
    held but the grid's row counts, so maps of any resolution are written from the store
    (:meth:`svbrdf_tool.svbrdf.SVBRDF.save`) without being assembled.
    """

    def __init__(self, store, field, grid: GridRows):
        super().__init__((grid.height, grid.width) + ((field.width,) if field.width > 1 else ()), self._rows)
        self._store, self._field, self._grid = store, field, grid
        self.dtype = np.dtype(field.dtype)
        self._default = np.asarray(MAP_DEFAULTS.get(field.name, 0), self.dtype)

    def _rows(self, rows: slice) -> np.ndarray:
        n = rows.stop - rows.start
        start, stop = self._grid.span(rows.start, rows.stop)
        values = self._store.read(self._field.name, start, stop)
        if stop - start == n * self.shape[1]:  # every texel of these rows valid: the store's values are the rows
            return values.reshape((n,) + self.shape[1:])
        out = np.empty((n * self.shape[1], self._field.width), self.dtype)
        out[:] = self._default
        out[self._grid.mask[rows].reshape(-1)] = values
        return out.reshape((n,) + self.shape[1:])


def stored_maps(store, mask: np.ndarray) -> dict:
    """:class:`StoredMap` of every quantity of ``store`` (:data:`~svbrdf_tool.chunks.TEXEL_FIELDS` names) whose valid
    texels are those of ``mask``."""
    grid = GridRows(mask)
    return {f.name: StoredMap(store, f, grid) for f in TEXEL_FIELDS}


@dataclass(eq=False)
class Reconstruction:
    """What :func:`run` gives: the maps (``svbrdf``, its ``meta`` holding the report), the report, and the
    chunk sums the gating pictures are drawn from."""

    svbrdf: SVBRDF
    report: dict
    device: object
    totals: ChunkTotals
    n_experts: int


def reconstruct(scan_dir, model=None, config: ReconstructConfig | None = None, *, patterns=None,
                progress: bool = True, executor: str = "local", address: str | None = None, **settings) -> SVBRDF:
    """Reconstruct the SVBRDF of a scan folder.

    Parameters
    ----------
    scan_dir : path
        A scan folder (``scan.json``, frames; docs/design.md section 4).
    model : path or None
        A model package folder (``model.onnx`` + ``card.json``); default
        :func:`default_model_dir`.  Its device fingerprint and patterns hash must
        match the scan's.
    config : ReconstructConfig or None
        The settings (default ``ReconstructConfig()``); keyword ``settings`` (its field
        names: ``resolution``, ``chunk``, ``workers``, ``threads``, ``sparse``, ``refine``,
        ``fit``) replace single fields.  ``chunk`` is rounded down to a multiple of
        :data:`~svbrdf_tool.chunks.CHUNK_QUANTUM`.  The maps do not depend on ``chunk``, ``workers``,
        ``threads`` nor ``executor`` (byte-identical).  ``sparse`` decodes the network's
        specular lumitexel only on the LEDs that a fit with restricted spread candidates
        reads (:mod:`svbrdf_tool.inference.sparse`: 1.9-2.8x faster inference at 1024² on
        lightstage-12288, the same accuracy within the run-to-run spread,
        docs/performance.md); ``refine`` refines normal, tangent, roughness and RGB albedos
        of each texel against its own measurements after the lumitexel fit
        (:mod:`svbrdf_tool.fitting.refine`, docs/fitting.md).  Either way
        ``maps/residual.exr`` holds the relative measurement residual before (R) and
        after (G) it.
    patterns : path or None
        A patterns ``.npy`` whose hash must match the scan's and the model's.
    executor : "local" or "ray"
        ``ray`` processes the chunks on Ray actors (:mod:`svbrdf_tool.dist`),
        connecting to ``address`` or starting a local instance.

    Returns
    -------
    SVBRDF
        Maps at ``resolution``; ``expert``/``gate`` set; ``meta`` holds a report.
    """
    return run(scan_dir, model, config, patterns=patterns, progress=progress, executor=executor, address=address,
               **settings).svbrdf


def run(scan_dir, model=None, config: ReconstructConfig | None = None, *, patterns=None, progress: bool = True,
        executor: str = "local", address: str | None = None, store_dir=None, resume: bool = False,
        scratch_dir=None, **settings) -> Reconstruction:
    """:func:`reconstruct`, keeping the completed chunks in ``store_dir`` when given (:mod:`svbrdf_tool.chunkstore`).

    With ``resume``, the chunks an earlier run of the same inputs and settings left in
    ``store_dir`` are taken over and the run goes on from the next one; the maps are the
    same bytes as an uninterrupted run's.  Chunks of other inputs or settings are removed
    and the run starts from the first chunk (report.json says why, under ``warnings``).
    With ``store_dir`` the maps are read from it a block of rows at a time (:class:`StoredMap`, valid while
    it exists), not arrays; the report's statistics are read from the store either way.

    With ``scratch_dir``, the ingested measurements go to a file there (:data:`MEASUREMENTS_FILE`,
    :class:`~svbrdf_tool.capture.ingest.MeasurementFile`) instead of memory, read chunk by chunk
    and removed when the chunks are done (memory: :func:`memory_needed`); a run that fails leaves it
    to the caller (:func:`reconstruct_to_folder` removes the temp folder it is in).
    """
    cfg = resolve_config(config, **settings)
    if executor not in ("local", "ray"):
        raise InputError(f"unknown executor '{executor}'; valid executors: local, ray")
    cfg = replace(cfg, pipelined=executor == "local" and cfg.workers > 1)
    timer = Timer()
    t_all = time.perf_counter()

    model_dir = Path(model) if model is not None else default_model_dir()
    t0 = time.perf_counter()
    # the local executor overlaps inference with a fit pool when workers > 1: ONNX Runtime's idle threads must not spin
    net = load_model(model_dir, threads=cfg.threads, spinning=not cfg.pipelined)
    timer.add("load_model", time.perf_counter() - t0)

    t0 = time.perf_counter()
    scan = capture.load_scan(scan_dir, patterns=patterns)  # headers only: cheap
    net.check(scan.device, scan.patterns_sha256, source=Path(scan_dir))  # refuse a mismatch before reading pixels
    _check_model_memory(net, scan.device)
    # with scratch_dir the caller writes the outputs and checks their memory (reconstruct_to_folder)
    _check_run_memory(cfg.resolution, scan, in_memory=scratch_dir is None, texture_size=0)
    meas = capture.ingest(scan, resolution=cfg.resolution, progress=progress,
                          out=None if scratch_dir is None else Path(scratch_dir) / MEASUREMENTS_FILE)
    timer.add("ingest", time.perf_counter() - t0)
    device = meas.device

    R = cfg.resolution
    mask = np.asarray(meas.mask, bool)
    grid = GridRows(mask)  # the valid texels' rows of the grid (no index array of every valid texel)
    full_grid = meas.rgb.shape[0] == R * R
    rows_of = (lambda sl: grid.texels(sl.start, sl.stop)) if full_grid else (lambda sl: sl)  # full grid: valid rows
    n_valid = grid.n_valid
    if n_valid == 0:
        raise InputError("no texel of the sample is seen by the camera", Path(scan_dir) / "scan.json")

    rig = Rig.from_device(device)
    patterns_arr = np.asarray(meas.patterns, np.float32)
    n_experts = int(net.card.get("n_experts", 1))
    warnings = list(meas.warnings)

    if store_dir is None:
        store = MemoryStore(n_valid, n_experts, device.n_leds)
    else:
        identity = run_identity(measurements_sha256=measurements_digest(meas.rgb, mask),
                                model_sha256=net.card["onnx"]["sha256"], device_fingerprint=device.fingerprint,
                                patterns_sha256=meas.patterns_sha256, settings=cfg.map_settings(), n_valid=n_valid,
                                chunk=cfg.chunk, runtime=runtime_identity(net.providers, executor))
        if not resume:
            remove_store(store_dir)
        store, note = DiskStore.open(store_dir, identity, n_valid, n_experts, device.n_leds)
        if note:
            warnings.append(note)

    slices = chunk_slices(n_valid, cfg.chunk)
    todo = slices[store.done:]

    def chunk_inputs(sl):
        """``(gray, positions_mm, rgb)`` of one chunk, gathered when it is due (no copy of every valid texel)."""
        rows = rows_of(sl)
        rgb = meas.rgb[rows]
        return rgb.mean(axis=-1), meas.positions_mm[rows], rgb

    chunks = (chunk_inputs(sl) for sl in todo)
    if executor == "local":
        processor = ChunkProcessor(net, rig, patterns_arr, n_experts, workers=cfg.workers,
                                   led_intensity_rgb=device.led_intensity, sparse=cfg.sparse, refine=cfg.refine,
                                   fit_config=cfg.fit)
        results = processor.pipelined(chunks)
    else:
        results = run_chunks(model_dir, device, patterns_arr, n_experts, chunks, address=address, threads=1,
                             sparse=cfg.sparse, refine=cfg.refine, fit_config=cfg.fit)
    first = store.done
    bound = heap_bound(HEAP_HEADROOM_BYTES)
    try:
        with Progress(n_valid, "reconstruct", unit="texels", enabled=progress) as bar, contextlib.closing(results):
            bar.update(sum(sl.stop - sl.start for sl in slices[:first]))
            for i, (sl, res) in enumerate(zip(todo, results), start=first):
                store.write(i, sl.start, res)
                trim_heap(bound)  # the heap's holes, left by chunks of other sizes, go back to the system
                bar.update(sl.stop - sl.start)
    finally:
        store.close()
    if isinstance(meas.rgb, MeasurementFile):
        meas.rgb.remove()  # all fitted: the file goes before the outputs are written (disk_needed counts on it)
    meas.rgb = None  # the measurements' memory goes before the maps are assembled
    totals = store.totals
    for k, v in totals.timings.items():  # every chunk's, the taken-over ones' included
        timer.add(k, v)

    t0 = time.perf_counter()
    stored = stored_maps(store, mask)
    # the library's maps are assembled, one quantity at a time; a folder run's are read from its store when written
    maps = (lambda name: np.asarray(stored[name])) if store_dir is None else stored.__getitem__
    svbrdf = ReconstructedSVBRDF(
        diffuse_albedo=maps("rho_d"),
        specular_albedo=maps("rho_s"),
        normal=maps("normal"),
        tangent=maps("tangent"),
        roughness=maps("roughness"),
        mask=mask,
        expert=maps("expert"),
        gate=maps("gate"),
        sample_size_mm=np.asarray(device.sample_size_mm, float),
        residual=maps("residual"),
        sources=tuple(reconstruction_inputs(scan_dir, model_dir, patterns)),
    )
    timer.add("assemble", time.perf_counter() - t0)
    timer.add("total", time.perf_counter() - t_all)
    report = build_report(scan_dir=scan_dir, device=device, meas=meas, net=net, model_dir=model_dir,
                          config=cfg.report(), timings=timer.stages, totals=totals, store=store, n_valid=n_valid,
                          resolution=R, warnings=warnings,
                          resume={"chunks_taken_over": first, "chunks": len(slices)} if first else None)
    svbrdf.meta = {"report": report}
    return Reconstruction(svbrdf=svbrdf, report=report, device=device, totals=totals, n_experts=n_experts)


def reconstruction_inputs(scan_dir, model=None, patterns=None) -> list[tuple[str, str]]:
    """``(label, path)`` of what a reconstruction reads: the output must stay clear of them (:mod:`.safety`).

    ``scan_dir`` is one scan or a list of them (a batch).  A scan's frames, device file
    and patterns file lie inside its folder (scan paths that resolve outside it are
    refused when the scan is read).
    """
    scans = scan_dir if isinstance(scan_dir, (list, tuple)) else [scan_dir]
    model_dir = os.fspath(model) if model is not None else os.fspath(default_model_dir())
    return [("scan folder", scan_folder(s)) for s in scans] + [("model package", model_dir),
                                                               path_input("patterns file", patterns)]


MEASUREMENTS_FILE = "measurements.f32"
"""The file in the output's temp folder that holds the ingested measurements while the chunks run
(:func:`run` with ``scratch_dir``); removed before anything else is written, never part of the output."""

CHUNKS_DIR = "chunks"
"""The subfolder of the output's temp folder that holds the completed chunks (:mod:`svbrdf_tool.chunkstore`);
kept for ``resume`` when a run is interrupted (:mod:`svbrdf_tool.outdir`), never part of the output."""

OUTPUT_BYTES_PER_TEXEL = 166
"""An upper bound of the output folder's bytes per texel: the EXR maps uncompressed (20 float32 channels,
80 bytes), the mask and previews (16), the glTF/USD textures (at most 64 at the texture size of the maps),
the full-resolution expert and residual pictures of ``viz/`` (6)."""
FIXED_OUTPUT_BYTES = 256 << 10
"""Besides the per-texel figure: report.json, svbrdf.json, report.html, the gating pictures' legends and the
file system's own use (a 16² output without materials is about 150 kB)."""


def _viewer_bytes() -> int:
    """The 3D view's files the page copies beside a reconstruction with materials (three.js, ~0.8 MB)."""
    folder = Path(__file__).resolve().parent / "outputs" / "viewer"
    return sum(p.stat().st_size for p in folder.iterdir() if p.is_file())


def disk_needed(resolution: int, materials: bool = True, n_patterns: int = 0) -> int:
    """Bytes of temporary and output space a reconstruction at ``resolution`` needs at most, before it starts.

    The chunk store of every texel throughout, and first the measurements file of ``n_patterns``
    patterns (12 bytes each per texel, removed when the chunks are done), then the output
    folder (uncompressed): whichever of the two is larger.

    >>> round(disk_needed(1024, n_patterns=12) / 2**20), round(disk_needed(8192, n_patterns=12) / 2**30, 1)
    (243, 15.1)
    """
    output = OUTPUT_BYTES_PER_TEXEL - (0 if materials else 64)
    per_texel = TEXEL_BYTES + max(output, 12 * int(n_patterns))
    return int(resolution) ** 2 * per_texel + FIXED_OUTPUT_BYTES + (_viewer_bytes() if materials else 0)


def check_disk(folder: Path, resolution: int, materials: bool = True, held: int = 0, n_patterns: int = 0) -> None:
    """Refuse (one-line :class:`~svbrdf_tool.errors.OutputError`) when the file system of ``folder`` has less free
    space than :func:`disk_needed` less ``held`` bytes already there (the chunks a resumed run takes over)."""
    try:
        st = os.statvfs(folder)
    except OSError:
        return  # no figure to check against: the writes themselves report a full disk
    free = st.f_bavail * st.f_frsize
    need = max(disk_needed(resolution, materials, n_patterns) - held, 0)
    if need > free:
        raise OutputError(f"no space left on device: a {resolution}x{resolution} reconstruction needs up to {need / 2**30:.2f} GiB of "
                          f"temporary and output space here, the file system has {free / 2**30:.2f} GiB free; "
                          f"free some space or choose another output folder", folder.parent)


def _tree_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in Path(folder).rglob("*") if p.is_file()) if Path(folder).is_dir() else 0


def reconstruct_to_folder(scan_dir, out_dir, model=None, config: ReconstructConfig | None = None, *,
                          materials: bool = True, overwrite: bool = False, resume: bool = False,
                          texture_size: int | None = DEFAULT_TEXTURE_SIZE, **kwargs) -> Path:
    """Run :func:`reconstruct` and write the whole output folder atomically.

    Writes ``maps/``, ``previews/``, ``viz/`` (gating pictures), ``material.gltf``
    (+ textures) and ``material.usda`` when ``materials``, ``report.json`` and the page
    ``report.html`` (+ ``report/``, :mod:`svbrdf_tool.outputs.report_html`).
    Returns the output folder.  ``out_dir`` must not be, contain or lie inside the
    scan, the model or the patterns file, and ``overwrite`` never replaces a scan,
    model or device folder (:mod:`svbrdf_tool.safety`).

    The disk space the run needs (:func:`disk_needed`) is checked before any work.  The
    completed chunks are kept in the temp folder (:data:`CHUNKS_DIR`); a run that is
    interrupted (Ctrl-C, SIGTERM, killed) leaves them for the next call with ``resume``,
    which continues from them: the same maps, byte for byte, as an uninterrupted run.
    The outputs are written from the chunk store a block of rows at a time (:func:`write_outputs`).
    The glTF/USD textures have at most ``texture_size`` texels per side (:func:`write_materials`).
    ``kwargs`` are :func:`reconstruct`'s (``patterns``, ``progress``, ``executor``,
    ``address`` and :class:`ReconstructConfig` fields).
    """
    inputs = reconstruction_inputs(scan_dir, model, kwargs.get("patterns"))
    run_kwargs = {k: kwargs.pop(k) for k in ("patterns", "progress", "executor", "address") if k in kwargs}
    cfg = resolve_config(config, **kwargs)
    with atomic_output_dir(out_dir, overwrite=overwrite, inputs=inputs, keep=CHUNKS_DIR, resume=resume) as tmp:
        store_dir = tmp / CHUNKS_DIR
        scan = capture.load_scan(scan_dir, patterns=run_kwargs.get("patterns"))  # headers only
        _check_run_memory(cfg.resolution, scan, in_memory=False,
                          texture_size=counted_texture_size(materials, texture_size))
        check_disk(tmp, cfg.resolution, materials, held=_tree_bytes(store_dir), n_patterns=scan.n_patterns)
        rec = run(scan_dir, model, cfg, store_dir=store_dir, resume=resume, scratch_dir=tmp, **run_kwargs)
        shutdown_idle_pool()  # the fit is done: its workers and shared memory (0.4 GB) go before the outputs
        write_outputs(tmp, rec, scan_dir, materials=materials, texture_size=texture_size)
        report = rec.report
        # the chunks stay until the final rename (a Ctrl-C here keeps them), and are no part of the output
        report["outputs"] = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*")
                                   if p.is_file() and p.relative_to(tmp).parts[0] != CHUNKS_DIR) + ["report.json"]
        write_json(tmp / "report.json", report)
    return Path(out_dir)


def write_outputs(directory: Path, rec: Reconstruction, scan_dir, materials: bool = True,
                  texture_size: int | None = DEFAULT_TEXTURE_SIZE) -> None:
    """Everything of a reconstruction folder but ``report.json`` into ``directory``: the maps folder (maps,
    previews, ``svbrdf.json``), ``viz/``, the materials when ``materials``, ``report.html``; each step's seconds
    go to ``rec.report["timings_s"]``.

    The maps, previews and pictures are written a block of rows at a time, from ``rec.svbrdf`` as it is:
    maps read from a chunk store (:class:`StoredMap`) are never held whole.  The materials and the
    page's comparison with a ground truth work on the maps reduced to the material textures' size
    (at most ``texture_size`` texels per side, :func:`~svbrdf_tool.outputs.textures.reduced`), held
    in memory.
    """
    directory = Path(directory)
    svbrdf, report = rec.svbrdf, rec.report
    svbrdf.meta = {"device_fingerprint": report["inputs"]["device_fingerprint"], "source": "reconstruct"}
    t0 = time.perf_counter()
    svbrdf.save(directory)
    report["timings_s"]["write_maps"] = round(time.perf_counter() - t0, 4)
    t0 = time.perf_counter()
    t = rec.totals
    write_gating_pictures(directory / "viz", rec.device, svbrdf.expert, svbrdf.gate, svbrdf.mask, rec.n_experts,
                          t.lum_sum, t.counts, t.lum_counts)
    write_residual_picture(directory / "viz" / "residual.png", svbrdf.residual, svbrdf.mask)
    report["timings_s"]["write_viz"] = round(time.perf_counter() - t0, 4)
    small = None
    if materials or ground_truth_dir(scan_dir) is not None:
        t0 = time.perf_counter()
        small = replace(reduced(svbrdf, texture_size), expert=None, gate=None, residual=None).in_memory()
        report["timings_s"]["reduce_maps"] = round(time.perf_counter() - t0, 4)
    if materials:
        t0 = time.perf_counter()
        report["materials"] = write_materials(small, directory, texture_size)
        report["material_texture_size"] = reduced_size(svbrdf.resolution, texture_size)
        report["timings_s"]["write_materials"] = round(time.perf_counter() - t0, 4)
    t0 = time.perf_counter()
    write_report_html(directory, report, svbrdf=small, scan_dir=scan_dir, pending=("report.json",))
    report["timings_s"]["write_report_html"] = round(time.perf_counter() - t0, 4)


def reduced_size(resolution: int, texture_size: int | None) -> int:
    """Texels per side of the material textures of maps at ``resolution``."""
    return -(-int(resolution) // material_factor(resolution, texture_size))


def write_materials(svbrdf: SVBRDF, directory: Path, texture_size: int | None = DEFAULT_TEXTURE_SIZE) -> list[str]:
    """glTF and USD materials of ``svbrdf`` into ``directory``; returns the files written.

    Their textures have at most ``texture_size`` texels per side (None: the maps' resolution;
    :func:`svbrdf_tool.outputs.textures.reduced`); the maps folder keeps the full resolution.
    """
    svbrdf = reduced(svbrdf, texture_size)
    written = []
    written.append(str(write_gltf(svbrdf, Path(directory) / "material.gltf")))
    written.append(str(write_usd(svbrdf, Path(directory) / "material.usda")))
    return [os.path.relpath(w, directory) for w in written]
