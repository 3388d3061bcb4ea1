"""The GGX fit of decoded lumitexels: ``fit_lumitexels`` and its multi-core driver.

Per texel (docs/design.md sections 3 and 5; Ma et al. 2021, runtime section):

1. normal and gray ``rho_d`` from the diffuse lumitexel (:mod:`.diffuse`: linear
   least squares on the fully lit LED groups, repeated as the horizon settles);
2. the LEDs that carry the specular lobe (:mod:`.leds`: the peak's neighbours
   plus an information-weighted subsample of the LEDs above ``tau * max``), a
   coarse and a fine subset;
3. the lobe in closed form (:mod:`.init`: one weighted least-squares solve gives
   the normal, tangent, both alphas and ``rho_s``);
4. Levenberg-Marquardt on the coarse subset, then on the fine one (:mod:`.lm`),
   with the diffuse normal as a Gaussian prior (its least-squares covariance,
   widened by ``prior_floor_deg`` for disagreement between the two lumitexels);
   optionally (:meth:`FitConfig.accurate`) a last stage on every lit LED;
5. gray ``rho_d`` again at the final normal where the lobe fit moved it
   (:func:`.diffuse.rho_d_at`, log space: the albedo that goes with the reported normal);
6. the canonical frame (below), then RGB albedos against the measurements
   (:mod:`.albedo`) when they are given.

Canonical output: ``ax >= ay`` always, the tangent along ``ax`` (the direction
the highlight stretches in), pointing into the +x half-space of the world
(``t_x > 0``; ``t_y > 0`` where ``t_x`` is 0); ``b = n x t``.  Where
``ax / ay < 1 + iso_tolerance`` the tangent is undefined by the data and is set
to the world +x axis projected onto the tangent plane.

Texels without a specular signal (``max(specular) <= specular_floor``) get the
diffuse normal, ``rho_s = 0`` and ``ax = ay = ALPHA_MAX``; texels without a
diffuse signal get the specular normal (starting from the half vector of the
brightest LED and the camera) and ``rho_d = 0``.  ``status`` flags each case.

Work is split into chunks of texels; with ``workers > 1`` the chunks go to a
process pool (spawned processes, one BLAS/OpenMP thread each; the specular
lumitexels travel through shared memory).  Method, conventions and measured
figures: docs/fitting.md.
"""

from __future__ import annotations

import atexit
import hashlib
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from .._pools import blas_single_threaded, sigint_blocked, single_threaded_children, worker_signals
from ..errors import InputError, SvbrdfError
from ..physics import ALPHA_MAX, RHO_D_MAX, RHO_S_MAX, half_vector, view_direction
from ..physics.lumitexel import Rig
from .albedo import albedo_weights, rgb_albedo
from .diffuse import GroupBasisTable, GroupLayout, fit_diffuse, group_basis, rho_d_at
from .forward import gathered_light_geometry, orthonormal_frame, specular_local, to_local
from .init import ALPHA_START, closed_form_lobe
from .leds import LedTables, Selection, lit_leds, select_leds
from .lm import LobeData, LobeState, levenberg_marquardt
from .refine import RefineConfig, refine_texels

# status bits (FitResult.status)
NO_DIFFUSE = 1  #: no usable diffuse signal: rho_d = 0, normal from the specular lobe
NO_SPECULAR = 2  #: no specular signal: rho_s = 0, ax = ay = ALPHA_MAX, normal from the diffuse fit
INIT_FALLBACK = 4  #: the closed-form initialisation was rejected; LM started from the trial frame
NOT_CONVERGED = 8  #: the last LM stage stopped while its steps still lowered the cost by > 0.1 %
NO_SIGNAL = 16  #: neither lumitexel carries a signal (or the camera is below the surface)



