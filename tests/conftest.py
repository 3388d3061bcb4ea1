"""Shared pytest fixtures and options of the svbrdf-tool test suite.

- ``xp``: an array backend, parametrised over numpy and torch (the torch case is
  skipped where torch is not installed), so each physics test runs against both
  libraries the physics serves (docs/design.md section 5, as Mitsuba's per-variant fixtures).
- ``--regen-goldens``: rewrite the reference files in ``tests/references/``
  instead of comparing against them (goldens change only on purpose).  Stored as
  ``config.regen_goldens`` (bool); the ``regen_goldens`` fixture returns it and
  ``golden_dir`` is the folder the references live in.
- ``device12288``, ``rig64``, ``rig32``: the paper's device and its rigs (float64
  renders ground truth, float32 is what a pipeline builds), for the physics and
  fitting tests.
- The ``slow`` marker (a test over about 5 s here) is declared in pyproject.toml.
"""

from __future__ import annotations

import contextlib
import importlib.util
from pathlib import Path

import numpy as np
import pytest

GOLDEN_DIR = Path(__file__).parent / "references"


def pytest_addoption(parser):
    parser.addoption(
        "--regen-goldens",
        action="store_true",
        default=False,
        help="rewrite the golden reference files in tests/references/ instead of comparing against them",
    )


def pytest_configure(config):
    config.regen_goldens = bool(config.getoption("--regen-goldens"))


@pytest.fixture
def regen_goldens(request) -> bool:
    """True when pytest runs with ``--regen-goldens``."""
    return request.config.regen_goldens


@pytest.fixture
def golden_dir() -> Path:
    """``tests/references/``: small golden files, rewritten only by ``--regen-goldens``."""
    return GOLDEN_DIR


class ArrayBackend:
    """One array library the physics runs on: conversion helpers around numpy or torch.

    Attributes
    ----------
    name : "numpy" or "torch"
    module : the library module (``numpy`` or ``torch``)
    """

    def __init__(self, name: str):
        self.name = name
        if name == "numpy":
            self.module = np
        else:
            import torch

            self.module = torch

    def asarray(self, a, dtype: str = "float64"):
        """``a`` (array-like) as an array of this backend with dtype ``"float64"`` or ``"float32"``."""
        a = np.asarray(a, dtype=dtype)
        if self.name == "numpy":
            return a
        return self.module.from_numpy(a.copy(order="C"))  # (np.ascontiguousarray would make 0-d arrays 1-d)

    def to_numpy(self, x) -> np.ndarray:
        """Any array of this backend (or a Python scalar) as a numpy array."""
        if self.name == "torch" and isinstance(x, self.module.Tensor):
            return x.detach().cpu().numpy()
        return np.asarray(x)

    def rig(self, device, dtype: str = "float64"):
        """A :class:`~svbrdf_tool.physics.Rig` of ``device`` in this backend's array type."""
        from svbrdf_tool.physics import Rig

        rig = Rig.from_device(device, dtype=np.dtype(dtype))
        if self.name == "numpy":
            return rig
        return rig.to_torch(dtype=getattr(self.module, dtype))

    def __repr__(self) -> str:
        return f"ArrayBackend({self.name!r})"


_TORCH_MISSING = importlib.util.find_spec("torch") is None


@pytest.fixture(
    params=[
        "numpy",
        pytest.param("torch", marks=pytest.mark.skipif(_TORCH_MISSING, reason="torch is not installed")),
    ]
)
def xp(request):
    """The array backend of the test: numpy, then torch (skipped without torch).

    torch runs single-threaded inside these tests: their arrays are small, and on a
    shared 2-core machine intra-op threads only add contention (10x slower measured).
    """
    backend = ArrayBackend(request.param)
    if backend.name != "torch":
        yield backend
        return
    with single_torch_thread():
        yield backend


@contextlib.contextmanager
def single_torch_thread():
    """Run the block with ``torch.set_num_threads(1)``, restoring the previous count afterwards."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.fixture(scope="session")
def device12288():
    from svbrdf_tool.device import load_device

    return load_device("builtin:lightstage-12288")


@pytest.fixture(scope="session")
def rig64(device12288):
    """float64 rig: renders the ground truth."""
    from svbrdf_tool.physics import Rig

    return Rig.from_device(device12288, dtype=np.float64)


@pytest.fixture(scope="session")
def rig32(device12288):
    """float32 rig, as a pipeline builds it (``Rig.from_device(device)``)."""
    from svbrdf_tool.physics import Rig

    return Rig.from_device(device12288)


# --------------------------------------------------------------------------- pipeline fixtures
# A tiny trained model and a small simulated scan, built once per test session and
# shared by the pipeline, production and regression tests (about 40 s together).

_TRAIN_MISSING = _TORCH_MISSING or importlib.util.find_spec("onnx") is None


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> Path:
    """A model package of the ``tiny`` config (lightstage-mini, 8 patterns, 4 experts), trained and exported here."""
    if _TRAIN_MISSING:
        pytest.skip("training needs torch and onnx (the train extra)")
    from svbrdf_tool.export.package import export_run
    from svbrdf_tool.training.config import load_config
    from svbrdf_tool.training.trainer import train

    root = tmp_path_factory.mktemp("tiny-model")
    import torch

    with single_torch_thread():
        try:
            train(load_config("tiny"), root / "run", progress=False, command="tests/conftest.py tiny_model_dir")
        finally:
            # training flushes denormals (torch.set_flush_denormal) for this whole process; later
            # tests (hypothesis float strategies, subnormal physics checks) need IEEE behaviour back
            torch.set_flush_denormal(False)
    export_run(root / "run", root / "model")
    return root / "model"


@pytest.fixture(scope="session")
def mini_scan_dir(tmp_path_factory, tiny_model_dir) -> Path:
    """A noisy 16-bit scan of procedural brushed metal on lightstage-mini under the tiny model's patterns.

    Texture 48 x 48, camera at half scale (128 x 128), 2 held-out captures.
    """
    from svbrdf_tool.simulate import simulate

    out = tmp_path_factory.mktemp("mini-scan") / "brushed"
    simulate(out, material="brushed", device="builtin:lightstage-mini", patterns=tiny_model_dir / "patterns.npy",
             resolution=48, camera_scale=0.5, holdout=2, seed=3, workers=1, progress=False)
    return out
