"""Lumitexels and measurements (svbrdf_tool.physics.lumitexel, docs/design.md section 3).

    m(l; p) = I_l Psi_l(n_l . -wi) f(wi, wo) (n.wi)+ (n_l . -wi)+ / r^2,   r in metres

Hand-computed values on the ``lightstage-12288`` preset, the group averaging, the
linearity of measurements, where the specular lobe peaks, and the frame handling.
Every test runs under numpy and torch (``xp``), in float64.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from svbrdf_tool.device import load_device
from svbrdf_tool.physics import full_lumitexel, lumitexel_basis, lumitexels, measurements

RTOL_F64 = 1e-12  # float64 evaluation of the same closed form: rounding only
PITCH_MM = 10.0  # LED pitch of lightstage-12288


@pytest.fixture(scope="module")
def big():
    return load_device("builtin:lightstage-12288")


@pytest.fixture(scope="module")
def mini():
    return load_device("builtin:lightstage-mini")


def _flat(xp, positions_mm):
    """Arrays of flat texels (n = +z, t = +x) at ``positions_mm`` (N, 3)."""
    n = len(positions_mm)
    return (
        xp.asarray(positions_mm),
        xp.asarray(np.tile([0.0, 0.0, 1.0], (n, 1))),
        xp.asarray(np.tile([1.0, 0.0, 0.0], (n, 1))),
    )


def _random_texels(rng, n, tilt=0.25):
    pos = np.concatenate([rng.uniform(-100, 100, (n, 2)), np.zeros((n, 1))], 1)
    normal = rng.normal(size=(n, 3)) * tilt + [0, 0, 1]
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    tangent = np.cross(normal, rng.normal(size=(n, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    ax = np.exp(rng.uniform(math.log(0.02), math.log(0.503), n))
    ay = np.exp(rng.uniform(math.log(0.02), math.log(0.503), n))
    return pos, normal, tangent, ax, ay


# ------------------------------------------------------------------ hand values
def test_led_indices_used_by_the_hand_values(big):
    # LED order of the preset (presets.py docstring): panel 0 = top, row-major, row 0 at +y, column 0 at -x;
    # panel 1 = wall +x, row 0 at the top.
    np.testing.assert_array_equal(big.led_positions_mm[660], [-115.0, 215.0, 400.0])  # top, row 10, column 20
    np.testing.assert_array_equal(big.led_normals[660], [0.0, 0.0, -1.0])
    np.testing.assert_array_equal(big.led_positions_mm[4096], [350.0, -315.0, 395.0])  # wall +x, row 0, column 0
    np.testing.assert_array_equal(big.led_normals[4096], [-1.0, 0.0, 0.0])


def test_lambertian_single_led_by_hand(xp, big):
    """rho_d = 1 on a flat texel of an 8 x 8 texture: I Psi (rho_d / pi) cos_i cos_led / r^2, r in m."""
    p = big.texel_positions_mm(8)[3 * 8 + 5]  # texel (i, j) = (3, 5)
    np.testing.assert_array_equal(p, [37.5, 12.5, 0.0])  # x = -100 + 5.5 * 25, y = 100 - 3.5 * 25
    # Top LED 660 at (-115, 215, 400): d = (-152.5, 202.5, 400) mm, r^2 = 224262.5 mm^2 = 0.2242625 m^2,
    # cos_i = cos_led = 400 / 473.5636 = 0.84465948; m = 0.84465948^2 / 0.2242625 / pi = 1.01264399.
    # Wall LED 4096 at (350, -315, 395), normal -x: d = (312.5, -327.5, 395), r^2 = 360937.5 mm^2,
    # cos_i = 395 / 600.7807, cos_led = 312.5 / 600.7807; m = 395 * 312.5 / 360937.5 / 0.3609375 / pi = 0.30160132.
    rig = xp.rig(big)
    pos, n, t = _flat(xp, p[None])
    a = xp.asarray([0.1])
    diffuse, specular = lumitexel_basis(rig, pos, n, t, a, a)
    diffuse = xp.to_numpy(diffuse)
    assert diffuse.shape == (1, 12288) and xp.to_numpy(specular).shape == (1, 12288)
    assert diffuse[0, 660] == pytest.approx(1.01264399, rel=1e-8)
    assert diffuse[0, 660] == pytest.approx(0.84465948**2 / 0.2242625 / math.pi, rel=1e-8)
    assert diffuse[0, 4096] == pytest.approx(0.30160132, rel=1e-7)
    # the full lumitexel at rho_d = 0.6, rho_s = 0 is 0.6 times that
    full = xp.to_numpy(full_lumitexel(rig, pos, n, t, a, a, xp.asarray([0.6]), xp.asarray([0.0])))
    assert full[0, 660] == pytest.approx(0.6 * 1.01264399, rel=1e-8)


def test_specular_single_led_by_hand(xp, big):
    """rho_s = 1, the LED placed exactly at the mirror direction of the camera: h = n."""
    # Texel at the origin, camera at (0, -450, 450): wo = (0, -1, 1)/sqrt(2). An LED at (0, 350, 350) with
    # normal -y sees wi = (0, 1, 1)/sqrt(2): h = n, D = 1/(pi ax ay), cos(wi, h) = 1/sqrt(2),
    # F = 0.04 + 0.96 (1 - 0.70710678)^5 = 0.04206927, G1 = 2c / (c + sqrt(a^2 s^2 + c^2)) with
    # c = s = 1/sqrt(2), a = 0.1: 1.41421356 / (0.70710678 + 0.71063352) = 0.99751244 (wi and wo alike).
    # m = D F G / (4 cos_o) * cos_led / r^2 = 31.8309886 * 0.04206927 * 0.99503103 / 2.82842712
    #     * 0.70710678 / 0.245 = 1.3596455  (r^2 = 2 * 350^2 mm^2 = 0.245 m^2).
    led = dataclasses.replace(
        big,
        led_positions_mm=np.array([[0.0, 350.0, 350.0]]),
        led_normals=np.array([[0.0, -1.0, 0.0]]),
        led_intensity=np.ones((1, 3)),
        led_groups=np.zeros(1, np.int64),
        led_panel_rc=np.zeros((1, 3), np.int64),
    )
    rig = xp.rig(led)
    pos, n, t = _flat(xp, np.zeros((1, 3)))
    a = xp.asarray([0.1])
    diffuse, specular = (xp.to_numpy(v) for v in lumitexel_basis(rig, pos, n, t, a, a))
    assert specular[0, 0] == pytest.approx(1.3596455, rel=1e-7)
    c = math.sqrt(0.5)
    d, f, g1 = 1 / (math.pi * 0.01), 0.04 + 0.96 * (1 - c) ** 5, 2 * c / (c + math.sqrt(0.01 * 0.5 + 0.5))
    assert specular[0, 0] == pytest.approx(d * f * g1 * g1 / (4 * c) * c / 0.245, rel=RTOL_F64)
    assert diffuse[0, 0] == pytest.approx(c * c / 0.245 / math.pi, rel=RTOL_F64)


def test_intensity_and_angular_profile_scale_each_led(xp, mini):
    rng = np.random.default_rng(10)
    pos, n, t, ax, ay = _random_texels(rng, 3)
    args = [xp.asarray(v) for v in (pos, n, t, ax, ay)]
    base_d, base_s = (xp.to_numpy(v) for v in lumitexel_basis(xp.rig(mini), *args))
    intensity = np.ones((mini.n_leds, 3))
    intensity[7] = [1.0, 2.0, 3.0]  # gray intensity is the RGB mean: 2
    intensity[100] = 0.0
    brighter = dataclasses.replace(mini, led_intensity=intensity)
    d, s = (xp.to_numpy(v) for v in lumitexel_basis(xp.rig(brighter), *args))
    scale = np.ones(mini.n_leds)
    scale[7], scale[100] = 2.0, 0.0
    np.testing.assert_allclose(d, base_d * scale, rtol=RTOL_F64)
    np.testing.assert_allclose(s, base_s * scale, rtol=RTOL_F64)
    # Psi(cos) tabulated: linear 0.5 at cos = 0 to 1 at cos = 1 multiplies by 0.5 (1 + cos_led)
    profiled = dataclasses.replace(mini, angular_cos=np.array([0.0, 1.0]), angular_value=np.array([0.5, 1.0]))
    d, s = (xp.to_numpy(v) for v in lumitexel_basis(xp.rig(profiled), *args))
    wi = mini.led_positions_mm[None] - pos[:, None]
    wi /= np.linalg.norm(wi, axis=-1, keepdims=True)
    cos_led = np.maximum(-np.sum(wi * mini.led_normals[None], -1), 0)
    np.testing.assert_allclose(d, base_d * 0.5 * (1 + cos_led), rtol=1e-10)
    np.testing.assert_allclose(s, base_s * 0.5 * (1 + cos_led), rtol=1e-10)


def test_texel_facing_away_from_camera_is_dark(xp, mini):
    # camera at (0, -450, 450): a normal tilted towards +y by more than 45 degrees no longer sees it
    normal = np.array([[0.0, 1.0, 0.5]]) / math.sqrt(1.25)
    tangent = np.array([[1.0, 0.0, 0.0]])
    a = xp.asarray([0.2])
    pos = xp.asarray(np.zeros((1, 3)))
    diffuse, specular = lumitexel_basis(xp.rig(mini), pos, xp.asarray(normal), xp.asarray(tangent), a, a)
    assert np.all(xp.to_numpy(diffuse) == 0) and np.all(xp.to_numpy(specular) == 0)


def test_leds_below_the_tangent_plane_contribute_nothing(xp, mini):
    rng = np.random.default_rng(11)
    pos, n, t, ax, ay = _random_texels(rng, 4, tilt=0.6)
    d, s = (xp.to_numpy(v) for v in lumitexel_basis(xp.rig(mini), *(xp.asarray(v) for v in (pos, n, t, ax, ay))))
    wi = mini.led_positions_mm[None] - pos[:, None]
    below = np.sum(wi * n[:, None], -1) <= 0
    assert below.any() and (~below).any()
    assert np.all(d[below] == 0) and np.all(s[below] == 0)
    assert np.all(d[~below] > 0)


# ------------------------------------------------------------- groups and patterns
def test_diffuse_groups_are_means_over_each_group(xp, big):
    rng = np.random.default_rng(12)
    pos, n, t, ax, ay = _random_texels(rng, 5)
    rho_d, rho_s = rng.uniform(0, 1, 5), rng.uniform(0, 10, 5)
    args = [xp.asarray(v) for v in (pos, n, t, ax, ay)]
    rig = xp.rig(big)
    groups, spec = (xp.to_numpy(v) for v in lumitexels(rig, *args, xp.asarray(rho_d), xp.asarray(rho_s)))
    diffuse, specular = (xp.to_numpy(v) for v in lumitexel_basis(rig, *args))
    assert groups.shape == (5, 192) and spec.shape == (5, 12288)
    want = np.stack([(rho_d[:, None] * diffuse)[:, big.led_groups == g].mean(axis=1) for g in range(192)], 1)
    np.testing.assert_allclose(groups, want, rtol=1e-10)
    np.testing.assert_allclose(spec, rho_s[:, None] * specular, rtol=RTOL_F64)


def test_diffuse_scales_with_rho_d_and_specular_with_rho_s(xp, mini):
    rng = np.random.default_rng(13)
    pos, n, t, ax, ay = _random_texels(rng, 4)
    args = [xp.asarray(v) for v in (pos, n, t, ax, ay)]
    rig = xp.rig(mini)

    def run(rd, rs):
        return [xp.to_numpy(v) for v in lumitexels(rig, *args, xp.asarray(rd), xp.asarray(rs))]

    g1, s1 = run(np.full(4, 0.3), np.full(4, 2.0))
    g2, s2 = run(np.full(4, 0.9), np.full(4, 0.5))
    np.testing.assert_allclose(g2, 3.0 * g1, rtol=RTOL_F64)  # diffuse: rho_d only
    np.testing.assert_allclose(s2, 0.25 * s1, rtol=RTOL_F64)  # specular: rho_s only
    g0, _ = run(np.zeros(4), np.full(4, 10.0))
    assert np.all(g0 == 0)
    # the full lumitexel is the per-LED sum of both terms
    full = xp.to_numpy(full_lumitexel(rig, *args, xp.asarray(np.full(4, 0.3)), xp.asarray(np.full(4, 2.0))))
    d, s = (xp.to_numpy(v) for v in lumitexel_basis(rig, *args))
    np.testing.assert_allclose(full, 0.3 * d + 2.0 * s, rtol=RTOL_F64)
    np.testing.assert_allclose(full @ mini.group_matrix.astype(np.float64), g1 + s1 @ mini.group_matrix, rtol=1e-10)


def test_measurements_are_linear_in_patterns(xp, mini):
    rng = np.random.default_rng(14)
    pos, n, t, ax, ay = _random_texels(rng, 6)
    lt = full_lumitexel(xp.rig(mini), *(xp.asarray(v) for v in (pos, n, t, ax, ay)),
                        xp.asarray(rng.uniform(0, 1, 6)), xp.asarray(rng.uniform(0, 10, 6)))
    p1 = np.round(rng.uniform(0, 1, (3, mini.n_leds)) * 255) / 255
    p2 = np.round(rng.uniform(0, 1, (3, mini.n_leds)) * 255) / 255
    b1, b2 = (xp.to_numpy(measurements(lt, xp.asarray(p))) for p in (p1, p2))
    b12 = xp.to_numpy(measurements(lt, xp.asarray(0.25 * p1 + 0.5 * p2)))
    assert b1.shape == (6, 3)
    np.testing.assert_allclose(b12, 0.25 * b1 + 0.5 * b2, rtol=1e-12)
    lt_np = xp.to_numpy(lt)
    explicit = np.array([[sum(p1[k, l] * lt_np[i, l] for l in range(mini.n_leds)) for k in range(3)] for i in range(6)])
    np.testing.assert_allclose(b1, explicit, rtol=1e-10)
    # a one-hot pattern reads out one LED
    one_hot = np.zeros((1, mini.n_leds))
    one_hot[0, 123] = 1.0
    np.testing.assert_allclose(xp.to_numpy(measurements(lt, xp.asarray(one_hot)))[:, 0], lt_np[:, 123], rtol=RTOL_F64)


# ---------------------------------------------------------------- lobe and frame
@pytest.mark.parametrize("texel_mm", [(0.0, 0.0), (30.0, -20.0), (-60.0, 50.0), (90.0, 90.0)])
def test_specular_peak_at_mirror_direction_of_camera(xp, big, texel_mm):
    """Smooth flat texel: the brightest LED sits where the camera's mirror ray meets the box (within a pitch)."""
    p = np.array([[texel_mm[0], texel_mm[1], 0.0]])
    pos, n, t = _flat(xp, p)
    a = xp.asarray([0.006])
    _, specular = lumitexel_basis(xp.rig(big), pos, n, t, a, a)
    k = int(np.argmax(xp.to_numpy(specular)[0]))
    wo = big.camera.centre_mm - p[0]
    wo /= np.linalg.norm(wo)
    mirror = np.array([-wo[0], -wo[1], wo[2]])
    s = min([(400.0 - p[0, 2]) / mirror[2]] + [(np.sign(mirror[i]) * 350.0 - p[0, i]) / mirror[i]
                                               for i in (0, 1) if mirror[i] != 0])
    hit = p[0] + s * mirror
    assert np.linalg.norm(big.led_positions_mm[k] - hit) < PITCH_MM
    wi = big.led_positions_mm[k] - p[0]
    assert math.degrees(math.acos(wi @ mirror / np.linalg.norm(wi))) < 1.0


