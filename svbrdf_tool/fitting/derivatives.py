"""Analytic derivatives of the specular lobe on gathered LEDs, and the frame rotations the fit steps by.

The fit (:mod:`.lm`) and the refinement (:mod:`.refine`) move a shading frame by
small rotations about its own axes and the log roughnesses; :func:`dlog_specular`
gives the derivatives of the log specular term (docs/design.md section 3) with
respect to those five parameters, written from the same formulas as the shared
physics and checked against central differences of it in
``tests/fitting/test_derivatives.py``.  The values themselves come from
:mod:`svbrdf_tool.physics.kernels` (layout and frame conventions there: per-LED
vectors are (N, K, 3) views of component-major arrays; a frame ``B`` (N, 3, 3)
has columns ``t, b, n``).
"""

from __future__ import annotations

import numpy as np

from ..physics import half_vector


def dlog_specular(wi_loc, wo_loc, ax, ay, out=None):
    """Analytic derivatives of ``log S`` (the specular term) per LED: (5, N, K).

    Rows: rotations of the frame about its own t, b and n axes (radians; a
    rotation by ``delta`` about local axis ``e_k`` moves local vectors by
    ``v x e_k delta``, and the half vector with them, so Fresnel's ``wi.h`` is
    unchanged), then ``log ax`` and ``log ay``.  Written from docs/design.md section 3::

        log S  = log D(h) + log F + log G1(wi) + log G1(wo) - log(4 wo_z)
        log D  = -log(pi ax ay) - 2 log e,    e = hx^2/ax^2 + hy^2/ay^2 + hz^2
        log G1 = log(2 vz) - log(vz + root),  root = sqrt(ax^2 vx^2 + ay^2 vy^2 + vz^2)

    so, with ``dv`` the change of ``v``::

        d log D  = -2 de / e,   de = 2 (hx dhx / ax^2 + hy dhy / ay^2 + hz dhz)
        d log G1 = dvz / vz - (dvz + droot) / (vz + root),
        droot    = (ax^2 vx dvx + ay^2 vy dvy + vz dvz) / root     (alphas fixed)
        d log D / d log ax  = -1 + 4 (hx^2 / ax^2) / e
        d log G1 / d log ax = -(ax^2 vx^2 / root) / (vz + root)

    Valid where S > 0 (both vectors above the surface).

    Parameters
    ----------
    wi_loc : (N, K, 3) local unit vectors to the LEDs; wo_loc : (N, 3) to the camera
    ax, ay : (N,)
    out : optional (5, N, K) array to write into
    """
    dt = wi_loc.dtype
    N, K = wi_loc.shape[:2]
    if out is None:
        out = np.empty((5, N, K), dt)
    wo = wo_loc.astype(dt)
    h = half_vector(wi_loc, wo[:, None, :])
    hx, hy, hz = h[..., 0], h[..., 1], h[..., 2]
    ax = ax.astype(dt)[:, None]
    ay = ay.astype(dt)[:, None]
    iax2, iay2 = 1 / (ax * ax), 1 / (ay * ay)
    ax2, ay2 = ax * ax, ay * ay
    tx, ty = hx * hx * iax2, hy * hy * iay2
    m4e = -4 / (tx + ty + hz * hz)
    out[0] = m4e * hy * hz * (iay2 - 1)
    out[1] = m4e * hx * hz * (1 - iax2)
    out[2] = m4e * hx * hy * (iax2 - iay2)
    np.multiply(tx, -m4e, out=out[3])
    out[3] -= 1
    np.multiply(ty, -m4e, out=out[4])
    out[4] -= 1
    # G1(wi): per LED
    vx, vy, vz = wi_loc[..., 0], wi_loc[..., 1], wi_loc[..., 2]
    sx, sy = ax2 * vx * vx, ay2 * vy * vy
    root = np.sqrt(sx + sy + vz * vz)
    inv_den = 1 / np.maximum(vz + root, 1e-30)
    inv_rd = inv_den / np.maximum(root, 1e-30)
    inv_vz = 1 / np.where(vz > 0, vz, 1)
    vzr = vz * inv_rd
    # rotations about t, b, n: dv = (0, vz, -vy), (-vz, 0, vx), (vy, -vx, 0)
    out[0] += vy * (inv_den - inv_vz - vzr * (ay2 - 1))
    out[1] += vx * (inv_vz - inv_den - vzr * (1 - ax2))
    out[2] -= vx * vy * (ax2 - ay2) * inv_rd
    out[3] -= sx * inv_rd
    out[4] -= sy * inv_rd
    # G1(wo) and 1 / (4 wo_z): one value per texel; d log G1(wo) - d log wo_z
    ox, oy, oz = wo[:, 0:1], wo[:, 1:2], wo[:, 2:3]
    osx, osy = ax2 * ox * ox, ay2 * oy * oy
    oroot = np.sqrt(osx + osy + oz * oz)
    o_den = 1 / np.maximum(oz + oroot, 1e-30)
    o_rd = o_den / np.maximum(oroot, 1e-30)
    ozr = oz * o_rd
    out[0] += oy * (o_den - ozr * (ay2 - 1))
    out[1] -= ox * (o_den + ozr * (1 - ax2))
    out[2] -= ox * oy * (ax2 - ay2) * o_rd
    out[3] -= osx * o_rd
    out[4] -= osy * o_rd
    return out


def rotation_about_local_axes(omega: np.ndarray) -> np.ndarray:
    """Rotation matrices ``Exp([omega]x)`` (N, 3, 3) for rotation vectors ``omega`` (N, 3), radians.

    Rodrigues' formula; a frame ``B`` rotated about its own axes is ``B @ R``.
    """
    theta = np.linalg.norm(omega, axis=-1)
    small = theta < 1e-12
    k = omega / np.where(small, 1.0, theta)[:, None]
    kx, ky, kz = k[:, 0], k[:, 1], k[:, 2]
    zero = np.zeros_like(kx)
    K = np.stack([np.stack([zero, -kz, ky], -1), np.stack([kz, zero, -kx], -1), np.stack([-ky, kx, zero], -1)], -2)
    s, c = np.sin(theta)[:, None, None], (1.0 - np.cos(theta))[:, None, None]
    return np.eye(3)[None] + s * K + c * np.matmul(K, K)
