"""The benchmark's comparison variants (benchmarks/hostside.py) compute the same function as the one graph."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from contract_reference import random_measurements, random_weights, reference_forward, relative_error  # noqa: E402
from svbrdf_tool.export.graph import check_model  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))  # hostside: a benchmark module, not shipped
from hostside import HostSideRouting, build_all_experts_model, build_routed_model, flop_counts  # noqa: E402

RTOL_LUMITEXEL = 1e-4  # float32 ONNX Runtime vs float64 reference


def _factory(data):
    so = ort.SessionOptions()
    so.log_severity_level = 3
    return ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("use_position", [False, True])
def test_variants_agree_with_reference(use_position):
    rng = np.random.default_rng(11)
    w = random_weights(rng, n=8, use_position=use_position)
    m = random_measurements(rng, 300, 6)
    pos = rng.uniform(-100, 100, (300, 3)).astype(np.float32) if use_position else None
    d, s, e, g, _ = reference_forward(w, m, pos)
    feed = {"measurements": m, **({"position": pos} if use_position else {})}
    allx = build_all_experts_model(w)
    check_model(allx)
    outs = {
        "host": HostSideRouting(w, _factory).run(m, pos),
        "all": dict(zip(["diffuse", "specular", "expert", "gate"], _factory(allx.SerializeToString()).run(None, feed))),
        "routed": dict(zip(["diffuse", "specular", "expert", "gate"],
                           _factory(build_routed_model(w).SerializeToString()).run(None, feed))),
    }
    for name, out in outs.items():
        assert np.array_equal(out["expert"], e), name
        assert relative_error(out["specular"], s) <= RTOL_LUMITEXEL, name
        assert relative_error(out["diffuse"], d) <= RTOL_LUMITEXEL, name


def test_flop_counts():
    w = random_weights(np.random.default_rng(0), K=6, n=8, G=12, L=48, D=16, dec_hidden=(24, 24),
                       gate_hidden=(16, 16), latent_hidden=(32, 40))
    f = flop_counts(w)
    assert f["decoder"] == 6 * 24 + 24 * 24 + 24 * 16
    assert f["gating"] == 3 * (6 * 16 + 16 * 16 + 16)
    assert f["latent"] == 16 * 32 + 32 * 40 + 40 * 60 and f["latent_last_specular"] == 40 * 48
    assert f["all_experts"] - f["top1"] == 7 * f["decoder"]


def test_torch_model_from_weights():
    torch = pytest.importorskip("torch")
    from hostside import torch_model_from_weights

    rng = np.random.default_rng(12)
    w = random_weights(rng, n=4)
    model = torch_model_from_weights(w)
    m = random_measurements(rng, 200, 6)
    d, s, e, _ = model.predict(torch.from_numpy(m))
    rd, rs, re, _, _ = reference_forward(w, m)
    assert np.array_equal(e.numpy(), re)
    assert relative_error(s.numpy(), rs) <= RTOL_LUMITEXEL and relative_error(d.numpy(), rd) <= RTOL_LUMITEXEL
