"""Unit-albedo lumitexels on all LEDs, times pattern weights, in one cache-blocked pass.

For surface points ``p`` and a weight matrix ``W`` (L, J) (patterns times LED
channel intensities) :func:`pattern_basis` returns::

    A[p, j] = sum_l W[l, j] Ddiff_l(p),   B[p, j] = sum_l W[l, j] Sspec_l(p)

with ``Ddiff, Sspec`` the unit-albedo diffuse and specular lumitexels of
docs/design.md section 3 -- the values of :func:`svbrdf_tool.physics.lumitexel_basis`
(and of :func:`svbrdf_tool.physics.kernels.full_basis`) -- without ever holding
the (N, L) lumitexels.  It implements these formulas of section 3 (nothing
else, no LED culling, no tables; ``tests/physics/test_patterned.py`` proves it
equal to the shared physics within float32 rounding)::

    wi = (x_l - x_p) / r,  r = |x_l - x_p|,  wo = normalize(x_cam - x_p)
    m(l; p) = I_l Psi_l(n_l . -wi) f(wi, wo) (n.wi)+ (n_l . -wi)+ / r^2     (r in metres)
    f       = rho_d / pi + rho_s D F G / (4 (n.wi)(n.wo))      (0 where n.wi <= 0 or n.wo <= 0)
    D(h)    = 1 / (pi ax ay (hx^2/ax^2 + hy^2/ay^2 + hz^2)^2),  h = normalize(wi + wo)
    G1(v)   = 2 vz / (vz + sqrt(ax^2 vx^2 + ay^2 vy^2 + vz^2)),  G = G1(wi) G1(wo)
    F       = F0 + (1 - F0) (1 - wi.h)^5,  F0 = 0.04

rewritten (exactly, not approximated) so that each (point, LED) pair costs few
operations:

- the local coordinates of ``d = x_l - x_p`` (``t.d, b.d, n.d``), ``wo.d / 2``
  and ``n_l.x_p - n_l.x_l`` (so ``cos_led = max(., 0) / r``) come from two small
  matrix products per block: ``[v, -v.x_p] @ [x_l; 1]`` and ``[x_p, -1] @ [n_l; n_l.x_l]``;
- ``wi.wo = (wo.d) / r``, ``wi.h = sqrt((1 + wi.wo) / 2)`` and ``|wi + wo|^2 =
  2 (1 + wi.wo)`` (no half vector is normalised), so with
  ``E = (wi_x + wo_x)^2/ax^2 + (wi_y + wo_y)^2/ay^2 + (wi_z + wo_z)^2`` and
  ``hh = (1 + wi.wo) / 2``: ``D = 16 hh^2 / (pi ax ay E^2)``;
- ``G1(wi) = 2 d_z / (d_z + sqrt(ax^2 d_x^2 + ay^2 d_y^2 + d_z^2))`` on the
  unnormalised local ``d`` (G1 is scale invariant), 0 where ``n.wi <= 0``;
- per point (row) constants ``1e6 / pi``, ``1e6 8 (1 - F0) G1(wo) / (pi ax ay wo_z)``
  and the camera mask ``n.wo > 0`` multiply the (N, J) results, ``I_l``
  is folded into ``W``, and equal columns of ``W`` (the three channels of a
  pattern under gray LEDs) are summed once;
- ``Psi`` (``rig.angular_cos/angular_value``, ``np.interp``) multiplies
  ``cos_led / r^2`` when the rig has a table.

Guards, so that no pair gives inf or nan (a 0 weight times nan is nan): only
the points with ``n.wo > 0`` are computed (both terms are 0 at the others, as in
the shared physics), so ``E >= hz^2 >= wo_z^2 > 0`` (``hz`` uses ``(n.d)+``,
which changes only pairs that ``G1(wi) = 0`` removes); ``hh`` is clamped at 0
before its square root (rounding where ``wi = -wo``, a pair below the surface);
``r^2`` is clamped at 1e-12 mm^2 as in the shared physics.

Precision: per-pair work in float32 (as ``full_basis``); the products over the
LEDs accumulate per LED block in float32 (BLAS) and across blocks in float64.
Outputs are float64.  The pairs run in blocks of about ``block_pairs``
(points x LEDs; 64 k measured fastest here: the ~14 float32 work arrays, 3.5 MB,
sit in L3, and smaller blocks pay more of numpy's per-call overhead).

Speed (``benchmarks/bench_kernel.py``, one thread, 12,288 LEDs, 12 patterns x RGB):
~63 M pairs/s with gray LEDs, ~41 M with coloured ones; ``lumitexel_basis @ W``
~9 M, ``full_basis @ W`` ~20 M.
"""

