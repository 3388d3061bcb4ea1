"""RGB albedos with the geometry fixed: the 2x2 bounded least squares and the per-channel solve."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from svbrdf_tool.fitting.albedo import box_lsq_2, rgb_albedo
from svbrdf_tool.fitting.synthetic import render_rgb
from svbrdf_tool.physics.sampling import random_materials

ATOL_QP = 1e-9  # exact active-set enumeration against scipy's bounded least squares (float64)
RTOL_RGB = 1e-4  # float32 basis on 12,288 LEDs against the float64 renders


@pytest.mark.parametrize("upper", [(np.inf, np.inf), (1.0, 10.0)])
def test_box_lsq_2_matches_scipy(upper):
    rng = np.random.default_rng(0)
    n = 300
    A = rng.normal(size=(n, 8, 2))
    A[:20, :, 1] = 2.0 * A[:20, :, 0]  # rank-deficient problems
    A[20:30, :, 1] = 0.0  # a column of zeros
    b = rng.normal(size=(n, 8)) * 3
    H = np.einsum("nki,nkj->nij", A, A)
    g = np.einsum("nki,nk->ni", A, b)
    x = box_lsq_2(H, g, np.zeros(2), np.array(upper))
    lo, hi = np.zeros(2), np.array(upper)
    assert np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12)
    for i in range(n):
        ref = lsq_linear(A[i], b[i], bounds=(lo, hi), method="bvls", tol=1e-14).x
        cost = lambda v: np.sum((A[i] @ v - b[i]) ** 2)
        assert cost(x[i]) <= cost(ref) + ATOL_QP * max(1.0, cost(ref))


@pytest.mark.slow
def test_rgb_albedo_recovery_is_exact_without_noise(rig32, rig64):
    p = random_materials(48, seed=41)
    rng = np.random.default_rng(2)
    rd, rs = rng.uniform(0, 1, (48, 3)), rng.uniform(0, 10, (48, 3))
    P = rng.integers(0, 256, (16, rig64.n_leds)) / 255.0
    meas = render_rgb(rig64, p, rd, rs, P)
    got_d, got_s, resid = rgb_albedo(rig32, p["pos"], p["normal"], p["tangent"], p["ax"], p["ay"], meas, P)
    assert resid.max() < 1e-5
    # each albedo where its term carries at least 1 % of the channel's measurements
    a, b = render_rgb(rig64, p, np.ones((48, 3)), np.zeros((48, 3)), P), render_rgb(rig64, p, np.zeros((48, 3)), np.ones((48, 3)), P)
    share_d = (a * rd[:, None]).sum(1) / meas.sum(1)
    share_s = (b * rs[:, None]).sum(1) / meas.sum(1)
    assert np.all(np.abs(got_d - rd)[share_d > 0.01] <= RTOL_RGB / 0.01 * rd[share_d > 0.01] + 1e-6)
    np.testing.assert_allclose(got_s[share_s > 0.01], rs[share_s > 0.01], rtol=RTOL_RGB / 0.01)
    np.testing.assert_allclose(got_d[share_d > 0.5], rd[share_d > 0.5], rtol=RTOL_RGB)
    np.testing.assert_allclose(got_s[share_s > 0.5], rs[share_s > 0.5], rtol=RTOL_RGB)


def test_rgb_albedo_respects_bounds_and_led_colours(rig32, rig64):
    p = random_materials(8, seed=42)
    rng = np.random.default_rng(3)
    P = rng.integers(0, 256, (12, rig64.n_leds)) / 255.0
    rd = np.tile([0.9, 0.5, 0.1], (8, 1))
    rs = np.tile([2.0, 3.0, 4.0], (8, 1))
    # coloured LEDs: channel c of every LED at colour[c] x the gray intensity
    colour = np.array([1.2, 1.0, 0.8])
    meas = render_rgb(rig64, p, rd * colour, rs * colour, P)
    led_rgb = np.tile(colour, (rig64.n_leds, 1))
    d, s, _ = rgb_albedo(rig32, p["pos"], p["normal"], p["tangent"], p["ax"], p["ay"], meas, P, led_intensity_rgb=led_rgb)
    np.testing.assert_allclose(d, rd, rtol=1e-3, atol=1e-4)
    # negative measurements clip at zero; huge ones at the upper bounds
    d0, s0, _ = rgb_albedo(rig32, p["pos"], p["normal"], p["tangent"], p["ax"], p["ay"], -meas, P)
    assert np.all(d0 == 0) and np.all(s0 == 0)
    d1, s1, _ = rgb_albedo(rig32, p["pos"], p["normal"], p["tangent"], p["ax"], p["ay"], 1e3 * meas, P, upper=(1.0, 10.0))
    assert np.all(d1 <= 1.0) and np.all(s1 <= 10.0)
