"""Fixtures of the simulator tests: the small device, small uniform SVBRDFs, cached small scans.

Everything runs on ``lightstage-mini`` (768 LEDs) with a 64 x 64 camera
(``camera_scale=0.25``) and textures of 16..64 texels, so each scan renders in
well under a second.
"""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.device import load_device
from svbrdf_tool.svbrdf import SVBRDF

CAMERA_SCALE = 0.25  # 256 -> 64 pixels


@pytest.fixture(scope="session")
def mini():
    return load_device("builtin:lightstage-mini")


def uniform_svbrdf(res=16, rho_d=(0.5, 0.5, 0.5), rho_s=(0.0, 0.0, 0.0), normal=(0, 0, 1), tangent=(1, 0, 0),
                   ax=0.2, ay=0.2, size=(200.0, 200.0)) -> SVBRDF:
    """A spatially uniform SVBRDF of res x res texels."""
    full = lambda v: np.broadcast_to(np.asarray(v, np.float32), (res, res, len(v))).copy()
    return SVBRDF(
        diffuse_albedo=full(rho_d),
        specular_albedo=full(rho_s),
        normal=full(normal),
        tangent=full(tangent),
        roughness=full((ax, ay)),
        mask=np.ones((res, res), bool),
        sample_size_mm=np.asarray(size, float),
    )


@pytest.fixture(scope="session")
def clean_scan(tmp_path_factory):
    """A noise-free brushed-metal scan (4 random patterns, 1 held-out capture) and its folder."""
    from svbrdf_tool.simulate import simulate

    out = tmp_path_factory.mktemp("sim") / "clean"
    res = simulate(out, material="brushed", device="builtin:lightstage-mini", n_patterns=4, resolution=32,
                   noise=False, seed=3, camera_scale=CAMERA_SCALE, holdout=1, workers=1, progress=False)
    return out, res
