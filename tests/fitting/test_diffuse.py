"""Normal and gray rho_d from the diffuse lumitexel: exact without noise, calibrated with noise."""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.fitting.diffuse import GroupBasisTable, GroupLayout, fit_diffuse, group_basis, rho_d_at
from svbrdf_tool.physics import view_direction
from svbrdf_tool.fitting.synthetic import angle_deg, render
from svbrdf_tool.physics.sampling import random_materials

TOL_EXACT_DEG = 1e-5  # noise-free: float32 lumitexels and float64 solve (measured ~1e-6)
RTOL_TABLE = 1e-4  # bicubic interpolation on a 10 mm grid (measured 1.1e-5 relative to max |A|)
TOL_TABLE_DEG = 1e-3  # normal error caused by the interpolation, noise-free


@pytest.fixture(scope="module")
def case(rig32, rig64):
    p = random_materials(200, seed=31)
    layout = GroupLayout.build(rig32)
    return p, layout, group_basis(rig32, layout, p["pos"])


@pytest.mark.slow
def test_noise_free_normal_and_albedo_are_exact(rig32, rig64, case):
    p, layout, (A, u, cone) = case
    dg, _ = render(rig64, p)
    fit = fit_diffuse(A, u, cone, dg, view_direction(rig64, p["pos"]))
    assert fit.ok.all()
    assert angle_deg(fit.normal, p["normal"]).max() < TOL_EXACT_DEG
    np.testing.assert_allclose(fit.rho_d, p["rho_d"], rtol=1e-5)


@pytest.mark.slow
def test_table_interpolates_group_basis(rig32, case):
    p, layout, (A, u, cone) = case
    table = GroupBasisTable.build(rig32, layout, (-100, -100), (100, 100), 0.0, 10.0)
    assert table.covers(p["pos"])
    assert not table.covers(p["pos"] + [0, 0, 1.0])  # another plane
    At, ut, ct = table(p["pos"])
    assert np.abs(At - A).max() < RTOL_TABLE * np.abs(A).max()
    # the table's cones (about A's direction, widened) contain every LED of the exact cones
    assert np.all(ct + 1e-9 >= cone - np.radians(angle_deg(ut, u)))


@pytest.mark.slow
def test_table_fit_matches_exact_fit(rig32, rig64, case):
    p, layout, _ = case
    dg, _ = render(rig64, p)
    table = GroupBasisTable.build(rig32, layout, (-100, -100), (100, 100), 0.0, 10.0)
    fit = fit_diffuse(*table(p["pos"]), dg, view_direction(rig64, p["pos"]))
    assert angle_deg(fit.normal, p["normal"]).max() < TOL_TABLE_DEG


@pytest.mark.slow
def test_table_grows_by_reusing_nodes(rig32, case):
    _, layout, _ = case
    small = GroupBasisTable.build(rig32, layout, (-50, -50), (0, 0), 0.0, 10.0)
    grown = GroupBasisTable.build(rig32, layout, (-100, -100), (100, 100), 0.0, 10.0, previous=small)
    fresh = GroupBasisTable.build(rig32, layout, (-100, -100), (100, 100), 0.0, 10.0)
    np.testing.assert_array_equal(grown.values, fresh.values)


@pytest.mark.slow
def test_noisy_normal_error_matches_its_covariance(rig32, rig64, case):
    """2 % noise: the error is ~0.07 degrees, and the reported covariance predicts it."""
    p, layout, (A, u, cone) = case
    dg, _ = render(rig64, p, noise=0.02, seed=4)
    fit = fit_diffuse(A, u, cone, dg, view_direction(rig64, p["pos"]))
    err = angle_deg(fit.normal, p["normal"])
    sigma = np.degrees(np.sqrt(np.trace(fit.normal_cov, axis1=1, axis2=2)))  # 2-D radial RMS
    assert np.median(err) < 0.15
    ratio = np.median(err) / np.median(sigma)  # ~0.83 for a 2-D Gaussian (median radius / RMS radius)
    assert 0.6 < ratio < 1.1
    np.testing.assert_allclose(np.median(np.abs(fit.rho_d / p["rho_d"] - 1)), 0.0015, atol=0.0015)


@pytest.mark.slow
def test_rho_d_at_a_given_normal(rig32, rig64, case):
    """Exact on noise-free data at the true normal; with 2 % noise and a better normal than the diffuse fit's
    (the lobe fit's, here the truth), one unknown per texel beats the 3-unknown solve's albedo."""
    p, layout, (A, u, cone) = case
    dg, _ = render(rig64, p)
    rho, ok = rho_d_at(A, u, cone, dg, p["normal"])
    assert ok.all()
    np.testing.assert_allclose(rho, p["rho_d"], rtol=1e-5)
    dg, _ = render(rig64, p, noise=0.02, seed=4)
    fit = fit_diffuse(A, u, cone, dg, view_direction(rig64, p["pos"]))
    rho, ok = rho_d_at(A, u, cone, dg, p["normal"])
    e_at = np.median(np.abs(rho / p["rho_d"] - 1))
    e_fit = np.median(np.abs(fit.rho_d / p["rho_d"] - 1))
    assert ok.all() and e_at < 0.9 * e_fit
    dark = rho_d_at(A[:2], u[:2], cone[:2], np.zeros((2, A.shape[1])), p["normal"][:2])
    assert not dark[1].any() and np.all(dark[0] == 0)


def test_dark_texel_is_flagged(rig32, rig64, case):
    p, layout, (A, u, cone) = case
    dg = np.zeros((3, A.shape[1]), np.float32)
    fit = fit_diffuse(A[:3], u[:3], cone[:3], dg, view_direction(rig64, p["pos"][:3]))
    assert not fit.ok.any()
    assert np.all(np.isfinite(fit.normal))
