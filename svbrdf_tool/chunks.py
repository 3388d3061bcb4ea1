"""One chunk of texels through the network and the GGX fit: the unit of work of every executor.

:class:`ChunkProcessor` holds an inference session and the device rig and turns one
chunk of valid texels (gray measurements, positions, RGB measurements) into a
:class:`ChunkResult`: the fitted parameters of each texel and the chunk's sums for the
report and the gating pictures.  :class:`ChunkTotals` adds those sums up over the
chunks, in chunk order.  The local executor (:func:`svbrdf_tool.reconstruct.reconstruct`)
and the Ray actors (:mod:`svbrdf_tool.dist`) both use this module; dist does not
import reconstruct.

Chunks start at multiples of :data:`CHUNK_QUANTUM` valid texels, so every texel sees
the same batches whatever the chunk size, the worker count or the executor, and the
maps are byte-identical (tests/production/test_determinism.py).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import InputError
from .fitting import FitConfig, fit_lumitexels, shutdown_pool
from .fitting.refine import RefineConfig
from .inference.sparse import BLOCK, PROBE_STRIDE, plan_for, sparse_supported

CHUNK_QUANTUM = 256
"""Chunks of texels start at multiples of this many valid texels (the fitting's own chunk,
``FitConfig.chunk``, a multiple of its albedo block of 8).  BLAS and ONNX Runtime pick
kernels by batch size, and a remainder block of a few rows can round differently in the
last bit, which the fit can amplify; aligned chunks give every texel the same batches
whatever ``chunk``, ``workers``, ``threads`` or the executor, so the maps are
byte-identical (tests/production/test_determinism.py)."""

STATUS_BITS = 32
"""Length of :attr:`ChunkResult.status_counts`: texels per value of the fit's uint8 status flags below 32."""

MAX_NORMAL_ANGLE_DEG = 80.0


