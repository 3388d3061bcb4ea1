"""The random-material sampler (svbrdf_tool.physics.sampling): ranges, the roughness redraw, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.physics import ALPHA_MAX, ALPHA_MIN, RHO_D_MAX, RHO_S_MAX
from svbrdf_tool.physics.sampling import ALPHA_REDRAW, random_materials


@pytest.fixture(scope="module")
def draw():
    return random_materials(20000, seed=3, max_tilt_deg=30.0, sample_size_mm=(120.0, 80.0))


def test_parameters_lie_in_the_ranges_of_the_physics(draw):
    assert np.all((draw["ax"] >= ALPHA_MIN) & (draw["ax"] <= ALPHA_MAX))
    assert np.all((draw["ay"] >= ALPHA_MIN) & (draw["ay"] <= ALPHA_MAX))
    assert np.all((draw["rho_d"] >= 0) & (draw["rho_d"] <= RHO_D_MAX))
    assert np.all((draw["rho_s"] >= 0) & (draw["rho_s"] <= RHO_S_MAX))
    assert not np.any((draw["ax"] > ALPHA_REDRAW) & (draw["ay"] > ALPHA_REDRAW))  # rough pairs are redrawn


def test_positions_normals_and_tangents(draw):
    pos, n, t = draw["pos"], draw["normal"], draw["tangent"]
    assert np.all(np.abs(pos[:, 0]) <= 60) and np.all(np.abs(pos[:, 1]) <= 40) and np.all(pos[:, 2] == 0)
    assert pos[:, 0].max() > 59 and pos[:, 1].min() < -39  # the whole region is covered
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(np.sum(n * t, 1), 0, atol=1e-12)
    cos = n[:, 2]
    assert cos.min() >= np.cos(np.radians(30.0)) - 1e-12
    # uniform in solid angle over the cap: cos(tilt) uniform in [cos 30 deg, 1]
    assert abs(np.median(cos) - (1 + np.cos(np.radians(30.0))) / 2) < 0.005


def test_a_seed_gives_the_same_draw_and_a_generator_advances():
    a, b = random_materials(50, seed=7), random_materials(50, seed=7)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    rng = np.random.default_rng(7)
    first, second = random_materials(50, rng), random_materials(50, rng)
    assert np.array_equal(first["ax"], a["ax"]) and not np.array_equal(second["ax"], first["ax"])
