"""A real viewer: three.js (GLTFLoader, MeshPhysicalMaterial) in headless Chromium renders our glTF.

One Chromium session renders every job (tools/viewer/render.mjs).  The scene: the sample seen
straight from above (camera at height H on +Y, image up = glTF -Z = device +y, so the image
shows the texture the right way up), a directional light travelling straight down.  Each
material is rendered twice, with and without the specular lobe (three.js specularIntensity
0), and the difference is the highlight (less diffuse * F, which three.js takes from the
diffuse; negligible at these albedos), whose second moments give its shape.

Physics the checks rely on: with light and camera overhead, the highlight at image offset p
needs half-vector slopes of about p / (2 H), so its extent along a direction scales with the
GGX alpha along it: a brushed surface (small alpha along the brushing, large across) shows a
streak across the brushing direction.  A normal tilted by tau towards +x moves an isotropic
highlight to x = -H tan(2 tau).
"""

from __future__ import annotations

import numpy as np
import pytest
from outputs_samples import brushed_metal, isotropic_plastic
from outputs_util import axis_difference_deg, highlight_moments, render_gltf

from svbrdf_tool.outputs import write_gltf

pytestmark = pytest.mark.slow  # every test here shares a fixture of several seconds (README.md, 'Tests and benchmarks')

SIZE_PX = 256
H_M = 0.5  # camera height above the sample
FOV_DEG = 26.0
F_PX = (SIZE_PX / 2) / np.tan(np.deg2rad(FOV_DEG / 2))  # focal length in pixels
CAMERA = {"position": [0, H_M, 0], "target": [0, 0, 0], "up": [0, 0, -1], "fov_deg": FOV_DEG}
LIGHT = {"direction": [0, -1, 0], "intensity": 0.25}  # peak radiance < 1: no clipping
TILT_DEG = 3.0

MATERIALS = {
    "brushed30": lambda: brushed_metal(64, angle_deg=30, a_along=0.02, a_across=0.12, tilt_deg=1),
    "brushed120": lambda: brushed_metal(64, angle_deg=120, a_along=0.02, a_across=0.12, tilt_deg=1),
    "isotropic": lambda: isotropic_plastic(32, alpha=0.06),
    "tilt_x": lambda: isotropic_plastic(32, alpha=0.03, tilt_deg=TILT_DEG, tilt_towards=(1, 0)),
    "tilt_y": lambda: isotropic_plastic(32, alpha=0.03, tilt_deg=TILT_DEG, tilt_towards=(0, 1)),
    "tilt_x_nearly_isotropic": lambda: _nearly_isotropic(),
}
WRITE_OPTIONS = {"tilt_x_nearly_isotropic": {"anisotropy": "never"}}


def _nearly_isotropic():
    """A 3-degree +x tilt and ax = 1.05 ay: real fits are never exactly isotropic, so "auto" keeps
    KHR_materials_anisotropy; written with anisotropy="never" the normal map moves the highlight."""
    sv = isotropic_plastic(32, alpha=0.03, tilt_deg=TILT_DEG, tilt_towards=(1, 0))
    sv.roughness[..., 0] *= 1.05
    return sv
# tolerances
AXIS_TOL_DEG = 5.0  # the brushed materials' per-groove noise wobbles the streak by ~1 degree
CENTRE_TOL_PX = 6.0  # browsers decode our 16-bit normal maps to 8 bits: 0 -> 128/255, a 0.22 deg
#                      tilt that moves a highlight by ~4.3 px here (docs/materials.md)
SHIFT_RTOL = 0.10  # perspective skews a lobe's centroid off its peak by a few per cent


def _image_axis_deg(device_xy) -> float:
    """Angle (mod 180) in image coordinates (col right = device +x, row down = device -y)."""
    return float(np.degrees(np.arctan2(-device_xy[1], device_xy[0])) % 180.0)


@pytest.fixture(scope="module")
def renders(node_tools, chromium, tmp_path_factory):
    out = tmp_path_factory.mktemp("viewer")
    jobs, names = [], []
    for name, make in MATERIALS.items():
        path = write_gltf(make(), out / f"{name}.glb", **WRITE_OPTIONS.get(name, {}))
        for spec in (True, False):
            jobs.append({"gltf": path, "camera": CAMERA, "light": LIGHT, "specular": spec})
            names.append((name, spec))
    quad = write_gltf(isotropic_plastic(32, alpha=0.06, quadrants=True), out / "quadrants.gltf")
    jobs.append({"gltf": quad, "camera": CAMERA, "light": LIGHT, "specular": False, "ambient": 1.0})
    names.append(("quadrants", False))
    results, images = render_gltf(node_tools, jobs, out, SIZE_PX, SIZE_PX, chromium=chromium)
    return {n: (r, img) for n, r, img in zip(names, results, images)}


