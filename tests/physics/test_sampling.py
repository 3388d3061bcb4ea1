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


def test_half_normal_tilt_is_truncated_and_biased_towards_z():
    m = random_materials(20000, seed=4, max_tilt_deg=75.0, tilt_sigma_deg=30.0)
    tilt = np.degrees(np.arccos(np.clip(m["normal"][:, 2], -1, 1)))
    assert tilt.max() <= 75.0 + 1e-9
    # |N(0, 30 deg)| truncated at 75 deg (2.5 sigma): median ~ 0.674 sigma (truncation moves it < 0.3 deg)
    assert abs(np.median(tilt) - 0.674 * 30.0) < 0.6
    np.testing.assert_allclose(np.sum(m["normal"] * m["tangent"], 1), 0, atol=1e-12)


def test_a_torch_generator_gives_float32_tensors_of_the_same_distribution():
    torch = pytest.importorskip("torch")
    gen = torch.Generator().manual_seed(5)
    t = random_materials(20000, gen, max_tilt_deg=30.0, sample_size_mm=(120.0, 80.0))
    assert all(isinstance(v, torch.Tensor) and v.dtype == torch.float32 for v in t.values())
    n = random_materials(20000, seed=5, max_tilt_deg=30.0, sample_size_mm=(120.0, 80.0))
    for k in ("ax", "ay", "rho_d", "rho_s"):  # means of 20k draws agree to a few standard errors
        a, b = t[k].numpy().astype(np.float64), n[k]
        assert abs(a.mean() - b.mean()) < 5 * np.sqrt(2 / 20000) * b.std(), k
    assert float(t["normal"][:, 2].min()) >= np.cos(np.radians(30.0)) - 1e-6
    assert not np.array_equal(random_materials(10, gen)["ax"].numpy(), random_materials(10, gen)["ax"].numpy())
