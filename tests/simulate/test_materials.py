"""Procedural materials: docs/design.md §3 ranges, determinism, resolution independence, real anisotropy."""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.errors import InputError
from svbrdf_tool.simulate.materials import material_names, procedural_material, resolve_material_name

RES = 48
UNIT_ATOL = 1e-5  # float32 normalisation of unit vectors
#: Materials whose maps are point samples of a resolution-free function (paper's halftone is anti-aliased per texel).
POINT_SAMPLED = ("brushed", "fabric", "leather", "wood")
RES_ATOL = 1e-5  # float32 evaluation of the same function at the same point


def test_required_materials_exist():
    assert set(material_names()) >= {"brushed", "leather", "fabric", "paper", "wood"}
    assert resolve_material_name("Brushed-Metal") == "brushed"


@pytest.mark.parametrize("name", material_names())
def test_ranges_and_frames(name):
    m = procedural_material(name, RES, seed=1)
    assert m.resolution == RES and m.mask.all()
    assert m.diffuse_albedo.min() >= 0 and m.diffuse_albedo.max() <= 1
    assert m.specular_albedo.min() >= 0 and m.specular_albedo.max() <= 10
    assert m.roughness.min() >= 0.006 and m.roughness.max() <= 0.503
    for v in (m.normal, m.tangent):
        assert np.allclose(np.linalg.norm(v, axis=-1), 1, atol=UNIT_ATOL)
    assert np.abs(np.sum(m.normal * m.tangent, -1)).max() < UNIT_ATOL
    assert m.normal[..., 2].min() > 0.5  # tilts limited to 45 degrees (the camera looks at 45)


@pytest.mark.parametrize("name", material_names())
def test_all_six_parameters_vary(name):
    m = procedural_material(name, RES, seed=0)
    for label, a in [("rho_d", m.diffuse_albedo), ("rho_s", m.specular_albedo), ("normal", m.normal),
                     ("roughness", m.roughness)]:
        assert np.std(a.reshape(-1, a.shape[-1]), axis=0).max() > 1e-3, f"{name}: {label} does not vary"
    if name != "paper":  # paper's tangent is the machine direction with a small wave
        assert np.std(m.tangent.reshape(-1, 3), axis=0).max() > 1e-2, f"{name}: tangent does not vary"


@pytest.mark.parametrize("name", material_names())
def test_deterministic_by_seed(name):
    a, b = procedural_material(name, 32, seed=5), procedural_material(name, 32, seed=5)
    c = procedural_material(name, 32, seed=6)
    for k in ("diffuse_albedo", "specular_albedo", "normal", "tangent", "roughness"):
        assert np.array_equal(getattr(a, k), getattr(b, k))
    assert not np.array_equal(a.diffuse_albedo, c.diffuse_albedo) or not np.array_equal(a.normal, c.normal)


@pytest.mark.parametrize("name", POINT_SAMPLED)
def test_same_surface_at_every_resolution(name):
    # texel (i, j) of a 20^2 grid has the centre of texel (3i+1, 3j+1) of the 60^2 grid
    lo, hi = procedural_material(name, 20, seed=2), procedural_material(name, 60, seed=2)
    for k in ("diffuse_albedo", "specular_albedo", "normal", "roughness"):
        np.testing.assert_allclose(getattr(lo, k), getattr(hi, k)[1::3, 1::3], atol=RES_ATOL, err_msg=f"{name} {k}")


def test_brushed_is_anisotropic_along_the_brushing():
    m = procedural_material("brushed", 96, seed=0)
    ax, ay = m.roughness[..., 0], m.roughness[..., 1]
    assert np.median(ay / ax) > 3  # narrow along the brushing, wide across: highlights stretch across it
    from svbrdf_tool.simulate.materials import texel_grid

    X, Y = texel_grid(96)
    r = np.hypot(X - 38.0, Y + 28.0)
    plate = r > 50
    assert np.mean(np.abs(m.tangent[..., 0][plate]) > 0.98) > 0.95  # plate brushed along +-x
    disc = (r < 40) & (r > 5)
    radial = np.stack([(X - 38.0) / r, (Y + 28.0) / r], -1)
    assert np.abs(np.sum(m.tangent[..., :2] * radial, -1)[disc]).max() < 0.05  # spun disc: circumferential


def test_fabric_has_warp_and_weft_tangents():
    m = procedural_material("fabric", 256, seed=0)  # 0.78 mm texels vs 0.9 mm threads
    ax, ay = m.roughness[..., 0], m.roughness[..., 1]
    assert np.median(ay / ax) > 2
    t = m.tangent.reshape(-1, 3)
    warp = np.abs(t[:, 1]) > 0.9  # along +y (15 degrees of yarn twist: |t_y| ~ 0.97)
    weft = np.abs(t[:, 0]) > 0.9
    assert warp.mean() > 0.3 and weft.mean() > 0.3


@pytest.mark.parametrize("bad", ["brushd", "metal", ""])
def test_unknown_material_lists_the_valid_names(bad):
    with pytest.raises(InputError) as e:
        procedural_material(bad, 8)
    for name in material_names():
        assert name in str(e.value)


def test_bad_resolution():
    with pytest.raises(InputError):
        procedural_material("wood", 0)
