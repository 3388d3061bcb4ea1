"""The shared texture encoding: GGX alphas <-> glTF roughness/anisotropy, and input checks."""

from __future__ import annotations

import numpy as np
import pytest
from outputs_samples import brushed_metal, spun_metal

from svbrdf_tool.errors import InputError
from svbrdf_tool.outputs.textures import (
    Q16,
    alphas_from_anisotropy,
    anisotropy_from_alphas,
    checked_maps,
    decode_textures,
    encode_textures,
)
from svbrdf_tool.physics.ggx import ALPHA_MAX, ALPHA_MIN, ggx_d
from svbrdf_tool.svbrdf import SVBRDF

HALF_STEP = 0.5 / Q16  # rounding error of one 16-bit code
# a_min = r^2 and a_max = r^2 + s^2 (1 - r^2) have |d/dr|, |d/ds| <= 2, so each alpha moves by at
# most 2 half-steps per code it depends on (1 code for a_min, 2 for a_max); plus float32 inputs.
ATOL_A_MIN = 2 * HALF_STEP + 1e-7
ATOL_A_MAX = 4 * HALF_STEP + 1e-7
# RG of the direction: 2 codes over [-1, 1] (half-step 2 * HALF_STEP each); lifting onto the
# quantised normal's plane adds the normal's error (3 codes); 4x margin for the normalisations.
ATOL_ANGLE_RAD = 4 * (2 * np.sqrt(2) + 2 * np.sqrt(3)) * HALF_STEP
ANISOTROPIC = 1.01  # a_max / a_min above which the direction is meaningful (and tested)


def random_svbrdf(res: int = 48, seed: int = 0) -> SVBRDF:
    """Per-texel random parameters over the docs/design.md §3 ranges: normals within 60 degrees of +z,
    random tangents, log-uniform alphas in [0.006, 0.503], rho_d in [0, 1], rho_s in [0, 10]."""
    rng = np.random.default_rng(seed)
    shape = (res, res)
    theta = np.arccos(rng.uniform(np.cos(np.deg2rad(60)), 1, shape))
    phi = rng.uniform(0, 2 * np.pi, shape)
    n = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    t = rng.normal(size=(res, res, 3))
    t -= np.sum(t * n, -1, keepdims=True) * n
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    alphas = np.exp(rng.uniform(np.log(ALPHA_MIN), np.log(ALPHA_MAX), (res, res, 2)))
    return SVBRDF(
        diffuse_albedo=rng.uniform(0, 1, (res, res, 3)).astype(np.float32),
        specular_albedo=rng.uniform(0, 10, (res, res, 3)).astype(np.float32),
        normal=n.astype(np.float32), tangent=t.astype(np.float32), roughness=alphas.astype(np.float32),
        mask=np.ones(shape, bool),
    )


def test_anisotropy_mapping_inverts_and_matches_khr_formula():
    a = np.exp(np.linspace(np.log(ALPHA_MIN), np.log(1.0), 40))
    ax, ay = np.meshgrid(a, a)
    r, s, x_larger = anisotropy_from_alphas(ax, ay)
    assert np.all((r >= 0) & (r <= 1) & (s >= 0) & (s <= 1))
    a_min, a_max = alphas_from_anisotropy(r, s)
    np.testing.assert_allclose(a_min, np.minimum(ax, ay), rtol=1e-12)
    np.testing.assert_allclose(a_max, np.maximum(ax, ay), rtol=1e-12)
    # KHR_materials_anisotropy: alpha_t = mix(roughness^2, 1, strength^2), alpha_b = roughness^2
    mix = lambda x, y, m: x * (1 - m) + y * m
    np.testing.assert_allclose(mix(r**2, 1.0, s**2), np.maximum(ax, ay), rtol=1e-12)
    assert np.array_equal(x_larger, ax >= ay)
    # isotropic: strength 0
    assert np.all(s[np.isclose(ax, ay)] < 1e-6)


@pytest.mark.parametrize("make", [brushed_metal, spun_metal, random_svbrdf], ids=["brushed", "spun", "random"])
def test_round_trip_within_16bit_precision(make):
    sv = make()
    tex = encode_textures(sv)
    for a in (tex.metallic_roughness, tex.normal, tex.anisotropy):
        assert a.dtype == np.uint16
    assert tex.base_color.dtype == np.uint8 and tex.specular_color.dtype == np.uint8
    dec = decode_textures(tex.base_color, tex.metallic_roughness, tex.normal, tex.anisotropy,
                          tex.specular_color, tex.specular_color_factor)
    m = checked_maps(sv)
    ax, ay, n, t = m["ax"], m["ay"], m["n"], m["t"]
    b = np.cross(n, t)
    x_larger = ax >= ay
    np.testing.assert_allclose(dec["a_max"], np.maximum(ax, ay), rtol=0, atol=ATOL_A_MAX)
    np.testing.assert_allclose(dec["a_min"], np.minimum(ax, ay), rtol=0, atol=ATOL_A_MIN)
    # direction: the axis of the larger alpha, with the sign of the stored tangent / bitangent
    expect = np.where(x_larger[..., None], t, b)
    aniso = np.maximum(ax, ay) / np.minimum(ax, ay) > ANISOTROPIC
    cos = np.clip(np.sum(dec["direction"] * expect, -1), -1, 1)
    assert aniso.sum() > 0.5 * aniso.size
    assert np.max(np.arccos(cos[aniso])) < ATOL_ANGLE_RAD
    # the direction lies in the shading plane (perpendicular to the stored normal)
    assert np.max(np.abs(np.sum(dec["direction"] * dec["n"], -1))) < 1e-9
    cos_n = np.clip(np.sum(dec["n"] * n, -1), -1, 1)
    assert np.max(np.arccos(cos_n)) < 2 * np.sqrt(3) * 2 * HALF_STEP
    # albedos through 8-bit sRGB: within half a code in the sRGB-encoded domain
    from svbrdf_tool.io.images import srgb_encode

    assert np.max(np.abs(srgb_encode(dec["rho_d"]) - srgb_encode(m["rho_d"]))) <= 0.5 / 255 + 1e-9
    f = tex.specular_color_factor
    assert np.max(np.abs(srgb_encode(dec["rho_s"] / f) - srgb_encode(m["rho_s"] / f))) <= 0.5 / 255 + 1e-9
    np.testing.assert_allclose(f, m["rho_s"].reshape(-1, 3).max(0), rtol=1e-12)