def test_swapping_tangent_and_binormal_swaps_alphas(xp, mini):
    rng = np.random.default_rng(15)
    pos, n, t, ax, ay = _random_texels(rng, 4)
    b = np.cross(n, t)
    rig = xp.rig(mini)
    _, s1 = lumitexel_basis(rig, *(xp.asarray(v) for v in (pos, n, t, ax, ay)))
    _, s2 = lumitexel_basis(rig, *(xp.asarray(v) for v in (pos, n, b, ay, ax)))
    _, s3 = lumitexel_basis(rig, *(xp.asarray(v) for v in (pos, n, -t, ax, ay)))  # GGX is even in t
    np.testing.assert_allclose(xp.to_numpy(s2), xp.to_numpy(s1), rtol=1e-10)
    np.testing.assert_allclose(xp.to_numpy(s3), xp.to_numpy(s1), rtol=1e-10)


def test_tangent_is_reorthogonalised_and_normal_renormalised(xp, mini):
    rng = np.random.default_rng(16)
    pos, n, t, ax, ay = _random_texels(rng, 4)
    rig = xp.rig(mini)
    ref = [xp.to_numpy(v) for v in lumitexel_basis(rig, *(xp.asarray(v) for v in (pos, n, t, ax, ay)))]
    skew = 3.0 * t + 0.7 * n  # same tangent plane direction, not unit, not orthogonal
    got = [xp.to_numpy(v) for v in lumitexel_basis(rig, *(xp.asarray(v) for v in (pos, 2.5 * n, skew, ax, ay)))]
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, b, rtol=1e-10)
