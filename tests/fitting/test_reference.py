"""The per-texel reference fit (Kang et al.'s L-BFGS-B) recovers known parameters (slow: seconds per texel)."""

from __future__ import annotations

import pytest

from svbrdf_tool.fitting.diffuse import GroupLayout
from svbrdf_tool.fitting.reference import fit_reference_texel
from svbrdf_tool.fitting.synthetic import angle_deg, canonical_truth, render
from svbrdf_tool.physics.sampling import random_materials


@pytest.mark.slow
def test_reference_recovers_noise_free_texels(rig64):
    p = random_materials(3, seed=71)
    dg, sp = render(rig64, p)
    layout = GroupLayout.build(rig64)
    _, big, small = canonical_truth(p)
    for i in range(3):
        r = fit_reference_texel(rig64, layout, p["pos"][i], dg[i], sp[i])
        assert angle_deg(r.normal, p["normal"][i]) < 0.05
        assert abs(max(r.ax, r.ay) / big[i] - 1) < 0.01 and abs(min(r.ax, r.ay) / small[i] - 1) < 0.01
        assert abs(r.rho_s / p["rho_s"][i] - 1) < 0.01 and abs(r.rho_d / p["rho_d"][i] - 1) < 0.01
        assert r.evaluations > 0 and r.runs >= 1
