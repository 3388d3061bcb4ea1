"""Anisotropic GGX of docs/design.md section 3 (svbrdf_tool.physics.ggx): pbrt-style properties.

Each property runs under numpy and torch (the ``xp`` fixture).  Integrals over the
sphere use quadratures matched to the lobe, so they are accurate to ~1e-6 even at
``ax = 0.006``; the tolerances below are set from that accuracy, not loosened to
whatever passes:

- slope space: a half vector ``h`` is parametrised by its scaled microfacet slope
  ``(p, q) = (ax tan(theta') cos(phi), ay tan(theta') sin(phi))``,
  ``h = normalize(-p, -q, 1)``, ``d omega_h = hz^3 dp dq``; Gauss-Legendre in
  ``theta'`` in [0, pi/2), midpoint rule in ``phi`` (periodic, spectrally accurate).
- a world spherical grid (theta, phi) with geometrically graded Gauss-Legendre panels
  in theta, an independent parametrisation that knows nothing about the alphas.

References: Walter et al. 2007 (GGX); Heitz 2014, "Understanding the
Masking-Shadowing Function in Microfacet-Based BRDFs" (weak white furnace test);
pbrt-v4 ``TrowbridgeReitzDistribution`` (the tan/cos form of D and Lambda).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from svbrdf_tool.physics import (
    ALPHA_MAX,
    ALPHA_MIN,
    F0,
    fresnel_schlick,
    ggx_brdf,
    ggx_d,
    ggx_specular_cos,
    half_vector,
    smith_g1,
)

# Alpha pairs: the range ends (docs/design.md section 3), strongly anisotropic pairs both ways, a mid pair.
ALPHA_PAIRS = [
    (ALPHA_MIN, ALPHA_MIN),
    (ALPHA_MIN, ALPHA_MAX),
    (ALPHA_MAX, ALPHA_MIN),
    (0.05, 0.3),
    (0.2, 0.1),
    (ALPHA_MAX, ALPHA_MAX),
]
VIEW_THETAS_DEG = [0.0, 30.0, 60.0, 80.0, 89.0]

RTOL_EXACT_F64 = 1e-12  # one closed form against another in float64: rounding only
RTOL_D_NORM_SLOPE = 1e-9  # slope-space quadrature integrates 1/(pi (1+rho^2)^2) to ~1e-15
RTOL_D_NORM_SPHERE = 1e-6  # graded spherical grid: 5e-11 measured at ax=0.006, ay=0.503
RTOL_WEAK_FURNACE = 2e-5  # kink of max(0, wo.h) limits the quadrature to ~1e-6 (measured)
ATOL_ALBEDO = 1e-4  # quadrature error of directional albedos (~1e-6 measured) plus margin
RTOL_SMOOTH_MIRROR = 2e-3  # ax = ay = 0.006: albedo tends to F(cos theta_o) G1^2 up to the lobe's width


# --------------------------------------------------------------------------- helpers
def _direction(theta_deg, phi_deg):
    t, p = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


def _random_unit(rng, n, upper=False):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    if upper:
        v[:, 2] = np.abs(v[:, 2]) + 1e-3
        v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v


def _log_uniform_alpha(rng, n):
    return np.exp(rng.uniform(math.log(ALPHA_MIN), math.log(ALPHA_MAX), n))


def slope_space_grid(ax, ay, n_theta=128, n_phi=512):
    """Half vectors (n_theta, n_phi, 3) and solid-angle weights (n_theta, n_phi), sr, concentrated on the lobe."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    theta = (x + 1) * np.pi / 4
    w_theta = w * np.pi / 4
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    T, P = np.meshgrid(theta, phi, indexing="ij")
    rho = np.tan(T)
    p, q = ax * rho * np.cos(P), ay * rho * np.sin(P)
    h = np.stack([-p, -q, np.ones_like(p)], -1)
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    # d omega_h = hz^3 dp dq,  dp dq = ax ay rho d rho d phi,  d rho = d theta' / cos^2 theta'
    d_omega = h[..., 2] ** 3 * ax * ay * rho / np.cos(T) ** 2 * w_theta[:, None] * (2 * np.pi / n_phi)
    return h, d_omega


