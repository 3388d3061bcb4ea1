"""The fast float32 kernels (svbrdf_tool.physics.kernels) equal the reference physics (svbrdf_tool.physics.lumitexel)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from svbrdf_tool.physics import frame_matrix, ggx_specular_cos, light_geometry, lumitexel_basis, view_direction
from svbrdf_tool.physics.kernels import full_basis, led_geometry, specular_local, to_local
from svbrdf_tool.physics.sampling import random_materials

RTOL_F32 = 2e-6  # float32 geometry against the float64 physics: a few ulps of float32 per factor
RTOL_F32_LOBE = 2e-5  # the specular product of ~10 float32 factors, relative to the texel's peak


@pytest.fixture(scope="module")
def texels():
    return random_materials(12, seed=11)


def test_gathered_geometry_matches_physics(rig32, rig64, texels):
    rng = np.random.default_rng(0)
    idx = rng.integers(0, rig64.n_leds, (12, 50))
    wi, g = led_geometry(rig32, texels["pos"], idx)
    wi_ref, g_ref = light_geometry(rig64, texels["pos"])
    np.testing.assert_allclose(wi, np.take_along_axis(wi_ref, idx[..., None], 1), atol=RTOL_F32)
    np.testing.assert_allclose(g, np.take_along_axis(g_ref, idx, 1), rtol=RTOL_F32)


def test_all_led_geometry_matches_physics_and_the_gathered_form(rig32, rig64, texels):
    wi, g = led_geometry(rig32, texels["pos"])
    wi_ref, g_ref = light_geometry(rig64, texels["pos"])
    np.testing.assert_allclose(wi, wi_ref, atol=RTOL_F32)
    np.testing.assert_allclose(g, g_ref, rtol=RTOL_F32)
    every = np.tile(np.arange(rig32.n_leds), (12, 1))
    wi_all, g_all = led_geometry(rig32, texels["pos"], every)  # one formula: the same bits either way
    np.testing.assert_array_equal(wi, wi_all)
    np.testing.assert_array_equal(g, g_all)


def test_geometry_with_an_angular_table_and_coloured_leds(rig32, rig64, texels):
    """Psi and I_l are applied as the reference applies them."""
    cos = np.linspace(0, 1, 11)
    table = dict(angular_cos=cos, angular_value=0.2 + 0.8 * cos ** 2)
    intensity = np.linspace(0.5, 1.5, rig64.n_leds)
    r32 = replace(rig32, led_intensity=intensity.astype(np.float32), **{k: v.astype(np.float32) for k, v in table.items()})
    r64 = replace(rig64, led_intensity=intensity, **table)
    wi, g = led_geometry(r32, texels["pos"])
    _, g_ref = light_geometry(r64, texels["pos"])
    np.testing.assert_allclose(g, g_ref, rtol=10 * RTOL_F32)


def test_full_basis_matches_lumitexel_basis(rig32, rig64, texels):
    frame = frame_matrix(texels["normal"], texels["tangent"])
    dif, spe = full_basis(rig32, texels["pos"], frame, texels["ax"], texels["ay"])
    d_ref, s_ref = lumitexel_basis(rig64, texels["pos"], texels["normal"], texels["tangent"], texels["ax"], texels["ay"])
    np.testing.assert_allclose(dif, d_ref, rtol=0, atol=RTOL_F32 * d_ref.max())
    peak = s_ref.max(axis=1, keepdims=True)
    assert np.all(np.abs(spe - s_ref) <= RTOL_F32_LOBE * peak)


def test_specular_local_is_the_shared_ggx(rig64, texels):
    frame = frame_matrix(texels["normal"], texels["tangent"])
    idx = np.tile(np.arange(0, rig64.n_leds, 97), (12, 1))
    wi, g = led_geometry(rig64, texels["pos"], idx)
    wo = view_direction(rig64, texels["pos"])
    wi_l, wo_l = to_local(frame, wi), to_local(frame, wo)
    S = specular_local(wi_l, wo_l, g, texels["ax"], texels["ay"])
    ref = g * ggx_specular_cos(wi_l, wo_l[:, None, :].astype(np.float32), texels["ax"][:, None].astype(np.float32),
                               texels["ay"][:, None].astype(np.float32))
    np.testing.assert_array_equal(S, ref)


def test_to_local_is_the_frame_transpose(texels):
    frame = frame_matrix(texels["normal"], texels["tangent"])
    v = np.random.default_rng(2).normal(size=(12, 7, 3))
    comp = np.ascontiguousarray(np.moveaxis(v, -1, 0)).astype(np.float32)  # component-major, as the kernels hold it
    local = to_local(frame, np.moveaxis(comp, 0, -1))
    np.testing.assert_allclose(local, np.einsum("nji,nkj->nki", frame, v), atol=1e-6)
    np.testing.assert_allclose(to_local(frame, v[:, 0]), np.einsum("nji,nj->ni", frame, v[:, 0]), atol=1e-15)


def test_float32_values_have_no_subnormals(rig32):
    """Mirror-like and grazing cases: the float32 per-LED values stay normal numbers (no slow paths)."""
    p = random_materials(16, seed=5, max_tilt_deg=80.0)
    frame = frame_matrix(p["normal"], p["tangent"])
    tiny = np.finfo(np.float32).tiny
    for ax, ay in ((0.006, 0.006), (0.006, 0.503), (0.503, 0.503)):
        dif, spe = full_basis(rig32, p["pos"], frame, np.full(16, ax), np.full(16, ay))
        _, g = led_geometry(rig32, p["pos"])
        for a in (dif, spe, g):
            finite = a[np.isfinite(a)]
            assert np.count_nonzero((finite != 0) & (np.abs(finite) < tiny)) == 0
