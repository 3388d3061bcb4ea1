"""Synthetic SVBRDFs for the output writers' tests (and the viewer screenshots).

Built in code, in the device frame of docs/design.md section 2 (row 0 at +y, column 0 at -x).
"""

from __future__ import annotations

import numpy as np

from svbrdf_tool.svbrdf import SVBRDF


def _grid(res: int, size_mm):
    w, h = size_mm
    j = np.arange(res)
    x = -w / 2 + (j + 0.5) * w / res
    y = h / 2 - (j + 0.5) * h / res
    return np.meshgrid(x, y)  # (R, R) each: X varies along columns, Y along rows


def brushed_metal(res: int = 64, angle_deg: float = 30.0, a_along: float = 0.02, a_across: float = 0.2,
                  rho_s=(2.0, 1.6, 1.1), rho_d=(0.03, 0.03, 0.035), tilt_deg: float = 3.0,
                  size_mm=(200.0, 200.0), mask_border: int = 0, garbage: float = np.nan,
                  seed: int = 0) -> SVBRDF:
    """Brushed metal: grooves along the tangent at ``angle_deg`` from +x (counter-clockwise, device
    frame), smooth along the grooves (``ax = a_along``), rough across (``ay = a_across``).

    Per-groove noise (constant along the grooves) tilts the normal across the grooves by up to
    ``tilt_deg`` and modulates rho_s by +-10 % and the alphas by +-5 %.  ``mask_border`` texels
    at each edge are masked out and filled with ``garbage`` (NaN by default), which the writers
    must ignore.
    """
    rng = np.random.default_rng(seed)
    X, Y = _grid(res, size_mm)
    th = np.deg2rad(angle_deg)
    t0 = np.array([np.cos(th), np.sin(th), 0.0])
    b0 = np.array([-np.sin(th), np.cos(th), 0.0])
    across = X * b0[0] + Y * b0[1]  # mm, coordinate across the grooves
    # groove noise: a random function of the across-coordinate only
    freqs = rng.uniform(0.2, 2.0, 8)
    phases = rng.uniform(0, 2 * np.pi, 8)
    g = sum(np.sin(f * across + p) for f, p in zip(freqs, phases)) / np.sqrt(8 / 2)
    g = np.clip(g / 2.0, -1, 1)
    tilt = np.deg2rad(tilt_deg) * g
    n = np.cos(tilt)[..., None] * np.array([0, 0, 1.0]) + np.sin(tilt)[..., None] * b0
    t = np.broadcast_to(t0, n.shape).copy()  # already perpendicular to n (n lies in the b0-z plane)
    ax = a_along * (1 + 0.05 * g)
    ay = a_across * (1 - 0.05 * g)
    spec = np.asarray(rho_s, float) * (1 + 0.1 * g)[..., None]
    diff = np.broadcast_to(np.asarray(rho_d, float), n.shape).copy()
    mask = np.ones((res, res), bool)
    if mask_border:
        k = mask_border
        mask[:k] = mask[-k:] = False
        mask[:, :k] = mask[:, -k:] = False
        for a in (n, t, spec, diff):
            a[~mask] = garbage
    return SVBRDF(
        diffuse_albedo=diff.astype(np.float32), specular_albedo=spec.astype(np.float32),
        normal=n.astype(np.float32), tangent=t.astype(np.float32),
        roughness=np.stack([ax, ay], -1).astype(np.float32), mask=mask,
        sample_size_mm=np.asarray(size_mm, float), meta={"material": f"brushed_metal({angle_deg} deg)"},
    )


def spun_metal(res: int = 64, a_radial: float = 0.25, a_tangential: float = 0.03, size_mm=(200.0, 200.0),
               seed: int = 1) -> SVBRDF:
    """Spun (lathe-turned) metal: circular grooves around the centre.  The tangent is the radial
    direction and ``ax = a_radial > ay`` (rough across the circular grooves), so the anisotropy
    direction is the tangent itself and varies over the sample."""
    rng = np.random.default_rng(seed)
    X, Y = _grid(res, size_mm)
    r = np.hypot(X, Y) + 1e-6
    radial = np.stack([X / r, Y / r, np.zeros_like(X)], -1)
    ring = np.sin(r * rng.uniform(0.8, 1.2)) * 0.5 + np.sin(r * 0.31 + 1.0) * 0.5
    n = np.broadcast_to(np.array([0, 0, 1.0]), radial.shape).copy()
    ax = a_radial * (1 + 0.05 * ring)
    ay = a_tangential * (1 + 0.05 * ring)
    spec = np.array([1.2, 1.25, 1.3]) * (1 + 0.08 * ring)[..., None]
    diff = np.broadcast_to(np.array([0.04, 0.04, 0.04]), radial.shape).copy()
    return SVBRDF(
        diffuse_albedo=diff.astype(np.float32), specular_albedo=spec.astype(np.float32),
        normal=n.astype(np.float32), tangent=radial.astype(np.float32),
        roughness=np.stack([ax, ay], -1).astype(np.float32), mask=np.ones((res, res), bool),
        sample_size_mm=np.asarray(size_mm, float), meta={"material": "spun_metal"},
    )


def isotropic_plastic(res: int = 64, alpha: float = 0.08, size_mm=(200.0, 200.0), tilt_deg: float = 0.0,
                      tilt_towards=(1.0, 0.0), quadrants: bool = False) -> SVBRDF:
    """A uniform isotropic dielectric (ax = ay): the control for the highlight-shape test.

    ``tilt_deg`` tilts the (uniform) normal from +z towards the device-frame direction
    ``tilt_towards`` (x, y).  ``quadrants`` paints rho_d by quadrant of the texture: red in
    the top-left (rows < R/2, columns < R/2), green top-right, blue bottom-left, grey
    bottom-right -- to check the image orientation in a viewer.
    """
    shape = (res, res, 3)
    tau = np.deg2rad(tilt_deg)
    d = np.asarray(tilt_towards, float) / np.linalg.norm(tilt_towards)
    n0 = np.array([np.sin(tau) * d[0], np.sin(tau) * d[1], np.cos(tau)])
    t0 = np.array([1.0, 0.0, 0.0]) - n0[0] * n0
    t0 /= np.linalg.norm(t0)
    rho_d = np.full(shape, [0.5, 0.1, 0.08])
    if quadrants:
        h = res // 2
        rho_d[:h, :h] = [0.8, 0.02, 0.02]
        rho_d[:h, h:] = [0.02, 0.8, 0.02]
        rho_d[h:, :h] = [0.02, 0.02, 0.8]
        rho_d[h:, h:] = [0.3, 0.3, 0.3]
    return SVBRDF(
        diffuse_albedo=rho_d.astype(np.float32),
        specular_albedo=np.full(shape, 1.0, np.float32),
        normal=np.broadcast_to(n0, shape).astype(np.float32),
        tangent=np.broadcast_to(t0, shape).astype(np.float32),
        roughness=np.full((res, res, 2), alpha, np.float32), mask=np.ones((res, res), bool),
        sample_size_mm=np.asarray(size_mm, float), meta={"material": "isotropic_plastic"},
    )
