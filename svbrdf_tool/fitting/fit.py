"""The GGX fit of decoded lumitexels: ``fit_lumitexels``, the algorithm stage by stage.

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

Work is split into chunks of texels (:func:`fit_chunk` runs the stages above on
one); with ``workers > 1`` the chunks go to the worker processes of :mod:`.pool`
(spawned, one BLAS/OpenMP thread each; the specular lumitexels travel through
shared memory).  Method, conventions and measured figures: docs/fitting.md.
"""

from __future__ import annotations

import hashlib
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from .._pools import blas_single_threaded
from ..device.leds import CORE_NEIGHBOURS, LedTables, led_tables
from ..errors import InputError
from ..physics import ALPHA_MAX, RHO_D_MAX, RHO_S_MAX, frame_matrix, half_vector, orthogonal_tangent, view_direction
from ..physics.kernels import led_geometry, specular_local, to_local
from ..physics.lumitexel import Rig
from . import pool
from .albedo import albedo_weights, rgb_albedo
from .diffuse import GroupBasisTable, GroupLayout, fit_diffuse, group_basis, rho_d_at
from .init import ALPHA_START, closed_form_lobe
from .leds import Selection, lit_leds, select_leds
from .lm import N_PARAMS, LobeData, LobeState, levenberg_marquardt
from .refine import RefineConfig, refine_texels

# status bits (FitResult.status)
NO_DIFFUSE = 1  #: no usable diffuse signal: rho_d = 0, normal from the specular lobe
NO_SPECULAR = 2  #: no specular signal: rho_s = 0, ax = ay = ALPHA_MAX, normal from the diffuse fit
INIT_FALLBACK = 4  #: the closed-form initialisation was rejected; LM started from the trial frame
NOT_CONVERGED = 8  #: the last LM stage stopped while its steps still lowered the cost by > 0.1 %
NO_SIGNAL = 16  #: neither lumitexel carries a signal (or the camera is below the surface)

SIGMA_LOG_RANGE = (1e-4, 1.0)
"""Bounds of a texel's noise estimate (RMS log residual per degree of freedom) that scales its normal prior."""
RHO_S_PEAK_MIN = 1e-9
"""Smallest ``rho_s`` of the start that matches the brightest LED (where the closed form gave none)."""
POLISH_SLOTS = 1 << 20
"""LED slots (texels x LEDs) per block of the polishing stage: its memory is bounded (~1 M slots at a time)."""


@dataclass(frozen=True)
class FitConfig:
    """Settings of the fit (recorded in reports)."""

    k_core_coarse: int = 16
    """LEDs around the peak in the coarse stage."""
    k_core_fine: int = CORE_NEIGHBOURS
    """LEDs around the peak in the fine stage (the coarse core is its nearest part); at most the device
    tables' neighbours (:data:`~svbrdf_tool.device.leds.CORE_NEIGHBOURS`, which sparse inference holds whole)."""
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


def rig_key(rig: Rig) -> str:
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
    """The per-rig cache entry (group layout, interpolation tables); the most recent rigs kept."""
    key = rig_key(rig)
    entry = _RIG_TABLES.get(key)
    if entry is None:
        entry = {"layout": GroupLayout.build(rig), "tables": {}}
        _RIG_TABLES[key] = entry
        while len(_RIG_TABLES) > _CACHE_RIGS:
            _RIG_TABLES.popitem(last=False)
    _RIG_TABLES.move_to_end(key)
    return entry


