"""Reconstruction: scan folder -> measurements -> gated inference -> GGX fit -> SVBRDF.

The library entry point is :func:`reconstruct`; :func:`reconstruct_to_folder`
also writes the output folder of docs/design.md section 4 (maps, previews, viz,
materials, report.json) atomically.  The CLI command ``svbrdf-tool
reconstruct`` calls the latter.

Memory is bounded by the chunk: decoded lumitexels exist for one chunk of
texels at a time (``chunk`` rows x 12,288 LEDs x 4 bytes, 0.4 GB at the default 8,192), the
fitted parameters for all texels (a few floats each).

Thread safety: one call per thread is safe; each call opens its own inference
session and process pool.
"""

from __future__ import annotations

import contextlib
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._version import __version__
from .errors import InputError
from .svbrdf import SVBRDF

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


@dataclass(frozen=True)
class ReconstructConfig:
    """Settings of one reconstruction (recorded in report.json)."""

    resolution: int = 1024
    """Texture resolution R (texels per side)."""
    chunk: int = 8192
    """Texels per inference/fitting chunk (a multiple of :data:`CHUNK_QUANTUM`); bounds memory."""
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


@dataclass
class Timer:
    stages: dict = field(default_factory=dict)

    def add(self, name: str, seconds: float) -> None:
        self.stages[name] = round(self.stages.get(name, 0.0) + seconds, 4)


CHUNK_QUANTUM = 256
"""Chunks of texels start at multiples of this many valid texels (the fitting's own chunk,
``FitConfig.chunk``, a multiple of its albedo block of 8).  BLAS and ONNX Runtime pick
kernels by batch size, and a remainder block of a few rows can round differently in the
last bit, which the fit can amplify; aligned chunks give every texel the same batches
whatever ``chunk``, ``workers``, ``threads`` or the executor, so the maps are
byte-identical (tests/production/test_determinism.py)."""


