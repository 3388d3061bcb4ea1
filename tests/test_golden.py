"""Golden-file regression test: reconstruct the bundled example, compare every map.

The goldens in ``tests/references/golden-example/`` are rewritten only on purpose::

    python -m pytest tests/test_golden.py --regen-goldens

A failure writes diff images (|ours - golden|, per map) beside pytest's tmp folder
and names them in the message.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from svbrdf_tool.io.images import write_exr
from svbrdf_tool.svbrdf import SVBRDF

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_SCAN = ROOT / "examples" / "brushed" / "scan"
MODEL = ROOT / "models" / "default"
GOLDEN = Path(__file__).parent / "references" / "golden-example"
RESOLUTION = 64  # the whole sample at 64 x 64 texels keeps the test to ~10 s

# Tolerances per quantity.  The pipeline is deterministic on one machine (tests/production
# checks byte identity); these allow for other BLAS kernels / CPUs: float32 sums in the
# network and the LM's accept/reject decisions may flip on a few texels, so the test asks
# 99.5 % of the valid texels to agree within the tolerance and all to agree loosely.
TOL = {
    #  name               atol    loose atol  (units)
    "diffuse_albedo": (2e-3, 0.05),  # albedo in [0, 1]
    "specular_albedo": (2e-2, 1.0),  # rho_s in [0, 10]
    "roughness": (2e-3, 0.1),  # alpha in [0.006, 0.503]
    "normal": (1e-3, 0.05),  # unit-vector components (1e-3 ~ 0.06 degree)
    "tangent": (1e-2, 2.0),  # sign/180-degree ambiguity is canonicalised, isotropic texels are loose
}
FRACTION = 0.995


@pytest.fixture(scope="module")
def reconstruction(tmp_path_factory):
    from svbrdf_tool.reconstruct import reconstruct_to_folder

    assert EXAMPLE_SCAN.is_dir(), f"bundled example missing: {EXAMPLE_SCAN}"
    assert (MODEL / "model.onnx").is_file(), f"shipped model missing: {MODEL}"
    out = tmp_path_factory.mktemp("golden") / "recon"
    reconstruct_to_folder(EXAMPLE_SCAN, out, model=MODEL, resolution=RESOLUTION, workers=1, progress=False, materials=False)
    return SVBRDF.load(out), out


def test_golden_maps(reconstruction, regen_goldens, tmp_path):
    ours, out = reconstruction
    if regen_goldens:
        GOLDEN.mkdir(parents=True, exist_ok=True)
        ours.meta = {"source": "tests/test_golden.py --regen-goldens"}
        ours.save(GOLDEN, previews=False)
        pytest.skip("goldens regenerated")
    ref = SVBRDF.load(GOLDEN)
    assert np.array_equal(ours.mask, ref.mask), "mask differs"
    m = ref.mask
    failures = []
    for name, (atol, loose) in TOL.items():
        a, b = getattr(ours, name)[m], getattr(ref, name)[m]
        err = np.abs(a - b).max(axis=-1)
        frac = float(np.mean(err <= atol))
        if frac < FRACTION or err.max() > loose:
            diff = np.zeros(ours.mask.shape + (1,), np.float32)
            diff[m, 0] = err
            path = write_exr(tmp_path / f"diff_{name}.exr", diff, channel_names=["Y"])
            failures.append(f"{name}: {frac:.4f} of texels within {atol} (need {FRACTION}), max {err.max():.4g} (loose {loose}); diff image {path}")
    assert not failures, "\n".join(failures)
    assert np.array_equal(ours.expert[m], ref.expert[m]) or np.mean(ours.expert[m] == ref.expert[m]) > FRACTION