def _diffuse_table(rig: Rig, entry: dict, layout: GroupLayout, p: np.ndarray, spacing_mm: float):
    """The cached interpolated group basis covering the texels ``p`` (N, 3), grown where they leave it.

    None where the texels are not on one plane, or too few to pay for new nodes (the exact
    per-LED group basis is used then).  Called under ``_CACHE_LOCK``.
    """
    if p.shape[0] == 0 or np.ptp(p[:, 2]) >= 1e-6:
        return None
    tkey = (float(p[0, 2]), float(spacing_mm))
    cached = entry["tables"].get(tkey)
    if cached is not None and cached.covers(p):
        return cached
    if p.shape[0] < TABLE_MIN_TEXELS:  # nodes are cached: they pay off over later calls
        return None
    lo, hi = p[:, :2].min(0), p[:, :2].max(0)
    if cached is not None:  # grow the cached table, reusing its nodes
        lo = np.minimum(lo, [cached.x0 + cached.spacing, cached.y0 + cached.spacing])
        ny, nx = cached.values.shape[:2]
        hi = np.maximum(hi, [cached.x0 + (nx - 3) * cached.spacing, cached.y0 + (ny - 3) * cached.spacing])
    table = entry["tables"][tkey] = GroupBasisTable.build(rig, layout, lo, hi, tkey[0], tkey[1], previous=cached)
    return table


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
        p = np.asarray(positions_mm, np.float64)
        leds = led_tables(rig.led_positions_mm, max(config.k_core_fine, config.k_core_coarse))
        refine_leds = None if config.refine is None else led_tables(rig.led_positions_mm, config.refine.k_leds)
        with _CACHE_LOCK:
            entry = _rig_tables(rig)
            layout = entry["layout"]
            table = _diffuse_table(rig, entry, layout, p, config.table_spacing_mm)
        return cls(rig, config, leds, layout, table, patterns, led_intensity_rgb, refine_leds, rig_key(rig))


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
        fb = frame_matrix(n[iso])
        t[iso] = fb[:, :, 0]
    flip = (t[:, 0] < 0) | ((t[:, 0] == 0) & (t[:, 1] < 0))
    t = np.where(flip[:, None], -t, t)
    t = orthogonal_tangent(t, n)
    b = np.cross(n, t)
    return t, b, n, ax, ay


# ----------------------------------------------------------------------------- the specular lobe, stage by stage
def _prior(frame_n, cov, sigma_s, floor_rad):
    """Prior basis (N, 3, 2) and whitening (N, 2, 2) for the normal, scaled by the data noise ``sigma_s``."""
    fb = frame_matrix(frame_n)
    E = fb[:, :, :2]
    C = np.einsum("nki,nkl,nlj->nij", E, cov, E) + (floor_rad**2) * np.eye(2)
    lam, V = np.linalg.eigh(C)
    lam = np.maximum(lam, 1e-30)
    W = np.einsum("nik,nk,njk->nij", V, 1.0 / np.sqrt(lam), V)  # C^(-1/2)
    return E, W * sigma_s[:, None, None]


@dataclass
class _NormalPrior:
    """The diffuse normal as a Gaussian prior of the lobe fit (its covariance, widened by ``floor_rad``)."""

    normal: np.ndarray  # (N, 3) the diffuse normal
    cov: np.ndarray  # (N, 3, 3) its least-squares covariance
    used: np.ndarray  # (N,) bool: texels with a prior
    floor_rad: float

    def attach(self, data: LobeData, sigma: np.ndarray, texels=slice(None)) -> LobeData:
        """``data`` (of the ``texels``) with the prior rows, scaled by the texels' noise ``sigma``."""
        if not self.used.any():
            return data
        E, W = _prior(self.normal[texels], self.cov[texels], sigma, self.floor_rad)
        data.prior_basis = E
        data.prior_whiten = np.where(self.used[texels, None, None], W, 0.0)
        return data


def _noise_sigma(cost, n_valid):
    """Per texel the RMS log residual per degree of freedom, ``sqrt(cost / (n - 6))``, in :data:`SIGMA_LOG_RANGE`."""
    dof = np.maximum(n_valid, N_PARAMS + 1) - N_PARAMS
    return np.clip(np.sqrt(cost / dof), *SIGMA_LOG_RANGE)


def _stage_data(rig, positions, wo, y_full, sel, eps_rel):
    """The LM data of one stage on the LEDs ``sel``, and the selected values ``y`` (N, K) float32."""
    wi, g = led_geometry(rig, positions, sel.index)
    y = np.take_along_axis(y_full, sel.index, axis=1).astype(np.float32)
    y = np.where(sel.valid, y, np.float32(0))
    eps = eps_rel * np.max(y, axis=1).astype(np.float64) + 1e-30
    log_y = np.log(y + eps[:, None].astype(np.float32))
    data = LobeData(wi=wi, g=g, wo=wo, log_y=log_y, eps=eps, w=sel.valid.astype(np.float32))
    return data, y


def _lobe_subsets(cfg: FitConfig, tables: LedTables, y_full) -> tuple[Selection, Selection]:
    """The coarse and the fine LED subsets (:func:`.leds.select_leds`); the coarse one keeps the nearest part of the core."""
    coarse, fine = select_leds(
        y_full, tables, cfg.k_core_fine, (cfg.k_spread_coarse, cfg.k_spread_fine), cfg.tau,
        restrict=cfg.candidates == "coarse-window",
    )
    kc = cfg.k_core_coarse
    coarse.index = np.concatenate([coarse.index[:, :kc], coarse.index[:, cfg.k_core_fine :]], 1)
    coarse.valid = np.concatenate([coarse.valid[:, :kc], coarse.valid[:, cfg.k_core_fine :]], 1)
    return coarse, fine