def aligned_chunk(chunk: int) -> int:
    """``chunk`` rounded down to a multiple of :data:`CHUNK_QUANTUM` (at least one quantum).

    >>> aligned_chunk(16384), aligned_chunk(1000), aligned_chunk(7)
    (16384, 768, 256)
    """
    return max(CHUNK_QUANTUM, int(chunk) // CHUNK_QUANTUM * CHUNK_QUANTUM)


def _check_model_memory(net, device) -> None:
    """Refuse a model whose expert count would need more memory than this machine has.

    The gating pictures sum lumitexels per expert: ``n_experts x n_leds`` float64, kept
    twice (the running sum and one chunk's); refused before anything is allocated.
    """
    from .capture.ingest import physical_memory_bytes

    n_experts = int(net.card.get("n_experts", 1))
    need = 2 * 8 * n_experts * int(device.n_leds)
    have = physical_memory_bytes()
    if have is not None and need > have // 2:
        raise InputError(
            f"n_experts {n_experts} x {device.n_leds} LEDs would need {need / 2**30:.1f} GiB for the per-expert "
            f"lumitexel sums, more than half of this machine's {have / 2**30:.1f} GiB", Path(net.path) / "card.json")


def _neutral_maps(R: int):
    n = np.zeros((R * R, 3), np.float32)
    n[:, 2] = 1
    t = np.zeros((R * R, 3), np.float32)
    t[:, 0] = 1
    return n, t


MAX_NORMAL_ANGLE_DEG = 80.0


def limit_normals(normal, tangent, max_angle_deg: float = MAX_NORMAL_ANGLE_DEG):
    """Tilt normals more than ``max_angle_deg`` from +z back to that angle (same azimuth).

    A near-planar sample seen from above has no texel facing away from the
    camera side; such fits come from lumitexels without usable signal.  The
    tangent is re-orthogonalised.  Returns ``(normal, tangent, count)``.
    """
    n = np.asarray(normal, np.float32).copy()
    t = np.asarray(tangent, np.float32).copy()
    cz = np.cos(np.radians(max_angle_deg))
    bad = n[:, 2] < cz
    if bad.any():
        xy = n[bad, :2]
        r = np.linalg.norm(xy, axis=1, keepdims=True)
        xy = np.where(r > 1e-6, xy / np.maximum(r, 1e-12), np.array([1.0, 0.0], np.float32))
        sz = np.sqrt(1 - cz * cz)
        n[bad] = np.concatenate([xy * sz, np.full((bad.sum(), 1), cz, np.float32)], axis=1)
        tb = t[bad] - np.sum(t[bad] * n[bad], axis=1, keepdims=True) * n[bad]
        norm = np.linalg.norm(tb, axis=1, keepdims=True)
        fallback = np.cross(n[bad], np.array([0.0, 1.0, 0.0], np.float32))
        tb = np.where(norm > 1e-6, tb / np.maximum(norm, 1e-12), fallback / np.linalg.norm(fallback, axis=1, keepdims=True))
        t[bad] = tb
    return n, t, int(bad.sum())


def _zeroed(buffer, shape) -> np.ndarray:
    """``buffer[:shape[0]]`` zero-filled (a float32 array of at least ``shape``), or a new zeroed array."""
    if buffer is None:
        return np.zeros(shape, np.float32)
    if buffer.dtype != np.float32 or buffer.ndim != 2 or buffer.shape[0] < shape[0] or buffer.shape[1] != shape[1]:
        raise ValueError(f"specular_out must be float32 of at least {shape}, got {buffer.dtype} {buffer.shape}")
    view = buffer[: shape[0]]
    view.fill(0)
    return view


class ChunkProcessor:
    """Inference + GGX fit of one chunk of texels; the unit of work of every executor.

    Holds an inference session (``net``) and the device rig, so an executor can
    keep one per worker (a Ray actor, a thread) and feed it chunks.
    """

    def __init__(self, net, rig, patterns, n_experts: int, workers: int = 1, led_intensity_rgb=None,
                 sparse: bool = True, refine: bool = False):
        from .inference.sparse import plan_for, sparse_supported

        self.net, self.rig, self.patterns = net, rig, np.asarray(patterns, np.float32)
        self.refine = bool(refine)
        self.n_experts, self.workers = int(n_experts), int(workers)
        self.led_intensity_rgb = None if led_intensity_rgb is None else np.asarray(led_intensity_rgb, np.float32)
        self.plan = None
        if sparse and rig is not None and sparse_supported(net, rig.n_leds):
            self.plan = plan_for(rig)

    def infer(self, gray, positions_mm, specular_leds=None) -> dict:
        """The network's outputs for one chunk, each row independent of the chunk's other rows.

        ONNX Runtime's CPU matrix kernels give the same values for a row in any batch
        of two or more rows, but a one-row product takes another kernel that rounds
        differently in the last bit (which the fit can amplify).  A row alone in its
        expert's batch, or alone in the chunk, is therefore computed again as a pair
        with itself, so the maps do not depend on how the texels were chunked.
        """
        run = lambda g, p: self.net.run(g, positions_mm=p, chunk=max(len(g), 1), progress=False,
                                        specular_leds=specular_leds)
        out = run(gray, positions_mm)
        e = out["expert"].astype(np.int64)
        if e.size and (e.min() < 0 or e.max() >= self.n_experts):  # a broken graph: refuse before bincount
            bad = int(e.min()) if e.min() < 0 else int(e.max())
            raise InputError(f"the model's expert output holds index {bad}, outside 0..{self.n_experts - 1} "
                             f"(n_experts of its card.json)", getattr(self.net, "path", None))
        lone = np.flatnonzero(np.bincount(e, minlength=self.n_experts)[e] == 1) if e.size > 1 else np.arange(e.size)
        if lone.size:
            twice = np.repeat(lone, 2)
            again = run(np.asarray(gray)[twice], None if positions_mm is None else np.asarray(positions_mm)[twice])
            if np.array_equal(again["expert"][::2], out["expert"][lone]):  # same routing (always, for a sane graph)
                for k, v in out.items():
                    v[lone] = again[k][::2]
        return out

    def infer_sparse(self, gray, positions_mm, specular_out=None) -> tuple[dict, np.ndarray, dict]:
        """The network's outputs with the specular lumitexel on the LEDs the fit reads (:mod:`.inference.sparse`).

        Returns ``(outputs, sample, stats)``: ``outputs`` as :meth:`infer` (specular
        0 outside each block's LED set), ``sample`` the rows evaluated on all LEDs
        for the gating picture (the first texel of each expert in each block), and
        ``stats`` (``leds``: summed LED-set sizes over blocks, ``blocks``,
        ``full_rows``: texels recomputed on all LEDs).  ``specular_out``, a float32
        array of at least (N, L), receives the specular lumitexels (its first N rows;
        reusing one saves the page faults of a fresh 400 MB array per chunk).
        """
        from .inference.sparse import BLOCK, PROBE_STRIDE

        plan = self.plan
        gray = np.asarray(gray)
        N = gray.shape[0]
        pos = None if positions_mm is None else np.asarray(positions_mm)
        take = lambda rows: None if pos is None else pos[rows]
        probes = np.arange(0, N, PROBE_STRIDE)
        coarse_peak = plan.coarse[np.argmax(self.infer(gray[probes], take(probes), plan.coarse)["specular"], axis=1)]
        out = {"diffuse": np.empty((N, self.net.n_groups), np.float32),
               "specular": _zeroed(specular_out, (N, plan.n_leds)),
               "expert": np.empty(N, np.int64), "gate": np.empty(N, np.float32)}
        redo, sample = [], []
        stats = {"leds": 0, "blocks": 0, "full_rows": 0}
        for b0 in range(0, N, BLOCK):
            rows = np.arange(b0, min(b0 + BLOCK, N))
            leds = plan.block_leds(coarse_peak[(probes >= b0) & (probes < rows[-1] + 1)])
            # straight to the network: a block's rows are the same whatever the chunking, so a row alone in its
            # expert's batch is alone in every run (the pair trick of infer() is needed only for chunk-wide calls)
            res = self.net.run(gray[rows], positions_mm=take(rows), chunk=max(rows.size, 1), progress=False,
                               specular_leds=leds)
            for k in ("diffuse", "expert", "gate"):
                out[k][rows] = res[k]
            out["specular"][b0:rows[-1] + 1, leds] = res["specular"]
            firsts = np.unique(res["expert"], return_index=True)[1]
            sample.append(rows[firsts])
            redo.append(rows[np.union1d(plan.misses(leds, res["specular"]), firsts)])
            stats["leds"] += int(leds.size)
            stats["blocks"] += 1
        redo = np.concatenate(redo)
        if redo.size:
            full = self.infer(gray[redo], take(redo))["specular"]
            out["specular"][redo] = full
        stats["full_rows"] = int(redo.size)
        return out, np.concatenate(sample), stats

    def __call__(self, gray, positions_mm, rgb) -> dict:
        """Inference and fit of one chunk: the result dict that :func:`reconstruct` assembles."""
        return self.fit_stage(self.infer_stage(gray, positions_mm), positions_mm, rgb)

    def pipelined(self, chunks):
        """``self(*chunk)`` for each ``(gray, positions_mm, rgb)`` of ``chunks``, in order, overlapping the stages.

        With ``workers > 1`` the fit of one chunk runs (its pool does the work; a
        thread here waits on it) while this thread decodes the next chunk, so the
        cores do not idle through the stages' serial parts: ~10 % less wall time at
        1024² on the 2-core machine (docs/performance.md); the first chunk's fit, which
        starts the pool, runs alone.  The results are those of
        ``self(*chunk)`` exactly.  Two specular buffers alternate (one being fitted,
        one being decoded).  With ``workers == 1`` the chunks run one after the other.
        """
        if self.workers <= 1:
            yield from (self(*c) for c in chunks)
            return
        from concurrent.futures import ThreadPoolExecutor

        buffers = [None, None]
        pending = None
        ex = ThreadPoolExecutor(1, thread_name_prefix="svbrdf-fit")
        try:
            for i, (gray, positions_mm, rgb) in enumerate(chunks):
                slot = i % 2
                if self.plan is not None:
                    n = np.asarray(gray).shape[0]
                    if buffers[slot] is None or buffers[slot].shape[0] < n:
                        buffers[slot] = np.empty((n, self.plan.n_leds), np.float32)
                inferred = self.infer_stage(gray, positions_mm, specular_out=buffers[slot])
                if i == 0:  # the first fit starts the pool's workers: here, with no other thread running
                    yield self.fit_stage(inferred, positions_mm, rgb)
                    continue
                if pending is not None:
                    yield pending.result()
                pending = ex.submit(self.fit_stage, inferred, positions_mm, rgb)
            if pending is not None:
                done, pending = pending, None
                yield done.result()
        finally:
            if pending is not None:  # stopped early (an error, Ctrl-C): end the running fit now, then wait for it
                if not pending.done():
                    from .fitting import shutdown_pool

                    shutdown_pool()  # its workers ignore SIGINT: without this a Ctrl-C would wait for the chunk
                pending.exception()
            ex.shutdown(wait=True)

    def infer_stage(self, gray, positions_mm, specular_out=None) -> dict:
        """The network's outputs for one chunk (sparse when the device allows it), for :meth:`fit_stage`."""
        t0 = time.perf_counter()
        if self.plan is not None:
            out, sample, sparse_stats = self.infer_sparse(gray, positions_mm, specular_out)
        else:
            out, sample, sparse_stats = self.infer(gray, positions_mm), None, None
        return {"out": out, "sample": sample, "sparse": sparse_stats, "seconds": time.perf_counter() - t0}

    def fit_stage(self, inferred: dict, positions_mm, rgb) -> dict:
        """GGX fit of one chunk decoded by :meth:`infer_stage`: the result dict of :meth:`__call__`."""
        from .fitting import FitConfig, fit_lumitexels
        from .fitting.refine import RefineConfig

        out, sample, sparse_stats = inferred["out"], inferred["sample"], inferred["sparse"]
        t1 = time.perf_counter()
        e = out["expert"].astype(np.int64)
        counts = np.bincount(e, minlength=self.n_experts)
        # per-expert lumitexel sums for the gating picture: all texels, or the sample evaluated on all LEDs
        picked = np.arange(e.size) if sample is None else np.sort(sample)
        lum_counts = np.bincount(e[picked], minlength=self.n_experts)
        lum_sum = np.zeros((self.n_experts, out["specular"].shape[1]), np.float64)
        order = picked[np.argsort(e[picked], kind="stable")]
        bounds = np.searchsorted(e[order], np.arange(self.n_experts + 1))
        for k in range(self.n_experts):
            rows = order[bounds[k]:bounds[k + 1]]
            if rows.size:
                lum_sum[k] = out["specular"][rows].sum(axis=0, dtype=np.float64)
        config = FitConfig(candidates="coarse-window" if self.plan is not None else "all",  # the LEDs decoded
                           refine=RefineConfig() if self.refine else None)
        fit = fit_lumitexels(self.rig, positions_mm, out["diffuse"], out["specular"], rgb, self.patterns,
                             workers=self.workers, led_intensity_rgb=self.led_intensity_rgb, config=config)
        t2 = time.perf_counter()
        cost = getattr(fit, "cost", None)
        normal, tangent, n_clamped = limit_normals(fit.normal, fit.tangent)
        status = getattr(fit, "status", None)
        return {
            "normal": normal, "tangent": tangent, "normals_clamped": n_clamped,
            "status_counts": np.bincount(status, minlength=32)[:32] if status is not None else np.zeros(32, np.int64),
            "roughness": np.stack([fit.ax, fit.ay], -1),
            "rho_d": fit.rho_d_rgb, "rho_s": fit.rho_s_rgb,
            "expert": e.astype(np.int32), "gate": out["gate"],
            "cost": np.zeros(len(positions_mm), np.float32) if cost is None else cost,
            "residual": np.stack([fit.residual_before, fit.residual_after], -1).astype(np.float32),
            "refined": int(np.count_nonzero(fit.refined)),
            "counts": counts, "lum_sum": lum_sum, "lum_counts": lum_counts,
            "sparse": sparse_stats,
            "timings": {"inference": inferred["seconds"], "fitting": t2 - t1},
        }


def reconstruct(
    scan_dir,
    model=None,
    resolution: int = 1024,
    patterns=None,
    chunk: int = 8192,
    workers: int = 2,
    threads: int = 2,
    sparse: bool = True,
    progress: bool = True,
    executor: str = "local",
    address: str | None = None,
    refine: bool = False,
    _collect: dict | None = None,
) -> SVBRDF:
    """Reconstruct the SVBRDF of a scan folder.

    Parameters
    ----------
    scan_dir : path
        A scan folder (``scan.json``, frames; docs/design.md section 4).
    model : path or None
        A model package folder (``model.onnx`` + ``card.json``); default
        :func:`default_model_dir`.  Its device fingerprint and patterns hash must
        match the scan's.
    resolution : int
        Texels per side of the output maps.
    patterns : path or None
        A patterns ``.npy`` whose hash must match the scan's and the model's.
    chunk, workers, threads : int
        Texels per chunk (rounded down to a multiple of :data:`CHUNK_QUANTUM`, at
        least one), fitting processes, inference threads.  The maps do not depend
        on any of them, nor on ``executor`` (byte-identical).
    sparse : bool
        Decode the network's specular lumitexel only on the LEDs that a fit with
        restricted spread candidates reads (``FitConfig(candidates="coarse-window")``),
        per block of 256 texels (:mod:`svbrdf_tool.inference.sparse`): 1.9-2.8x
        faster inference at 1024² on lightstage-12288, the same accuracy within
        the run-to-run spread (docs/performance.md).  False decodes every LED and
        draws the fit's spread from all of them.
    executor : "local" or "ray"
        ``ray`` processes the chunks on Ray actors (:mod:`svbrdf_tool.dist`),
        connecting to ``address`` or starting a local instance.
    refine : bool
        After the lumitexel fit, refine normal, tangent, roughness and RGB albedos of each
        texel against its own measurements (:mod:`svbrdf_tool.fitting.refine`, docs/fitting.md:
        more accurate maps where the network's lumitexels are off, at the cost stated there).
        Either way ``maps/residual.exr`` holds the relative measurement residual before (R)
        and after (G) it.

    Returns
    -------
    SVBRDF
        Maps at ``resolution``; ``expert``/``gate`` set; ``meta`` holds a report.
    """
    from .capture import ingest, load_scan
    from .inference import load_model
    from .physics import Rig

    if not isinstance(resolution, (int, np.integer)) or not 8 <= resolution <= 8192:
        raise InputError(f"resolution must be an integer in [8, 8192], got {resolution}")
    if chunk < 1 or workers < 1 or threads < 1:
        raise InputError("chunk, workers and threads must be >= 1")
    cfg = ReconstructConfig(resolution=int(resolution), chunk=aligned_chunk(chunk), workers=int(workers),
                            threads=int(threads), sparse=bool(sparse), refine=bool(refine),
                            pipelined=executor == "local" and workers > 1)
    timer = Timer()
    t_all = time.perf_counter()

    model_dir = Path(model) if model is not None else default_model_dir()
    t0 = time.perf_counter()
    # the local executor overlaps inference with a fit pool when workers > 1: ONNX Runtime's idle threads must not spin
    net = load_model(model_dir, threads=cfg.threads, spinning=not cfg.pipelined)
    timer.add("load_model", time.perf_counter() - t0)

    t0 = time.perf_counter()
    scan = load_scan(scan_dir, patterns=patterns)  # headers only: cheap
    net.check(scan.device, scan.patterns_sha256, source=Path(scan_dir))  # refuse a mismatch before reading pixels
    _check_model_memory(net, scan.device)
    meas = ingest(scan, resolution=cfg.resolution, progress=progress)
    timer.add("ingest", time.perf_counter() - t0)
    device = meas.device

    R = cfg.resolution
    mask = np.asarray(meas.mask, bool)
    valid = np.flatnonzero(mask.ravel())
    rgb = meas.rgb
    positions = meas.positions_mm
    if rgb.shape[0] == R * R:  # full grid given: keep the valid texels
        rgb, positions = rgb[valid], positions[valid]
    n_valid = valid.size
    if n_valid == 0:
        raise InputError("no texel of the sample is seen by the camera", Path(scan_dir) / "scan.json")

    rig = Rig.from_device(device)
    patterns_arr = np.asarray(meas.patterns, np.float32)
    n_experts = int(net.card.get("n_experts", 1))

    normal, tangent = _neutral_maps(R)
    rough = np.full((R * R, 2), 0.5, np.float32)
    rho_d = np.zeros((R * R, 3), np.float32)
    rho_s = np.zeros((R * R, 3), np.float32)
    expert = np.zeros(R * R, np.int32)
    gate = np.zeros(R * R, np.float32)
    cost = np.zeros(R * R, np.float32)
    residual = np.zeros((R * R, 2), np.float32)
    refined = 0
    lum_sum = np.zeros((n_experts, device.n_leds), np.float64)
    counts = np.zeros(n_experts, np.int64)
    lum_counts = np.zeros(n_experts, np.int64)
    sparse_stats = {"leds": 0, "blocks": 0, "full_rows": 0}
    status_counts = np.zeros(32, np.int64)
    normals_clamped = 0

    from .progress import Progress

    gray = rgb.mean(axis=-1)
    slices = [slice(s, min(s + cfg.chunk, n_valid)) for s in range(0, n_valid, cfg.chunk)]
    if executor == "local":
        processor = ChunkProcessor(net, rig, patterns_arr, n_experts, workers=cfg.workers,
                                   led_intensity_rgb=device.led_intensity, sparse=cfg.sparse, refine=cfg.refine)
        results = processor.pipelined((gray[sl], positions[sl], rgb[sl]) for sl in slices)
    elif executor == "ray":
        from .dist import run_chunks

        chunks = ((gray[sl], positions[sl], rgb[sl]) for sl in slices)
        results = run_chunks(model_dir, device, patterns_arr, n_experts, chunks, address=address, threads=1,
                             sparse=cfg.sparse, refine=cfg.refine)
    else:
        raise InputError(f"unknown executor '{executor}'; valid executors: local, ray")
    with Progress(n_valid, "reconstruct", unit="texels", enabled=progress) as bar, contextlib.closing(results):
        for sl, res in zip(slices, results):
            idx = valid[sl]
            for k, v in res["timings"].items():
                timer.add(k, v)
            normal[idx] = res["normal"]
            tangent[idx] = res["tangent"]
            rough[idx] = res["roughness"]
            rho_d[idx] = res["rho_d"]
            rho_s[idx] = res["rho_s"]
            expert[idx] = res["expert"]
            gate[idx] = res["gate"]
            cost[idx] = res["cost"]
            residual[idx] = res["residual"]
            refined += res["refined"]
            counts += res["counts"]
            lum_sum += res["lum_sum"]
            lum_counts += res["lum_counts"]
            for k, v in (res.get("sparse") or {}).items():
                sparse_stats[k] += v
            status_counts += res["status_counts"]
            normals_clamped += res["normals_clamped"]
            bar.update(idx.size)

    shape3 = (R, R, 3)
    svbrdf = SVBRDF(
        diffuse_albedo=rho_d.reshape(shape3),
        specular_albedo=rho_s.reshape(shape3),
        normal=normal.reshape(shape3),
        tangent=tangent.reshape(shape3),
        roughness=rough.reshape(R, R, 2),
        mask=mask,
        expert=expert.reshape(R, R),
        gate=gate.reshape(R, R),
        sample_size_mm=np.asarray(device.sample_size_mm, float),
        residual=residual.reshape(R, R, 2),
        sources=tuple(reconstruction_inputs(scan_dir, model_dir, patterns)),
    )
    timer.add("total", time.perf_counter() - t_all)
    m = mask
    report = {
        "format": "svbrdf-tool/report",
        "version": 1,
        "svbrdf_tool_version": __version__,
        "inputs": {
            "scan": str(Path(scan_dir).resolve()),
            "device": device.name,
            "device_fingerprint": device.fingerprint,
            "patterns_sha256": meas.patterns_sha256,
            "n_patterns": int(patterns_arr.shape[0]),
        },
        "model": {"path": str(model_dir.resolve()), **{k: net.card.get(k) for k in ("name", "n_experts", "n_patterns", "seed")}},
        "config": cfg.__dict__,
        "timings_s": timer.stages,
        "statistics": {
            "texels": R * R,
            "valid_texels": int(n_valid),
            "texels_per_expert": counts.tolist(),
            "gate_mean": float(gate.reshape(R, R)[m].mean()),
            "roughness_median": [float(np.median(rough[valid, 0])), float(np.median(rough[valid, 1]))],
            "diffuse_albedo_mean": rho_d[valid].mean(0).round(5).tolist(),
            "specular_albedo_mean": rho_s[valid].mean(0).round(5).tolist(),
            "fit_cost_median": float(np.median(cost[valid])),
            "fit_status": _status_summary(status_counts),
            "normals_clamped": int(normals_clamped),
            "measurement_residual": _residual_summary(residual[valid], refined, cfg.refine),
            "sparse_inference": None if not sparse_stats["blocks"] else {
                "mean_leds_per_block": round(sparse_stats["leds"] / sparse_stats["blocks"], 1),
                "texels_on_all_leds": int(sparse_stats["full_rows"]),
            },
        },
        "warnings": list(getattr(meas, "warnings", []))
        + ([f"{normals_clamped} fitted normals were more than {MAX_NORMAL_ANGLE_DEG:g} degrees from +z and were "
            f"limited to it"] if normals_clamped else []),
        "machine": {"python": platform.python_version(), "cpu_count": os.cpu_count()},
    }
    svbrdf.meta = {"report": report}
    if _collect is not None:
        _collect.update(device=device, lum_sum=lum_sum, counts=counts, lum_counts=lum_counts, n_experts=n_experts)
    return svbrdf


def _residual_summary(residual, refined: int, refine: bool) -> dict:
    """Median and p90 of the relative measurement residual before and after the refinement (report.json):
    where the maps do not explain the photographs."""
    stat = lambda r: {"median": round(float(np.median(r)), 5), "p90": round(float(np.percentile(r, 90)), 5)}
    out = {"definition": "|m - m(maps)| / |m| per texel over all patterns and channels", "refined": bool(refine),
           "before": stat(residual[:, 0]) if residual.size else None,
           "after": stat(residual[:, 1]) if residual.size else None}
    if refine:
        out["refined_texels"] = int(refined)
    return out


def _status_summary(status_counts) -> dict:
    """Texels per fit status flag (svbrdf_tool.fitting: NO_DIFFUSE, NO_SPECULAR, ...)."""
    from . import fitting

    out = {}
    for name in ("NO_DIFFUSE", "NO_SPECULAR", "INIT_FALLBACK", "NOT_CONVERGED", "NO_SIGNAL"):
        bit = getattr(fitting.fit, name, None)
        if bit is not None:
            out[name.lower()] = int(sum(c for v, c in enumerate(status_counts) if v & bit))
    return out


def reconstruction_inputs(scan_dir, model=None, patterns=None) -> list[tuple[str, str]]:
    """``(label, path)`` of what a reconstruction reads: the output must stay clear of them (:mod:`.safety`).

    ``scan_dir`` is one scan or a list of them (a batch).  A scan's frames, device file
    and patterns file lie inside its folder (scan paths that resolve outside it are
    refused when the scan is read).
    """
    from .safety import path_input, scan_folder

    scans = scan_dir if isinstance(scan_dir, (list, tuple)) else [scan_dir]
    model_dir = os.fspath(model) if model is not None else os.fspath(default_model_dir())
    return [("scan folder", scan_folder(s)) for s in scans] + [("model package", model_dir),
                                                               path_input("patterns file", patterns)]


def reconstruct_to_folder(scan_dir, out_dir, model=None, materials: bool = True, overwrite: bool = False, **kwargs) -> Path:
    """Run :func:`reconstruct` and write the whole output folder atomically.

    Writes ``maps/``, ``previews/``, ``viz/`` (gating pictures), ``material.gltf``
    (+ textures) and ``material.usda`` when ``materials``, ``report.json`` and the page
    ``report.html`` (+ ``report/``, :mod:`svbrdf_tool.outputs.report_html`).
    Returns the output folder.  ``out_dir`` must not be, contain or lie inside the
    scan, the model or the patterns file, and ``overwrite`` never replaces a scan,
    model or device folder (:mod:`svbrdf_tool.safety`).
    """
    from .outdir import atomic_output_dir, write_json
    from .outputs.report_html import write_report_html
    from .viz import write_gating_pictures, write_residual_picture

    collect: dict = {}
    inputs = reconstruction_inputs(scan_dir, model, kwargs.get("patterns"))
    with atomic_output_dir(out_dir, overwrite=overwrite, inputs=inputs) as tmp:
        svbrdf = reconstruct(scan_dir, model=model, _collect=collect, **kwargs)
        report = svbrdf.meta.pop("report")
        svbrdf.meta = {"device_fingerprint": report["inputs"]["device_fingerprint"], "source": "reconstruct"}
        t0 = time.perf_counter()
        svbrdf.save(tmp)
        report["timings_s"]["write_maps"] = round(time.perf_counter() - t0, 4)
        t0 = time.perf_counter()
        write_gating_pictures(
            tmp / "viz", collect["device"], svbrdf.expert, svbrdf.gate, svbrdf.mask,
            collect["n_experts"], collect["lum_sum"], collect["counts"], collect["lum_counts"],
        )
        if svbrdf.residual is not None:
            write_residual_picture(tmp / "viz" / "residual.png", svbrdf.residual, svbrdf.mask)
        report["timings_s"]["write_viz"] = round(time.perf_counter() - t0, 4)
        if materials:
            t0 = time.perf_counter()
            report["materials"] = write_materials(svbrdf, tmp)
            report["timings_s"]["write_materials"] = round(time.perf_counter() - t0, 4)
        t0 = time.perf_counter()
        write_report_html(tmp, report, svbrdf=svbrdf, scan_dir=scan_dir, pending=("report.json",))
        report["timings_s"]["write_report_html"] = round(time.perf_counter() - t0, 4)
        report["outputs"] = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file()) + ["report.json"]
        write_json(tmp / "report.json", report)
    return Path(out_dir)


def write_materials(svbrdf: SVBRDF, directory: Path) -> list[str]:
    """glTF and USD materials of ``svbrdf`` into ``directory``; returns the files written."""
    from .outputs.gltf import write_gltf
    from .outputs.usd import write_usd

    written = []
    written.append(str(write_gltf(svbrdf, Path(directory) / "material.gltf")))
    written.append(str(write_usd(svbrdf, Path(directory) / "material.usda")))
    return [os.path.relpath(w, directory) for w in written]
