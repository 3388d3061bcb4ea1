"""Measurement-space refinement: the GGX parameters that explain each texel's own photographs.

The lumitexel fit (:mod:`.fit`) matches the *decoded* lumitexels; only the RGB albedos
see the captured measurements (:mod:`.albedo`), so whatever the network decodes wrongly
passes into the maps.  This stage refines the normal, tangent, ``ax``, ``ay`` and the
six RGB albedos of each texel against its K x 3 captured measurements, with the
lumitexel fit as a Gaussian prior (a MAP estimate)::

    min  sum_{k,c} ((m_kc - rho_d,c A_kc(theta) - rho_s,c B_kc(theta)) / s_kc)^2
         + |omega_n / sigma_rot|^2 + (omega_t / sigma_tan)^2 + |(log a - log a_0) / sigma_log_alpha|^2

``theta = (frame, log ax, log ay)``; the frame moves by rotations ``omega`` about its own
axes (``omega_n`` the two that tilt the normal, ``omega_t`` the one about it), as in
:mod:`.lm`.  ``A_kc, B_kc`` are the unit-albedo diffuse and specular measurements of
pattern k in channel c (docs/design.md section 3: the lumitexel times the pattern,
summed over the LEDs).  For each ``theta`` the albedos are solved exactly (per channel a
bounded 2 x 2 least-squares problem, :func:`.albedo.box_lsq_2`: variable projection), so
Levenberg-Marquardt runs over five parameters only.

**Noise weights.**  ``s_kc = sigma_rel |m_kc| + floor max_k |m_kc|``: relative errors,
as an HDR merge gives (each pixel comes from the exposure that fills it, so its shot
noise is a roughly constant fraction of its value), with a floor for the darkest
patterns of a channel (docs/fitting.md, "Refinement", measures the choice).

**The forward model, exact where it starts.**  Evaluating ``A`` and ``B`` on all L LEDs
for every trial step would cost an all-LED pass each (the RGB albedo solve already pays
one, at the lumitexel fit's parameters ``theta_0``, and returns ``a_0 = A(theta_0)``,
``b_0 = B(theta_0)``).  The refinement uses::

    A(theta) = a_0 + Ahat(n) - Ahat(n_0),    B(theta) = b_0 + Bhat(theta) - Bhat(theta_0)

- ``Ahat(n) = sum_G (M_Gk . n)+`` with ``M_Gk = 1/pi sum_{l in G} W_lk g_l wi_l`` per LED group
  G (the device's 192 groups of neighbouring LEDs): exact for every group whose LEDs are
  all above the surface or all below it (``g_l, wi_l`` of the shared physics'
  ``light_geometry``; ``W`` the patterns times the channel intensities).  ``M`` is
  tabulated on a 10 mm grid of the sample plane and interpolated bicubically
  (:class:`PatternGroupTable`, as :class:`.diffuse.GroupBasisTable`).
- ``Bhat(theta)``: the specular term on the ``k_leds`` LEDs nearest the lobe's peak at
  ``theta_0`` (the brightest LED of the device's coarse subset, then its nearest
  neighbours), with the shared GGX (:func:`svbrdf_tool.physics.kernels.specular_local`) and its analytic
  derivatives (:func:`.derivatives.dlog_specular`).  The LEDs outside that set keep their
  ``theta_0`` contribution.

At ``theta_0`` the model equals the all-LED physics; away from it the error is that of
the restriction, measured in ``tests/fitting/test_refine.py`` and docs/fitting.md.  The
reported residual after refinement is that of this model.

**Photometric stereo** (``photometric_stereo``): with the specular part of the current
estimate subtracted, each channel's measurements are linear in ``v_c = rho_d,c n`` over the
groups lit at ``n_0`` (``m_c - rho_s,c b_c ~ M_c v_c``, the 3 x 3 structure of
:mod:`.diffuse`); ``n_ps`` is the normalised sum of the three solutions.  It is *used*
where the texel is diffuse-dominated (the diffuse part carries at least
``ps_min_diffuse_fraction`` of the measured energy at ``theta_0``) and the 3 x 3 normal
matrix is well conditioned (condition number at most ``ps_max_condition``); there the
refinement starts from whichever of ``n_0`` and ``n_ps`` explains the measurements
better, and the prior is centred on that start.

**Global restart**: a local method cannot leave the basin of a start that is tens of degrees
off (on the shipped model's brushed metal a quarter of the texels started 30+ degrees away).
Texels whose residual after the local refinement stays above ``restart_residual`` are scored at
64 candidate normals spread over 45 degrees around +z with a coarse model (the far-field LEDs
alone); where the best candidate's coarse cost is below ``restart_gain`` of the current one's,
the exact all-LED measurements are computed there (one ``pattern_basis`` pass for those texels)
and the local refinement runs again from it; the lower residual wins (``restarted``).

Status: the refinement never makes a texel's reported residual worse (a step is taken only
where it lowers the MAP cost, and a texel whose refined relative residual is not below the
start's keeps the lumitexel fit); ``refined`` flags the texels it changed.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..device.leds import farthest_point_subset
from ..physics import ALPHA_MAX, ALPHA_MIN, light_geometry, shading_frame
from ..physics.kernels import led_geometry, specular_local, to_local
from ..physics.lumitexel import Rig
from ..physics.patterned import pattern_basis
from .albedo import box_lsq_2
from .derivatives import dlog_specular, rotation_about_local_axes
from .diffuse import GroupLayout, catmull_rom, covered, lattice, reuse_nodes

LOG_ALPHA_MIN, LOG_ALPHA_MAX = float(np.log(ALPHA_MIN)), float(np.log(ALPHA_MAX))


@dataclass(frozen=True)
class RefineConfig:
    """Settings of the measurement-space refinement (recorded in reports; docs/fitting.md)."""

    iterations: int = 8
    """Levenberg-Marquardt iterations (each one trial step per texel)."""
    k_leds: int = 96
    """LEDs around the lobe's peak on which the specular term is re-evaluated (the core)."""
    far_fraction: int = 64
    """The far field: one LED in this many (a farthest-point sample) stands for its cell."""
    sigma_rel: float = 0.02
    """Relative noise of one measurement (the weights ``s = sigma_rel |m| + floor max |m|``)."""
    floor: float = 2e-3
    """Noise floor relative to the channel's brightest measurement."""
    sigma_rot_deg: float = 4.0
    """Prior standard deviation of the normal's tilt away from the start, degrees (chosen on held-out
    texels with ``benchmarks/bench_refine.py``: 1, 4 and 15 degrees give median normal errors within
    0.1 degree of each other, 4 the lowest p90)."""
    sigma_tan_deg: float = 20.0
    """Prior standard deviation of the rotation about the normal (the tangent), degrees."""
    sigma_log_alpha: float = 2.0
    """Prior standard deviation of ``log ax`` and ``log ay`` around the lumitexel fit's (chosen on
    held-out texels, ``benchmarks/bench_refine.py``: the decoded lobes' alphas are often off by
    factors of 2-3, so a tight prior holds them there)."""
    photometric_stereo: bool = True
    """Try the photometric-stereo normal as a start where the texel is diffuse-dominated."""
    ps_min_diffuse_fraction: float = 0.5
    """Diffuse share of the measured energy at or above which photometric stereo is used."""
    ps_max_condition: float = 1e3
    """Largest condition number of the 3 x 3 photometric-stereo normal matrix that is used."""
    ps_min_gain: float = 0.5
    """The photometric-stereo normal replaces the start only where its data cost is below this
    fraction of the start's (a clear win: a marginal one often leads the LM into a worse basin)."""
    table_spacing_mm: float = 10.0
    """Node spacing of :class:`PatternGroupTable`."""
    restart_residual: float = 0.08
    """Texels whose residual after the local refinement is above this get a global restart."""
    restart_candidates: int = 64
    """Candidate normals of the restart (spread over 45 degrees around +z; 0: no restarts)."""
    restart_gain: float = 1.0
    """A restart runs where the best candidate's coarse data cost is below this times the current one's.
    1: wherever a candidate scores better at all (the restarted refinement is kept only where it lowers the
    residual).  Chosen on 2,048 texels of the brushed ground truth decoded by the shipped model: 0.7 gave
    normal median / p90 1.55 / 7.42 degrees, 0.9 1.46 / 6.22, 1.0 1.39 / 5.90, at the same refinement time
    (the restarted texels are few); the training distribution, fabric, leather and wood unchanged or better."""
    min_residual: float = 0.015
    """Texels whose relative measurement residual at the start is below this already explain their
    photographs to about the noise floor (1-2 % for an HDR capture): they are left as they are."""


