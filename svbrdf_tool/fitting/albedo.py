"""RGB albedos with the geometry fixed: per channel, two unknowns, closed form.

With the fitted normal, tangent and roughnesses, the measurement of pattern k in
channel c is linear in that channel's albedos (docs/design.md section 3)::

    B_kc = rho_d,c a_kc + rho_s,c b_kc,
    a_kc = sum_l P_kl (I_lc / I_l) D_l,   b_kc = sum_l P_kl (I_lc / I_l) S_l

with ``D_l, S_l`` the unit-albedo diffuse and specular lumitexels of the shared
physics on all L LEDs (equal to :func:`svbrdf_tool.physics.lumitexel_basis`; they
carry the gray LED intensity ``I_l``) and ``I_lc`` the LED's intensity in channel
c.  ``a`` and ``b`` come straight from :func:`svbrdf_tool.physics.patterned.pattern_basis`
with the weights ``P_kl (I_lc / I_l)`` (the lumitexels are never formed).  Each channel
is a 2-unknown least-squares problem under bounds ``0 <= rho <= hi``; its exact
solution is found by enumerating the active sets: the unconstrained minimum if
it is feasible, else the best of the four edge minima (each the clipped 1-D
minimiser), which include the corners.  The objective is convex, so this is the
global constrained minimum (non-negative least squares when ``hi`` is infinite).
"""

from __future__ import annotations

import numpy as np

from ..physics import frame_matrix
from ..physics.lumitexel import Rig
from ..physics.patterned import pattern_basis


def box_lsq_2(H, g, lo, hi):
    """Minimise ``x^T H x - 2 g^T x`` over the box ``lo <= x <= hi`` for many 2x2 problems.

    Parameters
    ----------
    H : (..., 2, 2) symmetric positive semi-definite
    g : (..., 2)
    lo, hi : (2,) bounds (``hi`` may be ``inf``)

    Returns
    -------
    x : (..., 2) the exact constrained minimiser (ties broken towards the first candidate)

    >>> import numpy as np
    >>> box_lsq_2(np.eye(2)[None], np.array([[0.5, -1.0]]), np.zeros(2), np.full(2, np.inf))
    array([[0.5, 0. ]])
    """
    H = np.asarray(H, float)
    g = np.asarray(g, float)
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    h11, h12, h22 = H[..., 0, 0], H[..., 0, 1], H[..., 1, 1]
    g1, g2 = g[..., 0], g[..., 1]
    f = lambda x1, x2: h11 * x1 * x1 + 2 * h12 * x1 * x2 + h22 * x2 * x2 - 2 * (g1 * x1 + g2 * x2)
    cands = []
    det = h11 * h22 - h12 * h12
    ok = det > 1e-12 * np.maximum(h11 * h22, 1e-300)
    sd = np.where(ok, det, 1.0)
    x1 = (h22 * g1 - h12 * g2) / sd
    x2 = (h11 * g2 - h12 * g1) / sd
    feas = ok & (x1 >= lo[0]) & (x1 <= hi[0]) & (x2 >= lo[1]) & (x2 <= hi[1])
    cands.append((np.where(feas, x1, lo[0]), np.where(feas, x2, lo[1]), feas))

    def edge(fixed, which):
        if which == 0:  # x1 fixed
            x2 = np.where(h22 > 0, (g2 - h12 * fixed) / np.where(h22 > 0, h22, 1.0), lo[1])
            return np.broadcast_to(fixed, x2.shape), np.clip(x2, lo[1], hi[1])
        x1 = np.where(h11 > 0, (g1 - h12 * fixed) / np.where(h11 > 0, h11, 1.0), lo[0])
        return np.clip(x1, lo[0], hi[0]), np.broadcast_to(fixed, x1.shape)

    for which, bounds in ((0, (lo[0], hi[0])), (1, (lo[1], hi[1]))):
        for b in bounds:
            if np.isfinite(b):
                e1, e2 = edge(np.full(h11.shape, b), which)
                cands.append((e1, e2, np.ones(h11.shape, bool)))
    best1, best2 = cands[0][0], cands[0][1]
    best_f = np.where(cands[0][2], f(best1, best2), np.inf)
    for c1, c2, valid in cands[1:]:
        fc = np.where(valid, f(c1, c2), np.inf)
        better = fc < best_f
        best1, best2, best_f = np.where(better, c1, best1), np.where(better, c2, best2), np.where(better, fc, best_f)
    return np.stack([best1, best2], -1)


