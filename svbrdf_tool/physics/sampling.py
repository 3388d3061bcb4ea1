"""Random materials: GGX parameters drawn over the ranges of docs/design.md section 3.

The one sampler of random texels: the training data (:mod:`svbrdf_tool.training.data`
draws with a ``torch.Generator`` and gets float32 tensors), the fitting tests and
benchmarks (:mod:`svbrdf_tool.fitting.synthetic` renders its draws) and the exporter's
probe inputs (``models/export/probe.py``) draw with numpy (float64 arrays).  The
distribution, as the training data of Kang et al. 2018/2019 where it can be:

- positions uniform over the sample region ``[-W/2, W/2] x [-H/2, H/2]``, z = 0 (mm);
- normals within ``max_tilt_deg`` of +z, azimuth uniform, and the tilt either uniform in
  solid angle over that cap (``tilt_sigma_deg=None``, the fitting checks) or half-normal
  with ``tilt_sigma_deg``, redrawn above ``max_tilt_deg`` (training: biased towards +z as
  near-planar samples are, docs/training.md);
- tangents uniform in the tangent plane (a Gaussian vector made orthogonal to the normal);
- ``ax, ay`` log-uniform in [0.006, 0.503], a pair redrawn while both exceed
  :data:`ALPHA_REDRAW`;
- ``rho_d`` uniform in [0, 1], ``rho_s`` uniform in [0, 10] (gray).

The draws come in one fixed order from the generator given (positions, tilt, azimuth,
tangent guess, roughness pairs and their redraws, rho_d, rho_s), the same for both
libraries: a seed gives one draw, and a generator that is passed on advances.

>>> m = random_materials(4, seed=0)
>>> sorted(m), m["pos"].shape
(['ax', 'ay', 'normal', 'pos', 'rho_d', 'rho_s', 'tangent'], (4, 3))
"""

from __future__ import annotations

import math

import numpy as np

from .frames import shading_frame
from .ggx import ALPHA_MAX, ALPHA_MIN, RHO_D_MAX, RHO_S_MAX

ALPHA_REDRAW = 0.35
"""A pair of roughnesses is redrawn while both exceed this (Kang et al.)."""
MAX_REDRAWS = 100
"""Rounds of redrawing at most (each keeps ~3 % of the pairs it redraws; numpy and torch alike)."""


class _Draws:
    """Uniform [0, 1) and standard-normal draws from a numpy seed/Generator or a ``torch.Generator``,
    and the few array operations the sampler needs in that library."""

    def __init__(self, source, device=None):
        self.torch = type(source).__module__.startswith("torch")
        if self.torch:
            import torch  # a torch.Generator was passed: torch is there (the runtime never passes one)

            self.xp = torch
            self.uniform = lambda *shape: torch.rand(*shape, generator=source, device=device)
            self.normal = lambda *shape: torch.randn(*shape, generator=source, device=device)
            self.array = lambda values: torch.tensor(values, device=device)
            self.zeros = lambda *shape: torch.zeros(*shape, device=device)
        else:
            rng = np.random.default_rng(source)
            self.xp = np
            self.uniform = lambda *shape: rng.random(shape)
            self.normal = lambda *shape: rng.standard_normal(shape)
            self.array = np.array
            self.zeros = lambda *shape: np.zeros(shape)

    def concatenate(self, xs, axis):
        return self.xp.cat(xs, axis) if self.torch else np.concatenate(xs, axis)


def _tilts(n: int, r: _Draws, max_tilt_deg: float, tilt_sigma_deg: float | None):
    """(n,) angles of the normals from +z, radians."""
    tmax = math.radians(max_tilt_deg)
    if tilt_sigma_deg is None:  # uniform in solid angle: cos(tilt) uniform in [cos tmax, 1]
        return r.xp.arccos(1 - r.uniform(n) * (1 - math.cos(tmax)))
    sigma = math.radians(tilt_sigma_deg)
    theta = r.xp.abs(r.normal(n) * sigma)
    bad = theta > tmax
    while int(bad.sum()):  # a half-normal truncated at tmax: each round keeps the few still above it
        theta[bad] = r.xp.abs(r.normal(int(bad.sum())) * sigma)
        bad = theta > tmax
    return theta


def _alphas(n: int, r: _Draws):
    """``(ax, ay)`` (n,) log-uniform in [ALPHA_MIN, ALPHA_MAX], a pair redrawn while both exceed ALPHA_REDRAW."""
    lo, hi = math.log(ALPHA_MIN), math.log(ALPHA_MAX)
    draw = lambda k: r.xp.exp(lo + (hi - lo) * r.uniform(k, 2))
    a = draw(n)
    bad = (a > ALPHA_REDRAW).all(1)
    for _ in range(MAX_REDRAWS):
        if not int(bad.sum()):
            break
        a[bad] = draw(int(bad.sum()))
        bad = (a > ALPHA_REDRAW).all(1)
    return a[:, 0], a[:, 1]


def random_materials(n: int, seed, max_tilt_deg: float = 40.0, sample_size_mm=(200.0, 200.0),
                     tilt_sigma_deg: float | None = None, device=None) -> dict:
    """Random ground-truth parameters of ``n`` texels (distribution in the module docstring).

    Parameters
    ----------
    n : number of texels
    seed : an int seed or a ``numpy.random.Generator`` (float64 numpy arrays), or a
        ``torch.Generator`` (float32 torch tensors on ``device``); a generator advances
    max_tilt_deg : largest angle of a normal from +z, degrees
    sample_size_mm : (W, H) of the sample region, mm
    tilt_sigma_deg : None for tilts uniform in solid angle over the cap, else the sigma of
        a half-normal tilt (degrees), redrawn above ``max_tilt_deg``
    device : torch device of the tensors (torch generators only)

    Returns
    -------
    dict of ``pos`` (n, 3) mm, ``normal``, ``tangent`` (n, 3) world unit vectors,
    ``ax``, ``ay``, ``rho_d``, ``rho_s`` (n,)
    """
    r = _Draws(seed, device)
    half = r.array([float(sample_size_mm[0]) / 2, float(sample_size_mm[1]) / 2])
    pos = r.concatenate([(r.uniform(n, 2) * 2 - 1) * half, r.zeros(n, 1)], 1)
    theta = _tilts(n, r, max_tilt_deg, tilt_sigma_deg)
    phi = r.uniform(n) * (2 * math.pi)
    st = r.xp.sin(theta)
    tilted = r.xp.stack([st * r.xp.cos(phi), st * r.xp.sin(phi), r.xp.cos(theta)], 1)
    tangent, _, normal = shading_frame(tilted, r.normal(n, 3))  # an isotropic guess: uniform azimuth
    ax, ay = _alphas(n, r)
    return dict(pos=pos, normal=normal, tangent=tangent, ax=ax, ay=ay,
                rho_d=r.uniform(n) * RHO_D_MAX, rho_s=r.uniform(n) * RHO_S_MAX)