# ----------------------------------------------------------------------------- the group moments
@dataclass(frozen=True)
class PatternGroupTable:
    """``M_Gk`` (per group G and weight column k, a 3-vector) on a grid of the plane ``z = z_mm``.

    ``M_Gk = 1/pi sum_{l in G} W_lk g_l wi_l`` (``g_l, wi_l`` of the shared physics'
    ``light_geometry``), so a diffuse texel of albedo ``rho`` and normal ``n`` whose groups
    are each wholly above or below its surface measures ``rho sum_G (M_Gk . n)+`` under
    column k.  Interpolated bicubically between nodes (the weights of :func:`.diffuse.bicubic`).

    Attributes: x0, y0 (node (0, 0), mm), spacing (mm), z_mm, values (ny, nx, G * J * 3) float32,
    n_groups G, n_cols J.
    """

    x0: float
    y0: float
    spacing: float
    z_mm: float
    values: np.ndarray
    n_groups: int
    n_cols: int

    @classmethod
    def build(cls, rig: Rig, layout: GroupLayout, weights, lo_xy, hi_xy, z_mm: float, spacing_mm: float = 10.0,
              previous: "PatternGroupTable | None" = None) -> "PatternGroupTable":
        """Nodes covering ``[lo_xy, hi_xy]`` (mm); the nodes of ``previous`` (same rig, weights, plane) are reused."""
        h = float(spacing_mm)
        lo_i, n = lattice(lo_xy, hi_xy, h)
        W = np.asarray(weights, np.float64)
        G, J = layout.size.size, W.shape[1]
        C = G * J * 3
        values = np.zeros((n[1], n[0], C), np.float32)
        same_lattice = (previous is not None and previous.spacing == h and previous.z_mm == float(z_mm)
                        and previous.n_cols == J)
        todo = reuse_nodes(values, lo_i, previous if same_lattice else None)
        real = ~layout.pad  # (G, S)
        Wg = np.where(real[..., None], W[layout.order], 0.0).transpose(0, 2, 1)  # (G, J, S)
        jj, ii = np.nonzero(todo)
        pts = np.stack([(lo_i[0] + ii) * h, (lo_i[1] + jj) * h, np.full(ii.size, float(z_mm))], -1)
        for s in range(0, pts.shape[0], 4):
            wi, g = light_geometry(rig, pts[s:s + 4])  # (P, L, 3), (P, L)
            P = wi.shape[0]
            x = (g[..., None] * wi)[:, layout.order]  # (P, G, S, 3)
            x = x.transpose(1, 2, 0, 3).reshape(G, x.shape[2], P * 3)  # (G, S, P*3)
            M = np.matmul(Wg, x).reshape(G, J, P, 3).transpose(2, 0, 1, 3) / np.pi  # (P, G, J, 3)
            values[jj[s:s + 4], ii[s:s + 4]] = M.reshape(P, C)
        return cls(float(lo_i[0] * h), float(lo_i[1] * h), h, float(z_mm), values, G, J)

    def covers(self, positions_mm) -> bool:
        return covered(positions_mm, self.x0, self.y0, self.spacing, self.values.shape, self.z_mm)

    def lit_sum(self, positions_mm, normal) -> np.ndarray:
        """(N, J, 3) ``D_k = sum_G M_Gk`` over the groups with ``M_Gk . n > 0`` for each texel's ``normal``.

        The texels of a chunk share few table cells: each cell's 16 nodes are interpolated with
        one matrix product for all its texels (a per-texel gather of 16 x G J 3 values would not fit
        in cache)."""
        p = np.asarray(positions_mm, float)
        ny, nx, C = self.values.shape
        fx, fy = (p[:, 0] - self.x0) / self.spacing, (p[:, 1] - self.y0) / self.spacing
        ix = np.clip(np.floor(fx).astype(int), 1, nx - 3)
        iy = np.clip(np.floor(fy).astype(int), 1, ny - 3)
        w = (catmull_rom(fy - iy)[:, :, None] * catmull_rom(fx - ix)[:, None, :]).reshape(-1, 16).astype(np.float32)
        cell = iy * nx + ix
        n32 = np.asarray(normal, np.float32)
        out = np.empty((p.shape[0], self.n_cols, 3))
        for c in np.unique(cell):
            rows = np.flatnonzero(cell == c)
            j, i = divmod(int(c), nx)
            nodes = self.values[j - 1:j + 3, i - 1:i + 3].reshape(16, C)
            M = (w[rows] @ nodes).reshape(rows.size, self.n_groups, self.n_cols, 3)
            out[rows] = _lit_sum(M, n32[rows])
        return out