def _start_lobe(cfg: FitConfig, data: LobeData, y, valid, wo, n_trial, diffuse_ok):
    """The lobe's start: ``(state, S, closed_form_ok)``, ``S`` (N, K) its unit-albedo values on the coarse LEDs.

    The closed form (:func:`.init.closed_form_lobe`) from a trial frame (the diffuse normal,
    else the half vector of the brightest LED), rejected where its normal leaves the diffuse
    one by more than ``init_max_deviation_deg``; then the trial frame at ``ALPHA_START``, with
    ``rho_s`` matching the brightest selected LED where the closed form gave none.
    """
    N = wo.shape[0]
    n_half = half_vector(data.wi[:, 0], wo)
    n_start = np.where(diffuse_ok[:, None], n_trial, n_half)
    frame_start = frame_matrix(n_start)
    a0 = np.full(N, ALPHA_START)
    frame, ax, ay, rho_s, ok = closed_form_lobe(data.wi, data.g, wo, y, valid, frame_start, a0, a0,
                                                passes=cfg.init_passes)
    near_diffuse = np.sum(frame[:, :, 2] * n_start, -1) > np.cos(np.radians(cfg.init_max_deviation_deg))
    ok &= near_diffuse | ~diffuse_ok
    frame = np.where(ok[:, None, None], frame, frame_start)
    ax, ay = np.where(ok, ax, ALPHA_START), np.where(ok, ay, ALPHA_START)
    S = specular_local(to_local(frame, data.wi), to_local(frame, wo), data.g, ax, ay)
    S_peak = np.max(np.where(valid, S, 0.0), axis=1)
    rho_s_peak = np.where(S_peak > 0, np.max(y, 1) / np.where(S_peak > 0, S_peak, 1.0), 1.0)
    rho_s = np.where(ok & (rho_s > 0), rho_s, np.clip(rho_s_peak, RHO_S_PEAK_MIN, RHO_S_MAX))
    return LobeState(frame, np.log(ax), np.log(ay), np.log(rho_s)), S, ok


