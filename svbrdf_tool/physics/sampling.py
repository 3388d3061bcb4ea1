"""Random materials: GGX parameters drawn over the ranges of docs/design.md section 3.

One sampler for everything that checks the physics on random texels: the fitting
tests and benchmarks (:mod:`svbrdf_tool.fitting.synthetic` renders its draws) and
the exporter's probe inputs (``models/export/probe.py``).  The distribution, as the
training data of Kang et al. 2018/2019 where it can be:

- positions uniform over the sample region ``[-W/2, W/2] x [-H/2, H/2]``, z = 0 (mm);
- normals uniform (in solid angle) over the cap within ``max_tilt_deg`` of +z;
- tangents uniform in the tangent plane (a Gaussian vector made orthogonal to the normal);
- ``ax, ay`` log-uniform in [0.006, 0.503], a pair redrawn while both exceed
  :data:`ALPHA_REDRAW`;
- ``rho_d`` uniform in [0, 1], ``rho_s`` uniform in [0, 10] (gray).

The training sampler (``svbrdf_tool.training.data``) draws with torch and tilts its
normals by a half-normal angle instead (docs/training.md).

>>> m = random_materials(4, seed=0)
>>> sorted(m), m["pos"].shape
(['ax', 'ay', 'normal', 'pos', 'rho_d', 'rho_s', 'tangent'], (4, 3))
"""

from __future__ import annotations

import numpy as np

from .frames import orthogonal_tangent
from .ggx import ALPHA_MAX, ALPHA_MIN, RHO_D_MAX, RHO_S_MAX

ALPHA_REDRAW = 0.35
"""A pair of roughnesses is redrawn while both exceed this (Kang et al.)."""
MAX_REDRAWS = 100
"""Rounds of redrawing at most (each keeps ~3 % of the pairs it redraws)."""


def random_materials(n: int, seed, max_tilt_deg: float = 40.0, sample_size_mm=(200.0, 200.0)) -> dict:
    """Random ground-truth parameters of ``n`` texels (float64; distribution in the module docstring).

    Parameters
    ----------
    n : number of texels
    seed : an int seed, or a ``numpy.random.Generator`` to draw from (it advances)
    max_tilt_deg : largest angle of a normal from +z, degrees
    sample_size_mm : (W, H) of the sample region, mm

    Returns
    -------
    dict of ``pos`` (n, 3) mm, ``normal``, ``tangent`` (n, 3) world unit vectors,
    ``ax``, ``ay``, ``rho_d``, ``rho_s`` (n,)
    """
    rng = np.random.default_rng(seed)
    half = np.array([float(sample_size_mm[0]) / 2, float(sample_size_mm[1]) / 2])
    pos = np.c_[rng.uniform(-half, half, (n, 2)), np.zeros(n)]
    cos_t = rng.uniform(np.cos(np.radians(max_tilt_deg)), 1.0, n)
    th, ph = np.arccos(cos_t), rng.uniform(0, 2 * np.pi, n)
    normal = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    tangent = orthogonal_tangent(rng.normal(size=(n, 3)), normal)
    lo, hi = np.log(ALPHA_MIN), np.log(ALPHA_MAX)
    ax, ay = np.exp(rng.uniform(lo, hi, n)), np.exp(rng.uniform(lo, hi, n))
    for _ in range(MAX_REDRAWS):
        redo = (ax > ALPHA_REDRAW) & (ay > ALPHA_REDRAW)
        if not redo.any():
            break
        ax[redo], ay[redo] = np.exp(rng.uniform(lo, hi, redo.sum())), np.exp(rng.uniform(lo, hi, redo.sum()))
    return dict(pos=pos, normal=normal, tangent=tangent, ax=ax, ay=ay,
                rho_d=rng.uniform(0, RHO_D_MAX, n), rho_s=rng.uniform(0, RHO_S_MAX, n))