def _lit_sum(M, n) -> np.ndarray:
    """``sum_G M_Gk`` over the groups lit for ``n``: (N, G, J, 3), (N, 3) -> (N, J, 3)."""
    N, G, J, _ = M.shape
    lit = np.matmul(M.reshape(N, G * J, 3), n[:, :, None]).reshape(N, G, J) > 0
    return np.matmul(lit.transpose(0, 2, 1)[:, :, None, :].astype(M.dtype),
                     M.transpose(0, 2, 1, 3))[:, :, 0].astype(np.float64)


def exact_group_moments(rig: Rig, layout: GroupLayout, weights, positions_mm) -> np.ndarray:
    """(N, G, J, 3) ``M_Gk`` straight from the shared physics (no table), for off-plane texels and tests."""
    W = np.asarray(weights, np.float64)
    wi, g = light_geometry(rig, np.asarray(positions_mm, np.float64))
    x = np.where(~layout.pad[None, ..., None], (g[..., None] * wi)[:, layout.order], 0.0)  # (N, G, S, 3)
    return np.einsum("gsj,ngsc->ngjc", W[layout.order], x) / np.pi


_TABLE_LOCK = threading.Lock()
_TABLES: "OrderedDict[tuple, PatternGroupTable]" = OrderedDict()  # per process (each worker keeps its own)


def diffuse_jacobian(rig: Rig, rig_key: str, layout: GroupLayout, weights, positions_mm, normal,
                     spacing_mm: float) -> np.ndarray:
    """``D`` (N, J, 3): ``sum_G M_Gk`` over the groups lit at each texel's ``normal``, from a per-process
    table of ``M`` that grows as texels arrive (texels on one plane, as a flat sample's), else exactly.

    Every planar set goes through the table, however few its texels (the restart's subsets of a chunk
    often are): the table's nodes lie on a fixed lattice and each node's value depends on nothing but
    its position, so a texel's ``D`` is the same whichever process, chunk or subset it comes in."""
    p = np.asarray(positions_mm, np.float64)
    if p.shape[0] == 0 or np.ptp(p[:, 2]) >= 1e-6:
        return _lit_sum(exact_group_moments(rig, layout, weights, p), np.asarray(normal, np.float64))
    W = np.ascontiguousarray(weights, np.float64)
    key = (rig_key, hashlib.sha1(W.tobytes()).hexdigest(), float(p[0, 2]), float(spacing_mm))
    with _TABLE_LOCK:
        table = _TABLES.get(key)
        if table is None or not table.covers(p):
            lo, hi = p[:, :2].min(0), p[:, :2].max(0)
            if table is not None:
                lo = np.minimum(lo, [table.x0 + table.spacing, table.y0 + table.spacing])
                ny, nx = table.values.shape[:2]
                hi = np.maximum(hi, [table.x0 + (nx - 3) * table.spacing, table.y0 + (ny - 3) * table.spacing])
            table = PatternGroupTable.build(rig, layout, W, lo, hi, key[2], spacing_mm, previous=table)
            _TABLES[key] = table
            while len(_TABLES) > 2:
                _TABLES.popitem(last=False)
        _TABLES.move_to_end(key)
    return table.lit_sum(p, normal)


