"""Lumitexels and measurements of surface points under the device's LEDs (docs/design.md section 3).

For a surface point ``p`` (position ``x_p`` in mm, shading frame ``t, b, n``)
and an LED ``l`` at ``x_l`` with normal ``n_l`` (into the box)::

    wi = (x_l - x_p) / |x_l - x_p|,   r = |x_l - x_p| in metres
    m(l; p) = I_l Psi_l(n_l . -wi) f(wi, wo) (n.wi)+ (n_l . -wi)+ / r^2

with ``wo = normalize(x_cam - x_p)``.  The *diffuse lumitexel* is the
rho_d-only term averaged over the LED groups, the *specular lumitexel* the
rho_s-only term per LED; a physical pattern ``P_k`` in [0, 1]^L gives the
measurement ``B_k = sum_l P_k(l) m(l)``.

Everything here works on numpy arrays and on torch tensors (see ``_xp``); a
:class:`Rig` holds the device geometry in the array type of the computation.
Memory: the intermediate arrays are (N, L, 3); callers pass chunks of texels
(e.g. 256 texels x 12,288 LEDs is ~38 MB per float32 array).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ._xp import namespace
from .frames import EPS, dot, normalize, shading_frame
from .ggx import ggx_specular_cos

MM_PER_M = 1000.0


@dataclass(frozen=True)
class Rig:
    """Device geometry as arrays of one library (numpy float32 by default, or torch).

    Attributes
    ----------
    led_positions_mm : (L, 3)
    led_normals : (L, 3)
    led_intensity : (L,)  gray I_l (mean of the RGB intensity)
    group_matrix : (L, G) averaging matrix for the diffuse lumitexel
    camera_centre_mm : (3,)
    angular_cos, angular_value : (T,) or None -- Psi table
    """

    led_positions_mm: Any
    led_normals: Any
    led_intensity: Any
    group_matrix: Any
    camera_centre_mm: Any
    angular_cos: Any = None
    angular_value: Any = None

    @classmethod
    def from_device(cls, device, dtype=np.float32) -> "Rig":
        return cls(
            led_positions_mm=device.led_positions_mm.astype(dtype),
            led_normals=device.led_normals.astype(dtype),
            led_intensity=device.led_intensity.mean(axis=1).astype(dtype),
            group_matrix=device.group_matrix.astype(dtype),
            camera_centre_mm=device.camera.centre_mm.astype(dtype),
            angular_cos=None if device.angular_cos is None else device.angular_cos.astype(dtype),
            angular_value=None if device.angular_value is None else device.angular_value.astype(dtype),
        )

    def to_torch(self, device="cpu", dtype=None) -> "Rig":
        """The same rig as torch tensors (training)."""
        import torch  # training only: torch stays optional for the numpy runtime

        dtype = dtype or torch.float32
        conv = lambda a: None if a is None else torch.as_tensor(np.asarray(a), dtype=dtype, device=device)
        return replace(self, **{k: conv(getattr(self, k)) for k in self.__dataclass_fields__})

    @property
    def n_leds(self) -> int:
        return int(self.led_positions_mm.shape[0])

    @property
    def n_groups(self) -> int:
        return int(self.group_matrix.shape[1])


def light_geometry(rig: Rig, positions_mm):
    """Per (texel, LED): ``wi`` (N, L, 3) world, and ``I Psi (n_l . -wi)+ / r^2`` (N, L) in 1/m^2.

    ``positions_mm``: (N, 3) surface points, mm.
    """
    xp = namespace(positions_mm)
    d = rig.led_positions_mm[None, :, :] - positions_mm[:, None, :]
    r2_mm = xp.clamp_min(dot(d, d), EPS)
    wi = d / xp.sqrt(r2_mm)[..., None]
    cos_led = xp.pos(-dot(wi, rig.led_normals[None, :, :]))
    g = rig.led_intensity[None, :] * cos_led / (r2_mm / (MM_PER_M * MM_PER_M))
    if rig.angular_cos is not None:
        g = g * xp.interp(cos_led, rig.angular_cos, rig.angular_value)
    return wi, g


def view_direction(rig: Rig, positions_mm):
    """Unit ``wo`` (N, 3) from the surface points towards the camera centre."""
    return normalize(rig.camera_centre_mm[None, :] - positions_mm)


def lumitexel_basis(rig: Rig, positions_mm, normal, tangent, ax, ay):
    """Unit-albedo lumitexels per LED: ``(diffuse, specular)``, each (N, L).

    ``diffuse`` is ``m`` at rho_d = 1, rho_s = 0 and ``specular`` at rho_d = 0,
    rho_s = 1, in device units (intensity x 1/m^2 x 1/sr).

    Parameters
    ----------
    positions_mm : (N, 3) world positions, mm
    normal, tangent : (N, 3) world unit vectors (tangent is re-orthogonalised)
    ax, ay : (N,) GGX roughness along t and b, in [0.006, 0.503]
    """
    xp = namespace(positions_mm, normal)
    t, b, n = shading_frame(normal, tangent)
    wi, g = light_geometry(rig, positions_mm)
    wo = view_direction(rig, positions_mm)
    wi_loc = xp.stack([dot(wi, t[:, None]), dot(wi, b[:, None]), dot(wi, n[:, None])], -1)
    wo_loc = xp.stack([dot(wo, t), dot(wo, b), dot(wo, n)], -1)[:, None, :]
    cos_i = wi_loc[..., 2]
    visible = wo_loc[..., 2] > 0  # (N, 1)
    diffuse = g * xp.pos(cos_i) / xp.pi
    diffuse = xp.where(visible, diffuse, 0.0 * diffuse)
    specular = g * ggx_specular_cos(wi_loc, wo_loc, ax[:, None], ay[:, None])
    return diffuse, specular


def lumitexels(rig: Rig, positions_mm, normal, tangent, ax, ay, rho_d, rho_s):
    """Gray ``(diffuse_groups (N, G), specular (N, L))`` lumitexels of the network's labels."""
    diffuse, specular = lumitexel_basis(rig, positions_mm, normal, tangent, ax, ay)
    return (rho_d[:, None] * diffuse) @ rig.group_matrix, rho_s[:, None] * specular


def full_lumitexel(rig: Rig, positions_mm, normal, tangent, ax, ay, rho_d, rho_s):
    """The full gray lumitexel (N, L): ``rho_d diffuse + rho_s specular`` per LED."""
    diffuse, specular = lumitexel_basis(rig, positions_mm, normal, tangent, ax, ay)
    return rho_d[:, None] * diffuse + rho_s[:, None] * specular


def measurements(lumitexel, patterns):
    """Measurements ``B = m P^T``: (N, L) lumitexels and (K, L) patterns give (N, K)."""
    return lumitexel @ patterns.T
