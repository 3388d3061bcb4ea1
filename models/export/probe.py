"""Probe inputs for export checks, parity tests and benchmarks: simulated measurements of random materials.

Texels on the flat sample (docs/design.md section 2) with random anisotropic GGX
parameters (:func:`svbrdf_tool.physics.sampling.random_materials`, the sampler the
fitting checks use, with normals within :data:`MAX_TILT_DEG` of +z), rendered with
the shared physics and measured with the model's patterns: the inputs a real scan
gives, so the gating routes them as it would in use.
"""

from __future__ import annotations

import numpy as np

from ..physics import Rig, full_lumitexel, lumitexels
from ..physics.sampling import random_materials

MAX_TILT_DEG = 45.0
"""Largest angle of a probe texel's normal from +z, degrees."""
_FIELDS = ("pos", "normal", "tangent", "ax", "ay", "rho_d", "rho_s")  # the argument order of lumitexels


def _materials(device, n: int, rng) -> list:
    """The random materials' arrays in the argument order of :func:`~svbrdf_tool.physics.lumitexels`, float32."""
    m = random_materials(n, rng, max_tilt_deg=MAX_TILT_DEG, sample_size_mm=device.sample_size_mm)
    return [m[k].astype(np.float32) for k in _FIELDS]


def simulated_measurements(device, patterns, n: int, rng, chunk: int = 2048, with_positions: bool = False):
    """Gray measurements (n, K) float32 of random materials under ``patterns`` (K, L) on ``device``.

    ``with_positions``: return ``(measurements, positions_mm (n, 3))`` (for models that take positions).
    """
    rig = Rig.from_device(device)
    P = np.asarray(patterns, np.float64)
    mats = _materials(device, n, rng)
    out = np.empty((n, P.shape[0]), np.float32)
    for s in range(0, n, chunk):
        sl = slice(s, min(s + chunk, n))
        out[sl] = full_lumitexel(rig, *(a[sl] for a in mats)) @ P.T
    return (out, mats[0]) if with_positions else out


def simulated_batch(device, patterns, n: int, rng, chunk: int = 2048):
    """``(measurements (n, K), diffuse (n, G), specular (n, L))`` float32: inputs and their true lumitexels."""
    rig = Rig.from_device(device)
    P = np.asarray(patterns, np.float32)
    mats = _materials(device, n, rng)
    m = np.empty((n, P.shape[0]), np.float32)
    d = np.empty((n, device.n_groups), np.float32)
    s = np.empty((n, device.n_leds), np.float32)
    for a in range(0, n, chunk):
        sl = slice(a, min(a + chunk, n))
        part = [v[sl] for v in mats]
        d[sl], s[sl] = lumitexels(rig, *part)
        m[sl] = full_lumitexel(rig, *part) @ P.T
    return m, d, s
