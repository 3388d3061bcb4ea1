"""The fit's forward model on gathered LEDs agrees with the shared physics; its derivatives are right."""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.fitting.forward import (
    dlog_specular,
    full_basis,
    gathered_light_geometry,
    orthonormal_frame,
    rotation_about_local_axes,
    specular_local,
    to_local,
)
from svbrdf_tool.physics import ggx_specular_cos, light_geometry, lumitexel_basis, view_direction
from svbrdf_tool.fitting.synthetic import random_texels

RTOL_F32 = 2e-6  # float32 geometry against the float64 physics: a few ulps of float32 per factor
RTOL_F32_LOBE = 2e-5  # the specular product of ~10 float32 factors, relative to the texel's peak
RTOL_DERIV = 1e-6  # analytic derivatives against central differences (float64, step 1e-6; rounding ~1e-9 absolute)


@pytest.fixture(scope="module")
def texels():
    return random_texels(12, seed=11)


def test_gathered_geometry_matches_physics(rig32, rig64, texels):
    rng = np.random.default_rng(0)
    idx = rng.integers(0, rig64.n_leds, (12, 50))
    wi, g = gathered_light_geometry(rig32, texels["pos"], idx)
    wi_ref, g_ref = light_geometry(rig64, texels["pos"])
    np.testing.assert_allclose(wi, np.take_along_axis(wi_ref, idx[..., None], 1), atol=RTOL_F32)
    np.testing.assert_allclose(g, np.take_along_axis(g_ref, idx, 1), rtol=RTOL_F32)


def test_full_basis_matches_lumitexel_basis(rig32, rig64, texels):
    frame = orthonormal_frame(texels["normal"], texels["tangent"])
    dif, spe = full_basis(rig32, texels["pos"], frame, texels["ax"], texels["ay"])
    d_ref, s_ref = lumitexel_basis(rig64, texels["pos"], texels["normal"], texels["tangent"], texels["ax"], texels["ay"])
    np.testing.assert_allclose(dif, d_ref, rtol=0, atol=RTOL_F32 * d_ref.max())
    peak = s_ref.max(axis=1, keepdims=True)
    assert np.all(np.abs(spe - s_ref) <= RTOL_F32_LOBE * peak)


def test_specular_local_is_the_shared_ggx(rig64, texels):
    frame = orthonormal_frame(texels["normal"], texels["tangent"])
    idx = np.tile(np.arange(0, rig64.n_leds, 97), (12, 1))
    wi, g = gathered_light_geometry(rig64, texels["pos"], idx)
    wo = view_direction(rig64, texels["pos"])
    wi_l, wo_l = to_local(frame, wi), to_local(frame, wo)
    S = specular_local(wi_l, wo_l, g, texels["ax"], texels["ay"])
    ref = g * ggx_specular_cos(wi_l, wo_l[:, None, :].astype(np.float32), texels["ax"][:, None].astype(np.float32), texels["ay"][:, None].astype(np.float32))
    np.testing.assert_array_equal(S, ref)


def _upper_unit(v):
    """Unit vectors in the upper hemisphere, at least ~3 degrees above the horizon."""
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    v[..., 2] = np.abs(v[..., 2]) + 0.05
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@pytest.mark.parametrize("alphas", [(0.006, 0.006), (0.006, 0.503), (0.2, 0.05), (0.503, 0.503)])
def test_dlog_specular_matches_central_differences(alphas):
    rng = np.random.default_rng(3)
    N, K = 20, 30
    wi = _upper_unit(rng.normal(size=(N, K, 3)) * 0.4 + [0, 0, 1])
    wo = _upper_unit(rng.normal(size=(N, 3)) * 0.4 + [0, 0, 1])
    ax, ay = np.full(N, alphas[0]), np.full(N, alphas[1])
    f = lambda wi_, wo_, ax_, ay_: np.log(ggx_specular_cos(wi_, wo_[:, None], ax_[:, None], ay_[:, None]))
    J = dlog_specular(wi, wo, ax, ay)  # (5, N, K)
    base = f(wi, wo, ax, ay)
    assert np.all(np.isfinite(base))
    for k in range(3):  # rotations of the frame about its own axes
        d = 1e-6
        om = np.zeros((N, 3))
        om[:, k] = d
        Rp, Rm = rotation_about_local_axes(om), rotation_about_local_axes(-om)
        fp = f(wi @ Rp, np.einsum("ni,nij->nj", wo, Rp), ax, ay)
        fm = f(wi @ Rm, np.einsum("ni,nij->nj", wo, Rm), ax, ay)
        fd = (fp - fm) / (2 * d)
        np.testing.assert_allclose(J[k], fd, rtol=RTOL_DERIV, atol=RTOL_DERIV * max(np.abs(fd).max(), 1.0))
    for k, (sa, sb) in enumerate(((1, 0), (0, 1))):
        d = 1e-6
        fd = (f(wi, wo, ax * np.exp(sa * d), ay * np.exp(sb * d)) - f(wi, wo, ax * np.exp(-sa * d), ay * np.exp(-sb * d))) / (2 * d)
        np.testing.assert_allclose(J[3 + k], fd, rtol=RTOL_DERIV, atol=RTOL_DERIV * max(np.abs(fd).max(), 1.0))


def test_float32_lobe_has_no_subnormals(rig32):
    """Mirror-like and grazing cases: the float32 per-LED values stay normal numbers (no slow paths)."""
    p = random_texels(16, seed=5, max_tilt_deg=80.0)
    frame = orthonormal_frame(p["normal"], p["tangent"])
    for ax, ay in ((0.006, 0.006), (0.006, 0.503), (0.503, 0.503)):
        dif, spe = full_basis(rig32, p["pos"], frame, np.full(16, ax), np.full(16, ay))
        wi, g = gathered_light_geometry(rig32, p["pos"], np.tile(np.arange(rig32.n_leds), (16, 1)))
        wi_l = to_local(frame, wi)
        wo_l = to_local(frame, view_direction(rig32, p["pos"]).astype(np.float64))
        J = dlog_specular(wi_l, wo_l, np.full(16, ax), np.full(16, ay))
        tiny = np.finfo(np.float32).tiny
        for a in (dif, spe, g, J):
            finite = a[np.isfinite(a)]
            assert np.count_nonzero((finite != 0) & (np.abs(finite) < tiny)) == 0
