"""The per-texel reference fit (Kang et al. 2018/2019): scipy L-BFGS-B on the whole lumitexel.

For comparison with :func:`svbrdf_tool.fitting.fit_lumitexels` only (benchmarks
and tests); it is ~1,000x slower.  As Kang et al. 2019 fit (their public code; see
docs/fitting.md, Speed): all seven parameters at once -- normal (polar angles theta,
phi), tangent angle psi, ax, ay, rho_d, rho_s -- on *all* the LEDs, L-BFGS-B
with ``maxiter = 100``, the bounds of docs/design.md section 3, the normal started at
the half vector of the view and the brightest LED, both alphas at
``sqrt(0.006 * 0.503)``, up to 5 restarts.

Choices where the description is silent (documented in docs/fitting.md):

- objective: the same log-space residuals as the batched fit, over every LED of
  the specular lumitexel and every group of the diffuse one,
  ``sum (log(m + eps) - log(y + eps))^2`` with ``eps = eps_rel * max(y)`` per
  lumitexel; the model is the shared :func:`svbrdf_tool.physics.lumitexel_basis`
  in float64 (group means as in :func:`svbrdf_tool.physics.lumitexels`);
- gradient: forward differences, the 8 evaluations of one gradient batched into
  one call of the shared physics;
- albedos start at the least-squares scale of each lumitexel at the starting
  geometry;
- a restart (random normal within 15 degrees of the start, log-uniform alphas,
  random tangent angle) is made while the RMS log residual over the LEDs and
  groups that carry signal exceeds ``restart_rms``; the best run is kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from ..physics import ALPHA_MAX, ALPHA_MIN, RHO_D_MAX, RHO_S_MAX, half_vector, lumitexel_basis, view_direction
from ..physics.lumitexel import Rig
from .diffuse import GroupLayout
from .init import ALPHA_START

N_PARAMS = 7
THETA_MAX = np.radians(89.0)
BOUNDS = [
    (0.0, THETA_MAX),  # theta of the normal
    (None, None),  # phi
    (None, None),  # psi, tangent angle
    (ALPHA_MIN, ALPHA_MAX),
    (ALPHA_MIN, ALPHA_MAX),
    (0.0, RHO_D_MAX),
    (0.0, RHO_S_MAX),
]


@dataclass
class ReferenceFit:
    """One texel: ``normal``, ``tangent`` (3,), ``ax``, ``ay``, ``rho_d``, ``rho_s``,
    ``cost``, ``runs`` (1 + restarts), ``evaluations`` (objective+gradient calls), ``seconds``."""

    normal: np.ndarray
    tangent: np.ndarray
    ax: float
    ay: float
    rho_d: float
    rho_s: float
    cost: float
    runs: int
    evaluations: int
    seconds: float


def _frames(x):
    """Normal and tangent (K, 3) of parameter vectors ``x`` (K, 7)."""
    th, ph, ps = x[:, 0], x[:, 1], x[:, 2]
    n = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    t0 = np.stack([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th)], -1)  # d n / d theta
    b0 = np.stack([-np.sin(ph), np.cos(ph), np.zeros_like(ph)], -1)  # n x t0
    t = np.cos(ps)[:, None] * t0 + np.sin(ps)[:, None] * b0
    return n, t


class _Objective:
    def __init__(self, rig, layout, position, diffuse, specular, eps_rel):
        self.rig, self.layout = rig, layout
        self.pos = np.asarray(position, np.float64)[None]
        self.yd = np.asarray(diffuse, np.float64)
        self.ys = np.asarray(specular, np.float64)
        self.eps_d = eps_rel * max(self.yd.max(), 1e-300)
        self.eps_s = eps_rel * max(self.ys.max(), 1e-300)
        self.log_yd = np.log(self.yd + self.eps_d)
        self.log_ys = np.log(self.ys + self.eps_s)
        self.signal = np.concatenate([self.yd > self.eps_d, self.ys > self.eps_s])
        self.evaluations = 0

    def unit_lumitexels(self, x):
        n, t = _frames(x)
        pos = np.repeat(self.pos, x.shape[0], 0)
        dif, spe = lumitexel_basis(self.rig, pos, n, t, x[:, 3], x[:, 4])
        lay = self.layout
        dg = np.where(lay.pad[None], 0.0, dif[:, lay.order]).sum(-1) / lay.size[None]
        return dg, spe

    def residuals(self, x):
        dg, spe = self.unit_lumitexels(x)
        rd = np.log(x[:, 5:6] * dg + self.eps_d) - self.log_yd
        rs = np.log(x[:, 6:7] * spe + self.eps_s) - self.log_ys
        return np.concatenate([rd, rs], 1)

    def __call__(self, x):
        """Objective and forward-difference gradient, one batched evaluation."""
        self.evaluations += 1
        X = np.repeat(x[None], N_PARAMS + 1, 0)
        h = np.array([1e-7, 1e-7, 1e-7, 1e-7 * x[3], 1e-7 * x[4], 1e-7 * max(x[5], 1e-3), 1e-7 * max(x[6], 1e-3)])
        sign = np.ones(N_PARAMS)
        for i, (lo, hi) in enumerate(BOUNDS):
            if hi is not None and x[i] + h[i] > hi:
                sign[i] = -1.0
        X[1 + np.arange(N_PARAMS), np.arange(N_PARAMS)] += sign * h
        f = np.sum(self.residuals(X) ** 2, axis=1)
        return f[0], (f[1:] - f[0]) / (sign * h)


def fit_reference_texel(
    rig: Rig,
    layout: GroupLayout,
    position_mm,
    diffuse,
    specular,
    maxiter: int = 100,
    restarts: int = 5,
    restart_rms: float = 0.04,
    eps_rel: float = 1e-3,
    seed: int = 0,
) -> ReferenceFit:
    """Fit one texel (``diffuse`` (G,), ``specular`` (L,)) the reference way; see the module docstring."""
    t0 = time.perf_counter()
    obj = _Objective(rig, layout, position_mm, diffuse, specular, eps_rel)
    rng = np.random.default_rng(seed)
    wo = view_direction(rig, obj.pos.astype(np.asarray(rig.led_positions_mm).dtype)).astype(np.float64)[0]
    brightest = np.asarray(rig.led_positions_mm, np.float64)[int(np.argmax(obj.ys))] - obj.pos[0]
    n0 = half_vector(brightest / np.linalg.norm(brightest), wo)

    def start(n, ax, ay, psi):
        th = min(np.arccos(np.clip(n[2], -1, 1)), THETA_MAX)
        x = np.array([th, np.arctan2(n[1], n[0]), psi, ax, ay, 1.0, 1.0])
        dg, spe = obj.unit_lumitexels(x[None])
        x[5] = np.clip(np.dot(dg[0], obj.yd) / max(np.dot(dg[0], dg[0]), 1e-300), 0.0, RHO_D_MAX)
        x[6] = np.clip(np.dot(spe[0], obj.ys) / max(np.dot(spe[0], spe[0]), 1e-300), 0.0, RHO_S_MAX)
        return x

    best = None
    runs = 0
    x0 = start(n0, ALPHA_START, ALPHA_START, 0.0)
    for run in range(restarts + 1):
        if run > 0:
            axis = np.cross(n0, rng.normal(size=3))
            axis /= np.linalg.norm(axis)
            ang = np.radians(15.0) * np.sqrt(rng.random())
            n = n0 * np.cos(ang) + np.cross(axis, n0) * np.sin(ang)
            a = np.exp(rng.uniform(np.log(ALPHA_MIN), np.log(ALPHA_MAX), 2))
            x0 = start(n / np.linalg.norm(n), a[0], a[1], rng.uniform(0, np.pi))
        res = minimize(obj, x0, jac=True, method="L-BFGS-B", bounds=BOUNDS, options={"maxiter": maxiter})
        runs += 1
        if best is None or res.fun < best.fun:
            best = res
        r = obj.residuals(best.x[None])[0]
        if np.sqrt(np.mean(r[obj.signal] ** 2)) <= restart_rms:
            break
    n, t = _frames(best.x[None])
    return ReferenceFit(
        normal=n[0],
        tangent=t[0],
        ax=float(best.x[3]),
        ay=float(best.x[4]),
        rho_d=float(best.x[5]),
        rho_s=float(best.x[6]),
        cost=float(best.fun),
        runs=runs,
        evaluations=obj.evaluations,
        seconds=time.perf_counter() - t0,
    )