@dataclass(frozen=True)
class FitConfig:
    """Settings of the fit (recorded in reports)."""

    k_core_coarse: int = 16
    """LEDs around the peak in the coarse stage."""
    k_core_fine: int = 48
    """LEDs around the peak in the fine stage (the coarse core is its nearest part)."""
    k_spread_coarse: int = 48
    """Subsampled lobe LEDs (above ``tau * max``) in the coarse stage."""
    k_spread_fine: int = 256
    """Subsampled lobe LEDs in the fine stage (a superset of the coarse ones)."""
    tau: float = 1e-3
    """Lobe threshold relative to the texel's brightest specular value (the spread's candidates)."""
    candidates: str = "all"
    """Spread candidates: ``"all"`` LEDs, or ``"coarse-window"`` (a coarse subset and a window around
    the peak, :func:`~.leds.select_leds` ``restrict``; what sparse inference decodes)."""
    eps_rel: float = 1e-3
    """Floor of the log residuals, relative to the texel's brightest selected value."""
    coarse_iterations: int = 6
    """LM iterations on the coarse subset."""
    fine_iterations: int = 2
    """LM iterations on the fine subset."""
    polish_iterations: int = 0
    """LM iterations of an optional last stage on every LED with ``v > polish_tau`` (0: none)."""
    polish_tau: float = 1e-4
    """Threshold of the polishing stage, relative to the texel's brightest specular value."""
    polish_cap: int = 12288
    """At most this many LEDs per texel in the polishing stage (a uniform subsample beyond)."""
    init_passes: int = 2
    """Closed-form solves (each re-evaluates the masking term at the previous result)."""
    init_max_deviation_deg: float = 10.0
    """A closed-form normal further than this from the diffuse normal is rejected."""
    normal_prior: bool = True
    """Use the diffuse normal as a Gaussian prior in the specular fit."""
    prior_floor_deg: float = 0.05
    """Added (in quadrature) to the diffuse normal's standard deviation in the prior."""
    specular_floor: float = 1e-9
    """Texels whose brightest specular value is at or below this (device units) have no lobe."""
    iso_tolerance: float = 1e-3
    """``ax / ay`` below ``1 + iso_tolerance`` counts as isotropic (canonical tangent)."""
    chunk: int = 256
    """Texels per work item."""
    table_spacing_mm: float = 10.0
    """Node spacing of the interpolated diffuse group basis (flat samples)."""
    rho_d_max: float | None = RHO_D_MAX
    """Upper bound of the RGB diffuse albedo (None: non-negative only)."""
    rho_s_max: float | None = RHO_S_MAX
    """Upper bound of the RGB specular albedo (None: non-negative only)."""
    refine: RefineConfig | None = None
    """Refine every texel against its measurements after the lumitexel fit (:mod:`.refine`), or not (None).
    Needs the measurements; :meth:`refined` gives the default settings."""

    @classmethod
    def refined(cls, **overrides) -> "FitConfig":
        """The default fit followed by the measurement-space refinement (:class:`~.refine.RefineConfig` defaults)."""
        return cls(**{"refine": RefineConfig(), **overrides})

    @classmethod
    def accurate(cls, **overrides) -> "FitConfig":
        """The default plus four LM iterations on every lit LED (``v > 1e-5``) and no prior floor (~11x slower).

        On independent per-LED noise (the synthetic benchmark) this matches the
        full-lumitexel reference's accuracy: that noise averages down over every LED,
        so all of them count.  Decoded lumitexels have errors that are smooth across
        LEDs and do not average down, which is why the default uses a few hundred
        (see docs/fitting.md).
        """
        return cls(**{"polish_iterations": 4, "polish_tau": 1e-5, "prior_floor_deg": 0.0, **overrides})


@dataclass
class FitResult:
    """Fitted parameters per texel (N texels); world frame, docs/design.md section 3 units.

    Attributes
    ----------
    normal, tangent : (N, 3) float32 unit vectors (canonical frame, see module docstring)
    ax, ay : (N,) float32 roughness along the tangent and the bitangent, ax >= ay, in [0.006, 0.503]
    rho_d_gray : (N,) gray diffuse albedo from the diffuse lumitexel, >= 0
    rho_s_gray : (N,) gray specular albedo from the specular lumitexel, in [0, 10]
    rho_d_rgb, rho_s_rgb : (N, 3) per-channel albedos (from the measurements when
        given, else the gray values repeated)
    cost : (N,) final LM cost of the fine stage (sum of squared log residuals, plus the prior)
    residual_rms : (N,) RMS log residual of the specular fit (~ relative error of the fit)
    diffuse_residual_rms : (N,) RMS relative residual of the diffuse fit
    rgb_residual : (N, 3) RMS residual of the RGB solve relative to the measurements' RMS (0 if not run)
    iterations : (N,) int32 LM iterations (coarse + fine)
    status : (N,) uint8 bit flags NO_DIFFUSE, NO_SPECULAR, INIT_FALLBACK, NOT_CONVERGED, NO_SIGNAL
    residual_before, residual_after : (N,) relative RMS residual of the measurements (all patterns and
        channels) at the lumitexel fit and after the refinement (equal without it; 0 without measurements)
    refined : (N,) bool, the refinement changed the texel
    """

    normal: np.ndarray
    tangent: np.ndarray
    ax: np.ndarray
    ay: np.ndarray
    rho_d_gray: np.ndarray
    rho_s_gray: np.ndarray
    rho_d_rgb: np.ndarray
    rho_s_rgb: np.ndarray
    cost: np.ndarray
    residual_rms: np.ndarray
    diffuse_residual_rms: np.ndarray
    rgb_residual: np.ndarray
    iterations: np.ndarray
    status: np.ndarray
    residual_before: np.ndarray
    residual_after: np.ndarray
    refined: np.ndarray

    @property
    def bitangent(self) -> np.ndarray:
        """(N, 3) ``n x t``."""
        return np.cross(self.normal, self.tangent)

    def __len__(self) -> int:
        return int(self.ax.shape[0])


_FLOAT_FIELDS = {"normal", "tangent", "ax", "ay", "rho_d_gray", "rho_s_gray", "rho_d_rgb", "rho_s_rgb",
                 "residual_before", "residual_after"}


def _empty_result(N: int) -> dict:
    return {
        "normal": np.zeros((N, 3)),
        "tangent": np.zeros((N, 3)),
        "ax": np.zeros(N),
        "ay": np.zeros(N),
        "rho_d_gray": np.zeros(N),
        "rho_s_gray": np.zeros(N),
        "rho_d_rgb": np.zeros((N, 3)),
        "rho_s_rgb": np.zeros((N, 3)),
        "cost": np.zeros(N),
        "residual_rms": np.zeros(N),
        "diffuse_residual_rms": np.zeros(N),
        "rgb_residual": np.zeros((N, 3)),
        "iterations": np.zeros(N, np.int32),
        "status": np.zeros(N, np.uint8),
        "residual_before": np.zeros(N),
        "residual_after": np.zeros(N),
        "refined": np.zeros(N, bool),
    }


