"""Probe inputs for export checks, parity tests and benchmarks: simulated measurements of random materials.

Texels on the flat sample (docs/design.md section 2) with random anisotropic GGX
parameters (the training ranges of Kang et al. 2019, docs/training.md: alphas log-uniform
in [0.006, 0.503], rho_d in [0, 1], rho_s in [0, 10], normals within ``max_tilt_deg``
of +z), rendered with the shared physics and measured with the model's patterns:
the inputs a real scan gives, so the gating routes them as it would in use.
"""

from __future__ import annotations

import numpy as np

from ..physics import ALPHA_MAX, ALPHA_MIN, RHO_D_MAX, RHO_S_MAX, Rig, full_lumitexel, lumitexels


def random_materials(rng, n: int, sample_size_mm=(200.0, 200.0), max_tilt_deg: float = 45.0):
    """``(positions_mm, normal, tangent, ax, ay, rho_d, rho_s)`` for ``n`` random texels (float64)."""
    w, h = (float(v) for v in sample_size_mm)
    pos = np.stack([rng.uniform(-w / 2, w / 2, n), rng.uniform(-h / 2, h / 2, n), np.zeros(n)], 1)
    tilt = np.radians(max_tilt_deg) * np.sqrt(rng.random(n))
    az = rng.uniform(0, 2 * np.pi, n)
    normal = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 1)
    t0 = rng.standard_normal((n, 3))
    tangent = t0 - (t0 * normal).sum(1, keepdims=True) * normal
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    la, lb = np.log(ALPHA_MIN), np.log(ALPHA_MAX)
    ax = np.exp(rng.uniform(la, lb, n))
    ay = np.exp(rng.uniform(la, lb, n))
    rho_d = rng.uniform(0, RHO_D_MAX, n)
    rho_s = rng.uniform(0, RHO_S_MAX, n)
    return pos, normal, tangent, ax, ay, rho_d, rho_s


def simulated_measurements(device, patterns, n: int, rng, chunk: int = 2048, with_positions: bool = False):
    """Gray measurements (n, K) float32 of random materials under ``patterns`` (K, L) on ``device``.

    ``with_positions``: return ``(measurements, positions_mm (n, 3))`` (for models that take positions).
    """
    rig = Rig.from_device(device)
    P = np.asarray(patterns, np.float64)
    mats = [a.astype(np.float32) for a in random_materials(rng, n, device.sample_size_mm)]
    out = np.empty((n, P.shape[0]), np.float32)
    for s in range(0, n, chunk):
        sl = slice(s, min(s + chunk, n))
        out[sl] = full_lumitexel(rig, *(a[sl] for a in mats)) @ P.T
    return (out, mats[0]) if with_positions else out


def simulated_batch(device, patterns, n: int, rng, chunk: int = 2048):
    """``(measurements (n, K), diffuse (n, G), specular (n, L))`` float32: inputs and their true lumitexels."""
    rig = Rig.from_device(device)
    P = np.asarray(patterns, np.float32)
    mats = [a.astype(np.float32) for a in random_materials(rng, n, device.sample_size_mm)]
    m = np.empty((n, P.shape[0]), np.float32)
    d = np.empty((n, device.n_groups), np.float32)
    s = np.empty((n, device.n_leds), np.float32)
    for a in range(0, n, chunk):
        sl = slice(a, min(a + chunk, n))
        part = [v[sl] for v in mats]
        d[sl], s[sl] = lumitexels(rig, *part)
        m[sl] = full_lumitexel(rig, *part) @ P.T
    return m, d, s
