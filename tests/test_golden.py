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
# checks byte identity), but not across BLAS builds and CPUs, and on this example a few
# texels are chaotic: on the shipped (undertrained) network's brushed-metal lumitexels
# many lobes are wide (alpha 0.3-0.5, rho_s near its bound of 10) and the LM's budget
# ends before they settle, so float32 rounding sends them elsewhere.  Measured: a 1e-6
# relative perturbation of the network's outputs moves 1.1-1.9 % of the texels past the
# tight tolerances and 0.3-0.5 % past the loose ones; numpy 2.4.6 / OpenBLAS 0.3.31 against
# the goldens written by an earlier install moved 1.0-1.2 % and 0.2-0.3 %.  A regression
# moves most texels; the test asks FRACTION of them to agree tightly and LOOSE_FRACTION
# loosely.  The expert index comes from the network alone and must agree on EXPERT_FRACTION.
TOL = {
    #  name               atol    loose atol  (units)
    "diffuse_albedo": (2e-3, 0.05),  # albedo in [0, 1]
    "specular_albedo": (2e-2, 1.0),  # rho_s in [0, 10]
    "roughness": (2e-3, 0.1),  # alpha in [0.006, 0.503]
    "normal": (1e-3, 0.05),  # unit-vector components (1e-3 ~ 0.06 degree)
    "tangent": (1e-2, 2.0),  # sign/180-degree ambiguity is canonicalised, isotropic texels are loose
}
FRACTION = 0.97
LOOSE_FRACTION = 0.99
EXPERT_FRACTION = 0.995


@pytest.fixture(scope="module")
def reconstruction(tmp_path_factory):
    from svbrdf_tool.reconstruct import reconstruct_to_folder

    assert EXAMPLE_SCAN.is_dir(), f"bundled example missing: {EXAMPLE_SCAN}"
    assert (MODEL / "model.onnx").is_file(), f"shipped model missing: {MODEL}"
    out = tmp_path_factory.mktemp("golden") / "recon"
    reconstruct_to_folder(EXAMPLE_SCAN, out, model=MODEL, resolution=RESOLUTION, workers=1, progress=False, materials=False)
    return SVBRDF.load(out), out


@pytest.mark.slow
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
        frac, loose_frac = float(np.mean(err <= atol)), float(np.mean(err <= loose))
        if frac < FRACTION or loose_frac < LOOSE_FRACTION:
            diff = np.zeros(ours.mask.shape + (1,), np.float32)
            diff[m, 0] = err
            path = write_exr(tmp_path / f"diff_{name}.exr", diff, channel_names=["Y"])
            failures.append(f"{name}: {frac:.4f} of texels within {atol} (need {FRACTION}), {loose_frac:.4f} within "
                            f"{loose} (need {LOOSE_FRACTION}), max {err.max():.4g}; diff image {path}")
    assert not failures, "\n".join(failures)
    assert np.array_equal(ours.expert[m], ref.expert[m]) or np.mean(ours.expert[m] == ref.expert[m]) > EXPERT_FRACTION
