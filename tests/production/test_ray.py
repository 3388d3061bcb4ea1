"""Scale-out on Ray (docs/production.md): a local Ray instance started here (``ray.init(num_cpus=2)``), the tiny model.

Tolerance: none.  The Ray executor sends the same aligned chunks of texels
(``chunks.CHUNK_QUANTUM``) to actors that each hold an ONNX Runtime session
and the rig, so every texel sees the same batches as in the local executor and
the maps are compared byte for byte (file sha256).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from svbrdf_tool.errors import InputError, SvbrdfError

from ._util import REF_RES, assert_one_line, maps_digest, run_cli

ray = pytest.importorskip("ray")


def test_unreachable_address_is_one_line_and_fast(capfd, prod_scan, prod_model, tmp_path, monkeypatch):
    """``--address`` naming a port nobody listens on: refused in one line (ray.init would retry for minutes)."""
    monkeypatch.setattr(ray, "is_initialized", lambda: False)

    def no_init(*a, **k):
        raise AssertionError("ray.init was called for an unreachable address")

    monkeypatch.setattr(ray, "init", no_init)
    code, _, err = run_cli(capfd, "reconstruct", prod_scan, "-o", tmp_path / "out", "--model", prod_model,
                           "--resolution", 8, "--workers", 1, "-q", "--executor", "ray", "--address", "127.0.0.1:9")
    assert_one_line(code, err, "cannot reach the Ray cluster at 127.0.0.1:9")
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray instance with 2 CPUs for this module, shut down afterwards."""
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_ray_maps_identical_to_local(ray_local, capfd, prod_scan, prod_model, reference_out, tmp_path):
    """CLI ``--executor ray`` with chunks of 256 texels (3 tasks over 2 actors) against the local reference (one chunk)."""
    out = tmp_path / "ray"
    code, _, err = run_cli(capfd, "reconstruct", prod_scan, "-o", out, "--model", prod_model, "--resolution", REF_RES,
                           "--workers", 1, "--chunk", 256, "-q", "--executor", "ray")
    assert code == 0, err
    assert maps_digest(out) == maps_digest(reference_out)
    ours, ref = (json.loads((d / "report.json").read_text()) for d in (out, reference_out))
    assert ours["statistics"] == ref["statistics"]
    assert sorted(ours["outputs"]) == sorted(ref["outputs"])


@pytest.mark.slow
def test_batch_through_ray(ray_local, capfd, prod_scan, prod_model, reference_out, tmp_path):
    scans = tmp_path / "scans"
    for name in ("one", "two"):
        shutil.copytree(prod_scan, scans / name)
    code, out, err = run_cli(capfd, "batch", scans / "one", scans / "two", "-o", tmp_path / "out", "--model", prod_model,
                             "--resolution", REF_RES, "--chunk", 256, "-q", "--executor", "ray")
    assert code == 0, (out, err)
    assert out.strip().splitlines()[-1] == "2 done, 0 skipped, 0 failed"
    for name in ("one", "two"):
        assert maps_digest(tmp_path / "out" / name) == maps_digest(reference_out)


def _chunk(n=300):
    rng = np.random.default_rng(0)
    rgb = rng.uniform(0.01, 0.1, (n, 8, 3)).astype(np.float32)
    pos = np.zeros((n, 3))
    return rgb.mean(-1), pos, rgb


@pytest.mark.slow
def test_an_error_on_an_actor_comes_back_as_itself(ray_local, prod_model):
    """A chunk with NaN measurements: the actor's InputError is re-raised here, one line, not Ray's remote traceback."""
    from svbrdf_tool.device import load_device
    from svbrdf_tool.dist import run_chunks
    from svbrdf_tool.patterns import load_patterns

    gray, pos, rgb = _chunk()
    gray[5, 2] = np.nan
    with pytest.raises(InputError) as e:
        list(run_chunks(prod_model, load_device("builtin:lightstage-mini"), load_patterns(prod_model / "patterns.npy"),
                        4, [(gray, pos, rgb)], actors=1))
    assert "NaN or Inf" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.slow
def test_an_actor_that_cannot_load_the_model_is_one_line(ray_local, tmp_path):
    """The model folder does not exist on the node (no shared storage): an SvbrdfError in one line."""
    from svbrdf_tool.device import load_device
    from svbrdf_tool.dist import run_chunks

    with pytest.raises(SvbrdfError) as e:
        list(run_chunks(tmp_path / "missing-model", load_device("builtin:lightstage-mini"), np.zeros((8, 768), np.float32),
                        4, [_chunk()], actors=1))
    assert "\n" not in str(e.value)
    print(e.value)
    assert "missing-model" in str(e.value)