# ----------------------------------------------------------------------------- context
_CACHE_LOCK = threading.Lock()
_RIG_KEYS: dict = {}  # id(rig) -> (weakref, content key)
_RIG_TABLES: "OrderedDict[str, dict]" = OrderedDict()  # content key -> tables, last used last
_CACHE_RIGS = 4
TABLE_MIN_TEXELS = 32  # fewer texels than this use the exact per-LED group basis


def _rig_key(rig: Rig) -> str:
    """A content hash of the rig's geometry (cached per rig object)."""
    entry = _RIG_KEYS.get(id(rig))
    if entry is not None and entry[0]() is rig:
        return entry[1]
    h = hashlib.sha1()
    for name in ("led_positions_mm", "led_normals", "led_intensity", "camera_centre_mm", "angular_cos", "angular_value"):
        a = getattr(rig, name)
        h.update(name.encode())
        if a is not None:
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
    gm = np.asarray(rig.group_matrix)
    h.update(np.ascontiguousarray(np.argmax(gm, axis=1)).tobytes())
    key = h.hexdigest()
    try:
        ref = weakref.ref(rig)
    except TypeError:  # pragma: no cover - dataclasses support weak references
        return key
    _RIG_KEYS[id(rig)] = (ref, key)
    return key


def _rig_tables(rig: Rig) -> dict:
    """The per-rig cache entry (LED tables, group layout, interpolation tables); most recent rigs kept."""
    key = _rig_key(rig)
    entry = _RIG_TABLES.get(key)
    if entry is None:
        entry = {"leds": {}, "layout": GroupLayout.build(rig), "tables": {}}
        _RIG_TABLES[key] = entry
        while len(_RIG_TABLES) > _CACHE_RIGS:
            _RIG_TABLES.popitem(last=False)
    _RIG_TABLES.move_to_end(key)
    return entry


def led_tables(rig: Rig, k: int | None = None) -> LedTables:
    """The fit's LED selection tables of ``rig`` (cached per rig content), ``k`` core neighbours (default the fine core)."""
    k = int(k if k is not None else max(FitConfig().k_core_fine, FitConfig().k_core_coarse))
    with _CACHE_LOCK:
        entry = _rig_tables(rig)
        tables = entry["leds"].get(k)
        if tables is None:
            tables = entry["leds"][k] = LedTables.build(rig, k)
    return tables


@dataclass
class FitContext:
    """Per-rig tables shared by all chunks (built once, sent once to each worker).

    Built by :meth:`build`, which caches the tables per rig (by content) so that a
    pipeline calling :func:`fit_lumitexels` chunk by chunk builds them once.
    """

    rig: Rig
    config: FitConfig
    leds: LedTables
    layout: GroupLayout
    table: GroupBasisTable | None
    patterns: np.ndarray | None = None
    led_intensity_rgb: np.ndarray | None = None
    refine_leds: LedTables | None = None  # the refinement's neighbour tables (k_leds neighbours per LED)
    rig_key: str = ""

    @classmethod
    def build(cls, rig: Rig, config: FitConfig, positions_mm, patterns=None, led_intensity_rgb=None) -> "FitContext":
        k = max(config.k_core_fine, config.k_core_coarse)
        p = np.asarray(positions_mm, np.float64)
        with _CACHE_LOCK:
            entry = _rig_tables(rig)
            leds = entry["leds"].get(k)
            if leds is None:
                leds = entry["leds"][k] = LedTables.build(rig, k)
            layout = entry["layout"]
            table = None
            if p.shape[0] > 0 and np.ptp(p[:, 2]) < 1e-6:
                tkey = (float(p[0, 2]), float(config.table_spacing_mm))
                cached = entry["tables"].get(tkey)
                if cached is not None and cached.covers(p):
                    table = cached
                else:
                    lo, hi = p[:, :2].min(0), p[:, :2].max(0)
                    if cached is not None:  # grow the cached table, reusing its nodes
                        lo = np.minimum(lo, [cached.x0 + cached.spacing, cached.y0 + cached.spacing])
                        ny, nx = cached.values.shape[:2]
                        hi = np.maximum(hi, [cached.x0 + (nx - 3) * cached.spacing, cached.y0 + (ny - 3) * cached.spacing])
                    if p.shape[0] >= TABLE_MIN_TEXELS:  # nodes are cached: they pay off over later calls
                        table = GroupBasisTable.build(
                            rig, layout, lo, hi, tkey[0], tkey[1], previous=cached
                        )
                        entry["tables"][tkey] = table
            refine_leds = None
            if config.refine is not None:
                kr = int(config.refine.k_leds)
                refine_leds = entry["leds"].get(kr)
                if refine_leds is None:
                    refine_leds = entry["leds"][kr] = LedTables.build(rig, kr)
        return cls(rig, config, leds, layout, table, patterns, led_intensity_rgb, refine_leds, _rig_key(rig))