_FAR: "OrderedDict[tuple, FarField]" = OrderedDict()


def far_field(rig: Rig, rig_key: str, weights, fraction: int) -> "FarField":
    """The rig's :class:`FarField` for these weights (cached per process)."""
    W = np.ascontiguousarray(weights, np.float64)
    key = (rig_key, hashlib.sha1(W.tobytes()).hexdigest(), int(fraction))
    with _TABLE_LOCK:
        far = _FAR.get(key)
        if far is None:
            far = _FAR[key] = FarField.build(rig, W, fraction)
            while len(_FAR) > 2:
                _FAR.popitem(last=False)
        return far


# ----------------------------------------------------------------------------- the model
def _per_channel(x, K: int) -> np.ndarray:
    """(N, J) column values to (N, 3, K) channel rows (J = K: gray, repeated; J = 3K: column c K + k)."""
    N, J = x.shape[0], x.shape[1]
    if J == K:
        return np.repeat(x[:, None, :], 3, axis=1)
    return x.reshape(N, 3, K, *x.shape[2:])


@dataclass
class _Lobe:
    """Per texel: the restricted specular LED set's geometry and weights."""

    wi: np.ndarray  # (N, Ks, 3) float32 world unit vectors (component-major view)
    g: np.ndarray  # (N, Ks) float32
    W: np.ndarray  # (N, Ks, J) float32 pattern weights of those LEDs


