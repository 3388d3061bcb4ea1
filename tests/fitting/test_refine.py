"""Measurement-space refinement (svbrdf_tool.fitting.refine): recovery, noise floor, exactness, determinism."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from svbrdf_tool.fitting import FitConfig, fit_lumitexels
from svbrdf_tool.fitting.albedo import albedo_weights, rgb_albedo
from svbrdf_tool.fitting.diffuse import GroupLayout
from svbrdf_tool.device.leds import led_tables
from svbrdf_tool.fitting.fit import rig_key
from svbrdf_tool.physics.patterned import pattern_basis
from svbrdf_tool.fitting.refine import (PatternGroupTable, RefineConfig, _lit_sum, exact_group_moments,
                                        refine_texels)
from svbrdf_tool.fitting.synthetic import angle_deg, render, render_rgb
from svbrdf_tool.physics.sampling import random_materials
from svbrdf_tool.physics import orthogonal_tangent, view_direction

N = 128


@pytest.fixture(scope="module")
def patterns(device12288):
    """The shipped model's learned patterns (uniform random ones carry little about directions)."""
    P = np.load(Path(__file__).resolve().parents[2] / "models" / "default" / "patterns.npy").astype(np.float64)
    assert P.shape[1] == device12288.n_leds
    return P


@pytest.fixture(scope="module")
def scene(rig64, patterns):
    p = random_materials(N, 11, max_tilt_deg=30)
    rng = np.random.default_rng(12)
    p["rho_d_rgb"] = np.clip(p["rho_d"][:, None] * rng.uniform(0.5, 1.0, (N, 3)), 0.02, 1)
    p["rho_s_rgb"] = np.clip(np.repeat(p["rho_s"][:, None], 3, 1) * 0.3, 0.05, 10)
    p["meas"] = render_rgb(rig64, p, p["rho_d_rgb"], p["rho_s_rgb"], patterns)
    wo = view_direction(rig64, p["pos"])
    p["wo"] = wo / np.linalg.norm(wo, axis=1, keepdims=True)
    return p


def _perturbed(p, deg: float, factor: float, seed: int = 3):
    rng = np.random.default_rng(seed)
    axis = orthogonal_tangent(rng.normal(size=(N, 3)), p["normal"])
    a = np.radians(deg)
    n0 = np.cos(a) * p["normal"] + np.sin(a) * axis
    t0 = orthogonal_tangent(p["tangent"], n0)
    return n0, t0, np.clip(p["ax"] * factor, 0.006, 0.503), np.clip(p["ay"] / factor, 0.006, 0.503)


def _refine(rig32, patterns, p, meas, n0, t0, ax0, ay0, cfg=RefineConfig()):
    rd0, rs0, _, a0, b0 = rgb_albedo(rig32, p["pos"], n0, t0, ax0, ay0, meas, patterns, return_basis=True)
    tab = led_tables(rig32.led_positions_mm, cfg.k_leds)
    return refine_texels(cfg, rig32, rig_key(rig32), GroupLayout.build(rig32), tab.coarse, tab.neighbours,
                         albedo_weights(rig32, patterns), p["pos"], p["wo"], n0, t0, ax0, ay0, rd0, rs0, meas, a0, b0,
                         np.array([1.0, 10.0]))


@pytest.mark.slow
def test_group_moments_give_the_diffuse_measurements(rig32, rig64, patterns, scene):
    """sum over lit groups of M . n equals the all-LED diffuse measurement (groups straddling the horizon aside)."""
    p = scene
    frame = np.stack([p["tangent"], np.cross(p["normal"], p["tangent"]), p["normal"]], -1)
    a, _ = pattern_basis(rig64, p["pos"], frame, p["ax"], p["ay"], patterns.T)
    layout = GroupLayout.build(rig64)
    D = _lit_sum(exact_group_moments(rig64, layout, patterns.T, p["pos"]), p["normal"])
    got = np.einsum("njc,nc->nj", D, p["normal"])
    assert np.median(np.abs(got - a) / a) < 2e-3
    table = PatternGroupTable.build(rig32, layout, patterns.T, p["pos"][:, :2].min(0), p["pos"][:, :2].max(0), 0.0)
    assert table.covers(p["pos"])
    D_table = table.lit_sum(p["pos"], p["normal"])
    assert np.median(np.abs(D_table - D) / np.abs(D).max(axis=(1, 2), keepdims=True)) < 1e-3


