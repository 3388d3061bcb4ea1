"""The shipped packages (models/default, models/ldae-12): card, graph checks and parity.

Runs only where the package exists.  Parity is checked against the float64
reading of the contract on the package's own weights (read back from model.onnx),
on simulated scans of random materials, rows of every expert those reach; and,
where the training run (runs/default, not in git) and torch are present, against
the trained torch model itself.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from contract_reference import reference_forward, relative_error

pytestmark = pytest.mark.slow  # every test here shares a fixture of several seconds (README.md, 'Tests and benchmarks')

ROOT = Path(__file__).resolve().parents[2]
MODELS = Path(os.environ.get("SVBRDF_TEST_MODELS_DIR", ROOT / "models"))  # another folder of packages to test
RUNS = Path(os.environ.get("SVBRDF_TEST_RUNS_DIR", ROOT / "runs"))
PACKAGES = {"default": ("gated-moe", 12, 16), "ldae-12": ("ldae", 12, 1)}
RTOL_LUMITEXEL = 1e-4  # the parity target of docs/inference.md
ATOL_GATE = 3e-5  # Pr(a): a product of 4 float32 sigmoids (torch vs ONNX Runtime differ by up to ~1.3e-5 on the shipped model)


def _present(name):
    return (MODELS / name / "card.json").is_file()


@pytest.fixture(scope="module", params=[n for n in PACKAGES])
def shipped(request):
    name = request.param
    if not _present(name):
        pytest.skip(f"models/{name} not built")
    pytest.importorskip("onnxruntime")
    from svbrdf_tool.device import load_device
    from svbrdf_tool.export.probe import simulated_measurements
    from svbrdf_tool.inference import load_model

    net = load_model(MODELS / name)
    device = load_device("builtin:lightstage-12288")
    m, pos = simulated_measurements(device, net.patterns(), 768, np.random.default_rng(7), with_positions=True)
    return name, net, device, m, (pos if net.use_position else None)


def test_card(shipped):
    name, net, device, _, _ = shipped
    arch, K, n = PACKAGES[name]
    c = net.card
    assert (c["architecture"], c["n_patterns"], c["n_experts"]) == (arch, K, n)
    assert c["device"]["fingerprint"] == device.fingerprint and c["n_leds"] == device.n_leds == 12288
    assert c["training"]["command"].startswith("svbrdf-tool train")
    assert c["training"]["steps"]["main"] > 0 and "main_val_loss" in c["training"]["validation"]
    net.check(device, net.patterns_sha256)
    size = sum(f.stat().st_size for f in (MODELS / name).iterdir())
    assert size < 40e6, f"models/{name} is {size / 1e6:.1f} MB"


def test_graph_checks(shipped):
    onnx = pytest.importorskip("onnx")
    from svbrdf_tool.export.graph import check_model

    check_model(onnx.load(str(shipped[1].path / "model.onnx")))


def test_parity_with_contract_reference(shipped):
    onnx = pytest.importorskip("onnx")
    from svbrdf_tool.export.graph import weights_from_model

    name, net, _, m, pos = shipped
    w = weights_from_model(onnx.load(str(net.path / "model.onnx")))
    e_all = net.run(m, pos, outputs=["expert"])["expert"]
    rows = np.concatenate([np.flatnonzero(e_all == e)[:6] for e in np.unique(e_all)])
    at = lambda p: None if p is None else p[rows]
    out = net.run(m[rows], at(pos))
    d, s, e, g, pr = reference_forward(w, m[rows], at(pos))
    top2 = np.sort(pr, axis=1)[:, -2:]
    clear = (top2[:, 1] - top2[:, 0] > 1e-6) if pr.shape[1] > 1 else np.ones(len(rows), bool)
    assert clear.mean() > 0.9
    assert np.array_equal(out["expert"][clear], e[clear])
    assert relative_error(out["diffuse"][clear], d[clear]) <= RTOL_LUMITEXEL
    assert relative_error(out["specular"][clear], s[clear]) <= RTOL_LUMITEXEL
    np.testing.assert_allclose(out["gate"], g, atol=ATOL_GATE)
    if name == "default":
        assert np.unique(e_all).size >= 2, "simulated scans reach a single expert"


def _training_run(net, name: str) -> Path:
    """The run directory the model card's training command wrote (``--out``), else runs/NAME."""
    words = str((net.card.get("training") or {}).get("command") or "").split()
    out = words[words.index("--out") + 1] if "--out" in words[:-1] else f"runs/{name}"
    return RUNS / Path(out).name


def test_parity_with_trained_torch_model(shipped):
    name, net, _, m, pos = shipped
    run = _training_run(net, name)
    if not (run / "model.pt").is_file():
        pytest.skip(f"{run} (the training run) is not here")
    torch = pytest.importorskip("torch")
    from svbrdf_tool.training.checkpoint import load_trained_model

    model, _ = load_trained_model(run)
    d, s, e, g = model.predict(torch.from_numpy(m), None if pos is None else torch.from_numpy(pos))
    e = e.numpy()
    rows = np.concatenate([np.flatnonzero(e == k)[:6] for k in np.unique(e)])
    out = net.run(m[rows], None if pos is None else pos[rows])
    assert np.array_equal(out["expert"], e[rows])
    assert relative_error(out["diffuse"], d.numpy()[rows]) <= RTOL_LUMITEXEL
    assert relative_error(out["specular"], s.numpy()[rows]) <= RTOL_LUMITEXEL
    np.testing.assert_allclose(out["gate"], g.numpy()[rows], atol=ATOL_GATE)
