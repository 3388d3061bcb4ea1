"""The analytic derivatives of the log specular term (svbrdf_tool.fitting.derivatives) against central differences."""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.fitting.derivatives import dlog_specular, rotation_about_local_axes
from svbrdf_tool.physics import frame_matrix, ggx_specular_cos, view_direction
from svbrdf_tool.physics.kernels import led_geometry, to_local
from svbrdf_tool.physics.sampling import random_materials

RTOL_DERIV = 1e-6  # analytic derivatives against central differences (float64, step 1e-6; rounding ~1e-9 absolute)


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


def test_float32_derivatives_have_no_subnormals(rig32):
    """Mirror-like and grazing cases: the float32 derivatives stay normal numbers (no slow paths)."""
    p = random_materials(16, seed=5, max_tilt_deg=80.0)
    frame = frame_matrix(p["normal"], p["tangent"])
    wi, _ = led_geometry(rig32, p["pos"])
    wi_l = to_local(frame, wi)
    wo_l = to_local(frame, view_direction(rig32, p["pos"]).astype(np.float64))
    tiny = np.finfo(np.float32).tiny
    for ax, ay in ((0.006, 0.006), (0.006, 0.503), (0.503, 0.503)):
        J = dlog_specular(wi_l, wo_l, np.full(16, ax), np.full(16, ay))
        finite = J[np.isfinite(J)]
        assert np.count_nonzero((finite != 0) & (np.abs(finite) < tiny)) == 0