def _polish(ctx: FitContext, positions, wo, y_full, state: LobeState, prior: _NormalPrior, sigma, fine):
    """The optional last stage on every lit LED (``polish_*`` settings), in place on ``state`` and the fine report ``fine``."""
    cfg = ctx.config
    for bucket, sel_all in lit_leds(y_full, ctx.leds, cfg.polish_tau, cfg.polish_cap):
        step = max(1, POLISH_SLOTS // sel_all.index.shape[1])
        for s in range(0, bucket.size, step):
            texels = bucket[s : s + step]
            sel = Selection(sel_all.index[s : s + step], sel_all.valid[s : s + step])
            data, _ = _stage_data(ctx.rig, positions[texels], wo[texels], y_full[texels], sel, cfg.eps_rel)
            data = prior.attach(data, sigma[texels], texels)
            polished, report = levenberg_marquardt(data, state.take(texels), cfg.polish_iterations)
            state.put(texels, polished)
            fine["cost"][texels], fine["data_cost"][texels] = report.cost, report.data_cost
            fine["n_used"][texels] = sel.valid.sum(1)
            fine["converged"][texels] |= report.converged
            fine["iterations"][texels] += report.iterations


def _fit_specular(ctx: FitContext, positions, wo, y_full, n_trial, diffuse_ok, diffuse_cov):
    """The specular lobe of texels that have one: ``(state, cost, rms, iterations, status)`` per texel.

    Stages (module docstring, steps 2-4): the LED subsets, the closed-form start, LM on the
    coarse subset, LM on the fine one, and the optional polish on every lit LED; the normal
    prior of each stage is scaled by the noise the previous stage left.
    """
    cfg = ctx.config
    coarse_leds, fine_leds = _lobe_subsets(cfg, ctx.leds, y_full)
    coarse, y_coarse = _stage_data(ctx.rig, positions, wo, y_full, coarse_leds, cfg.eps_rel)
    state, S_start, init_ok = _start_lobe(cfg, coarse, y_coarse, coarse_leds.valid, wo, n_trial, diffuse_ok)
    prior = _NormalPrior(n_trial, diffuse_cov, cfg.normal_prior & diffuse_ok, np.radians(cfg.prior_floor_deg))

    n_coarse = coarse_leds.valid.sum(1)
    r_start = coarse.w * (np.log(np.exp(state.ls)[:, None] * S_start + coarse.eps[:, None]) - coarse.log_y)
    coarse = prior.attach(coarse, _noise_sigma(np.sum(r_start * r_start, 1), n_coarse))
    state, coarse_report = levenberg_marquardt(coarse, state, cfg.coarse_iterations)

    fine, _ = _stage_data(ctx.rig, positions, wo, y_full, fine_leds, cfg.eps_rel)
    fine = prior.attach(fine, _noise_sigma(coarse_report.cost, n_coarse))
    state, fine_report = levenberg_marquardt(fine, state, cfg.fine_iterations)
    last = {"cost": fine_report.cost, "data_cost": fine_report.data_cost, "n_used": fine_leds.valid.sum(1),
            "converged": fine_report.converged, "iterations": coarse_report.iterations + fine_report.iterations}

    if cfg.polish_iterations > 0:
        _polish(ctx, positions, wo, y_full, state, prior, _noise_sigma(fine_report.cost, last["n_used"]), last)
    rms = np.sqrt(last["data_cost"] / np.maximum(last["n_used"], 1))  # the last stage's data residuals, no prior rows
    status = np.where(init_ok, 0, INIT_FALLBACK) | np.where(last["converged"], 0, NOT_CONVERGED)
    return state, last["cost"], rms, last["iterations"], status.astype(np.uint8)


# ----------------------------------------------------------------------------- one chunk
def _all_finite(a) -> bool:
    """Whether every value of ``a`` is finite; float32 in one pass (their float64 sum cannot overflow)."""
    a = np.asarray(a)
    if a.dtype in (np.float32, np.float16):
        return bool(np.isfinite(np.add.reduce(a.ravel(), dtype=np.float64)))
    return bool(np.all(np.isfinite(a)))


def fit_chunk(ctx: FitContext, positions_mm, diffuse, specular, measurements_rgb=None) -> dict:
    """Fit one chunk of texels; returns the :class:`FitResult` fields as a dict of arrays.

    Stages (module docstring): the diffuse fit, the specular lobe where there is one, the
    canonical frame and ``rho_d`` at the final normal, then the measurement stage (RGB
    albedos and the optional refinement) when measurements are given.
    """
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

    # 1. the diffuse fit: normal and gray rho_d
    if ctx.table is not None and ctx.table.covers(pos):
        basis = ctx.table(pos)
    else:
        basis = group_basis(rig, ctx.layout, pos)
    dfit = fit_diffuse(*basis, diffuse, wo)
    status = np.where(dfit.ok, 0, NO_DIFFUSE).astype(np.uint8)

    # 2.-4. the specular lobe of the texels that have one
    has_spec = np.max(specular, axis=1) > cfg.specular_floor
    frame = frame_matrix(np.where(dfit.ok[:, None], dfit.normal, np.array([0.0, 0.0, 1.0])))
    ax = np.full(N, ALPHA_MAX)
    ay = np.full(N, ALPHA_MAX)
    rho_s = np.zeros(N)
    idx = np.nonzero(has_spec)[0]
    if idx.size:
        state, cost, rms, iters, lobe_status = _fit_specular(
            ctx, pos[idx], wo[idx], specular if idx.size == N else specular[idx], dfit.normal[idx], dfit.ok[idx],
            dfit.normal_cov[idx]
        )
        frame[idx] = state.frame
        ax[idx], ay[idx], rho_s[idx] = np.exp(state.la), np.exp(state.lb), np.exp(state.ls)
        out["cost"][idx], out["residual_rms"][idx], out["iterations"][idx] = cost, rms, iters
        status[idx] |= lobe_status
    status |= np.where(has_spec, 0, NO_SPECULAR).astype(np.uint8)
    facing = np.sum(frame[:, :, 2] * wo, -1) > 0
    no_signal = (~dfit.ok & ~has_spec) | ~facing
    status |= np.where(no_signal, NO_SIGNAL, 0).astype(np.uint8)

    # 5.-6. the canonical frame, and rho_d at the final normal where the lobe fit moved it
    t, b, n, ax, ay = canonical_frame(frame, ax, ay, cfg.iso_tolerance)
    rho_d = np.where(dfit.ok, dfit.rho_d, 0.0)
    moved = np.flatnonzero(dfit.ok & has_spec & ~no_signal)
    if moved.size:
        r, ok = rho_d_at(*(part[moved] for part in basis), diffuse[moved], n[moved])
        rho_d[moved] = np.where(ok, r, rho_d[moved])
    rho_s = np.where(no_signal, 0.0, rho_s)
    out.update(normal=n, tangent=t, ax=ax, ay=ay, rho_d_gray=rho_d, rho_s_gray=rho_s)
    out["diffuse_residual_rms"] = np.sqrt(dfit.cost / np.maximum(dfit.n_used, 1))
    out["status"] = status
    if measurements_rgb is None:
        out["rho_d_rgb"] = np.repeat(rho_d[:, None], 3, 1)
        out["rho_s_rgb"] = np.repeat(rho_s[:, None], 3, 1)
    else:
        _measurement_stage(ctx, out, pos, wo, no_signal, measurements_rgb)
    return out


def _measurement_stage(ctx: FitContext, out: dict, pos, wo, no_signal, measurements_rgb) -> None:
    """RGB albedos against the measurements (N, K, 3), then the optional refinement; in place on ``out``."""
    cfg = ctx.config
    rig = ctx.rig
    n, t, ax, ay = out["normal"], out["tangent"], out["ax"], out["ay"]
    upper = (cfg.rho_d_max, cfg.rho_s_max)
    rho_d, rho_s, rel_residual, basis_d, basis_s = rgb_albedo(
        rig, pos, n, t, ax, ay, measurements_rgb, ctx.patterns, ctx.led_intensity_rgb, upper=upper, return_basis=True
    )
    meas = np.asarray(measurements_rgb, np.float64)
    out["rho_d_rgb"], out["rho_s_rgb"], out["rgb_residual"] = rho_d, rho_s, rel_residual
    channel_rms = np.sqrt(np.mean(meas * meas, axis=1))  # (N, 3) each channel's RMS measurement
    total = np.sqrt(np.sum(channel_rms * channel_rms, 1))
    residual = np.where(total > 0, np.sqrt(np.sum((rel_residual * channel_rms) ** 2, 1)) / np.where(total > 0, total, 1),
                        0.0)
    out["residual_before"] = residual
    out["residual_after"] = residual.copy()
    if cfg.refine is None:
        return
    live = np.flatnonzero(~no_signal & (total > 0))
    live = live[residual[live] >= cfg.refine.min_residual]  # texels at the noise floor already explain their photographs
    if not live.size:
        return
    hi = np.array([np.inf if u is None else float(u) for u in upper])
    r = refine_texels(cfg.refine, rig, ctx.rig_key, ctx.layout, ctx.refine_leds.coarse, ctx.refine_leds.neighbours,
                      albedo_weights(rig, ctx.patterns, ctx.led_intensity_rgb), pos[live], wo[live], n[live], t[live],
                      ax[live], ay[live], rho_d[live], rho_s[live], meas[live], basis_d[live], basis_s[live], hi)
    frame = np.stack([r["tangent"], np.cross(r["normal"], r["tangent"]), r["normal"]], -1)
    t[live], _, n[live], ax[live], ay[live] = canonical_frame(frame, r["ax"], r["ay"], cfg.iso_tolerance)
    out["rho_d_rgb"][live], out["rho_s_rgb"][live] = r["rho_d"], r["rho_s"]
    out["residual_after"][live] = r["residual_after"]
    out["refined"][live] = r["refined"]


# ----------------------------------------------------------------------------- work in the pool's workers
def _fit_task(static: FitContext, args):
    """One chunk in a worker (:mod:`.pool`): ``(start, fields)``; the specular lumitexels come through shared memory."""
    start, end, table, pos, dif, spe_ref, meas = args
    spe = pool.shared_view(spe_ref)[start:end]
    return start, fit_chunk(replace(static, table=table), pos, dif, spe, meas)


def _digest(a) -> str:
    return "-" if a is None else hashlib.sha1(np.ascontiguousarray(a).tobytes()).hexdigest()


def _pool_key(workers: int, ctx: FitContext) -> tuple:
    """What a kept pool must share with a call to serve it: its workers hold the context without the table."""
    return (workers, rig_key(ctx.rig), ctx.config, _digest(ctx.patterns), _digest(ctx.led_intensity_rgb))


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
        workers_pool, shared = pool.acquire(_pool_key(int(workers), ctx), int(workers), replace(ctx, table=None))
        block = pool.take_block(specular.size * np.dtype(np.float32).itemsize)
        failed = True
        try:
            ref = pool.block_ref(block, np.asarray(specular, np.float32))
            tasks = (
                (s, e, ctx.table, positions_mm[s:e], diffuse[s:e], ref, None if measurements_rgb is None else measurements_rgb[s:e])
                for s, e in chunks
            )
            for start, part in workers_pool.results(_fit_task, tasks):
                store(start, part)
            failed = False
        finally:
            pool.release(workers_pool, shared, failed)
            pool.give_block(block)
    out = {k: (v.astype(np.float32) if k in _FLOAT_FIELDS else v) for k, v in res.items()}
    return FitResult(**out)
