"""Fast float32 forms of the lumitexel (docs/design.md section 3) on many LEDs per texel.

:mod:`.lumitexel` writes section 3 once, for numpy and torch, on interleaved
(N, L, 3) arrays.  The fit and the refinement evaluate it on a few hundred LEDs
per texel, or on all of them, many times over; these kernels compute the same
quantities from the same shared terms (:func:`~.ggx.ggx_specular_cos`,
:func:`~.lumitexel.view_direction`) in a faster layout, and
``tests/physics/test_kernels.py`` holds them equal to :mod:`.lumitexel` within
float32 rounding.  Nothing of the BRDF is re-derived here.

Layout: per-LED vectors are (N, K, 3) *views* of component-major (3, N, K)
float32 arrays ("structure of arrays"), so that the shared functions' per-
component slices ``v[..., 0]`` are contiguous; numpy keeps that layout through
elementwise operations.  This makes the shared physics ~5x faster on these
arrays than on interleaved (N, K, 3) ones.  float32 does not reach subnormal
numbers here: the smallest factors (Fresnel's ``(1 - cos)^5``, grazing masking)
stay above 1e-37 (``tests/physics/test_kernels.py`` checks the outputs).

Frames: a shading frame is a (N, 3, 3) array ``B`` whose *columns* are the world
unit vectors ``t, b, n`` (b = n x t, :func:`~.frames.frame_matrix`); local
coordinates of a world vector ``v`` are ``B^T v``.

The same quantities summed against pattern weights, without the (N, L)
lumitexels: :func:`.patterned.pattern_basis`.
"""

from __future__ import annotations

import numpy as np

from .ggx import ggx_specular_cos
from .lumitexel import MM_PER_M, Rig, view_direction

DTYPE = np.float32
"""The dtype of the per-LED arrays."""
R2_FLOOR_MM2 = 1e-12
"""Floor of ``r^2`` in mm^2, as :func:`~.lumitexel.light_geometry`."""


def soa(components: np.ndarray) -> np.ndarray:
    """The (N, K, 3) view of a component-major (3, N, K) array."""
    return np.moveaxis(components, 0, -1)


def led_geometry(rig: Rig, positions_mm: np.ndarray, led_index: np.ndarray | None = None):
    """``wi`` (N, K, 3) world unit vectors and ``I Psi (n_l . -wi)+ / r^2`` (N, K) in 1/m^2, float32.

    The quantities of :func:`svbrdf_tool.physics.light_geometry`, for the LEDs
    ``led_index`` of each texel (K per texel), or for all L LEDs; ``wi`` is
    component-major.

    Parameters
    ----------
    rig : the device geometry (numpy)
    positions_mm : (N, 3) surface points, world frame, mm
    led_index : (N, K) int LED indices, or None for every LED (K = L)
    """
    pos_t = np.ascontiguousarray(np.asarray(rig.led_positions_mm, DTYPE).T)  # (3, L)
    nrm_t = np.ascontiguousarray(np.asarray(rig.led_normals, DTYPE).T)
    intensity = np.asarray(rig.led_intensity, DTYPE)
    p = np.asarray(positions_mm, DTYPE)
    if led_index is None:  # 2-D broadcasts, the LED axis innermost (3-D ones are several times slower)
        shape = (p.shape[0], pos_t.shape[1])
        per_led = lambda row: row[None, :]
    else:
        shape = led_index.shape
        per_led = lambda row: np.take(row, led_index)
    d = np.empty((3,) + shape, DTYPE)  # x_l - x_p, then wi
    for i in range(3):
        np.subtract(per_led(pos_t[i]), p[:, i : i + 1], out=d[i])
    r2 = d[0] * d[0]
    r2 += d[1] * d[1]
    r2 += d[2] * d[2]
    np.maximum(r2, DTYPE(R2_FLOOR_MM2), out=r2)
    inv_r = 1 / np.sqrt(r2)
    for i in range(3):
        d[i] *= inv_r
    cos_led = per_led(nrm_t[0]) * d[0]
    cos_led += per_led(nrm_t[1]) * d[1]
    cos_led += per_led(nrm_t[2]) * d[2]
    np.negative(cos_led, out=cos_led)
    np.maximum(cos_led, 0, out=cos_led)
    g = cos_led * (inv_r * inv_r) * DTYPE(MM_PER_M * MM_PER_M)
    g *= per_led(intensity)
    if rig.angular_cos is not None:
        g *= np.interp(cos_led, np.asarray(rig.angular_cos, np.float64), np.asarray(rig.angular_value, np.float64)).astype(DTYPE)
    return soa(d), g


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


def full_basis(rig: Rig, positions_mm, frame, ax, ay):
    """Unit-albedo lumitexels on all L LEDs: ``(diffuse, specular)``, each (N, L) float32.

    The quantities of :func:`svbrdf_tool.physics.lumitexel_basis`, from
    :func:`led_geometry`, the shared :func:`~.ggx.ggx_specular_cos` and
    ``g (n.wi)+ / pi`` for the diffuse term, in the component-major layout, which is
    several times faster.

    Parameters
    ----------
    rig : device geometry; positions_mm : (N, 3) mm
    frame : (N, 3, 3) shading frames (columns t, b, n); ax, ay : (N,)
    """
    wi, g = led_geometry(rig, positions_mm)
    wi_l = to_local(frame, wi)
    wo_l = to_local(frame, view_direction(rig, np.asarray(positions_mm, np.float64)).astype(np.float64))
    visible = (wo_l[:, 2] > 0)[:, None]
    diffuse = np.where(visible, g * np.maximum(wi_l[..., 2], 0) * DTYPE(1 / np.pi), DTYPE(0))
    specular = specular_local(wi_l, wo_l, g, ax, ay)
    return diffuse, specular
