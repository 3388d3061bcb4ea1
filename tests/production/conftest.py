"""Fixtures of the production suite (batch, Ray, faults, determinism).

- ``prod_model``: the tiny model package (tiny_model_dir), never modified.
- ``prod_scan``: the shared ``mini_scan_dir`` (brushed metal on lightstage-mini, camera
  128 x 128: another camera at the trained pose, which the model's lighting fingerprint
  accepts; 16-bit TIFF brackets, 8 captures), never modified.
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
def prod_scan(mini_scan_dir) -> Path:
    return mini_scan_dir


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
