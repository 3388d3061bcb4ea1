"""The specular forward model on K gathered LEDs per texel, and its derivatives.

The fit evaluates docs/design.md section 3 on a few hundred LEDs per texel (the ones
that carry the specular lobe), not on all of them.  These functions gather the
geometry of those LEDs and call the shared physics
(:func:`svbrdf_tool.physics.ggx_specular_cos`, :func:`~svbrdf_tool.physics.half_vector`)
on it; nothing of the BRDF is re-derived here, except the analytic derivatives
(written from the same formulas, checked against finite differences of the
shared functions in ``tests/fitting/test_forward.py``).

Layout: per-LED vectors are (N, K, 3) *views* of component-major (3, N, K)
float32 arrays ("structure of arrays"), so that the shared functions' per-
component slices ``v[..., 0]`` are contiguous; numpy keeps that layout through
elementwise operations.  This makes the shared physics ~5x faster on these
arrays than on interleaved (N, K, 3) ones.  float32 does not reach subnormal
numbers here: the smallest factors (Fresnel's ``(1 - cos)^5``, grazing masking)
stay above 1e-37 (``tests/fitting/test_forward.py`` checks the outputs).

Frames: a shading frame is a (N, 3, 3) array ``B`` whose *columns* are the world
unit vectors ``t, b, n`` (b = n x t); local coordinates of a world vector ``v``
are ``B^T v``.
"""

from __future__ import annotations

import numpy as np

from ..physics import ggx_specular_cos, half_vector, view_direction
from ..physics.lumitexel import MM_PER_M, Rig

DTYPE = np.float32  # per-LED arrays of the fit


def soa(components: np.ndarray) -> np.ndarray:
    """The (N, K, 3) view of a component-major (3, N, K) array."""
    return np.moveaxis(components, 0, -1)


def gathered_light_geometry(rig: Rig, positions_mm: np.ndarray, led_index: np.ndarray):
    """``wi`` (N, K, 3) world unit vectors and ``I Psi (n_l . -wi)+ / r^2`` (N, K) in 1/m^2.

    The same quantities as :func:`svbrdf_tool.physics.light_geometry`, for the
    LEDs ``led_index`` (N, K) of each texel only; float32, ``wi`` component-major.

    Parameters
    ----------
    rig : the device geometry (numpy)
    positions_mm : (N, 3) surface points, mm
    led_index : (N, K) int LED indices
    """
    pos_t = np.asarray(rig.led_positions_mm, DTYPE).T  # (3, L)
    nrm_t = np.asarray(rig.led_normals, DTYPE).T
    p = np.asarray(positions_mm, DTYPE)
    d = np.empty((3,) + led_index.shape, DTYPE)
    for i in range(3):
        np.take(pos_t[i], led_index, out=d[i])
        d[i] -= p[:, i : i + 1]
    r2 = d[0] * d[0]
    r2 += d[1] * d[1]
    r2 += d[2] * d[2]
    np.maximum(r2, DTYPE(1e-12), out=r2)
    inv_r = 1 / np.sqrt(r2)
    d *= inv_r
    cos_led = np.take(nrm_t[0], led_index) * d[0]
    cos_led += np.take(nrm_t[1], led_index) * d[1]
    cos_led += np.take(nrm_t[2], led_index) * d[2]
    np.negative(cos_led, out=cos_led)
    np.maximum(cos_led, 0, out=cos_led)
    g = cos_led * (inv_r * inv_r) * DTYPE(MM_PER_M * MM_PER_M)
    g *= np.take(np.asarray(rig.led_intensity, DTYPE), led_index)
    if rig.angular_cos is not None:
        g *= np.interp(cos_led, np.asarray(rig.angular_cos, np.float64), np.asarray(rig.angular_value, np.float64)).astype(DTYPE)
    return soa(d), g