def test_decoded_lobe_is_the_same_ggx_distribution():
    """D(h) of (ax along t, ay along b) equals D(h) of (a_max along d, a_min across) from the textures."""
    sv = random_svbrdf(res=16, seed=3)
    tex = encode_textures(sv)
    dec = decode_textures(tex.base_color, tex.metallic_roughness, tex.normal, tex.anisotropy,
                          tex.specular_color, tex.specular_color_factor)
    m = checked_maps(sv)
    rng = np.random.default_rng(5)
    for _ in range(4):
        h = rng.normal(size=m["n"].shape)
        h = h / np.linalg.norm(h, axis=-1, keepdims=True)
        h = np.where(np.sum(h * m["n"], -1, keepdims=True) < 0, -h, h)  # front hemisphere
        t, n = m["t"], m["n"]
        b = np.cross(n, t)
        local = lambda T, B, N: np.stack([np.sum(h * T, -1), np.sum(h * B, -1), np.sum(h * N, -1)], -1)
        d_ref = ggx_d(local(t, b, n), m["ax"], m["ay"])
        d = dec["direction"]
        d_gltf = ggx_d(local(d, np.cross(dec["n"], d), dec["n"]), dec["a_max"], dec["a_min"])
        # 16-bit storage of the frame and alphas: D is compared in log space; near the lobe's
        # peak (alpha ~ 0.006) a 1e-4 rad frame error moves D by up to ~4 %
        np.testing.assert_allclose(np.log(d_gltf), np.log(d_ref), rtol=0, atol=0.05)


def test_masked_texels_are_neutral_and_alpha_carries_the_mask():
    sv = brushed_metal(32, mask_border=3)  # border texels hold NaN
    tex = encode_textures(sv)
    assert tex.masked and tex.base_color.shape[-1] == 4
    assert np.array_equal(tex.base_color[..., 3] == 255, sv.mask)
    for a in (tex.metallic_roughness, tex.normal, tex.anisotropy):
        assert np.all(np.isfinite(a))
    assert np.all(tex.normal[~sv.mask] == np.round(np.array([0.5, 0.5, 1.0]) * Q16))
    # the specular factor ignores masked texels
    m = checked_maps(sv)
    np.testing.assert_allclose(tex.specular_color_factor, m["rho_s"][sv.mask].max(0))
    full = encode_textures(brushed_metal(32))
    assert not full.masked and full.base_color.shape[-1] == 3


def test_slightly_out_of_range_albedos_are_clipped_and_counted():
    sv = brushed_metal(8)
    sv.diffuse_albedo[0, 0] = 1.03
    sv.specular_albedo[1, 1, 2] = -0.01
    tex = encode_textures(sv)
    assert tex.stats["albedo_clipped_texels"] == 2
    assert np.all(tex.base_color[0, 0] == 255)


def _broken(**changes):
    sv = brushed_metal(16)
    for k, v in changes.items():
        setattr(sv, k, v(getattr(sv, k).copy()) if callable(v) else v)
    return sv


@pytest.mark.parametrize("changes, message", [
    ({"normal": lambda a: a * 2}, "normal map is not unit length"),
    ({"normal": lambda a: -a}, "normal points into the sample"),
    ({"tangent": lambda a: a * 0 + np.array([0, 0, 1.0])}, "tangent is parallel to the normal"),
    ({"roughness": lambda a: a * 0}, "roughness (ax, ay) outside (0, 1]"),
    ({"roughness": lambda a: a + 1.0}, "roughness (ax, ay) outside (0, 1]"),
    ({"diffuse_albedo": lambda a: a + 2}, "diffuse_albedo outside [0, 1]"),
    ({"diffuse_albedo": lambda a: a * 100}, "diffuse_albedo outside [0, 1]"),  # percent, not albedo
    ({"specular_albedo": lambda a: a - 20}, "specular_albedo is negative"),
    ({"specular_albedo": lambda a: a * np.nan}, "specular_albedo map holds NaN"),
    ({"roughness": lambda a: a[:8]}, "roughness map has shape"),
    ({"mask": lambda a: a & False}, "mask is empty"),
    ({"sample_size_mm": np.array([0.0, 10.0])}, "sample_size_mm must be two positive numbers"),
])
def test_bad_maps_raise_input_error_naming_the_problem(changes, message, tmp_path):
    with pytest.raises(InputError) as e:
        encode_textures(_broken(**changes), source=tmp_path / "recon")
    assert message in str(e.value)
    assert str(tmp_path / "recon") in str(e.value)
