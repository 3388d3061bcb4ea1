"""OpenCV pinhole camera with Brown-Conrady distortion (svbrdf_tool.device.camera, docs/design.md section 2)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from svbrdf_tool.device import Camera, load_device, look_at_camera

ATOL_ROUND_TRIP_PX = 1e-6  # fixed-point undistortion converges below this for few-percent lenses
# a lens with ~3 % radial distortion in the corners plus tangential terms, and skew in K
DISTORTION = np.array([-0.25, 0.08, 0.0015, -0.001, -0.01])


@pytest.fixture(scope="module")
def cam():
    return load_device("builtin:lightstage-12288").camera


@pytest.fixture(scope="module")
def distorted(cam):
    K = cam.K.copy()
    K[0, 1] = 0.8  # skew, exercised by both directions
    K[1, 1] *= 1.01  # non-square pixels
    return dataclasses.replace(cam, K=K, dist=DISTORTION)


def _pixel_grid(camera, n=17):
    u = np.linspace(0, camera.width - 1, n)
    v = np.linspace(0, camera.height - 1, n)
    return np.stack(np.meshgrid(u, v), -1).reshape(-1, 2)


def _hit_plane(camera, rays):
    c = camera.centre_mm
    s = -c[2] / rays[..., 2]
    return c + s[..., None] * rays


def test_project_is_k_times_normalised_coordinates(cam):
    rng = np.random.default_rng(30)
    p = np.concatenate([rng.uniform(-100, 100, (50, 2)), rng.uniform(-5, 5, (50, 1))], 1)
    pix, depth = cam.project(p)
    xc = p @ cam.R.T + cam.t
    np.testing.assert_allclose(depth, xc[:, 2], rtol=1e-12)
    hom = (xc / xc[:, 2:]) @ cam.K.T
    np.testing.assert_allclose(pix, hom[:, :2], rtol=1e-12, atol=1e-9)


def test_distortion_hand_value(distorted):
    # One point by hand: x, y = normalised coordinates; r^2 = x^2 + y^2;
    # xd = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2), yd likewise with p1 and p2 swapped;
    # u = fx xd + s yd + cx, v = fy yd + cy.
    k1, k2, p1, p2, k3 = DISTORTION
    x, y = 0.12, -0.07
    point_cam = np.array([x * 500.0, y * 500.0, 500.0])
    point_world = distorted.R.T @ (point_cam - distorted.t)
    r2 = x * x + y * y  # 0.0193
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = distorted.K
    want = [K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]]
    (u, v), depth = distorted.project(point_world)
    assert depth == pytest.approx(500.0)
    assert [u, v] == [pytest.approx(want[0], abs=1e-9), pytest.approx(want[1], abs=1e-9)]
    assert radial == pytest.approx(0.99520473, abs=1e-8)  # 1 - 0.25 * 0.0193 + 0.08 * 0.0193^2 - 0.01 * 0.0193^3


@pytest.mark.parametrize("which", ["ideal", "distorted"])
def test_unproject_project_round_trip(which, cam, distorted):
    camera = cam if which == "ideal" else distorted
    pix = _pixel_grid(camera)
    rays = camera.unproject_rays(pix)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    on_plane = _hit_plane(camera, rays)
    back, depth = camera.project(on_plane)
    assert np.all(depth > 0)
    np.testing.assert_allclose(back, pix, atol=ATOL_ROUND_TRIP_PX, rtol=0)


@pytest.mark.parametrize("which", ["ideal", "distorted"])
def test_project_unproject_round_trip(which, cam, distorted):
    camera = cam if which == "ideal" else distorted
    pts = load_device("builtin:lightstage-12288").texel_positions_mm(16)
    pix, _ = camera.project(pts)
    rays = camera.unproject_rays(pix)
    np.testing.assert_allclose(_hit_plane(camera, rays), pts, atol=1e-4)  # mm; ~1e-6 px at ~0.08 mm/px


def test_agrees_with_opencv(cam):
    """OpenCV itself is the reference of the camera of docs/design.md §2 (its projectPoints has no skew term)."""
    cv2 = pytest.importorskip("cv2")
    K = cam.K.copy()
    K[1, 1] *= 1.01
    camera = dataclasses.replace(cam, K=K, dist=DISTORTION)
    pts = load_device("builtin:lightstage-12288").texel_positions_mm(9)
    pts[:, 2] = np.linspace(-20, 20, len(pts))
    rvec, _ = cv2.Rodrigues(camera.R)
    want, _ = cv2.projectPoints(pts, rvec, camera.t, camera.K, camera.dist)
    got, _ = camera.project(pts)
    np.testing.assert_allclose(got, want.reshape(-1, 2), atol=1e-7)
    # and the inverse: OpenCV's undistortPoints gives the normalised ray directions in the camera frame
    pix = _pixel_grid(camera, 9)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    # OpenCV 4 has the iteration criteria in undistortPointsIter; OpenCV 5 folded them into undistortPoints
    undistort = getattr(cv2, "undistortPointsIter", None) or cv2.undistortPoints
    norm = undistort(pix.reshape(-1, 1, 2), camera.K, camera.dist, R=np.eye(3), P=np.eye(3), criteria=criteria)
    norm = norm.reshape(-1, 2)
    d_cam = np.concatenate([norm, np.ones((len(norm), 1))], 1) @ camera.R
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    np.testing.assert_allclose(camera.unproject_rays(pix), d_cam, atol=1e-9)


def test_distortion_moves_corners_inwards_for_barrel(cam):
    barrel = dataclasses.replace(cam, dist=np.array([-0.25, 0.0, 0.0, 0.0, 0.0]))
    corner = np.array([[-100.0, -100.0, 0.0]])
    ideal, _ = cam.project(corner)
    bent, _ = barrel.project(corner)
    c = cam.K[:2, 2]
    assert np.linalg.norm(bent - c) < np.linalg.norm(ideal - c)
    # the principal point itself does not move
    (u, v), _ = barrel.project(cam.centre_mm + 50 * cam.R[2])
    assert (u, v) == (pytest.approx(c[0], abs=1e-9), pytest.approx(c[1], abs=1e-9))


def test_optical_axis_ray(cam, distorted):
    for camera in (cam, distorted):
        ray = camera.unproject_rays(camera.K[:2, 2])
        np.testing.assert_allclose(ray, camera.R[2], atol=1e-12)


def test_points_behind_the_camera_have_negative_depth(cam):
    behind = cam.centre_mm - 100 * cam.R[2]
    _, depth = cam.project(behind)
    assert depth < 0


def test_broadcast_shapes(cam):
    p = np.zeros((4, 5, 3))
    pix, depth = cam.project(p)
    assert pix.shape == (4, 5, 2) and depth.shape == (4, 5)
    assert cam.unproject_rays(np.zeros((2, 3, 2))).shape == (2, 3, 3)


def test_look_at_camera_conventions():
    c = look_at_camera((100.0, 0.0, 300.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 640, 480, 800.0)
    assert isinstance(c, Camera)
    np.testing.assert_allclose(c.centre_mm, [100.0, 0.0, 300.0], atol=1e-12)
    np.testing.assert_allclose(c.K, [[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
    (u, v), _ = c.project(np.zeros(3))
    assert (u, v) == (pytest.approx(319.5), pytest.approx(239.5))
    (u, v), _ = c.project(np.array([0.0, 10.0, 0.0]))
    assert v < 239.5  # world up is image up
    assert c.to_json()["K"][0][2] == 319.5 and len(c.to_json()["distortion"]) == 5
    assert math.isclose(np.linalg.det(c.R), 1.0)
