"""Statistics of the synthetic training data and its agreement with the shared (numpy) physics."""

import math

import numpy as np
import pytest
import torch

from svbrdf_tool.device import load_device
from svbrdf_tool.physics import ALPHA_MAX, ALPHA_MIN, Rig, lumitexels
from svbrdf_tool.physics.sampling import ALPHA_REDRAW, random_materials
from svbrdf_tool.training.data import DataConfig, Sampler, ValidationSet

N = 20000
# log-uniform on [log a_min, log a_max] minus the redraw corner: the mean of log(alpha)
# from 20k draws has a standard error of ~0.01; allow 5 sigma
TOL_LOG_MEAN = 0.05
# float32 torch vs float32 numpy over 768 LEDs: summation order differs
RTOL_PHYSICS = 1e-4


@pytest.fixture(scope="module")
def sampler():
    return Sampler(load_device("lightstage-mini"), DataConfig(n_val=64))


def test_alpha_range_and_redraw_rule():
    gen = torch.Generator().manual_seed(1)
    m = random_materials(N, gen, tilt_sigma_deg=30.0)  # the training draw: torch tensors
    ax, ay = m["ax"], m["ay"]
    for a in (ax, ay):
        assert float(a.min()) >= ALPHA_MIN * (1 - 1e-6) and float(a.max()) <= ALPHA_MAX * (1 + 1e-6)
    assert not bool(((ax > ALPHA_REDRAW) & (ay > ALPHA_REDRAW)).any())
    # the redraw rule removes the corner: both large happens never, one large often
    assert float(((ax > ALPHA_REDRAW) | (ay > ALPHA_REDRAW)).float().mean()) > 0.1
    # log-uniform: the expected mean of log(alpha) given the excluded corner
    lo, hi, c = math.log(ALPHA_MIN), math.log(ALPHA_MAX), math.log(ALPHA_REDRAW)
    q = (hi - c) / (hi - lo)  # P(one alpha above the threshold)
    mean_u = (lo + hi) / 2
    mean_hi = (c + hi) / 2
    # E[log a] = (E over the square - q^2 * E over the corner) / (1 - q^2)
    expected = (mean_u - q * q * mean_hi) / (1 - q * q)
    assert abs(float(torch.log(ax).mean()) - expected) < TOL_LOG_MEAN
    assert abs(float(torch.log(ay).mean()) - expected) < TOL_LOG_MEAN


def test_parameter_ranges(sampler):
    gen = torch.Generator().manual_seed(2)
    p = sampler.sample_parameters(N, gen)
    assert 0 <= float(p.rho_d.min()) and float(p.rho_d.max()) <= 1
    assert 0 <= float(p.rho_s.min()) and float(p.rho_s.max()) <= 10
    assert abs(float(p.rho_d.mean()) - 0.5) < 0.02 and abs(float(p.rho_s.mean()) - 5.0) < 0.2
    assert float(p.position_mm[:, :2].abs().max()) <= 100.0 and float(p.position_mm[:, 2].abs().max()) == 0
    nz = p.normal[:, 2]
    assert float(nz.min()) >= math.cos(math.radians(75)) - 1e-6  # truncated at 75 deg
    assert float(nz.mean()) > 0.85  # biased towards +z
    assert torch.allclose(p.normal.norm(dim=1), torch.ones(N), atol=1e-5)
    assert float((p.normal * p.tangent).sum(1).abs().max()) < 1e-5
    # tangent azimuth uniform: its mean direction in the xy plane is ~0
    assert float(p.tangent[:, :2].mean(0).norm()) < 0.03


def test_labels_match_shared_numpy_physics(sampler):
    gen = torch.Generator().manual_seed(3)
    b = sampler.batch(64, gen)
    rig = Rig.from_device(load_device("lightstage-mini"))
    np_ = lambda t: t.numpy()
    dif, spe = lumitexels(rig, np_(b.position_mm), np_(b.normal), np_(b.tangent), np_(b.ax), np_(b.ay),
                          np_(b.rho_d), np_(b.rho_s))
    np.testing.assert_allclose(b.diffuse.numpy(), dif, rtol=RTOL_PHYSICS, atol=1e-6)
    np.testing.assert_allclose(b.specular.numpy(), spe, rtol=RTOL_PHYSICS, atol=1e-4)
    assert b.full.shape == (64, 768) and b.diffuse.shape == (64, 48)
    assert float(b.full.min()) >= 0


def test_validation_set_is_fixed(sampler):
    v1, v2 = ValidationSet(sampler), ValidationSet(sampler)
    assert torch.equal(v1.params.ax, v2.params.ax)
    assert torch.equal(v1.noise(8), v2.noise(8))
    assert not torch.equal(v1.noise(8)[:, :4], v1.noise(4))  # a separate draw per pattern count