def spherical_grid(n_panels=24, n_gl=8, n_phi=2048):
    """World directions (.., 3) of the upper hemisphere and weights sin(theta) dtheta dphi, graded towards the pole."""
    edges = np.concatenate([[0.0], np.geomspace(1e-5, np.pi / 2, n_panels)])
    x, w = np.polynomial.legendre.leggauss(n_gl)
    lo, hi = edges[:-1, None], edges[1:, None]
    theta = ((lo + hi) / 2 + (hi - lo) / 2 * x).ravel()
    w_theta = ((hi - lo) / 2 * w).ravel()
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    T, P = np.meshgrid(theta, phi, indexing="ij")
    v = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
    return v, np.sin(T) * w_theta[:, None] * (2 * np.pi / n_phi)


def cosine_hemisphere_grid(n_theta=96, n_phi=192):
    """Directions and weights for smooth integrands over the upper hemisphere (Gauss-Legendre in cos theta)."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    mu = (x + 1) / 2
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    M, P = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - M * M)
    v = np.stack([s * np.cos(P), s * np.sin(P), M], -1)
    return v, (w / 2)[:, None] * np.ones_like(M) * (2 * np.pi / n_phi)


# Independent scalar references in pbrt's (theta, phi) form, plain Python math.
def ref_d(h, ax, ay):
    hx, hy, hz = (float(c) for c in h)
    if hz <= 0:
        return 0.0
    cos2 = hz * hz
    tan2 = (hx * hx + hy * hy) / cos2
    sin = math.hypot(hx, hy)
    cos_phi2, sin_phi2 = ((hx / sin) ** 2, (hy / sin) ** 2) if sin > 0 else (1.0, 0.0)
    e = tan2 * (cos_phi2 / ax**2 + sin_phi2 / ay**2)
    return 1.0 / (math.pi * ax * ay * cos2 * cos2 * (1 + e) ** 2)


def ref_g1(v, ax, ay):
    vx, vy, vz = (float(c) for c in v)
    if vz <= 0:
        return 0.0
    sin2 = vx * vx + vy * vy
    alpha2 = (ax * ax * vx * vx + ay * ay * vy * vy) / sin2 if sin2 > 0 else 0.0
    lam = (-1 + math.sqrt(1 + alpha2 * sin2 / (vz * vz))) / 2  # Lambda(v) of GGX
    return 1.0 / (1.0 + lam)


def ref_brdf(wi, wo, rho_d, rho_s, ax, ay):
    if wi[2] <= 0 or wo[2] <= 0:
        return 0.0
    h = np.asarray(wi) + np.asarray(wo)
    h = h / math.sqrt(float(h @ h))
    cos_ih = float(np.dot(wi, h))
    fresnel = 0.04 + 0.96 * (1 - cos_ih) ** 5
    spec = ref_d(h, ax, ay) * fresnel * ref_g1(wi, ax, ay) * ref_g1(wo, ax, ay) / (4 * wi[2] * wo[2])
    return rho_d / math.pi + rho_s * spec


# ------------------------------------------------------------------------------ D(h)
@pytest.mark.parametrize("ax, ay", ALPHA_PAIRS)
def test_d_at_normal_is_one_over_pi_ax_ay(xp, ax, ay):
    d = ggx_d(xp.asarray([0.0, 0.0, 1.0]), xp.asarray(ax), xp.asarray(ay))
    assert float(xp.to_numpy(d)) == pytest.approx(1.0 / (math.pi * ax * ay), rel=RTOL_EXACT_F64)


def test_d_hand_values(xp):
    # isotropic alpha = 0.5 at h = n: 1 / (pi 0.25) = 1.2732395...
    d = ggx_d(xp.asarray([0.0, 0.0, 1.0]), xp.asarray(0.5), xp.asarray(0.5))
    assert float(xp.to_numpy(d)) == pytest.approx(1.2732395447351628, rel=RTOL_EXACT_F64)
    # h at 45 degrees along t, ax = 0.5, ay = 0.1: e = 0.5/0.25 + 0 + 0.5 = 2.5,
    # D = 1 / (pi 0.05 2.5^2) = 1.0185916...
    h = xp.asarray([math.sqrt(0.5), 0.0, math.sqrt(0.5)])
    d = ggx_d(h, xp.asarray(0.5), xp.asarray(0.1))
    assert float(xp.to_numpy(d)) == pytest.approx(1.0 / (math.pi * 0.05 * 6.25), rel=RTOL_EXACT_F64)
    assert float(xp.to_numpy(d)) == pytest.approx(1.0185916357881302, rel=RTOL_EXACT_F64)


def test_d_matches_pbrt_form(xp):
    rng = np.random.default_rng(1)
    h = _random_unit(rng, 200, upper=True)
    ax, ay = _log_uniform_alpha(rng, 200), _log_uniform_alpha(rng, 200)
    got = xp.to_numpy(ggx_d(xp.asarray(h), xp.asarray(ax), xp.asarray(ay)))
    want = [ref_d(h[i], ax[i], ay[i]) for i in range(200)]
    np.testing.assert_allclose(got, want, rtol=1e-10)  # tan^2 form loses a few digits at steep h


def test_d_zero_below_horizon(xp):
    rng = np.random.default_rng(2)
    h = _random_unit(rng, 100)
    h[:, 2] = -np.abs(h[:, 2])
    h[0] = [1.0, 0.0, 0.0]  # exactly on the horizon
    d = xp.to_numpy(ggx_d(xp.asarray(h), xp.asarray(0.1), xp.asarray(0.3)))
    assert np.all(d == 0.0)


@pytest.mark.parametrize("ax, ay", ALPHA_PAIRS)
def test_d_normalised_in_slope_space(xp, ax, ay):
    """int D(h) (h.n) d omega_h = 1 (Walter 2007, eq. 4)."""
    h, d_omega = slope_space_grid(ax, ay, n_theta=64, n_phi=256)
    d = xp.to_numpy(ggx_d(xp.asarray(h), xp.asarray(ax), xp.asarray(ay)))
    assert np.sum(d * h[..., 2] * d_omega) == pytest.approx(1.0, rel=RTOL_D_NORM_SLOPE)


@pytest.mark.parametrize("ax, ay", ALPHA_PAIRS)
def test_d_normalised_on_spherical_grid(ax, ay):
    """The same integral on a world (theta, phi) grid that does not follow the alphas."""
    h, d_omega = spherical_grid()
    d = ggx_d(h, ax, ay)
    assert np.sum(d * h[..., 2] * d_omega) == pytest.approx(1.0, rel=RTOL_D_NORM_SPHERE)


# ----------------------------------------------------------------------------- G1(v)
def test_g1_in_unit_interval(xp):
    rng = np.random.default_rng(3)
    v = _random_unit(rng, 2000)
    v[:5] = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, -1], [math.sqrt(0.5), 0, math.sqrt(0.5)]]
    ax = np.concatenate([[ALPHA_MIN, ALPHA_MAX], _log_uniform_alpha(rng, 1998)])
    ay = np.concatenate([[ALPHA_MAX, ALPHA_MIN], _log_uniform_alpha(rng, 1998)])
    g = xp.to_numpy(smith_g1(xp.asarray(v), xp.asarray(ax), xp.asarray(ay)))
    assert np.all(np.isfinite(g))
    assert np.all((g >= 0) & (g <= 1))
    assert np.all(g[v[:, 2] <= 0] == 0)


def test_g1_hand_values(xp):
    # v = n: no masking.
    assert float(xp.to_numpy(smith_g1(xp.asarray([0.0, 0.0, 1.0]), xp.asarray(0.3), xp.asarray(0.1)))) == 1.0
    # theta = 60 deg along t, ax = 0.5: Lambda = (-1 + sqrt(1 + 0.25 * 3)) / 2 = 0.16143783,
    # G1 = 1 / (1 + Lambda) = 0.86100175; ay must not matter along t.
    v = xp.asarray([math.sin(math.pi / 3), 0.0, 0.5])
    for ay in (0.5, 0.006, 0.503):
        g = float(xp.to_numpy(smith_g1(v, xp.asarray(0.5), xp.asarray(ay))))
        assert g == pytest.approx(0.86100175, abs=1e-8)
    # along b the same value comes from ay
    v = xp.asarray([0.0, math.sin(math.pi / 3), 0.5])
    g = float(xp.to_numpy(smith_g1(v, xp.asarray(0.006), xp.asarray(0.5))))
    assert g == pytest.approx(0.86100175, abs=1e-8)


def test_g1_matches_pbrt_lambda_form(xp):
    rng = np.random.default_rng(4)
    v = _random_unit(rng, 200, upper=True)
    ax, ay = _log_uniform_alpha(rng, 200), _log_uniform_alpha(rng, 200)
    got = xp.to_numpy(smith_g1(xp.asarray(v), xp.asarray(ax), xp.asarray(ay)))
    want = [ref_g1(v[i], ax[i], ay[i]) for i in range(200)]
    np.testing.assert_allclose(got, want, rtol=1e-10)


@pytest.mark.parametrize("ax, ay", ALPHA_PAIRS)
@pytest.mark.parametrize("theta_o", VIEW_THETAS_DEG)
def test_weak_white_furnace(ax, ay, theta_o):
    """Heitz 2014, eq. 2: int G1(wo) D(h) <wo, h>+ d omega_h = cos theta_o: D and G1 belong together."""
    h, d_omega = slope_space_grid(ax, ay)
    wo = _direction(theta_o, 30.0)
    oh = np.maximum(h @ wo, 0.0)
    projected = np.sum(ggx_d(h, ax, ay) * oh * d_omega) * smith_g1(wo, ax, ay)
    assert projected / wo[2] == pytest.approx(1.0, rel=RTOL_WEAK_FURNACE)


# -------------------------------------------------------------------------- Fresnel
def test_fresnel_normal_and_grazing(xp):
    cos = xp.asarray([1.0, 0.0, 0.5, -0.3])
    got = xp.to_numpy(fresnel_schlick(cos))
    # F0 at normal incidence, 1 at grazing, F0 + (1 - F0) / 32 = 0.07 at cos = 0.5, clamped to grazing below 0
    np.testing.assert_allclose(got, [F0, 1.0, 0.07, 1.0], rtol=RTOL_EXACT_F64)
    assert F0 == 0.04


def test_fresnel_monotone_in_angle(xp):
    cos = np.linspace(0, 1, 101)
    f = xp.to_numpy(fresnel_schlick(xp.asarray(cos)))
    assert np.all(np.diff(f) < 0)
    assert np.all((f >= F0 - 1e-15) & (f <= 1.0))


# ----------------------------------------------------------------------- full BRDF
def test_brdf_hand_value_at_mirror_normal(xp):
    # wi = wo = n: h = n, D = 1/(pi ax ay), F = F0, G = 1: f = rho_d/pi + rho_s F0 / (4 pi ax ay).
    n = xp.asarray([0.0, 0.0, 1.0])
    f = ggx_brdf(n, n, xp.asarray(0.5), xp.asarray(2.0), xp.asarray(0.1), xp.asarray(0.2))
    want = 0.5 / math.pi + 2.0 * 0.04 / (4 * math.pi * 0.02)
    assert float(xp.to_numpy(f)) == pytest.approx(want, rel=RTOL_EXACT_F64)
    assert want == pytest.approx(0.15915494309189535 + 0.3183098861837907, rel=1e-15)


def test_brdf_hand_value_symmetric_pair(xp):
    # wi, wo at 30 degrees either side of n in the t-n plane: h = n, D = 1/(pi 0.08) = 3.97887358,
    # cos(wi, h) = cos 30: F = 0.04 + 0.96 (1 - 0.8660254)^5 = 0.04004144,
    # G1 = 2 c / (c + sqrt(ax^2 s^2 + c^2)) = 1.7320508 / (0.8660254 + sqrt(0.76)) = 0.99668871 each,
    # f_s = D F G1^2 / (4 c^2) = 3.97887358 * 0.04004144 * 0.99337742 / 3 = 0.05275548 (rho_s = 1, rho_d = 0).
    s, c = 0.5, math.sqrt(3) / 2
    wi, wo = xp.asarray([s, 0.0, c]), xp.asarray([-s, 0.0, c])
    f = ggx_brdf(wi, wo, xp.asarray(0.0), xp.asarray(1.0), xp.asarray(0.2), xp.asarray(0.4))
    assert float(xp.to_numpy(f)) == pytest.approx(0.05275548, rel=1e-7)


def test_brdf_matches_reference_implementation(xp):
    rng = np.random.default_rng(5)
    n = 300
    wi, wo = _random_unit(rng, n, upper=True), _random_unit(rng, n, upper=True)
    ax, ay = _log_uniform_alpha(rng, n), _log_uniform_alpha(rng, n)
    rd, rs = rng.uniform(0, 1, n), rng.uniform(0, 10, n)
    got = xp.to_numpy(ggx_brdf(*(xp.asarray(a) for a in (wi, wo, rd, rs, ax, ay))))
    want = [ref_brdf(wi[i], wo[i], rd[i], rs[i], ax[i], ay[i]) for i in range(n)]
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_brdf_reciprocity(xp):
    rng = np.random.default_rng(6)
    n = 500
    wi, wo = _random_unit(rng, n), _random_unit(rng, n)
    args = [xp.asarray(a) for a in (rng.uniform(0, 1, n), rng.uniform(0, 10, n))]
    ax, ay = xp.asarray(_log_uniform_alpha(rng, n)), xp.asarray(_log_uniform_alpha(rng, n))
    f_io = xp.to_numpy(ggx_brdf(xp.asarray(wi), xp.asarray(wo), *args, ax, ay))
    f_oi = xp.to_numpy(ggx_brdf(xp.asarray(wo), xp.asarray(wi), *args, ax, ay))
    np.testing.assert_allclose(f_io, f_oi, rtol=RTOL_EXACT_F64, atol=0)
    # specular times cos: swapping wi and wo scales by cos_o / cos_i
    s_io = xp.to_numpy(ggx_specular_cos(xp.asarray(wi), xp.asarray(wo), ax, ay))
    s_oi = xp.to_numpy(ggx_specular_cos(xp.asarray(wo), xp.asarray(wi), ax, ay))
    up = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    np.testing.assert_allclose(s_io[up] * wo[up, 2], s_oi[up] * wi[up, 2], rtol=RTOL_EXACT_F64)


def test_brdf_zero_below_horizon(xp):
    rng = np.random.default_rng(7)
    n = 400
    wi, wo = _random_unit(rng, n), _random_unit(rng, n)
    wi[:100, 2] = -np.abs(wi[:100, 2])
    wo[100:200, 2] = -np.abs(wo[100:200, 2])
    wi[200:210] = [1.0, 0.0, 0.0]  # exactly grazing light
    wo[210:220] = [0.0, 1.0, 0.0]  # exactly grazing view
    below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
    a = [xp.asarray(v) for v in (wi, wo, np.full(n, 1.0), np.full(n, 10.0), np.full(n, 0.05), np.full(n, 0.3))]
    f = xp.to_numpy(ggx_brdf(*a))
    s = xp.to_numpy(ggx_specular_cos(a[0], a[1], a[4], a[5]))
    assert np.all(f[below] == 0) and np.all(s[below] == 0)
    assert np.all(f[~below] > 0)


def test_brdf_grazing_inputs_stay_finite(xp):
    def at(eps, ax, ay):
        g = math.sqrt(1 - eps * eps)
        # grazing mirror pair, grazing light with normal view, grazing retro pair, normal light with grazing view
        wi = np.array([[g, 0, eps], [0, g, eps], [g, 0, eps], [0.0, 0.0, 1.0]])
        wo = np.array([[-g, 0, eps], [0.0, 0.0, 1.0], [g, 0, eps], [0, -g, eps]])
        args = [xp.asarray(v) for v in (wi, wo)] + [xp.asarray(np.full(4, v)) for v in (1.0, 10.0, ax, ay)]
        f = xp.to_numpy(ggx_brdf(*args))
        s = xp.to_numpy(ggx_specular_cos(args[0], args[1], args[4], args[5]))
        return f, s

    for ax, ay in [(ALPHA_MIN, ALPHA_MIN), (ALPHA_MIN, ALPHA_MAX), (ALPHA_MAX, ALPHA_MAX)]:
        f, s = at(1e-9, ax, ay)
        assert np.all(np.isfinite(f)) and np.all(np.isfinite(s))
        assert np.all(f >= 1.0 / math.pi - 1e-12)  # the diffuse term is always there
        # light at grazing: f cos_i ~ D G1(wi) G1(wo) / (4 cos_o) vanishes linearly as cos_i -> 0
        # (G1 ~ 2 cos / alpha), also for the grazing mirror pair where D is at its peak.
        f3, s3 = at(1e-12, ax, ay)
        assert np.all(s3[:3] <= s[:3] * 2e-3)


def test_float32_at_smallest_alpha_stays_finite(xp):
    h = np.array([[0.0, 0.0, 1.0], [0.01, 0.0, 1.0], [0.5, 0.5, 0.1]], np.float32)
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    d = xp.to_numpy(ggx_d(xp.asarray(h, "float32"), xp.asarray(ALPHA_MIN, "float32"), xp.asarray(ALPHA_MIN, "float32")))
    assert d.dtype == np.float32
    assert np.all(np.isfinite(d)) and np.all(d >= 0)
    assert d[0] == pytest.approx(1 / (math.pi * ALPHA_MIN**2), rel=1e-6)


# ------------------------------------------------------------------ broadcast shapes
def test_broadcast_shapes(xp):
    rng = np.random.default_rng(8)
    h = _random_unit(rng, 20, upper=True).reshape(4, 5, 3)
    for ax in (0.1, np.full(5, 0.1), np.full((4, 5), 0.1), np.full((4, 1), 0.1)):
        d = xp.to_numpy(ggx_d(xp.asarray(h), xp.asarray(ax), xp.asarray(0.2)))
        assert d.shape == (4, 5)
        np.testing.assert_allclose(d, ggx_d(h, 0.1, 0.2), rtol=RTOL_EXACT_F64)
    wi = _random_unit(rng, 4, upper=True)[:, None, :]  # (4, 1, 3)
    wo = _random_unit(rng, 5, upper=True)[None, :, :]  # (1, 5, 3)
    rd, rs = rng.uniform(0, 1, 5), rng.uniform(0, 10, (4, 1))
    ax, ay = _log_uniform_alpha(rng, 5), 0.2
    f = xp.to_numpy(ggx_brdf(*(xp.asarray(a) for a in (wi, wo, rd, rs, ax, ay))))
    assert f.shape == (4, 5)
    for i in range(4):
        for j in range(5):
            assert f[i, j] == pytest.approx(ref_brdf(wi[i, 0], wo[0, j], rd[j], rs[i, 0], ax[j], ay), rel=1e-9)
    assert xp.to_numpy(smith_g1(xp.asarray(h), xp.asarray(0.1), xp.asarray(0.2))).shape == (4, 5)
    assert xp.to_numpy(half_vector(xp.asarray(wi), xp.asarray(wo))).shape == (4, 5, 3)


# -------------------------------------------------------------- white-furnace albedos
@pytest.mark.parametrize("theta_o", VIEW_THETAS_DEG)
def test_lambertian_albedo_is_one(theta_o):
    """int f cos_i d omega_i at rho_d = 1, rho_s = 0 is exactly 1 (energy conserving, not losing)."""
    wi, w = cosine_hemisphere_grid()
    wo = np.broadcast_to(_direction(theta_o, 70.0), wi.shape)
    f = ggx_brdf(wi, wo, 1.0, 0.0, 0.1, 0.2)
    assert np.sum(f * wi[..., 2] * w) == pytest.approx(1.0, abs=1e-9)


def _specular_albedo(wo, ax, ay, fresnel=True):
    """int f_s cos_i d omega_i at rho_s = 1, integrated over h: wi = reflect(wo, h), d omega_i = 4 (wo.h) d omega_h."""
    h, d_omega = slope_space_grid(ax, ay)
    oh = h @ wo
    wi = 2 * oh[..., None] * h - wo
    wo_b = np.broadcast_to(wo, wi.shape)
    if fresnel:
        integrand = ggx_specular_cos(wi, wo_b, ax, ay)
    else:  # F = 1: the microfacet model alone, D G1(wi) G1(wo) / (4 cos_o)
        integrand = ggx_d(h, ax, ay) * smith_g1(wi, ax, ay) * smith_g1(wo, ax, ay) / (4 * wo[2])
        integrand = np.where(wi[..., 2] > 0, integrand, 0.0)
    return float(np.sum(np.where(oh > 0, integrand * 4 * oh, 0.0) * d_omega))


@pytest.mark.parametrize("ax, ay", ALPHA_PAIRS)
@pytest.mark.parametrize("theta_o", VIEW_THETAS_DEG)
def test_specular_albedo_at_most_one(ax, ay, theta_o):
    wo = _direction(theta_o, 30.0)
    a_fresnel = _specular_albedo(wo, ax, ay)
    a_white = _specular_albedo(wo, ax, ay, fresnel=False)
    assert 0 < a_fresnel <= 1 + ATOL_ALBEDO
    assert a_fresnel <= a_white + ATOL_ALBEDO  # Schlick F <= 1
    assert a_white <= 1 + ATOL_ALBEDO  # G1(wi) <= 1 and the weak white furnace
    # and the full BRDF at rho_d = 1 plus rho_s = 1: Lambert gives exactly 1 on top of the specular part
    assert a_fresnel >= F0 * 0.5  # not vanishing: at least half of F0 survives masking


@pytest.mark.parametrize("theta_o", [0.0, 30.0, 60.0])
def test_smooth_surface_albedo_tends_to_fresnel(theta_o):
    """A nearly smooth surface (ax = ay = 0.006) reflects F(cos theta_o) G1(wo) G1(wi) of the light (a mirror)."""
    wo = _direction(theta_o, 30.0)
    mirror = np.array([-wo[0], -wo[1], wo[2]])
    want = float(fresnel_schlick(wo[2]) * smith_g1(wo, ALPHA_MIN, ALPHA_MIN) * smith_g1(mirror, ALPHA_MIN, ALPHA_MIN))
    assert _specular_albedo(wo, ALPHA_MIN, ALPHA_MIN) == pytest.approx(want, rel=RTOL_SMOOTH_MIRROR)
