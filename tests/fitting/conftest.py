"""Fixtures of the fitting tests: the paper's device and its rigs (float64 renders, float32 fits)."""

from __future__ import annotations

import numpy as np
import pytest

from svbrdf_tool.device import load_device
from svbrdf_tool.physics import Rig


@pytest.fixture(scope="session")
def device12288():
    return load_device("builtin:lightstage-12288")


@pytest.fixture(scope="session")
def rig64(device12288):
    """float64 rig: renders the ground truth."""
    return Rig.from_device(device12288, dtype=np.float64)


@pytest.fixture(scope="session")
def rig32(device12288):
    """float32 rig, as a pipeline builds it (``Rig.from_device(device)``)."""
    return Rig.from_device(device12288)