def all_led_geometry(rig: Rig, positions_mm: np.ndarray):
    """:func:`gathered_light_geometry` for every LED: ``wi`` (N, L, 3) component-major and ``g`` (N, L), float32.

    The formula of :func:`svbrdf_tool.physics.light_geometry` without the gather
    (broadcasting the LED arrays), in float32 throughout.
    """
    X = np.ascontiguousarray(np.asarray(rig.led_positions_mm, DTYPE).T)  # (3, L)
    Nl = np.ascontiguousarray(np.asarray(rig.led_normals, DTYPE).T)
    p = np.asarray(positions_mm, DTYPE)
    N, L = p.shape[0], X.shape[1]
    d = np.empty((3, N, L), DTYPE)
    for i in range(3):  # 2-D broadcasts, the LED axis innermost (3-D ones are several times slower)
        np.subtract(X[i][None, :], p[:, i : i + 1], out=d[i])
    r2 = d[0] * d[0]
    r2 += d[1] * d[1]
    r2 += d[2] * d[2]
    np.maximum(r2, DTYPE(1e-12), out=r2)
    inv_r = np.sqrt(r2)
    np.divide(1, inv_r, out=inv_r)
    for i in range(3):
        d[i] *= inv_r
    cos_led = Nl[0][None, :] * d[0]
    cos_led += Nl[1][None, :] * d[1]
    cos_led += Nl[2][None, :] * d[2]
    np.negative(cos_led, out=cos_led)
    np.maximum(cos_led, 0, out=cos_led)
    g = inv_r
    g *= inv_r
    g *= cos_led
    g *= (DTYPE(MM_PER_M * MM_PER_M) * np.asarray(rig.led_intensity, DTYPE))[None, :]
    if rig.angular_cos is not None:
        g *= np.interp(cos_led, np.asarray(rig.angular_cos, np.float64), np.asarray(rig.angular_value, np.float64)).astype(DTYPE)
    return soa(d), g


def full_basis(rig: Rig, positions_mm, frame, ax, ay):
    """Unit-albedo lumitexels on all L LEDs: ``(diffuse, specular)``, each (N, L) float32.

    The quantities of :func:`svbrdf_tool.physics.lumitexel_basis` (equal to it
    within float32 rounding, ``tests/fitting/test_forward.py``), computed from
    the same pieces (:func:`all_led_geometry`, the shared
    :func:`~svbrdf_tool.physics.ggx_specular_cos`, and ``g (n.wi)+ / pi`` for the
    diffuse term) in the component-major layout, which is several times faster.

    Parameters
    ----------
    rig : device geometry; positions_mm : (N, 3) mm
    frame : (N, 3, 3) shading frames (columns t, b, n); ax, ay : (N,)
    """
    wi, g = all_led_geometry(rig, positions_mm)
    wi_l = to_local(frame, wi)
    wo_l = to_local(frame, view_direction(rig, np.asarray(positions_mm, np.float64)).astype(np.float64))
    visible = (wo_l[:, 2] > 0)[:, None]
    diffuse = np.where(visible, g * np.maximum(wi_l[..., 2], 0) * DTYPE(1 / np.pi), DTYPE(0))
    specular = specular_local(wi_l, wo_l, g, ax, ay)
    return diffuse, specular


def to_local(frame: np.ndarray, v_world: np.ndarray) -> np.ndarray:
    """Local coordinates ``B^T v``: ``v_world`` (N, 3) gives (N, 3) float64; (N, K, 3) gives a (N, K, 3) float32 view."""
    if v_world.ndim == 2:
        return np.einsum("nji,nj->ni", frame, v_world)
    f = frame.astype(DTYPE)
    vx, vy, vz = v_world[..., 0], v_world[..., 1], v_world[..., 2]
    out = np.empty((3,) + v_world.shape[:-1], DTYPE)
    for j in range(3):
        np.multiply(f[:, 0, j, None], vx, out=out[j])
        out[j] += f[:, 1, j, None] * vy
        out[j] += f[:, 2, j, None] * vz
    return soa(out)


def specular_local(wi_loc, wo_loc, g, ax, ay):
    """Unit-albedo specular lumitexel values ``g * D F G / (4 n.wo)`` (N, K), the shared physics.

    ``wi_loc`` (N, K, 3), ``wo_loc`` (N, 3) local unit vectors; ``g`` (N, K)
    light geometry; ``ax, ay`` (N,).
    """
    dt = wi_loc.dtype
    wo3 = wo_loc.astype(dt)[:, None, :]
    return g * ggx_specular_cos(wi_loc, wo3, ax.astype(dt)[:, None], ay.astype(dt)[:, None])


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


def orthonormal_frame(normal: np.ndarray, tangent_hint: np.ndarray | None = None) -> np.ndarray:
    """Frame ``B`` (N, 3, 3), columns ``t, b, n``; ``t`` from Gram-Schmidt of the hint (+x by default)."""
    n = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
    if tangent_hint is None:
        tangent_hint = np.broadcast_to(np.array([1.0, 0.0, 0.0]), n.shape)
    t = tangent_hint - np.sum(tangent_hint * n, -1, keepdims=True) * n
    tn = np.linalg.norm(t, axis=-1, keepdims=True)
    # a hint parallel to n: fall back to +y projected
    alt = np.array([0.0, 1.0, 0.0]) - n[:, 1:2] * n
    t = np.where(tn > 1e-6, t / np.maximum(tn, 1e-300), alt / np.linalg.norm(alt, axis=-1, keepdims=True))
    b = np.cross(n, t)
    return np.stack([t, b, n], -1)
