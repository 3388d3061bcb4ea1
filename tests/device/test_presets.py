"""Built-in devices against docs/design.md section 4, value by value.

``lightstage-12288``: a 70 x 70 x 40 cm box; top panel at z = 400 mm of 64 x 64 LEDs at
x, y in {-315, -305, ..., 315} mm, normals (0, 0, -1); four wall panels at x = +-350 mm
and y = +-350 mm of 64 columns at {-315, ..., 315} mm by 32 rows at z in {85, ..., 395}
mm, normals into the box; intensity 1, Psi = 1; 192 groups of 8 x 8 neighbouring LEDs
of one panel; camera centre (0, -450, 450) mm looking at the origin, image up towards
+y, 1024 x 1024, no distortion, the 200 x 200 mm sample filling the width with ~5 %
margin; radiometry scale 1.  ``lightstage-mini``: the same layout, coarser.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from svbrdf_tool.device import DEVICE_PRESETS, load_device

ALONG_MM = np.arange(-315.0, 316.0, 10.0)  # {-315, -305, ..., 315}: 64 values
SIDE_Z_MM = np.arange(85.0, 396.0, 10.0)  # {85, 95, ..., 395}: 32 values
WALLS = {1: (0, +350.0), 2: (0, -350.0), 3: (1, +350.0), 4: (1, -350.0)}  # panel: (axis, coordinate)
FILL_TOLERANCE = 0.01  # widest projected sample edge spans 95 % +- 1 % of the image width


@pytest.fixture(scope="module")
def big():
    return load_device("builtin:lightstage-12288")


@pytest.fixture(scope="module", params=sorted(DEVICE_PRESETS))
def preset(request):
    return load_device(request.param)


# ------------------------------------------------------------------ lightstage-12288
def test_counts_per_panel(big):
    assert big.n_leds == 12288 and big.led_positions_mm.shape == (12288, 3)
    panels, counts = np.unique(big.led_panel_rc[:, 0], return_counts=True)
    assert panels.tolist() == [0, 1, 2, 3, 4]
    assert counts.tolist() == [64 * 64, 64 * 32, 64 * 32, 64 * 32, 64 * 32]


def test_top_panel_coordinates(big):
    top = big.led_panel_rc[:, 0] == 0
    p = big.led_positions_mm[top]
    assert np.all(p[:, 2] == 400.0)
    np.testing.assert_array_equal(np.unique(p[:, 0]), ALONG_MM)
    np.testing.assert_array_equal(np.unique(p[:, 1]), ALONG_MM)
    assert len({(x, y) for x, y in p[:, :2]}) == 4096  # the full 64 x 64 lattice, each site once
    np.testing.assert_array_equal(big.led_normals[top], np.tile([0.0, 0.0, -1.0], (4096, 1)))


@pytest.mark.parametrize("panel", sorted(WALLS))
def test_wall_panel_coordinates(big, panel):
    axis, coord = WALLS[panel]
    sel = big.led_panel_rc[:, 0] == panel
    p = big.led_positions_mm[sel]
    assert np.all(p[:, axis] == coord)
    np.testing.assert_array_equal(np.unique(p[:, 1 - axis]), ALONG_MM)
    np.testing.assert_array_equal(np.unique(p[:, 2]), SIDE_Z_MM)
    assert len({(a, z) for a, z in p[:, [1 - axis, 2]]}) == 64 * 32
    normal = np.zeros(3)
    normal[axis] = -math.copysign(1.0, coord)  # into the box
    np.testing.assert_array_equal(big.led_normals[sel], np.tile(normal, (sel.sum(), 1)))


def test_panel_row_col_follow_the_documented_layout(big):
    # presets.py: top row 0 at +y, column 0 at -x; walls row 0 at the top, column 0 at the most negative coordinate
    panel, r, c = big.led_panel_rc.T
    p = big.led_positions_mm
    top = panel == 0
    np.testing.assert_array_equal(p[top, 0], -315.0 + 10 * c[top])
    np.testing.assert_array_equal(p[top, 1], 315.0 - 10 * r[top])
    for k, (axis, _) in WALLS.items():
        s = panel == k
        np.testing.assert_array_equal(p[s, 2], 395.0 - 10 * r[s])
        np.testing.assert_array_equal(p[s, 1 - axis], -315.0 + 10 * c[s])
    assert len({tuple(x) for x in big.led_panel_rc}) == 12288


def test_groups_are_192_blocks_of_8x8_neighbours_on_one_panel(big):
    groups, counts = np.unique(big.led_groups, return_counts=True)
    np.testing.assert_array_equal(groups, np.arange(192))
    assert np.all(counts == 64)
    for g in range(192):
        sel = big.led_groups == g
        panel, r, c = big.led_panel_rc[sel].T
        assert np.unique(panel).size == 1
        assert np.unique(r).size == 8 and r.max() - r.min() == 7 and r.min() % 8 == 0
        assert np.unique(c).size == 8 and c.max() - c.min() == 7 and c.min() % 8 == 0
        # spatially: an 8 x 8 block at 10 mm pitch spans 70 mm along both panel axes
        extent = np.ptp(big.led_positions_mm[sel], axis=0)
        assert sorted(extent.tolist()) == [0.0, 70.0, 70.0]
    assert big.n_groups == 192


def test_radiometry_and_sample_defaults(big):
    np.testing.assert_array_equal(big.led_intensity, np.ones((12288, 3)))
    assert big.angular_cos is None and big.angular_value is None  # Psi = 1
    np.testing.assert_array_equal(big.angular_profile(np.array([0.0, 0.5, 1.0])), [1.0, 1.0, 1.0])
    assert big.radiometric_scale == 1.0
    np.testing.assert_array_equal(big.color_matrix, np.eye(3))
    assert big.flat_field is None
    np.testing.assert_array_equal(big.sample_size_mm, [200.0, 200.0])


def test_camera_pose(big):
    cam = big.camera
    assert (cam.width, cam.height) == (1024, 1024)
    np.testing.assert_array_equal(cam.dist, np.zeros(5))
    np.testing.assert_allclose(cam.centre_mm, [0.0, -450.0, 450.0], atol=1e-9)
    np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(cam.R) == pytest.approx(1.0, abs=1e-12)
    # optical axis (camera +z in world) points from the centre at the origin: 45 degrees elevation
    axis = cam.R[2]
    np.testing.assert_allclose(axis, np.array([0.0, 450.0, -450.0]) / (450 * math.sqrt(2)), atol=1e-12)
    # image up (camera -y in world) leans towards +y; image right (camera +x) is +x
    assert (-cam.R[1]) @ [0.0, 1.0, 0.0] > 0.7
    np.testing.assert_allclose(cam.R[0], [1.0, 0.0, 0.0], atol=1e-12)
    (u0, v0), _ = cam.project(np.zeros(3))
    (u1, v1), _ = cam.project(np.array([0.0, 10.0, 0.0]))
    (u2, v2), _ = cam.project(np.array([10.0, 0.0, 0.0]))
    assert v1 < v0 and u1 == pytest.approx(u0)  # +y goes up the image (smaller row)
    assert u2 > u0 and v2 == pytest.approx(v0)  # +x goes right


def test_pixel_centre_convention(big):
    """Pixel centres at integers: the optical axis point lands on (cx, cy) = ((W - 1) / 2, (H - 1) / 2)."""
    cam = big.camera
    assert cam.K[0, 2] == (cam.width - 1) / 2 and cam.K[1, 2] == (cam.height - 1) / 2
    on_axis = cam.centre_mm + 123.0 * cam.R[2]
    (u, v), depth = cam.project(on_axis)
    assert (u, v) == (pytest.approx(cam.K[0, 2], abs=1e-9), pytest.approx(cam.K[1, 2], abs=1e-9))
    assert depth == pytest.approx(123.0)
    (u, v), _ = cam.project(np.zeros(3))  # the camera looks at the origin
    assert (u, v) == (pytest.approx(511.5, abs=1e-9), pytest.approx(511.5, abs=1e-9))


def test_whole_sample_visible_with_five_percent_margin(big):
    cam = big.camera
    w, h = big.sample_size_mm
    edge = np.linspace(-0.5, 0.5, 201)
    outline = np.concatenate([
        np.stack([edge * w, np.full_like(edge, -h / 2), 0 * edge], 1),
        np.stack([edge * w, np.full_like(edge, h / 2), 0 * edge], 1),
        np.stack([np.full_like(edge, -w / 2), edge * h, 0 * edge], 1),
        np.stack([np.full_like(edge, w / 2), edge * h, 0 * edge], 1),
    ])
    pix, depth = cam.project(outline)
    assert np.all(depth > 0)
    assert np.all((pix >= 0) & (pix <= [cam.width - 1, cam.height - 1]))
    # the widest edge is the one nearest the camera (y = -h/2); it spans ~95 % of the width
    near = cam.project(np.array([[-w / 2, -h / 2, 0.0], [w / 2, -h / 2, 0.0]]))[0]
    far = cam.project(np.array([[-w / 2, h / 2, 0.0], [w / 2, h / 2, 0.0]]))[0]
    span = (near[1, 0] - near[0, 0]) / cam.width
    assert span == pytest.approx(0.95, abs=FILL_TOLERANCE)
    assert far[1, 0] - far[0, 0] < near[1, 0] - near[0, 0]
    assert np.ptp(pix[:, 1]) < cam.height  # vertically it fits too
    assert near[0, 1] > far[0, 1]  # near edge at the bottom of the image


def test_texel_grid_convention(big):
    """docs/design.md section 2: texel (i, j) centre at x = -W/2 + (j + 0.5) W/R, y = H/2 - (i + 0.5) H/R."""
    r = 4
    t = big.texel_positions_mm(r).reshape(r, r, 3)
    np.testing.assert_array_equal(t[0, 0], [-75.0, 75.0, 0.0])  # row 0 at +y, column 0 at -x
    np.testing.assert_array_equal(t[0, 3], [75.0, 75.0, 0.0])
    np.testing.assert_array_equal(t[3, 0], [-75.0, -75.0, 0.0])
    assert big.texel_positions_mm(1024).shape == (1024 * 1024, 3)


# ------------------------------------------------------------------ both presets
def test_mini_preset_sizes():
    mini = load_device("builtin:lightstage-mini")
    assert mini.n_leds == 768 and mini.n_groups == 48
    _, counts = np.unique(mini.led_panel_rc[:, 0], return_counts=True)
    assert counts.tolist() == [256, 128, 128, 128, 128]
    _, per_group = np.unique(mini.led_groups, return_counts=True)
    assert np.all(per_group == 16)
    assert (mini.camera.width, mini.camera.height) == (256, 256)
    np.testing.assert_allclose(mini.camera.centre_mm, [0.0, -450.0, 450.0], atol=1e-9)
    assert mini.name == "lightstage-mini"


def test_presets_share_the_box_and_point_leds_inwards(preset):
    p, n = preset.led_positions_mm, preset.led_normals
    assert np.all(np.abs(p[:, :2]) <= 350.0) and np.all((p[:, 2] > 0) & (p[:, 2] <= 400.0))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-15)
    assert np.all(np.sum(n * (np.array([0.0, 0.0, 200.0]) - p), axis=1) > 0)  # towards the box centre
    # every LED sees the sample centre from the front
    assert np.all(np.sum(n * (0 - p), axis=1) > 0)


def test_groups_stay_on_one_panel_and_group_matrix_averages(preset):
    for g in range(preset.n_groups):
        assert np.unique(preset.led_panel_rc[preset.led_groups == g, 0]).size == 1
    A = preset.group_matrix
    assert A.shape == (preset.n_leds, preset.n_groups) and A.dtype == np.float32
    np.testing.assert_allclose(A.sum(axis=0), 1.0, rtol=1e-6)
    assert np.all((A > 0).sum(axis=1) == 1)  # each LED in exactly one group


def test_builtin_prefix_and_bare_name_give_the_same_device():
    assert load_device("builtin:lightstage-mini") is load_device("lightstage-mini")
    assert load_device("builtin:lightstage-12288").n_leds == 12288
