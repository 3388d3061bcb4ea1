"""Fixtures of the production suite (batch, Ray, faults, determinism).

The shared ``mini_scan_dir`` of tests/conftest.py cannot be reconstructed with
``tiny_model_dir``: it is rendered at half camera resolution, so its device
(128 x 128 camera) has another fingerprint than the builtin lightstage-mini the
model was trained for, and ``reconstruct`` refuses it (as it must).  This suite
therefore renders its own scan on ``builtin:lightstage-mini`` at full camera
resolution (256 x 256), once per session.

- ``prod_model``: the tiny model package (tiny_model_dir), never modified.
- ``prod_scan``: the scan above (16-bit TIFF brackets, 8 captures), never modified.
- ``reference_out``: one local reconstruction of it at :data:`REF_RES`
  (``reconstruct_to_folder``, workers 1), the output every comparison uses.
- ``scan_copy`` / ``model_copy`` / ``earlier_out``: per-test copies to break.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from ._util import REF_RES


@pytest.fixture(scope="session")
def prod_model(tiny_model_dir) -> Path:
    return tiny_model_dir


@pytest.fixture(scope="session")
def prod_scan(tmp_path_factory, prod_model) -> Path:
    """A noisy 16-bit scan of brushed metal on builtin:lightstage-mini (camera 256 x 256) under the tiny model's patterns."""
    from svbrdf_tool.simulate import simulate

    out = tmp_path_factory.mktemp("prod-scan") / "brushed"
    simulate(out, material="brushed", device="builtin:lightstage-mini", patterns=prod_model / "patterns.npy",
             resolution=32, camera_scale=1.0, holdout=0, seed=3, workers=2, progress=False)
    return out


@pytest.fixture(scope="session")
def reference_out(tmp_path_factory, prod_scan, prod_model) -> Path:
    """The local reconstruction every comparison uses: REF_RES texels per side, one fitting worker, default chunk."""
    from svbrdf_tool.reconstruct import reconstruct_to_folder

    out = tmp_path_factory.mktemp("prod-ref") / "ref"
    reconstruct_to_folder(prod_scan, out, model=prod_model, resolution=REF_RES, workers=1, progress=False)
    return out


@pytest.fixture
def scan_copy(tmp_path, prod_scan) -> Path:
    """A private copy of the scan to break."""
    d = tmp_path / "scan"
    shutil.copytree(prod_scan, d, symlinks=True)
    return d


@pytest.fixture
def model_copy(tmp_path, prod_model) -> Path:
    """A private copy of the model package to break."""
    d = tmp_path / "model"
    shutil.copytree(prod_model, d)
    return d


@pytest.fixture
def earlier_out(tmp_path, reference_out) -> Path:
    """An earlier output at the path the next run writes (a copy of the reference output)."""
    d = tmp_path / "out"
    shutil.copytree(reference_out, d)
    return d