@pytest.mark.slow
def test_refinement_recovers_perturbed_parameters(rig32, patterns, scene):
    """Start 10 degrees off in the normal and 2x off in the alphas; measurements with 1 % noise."""
    p = scene
    meas = p["meas"] * (1 + 0.01 * np.random.default_rng(4).standard_normal(p["meas"].shape))
    n0, t0, ax0, ay0 = _perturbed(p, 10.0, 2.0)
    r = _refine(rig32, patterns, p, meas, n0, t0, ax0, ay0)
    before, after = angle_deg(n0, p["normal"]), angle_deg(r["normal"], p["normal"])
    assert np.median(after) < 0.35 * np.median(before)
    big = np.maximum(p["ax"], p["ay"])
    a_before = np.abs(np.maximum(ax0, ay0) / big - 1)
    a_after = np.abs(np.maximum(r["ax"], r["ay"]) / big - 1)
    assert np.median(a_after) < 0.9 * np.median(a_before)  # alpha is the weakest-observed parameter (docs/fitting.md)
    assert np.median(np.abs(r["rho_d"] - p["rho_d_rgb"])) < 0.02
    assert np.median(r["residual_after"]) < 0.5 * np.median(r["residual_before"])
    assert np.all(r["residual_after"] <= r["residual_before"] + 1e-12)  # never worse at explaining the photos


@pytest.mark.slow
def test_exact_start_stays_exact_and_residual_is_the_noise_floor(rig32, patterns, scene):
    p = scene
    n, t, ax, ay = p["normal"], p["tangent"], p["ax"], p["ay"]
    r = _refine(rig32, patterns, p, p["meas"], n, t, ax, ay)
    assert np.median(r["residual_before"]) < 1e-4  # the all-LED forward model is the renderer's
    assert np.percentile(angle_deg(r["normal"], n), 90) < 0.02
    noise = 0.01
    meas = p["meas"] * (1 + noise * np.random.default_rng(5).standard_normal(p["meas"].shape))
    r = _refine(rig32, patterns, p, meas, n, t, ax, ay)
    # relative noise of 1 % per measurement: the residual sits at (just under) that floor
    assert 0.5 * noise < np.median(r["residual_after"]) < 1.2 * noise
    assert np.median(angle_deg(r["normal"], n)) < 0.5


@pytest.mark.slow
def test_fit_lumitexels_with_refinement_is_the_same_with_two_workers(rig32, rig64, patterns):
    p = random_materials(600, 21, max_tilt_deg=30)
    dg, sp = render(rig64, p, noise=0.3, seed=2)  # lumitexels this noisy give a start worth refining
    meas = render_rgb(rig64, p, np.repeat(p["rho_d"][:, None], 3, 1), np.repeat(p["rho_s"][:, None], 3, 1), patterns)
    cfg = FitConfig.refined(chunk=200)
    one = fit_lumitexels(rig32, p["pos"], dg, sp, meas, patterns, workers=1, config=cfg)
    two = fit_lumitexels(rig32, p["pos"], dg, sp, meas, patterns, workers=2, config=cfg)
    for k in ("normal", "tangent", "ax", "ay", "rho_d_rgb", "rho_s_rgb", "residual_after"):
        np.testing.assert_array_equal(getattr(one, k), getattr(two, k), err_msg=k)
    plain = fit_lumitexels(rig32, p["pos"], dg, sp, meas, patterns, workers=1, config=FitConfig(chunk=200))
    np.testing.assert_array_equal(plain.residual_before, plain.residual_after)
    np.testing.assert_allclose(one.residual_before, plain.residual_before, rtol=1e-5, atol=1e-7)
    assert not plain.refined.any()
    todo = plain.residual_before >= cfg.refine.min_residual  # the others are at the noise floor: left alone
    assert todo.sum() > 50 and one.refined[todo].mean() > 0.5 and not one.refined[~todo].any()
    assert np.median(one.residual_after[todo]) < 0.5 * np.median(plain.residual_after[todo])