@dataclass(frozen=True)
class FarField:
    """A coarse subset of the LEDs standing for the rest of the device in the specular sum.

    ``leds`` (F,): a farthest-point sample; ``cells`` (L,): the far LED each LED is nearest to;
    ``weights`` (F, J): the summed pattern weights of each far LED's cell, so that
    ``sum_l W_lk S_l ~ sum_f weights_fk S_f`` for a lobe that is smooth over a cell.
    """

    leds: np.ndarray
    cells: np.ndarray
    weights: np.ndarray

    @classmethod
    def build(cls, rig: Rig, weights, fraction: int) -> "FarField":
        pos = np.asarray(rig.led_positions_mm, np.float64)
        far = np.asarray(farthest_point_subset(pos, max(1, pos.shape[0] // int(fraction))), np.int64)
        cells = cKDTree(pos[far]).query(pos)[1]
        W = np.zeros((far.size, weights.shape[1]))
        np.add.at(W, cells, np.asarray(weights, np.float64))
        return cls(far, np.asarray(cells, np.int64), W.astype(np.float32))


def lobe_set(rig: Rig, coarse: np.ndarray, neighbours: np.ndarray, far: FarField, weights, positions_mm, wo_loc,
             frame, ax, ay) -> _Lobe:
    """The LEDs on which the specular term is re-evaluated, with their weight rows.

    The *core*: the brightest LED of the coarse subset under the lobe at the start, and its
    nearest LEDs (``neighbours`` columns), each with its own pattern weights; the *far field*:
    the :class:`FarField` LEDs whose cell holds no core LED, each with its cell's summed weights
    (the far LEDs of cells the core reaches get zero weight: the core has those LEDs itself).
    """
    N = positions_mm.shape[0]
    idx = np.ascontiguousarray(np.broadcast_to(coarse[None, :], (N, coarse.size)))
    wi, g = led_geometry(rig, positions_mm, idx)
    s = specular_local(to_local(frame, wi), wo_loc, g, ax, ay)
    core = neighbours[coarse[np.argmax(s, axis=1)]]  # (N, k)
    F = far.leds.size
    touched = np.zeros((N, F), bool)
    touched[np.arange(N)[:, None], far.cells[core]] = True
    leds = np.concatenate([core, np.broadcast_to(far.leds[None, :], (N, F))], 1)
    Wc = np.asarray(weights, np.float32)[core]  # (N, k, J)
    Wf = np.where(touched[..., None], np.float32(0), far.weights[None])  # (N, F, J)
    wi, g = led_geometry(rig, positions_mm, np.ascontiguousarray(leds))
    return _Lobe(wi, g, np.concatenate([Wc, Wf], 1))


def _specular(lobe: _Lobe, frame, wo_loc_of, ax, ay, derivatives: bool):
    """``Bhat`` (N, J) and, with ``derivatives``, its derivatives (5, N, J) (rotations t, b, n; log ax, log ay)."""
    wi_loc = to_local(frame, lobe.wi)
    wo_loc = wo_loc_of(frame)
    s = specular_local(wi_loc, wo_loc, lobe.g, ax, ay)  # (N, Ks)
    B = np.matmul(s[:, None, :], lobe.W)[:, 0].astype(np.float64)
    if not derivatives:
        return B, None
    d = dlog_specular(wi_loc, wo_loc, ax, ay)
    d *= s[None]
    d[:, s <= 0] = 0
    dB = np.matmul(d.transpose(1, 0, 2), lobe.W).transpose(1, 0, 2).astype(np.float64)  # (5, N, J)
    return B, dB


def _diffuse(D, frame, derivatives: bool):
    """``Ahat = D n`` (N, J) and its derivatives (5, N, J), ``D`` (N, J, 3) the lit groups' moments."""
    A = np.einsum("njc,nc->nj", D, frame[:, :, 2])
    if not derivatives:
        return A, None
    dA = np.zeros((5,) + A.shape)
    # rotating the frame about its t axis tilts n towards -b, about b towards +t, about n not at all
    dA[0] = -np.einsum("njc,nc->nj", D, frame[:, :, 1])
    dA[1] = np.einsum("njc,nc->nj", D, frame[:, :, 0])
    return A, dA


def _albedos(A, B, meas, w, hi):
    """Weighted bounded 2x2 solves per channel: ``(rho_d, rho_s)`` each (N, 3); A, B, meas, w (N, 3, K)."""
    H = np.stack([np.stack([np.sum(w * A * A, -1), np.sum(w * A * B, -1)], -1),
                  np.stack([np.sum(w * A * B, -1), np.sum(w * B * B, -1)], -1)], -2)
    g = np.stack([np.sum(w * A * meas, -1), np.sum(w * B * meas, -1)], -1)
    x = box_lsq_2(H, g, np.zeros(2), hi)
    return x[..., 0], x[..., 1]


@dataclass
class _State:
    frame: np.ndarray  # (N, 3, 3)
    la: np.ndarray
    lb: np.ndarray
    omega: np.ndarray  # (N, 3) accumulated rotation from the prior's centre (local axes)

    def take(self, m):
        return _State(self.frame[m], self.la[m], self.lb[m], self.omega[m])

    def put(self, m, other: "_State"):
        self.frame[m], self.la[m], self.lb[m], self.omega[m] = other.frame, other.la, other.lb, other.omega


class _Problem:
    """One chunk's refinement problem: data, the cheap model around ``theta_0`` and the prior."""

    def __init__(self, cfg: RefineConfig, meas, a0, b0, D, lobe: _Lobe, wo_world, frame0, ax0, ay0, hi):
        self.cfg = cfg
        N, _, K = meas.shape
        self.K = K
        self.meas = meas
        scale = np.max(np.abs(meas), axis=-1, keepdims=True)
        s = cfg.sigma_rel * np.abs(meas) + cfg.floor * scale
        self.w = np.where(s > 0, 1.0 / np.where(s > 0, s, 1.0) ** 2, 0.0)  # (N, 3, K)
        self.D, self.lobe, self.wo_world, self.hi = D, lobe, wo_world, hi
        self.a0, self.b0 = a0, b0
        A0, _ = _diffuse(D, frame0, False)
        B0, _ = _specular(lobe, frame0, self.wo_loc, ax0.astype(np.float32), ay0.astype(np.float32), False)
        self.A_off = a0 - _per_channel(A0, K)
        self.B_off = b0 - _per_channel(B0, K)
        self.la0, self.lb0 = np.log(ax0), np.log(ay0)
        self.prior_sd = np.array([np.radians(cfg.sigma_rot_deg), np.radians(cfg.sigma_rot_deg),
                                  np.radians(cfg.sigma_tan_deg), cfg.sigma_log_alpha, cfg.sigma_log_alpha])

    def wo_loc(self, frame):
        return np.einsum("nji,nj->ni", frame, self.wo_world)

    def sub(self, m) -> "_Problem":
        """The problem restricted to the texels ``m`` (a boolean mask or indices)."""
        p = object.__new__(_Problem)
        p.__dict__.update(self.__dict__)
        for k in ("meas", "w", "D", "wo_world", "a0", "b0", "A_off", "B_off", "la0", "lb0"):
            setattr(p, k, getattr(self, k)[m])
        p.lobe = _Lobe(self.lobe.wi[m], self.lobe.g[m], self.lobe.W[m])
        return p

    def evaluate(self, st: _State, derivatives: bool):
        """Data cost, prior cost, albedos, and (with derivatives) the Gauss-Newton system (N, 5, 5), (N, 5)."""
        ax, ay = np.exp(st.la), np.exp(st.lb)
        A_hat, dA = _diffuse(self.D, st.frame, derivatives)
        B_hat, dB = _specular(self.lobe, st.frame, self.wo_loc, ax.astype(np.float32), ay.astype(np.float32),
                              derivatives)
        A = self.A_off + _per_channel(A_hat, self.K)
        B = self.B_off + _per_channel(B_hat, self.K)
        A = np.maximum(A, 0)
        B = np.maximum(B, 0)
        rd, rs = _albedos(A, B, self.meas, self.w, self.hi)
        r = self.meas - rd[..., None] * A - rs[..., None] * B  # (N, 3, K)
        data = np.sum(self.w * r * r, axis=(1, 2))
        pr = np.concatenate([st.omega, (st.la - self.la0)[:, None], (st.lb - self.lb0)[:, None]], 1) / self.prior_sd
        prior = np.sum(pr * pr, 1)
        out = {"data": data, "cost": data + prior, "rho_d": rd, "rho_s": rs, "resid": r}
        if derivatives:
            dAc = np.stack([_per_channel(dA[i], self.K) for i in range(5)])  # (5, N, 3, K)
            dBc = np.stack([_per_channel(dB[i], self.K) for i in range(5)])
            Jm = -(rd[None, ..., None] * dAc + rs[None, ..., None] * dBc)  # d r / d theta at fixed albedos
            sw = np.sqrt(self.w)[None]
            Jw = Jm * sw  # (5, N, 3, K)
            # variable projection (Kaufman): the albedos follow theta, so only the part of each column
            # orthogonal to the channel's free albedo columns [A, B] changes the projected residual
            free = np.stack([(rd > 0) & (rd < self.hi[0]), (rs > 0) & (rs < self.hi[1])], -1)  # (N, 3, 2)
            Phi = np.stack([A, B], -1) * sw[0][..., None] * free[:, :, None, :]  # (N, 3, K, 2)
            G = np.einsum("nckp,nckq->ncpq", Phi, Phi)
            G += (1e-12 * np.einsum("ncpp->nc", G) + 1e-300)[..., None, None] * np.eye(2)
            coef = np.linalg.solve(G[None], np.einsum("nckp,ankc->ancp", Phi, Jw.transpose(0, 1, 3, 2))[..., None])
            Jw = Jw - np.einsum("nckp,ancp->anck", Phi, coef[..., 0])
            Jw = Jw.reshape(5, r.shape[0], -1)  # (5, N, 3K)
            rw = (r * sw[0]).reshape(r.shape[0], -1)
            JtJ = np.einsum("anm,bnm->nab", Jw, Jw) + np.eye(5)[None] / (self.prior_sd ** 2)[None]
            Jtr = np.einsum("anm,nm->na", Jw, rw) + pr / self.prior_sd
            out["JtJ"], out["Jtr"] = JtJ, Jtr
        return out


def _move(st: _State, delta) -> _State:
    R = rotation_about_local_axes(delta[:, :3])
    frame = np.matmul(st.frame, R)
    return _State(frame, np.clip(st.la + delta[:, 3], LOG_ALPHA_MIN, LOG_ALPHA_MAX),
                  np.clip(st.lb + delta[:, 4], LOG_ALPHA_MIN, LOG_ALPHA_MAX), st.omega + delta[:, :3])


def _rotate_normal_to(frame, n_new):
    """Frames with the normal turned onto ``n_new`` by the smallest rotation (the tangent follows)."""
    n = frame[:, :, 2]
    axis = np.cross(n, n_new)
    s = np.linalg.norm(axis, axis=1)
    c = np.clip(np.sum(n * n_new, 1), -1.0, 1.0)
    k = axis / np.where(s > 1e-12, s, 1.0)[:, None]
    K = np.zeros((n.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    R = np.eye(3)[None] + s[:, None, None] * K + (1 - c)[:, None, None] * np.matmul(K, K)
    return np.matmul(R, frame)


def photometric_stereo(prob: _Problem, st: _State, rho_s):
    """``(n_ps (N, 3), usable (N,))``: the normal from the measurements with the specular part subtracted."""
    cfg = prob.cfg
    ax, ay = np.exp(st.la), np.exp(st.lb)
    n0 = st.frame[:, :, 2]
    Ml = _per_channel(prob.D, prob.K)  # (N, 3, K, 3): the groups lit at n0
    B_hat, _ = _specular(prob.lobe, st.frame, prob.wo_loc, ax.astype(np.float32), ay.astype(np.float32), False)
    B = np.maximum(prob.B_off + _per_channel(B_hat, prob.K), 0)
    y = prob.meas - rho_s[..., None] * B  # the diffuse part of the measurements (N, 3, K)
    H = np.einsum("nckx,nck,ncky->ncxy", Ml, prob.w, Ml)  # (N, 3, 3, 3): per channel c, 3 x 3
    g = np.einsum("nckx,nck,nck->ncx", Ml, prob.w, y)
    ev = np.linalg.eigvalsh(H.sum(1))
    ok = (ev[:, 0] > 0) & (ev[:, -1] <= cfg.ps_max_condition * np.maximum(ev[:, 0], 1e-300))
    ok &= np.all(np.linalg.det(H) > 0, axis=1)
    vc = np.zeros_like(g)
    vc[ok] = np.linalg.solve(H[ok], g[ok][..., None])[..., 0]
    v = vc.sum(1)  # each channel's solution is rho_d,c n: the sum points along n whatever their scales
    norm = np.linalg.norm(v, axis=1)
    n_ps = v / np.where(norm > 0, norm, 1.0)[:, None]
    energy = np.sum(prob.w * prob.meas ** 2, axis=(1, 2))
    diffuse_share = np.sum(prob.w * np.maximum(y, 0) ** 2, axis=(1, 2)) / np.maximum(energy, 1e-300)
    usable = ok & (norm > 0) & (diffuse_share >= cfg.ps_min_diffuse_fraction) & (np.sum(n_ps * n0, 1) > 0.5)
    return n_ps, usable


def refine_texels(cfg: RefineConfig, rig: Rig, rig_key: str, layout: GroupLayout, coarse, neighbours, weights,
                  positions_mm, wo, normal, tangent, ax, ay, rho_d, rho_s, meas, a0, b0, upper) -> dict:
    """Refine texels against their measurements; see the module docstring.

    Parameters
    ----------
    cfg : :class:`RefineConfig`; rig, rig_key, layout : the device and its group layout
    coarse : (C,) the coarse LED subset; neighbours : (L, >= k_leds) nearest LEDs of each LED
    weights : (L, J) pattern weights (J = K gray, or 3K per channel, as :func:`.albedo.rgb_albedo`)
    positions_mm, wo : (N, 3); normal, tangent : (N, 3); ax, ay : (N,); rho_d, rho_s : (N, 3) the start
    meas : (N, K, 3) measurements; a0, b0 : (N, 3, K) the exact unit-albedo measurements at the start
    upper : (2,) albedo upper bounds

    Returns
    -------
    dict of normal, tangent (N, 3), ax, ay (N,), rho_d, rho_s (N, 3), residual_before,
    residual_after (N,) (relative RMS measurement residuals), refined (N,) bool, ps_used (N,) bool,
    restarted (N,) bool (the global restart, :func:`restart_normals`, gave the result)
    """
    pos = np.asarray(positions_mm, np.float64)
    hi = np.asarray(upper, np.float64)
    far = far_field(rig, rig_key, weights, cfg.far_fraction)
    once = lambda sl, n, t, a, b, rd, rs, a0_, b0_, ps: _refine_once(
        cfg, rig, rig_key, layout, coarse, neighbours, far, weights, pos[sl], wo[sl], n, t, a, b, rd, rs,
        meas[sl], a0_, b0_, hi, ps)
    r = once(slice(None), normal, tangent, ax, ay, rho_d, rho_s, a0, b0, cfg.photometric_stereo)
    r["restarted"] = np.zeros(len(r["ax"]), bool)
    bad = np.flatnonzero(r["residual_after"] > cfg.restart_residual) if cfg.restart_candidates else np.zeros(0, int)
    if bad.size:
        n_c, gain = restart_normals(cfg, rig, far, pos[bad], wo[bad], meas[bad], r["normal"][bad], r["tangent"][bad],
                                    r["ax"][bad], r["ay"][bad], hi,
                                    diffuse_jacobian(rig, rig_key, layout, weights, pos[bad], r["normal"][bad],
                                                     cfg.table_spacing_mm))
        go = bad[gain]
        if go.size:
            frame = _rotate_normal_to(np.stack([r["tangent"][go], np.cross(r["normal"][go], r["tangent"][go]),
                                                r["normal"][go]], -1), n_c[gain])
            ca, cb = pattern_basis(rig, pos[go], frame, r["ax"][go], r["ay"][go], weights)
            K = meas.shape[1]
            ca, cb = _per_channel(ca, K), _per_channel(cb, K)
            r2 = once(go, frame[:, :, 2], frame[:, :, 0], r["ax"][go], r["ay"][go], r["rho_d"][go], r["rho_s"][go],
                      ca, cb, False)
            won = r2["residual_after"] < r["residual_after"][go]
            idx = go[won]
            for k in ("normal", "tangent", "ax", "ay", "rho_d", "rho_s", "residual_after"):
                r[k][idx] = r2[k][won]
            r["refined"][idx] = True
            r["restarted"][idx] = True
    return r


def candidate_normals(n: int, max_tilt_deg: float) -> np.ndarray:
    """(n, 3) unit normals spread evenly (a Fibonacci spiral) over the cap within ``max_tilt_deg`` of +z."""
    k = np.arange(n) + 0.5
    cos_t = 1 - (1 - np.cos(np.radians(max_tilt_deg))) * k / n
    phi = np.pi * (1 + 5 ** 0.5) * k
    sin_t = np.sqrt(1 - cos_t ** 2)
    return np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], -1)


def restart_normals(cfg: RefineConfig, rig: Rig, far: "FarField", pos, wo, meas, normal, tangent, ax, ay, hi, D):
    """For texels the local refinement left far from their photographs: ``(n_best (N, 3), gain (N,) bool)``.

    Every candidate normal (:func:`candidate_normals`, and the current one) is scored by the data
    cost of a coarse model (the specular term on the far-field LEDs alone, each with its cell's summed
    weights; the diffuse term ``D n``; albedos projected); ``gain`` where the best candidate's cost is
    below ``restart_gain`` times the current normal's.
    """
    N, K = meas.shape[0], meas.shape[1]
    meas_t = np.asarray(meas, np.float64).transpose(0, 2, 1)
    scale = np.max(np.abs(meas_t), axis=-1, keepdims=True)
    s = cfg.sigma_rel * np.abs(meas_t) + cfg.floor * scale
    w = np.where(s > 0, 1.0 / np.where(s > 0, s, 1.0) ** 2, 0.0)
    wi, g = led_geometry(rig, pos, np.ascontiguousarray(np.broadcast_to(far.leds[None], (N, far.leds.size))))
    cands = np.concatenate([normal[:, None, :], np.broadcast_to(candidate_normals(cfg.restart_candidates, 45.0)[None],
                                                                (N, cfg.restart_candidates, 3))], 1)
    frame0 = np.stack([tangent, np.cross(normal, tangent), normal], -1)
    C = cands.shape[1]
    cost = np.empty((N, C))
    # candidates in blocks, each block's (texel, candidate) pairs as one batch of rows: the same
    # arithmetic as one candidate at a time, with a few dozen numpy calls per block instead of per candidate
    cb = max(1, min(C, 4096 // max(N, 1)))
    rep = lambda a, m: np.repeat(a, m, axis=0)
    ax32, ay32 = ax.astype(np.float32), ay.astype(np.float32)
    for c0 in range(0, C, cb):
        m = min(cb, C - c0)
        n_c = cands[:, c0:c0 + m].reshape(N * m, 3)
        frame = _rotate_normal_to(rep(frame0, m), n_c)
        wo_loc = np.einsum("nji,nj->ni", frame, rep(wo, m))
        spec = specular_local(to_local(frame, rep(wi, m)), wo_loc, rep(g, m), rep(ax32, m), rep(ay32, m))
        B = _per_channel((spec @ far.weights).astype(np.float64), K)
        A = _per_channel(np.einsum("njc,nc->nj", rep(D, m), n_c), K)
        A = np.where((wo_loc[:, 2] > 0)[:, None, None], np.maximum(A, 0), 0.0)
        mt, wt = rep(meas_t, m), rep(w, m)
        rd, rs = _albedos(A, B, mt, wt, hi)
        r = mt - rd[..., None] * A - rs[..., None] * B
        cost[:, c0:c0 + m] = np.sum(wt * r * r, axis=(1, 2)).reshape(N, m)
    best = np.argmin(cost, axis=1)
    gain = cost[np.arange(N), best] < cfg.restart_gain * cost[:, 0]
    return cands[np.arange(N), best], gain & (best > 0)


def _refine_once(cfg: RefineConfig, rig: Rig, rig_key: str, layout: GroupLayout, coarse, neighbours, far, weights,
                 positions_mm, wo, normal, tangent, ax, ay, rho_d, rho_s, meas, a0, b0, hi, photometric: bool) -> dict:
    """One local MAP refinement from ``(normal, tangent, ax, ay)`` (the prior's centre); see :func:`refine_texels`."""
    N = positions_mm.shape[0]
    meas_t = np.asarray(meas, np.float64).transpose(0, 2, 1)  # (N, 3, K)
    pos = np.asarray(positions_mm, np.float64)
    frame0 = np.stack([tangent, np.cross(normal, tangent), normal], -1).astype(np.float64)
    D = diffuse_jacobian(rig, rig_key, layout, weights, pos, normal, cfg.table_spacing_mm)
    wo_loc0 = np.einsum("nji,nj->ni", frame0, wo)
    lobe = lobe_set(rig, coarse, neighbours[:, :cfg.k_leds], far, weights, pos, wo_loc0, frame0, ax, ay)
    prob = _Problem(cfg, meas_t, a0, b0, D, lobe, wo, frame0, np.asarray(ax, np.float64), np.asarray(ay, np.float64),
                    hi)
    st = _State(frame0.copy(), np.log(ax).astype(np.float64), np.log(ay).astype(np.float64), np.zeros((N, 3)))
    start = prob.evaluate(st, derivatives=False)
    ps_used = np.zeros(N, bool)
    if photometric:
        n_ps, usable = photometric_stereo(prob, st, start["rho_s"])
        idx = np.flatnonzero(usable)
        if idx.size:
            trial = _State(_rotate_normal_to(st.frame[idx], n_ps[idx]), st.la[idx], st.lb[idx], np.zeros((idx.size, 3)))
            sub = prob.sub(idx)
            t_eval = sub.evaluate(trial, derivatives=False)
            better = t_eval["data"] < cfg.ps_min_gain * start["data"][idx]
            take = idx[better]
            st.put(take, trial.take(better))
            ps_used[take] = True
    # the prior is centred on the start (the lumitexel fit, or its photometric-stereo normal)
    st.omega[:] = 0
    cur = prob.evaluate(st, derivatives=True)
    lam = np.full(N, 1e-2)
    for _ in range(int(cfg.iterations)):
        diag = np.einsum("nii->ni", cur["JtJ"])
        Hd = cur["JtJ"] + (lam[:, None] * np.maximum(diag, 1e-12))[:, :, None] * np.eye(5)[None]
        try:
            delta = -np.linalg.solve(Hd, cur["Jtr"][..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular texel: skip this step everywhere rather than fail the chunk
            break
        delta[:, :3] = np.clip(delta[:, :3], -0.2, 0.2)
        trial = _move(st, delta)
        t_eval = prob.evaluate(trial, derivatives=True)
        better = t_eval["cost"] < cur["cost"]
        st.put(better, trial.take(better))
        for k in cur:
            cur[k][better] = t_eval[k][better]
        lam = np.where(better, np.maximum(lam / 3, 1e-7), np.minimum(lam * 4, 1e7))
    energy = np.sqrt(np.sum(meas_t ** 2, axis=(1, 2)))
    rel = lambda r: np.where(energy > 0, np.sqrt(np.sum(r ** 2, axis=(1, 2))) / np.where(energy > 0, energy, 1), 0.0)
    res_before, res_refined = rel(start["resid"]), rel(cur["resid"])
    keep = res_refined >= res_before  # never worse at explaining the photographs than the start
    frame = st.frame
    frame[keep] = frame0[keep]
    la, lb = np.where(keep, np.log(ax), st.la), np.where(keep, np.log(ay), st.lb)
    rd = np.where(keep[:, None], start["rho_d"], cur["rho_d"])
    rs = np.where(keep[:, None], start["rho_s"], cur["rho_s"])
    res_after = np.where(keep, res_before, res_refined)
    t, _, n = shading_frame(frame[:, :, 2], frame[:, :, 0])
    return {"normal": n, "tangent": t, "ax": np.exp(la), "ay": np.exp(lb), "rho_d": rd, "rho_s": rs,
            "residual_before": res_before, "residual_after": res_after, "refined": ~keep,
            "ps_used": ps_used & ~keep}
