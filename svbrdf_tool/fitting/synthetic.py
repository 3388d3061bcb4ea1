"""Synthetic lumitexels with known parameters, rendered by the shared physics: for checking a fit.

Used by the fitting tests and ``benchmarks/bench_fitting.py``; also useful to
check :func:`~svbrdf_tool.fitting.fit_lumitexels` on another device.  The
parameters come from :func:`svbrdf_tool.physics.sampling.random_materials` (its
docstring has the distribution); render them with a float64 rig
(``Rig.from_device(device, dtype=np.float64)``).
"""

from __future__ import annotations

import numpy as np

from ..physics import lumitexel_basis, lumitexels


def render(rig, p: dict, noise: float = 0.0, seed: int = 1):
    """Diffuse (n, G) and specular (n, L) lumitexels (float32) with multiplicative Gaussian noise."""
    dg, sp = lumitexels(rig, p["pos"], p["normal"], p["tangent"], p["ax"], p["ay"], p["rho_d"], p["rho_s"])
    if noise:
        rng = np.random.default_rng(seed)
        dg = np.maximum(dg * (1 + noise * rng.standard_normal(dg.shape)), 0)
        sp = np.maximum(sp * (1 + noise * rng.standard_normal(sp.shape)), 0)
    return dg.astype(np.float32), sp.astype(np.float32)


def render_rgb(rig, p: dict, rho_d_rgb, rho_s_rgb, patterns):
    """RGB measurements (n, K, 3) under ``patterns`` (K, L): per channel the full lumitexel times the patterns."""
    dif, spe = lumitexel_basis(rig, p["pos"], p["normal"], p["tangent"], p["ax"], p["ay"])
    a, b = dif @ patterns.T, spe @ patterns.T  # (n, K)
    return a[:, :, None] * rho_d_rgb[:, None, :] + b[:, :, None] * rho_s_rgb[:, None, :]


def angle_deg(a, b, axial: bool = False):
    """Angle between unit vectors (..., 3) in degrees, accurate near 0 (atan2 form)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    dot = np.sum(a * b, -1)
    if axial:
        dot = np.abs(dot)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), dot))


def canonical_truth(p: dict):
    """Ground truth in the fit's canonical form: larger alpha first, tangent along it."""
    swap = p["ax"] < p["ay"]
    t = np.where(swap[:, None], np.cross(p["normal"], p["tangent"]), p["tangent"])
    return t, np.maximum(p["ax"], p["ay"]), np.minimum(p["ax"], p["ay"])
