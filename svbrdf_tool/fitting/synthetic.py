"""Synthetic lumitexels with known parameters, rendered by the shared physics: for checking a fit.

Used by the fitting tests and ``benchmarks/bench_fitting.py``; also useful to
check :func:`~svbrdf_tool.fitting.fit_lumitexels` on another device.  Render with
a float64 rig (``Rig.from_device(device, dtype=np.float64)``).

Parameter distribution (docs/design.md section 3 ranges, as the training data of Kang et
al.): alphas log-uniform in [0.006, 0.503], a pair redrawn while both exceed 0.35;
rho_d uniform in [0, 1]; rho_s uniform in [0, 10]; normals uniform over the cap
within ``max_tilt_deg`` of +z; tangents uniform in the tangent plane; positions
uniform over the 200 x 200 mm sample (z = 0).
"""

from __future__ import annotations

import numpy as np

from svbrdf_tool.physics import ALPHA_MAX, ALPHA_MIN, lumitexel_basis, lumitexels


def random_texels(n: int, seed: int, max_tilt_deg: float = 40.0) -> dict:
    """Random ground-truth parameters: pos (n, 3) mm, normal, tangent (n, 3), ax, ay, rho_d, rho_s (n,)."""
    rng = np.random.default_rng(seed)
    pos = np.c_[rng.uniform(-100, 100, (n, 2)), np.zeros(n)]
    cos_t = rng.uniform(np.cos(np.radians(max_tilt_deg)), 1.0, n)
    th, ph = np.arccos(cos_t), rng.uniform(0, 2 * np.pi, n)
    normal = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    tr = rng.normal(size=(n, 3))
    tangent = tr - np.sum(tr * normal, -1, keepdims=True) * normal
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    lo, hi = np.log(ALPHA_MIN), np.log(ALPHA_MAX)
    ax, ay = np.exp(rng.uniform(lo, hi, n)), np.exp(rng.uniform(lo, hi, n))
    for _ in range(100):
        redo = (ax > 0.35) & (ay > 0.35)
        if not redo.any():
            break
        ax[redo], ay[redo] = np.exp(rng.uniform(lo, hi, redo.sum())), np.exp(rng.uniform(lo, hi, redo.sum()))
    return dict(
        pos=pos,
        normal=normal,
        tangent=tangent,
        ax=ax,
        ay=ay,
        rho_d=rng.uniform(0, 1, n),
        rho_s=rng.uniform(0, 10, n),
    )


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