# ----------------------------------------------------------------------------- canonical frame
def canonical_frame(frame, ax, ay, iso_tolerance):
    """(tangent, bitangent, normal, ax, ay) in the canonical form of the module docstring.

    ``frame`` (N, 3, 3) columns t, b, n; ``ax`` along t.
    """
    t, b, n = frame[:, :, 0].copy(), frame[:, :, 1].copy(), frame[:, :, 2].copy()
    swap = ax < ay
    t, b = np.where(swap[:, None], b, t), np.where(swap[:, None], -t, b)
    ax, ay = np.where(swap, ay, ax), np.where(swap, ax, ay)
    iso = ax < ay * (1.0 + iso_tolerance)
    if iso.any():
        fb = orthonormal_frame(n[iso])
        t[iso] = fb[:, :, 0]
    flip = (t[:, 0] < 0) | ((t[:, 0] == 0) & (t[:, 1] < 0))
    t = np.where(flip[:, None], -t, t)
    t = t - np.sum(t * n, -1, keepdims=True) * n
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    b = np.cross(n, t)
    return t, b, n, ax, ay


# ----------------------------------------------------------------------------- one chunk
def _prior(frame_n, cov, sigma_s, floor_rad):
    """Prior basis (N, 3, 2) and whitening (N, 2, 2) for the normal, scaled by the data noise ``sigma_s``."""
    fb = orthonormal_frame(frame_n)
    E = fb[:, :, :2]
    C = np.einsum("nki,nkl,nlj->nij", E, cov, E) + (floor_rad**2) * np.eye(2)
    lam, V = np.linalg.eigh(C)
    lam = np.maximum(lam, 1e-30)
    W = np.einsum("nik,nk,njk->nij", V, 1.0 / np.sqrt(lam), V)  # C^(-1/2)
    return E, W * sigma_s[:, None, None]


def _stage_data(rig, positions, wo, y_full, sel, eps_rel):
    wi, g = gathered_light_geometry(rig, positions, sel.index)
    y = np.take_along_axis(y_full, sel.index, axis=1).astype(np.float32)
    y = np.where(sel.valid, y, np.float32(0))
    eps = eps_rel * np.max(y, axis=1).astype(np.float64) + 1e-30
    log_y = np.log(y + eps[:, None].astype(np.float32))
    data = LobeData(wi=wi, g=g, wo=wo, log_y=log_y, eps=eps, w=sel.valid.astype(np.float32))
    return data, y


