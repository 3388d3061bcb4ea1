"""Anisotropic GGX microfacet BRDF (Walter et al. 2007), Kang et al. 2018/2019 variant.

All vectors are unit vectors in the local shading frame ``(t, b, n)``, with
``n = +z``; the last axis holds ``(x, y, z)``.  Functions take numpy arrays or
torch tensors (docs/design.md section 3, formulas exactly)::

    D(h)  = 1 / (pi ax ay (hx^2/ax^2 + hy^2/ay^2 + hz^2)^2)
    G1(v) = 2 vz / (vz + sqrt(ax^2 vx^2 + ay^2 vy^2 + vz^2))     (0 where vz <= 0)
    F     = F0 + (1 - F0) (1 - wi.h)^5,  F0 = 0.04
    f     = rho_d / pi + rho_s D F G / (4 (n.wi) (n.wo))          (0 where n.wi <= 0 or n.wo <= 0)

Ranges: ``ax, ay`` in [0.006, 0.503]; ``rho_d`` in [0, 1]; ``rho_s`` in [0, 10].

References: B. Walter, S. Marschner, H. Li, K. Torrance, "Microfacet Models for
Refraction through Rough Surfaces", EGSR 2007.  K. Kang, Z. Chen, J. Wang,
K. Zhou, H. Wu, "Efficient Reflectance Capture Using an Autoencoder", SIGGRAPH 2018.
"""

from __future__ import annotations

from ._xp import namespace

F0 = 0.04
ALPHA_MIN = 0.006
ALPHA_MAX = 0.503
RHO_D_MAX = 1.0
RHO_S_MAX = 10.0
_EPS = 1e-12


def ggx_d(h, ax, ay):
    """GGX normal distribution D(h), 1/sr.  ``h``: (..., 3) unit half vector; ``ax, ay``: (...,).

    Zero for ``hz <= 0`` (back-facing microfacets).

    >>> import numpy as np
    >>> round(float(ggx_d(np.array([0., 0., 1.]), 0.5, 0.5)), 6)  # 1 / (pi a^2)
    1.27324
    """
    xp = namespace(h, ax, ay)
    hx, hy, hz = h[..., 0], h[..., 1], h[..., 2]
    e = hx * hx / (ax * ax) + hy * hy / (ay * ay) + hz * hz
    d = 1.0 / (xp.pi * ax * ay * e * e)
    return xp.where(hz > 0, d, 0.0 * d)


def smith_g1(v, ax, ay):
    """Smith masking G1(v) for GGX, in [0, 1]; zero where ``vz <= 0``."""
    xp = namespace(v, ax, ay)
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]
    root = xp.sqrt(ax * ax * vx * vx + ay * ay * vy * vy + vz * vz)
    g = 2.0 * vz / xp.clamp_min(vz + root, _EPS)
    return xp.where(vz > 0, g, 0.0 * g)


def fresnel_schlick(cos_ih, f0: float = F0):
    """Schlick's Fresnel ``F0 + (1 - F0) (1 - cos)^5`` with ``cos = wi.h`` in [0, 1]."""
    xp = namespace(cos_ih)
    c = 1.0 - xp.pos(cos_ih)
    c2 = c * c
    return f0 + (1.0 - f0) * c2 * c2 * c


def half_vector(wi, wo):
    """``normalize(wi + wo)`` along the last axis."""
    xp = namespace(wi, wo)
    h = wi + wo
    return h / xp.clamp_min(xp.sqrt(xp.sum(h * h, -1)), _EPS)[..., None]


def ggx_specular_cos(wi, wo, ax, ay):
    """Specular BRDF at ``rho_s = 1`` times ``n.wi``: ``D F G / (4 n.wo)``; 0 outside both hemispheres.

    Lumitexels multiply the BRDF by ``(n.wi)+``; this form cancels it, so it stays
    finite at grazing light.
    """
    xp = namespace(wi, wo, ax, ay)
    h = half_vector(wi, wo)
    d = ggx_d(h, ax, ay)
    g = smith_g1(wi, ax, ay) * smith_g1(wo, ax, ay)
    f = fresnel_schlick(xp.sum(wi * h, -1))
    cos_o = wo[..., 2]
    val = d * f * g / (4.0 * xp.clamp_min(cos_o, _EPS))
    ok = (wi[..., 2] > 0) & (cos_o > 0)
    return xp.where(ok, val, 0.0 * val)


def ggx_brdf(wi, wo, rho_d, rho_s, ax, ay):
    """The full BRDF f(wi, wo), 1/sr (docs/design.md section 3).

    ``wi`` (to the light) and ``wo`` (to the camera): (..., 3) unit vectors in the
    local frame; ``rho_d``, ``rho_s``, ``ax``, ``ay``: (...,) (broadcast).
    Zero where ``n.wi <= 0`` or ``n.wo <= 0``.
    """
    xp = namespace(wi, wo)
    cos_i, cos_o = wi[..., 2], wo[..., 2]
    spec = ggx_specular_cos(wi, wo, ax, ay) / xp.clamp_min(cos_i, _EPS)
    f = rho_d / xp.pi + rho_s * spec
    ok = (cos_i > 0) & (cos_o > 0)
    return xp.where(ok, f, 0.0 * f)