def albedo_weights(rig: Rig, patterns, led_intensity_rgb=None) -> np.ndarray:
    """(L, J) weights of the per-channel measurements: the patterns' transpose (J = K) where every
    channel has the rig's gray intensity, else per channel the patterns times the channel's intensity
    ratio ``I_lc / I_l`` (J = 3K, column ``c K + k``)."""
    P = np.asarray(patterns, np.float64)
    if led_intensity_rgb is None:
        return P.T
    gray = np.asarray(rig.led_intensity, np.float64)
    ratio = (np.asarray(led_intensity_rgb, np.float64) / np.where(gray > 0, gray, 1.0)[:, None]).T  # (3, L)
    if np.allclose(ratio, 1.0):
        return P.T
    return np.concatenate([P.T * ratio[c][:, None] for c in range(3)], axis=1)


def rgb_albedo(
    rig: Rig,
    positions_mm,
    normal,
    tangent,
    ax,
    ay,
    measurements_rgb,
    patterns,
    led_intensity_rgb=None,
    upper=(1.0, 10.0),
    block: int = 4096,
    return_basis: bool = False,
):
    """Per-channel ``rho_d`` and ``rho_s`` (each (N, 3)) by bounded least squares against the measurements.

    Parameters
    ----------
    rig : the device geometry (gray intensities)
    positions_mm : (N, 3) mm; normal, tangent : (N, 3) world unit vectors; ax, ay : (N,)
    measurements_rgb : (N, K, 3) device units, one row per physical pattern
    patterns : (K, L) pattern values in [0, 1]
    led_intensity_rgb : (L, 3) or None; None means every channel has the gray intensity
    upper : upper bounds of (rho_d, rho_s); ``None`` entries mean unbounded
    block : texels per call of :func:`~svbrdf_tool.physics.patterned.pattern_basis` (bounds the (block, 3, K) arrays;
        the per-LED work runs in its own cache-sized blocks)

    return_basis : also return ``(a, b)``, each (N, 3, K): the unit-albedo diffuse and specular
        measurements of each channel and pattern at this geometry (what the refinement starts from)

    Returns
    -------
    rho_d (N, 3), rho_s (N, 3), residual (N, 3): RMS of the channel's residual over
    the K patterns, relative to the RMS of its measurements (0 for dark channels);
    then ``a, b`` with ``return_basis``.
    """
    N = positions_mm.shape[0]
    K = np.asarray(patterns).shape[0]
    weights = albedo_weights(rig, patterns, led_intensity_rgb)
    ratio = None if weights.shape[1] == K else True
    lo = np.zeros(2)
    hi = np.array([np.inf if u is None else float(u) for u in upper])
    rho_d = np.zeros((N, 3))
    rho_s = np.zeros((N, 3))
    resid = np.zeros((N, 3))
    basis = (np.zeros((N, 3, K)), np.zeros((N, 3, K))) if return_basis else None
    for s in range(0, N, block):
        sl = slice(s, min(s + block, N))
        frame = frame_matrix(np.asarray(normal[sl], np.float64), np.asarray(tangent[sl], np.float64))
        a, b = pattern_basis(rig, np.asarray(positions_mm[sl], np.float64), frame, np.asarray(ax[sl]), np.asarray(ay[sl]),
                             weights)
        n = a.shape[0]
        if ratio is None:
            a = np.repeat(a[:, None, :], 3, axis=1)  # (B, 3, K)
            b = np.repeat(b[:, None, :], 3, axis=1)
        else:
            a, b = a.reshape(n, 3, K), b.reshape(n, 3, K)
        if basis is not None:
            basis[0][sl], basis[1][sl] = a, b
        meas = np.asarray(measurements_rgb[sl], np.float64).transpose(0, 2, 1)  # (B, 3, K)
        H = np.stack(
            [np.stack([np.sum(a * a, -1), np.sum(a * b, -1)], -1), np.stack([np.sum(a * b, -1), np.sum(b * b, -1)], -1)],
            -2,
        )
        g = np.stack([np.sum(a * meas, -1), np.sum(b * meas, -1)], -1)
        x = box_lsq_2(H, g, lo, hi)
        rho_d[sl], rho_s[sl] = x[..., 0], x[..., 1]
        res = meas - x[..., 0:1] * a - x[..., 1:2] * b
        scale = np.sqrt(np.mean(meas * meas, -1))
        resid[sl] = np.where(scale > 0, np.sqrt(np.mean(res * res, -1)) / np.where(scale > 0, scale, 1.0), 0.0)
    if basis is not None:
        return rho_d, rho_s, resid, basis[0], basis[1]
    return rho_d, rho_s, resid