from __future__ import annotations

import numpy as np

from .ggx import F0
from .kernels import R2_FLOOR_MM2
from .lumitexel import MM_PER_M, Rig

F32 = np.float32
#: Default (point, LED) pairs per block: 64 k pairs, 256 KB per float32 work array (measured fastest here among 16-256 k).
BLOCK_PAIRS = 1 << 16
#: LEDs per block at most (the rest of the block is points, 128 by default: the weight product is fastest with >= 128 rows).
LED_BLOCK = 512


def _led_matrix(rig: Rig) -> np.ndarray:
    """(8, L) float32 rows ``x, y, z, 1, n_x, n_y, n_z, n_l.x_l`` of the LEDs (mm)."""
    X = np.asarray(rig.led_positions_mm, np.float64)
    Nl = np.asarray(rig.led_normals, np.float64)
    return np.ascontiguousarray(np.vstack([X.T, np.ones(len(X)), Nl.T, np.sum(Nl * X, 1)]).astype(F32))


def pattern_basis(rig: Rig, positions_mm, frame, ax, ay, weights, block_pairs: int = BLOCK_PAIRS):
    """Unit-albedo lumitexels on all LEDs times ``weights``: ``(A, B)``, each (N, J) float64.

    ``A = Ddiff @ weights`` and ``B = Sspec @ weights`` with ``Ddiff, Sspec`` (N, L)
    the unit-albedo diffuse and specular lumitexels of
    :func:`svbrdf_tool.physics.lumitexel_basis` (device units: intensity x 1/m^2 x
    1/sr), which are never formed (see the module docstring for the formulas).

    Parameters
    ----------
    rig : device geometry (its ``led_intensity`` I_l is applied; pass a unit-intensity
        rig to apply per-channel intensities through ``weights`` instead)
    positions_mm : (N, 3) surface points, world frame, mm
    frame : (N, 3, 3) orthonormal shading frames, columns ``t, b, n`` (world unit vectors)
    ax, ay : (N,) GGX roughness along t and b, in [0.006, 0.503]
    weights : (L, J) weights per LED (e.g. pattern values times channel intensities)
    block_pairs : (point, LED) pairs per block of the per-pair work

    Returns
    -------
    A, B : (N, J) float64
    """
    p = np.asarray(positions_mm, np.float64).reshape(-1, 3)
    frame = np.asarray(frame, np.float64).reshape(-1, 3, 3)
    ax = np.asarray(ax, np.float64).reshape(-1)
    ay = np.asarray(ay, np.float64).reshape(-1)
    W = np.asarray(weights)
    N, L = p.shape[0], rig.n_leds
    if W.ndim != 2 or W.shape[0] != L:
        raise ValueError(f"weights must be (L, J) with L = {L}, got {W.shape}")
    J = W.shape[1]
    A = np.zeros((N, J))
    B = np.zeros((N, J))
    if N == 0 or J == 0 or L == 0:
        return A, B
    # duplicate columns (e.g. the three channels of a pattern under gray LEDs) are computed once
    I = np.asarray(rig.led_intensity, np.float64)
    Wu, col_of = _unique_columns((W if np.all(I == 1.0) else W * I[:, None]).astype(F32))
    X8 = _led_matrix(rig)

    # ---- per point: the view, G1(wo), row constants, the rows of the geometry product
    t, b, n = frame[:, :, 0], frame[:, :, 1], frame[:, :, 2]
    wo = np.asarray(rig.camera_centre_mm, np.float64)[None, :] - p
    wo /= np.maximum(np.linalg.norm(wo, axis=1, keepdims=True), 1e-12)
    ox, oy, oz = np.sum(wo * t, 1), np.sum(wo * b, 1), np.sum(wo * n, 1)
    visible = oz > 0
    root_o = np.sqrt(ax * ax * ox * ox + ay * ay * oy * oy + oz * oz)
    g1_o = np.where(visible, 2 * oz / np.maximum(oz + root_o, 1e-12), 0.0)
    m2 = MM_PER_M * MM_PER_M
    k_diff = np.where(visible, m2 / np.pi, 0.0)
    # D = 16 hh^2 / (pi ax ay E^2); G1(wi) = 2 x (the pair's ratio); F = (1 - F0) (u^5 + F0 / (1 - F0))
    k_spec = np.where(visible, m2 * 32.0 * (1.0 - F0) * g1_o / (np.pi * ax * ay * 4.0 * np.where(visible, oz, 1.0)), 0.0)
    f_add = F32(F0 / (1.0 - F0))
    # geometry rows: (N, 4, 4) [v, -v.x_p] for v = t, b, n, wo / 2 against [x_l; 1] gives t.d, b.d, n.d, wo.d / 2;
    # (N, 4) [x_p, -1] against [n_l; n_l.x_l] gives n_l.x_p - n_l.x_l  (two K = 4 products: faster than one K = 8)
    rows = np.empty((N, 4, 4))
    for i, v in enumerate((t, b, n, 0.5 * wo)):
        rows[:, i, :3] = v
        rows[:, i, 3] = -np.sum(v * p, 1)
    rows = rows.astype(F32)
    prow = np.c_[p, -np.ones(N)].astype(F32)
    col = lambda a: a.astype(F32)[:, None]
    oxc, oyc, ozc = col(ox), col(oy), col(oz)
    iax2, iay2, ax2, ay2 = col(1 / (ax * ax)), col(1 / (ay * ay)), col(ax * ax), col(ay * ay)
    psi = None if rig.angular_cos is None else (np.asarray(rig.angular_cos, np.float64), np.asarray(rig.angular_value, np.float64))

    # ---- only the points that see the camera (n.wo > 0): both terms are 0 elsewhere
    vis = np.flatnonzero(visible)
    N = vis.size
    if N == 0:
        return A, B
    Av = np.zeros((N, Wu.shape[1]))
    Bv = np.zeros((N, Wu.shape[1]))
    rows, prow, oxc, oyc, ozc = rows[vis], prow[vis], oxc[vis], oyc[vis], ozc[vis]
    iax2, iay2, ax2, ay2 = iax2[vis], iay2[vis], ax2[vis], ay2[vis]
    # ---- blocks: LED blocks of lb, point blocks of nb
    lb = int(min(L, LED_BLOCK, max(1, block_pairs)))
    nb = int(max(1, min(N, block_pairs // lb)))
    led_blocks = [(l0, min(l0 + lb, L)) for l0 in range(0, L, lb)]
    X4b = [np.ascontiguousarray(X8[:4, l0:l1]) for l0, l1 in led_blocks]
    N4b = [np.ascontiguousarray(X8[4:, l0:l1]) for l0, l1 in led_blocks]
    size = nb * lb
    geo_buf = np.empty(4 * size, F32)
    cn_buf = np.empty(size, F32)
    # np.maximum and np.divide run faster against arrays than against scalars (maximum ~5x, numpy 2)
    zero_buf = np.zeros(size, F32)
    floor_buf = np.full(size, F32(R2_FLOOR_MM2), F32)
    ones_buf = np.ones(size, F32)
    bufs = [np.empty(size, F32) for _ in range(5)]
    ds_buf = np.empty(2 * size, F32)  # diffuse rows, then specular rows: one weight product per block
    Ju = Wu.shape[1]
    prod_buf = np.empty(2 * nb * Ju, F32)

    for p0 in range(0, N, nb):
        p1 = min(p0 + nb, N)
        m = p1 - p0
        Mp = np.ascontiguousarray(rows[p0:p1].transpose(1, 0, 2)).reshape(4 * m, 4)  # component-major rows
        Pp = prow[p0:p1]
        sl = slice(p0, p1)
        oxb, oyb, ozb = oxc[sl], oyc[sl], ozc[sl]
        iax2b, iay2b, ax2b, ay2b = iax2[sl], iay2[sl], ax2[sl], ay2[sl]
        for (l0, l1), Xb, Nb in zip(led_blocks, X4b, N4b):
            k = l1 - l0
            sz = m * k
            G = np.matmul(Mp, Xb, out=geo_buf[: 4 * sz].reshape(4 * m, k)).reshape(4, m, k)
            ut, ub, un, q = G[0], G[1], G[2], G[3]
            cn = np.matmul(Pp, Nb, out=cn_buf[:sz].reshape(m, k))
            zero = zero_buf[:sz].reshape(m, k)
            floor = floor_buf[:sz].reshape(m, k)
            ones = ones_buf[:sz].reshape(m, k)
            a2, b2, c2, s, w = (x[:sz].reshape(m, k) for x in bufs)
            ds = ds_buf[: 2 * sz].reshape(2 * m, k)
            dif, spe = ds[:m], ds[m:]
            np.multiply(ut, ut, out=a2)
            np.multiply(ub, ub, out=b2)
            np.multiply(un, un, out=c2)
            np.add(a2, b2, out=s)  # r^2, mm^2
            s += c2
            np.maximum(s, floor, out=s)
            np.sqrt(s, out=s)
            np.divide(ones, s, out=s)  # s = 1 / r, 1/mm (array / array: faster than scalar / array)
            np.maximum(cn, zero, out=cn)
            cn *= s  # cos_led = (n_l . -wi)+
            if psi is not None:
                cn *= np.interp(cn, psi[0], psi[1]).astype(F32)
            cn *= s
            cn *= s  # Psi cos_led / r^2 (1/mm^2; the 1e6 to 1/m^2 is in the row constants)
            np.maximum(un, zero, out=un)  # (n.d)+ : n.wi <= 0 gives 0 in both terms
            np.multiply(cn, un, out=dif)
            dif *= s  # diffuse: Psi cos_led (n.wi)+ / r^2   (x 1e6 / pi per row)
            # G1(wi) / 2 = (n.d)+ / ((n.d)+ + sqrt(ax^2 d_t^2 + ay^2 d_b^2 + d_n^2)), on unnormalised d
            a2 *= ax2b
            b2 *= ay2b
            a2 += b2
            a2 += c2
            np.sqrt(a2, out=a2)
            a2 += un
            np.divide(un, a2, out=a2)  # > 0 denominator: d != 0
            # hh = (1 + wi.wo) / 2 = (wi.h)^2
            q *= s
            q += F32(0.5)
            np.maximum(q, zero, out=q)
            # F / (1 - F0) = (1 - wi.h)^5 + F0 / (1 - F0)
            np.sqrt(q, out=b2)
            np.subtract(F32(1), b2, out=b2)
            np.multiply(b2, b2, out=c2)
            c2 *= c2
            c2 *= b2
            c2 += f_add
            # E = (wi_t + wo_t)^2 / ax^2 + (wi_b + wo_b)^2 / ay^2 + ((wi_n)+ + wo_n)^2  (> 0: wo_n > 0)
            ut *= s
            ut += oxb
            np.multiply(ut, ut, out=w)
            w *= iax2b
            ub *= s
            ub += oyb
            np.multiply(ub, ub, out=b2)
            b2 *= iay2b
            w += b2
            np.multiply(un, s, out=b2)
            b2 += ozb
            b2 *= b2
            w += b2
            np.divide(q, w, out=w)
            w *= w  # (hh / E)^2 = D pi ax ay / 16
            np.multiply(cn, w, out=spe)
            spe *= c2
            spe *= a2  # specular: Psi cos_led / r^2 D F G1(wi) (x G1(wo) / (4 wo_n) and constants per row)
            prod = np.matmul(ds, Wu[l0:l1], out=prod_buf[: 2 * m * Ju].reshape(2 * m, Ju))
            Av[sl] += prod[:m]
            Bv[sl] += prod[m:]
    A[vis] = Av[:, col_of] * k_diff[vis, None]
    B[vis] = Bv[:, col_of] * k_spec[vis, None]
    return A, B


def _unique_columns(W: np.ndarray):
    """``(Wu, col_of)``: the distinct columns of ``W`` (L, J) in first-seen order and, per column, its index in ``Wu``."""
    WT = np.ascontiguousarray(W.T)
    seen: dict = {}
    col_of = np.array([seen.setdefault(row.tobytes(), len(seen)) for row in WT], np.int64)
    first = np.unique(col_of, return_index=True)[1]
    return np.ascontiguousarray(WT[first].T), col_of
