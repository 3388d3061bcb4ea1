"""The camera-view renderer: hand values, linearity, per-channel intensity, geometry, lookups, chunking."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from svbrdf_tool.physics import Rig, full_lumitexel, measurements
from svbrdf_tool.simulate import camera_hits, render_camera, render_texel_measurements, scaled_device
from svbrdf_tool.simulate.render import MapSampler, pattern_weights, shade, shade_points, texel_points, unit_rig

from .conftest import CAMERA_SCALE, uniform_svbrdf

RTOL_F32 = 2e-5  # float32 evaluation of the same formula (a few roundings)
RTOL_SUM = 1e-5  # float32 sums over 768 LEDs


def lambert_hand(device, led, points_mm, rho, intensity=None):
    """m = I rho/pi (n.wi)+ (n_l.-wi)+ / r^2 (r in m) for n = +z: plain numpy, independent of the physics module."""
    xl = device.led_positions_mm[led]
    nl = device.led_normals[led]
    d = xl[None, :] - points_mm
    r = np.linalg.norm(d, axis=1)
    wi = d / r[:, None]
    cos_i = np.maximum(wi[:, 2], 0)
    cos_l = np.maximum(-(wi @ nl), 0)
    I = device.led_intensity[led] if intensity is None else intensity
    return np.asarray(rho)[None, :] * I[None, :] / np.pi * (cos_i * cos_l / (r / 1000.0) ** 2)[:, None]


def one_hot(device, led):
    p = np.zeros((1, device.n_leds), np.float32)
    p[0, led] = 1.0
    return p


def test_flat_lambertian_texels_match_hand_value(mini):
    sv = uniform_svbrdf(res=8, rho_d=(0.2, 0.5, 0.8))
    led = 5  # a top-panel LED off-centre
    got = render_texel_measurements(sv, mini, one_hot(mini, led))[:, 0, :]
    want = lambert_hand(mini, led, mini.texel_positions_mm(8), (0.2, 0.5, 0.8))
    np.testing.assert_allclose(got, want, rtol=RTOL_F32)
    # and one number by hand: texel (0, 0) at (-87.5, 87.5, 0) mm, LED 5 at (-100, 300, 400) mm
    x = np.array([-87.5, 87.5, 0.0])
    assert np.allclose(mini.led_positions_mm[led], [-100, 300, 400])
    d = np.array([-12.5, 212.5, 400.0])
    r = np.sqrt(d @ d)
    hand = 0.5 / np.pi * (400 / r) * (400 / r) / (r / 1000) ** 2
    np.testing.assert_allclose(got[0, 1], hand, rtol=RTOL_F32)
    assert np.allclose(texel_points(sv, mini).positions_mm[0], x)


def test_flat_lambertian_camera_pixels_match_hand_value(mini):
    dev = scaled_device(mini, CAMERA_SCALE)
    sv = uniform_svbrdf(res=8, rho_d=(0.3, 0.3, 0.3))
    led = 700
    view = render_camera(sv, dev, one_hot(dev, led))
    cam = dev.camera
    # hit points by hand: inverse K (no distortion), ray from the camera centre to z = 0
    v, u = np.nonzero(view.mask)
    pix = np.stack([u, v, np.ones_like(u)], -1).astype(float)
    d = (np.linalg.inv(cam.K) @ pix.T).T @ cam.R
    c = cam.centre_mm
    p = c + (-c[2] / d[:, 2])[:, None] * d
    want = lambert_hand(dev, led, p, (0.3, 0.3, 0.3))
    np.testing.assert_allclose(view.images[0][v, u], want, rtol=1e-4)  # float32 hit points (mm) in the physics
    assert np.all(np.abs(p[:, :2]) <= 100 + 1e-6)
    assert not view.images[0][~view.mask].any()  # pixels off the sample are black


def test_doubling_albedo_doubles_measurements(mini):
    P = np.random.default_rng(0).integers(0, 256, (3, mini.n_leds)) / 255.0
    a = uniform_svbrdf(res=6, rho_d=(0.2, 0.3, 0.4), rho_s=(0.5, 1.0, 2.0), ax=0.1, ay=0.3)
    b = uniform_svbrdf(res=6, rho_d=(0.4, 0.6, 0.8), rho_s=(1.0, 2.0, 4.0), ax=0.1, ay=0.3)
    ma, mb = render_texel_measurements(a, mini, P), render_texel_measurements(b, mini, P)
    np.testing.assert_allclose(mb, 2 * ma, rtol=RTOL_F32)
    # linear in the pattern too: B(P1 + P2) = B(P1) + B(P2)
    both = render_texel_measurements(a, mini, (P[0] + P[1])[None] / 2)
    np.testing.assert_allclose(2 * both[:, 0], ma[:, 0] + ma[:, 1], rtol=RTOL_SUM)
    assert ma.min() >= 0 and ma.max() > 0


def test_gray_view_matches_the_shared_physics(mini):
    """Channel mean of the RGB render == physics.measurements(full_lumitexel) for gray albedos."""
    rng = np.random.default_rng(1)
    R = 8
    n = rng.normal(0, 0.2, (R, R, 3)) + [0, 0, 1]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    sv = uniform_svbrdf(res=R, rho_d=(0.4,) * 3, rho_s=(1.5,) * 3, ax=0.05, ay=0.3)
    sv.normal = n.astype(np.float32)
    t = np.cross(n, [0, 1, 0]) * -1
    sv.tangent = (t / np.linalg.norm(t, axis=-1, keepdims=True)).astype(np.float32)
    P = (rng.integers(0, 256, (4, mini.n_leds)) / 255).astype(np.float32)
    got = render_texel_measurements(sv, mini, P).mean(-1)
    rig = Rig.from_device(mini)
    pts = texel_points(sv, mini)
    lum = full_lumitexel(rig, pts.positions_mm, pts.normal, pts.tangent, pts.ax, pts.ay,
                         np.full(R * R, 0.4, np.float32), np.full(R * R, 1.5, np.float32))
    np.testing.assert_allclose(got, measurements(lum, P), rtol=1e-4)


def test_led_intensity_applies_per_channel(mini):
    I = np.ones((mini.n_leds, 3))
    I[:, 0], I[:, 2] = 2.0, 0.5
    dev = replace(mini, led_intensity=I)
    sv = uniform_svbrdf(res=4, rho_d=(0.5, 0.5, 0.5))
    got = render_texel_measurements(sv, dev, one_hot(dev, 3))[:, 0]
    want = lambert_hand(mini, 3, mini.texel_positions_mm(4), (0.5, 0.5, 0.5), intensity=np.array([2.0, 1.0, 0.5]))
    np.testing.assert_allclose(got, want, rtol=RTOL_F32)


def test_hits_project_back_to_their_pixels_with_distortion(mini):
    dev = scaled_device(mini, CAMERA_SCALE)
    cam = replace(dev.camera, dist=np.array([-0.08, 0.02, 0.001, -0.001, 0.0]))
    dev = replace(dev, camera=cam)
    hits = camera_hits(dev)
    uv, depth = cam.project(hits.points_mm)
    pix = np.stack([hits.pixel_index % cam.width, hits.pixel_index // cam.width], -1)
    assert np.all(depth > 0)
    assert np.abs(uv - pix).max() < 1e-4  # the distortion inversion converges to << 1 px
    assert 0.3 < hits.mask.mean() < 0.9


def test_bilinear_lookup_at_and_between_texel_centres(mini):
    R = 4
    sv = uniform_svbrdf(res=R)
    sv.diffuse_albedo = np.arange(R * R * 3, dtype=np.float32).reshape(R, R, 3) / 100
    sv.tangent[0, 1] = (-1, 0, 0)  # same lobe as +x: must not cancel its neighbour
    sampler = MapSampler(sv, mini.sample_size_mm)
    centres = mini.texel_positions_mm(R)
    pts, valid = sampler(centres)
    assert valid.all()
    np.testing.assert_allclose(pts.rho_d, sv.diffuse_albedo.reshape(-1, 3), atol=1e-7)
    mid = (centres[0] + centres[1]) / 2  # halfway between texels (0, 0) and (0, 1)
    p, _ = sampler(mid[None])
    np.testing.assert_allclose(p.rho_d[0], (sv.diffuse_albedo[0, 0] + sv.diffuse_albedo[0, 1]) / 2, atol=1e-6)
    assert abs(np.linalg.norm(p.tangent[0]) - 1) < 1e-6
    sv.mask[0, 1] = False  # a masked neighbour contributes nothing; a point on it is invalid
    p, valid = MapSampler(sv, mini.sample_size_mm)(np.stack([centres[0] + [10, 0, 0], centres[1]]))
    np.testing.assert_allclose(p.rho_d[0], sv.diffuse_albedo[0, 0], atol=1e-6)
    assert valid.tolist() == [True, False]


@pytest.mark.slow
def test_chunking_workers_and_led_skipping_do_not_change_results(mini):
    sv = uniform_svbrdf(res=8, rho_d=(0.3, 0.2, 0.1), rho_s=(1, 1, 1), ax=0.08, ay=0.25)
    pts = texel_points(sv, mini)
    P = (np.random.default_rng(2).integers(0, 256, (2, mini.n_leds)) / 255).astype(np.float32)
    P[:, ::2] = 0  # half the LEDs off: skipped
    ref = shade(unit_rig(mini), pattern_weights(mini, P), pts)  # all LEDs, one chunk
    a = shade_points(pts, mini, P, workers=1, chunk=7)
    b = shade_points(pts, mini, P, workers=2, chunk=16)
    np.testing.assert_allclose(a, ref, rtol=RTOL_SUM, atol=1e-6)
    np.testing.assert_allclose(a, b, rtol=1e-6)  # BLAS kernels differ with the chunk shape and thread count


def test_sample_size_mismatch_is_refused(mini):
    from svbrdf_tool.errors import MismatchError

    with pytest.raises(MismatchError):
        render_texel_measurements(uniform_svbrdf(res=4, size=(100, 100)), mini, one_hot(mini, 0))
