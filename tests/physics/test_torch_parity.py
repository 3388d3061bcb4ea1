"""numpy and torch evaluate the same physics; torch gradients agree with finite differences.

The physics is written once (svbrdf_tool.physics._xp); these tests hold the two
backends to each other on random texels of the real ``lightstage-12288`` device,
in float64 (rounding only) and float32 (named tolerances), and check the autograd
gradients training relies on with ``torch.autograd.gradcheck`` in float64.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from svbrdf_tool.device import load_device  # noqa: E402
from svbrdf_tool.physics import (  # noqa: E402
    ALPHA_MAX,
    ALPHA_MIN,
    Rig,
    fresnel_schlick,
    full_lumitexel,
    ggx_brdf,
    ggx_d,
    ggx_specular_cos,
    lumitexel_basis,
    lumitexels,
    measurements,
    smith_g1,
)

RTOL_F64 = 1e-9  # same formulas, same precision: only the order of rounding differs (7e-13 measured)
# float32: elementwise relative error of GGX functions between two float32 evaluations
RTOL_F32_ELEMENTWISE = 1e-5
# float32 lumitexels: each entry within 1e-4 relative (1.7e-5 measured on entries above 1e-3 of the
# texel's peak) plus 1e-5 of the peak for the tails, where float32 sums of small terms lose digits.
RTOL_F32_LUMITEXEL = 1e-4
ATOL_F32_OF_PEAK = 1e-5
# float32 measurements: sums over 12,288 LEDs; accumulation order differs between numpy and torch
RTOL_F32_MEASUREMENT = 1e-4


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Small tensors: a single intra-op thread avoids contention on the shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def big():
    return load_device("builtin:lightstage-12288")


def _texels(seed, n):
    rng = np.random.default_rng(seed)
    pos = np.concatenate([rng.uniform(-100, 100, (n, 2)), np.zeros((n, 1))], 1)
    normal = rng.normal(size=(n, 3)) * 0.2 + [0, 0, 1]
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    tangent = np.cross(normal, rng.normal(size=(n, 3)))
    ax = np.exp(rng.uniform(math.log(ALPHA_MIN), math.log(ALPHA_MAX), n))
    ay = np.exp(rng.uniform(math.log(ALPHA_MIN), math.log(ALPHA_MAX), n))
    rho_d, rho_s = rng.uniform(0, 1, n), rng.uniform(0, 10, n)
    return pos, normal, tangent, ax, ay, rho_d, rho_s


def _directions(seed, n):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(2, n, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    v[..., 2] = np.abs(v[..., 2])  # mostly upper hemisphere; a few below to cover the zero branches
    v[:, :20, 2] *= -1
    ax = np.exp(rng.uniform(math.log(ALPHA_MIN), math.log(ALPHA_MAX), n))
    ay = np.exp(rng.uniform(math.log(ALPHA_MIN), math.log(ALPHA_MAX), n))
    return v[0], v[1], ax, ay


def _both(fn, arrays, dtype):
    np_out = fn(*(a.astype(dtype) for a in arrays))
    t_out = fn(*(torch.from_numpy(a.astype(dtype)) for a in arrays))
    return np.asarray(np_out), t_out.numpy()


GGX_FUNCTIONS = {
    "ggx_d": lambda wi, wo, ax, ay: ggx_d(wi, ax, ay),
    "smith_g1": lambda wi, wo, ax, ay: smith_g1(wi, ax, ay),
    "fresnel_schlick": lambda wi, wo, ax, ay: fresnel_schlick(wi[..., 2]),
    "ggx_specular_cos": ggx_specular_cos,
    "ggx_brdf": lambda wi, wo, ax, ay: ggx_brdf(wi, wo, 0.5 + 0 * ax, 3.0 + 0 * ax, ax, ay),
}


@pytest.mark.parametrize("name", sorted(GGX_FUNCTIONS))
def test_ggx_functions_agree_float64(name):
    a, b = _both(GGX_FUNCTIONS[name], _directions(20, 500), np.float64)
    assert b.dtype == np.float64
    np.testing.assert_allclose(b, a, rtol=RTOL_F64, atol=0)


@pytest.mark.parametrize("name", sorted(GGX_FUNCTIONS))
def test_ggx_functions_agree_float32(name):
    a, b = _both(GGX_FUNCTIONS[name], _directions(21, 500), np.float32)
    assert a.dtype == np.float32 and b.dtype == np.float32
    np.testing.assert_allclose(b, a, rtol=RTOL_F32_ELEMENTWISE, atol=0)


def test_lumitexels_and_measurements_agree_float64(big):
    arrays = _texels(22, 12)
    rig = Rig.from_device(big, dtype=np.float64)
    trig = rig.to_torch(dtype=torch.float64)
    targs = [torch.from_numpy(a) for a in arrays]
    for fn in (lumitexel_basis,):
        for a, b in zip(fn(rig, *arrays[:5]), fn(trig, *targs[:5])):
            np.testing.assert_allclose(b.numpy(), a, rtol=RTOL_F64, atol=0)
    for a, b in zip(lumitexels(rig, *arrays), lumitexels(trig, *targs)):
        np.testing.assert_allclose(b.numpy(), a, rtol=RTOL_F64, atol=0)
    full_np, full_t = full_lumitexel(rig, *arrays), full_lumitexel(trig, *targs)
    np.testing.assert_allclose(full_t.numpy(), full_np, rtol=RTOL_F64, atol=0)
    patterns = np.round(np.random.default_rng(23).uniform(0, 1, (8, big.n_leds)) * 255) / 255
    m_np = measurements(full_np, patterns)
    m_t = measurements(full_t, torch.from_numpy(patterns))
    assert m_np.shape == (12, 8) and tuple(m_t.shape) == (12, 8)
    np.testing.assert_allclose(m_t.numpy(), m_np, rtol=RTOL_F64, atol=0)


def test_lumitexels_and_measurements_agree_float32(big):
    arrays = [a.astype(np.float32) for a in _texels(24, 12)]
    rig = Rig.from_device(big)  # float32 by default
    trig = rig.to_torch()
    targs = [torch.from_numpy(a) for a in arrays]
    outs_np = list(lumitexel_basis(rig, *arrays[:5])) + list(lumitexels(rig, *arrays)) + [full_lumitexel(rig, *arrays)]
    outs_t = list(lumitexel_basis(trig, *targs[:5])) + list(lumitexels(trig, *targs)) + [full_lumitexel(trig, *targs)]
    for a, b in zip(outs_np, outs_t):
        assert a.dtype == np.float32 and b.dtype == torch.float32
        peak = np.abs(a).max(axis=1, keepdims=True)
        assert np.all(np.abs(b.numpy() - a) <= RTOL_F32_LUMITEXEL * np.abs(a) + ATOL_F32_OF_PEAK * peak)
    patterns = (np.round(np.random.default_rng(25).uniform(0, 1, (8, big.n_leds)) * 255) / 255).astype(np.float32)
    m_np = measurements(outs_np[-1], patterns)
    m_t = measurements(outs_t[-1], torch.from_numpy(patterns)).numpy()
    np.testing.assert_allclose(m_t, m_np, rtol=RTOL_F32_MEASUREMENT)
    # and float32 against float64, so neither backend drifts away from the float64 truth
    full64 = full_lumitexel(Rig.from_device(big, dtype=np.float64), *_texels(24, 12))
    m64 = measurements(full64, patterns.astype(np.float64))
    np.testing.assert_allclose(m_np, m64, rtol=RTOL_F32_MEASUREMENT)


# ------------------------------------------------------------------- gradients
def _t(a, grad=True):
    return torch.tensor(a, dtype=torch.float64, requires_grad=grad)


def test_gradcheck_ggx_d_and_g1():
    g = torch.Generator().manual_seed(0)
    v = torch.randn(12, 3, dtype=torch.float64, generator=g) * torch.tensor([0.4, 0.4, 1.0], dtype=torch.float64)
    v = torch.nn.functional.normalize(v.abs() * torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64) + 0.05, dim=-1)
    log_a = torch.empty(2, 12, dtype=torch.float64).uniform_(math.log(ALPHA_MIN), math.log(ALPHA_MAX), generator=g)
    a = torch.exp(log_a)
    inputs = (v.clone().requires_grad_(), a[0].clone().requires_grad_(), a[1].clone().requires_grad_())
    assert torch.autograd.gradcheck(ggx_d, inputs)
    assert torch.autograd.gradcheck(smith_g1, inputs)
    # and the cosine-weighted specular term in (wi, wo, alphas)
    lift = torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64)
    wo = torch.nn.functional.normalize(inputs[0].detach().flip(0) + lift, dim=-1)
    rough = (torch.full((12,), 0.3, dtype=torch.float64, requires_grad=True),
             torch.full((12,), 0.15, dtype=torch.float64, requires_grad=True))
    assert torch.autograd.gradcheck(ggx_specular_cos, (inputs[0], wo.requires_grad_(), *rough))


@pytest.fixture(scope="module")
def small_rig():
    """Every 32nd LED of lightstage-mini (24 LEDs, all five panels) as a float64 torch rig."""
    rig = Rig.from_device(load_device("builtin:lightstage-mini"), dtype=np.float64).to_torch(dtype=torch.float64)
    keep = slice(None, None, 32)
    return dataclasses.replace(
        rig,
        led_positions_mm=rig.led_positions_mm[keep],
        led_normals=rig.led_normals[keep],
        led_intensity=rig.led_intensity[keep],
        group_matrix=rig.group_matrix[keep],
    )


def test_gradcheck_full_lumitexel(small_rig):
    positions = torch.tensor([[10.0, -20.0, 0.0], [-40.0, 30.0, 0.0]], dtype=torch.float64)
    inputs = (
        _t([[0.1, -0.05, 1.0], [-0.2, 0.1, 1.0]]),  # normal (renormalised inside)
        _t([[1.0, 0.2, 0.0], [1.0, 0.0, 0.0]]),  # tangent (re-orthogonalised inside)
        _t([0.08, 0.3]),  # ax
        _t([0.2, 0.05]),  # ay
        _t([0.3, 0.7]),  # rho_d
        _t([1.0, 5.0]),  # rho_s
    )

    def f(n, t, ax, ay, rd, rs):
        return full_lumitexel(small_rig, positions, n, t, ax, ay, rd, rs)

    assert f(*inputs).shape == (2, 24)
    assert torch.autograd.gradcheck(f, inputs)

    def g(n, t, ax, ay, rd, rs):
        return torch.cat([x.reshape(-1) for x in lumitexels(small_rig, positions, n, t, ax, ay, rd, rs)])

    # the same graph plus the group average: a random-projection check (fast mode) suffices
    assert torch.autograd.gradcheck(g, inputs, fast_mode=True)


def test_gradients_are_finite_at_smallest_alpha(small_rig):
    positions = torch.zeros(1, 3, dtype=torch.float64)
    n = _t([[0.0, 0.0, 1.0]])
    ax, ay = _t([ALPHA_MIN]), _t([ALPHA_MIN])
    lt = full_lumitexel(small_rig, positions, n, _t([[1.0, 0.0, 0.0]], False), ax, ay, _t([0.5]), _t([1.0]))
    lt.sum().backward()
    for x in (n, ax, ay):
        assert torch.all(torch.isfinite(x.grad))