def _highlight(renders, name):
    full = renders[(name, True)][1]
    diffuse = renders[(name, False)][1]
    spec = np.maximum((full - diffuse).mean(-1), 0.0)
    return highlight_moments(spec), diffuse.mean(-1)


def test_three_js_reads_the_extensions(renders):
    (mat,) = renders[("brushed30", True)][0]["materials"]
    assert mat["type"] == "MeshPhysicalMaterial"
    assert mat["anisotropyMap"] and mat["anisotropy"] == 1.0
    assert mat["specularColorMap"] and mat["normalMap"] and mat["roughnessMap"] and mat["map"]
    assert mat["hasTangents"] and mat["metalness"] == 0
    sv = MATERIALS["brushed30"]()
    np.testing.assert_allclose(mat["specularColor"], sv.specular_albedo.reshape(-1, 3).max(0), rtol=1e-6)
    (iso,) = renders[("isotropic", True)][0]["materials"]
    assert not iso["anisotropyMap"]


@pytest.mark.parametrize("name, angle_deg", [("brushed30", 30.0), ("brushed120", 120.0)])
def test_anisotropic_highlight_is_elongated_across_the_brushing(renders, name, angle_deg):
    m, diffuse = _highlight(renders, name)
    assert m["peak"] > 0.3 and m["peak"] > 50 * diffuse.mean()  # the highlight is there
    assert m["elongation"] > 3.0, m
    th = np.deg2rad(angle_deg)
    across = (-np.sin(th), np.cos(th))  # b = n x t: across the grooves (device frame)
    along = (np.cos(th), np.sin(th))
    assert axis_difference_deg(m["axis_deg"], _image_axis_deg(across)) < AXIS_TOL_DEG, m
    assert axis_difference_deg(m["axis_deg"], _image_axis_deg(along)) > 90 - AXIS_TOL_DEG
    np.testing.assert_allclose(m["centroid"], SIZE_PX / 2, atol=CENTRE_TOL_PX)


def test_isotropic_highlight_is_round(renders):
    m, _ = _highlight(renders, "isotropic")
    assert m["peak"] > 0.1
    assert m["elongation"] < 1.1, m
    np.testing.assert_allclose(m["centroid"], SIZE_PX / 2, atol=CENTRE_TOL_PX)


@pytest.mark.parametrize("name, axis, sign", [("tilt_x", 0, -1), ("tilt_y", 1, +1),
                                              ("tilt_x_nearly_isotropic", 0, -1)])
def test_normal_map_tilt_moves_the_highlight_as_physics_says(renders, name, axis, sign):
    """+x tilt: highlight at device -x (image left); +y tilt: at device -y (image down)."""
    m, _ = _highlight(renders, name)
    expected = F_PX * np.tan(np.deg2rad(2 * TILT_DEG))  # pixels from the image centre
    shift = m["centroid"] - SIZE_PX / 2
    assert np.sign(shift[axis]) == sign
    np.testing.assert_allclose(abs(shift[axis]), expected, rtol=SHIFT_RTOL)
    assert abs(shift[1 - axis]) < CENTRE_TOL_PX


def test_texture_is_the_right_way_up(renders):
    """Texel row 0 / column 0 (device -x, +y) shows at the image's top-left."""
    img = renders[("quadrants", False)][1]
    q = SIZE_PX // 4
    px = lambda r, c: img[r - 4:r + 4, c - 4:c + 4].reshape(-1, 3).mean(0)
    tl, tr, bl, br = px(q, q), px(q, 3 * q), px(3 * q, q), px(3 * q, 3 * q)
    assert np.argmax(tl) == 0 and tl[0] > 4 * tl[1:].max()
    assert np.argmax(tr) == 1 and tr[1] > 4 * tr[[0, 2]].max()
    assert np.argmax(bl) == 2 and bl[2] > 4 * bl[:2].max()
    assert br.max() < 2 * br.min()
