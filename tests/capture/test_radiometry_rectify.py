"""Radiometry (camera values -> device units) and rectification onto the texel grid."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from svbrdf_tool.capture import from_device_units, texel_sampler, to_device_units
from svbrdf_tool.device import Camera, load_device

# float32 storage of values ~1e2
RTOL_F32 = 1e-5


def calibrated_mini(dist=None):
    """lightstage-mini with a scale, a colour matrix, a flat field and optionally lens distortion."""
    d = load_device("builtin:lightstage-mini")
    h, w = d.camera.height, d.camera.width
    v, u = np.mgrid[0:h, 0:w]
    flat = np.stack([0.8 + 0.4 * u / w, 0.9 + 0.2 * v / h, np.ones((h, w))], -1).astype(np.float32)
    cm = np.array([[1.1, 0.05, 0.0], [0.02, 0.95, 0.03], [0.0, 0.1, 1.2]])
    cam = d.camera if dist is None else dataclasses.replace(d.camera, dist=np.asarray(dist, float))
    return dataclasses.replace(d, radiometric_scale=2.5, color_matrix=cm, flat_field=flat, camera=cam)


def test_device_units_formula():
    d = calibrated_mini()
    rng = np.random.default_rng(0)
    x = rng.uniform(1, 100, (d.camera.height, d.camera.width, 3)).astype(np.float32)
    got = to_device_units(x, d)
    want = 2.5 * np.einsum("ij,hwj->hwi", d.color_matrix, x / d.flat_field)
    np.testing.assert_allclose(got, want, rtol=RTOL_F32)
    assert got.dtype == np.float32


def test_device_units_inverse():
    d = calibrated_mini()
    rng = np.random.default_rng(1)
    y = rng.uniform(0, 10, (d.camera.height, d.camera.width, 3))
    np.testing.assert_allclose(to_device_units(from_device_units(y, d), d), y, rtol=1e-4, atol=1e-6)


def test_identity_calibration_is_identity():
    d = load_device("builtin:lightstage-mini")
    x = np.random.default_rng(2).uniform(0, 5, (256, 256, 3)).astype(np.float32)
    np.testing.assert_array_equal(to_device_units(x, d), x)


def test_sampler_is_exact_on_affine_images():
    """Bilinear interpolation reproduces an image affine in (u, v) exactly at the projected centres."""
    d = load_device("builtin:lightstage-mini")
    s = texel_sampler(d, 48)
    h, w = s.image_shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.stack([u, v, 3 * u - 2 * v + 7], -1).astype(np.float32)
    got = s.sample(img)
    pix = s.pixels[s.seen]
    np.testing.assert_allclose(got[:, 0], pix[:, 0], atol=1e-3)
    np.testing.assert_allclose(got[:, 1], pix[:, 1], atol=1e-3)
    np.testing.assert_allclose(got[:, 2], 3 * pix[:, 0] - 2 * pix[:, 1] + 7, atol=5e-3)
    np.testing.assert_allclose(s.weights.sum(1), 1.0, rtol=1e-6)


def test_texel_order_and_positions():
    """Row 0 at +y, column 0 at -x (docs/design.md section 2), and the projection follows the camera."""
    d = load_device("builtin:lightstage-mini")
    R = 8
    s = texel_sampler(d, R)
    pos = s.positions_mm.reshape(R, R, 3)
    assert pos[0, 0, 0] == pytest.approx(-100 + 12.5) and pos[0, 0, 1] == pytest.approx(100 - 12.5)
    assert pos[0, 1, 0] > pos[0, 0, 0] and pos[1, 0, 1] < pos[0, 0, 1]
    pix = s.pixels.reshape(R, R, 2)
    # the camera looks from -y with image up towards +y: +x is to the right, +y (row 0) is up in the image
    assert pix[0, 1, 0] > pix[0, 0, 0] and pix[0, 0, 1] < pix[1, 0, 1]


def test_mask_border_and_behind_camera():
    d = load_device("builtin:lightstage-mini")
    # a camera so zoomed that only the middle of the sample projects into the image
    K = d.camera.K.copy()
    K[0, 0] *= 3
    K[1, 1] *= 3
    zoomed = dataclasses.replace(d, camera=dataclasses.replace(d.camera, K=K))
    s = texel_sampler(zoomed, 32)
    assert 0 < s.seen.sum() < 32 * 32
    pix = s.pixels[s.seen]
    assert pix.min() >= 1 and pix[:, 0].max() <= 256 - 2 and pix[:, 1].max() <= 256 - 2
    # the same camera centre looking away from the sample: every texel is behind it (depth < 0)
    R = np.diag([1.0, -1.0, -1.0]) @ d.camera.R
    t = -R @ d.camera.centre_mm
    flipped = dataclasses.replace(d, camera=dataclasses.replace(d.camera, R=R, t=t))
    assert np.all(flipped.camera.project(flipped.texel_positions_mm(16))[1] < 0)
    assert texel_sampler(flipped, 16).seen.sum() == 0


def test_rectification_with_distortion():
    """With lens distortion, an image of the world x coordinate sampled at texel centres gives the texel x.

    The image is built by casting each pixel's ray (``unproject_rays``, the inverse distortion) onto
    z = 0; sampling it at ``project(texel)`` (the forward distortion) must return the texel's own x.
    Tolerance 0.05 mm: bilinear interpolation of a smooth but curved (distorted) map at 0.8 mm/px.
    """
    d = calibrated_mini(dist=[-1.5, 4.0, 0.004, -0.003, 0.0])
    cam: Camera = d.camera
    h, w = cam.height, cam.width
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = cam.unproject_rays(np.stack([u, v], -1))
    c = cam.centre_mm
    t = -c[2] / rays[..., 2]
    hit = c + t[..., None] * rays
    img = np.stack([hit[..., 0], hit[..., 1], np.zeros((h, w))], -1).astype(np.float32)
    s = texel_sampler(d, 40)
    got = s.sample(img)
    want = s.positions_mm[s.seen]
    assert np.abs(got[:, 0] - want[:, 0]).max() < 0.05
    assert np.abs(got[:, 1] - want[:, 1]).max() < 0.05
    undistorted = texel_sampler(dataclasses.replace(d, camera=dataclasses.replace(cam, dist=np.zeros(5))), 40)
    assert np.abs(undistorted.pixels - s.pixels).max() > 2  # the distortion matters here: pixels moved


def test_touches_and_footprint():
    d = load_device("builtin:lightstage-mini")
    s = texel_sampler(d, 16)
    flags = np.zeros(s.image_shape, bool)
    assert not s.touches(flags).any()
    u, v = s.pixels[s.seen][5]
    flags[int(np.floor(v)), int(np.floor(u))] = True
    hit = s.touches(flags)
    assert hit[5] and hit.sum() >= 1
    fp = s.footprint()
    assert fp.sum() <= 4 * s.n_seen and fp[int(np.floor(v)), int(np.floor(u))]
