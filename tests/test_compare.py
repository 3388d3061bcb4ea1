"""svbrdf_tool.compare: error statistics against ground truth."""

import numpy as np

from svbrdf_tool.compare import compare, resample_to
from svbrdf_tool.svbrdf import SVBRDF


def _maps(R=8, tilt_deg=0.0, swap=False):
    n = np.zeros((R, R, 3), np.float32)
    th = np.radians(tilt_deg)
    n[..., 0], n[..., 2] = np.sin(th), np.cos(th)
    t = np.zeros((R, R, 3), np.float32)
    t[..., 0], t[..., 2] = np.cos(th), -np.sin(th)
    rough = np.zeros((R, R, 2), np.float32)
    rough[..., 0], rough[..., 1] = 0.3, 0.1
    if swap:  # the same lobe named the other way: tangent along b, alphas swapped
        t = np.cross(n, t)
        rough = rough[..., ::-1].copy()
    return SVBRDF(np.full((R, R, 3), 0.5, np.float32), np.full((R, R, 3), 2.0, np.float32), n, t, rough, np.ones((R, R), bool))


def test_identical_maps_have_zero_error():
    e = compare(_maps(), _maps())
    assert e["normal_deg"]["median"] < 1e-3 and e["alpha_rel"]["median"] < 1e-6 and e["rho_d_abs"]["median"] == 0


def test_normal_tilt_is_measured_in_degrees():
    e = compare(_maps(tilt_deg=2.0), _maps())
    assert abs(e["normal_deg"]["median"] - 2.0) < 1e-3


def test_swapped_axis_naming_is_the_same_lobe():
    e = compare(_maps(swap=True), _maps())
    assert e["tangent_deg_anisotropic"]["median"] < 1e-3
    assert e["alpha_rel"]["median"] < 1e-6


def test_resample_box_averages():
    g = _maps(R=8)
    g.diffuse_albedo[:4] = 1.0
    r = resample_to(g, 4)
    assert r.resolution == 4 and np.allclose(r.diffuse_albedo[:2], 1.0) and np.allclose(r.diffuse_albedo[2:], 0.5)