def aligned_chunk(chunk: int) -> int:
    """``chunk`` rounded down to a multiple of :data:`CHUNK_QUANTUM` (at least one quantum).

    >>> aligned_chunk(16384), aligned_chunk(1000), aligned_chunk(7)
    (16384, 768, 256)
    """
    return max(CHUNK_QUANTUM, int(chunk) // CHUNK_QUANTUM * CHUNK_QUANTUM)


def chunk_slices(n_valid: int, chunk: int) -> list[slice]:
    """The chunks of ``n_valid`` valid texels, ``chunk`` (already aligned) texels each, the last one shorter.

    >>> chunk_slices(600, 256)
    [slice(0, 256, None), slice(256, 512, None), slice(512, 600, None)]
    """
    return [slice(s, min(s + chunk, n_valid)) for s in range(0, n_valid, chunk)]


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


@dataclass(frozen=True)
class TexelField:
    """One per-texel quantity of a :class:`ChunkResult`: its name, values per texel and dtype."""

    name: str
    width: int
    dtype: str


TEXEL_FIELDS = (
    TexelField("normal", 3, "float32"),
    TexelField("tangent", 3, "float32"),
    TexelField("roughness", 2, "float32"),
    TexelField("rho_d", 3, "float32"),
    TexelField("rho_s", 3, "float32"),
    TexelField("expert", 1, "int32"),
    TexelField("gate", 1, "float32"),
    TexelField("cost", 1, "float32"),
    TexelField("residual", 2, "float32"),
)
"""The per-texel arrays of :class:`ChunkResult`, in the order the chunk store keeps them
(:mod:`svbrdf_tool.chunkstore`): 76 bytes per texel in all."""

TEXEL_BYTES = sum(f.width * np.dtype(f.dtype).itemsize for f in TEXEL_FIELDS)


@dataclass(frozen=True)
class SparseStats:
    """What the sparse decoding did (:mod:`svbrdf_tool.inference.sparse`): summed LED-set sizes over its
    blocks, the block count, and the texels decoded again on all LEDs."""

    leds: int = 0
    blocks: int = 0
    full_rows: int = 0

    def __add__(self, other: "SparseStats") -> "SparseStats":
        return SparseStats(self.leds + other.leds, self.blocks + other.blocks, self.full_rows + other.full_rows)


@dataclass(frozen=True)
class Decoded:
    """The network's outputs for one chunk (:meth:`ChunkProcessor.infer_stage`), for :meth:`ChunkProcessor.fit_stage`.

    ``outputs`` are the graph's arrays (``diffuse``, ``specular``, ``expert``, ``gate``);
    ``sample`` the rows decoded on all LEDs for the gating picture (None: every row was);
    ``sparse`` None where every LED was decoded.
    """

    outputs: dict
    sample: np.ndarray | None
    sparse: SparseStats | None
    seconds: float


@dataclass(eq=False)
class ChunkResult:
    """Inference and fit of one chunk of N valid texels (:meth:`ChunkProcessor.__call__`).

    Per texel (the :data:`TEXEL_FIELDS`): ``normal``, ``tangent`` (N, 3) unit vectors, the
    normal limited to :data:`MAX_NORMAL_ANGLE_DEG` from +z; ``roughness`` (N, 2) ax, ay;
    ``rho_d``, ``rho_s`` (N, 3) RGB albedos; ``expert`` (N,) int32; ``gate`` (N,) the
    chosen expert's probability; ``cost`` (N,) the fit's final cost; ``residual`` (N, 2)
    the relative measurement residual before and after the refinement.

    Sums over the chunk: ``counts`` texels per expert; ``lum_sum`` (n_experts, L) float64
    specular lumitexels summed per expert over the rows decoded on all LEDs, ``lum_counts``
    how many rows each sum holds; ``status_counts`` texels per fit status value
    (:data:`STATUS_BITS`); ``normals_clamped``, ``refined`` texel counts; ``sparse`` the
    sparse decoding's statistics (None where every LED was decoded); ``timings`` seconds
    of ``inference`` and ``fitting``.
    """

    normal: np.ndarray
    tangent: np.ndarray
    roughness: np.ndarray
    rho_d: np.ndarray
    rho_s: np.ndarray
    expert: np.ndarray
    gate: np.ndarray
    cost: np.ndarray
    residual: np.ndarray
    counts: np.ndarray
    lum_sum: np.ndarray
    lum_counts: np.ndarray
    status_counts: np.ndarray
    normals_clamped: int
    refined: int
    sparse: SparseStats | None
    timings: dict

    def __len__(self) -> int:
        return int(self.normal.shape[0])

    def texel_arrays(self) -> dict[str, np.ndarray]:
        """The per-texel arrays by :data:`TEXEL_FIELDS` name, each (N, width) of its dtype."""
        return {f.name: np.asarray(getattr(self, f.name), f.dtype).reshape(len(self), f.width) for f in TEXEL_FIELDS}


@dataclass(eq=False)
class ChunkTotals:
    """The chunk sums of :class:`ChunkResult`, added up over the chunks in order (float64 sums in a fixed
    order: the same bytes whether the chunks ran in one go or across a resumed run)."""

    n_experts: int
    n_leds: int
    counts: np.ndarray = None
    lum_sum: np.ndarray = None
    lum_counts: np.ndarray = None
    status_counts: np.ndarray = None
    normals_clamped: int = 0
    refined: int = 0
    sparse: SparseStats = field(default_factory=SparseStats)
    timings: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.counts is None:
            self.counts = np.zeros(self.n_experts, np.int64)
        if self.lum_sum is None:
            self.lum_sum = np.zeros((self.n_experts, self.n_leds), np.float64)
        if self.lum_counts is None:
            self.lum_counts = np.zeros(self.n_experts, np.int64)
        if self.status_counts is None:
            self.status_counts = np.zeros(STATUS_BITS, np.int64)

    def add(self, res: ChunkResult) -> None:
        self.counts += res.counts
        self.lum_sum += res.lum_sum
        self.lum_counts += res.lum_counts
        self.status_counts += res.status_counts
        self.normals_clamped += int(res.normals_clamped)
        self.refined += int(res.refined)
        if res.sparse is not None:
            self.sparse = self.sparse + res.sparse
        for k, v in res.timings.items():
            self.timings[k] = self.timings.get(k, 0.0) + float(v)

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything as arrays (for ``np.savez``; :meth:`from_arrays` reads it back)."""
        return {"counts": self.counts, "lum_sum": self.lum_sum, "lum_counts": self.lum_counts,
                "status_counts": self.status_counts,
                "scalars": np.array([self.normals_clamped, self.refined, self.sparse.leds, self.sparse.blocks,
                                     self.sparse.full_rows], np.int64),
                "timing_names": np.array(sorted(self.timings), dtype=str),
                "timing_values": np.array([self.timings[k] for k in sorted(self.timings)], np.float64)}

    @classmethod
    def from_arrays(cls, a) -> "ChunkTotals":
        s = [int(v) for v in a["scalars"]]
        lum_sum = np.array(a["lum_sum"], np.float64)
        return cls(n_experts=lum_sum.shape[0], n_leds=lum_sum.shape[1], counts=np.array(a["counts"], np.int64),
                   lum_sum=lum_sum, lum_counts=np.array(a["lum_counts"], np.int64),
                   status_counts=np.array(a["status_counts"], np.int64), normals_clamped=s[0], refined=s[1],
                   sparse=SparseStats(s[2], s[3], s[4]),
                   timings={str(k): float(v) for k, v in zip(a["timing_names"], a["timing_values"])})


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
                 sparse: bool = True, refine: bool = False, fit_config=None):
        self.net, self.rig, self.patterns = net, rig, np.asarray(patterns, np.float32)
        self.refine = bool(refine)
        self.fit_config = fit_config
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
                             f"(n_experts of its card.json)", self.net.path)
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

    def __call__(self, gray, positions_mm, rgb) -> ChunkResult:
        """Inference and fit of one chunk."""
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
                    shutdown_pool()  # its workers ignore SIGINT: without this a Ctrl-C would wait for the chunk
                pending.exception()
            ex.shutdown(wait=True)

    def infer_stage(self, gray, positions_mm, specular_out=None) -> Decoded:
        """The network's outputs for one chunk (sparse when the device allows it), for :meth:`fit_stage`."""
        t0 = time.perf_counter()
        if self.plan is not None:
            out, sample, stats = self.infer_sparse(gray, positions_mm, specular_out)
            sparse = SparseStats(**stats)
        else:
            out, sample, sparse = self.infer(gray, positions_mm), None, None
        return Decoded(outputs=out, sample=sample, sparse=sparse, seconds=time.perf_counter() - t0)

    def _fit_config(self):
        base = self.fit_config if self.fit_config is not None else FitConfig()
        return replace(base, candidates="coarse-window" if self.plan is not None else "all",  # the LEDs decoded
                       refine=(base.refine or RefineConfig()) if self.refine else None)

    def fit_stage(self, inferred: Decoded, positions_mm, rgb) -> ChunkResult:
        """GGX fit of one chunk decoded by :meth:`infer_stage`."""
        out, sample = inferred.outputs, inferred.sample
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
        fit = fit_lumitexels(self.rig, positions_mm, out["diffuse"], out["specular"], rgb, self.patterns,
                             workers=self.workers, led_intensity_rgb=self.led_intensity_rgb, config=self._fit_config())
        t2 = time.perf_counter()
        normal, tangent, n_clamped = limit_normals(fit.normal, fit.tangent)
        return ChunkResult(
            normal=normal, tangent=tangent,
            roughness=np.stack([fit.ax, fit.ay], -1),
            rho_d=fit.rho_d_rgb, rho_s=fit.rho_s_rgb,
            expert=e.astype(np.int32), gate=out["gate"], cost=fit.cost,
            residual=np.stack([fit.residual_before, fit.residual_after], -1).astype(np.float32),
            counts=counts, lum_sum=lum_sum, lum_counts=lum_counts,
            status_counts=np.bincount(fit.status, minlength=STATUS_BITS)[:STATUS_BITS],
            normals_clamped=n_clamped, refined=int(np.count_nonzero(fit.refined)),
            sparse=inferred.sparse,
            timings={"inference": inferred.seconds, "fitting": t2 - t1},
        )