def _fit_specular(ctx: FitContext, positions, wo, y_full, n_trial, diffuse_ok, diffuse_cov):
    """The specular lobe of texels that have one; returns per-texel arrays."""
    cfg = ctx.config
    rig = ctx.rig
    N = positions.shape[0]
    coarse, fine = select_leds(
        y_full, ctx.leds, cfg.k_core_fine, (cfg.k_spread_coarse, cfg.k_spread_fine), cfg.tau,
        restrict=cfg.candidates == "coarse-window",
    )
    kc = cfg.k_core_coarse
    coarse.index = np.concatenate([coarse.index[:, :kc], coarse.index[:, cfg.k_core_fine :]], 1)
    coarse.valid = np.concatenate([coarse.valid[:, :kc], coarse.valid[:, cfg.k_core_fine :]], 1)
    d1, y1 = _stage_data(rig, positions, wo, y_full, coarse, cfg.eps_rel)
    # trial frame: the diffuse normal, else the half vector of the brightest LED
    n_half = half_vector(d1.wi[:, 0], wo)
    n0 = np.where(diffuse_ok[:, None], n_trial, n_half)
    frame0 = orthonormal_frame(n0)
    a0 = np.full(N, ALPHA_START)
    frame, ax, ay, rho_s, ok = closed_form_lobe(d1.wi, d1.g, wo, y1, coarse.valid, frame0, a0, a0, passes=cfg.init_passes)
    dev_ok = np.sum(frame[:, :, 2] * n0, -1) > np.cos(np.radians(cfg.init_max_deviation_deg))
    ok &= dev_ok | ~diffuse_ok
    frame = np.where(ok[:, None, None], frame, frame0)
    ax, ay = np.where(ok, ax, ALPHA_START), np.where(ok, ay, ALPHA_START)
    # rho_s where the closed form gave none: match the brightest selected LED
    S = specular_local(to_local(frame, d1.wi), to_local(frame, wo), d1.g, ax, ay)
    Smax = np.max(np.where(coarse.valid, S, 0.0), axis=1)
    rho_fb = np.where(Smax > 0, np.max(y1, 1) / np.where(Smax > 0, Smax, 1.0), 1.0)
    rho_s = np.where(ok & (rho_s > 0), rho_s, np.clip(rho_fb, 1e-9, RHO_S_MAX))
    state = LobeState(frame, np.log(ax), np.log(ay), np.log(rho_s))
    use_prior = cfg.normal_prior & diffuse_ok
    floor_rad = np.radians(cfg.prior_floor_deg)

    def with_prior(data, sigma):
        if not use_prior.any():
            return data
        E, W = _prior(n_trial, diffuse_cov, sigma, floor_rad)
        data.prior_basis = E
        data.prior_whiten = np.where(use_prior[:, None, None], W, 0.0)
        return data

    n_valid1 = np.maximum(coarse.valid.sum(1), 7)
    r0 = d1.w * (np.log(np.exp(state.ls)[:, None] * S + d1.eps[:, None]) - d1.log_y)
    sigma0 = np.clip(np.sqrt(np.sum(r0 * r0, 1) / (n_valid1 - 6)), 1e-4, 1.0)
    d1 = with_prior(d1, sigma0)
    state, rep1 = levenberg_marquardt(d1, state, cfg.coarse_iterations)
    sigma1 = np.clip(np.sqrt(rep1.cost / (n_valid1 - 6)), 1e-4, 1.0)
    d2, _ = _stage_data(rig, positions, wo, y_full, fine, cfg.eps_rel)
    d2 = with_prior(d2, sigma1)
    state, rep = levenberg_marquardt(d2, state, cfg.fine_iterations)
    cost, iters, converged = rep.cost, rep1.iterations + rep.iterations, rep.converged
    data_cost, n_used = rep.data_cost, fine.valid.sum(1)
    if cfg.polish_iterations > 0:
        n_valid2 = np.maximum(fine.valid.sum(1), 7)
        sigma2 = np.clip(np.sqrt(rep.cost / (n_valid2 - 6)), 1e-4, 1.0)
        for bucket, sel_all in lit_leds(y_full, ctx.leds, cfg.polish_tau, cfg.polish_cap):
            step = max(1, (1 << 20) // sel_all.index.shape[1])  # bounded memory: ~1M LED slots at a time
            for s in range(0, bucket.size, step):
                texels = bucket[s : s + step]
                sel = Selection(sel_all.index[s : s + step], sel_all.valid[s : s + step])
                d3, _ = _stage_data(rig, positions[texels], wo[texels], y_full[texels], sel, cfg.eps_rel)
                if use_prior.any():
                    E, W = _prior(n_trial[texels], diffuse_cov[texels], sigma2[texels], floor_rad)
                    d3.prior_basis = E
                    d3.prior_whiten = np.where(use_prior[texels, None, None], W, 0.0)
                st3, rep3 = levenberg_marquardt(d3, state.take(texels), cfg.polish_iterations)
                state.put(texels, st3)
                cost[texels], data_cost[texels] = rep3.cost, rep3.data_cost
                n_used[texels] = sel.valid.sum(1)
                converged[texels] |= rep3.converged
                iters[texels] += rep3.iterations
    # RMS of the data residuals of the last stage (without the prior rows)
    rms = np.sqrt(data_cost / np.maximum(n_used, 1))
    status = np.where(ok, 0, INIT_FALLBACK) | np.where(converged, 0, NOT_CONVERGED)
    return state, cost, rms, iters, status.astype(np.uint8)


def _all_finite(a) -> bool:
    """Whether every value of ``a`` is finite; float32 in one pass (their float64 sum cannot overflow)."""
    a = np.asarray(a)
    if a.dtype in (np.float32, np.float16):
        return bool(np.isfinite(np.add.reduce(a.ravel(), dtype=np.float64)))
    return bool(np.all(np.isfinite(a)))


def fit_chunk(ctx: FitContext, positions_mm, diffuse, specular, measurements_rgb=None) -> dict:
    """Fit one chunk of texels; returns the :class:`FitResult` fields as a dict of arrays."""
    cfg = ctx.config
    rig = ctx.rig
    pos = np.asarray(positions_mm, np.float64)
    N = pos.shape[0]
    out = _empty_result(N)
    if N == 0:
        return out
    for name, a in (("diffuse", diffuse), ("specular", specular), ("measurements_rgb", measurements_rgb)):
        if a is not None and not _all_finite(a):
            raise InputError(f"{name} holds NaN or infinite values")
    diffuse = np.maximum(diffuse, 0)
    specular = np.maximum(specular, 0)
    wo = view_direction(rig, pos).astype(np.float64)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    if ctx.table is not None and ctx.table.covers(pos):
        A, u, cone = ctx.table(pos)
    else:
        A, u, cone = group_basis(rig, ctx.layout, pos)
    dfit = fit_diffuse(A, u, cone, diffuse, wo)
    y_full = specular
    ymax = np.max(y_full, axis=1)
    has_spec = ymax > cfg.specular_floor
    status = np.where(dfit.ok, 0, NO_DIFFUSE).astype(np.uint8)
    normal = np.where(dfit.ok[:, None], dfit.normal, np.array([0.0, 0.0, 1.0]))
    frame = orthonormal_frame(normal)
    ax = np.full(N, ALPHA_MAX)
    ay = np.full(N, ALPHA_MAX)
    rho_s = np.zeros(N)
    idx = np.nonzero(has_spec)[0]
    if idx.size:
        state, cost, rms, iters, st = _fit_specular(
            ctx, pos[idx], wo[idx], y_full if idx.size == N else y_full[idx], dfit.normal[idx], dfit.ok[idx],
            dfit.normal_cov[idx]
        )
        frame[idx] = state.frame
        ax[idx], ay[idx], rho_s[idx] = np.exp(state.la), np.exp(state.lb), np.exp(state.ls)
        out["cost"][idx], out["residual_rms"][idx], out["iterations"][idx] = cost, rms, iters
        status[idx] |= st
    status |= np.where(has_spec, 0, NO_SPECULAR).astype(np.uint8)
    facing = np.sum(frame[:, :, 2] * wo, -1) > 0
    no_signal = (~dfit.ok & ~has_spec) | ~facing
    status |= np.where(no_signal, NO_SIGNAL, 0).astype(np.uint8)
    t, b, n, ax, ay = canonical_frame(frame, ax, ay, cfg.iso_tolerance)
    rho_d = np.where(dfit.ok, dfit.rho_d, 0.0)
    moved = np.flatnonzero(dfit.ok & has_spec & ~no_signal)  # the lobe fit moved the normal: rho_d at the final one
    if moved.size:
        r, ok = rho_d_at(A[moved], u[moved], cone[moved], diffuse[moved], n[moved])
        rho_d[moved] = np.where(ok, r, rho_d[moved])
    rho_s = np.where(no_signal, 0.0, rho_s)
    out.update(normal=n, tangent=t, ax=ax, ay=ay, rho_d_gray=rho_d, rho_s_gray=rho_s)
    out["diffuse_residual_rms"] = np.sqrt(dfit.cost / np.maximum(dfit.n_used, 1))
    out["status"] = status
    if measurements_rgb is not None:
        upper = (cfg.rho_d_max, cfg.rho_s_max)
        rd, rs, res, a0, b0 = rgb_albedo(
            rig, pos, n, t, ax, ay, measurements_rgb, ctx.patterns, ctx.led_intensity_rgb, upper=upper,
            return_basis=True
        )
        out["rho_d_rgb"], out["rho_s_rgb"], out["rgb_residual"] = rd, rs, res
        meas = np.asarray(measurements_rgb, np.float64)
        ch = np.sqrt(np.mean(meas * meas, axis=1))  # (N, 3) each channel's RMS measurement
        tot = np.sqrt(np.sum(ch * ch, 1))
        out["residual_before"] = np.where(tot > 0, np.sqrt(np.sum((res * ch) ** 2, 1)) / np.where(tot > 0, tot, 1), 0.0)
        out["residual_after"] = out["residual_before"].copy()
        live = np.flatnonzero(~no_signal & (tot > 0))
        if cfg.refine is not None:  # texels at the noise floor already explain their photographs
            live = live[out["residual_before"][live] >= cfg.refine.min_residual]
        if cfg.refine is not None and live.size:
            hi = np.array([np.inf if u is None else float(u) for u in upper])
            r = refine_texels(cfg.refine, rig, ctx.rig_key, ctx.layout, ctx.refine_leds.coarse,
                              ctx.refine_leds.neighbours, albedo_weights(rig, ctx.patterns, ctx.led_intensity_rgb),
                              pos[live], wo[live], n[live], t[live], ax[live], ay[live], rd[live], rs[live],
                              meas[live], a0[live], b0[live], hi)
            frame_r = np.stack([r["tangent"], np.cross(r["normal"], r["tangent"]), r["normal"]], -1)
            t[live], _, n[live], ax[live], ay[live] = canonical_frame(frame_r, r["ax"], r["ay"], cfg.iso_tolerance)
            out.update(normal=n, tangent=t, ax=ax, ay=ay)
            out["rho_d_rgb"][live], out["rho_s_rgb"][live] = r["rho_d"], r["rho_s"]
            out["residual_after"][live] = r["residual_after"]
            out["refined"][live] = r["refined"]
    else:
        out["rho_d_rgb"] = np.repeat(rho_d[:, None], 3, 1)
        out["rho_s_rgb"] = np.repeat(rho_s[:, None], 3, 1)
    return out


# ----------------------------------------------------------------------------- pool
_WORKER_CTX: FitContext | None = None
_POOL = None
_POOL_KEY = None
_POOL_USERS = 0
_POOL_LOCK = threading.Lock()


def _worker_init(ctx: FitContext, started=None) -> None:
    global _WORKER_CTX
    worker_signals()  # Ctrl-C is the parent's: it ends the pool (shutdown_pool)
    _WORKER_CTX = ctx
    if started is not None:  # hold every worker until all have started (see _spawn_pool)
        started.wait(timeout=120)


_WORKER_SHM: dict = {}  # name -> SharedMemory attached in this worker, most recently used last


def _shared_view(ref):
    """The array behind ``ref = (name, offset, shape, dtype)``, attaching its shared memory once.

    The parent reuses its blocks from call to call (``_take_block``), so a worker keeps
    the last ``_WORKER_ATTACHED`` attached (their pages stay mapped) and lets go of older ones.
    """
    from multiprocessing import shared_memory

    name, offset, shape, dtype = ref
    shm = _WORKER_SHM.pop(name, None)
    if shm is None:
        while len(_WORKER_SHM) >= _WORKER_ATTACHED:
            _WORKER_SHM.pop(next(iter(_WORKER_SHM))).close()
        # the parent owns and unlinks the block (spawned workers share its resource tracker)
        shm = shared_memory.SharedMemory(name=name)
    _WORKER_SHM[name] = shm
    return np.ndarray(shape, dtype=dtype, buffer=shm.buf, offset=offset)


def _worker_run(args):
    start, end, table, pos, dif, spe_ref, meas = args
    ctx = replace(_WORKER_CTX, table=table)
    spe = _shared_view(spe_ref)[start:end]
    return start, fit_chunk(ctx, pos, dif, spe, meas)


def _digest(a) -> str:
    return "-" if a is None else hashlib.sha1(np.ascontiguousarray(a).tobytes()).hexdigest()


def _worker_ready() -> None:
    """A no-op task: one per worker makes the executor start them all (see :func:`_spawn_pool`)."""


def _spawn_pool(workers: int, static: FitContext):
    """A ``ProcessPoolExecutor`` of ``workers`` spawned processes, all started before this returns.

    Not a ``multiprocessing.Pool``: a Pool replaces a worker killed from outside (the
    kernel's out-of-memory killer, say) and waits forever for the task it held, while
    the executor fails every pending task with ``BrokenProcessPool`` (:func:`_results`).

    A spawn-context executor starts a worker inside a ``submit`` that finds none idle,
    so one no-op task per worker is submitted here, inside the block where children
    start single-threaded and without SIGINT (svbrdf_tool._pools).  Each worker's
    initializer waits at a barrier until all have started, so none can become idle (and
    spare a later submit its start) before the last one exists; later submits, made
    beside other threads, then start nothing and change no environment variable.
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    context = mp.get_context("spawn")
    started = context.Barrier(workers)
    ex = ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init, initargs=(static, started))
    try:
        with single_threaded_children(), sigint_blocked():
            for _ in range(workers):
                ex.submit(_worker_ready)
    except BaseException:  # a failed start, or the Ctrl-C sigint_blocked held: end the workers started so far
        _end_pool(ex)
        raise
    return ex


def _end_pool(ex) -> None:
    """End the executor ``ex`` now: workers killed (running tasks abandoned), then shut down.

    Killing first makes the executor fail every pending task with ``BrokenProcessPool``,
    so another thread waiting on the same pool gets an error, never a hang (cancelled
    futures would leave its ``wait`` waiting).
    """
    procs = list((getattr(ex, "_processes", None) or {}).values())
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=10)
    ex.shutdown(wait=False)


def _results(ex, tasks):
    """``(start, part)`` of each task as the workers finish them; one :class:`SvbrdfError` if a worker died."""
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    try:
        futures = {ex.submit(_worker_run, t) for t in tasks}
        while futures:
            done, futures = wait(futures, return_when=FIRST_COMPLETED)
            for f in done:
                yield f.result()
    except BrokenProcessPool:
        raise SvbrdfError("a fitting worker process ended abruptly (killed by the system, e.g. for lack of memory, "
                          "or ended with a failed or interrupted call sharing the pool); try fewer --workers or a "
                          "smaller --chunk") from None
    except RuntimeError as e:  # submit to a pool that another thread's failed call has just shut down
        if "shutdown" not in str(e):
            raise
        raise SvbrdfError("the fitting pool was ended by a failed or interrupted call sharing it") from None

def _pool_for(workers: int, ctx: FitContext):
    """``(pool, shared)``: a process pool for ``ctx`` (its interpolation table travels with each task).

    The shared pool is kept for later calls with the same rig, configuration,
    patterns and LED colours (spawning costs ~1 s); :func:`shutdown_pool` ends it,
    and it ends with this process.  A call from another thread while the shared
    pool is busy with other settings gets a private pool (``shared`` False), which
    the caller ends.
    """
    global _POOL, _POOL_KEY, _POOL_USERS

    key = (workers, _rig_key(ctx.rig), ctx.config, _digest(ctx.patterns), _digest(ctx.led_intensity_rgb))
    static = replace(ctx, table=None)
    with _POOL_LOCK:
        if _POOL is not None and _POOL_KEY == key:
            _POOL_USERS += 1
            return _POOL, True
        if _POOL is not None and _POOL_USERS > 0:
            return _spawn_pool(workers, static), False
        if _POOL is not None:
            _end_pool(_POOL)
        _POOL, _POOL_KEY, _POOL_USERS = _spawn_pool(workers, static), key, 1
        return _POOL, True


def _release_pool(pool, shared: bool, failed: bool) -> None:
    global _POOL_USERS
    if not shared:
        _end_pool(pool)
        return
    with _POOL_LOCK:
        _POOL_USERS -= 1
    if failed:
        shutdown_pool()  # a failed or interrupted call leaves no busy workers behind


def shutdown_pool() -> None:
    """End the worker processes kept by ``fit_lumitexels(..., workers > 1)`` and free their shared memory."""
    global _POOL, _POOL_KEY, _POOL_USERS
    with _POOL_LOCK:
        if _POOL is not None:
            _end_pool(_POOL)
        _POOL, _POOL_KEY, _POOL_USERS = None, None, 0
    _free_blocks(keep=0)


# The specular lumitexels reach the workers through a shared-memory block.  A block is kept for the next call
# (a pipeline fits chunk after chunk): a fresh 400 MB block costs ~0.25 s of page faults here, a reused one 0.04 s.
_SHM_LOCK = threading.Lock()
_SHM_FREE: list = []
_SHM_KEEP = 1  # blocks kept between calls
_WORKER_ATTACHED = 2  # blocks a worker keeps mapped (calls from two threads may alternate two)


def _take_block(nbytes: int):
    """A shared-memory block of at least ``nbytes``: a kept one when one is large enough, else a new one."""
    from multiprocessing import shared_memory

    with _SHM_LOCK:
        fits = [i for i, b in enumerate(_SHM_FREE) if b.size >= nbytes]
        if fits:
            return _SHM_FREE.pop(min(fits, key=lambda i: _SHM_FREE[i].size))
    return shared_memory.SharedMemory(create=True, size=max(int(nbytes), 1))


def _give_block(block) -> None:
    """Keep ``block`` for a later call (the smallest are let go beyond ``_SHM_KEEP``)."""
    with _SHM_LOCK:
        _SHM_FREE.append(block)
    _free_blocks(keep=_SHM_KEEP)


def _free_blocks(keep: int) -> None:
    with _SHM_LOCK:
        _SHM_FREE.sort(key=lambda b: b.size)
        drop = _SHM_FREE[: max(len(_SHM_FREE) - keep, 0)]
        del _SHM_FREE[: len(drop)]
    for block in drop:
        block.close()
        block.unlink()


atexit.register(shutdown_pool)


def _check_inputs(rig, positions_mm, diffuse, specular, measurements_rgb, patterns):
    L, G = rig.n_leds, rig.n_groups
    positions_mm = np.asarray(positions_mm)
    if positions_mm.ndim != 2 or positions_mm.shape[1] != 3:
        raise InputError(f"positions_mm must be (N, 3), got {positions_mm.shape}")
    N = positions_mm.shape[0]
    diffuse, specular = np.asarray(diffuse), np.asarray(specular)
    if diffuse.shape != (N, G):
        raise InputError(f"diffuse lumitexels must be (N, G) = ({N}, {G}) for this device, got {diffuse.shape}")
    if specular.shape != (N, L):
        raise InputError(f"specular lumitexels must be (N, L) = ({N}, {L}) for this device, got {specular.shape}")
    if not np.all(np.isfinite(positions_mm)):
        raise InputError("positions_mm holds NaN or infinite values")
    if (measurements_rgb is None) != (patterns is None):
        raise InputError("measurements_rgb and patterns go together: give both or neither")
    if measurements_rgb is not None:
        measurements_rgb, patterns = np.asarray(measurements_rgb), np.asarray(patterns)
        if patterns.ndim != 2 or patterns.shape[1] != L:
            raise InputError(f"patterns must be (K, L) with L = {L}, got {patterns.shape}")
        K = patterns.shape[0]
        if measurements_rgb.shape != (N, K, 3):
            raise InputError(f"measurements_rgb must be (N, K, 3) = ({N}, {K}, 3), got {measurements_rgb.shape}")
    return positions_mm, diffuse, specular, measurements_rgb, patterns


def fit_lumitexels(
    rig: Rig,
    positions_mm,
    diffuse,
    specular,
    measurements_rgb=None,
    patterns=None,
    workers: int = 1,
    progress=None,
    config: FitConfig | None = None,
    led_intensity_rgb=None,
) -> FitResult:
    """Fit anisotropic GGX (docs/design.md section 3) to decoded lumitexels, per texel.

    Parameters
    ----------
    rig : :class:`svbrdf_tool.physics.Rig` (``Rig.from_device(device)``), numpy
    positions_mm : (N, 3) texel positions, world frame, mm
    diffuse : (N, G) diffuse lumitexels (group means at rho_d = 1 scaled by rho_d), device units
    specular : (N, L) specular lumitexels (per LED), device units
    measurements_rgb : (N, K, 3) or None, RGB measurements under ``patterns``, device units
    patterns : (K, L) or None, the physical patterns of the measurements, values in [0, 1]
    workers : processes (1: run in this process)
    progress : None, or an object with ``update(n_texels)`` (e.g. :class:`svbrdf_tool.progress.Progress`)
    config : :class:`FitConfig` (defaults if None)
    led_intensity_rgb : (L, 3) or None, the device's RGB LED intensities for the RGB
        solve (``Device.led_intensity``); None means every channel has the rig's gray intensity

    Returns
    -------
    :class:`FitResult`; negative lumitexel values are clipped to 0 first.  With
    ``workers > 1`` the worker processes, and the shared-memory block that carries
    the specular lumitexels to them, are kept for later calls with the same rig and
    settings (:func:`shutdown_pool` ends them).

    Raises
    ------
    InputError : shapes that do not match the rig, non-finite values, or
        measurements without patterns.
    """
    cfg = config or FitConfig()
    if cfg.candidates not in ("all", "coarse-window"):
        raise InputError(f"FitConfig.candidates must be 'all' or 'coarse-window', got {cfg.candidates!r}")
    positions_mm, diffuse, specular, measurements_rgb, patterns = _check_inputs(
        rig, positions_mm, diffuse, specular, measurements_rgb, patterns
    )
    N = positions_mm.shape[0]
    ctx = FitContext.build(rig, cfg, positions_mm, patterns, led_intensity_rgb)
    res = _empty_result(N)
    chunks = [(s, min(s + cfg.chunk, N)) for s in range(0, N, max(int(cfg.chunk), 1))]

    def store(start, part):
        n = part["ax"].shape[0]
        for k, v in part.items():
            res[k][start : start + n] = v
        if progress is not None:
            progress.update(n)

    if workers <= 1 or len(chunks) <= 1:
        with blas_single_threaded():  # as the pool's workers: the same last bits (svbrdf_tool._pools)
            for s, e in chunks:
                meas = None if measurements_rgb is None else measurements_rgb[s:e]
                store(s, fit_chunk(ctx, positions_mm[s:e], diffuse[s:e], specular[s:e], meas))
    else:
        pool, shared = _pool_for(int(workers), ctx)
        # the specular lumitexels (most of the data) go through shared memory, not pickles
        spe = np.asarray(specular, np.float32)
        shm = _take_block(spe.nbytes)
        failed = True
        try:
            np.ndarray(spe.shape, np.float32, buffer=shm.buf)[...] = spe
            ref = (shm.name, 0, spe.shape, np.float32)
            tasks = (
                (s, e, ctx.table, positions_mm[s:e], diffuse[s:e], ref, None if measurements_rgb is None else measurements_rgb[s:e])
                for s, e in chunks
            )
            for start, part in _results(pool, tasks):
                store(start, part)
            failed = False
        finally:
            _release_pool(pool, shared, failed)
            _give_block(shm)
    out = {k: (v.astype(np.float32) if k in _FLOAT_FIELDS else v) for k, v in res.items()}
    return FitResult(**out)
